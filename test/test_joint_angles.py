"""Joint-angle solver: exact round trips, procedural ground truth, quadrants, lost joints."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo_mocap.core.body.joint_angles import (
    DEFAULT_TWIST_MIN_BEND_RAD,
    DOF_INDEX,
    DOF_NAMES,
    JOINT_AXES,
    JOINT_DOF_SLICES,
    NUM_DOFS,
    JointAngleSolver,
    SkeletonPose,
    dofs_to_local_rotations,
)
from stereo_mocap.core.body.rotations import (
    axis_rotation,
    euler_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from stereo_mocap.core.body.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene.motions import MOTIONS, make_motion
from stereo_mocap.core.states import TrackState

J = JOINT_INDEX
D = DOF_INDEX
POSITION_TOL_M = 1e-6
ANGLE_TOL_RAD = 1e-6
SKELETON = Skeleton.from_height(1.75)
TRACKED = np.full(NUM_JOINTS, TrackState.TRACKED)
# (upper joint, hinge joint, end joint) of each limb.
LIMBS = (('r_shoulder', 'r_elbow', 'r_wrist'), ('l_shoulder', 'l_elbow', 'l_wrist'),
         ('r_hip', 'r_knee', 'r_ankle'), ('l_hip', 'l_knee', 'l_ankle'))
# Hinge DOF, and the sign of anatomical flexion about its axis.
HINGES = (('r_elbow_z', 1.0), ('l_elbow_z', -1.0), ('r_knee_y', 1.0), ('l_knee_y', 1.0))


def geodesic(a, b):
    """Rotation angle (rad) between rotation matrices, accurate near 0 (unlike arccos)."""
    norm = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(norm / (2.0 * math.sqrt(2.0)), 0.0, 1.0))


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2.0 * np.pi) - np.pi)


def fk(skeleton, pose):
    return skeleton.forward_kinematics(pose.root_position, pose.local_rotations)[0]


def bend_angles(positions):
    """(..., 4) angle between the two segments of each limb, rad."""
    out = []
    for upper, hinge, end in LIMBS:
        u = positions[..., J[hinge], :] - positions[..., J[upper], :]
        v = positions[..., J[end], :] - positions[..., J[hinge], :]
        out.append(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, -1)))
    return np.stack(out, axis=-1)


def position_tolerance(points, threshold):
    """(16,) metres: 1e-6, but for the end of a limb within the twist threshold of straight
    (its twist is held, so its end is only as close as its bend allows: 2 |v| sin(bend / 2))."""
    tolerance = np.full(NUM_JOINTS, POSITION_TOL_M)
    for (_, hinge, end), bend in zip(LIMBS, bend_angles(points), strict=True):
        if bend <= threshold + 1e-3:
            lower = np.linalg.norm(points[J[end]] - points[J[hinge]])
            tolerance[J[end]] += 2.0 * lower * math.sin(bend / 2.0)
    return tolerance


def random_dofs(rng, n, max_flexion_rad=3.0):
    """Random DOF vectors away from gimbal lock, limbs bent in the flexion direction."""
    dofs = rng.uniform(-np.pi, np.pi, (n, NUM_DOFS))
    for j, axes in enumerate(JOINT_AXES):
        if len(axes) >= 2:  # middle angles of the chains (and neck_x) inside +-80 deg
            dofs[:, JOINT_DOF_SLICES[j].start + 1] = rng.uniform(-1.4, 1.4, n)
    for name, sign in HINGES:
        flexion = rng.uniform(DEFAULT_TWIST_MIN_BEND_RAD + 0.05, max_flexion_rad, n)
        dofs[:, D[name]] = sign * flexion
    return dofs


def pose_points(skeleton, dofs, root_rotation, root_position=(0.3, -0.2, 0.95)):
    local = dofs_to_local_rotations(dofs)
    local[0] = root_rotation
    return skeleton.forward_kinematics(np.asarray(root_position), local)[0]


def test_dof_list_is_fixed_and_consistent():
    assert NUM_DOFS == 21 and len(set(DOF_NAMES)) == 21
    assert DOF_NAMES == (
        'chest_y', 'chest_x', 'chest_z', 'neck_y', 'neck_x',
        'r_shoulder_x', 'r_shoulder_z', 'r_shoulder_y', 'r_elbow_z',
        'l_shoulder_x', 'l_shoulder_z', 'l_shoulder_y', 'l_elbow_z',
        'r_hip_y', 'r_hip_x', 'r_hip_z', 'r_knee_y',
        'l_hip_y', 'l_hip_x', 'l_hip_z', 'l_knee_y')
    derived = tuple(f'{name}_{axis}' for name, axes in zip(JOINT_NAMES, JOINT_AXES, strict=True)
                    for axis in axes)
    assert derived == DOF_NAMES
    for leaf in ('pelvis', 'head', 'r_wrist', 'l_wrist', 'r_ankle', 'l_ankle'):
        assert JOINT_AXES[J[leaf]] == ''


def test_rest_pose_is_all_zero_and_identity():
    pose = JointAngleSolver(SKELETON).solve(SKELETON.rest_positions(), TRACKED)
    assert isinstance(pose, SkeletonPose)
    assert pose.dof_positions.shape == (21,) and pose.dof_states.dtype == np.uint8
    np.testing.assert_array_equal(pose.dof_positions, 0.0)
    np.testing.assert_allclose(pose.local_rotations, np.broadcast_to(np.eye(3), (16, 3, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(pose.joint_quaternions, np.tile([0, 0, 0, 1.0], (16, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(pose.root_position, [0, 0, SKELETON.pelvis_height], atol=1e-12)
    assert pose.root_state == TrackState.TRACKED
    twists = [D[n] for n in ('r_shoulder_y', 'l_shoulder_y', 'r_hip_z', 'l_hip_z')]
    # Straight limbs: the twist is held (an estimate), everything else measured.
    assert all(pose.dof_states[twists] == TrackState.PREDICTED)
    assert all(np.delete(pose.dof_states, twists) == TrackState.TRACKED)


def tilted_skeleton():
    """A BVH-like rest pose: legs splayed 20 deg, arms 10 deg down, elbows flexed 15 deg."""
    rest = SKELETON.rest_positions()
    for side, sign in (('r', -1.0), ('l', 1.0)):
        hip = rest[J[f'{side}_hip']]
        splay = axis_rotation('x', sign * math.radians(20.0))
        for joint in (f'{side}_knee', f'{side}_ankle'):
            rest[J[joint]] = hip + splay @ (rest[J[joint]] - hip)
        shoulder = rest[J[f'{side}_shoulder']]
        down = axis_rotation('x', -sign * math.radians(10.0))
        for joint in (f'{side}_elbow', f'{side}_wrist'):
            rest[J[joint]] = shoulder + down @ (rest[J[joint]] - shoulder)
        elbow = rest[J[f'{side}_elbow']]
        # Flex about the (tilted) elbow hinge, forearm forward.
        flex = Rotation.from_rotvec(down @ np.array([0, 0, -sign * math.radians(15.0)]))
        rest[J[f'{side}_wrist']] = elbow + flex.apply(rest[J[f'{side}_wrist']] - elbow)
    rest[J['head']] += [0.03, 0.01, 0.0]  # head offset not along the neck's z axis
    return Skeleton.from_rest_positions(rest)


@pytest.mark.parametrize('skeleton', [
    tilted_skeleton(),
    Skeleton.from_rest_positions(SKELETON.rest_positions()
                                 + np.random.default_rng(4).normal(0, 0.004, (16, 3))),
], ids=['tilted', 'perturbed'])
def test_any_rest_geometry_gives_identity_at_rest(skeleton):
    pose = JointAngleSolver(skeleton).solve(skeleton.rest_positions(), TRACKED)
    np.testing.assert_allclose(pose.dof_positions, 0.0, atol=1e-9)
    assert geodesic(pose.local_rotations, np.eye(3)).max() < 1e-9


def test_fk_round_trip_of_random_rotations_is_exact():
    """P = FK(any rotations at every joint) -> FK(solve(P)) = P, frame after frame."""
    rng = np.random.default_rng(7)
    solver = JointAngleSolver(SKELETON)
    rotations = Rotation.random(400 * NUM_JOINTS, random_state=rng).as_matrix()
    rotations = rotations.reshape(400, NUM_JOINTS, 3, 3)
    roots = rng.uniform(-2.0, 2.0, (400, 3))
    points = SKELETON.forward_kinematics(roots, rotations)[0]
    bent = np.all(bend_angles(points) > DEFAULT_TWIST_MIN_BEND_RAD + 0.02, axis=1)
    assert bent.sum() > 300
    worst = 0.0
    for frame in np.flatnonzero(bent):
        pose = solver.solve(points[frame], TRACKED)
        worst = max(worst, np.abs(fk(SKELETON, pose) - points[frame]).max())
        assert np.all(np.isfinite(pose.dof_positions))
        assert np.all(pose.dof_positions > -np.pi) and np.all(pose.dof_positions <= np.pi)
    assert worst < POSITION_TOL_M, worst
    # The rigid parts (root, chest, and so the rest of the torso) are exact whatever the
    # rotations, so the last frame's root orientation is the generating one.
    np.testing.assert_allclose(quaternion_to_matrix(pose.root_orientation),
                               rotations[frame, 0], atol=1e-9)


def test_random_dofs_are_recovered_exactly():
    """DOF -> FK -> solve gives back the same DOF: every quadrant, both signs."""
    rng = np.random.default_rng(11)
    dofs = random_dofs(rng, 300)
    root_rotations = Rotation.random(300, random_state=rng).as_matrix()
    solver = JointAngleSolver(SKELETON)
    worst = np.zeros(NUM_DOFS)
    for k in range(300):
        points = pose_points(SKELETON, dofs[k], root_rotations[k])
        pose = solver.solve(points, TRACKED)
        worst = np.maximum(worst, angle_diff(pose.dof_positions, dofs[k]))
        assert geodesic(quaternion_to_matrix(pose.root_orientation), root_rotations[k]) < 1e-9
    assert worst.max() < 1e-9, dict(zip(DOF_NAMES, worst, strict=True))


def test_tilted_rest_geometry_round_trip_is_exact():
    """Splayed legs and tilted arms at rest: the hinge axis is solved from its fixed angles."""
    skeleton = tilted_skeleton()
    rng = np.random.default_rng(5)
    # The elbows are flexed 15 deg at rest: keep the flexion from straight below pi.
    dofs = random_dofs(rng, 200, max_flexion_rad=2.6)
    solver = JointAngleSolver(skeleton)
    checked = 0
    for k in range(200):
        points = pose_points(skeleton, dofs[k], Rotation.random(random_state=rng).as_matrix())
        if np.any(bend_angles(points) < DEFAULT_TWIST_MIN_BEND_RAD + 0.02):
            continue
        pose = solver.solve(points, TRACKED)
        assert np.abs(fk(skeleton, pose) - points).max() < POSITION_TOL_M
        assert angle_diff(pose.dof_positions, dofs[k]).max() < 1e-8
        checked += 1
    assert checked > 150


@pytest.mark.parametrize('threshold', [math.radians(5.0), DEFAULT_TWIST_MIN_BEND_RAD],
                         ids=['5deg', 'default'])
@pytest.mark.parametrize('name', sorted(MOTIONS))
def test_procedural_motions_ground_truth_is_recovered(name, threshold):
    clip = make_motion(name, SKELETON, fps=30.0, duration_s=4.0, seed=2)
    solver = JointAngleSolver(SKELETON, twist_min_bend_rad=threshold)
    bends = bend_angles(clip.joint_positions)
    limb_checked = np.zeros(4, dtype=int)
    for f in range(clip.num_frames):
        pose = solver.solve(clip.joint_positions[f], TRACKED)
        position_errors = np.linalg.norm(fk(SKELETON, pose) - clip.joint_positions[f], axis=1)
        assert np.all(position_errors < position_tolerance(clip.joint_positions[f], threshold))
        np.testing.assert_allclose(pose.root_position, clip.root_positions[f], atol=1e-12)
        errors = geodesic(pose.local_rotations, clip.local_rotations[f])
        for joint in ('pelvis', 'chest', 'neck'):
            assert errors[J[joint]] < ANGLE_TOL_RAD, (f, joint, errors[J[joint]])
        for k, (upper, hinge, _) in enumerate(LIMBS):
            if bends[f, k] > threshold + 1e-3:
                limb_checked[k] += 1
                assert errors[J[upper]] < ANGLE_TOL_RAD, (f, upper, errors[J[upper]])
                assert errors[J[hinge]] < ANGLE_TOL_RAD, (f, hinge, errors[J[hinge]])
        assert not np.any(pose.dof_states == TrackState.LOST)
    # The arms of arm_wave and squat_jump are bent exactly 10 deg: checked at 5 deg only.
    assert np.all(limb_checked > 10) or threshold > math.radians(9.0), limb_checked
    assert limb_checked.sum() > 10


@pytest.mark.parametrize('dof_values, root_yaw', [
    ({'l_shoulder_x': math.radians(150.0), 'l_elbow_z': -0.6,       # left arm overhead
      'r_shoulder_x': math.radians(-100.0), 'r_elbow_z': 0.5}, math.pi),
    ({'l_shoulder_x': -1.2, 'l_shoulder_z': 1.1, 'l_shoulder_y': 2.8,  # arms behind the back
      'l_elbow_z': -1.9, 'r_shoulder_x': 1.2, 'r_shoulder_z': 1.1, 'r_shoulder_y': -2.8,
      'r_elbow_z': 1.9}, -math.pi + 1e-3),
    ({'chest_y': 1.3, 'chest_z': math.pi, 'neck_y': 2.6, 'neck_x': -0.3,  # 180 deg chest
      'r_hip_y': -2.2, 'r_knee_y': 2.5, 'l_hip_y': 0.7, 'l_hip_z': -2.9, 'l_knee_y': 0.4},
     math.radians(179.0)),
])
def test_large_angles_keep_their_quadrant(dof_values, root_yaw):
    dofs = np.zeros(NUM_DOFS)
    for name, value in dof_values.items():
        dofs[D[name]] = value
    # Bend every limb a little so each twist is observable.
    for name, sign in HINGES:
        if dofs[D[name]] == 0.0:
            dofs[D[name]] = sign * 0.3
    points = pose_points(SKELETON, dofs, axis_rotation('z', root_yaw))
    pose = JointAngleSolver(SKELETON).solve(points, TRACKED)
    assert angle_diff(pose.dof_positions, dofs).max() < 1e-9
    yaw = Rotation.from_quat(pose.root_orientation).as_euler('ZYX')[0]
    assert angle_diff(yaw, root_yaw) < 1e-9
    np.testing.assert_allclose(pose.joint_quaternions[0], pose.root_orientation)
    np.testing.assert_allclose(pose.joint_quaternions, matrix_to_quaternion(pose.local_rotations))


def test_gimbal_lock_keeps_positions_exact():
    """Arm straight forward (shoulder middle angle -pi/2) and a 90 deg side bend."""
    dofs = np.zeros(NUM_DOFS)
    dofs[[D['l_shoulder_z'], D['r_shoulder_z'], D['chest_x']]] = -np.pi / 2, np.pi / 2, np.pi / 2
    dofs[[D['l_shoulder_x'], D['l_shoulder_y'], D['l_elbow_z'], D['r_elbow_z']]] = (
        0.4, 0.7, -1.0, 1.0)
    points = pose_points(SKELETON, dofs, np.eye(3))
    pose = JointAngleSolver(SKELETON).solve(points, TRACKED)
    assert np.all(np.isfinite(pose.dof_positions))
    assert np.abs(fk(SKELETON, pose) - points).max() < POSITION_TOL_M
    for joint in ('chest', 'l_shoulder', 'r_shoulder', 'l_elbow'):
        expected = euler_to_matrix(dofs[JOINT_DOF_SLICES[J[joint]]], JOINT_AXES[J[joint]])
        assert geodesic(pose.local_rotations[J[joint]], expected) < 1e-9


def bent_pose(seed):
    return pose_points(SKELETON, random_dofs(np.random.default_rng(seed), 1)[0],
                       axis_rotation('z', 0.4))


def dofs_of(*names):
    return [i for name in names for i in range(NUM_DOFS) if DOF_NAMES[i].startswith(name)]


def assert_finite(pose):
    for array in (pose.root_position, pose.root_orientation, pose.dof_positions,
                  pose.local_rotations, pose.joint_quaternions):
        assert np.all(np.isfinite(array))


def test_nan_before_any_valid_frame_gives_rest():
    solver = JointAngleSolver(SKELETON)
    pose = solver.solve(np.full((16, 3), np.nan), np.zeros(16, dtype=int))
    assert_finite(pose)
    np.testing.assert_array_equal(pose.dof_positions, 0.0)
    assert np.all(pose.dof_states == TrackState.LOST) and pose.root_state == TrackState.LOST
    np.testing.assert_allclose(pose.root_position, [0.0, 0.0, SKELETON.pelvis_height])
    np.testing.assert_allclose(pose.root_orientation, [0, 0, 0, 1])


def test_lost_end_point_holds_twist_and_hinge_only():
    solver = JointAngleSolver(SKELETON)
    first = solver.solve(bent_pose(1), TRACKED)
    points = bent_pose(2)
    points[J['l_wrist']] = np.nan
    pose = solver.solve(points, TRACKED)  # a NaN row is lost whatever its state says
    assert_finite(pose)
    held = [D['l_shoulder_y'], D['l_elbow_z']]
    np.testing.assert_array_equal(pose.dof_positions[held], first.dof_positions[held])
    assert np.all(pose.dof_states[held] == TrackState.LOST)
    assert np.all(np.delete(pose.dof_states, held) == TrackState.TRACKED)
    # The upper arm still points at the measured elbow.
    assert np.abs(fk(SKELETON, pose)[J['l_elbow']] - points[J['l_elbow']]).max() < 1e-9


def test_lost_state_with_finite_garbage_holds_the_limb():
    solver = JointAngleSolver(SKELETON)
    first = solver.solve(bent_pose(1), TRACKED)
    points = bent_pose(2)
    points[J['r_knee']] = [100.0, 100.0, 100.0]
    states = TRACKED.copy()
    states[J['r_knee']] = TrackState.LOST
    pose = solver.solve(points, states)
    held = dofs_of('r_hip', 'r_knee')
    np.testing.assert_array_equal(pose.dof_positions[held], first.dof_positions[held])
    assert np.all(pose.dof_states[held] == TrackState.LOST)
    assert np.all(np.delete(pose.dof_states, held) == TrackState.TRACKED)


def test_lost_torso_markers_are_filled_from_the_rigid_fit():
    """A lost neck or pelvis marker: the rest of its rigid body still fixes the frame."""
    solver = JointAngleSolver(SKELETON)
    points = bent_pose(3)
    exact = solver.solve(points, TRACKED)
    solver.reset()
    broken = points.copy()
    broken[[J['neck'], J['pelvis']]] = np.nan
    pose = solver.solve(broken, TRACKED)
    assert_finite(pose)
    np.testing.assert_allclose(pose.dof_positions, exact.dof_positions, atol=1e-9)
    np.testing.assert_allclose(pose.root_position, points[J['pelvis']], atol=1e-9)
    assert pose.root_state == TrackState.PREDICTED
    assert np.all(pose.dof_states[dofs_of('neck')] == TrackState.PREDICTED)
    assert np.all(pose.dof_states[dofs_of('chest')] == TrackState.TRACKED)
    # Hips and chest are rigid with the pelvis: their DOF do not need the pelvis marker.
    assert np.all(pose.dof_states[dofs_of('r_hip', 'l_hip', 'r_knee')] != TrackState.LOST)


def test_predicted_points_flag_their_dofs():
    states = TRACKED.copy()
    states[J['r_wrist']] = TrackState.PREDICTED
    pose = JointAngleSolver(SKELETON).solve(bent_pose(4), states)
    predicted = dofs_of('r_shoulder', 'r_elbow')
    assert np.all(pose.dof_states[predicted] == TrackState.PREDICTED)
    assert np.all(np.delete(pose.dof_states, predicted) == TrackState.TRACKED)


def test_everything_lost_holds_the_whole_pose():
    solver = JointAngleSolver(SKELETON)
    first = solver.solve(bent_pose(5), TRACKED)
    pose = solver.solve(np.full((16, 3), np.nan), TRACKED)
    assert_finite(pose)
    np.testing.assert_array_equal(pose.dof_positions, first.dof_positions)
    np.testing.assert_array_equal(pose.root_position, first.root_position)
    np.testing.assert_array_equal(pose.root_orientation, first.root_orientation)
    assert np.all(pose.dof_states == TrackState.LOST) and pose.root_state == TrackState.LOST
    solver.reset()
    again = solver.solve(np.full((16, 3), np.nan), TRACKED)
    np.testing.assert_array_equal(again.dof_positions, 0.0)


def test_straight_limb_keeps_its_twist():
    solver = JointAngleSolver(SKELETON)
    dofs = np.zeros(NUM_DOFS)
    dofs[[D['l_shoulder_x'], D['l_shoulder_z'], D['l_shoulder_y'], D['l_elbow_z']]] = (
        -1.0, 0.2, 1.1, -0.8)
    solver.solve(pose_points(SKELETON, dofs, np.eye(3)), TRACKED)
    dofs[D['l_elbow_z']] = -0.5 * DEFAULT_TWIST_MIN_BEND_RAD  # nearly straight now
    dofs[D['l_shoulder_x']] = -0.9
    points = pose_points(SKELETON, dofs, np.eye(3))
    pose = solver.solve(points, TRACKED)
    assert pose.dof_states[D['l_shoulder_y']] == TrackState.PREDICTED
    assert angle_diff(pose.dof_positions, dofs).max() < 1e-9
    assert np.abs(fk(SKELETON, pose) - points).max() < POSITION_TOL_M


def test_outputs_are_read_only_and_inputs_are_checked():
    solver = JointAngleSolver(SKELETON)
    pose = solver.solve(SKELETON.rest_positions(), TRACKED)
    with pytest.raises(ValueError):
        pose.dof_positions[0] = 1.0
    with pytest.raises(StereoMocapError):
        solver.solve(np.zeros((15, 3)), TRACKED[:15])
    with pytest.raises(StereoMocapError):
        solver.solve(SKELETON.rest_positions(), np.full(16, 7))
    with pytest.raises(StereoMocapError):
        JointAngleSolver(SKELETON, twist_min_bend_rad=-0.1)
    arms_down = SKELETON.rest_positions()
    for side in ('r', 'l'):
        shoulder = arms_down[J[f'{side}_shoulder']]
        for k, joint in enumerate((f'{side}_elbow', f'{side}_wrist')):
            arms_down[J[joint]] = shoulder - [0, 0, 0.3 * (k + 1)]
    with pytest.raises(StereoMocapError, match='hinge'):
        JointAngleSolver(Skeleton.from_rest_positions(arms_down))


def test_assigning_a_skeleton_switches_the_rest_geometry():
    solver = JointAngleSolver(SKELETON)
    held = solver.solve(bent_pose(6), TRACKED)
    shorter = Skeleton.from_height(1.6)
    solver.skeleton = shorter
    assert solver.skeleton is shorter
    lost = solver.solve(np.full((16, 3), np.nan), TRACKED)
    np.testing.assert_array_equal(lost.dof_positions, held.dof_positions)  # still held
    dofs = random_dofs(np.random.default_rng(8), 1)[0]
    points = pose_points(shorter, dofs, axis_rotation('z', -0.7))
    pose = solver.solve(points, TRACKED)
    assert np.abs(fk(shorter, pose) - points).max() < POSITION_TOL_M
    assert angle_diff(pose.dof_positions, dofs).max() < 1e-9
