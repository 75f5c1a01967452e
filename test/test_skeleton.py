"""Skeleton model and forward kinematics (the paper's eq. 8) against hand-computed poses."""

import numpy as np
import pytest

from stereo_mocap.core.body.rotations import (
    axis_rotation,
    best_fit_rotation,
    euler_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from stereo_mocap.core.body.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    SEGMENTS,
    Skeleton,
)
from stereo_mocap.core.errors import StereoMocapError

H = 1.75
J = JOINT_INDEX


def identity_pose(frames=None):
    shape = (NUM_JOINTS, 3, 3) if frames is None else (frames, NUM_JOINTS, 3, 3)
    return np.broadcast_to(np.eye(3), shape).copy()


def test_tree_has_16_joints_with_parents_first():
    assert NUM_JOINTS == 16 and len(PARENTS) == 16 and len(SEGMENTS) == 15
    assert PARENTS[0] == -1
    assert all(0 <= p < c for c, p in enumerate(PARENTS) if c > 0)
    assert set(JOINT_NAMES) == {
        'pelvis', 'chest', 'neck', 'head', 'r_shoulder', 'r_elbow', 'r_wrist', 'l_shoulder',
        'l_elbow', 'l_wrist', 'r_hip', 'r_knee', 'r_ankle', 'l_hip', 'l_knee', 'l_ankle'}


def test_default_proportions_follow_the_anthropometric_table():
    skeleton = Skeleton.from_height(H)
    lengths = skeleton.bone_lengths
    assert lengths[J['l_elbow']] == pytest.approx(0.186 * H)      # upper arm
    assert lengths[J['l_wrist']] == pytest.approx(0.146 * H)      # forearm
    assert lengths[J['l_knee']] == pytest.approx(0.245 * H)       # thigh
    assert lengths[J['l_ankle']] == pytest.approx(0.246 * H)      # shank
    rest = skeleton.rest_positions()
    assert rest[J['l_shoulder'], 1] - rest[J['r_shoulder'], 1] == pytest.approx(0.259 * H)
    assert rest[J['l_ankle'], 2] == pytest.approx(0.039 * H)
    # Left is +y, and the two sides mirror each other.
    assert rest[J['l_wrist'], 1] > 0 > rest[J['r_wrist'], 1]
    assert np.allclose(rest[J['l_wrist']] * [1, -1, 1], rest[J['r_wrist']])
    # Every length scales with body height.
    doubled = Skeleton.from_height(1.8).offsets
    assert np.allclose(doubled, Skeleton.from_height(0.9).offsets * 2)


def test_fk_rest_pose_is_the_t_pose():
    skeleton = Skeleton.from_height(H)
    root = np.array([0.5, -0.2, skeleton.pelvis_height])
    positions, rotations = skeleton.forward_kinematics(root, identity_pose())
    expected_wrist = root + np.array([0.0, (0.259 / 2 + 0.186 + 0.146) * H,
                                      (0.818 - 0.580) * H])
    assert np.allclose(positions[J['l_wrist']], expected_wrist, atol=1e-12)
    assert np.allclose(rotations, np.eye(3))


def test_fk_elbow_flexion_points_the_forearm_forward():
    skeleton = Skeleton.from_height(H)
    local = identity_pose()
    local[J['l_elbow']] = axis_rotation('z', -np.pi / 2)
    positions, _ = skeleton.forward_kinematics(np.zeros(3), local)
    expected = positions[J['l_elbow']] + np.array([0.146 * H, 0.0, 0.0])
    assert np.allclose(positions[J['l_wrist']], expected, atol=1e-12)


def test_fk_root_yaw_turns_the_whole_body():
    skeleton = Skeleton.from_height(H)
    local = identity_pose()
    local[0] = axis_rotation('z', np.pi / 2)
    root = np.array([1.0, 2.0, 1.0])
    positions, rotations = skeleton.forward_kinematics(root, local)
    # Body left (+y) becomes world -x after a quarter turn to the left.
    assert np.allclose(positions[J['l_hip']], root + [-0.0955 / 2 * H, 0.0, -0.05 * H],
                       atol=1e-12)
    assert np.allclose(rotations[J['l_wrist']], local[0])


def test_fk_chain_composes_hip_and_knee_rotations():
    skeleton = Skeleton.from_height(H)
    local = identity_pose()
    local[J['r_hip']] = axis_rotation('y', -np.pi / 2)   # thigh straight forward
    local[J['r_knee']] = axis_rotation('y', np.pi / 2)   # shank back to vertical
    positions, _ = skeleton.forward_kinematics(np.zeros(3), local)
    hip = positions[J['r_hip']]
    assert np.allclose(positions[J['r_knee']], hip + [0.245 * H, 0.0, 0.0], atol=1e-12)
    assert np.allclose(positions[J['r_ankle']], hip + [0.245 * H, 0.0, -0.246 * H], atol=1e-12)


def test_fk_preserves_bone_lengths_and_broadcasts_over_frames():
    skeleton = Skeleton.from_height(1.6)
    rng = np.random.default_rng(3)
    local = euler_to_matrix(rng.uniform(-np.pi, np.pi, (7, NUM_JOINTS, 3)), 'zyx')
    roots = rng.normal(size=(7, 3))
    positions, _ = skeleton.forward_kinematics(roots, local)
    assert positions.shape == (7, NUM_JOINTS, 3)
    for parent, child in SEGMENTS:
        lengths = np.linalg.norm(positions[:, child] - positions[:, parent], axis=1)
        assert np.allclose(lengths, skeleton.bone_lengths[child], atol=1e-12)
    single, _ = skeleton.forward_kinematics(roots[4], local[4])
    assert np.allclose(single, positions[4])


def test_bad_skeleton_input_is_rejected_with_a_message():
    with pytest.raises(StereoMocapError, match='metres'):
        Skeleton.from_height(175.0)
    with pytest.raises(StereoMocapError, match='local_rotations'):
        Skeleton.from_height().forward_kinematics(np.zeros(3), np.eye(3))
    with pytest.raises(StereoMocapError, match='zero length'):
        Skeleton(offsets=np.zeros((16, 3)), pelvis_height=1.0)


def test_quaternions_round_trip_in_ros_order():
    rng = np.random.default_rng(0)
    rotations = euler_to_matrix(rng.uniform(-np.pi, np.pi, (500, 3)), 'zyx')
    q = matrix_to_quaternion(rotations)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(quaternion_to_matrix(q), rotations, atol=1e-12)
    # A quarter turn about z is (0, 0, sin 45, cos 45) in (x, y, z, w) order.
    assert np.allclose(matrix_to_quaternion(axis_rotation('z', np.pi / 2)),
                       [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    # Near-180-degree rotations take the other branches of the conversion.
    for axis in 'xyz':
        flip = axis_rotation(axis, np.pi - 1e-9)
        assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(flip)), flip, atol=1e-9)


def test_best_fit_rotation_recovers_a_known_rotation():
    rng = np.random.default_rng(1)
    truth = euler_to_matrix(rng.uniform(-np.pi, np.pi, 3), 'zyx')
    source = rng.normal(size=(5, 3))
    target = source @ truth.T
    assert np.allclose(best_fit_rotation(source, target), truth, atol=1e-12)
    # A mirrored target still gives a proper rotation.
    mirrored = target * [1, 1, -1]
    assert np.linalg.det(best_fit_rotation(source, mirrored)) == pytest.approx(1.0)
