"""Automatic labelling of unlabelled 3D candidates from the start pose."""

import time

import numpy as np
import pytest

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.labelling import label_candidates
from stereo_mocap.core.scene.motions import make_motion
from stereo_mocap.core.scene.synthetic import rig_pose_in_world

J = JOINT_INDEX
# The synthetic rig stands on +x looking back along -x; the view direction is the left
# camera's optical axis in the world, (-1, 0, 0).
WORLD_FROM_LEFT, LEFT_CAMERA = rig_pose_in_world(3.0, 1.1, 0.3)
VIEW = WORLD_FROM_LEFT[:, 2]


def start_pose(rng, yaw_deg=30.0, elbow_deg=(0.0, 60.0), knee_deg=(0.0, 30.0)):
    """A random start pose: (16, 3) world joints (m) and the body height (m).

    Height 1.5-1.95 m, heading within +-yaw_deg of facing the rig (+x), each arm abducted
    -80..+80 deg (-90 hangs down), swung -45..+45 deg, elbow bent in elbow_deg, each hip
    flexed -20..+20 deg and knee bent in knee_deg, standing within 0.3 m of the origin.
    """
    height = rng.uniform(1.5, 1.95)
    skeleton = Skeleton.from_height(height)
    rotations = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    rotations[0] = axis_rotation('z', np.radians(rng.uniform(-yaw_deg, yaw_deg)))

    def rotate(joint, axis, angle_deg):
        rotations[J[joint]] = rotations[J[joint]] @ axis_rotation(axis, np.radians(angle_deg))

    # The conventions of scene.motions: left and right mirror each other.
    for side, sign in (('l', 1.0), ('r', -1.0)):
        rotate(f'{side}_shoulder', 'y', -rng.uniform(-45.0, 45.0))
        rotate(f'{side}_shoulder', 'x', sign * rng.uniform(-80.0, 80.0))
        rotate(f'{side}_elbow', 'z', -sign * rng.uniform(*elbow_deg))
        rotate(f'{side}_hip', 'y', -rng.uniform(-20.0, 20.0))
        rotate(f'{side}_knee', 'y', rng.uniform(*knee_deg))
    root = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3),
                     skeleton.pelvis_height - 0.01])
    joints, _ = skeleton.forward_kinematics(root, rotations)
    return joints, height


def ghosts(joints, rng, count):
    """Spurious points the way epipolar mismatches make them: on the left camera's ray of a
    real marker (possibly a hidden one), 0.3-1.5 m nearer or farther."""
    sources = joints[rng.choice(NUM_JOINTS, count, replace=False)]
    rays = sources - LEFT_CAMERA
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    depth = rng.uniform(0.3, 1.5, count) * rng.choice([-1.0, 1.0], count)
    return sources + rays * depth[:, None]


def clutter(joints, rng, count):
    """Spurious points anywhere in the person's bounding box grown by 0.3 m (harsh)."""
    low, high = joints.min(axis=0) - 0.3, joints.max(axis=0) + 0.3
    low[2] = max(low[2], 0.0)
    return rng.uniform(low, high, (count, 3))


def label_shuffled(joints, rng, noise_m=0.0, missing=0, spurious=None, view=VIEW, **kwargs):
    """Label a shuffled, noisy subset of the joints plus spurious points.

    Returns:
        (labelling, got, expected): per joint, the true joint index of the candidate it was
        given (-1: a spurious point, -2: nothing), and what it should be (-2: missing).
    """
    points = joints + rng.normal(0.0, noise_m, joints.shape)
    present = np.ones(NUM_JOINTS, dtype=bool)
    present[rng.choice(NUM_JOINTS, missing, replace=False)] = False
    extra = np.zeros((0, 3)) if spurious is None else spurious
    candidates = np.vstack([points[present], extra])
    source = np.concatenate([np.flatnonzero(present), np.full(len(extra), -1)])
    order = rng.permutation(len(candidates))
    labelling = label_candidates(candidates[order], view, **kwargs)
    index = labelling.candidate_index
    got = np.where(index >= 0, source[order][np.maximum(index, 0)], -2)
    expected = np.where(present, np.arange(NUM_JOINTS), -2)
    return labelling, got, expected


@pytest.mark.parametrize('motion', ['walk', 'arm_wave', 'turn', 'squat_jump'])
def test_first_frame_of_each_motion(motion):
    rng = np.random.default_rng(0)
    for seed in range(6):
        truth = make_motion(motion, Skeleton.from_height(1.75), 30.0, 0.1, seed).joint_positions
        labelling, got, expected = label_shuffled(truth[0], rng)
        assert labelling.ok, (seed, labelling.problems)
        assert np.array_equal(got, expected), (seed, got)
        assert np.allclose(labelling.points, truth[0])
        assert labelling.problems == []
        assert labelling.height_m == pytest.approx(1.75, abs=0.04)
        assert labelling.facing_error_deg < 8.0
        assert 0.8 < labelling.confidence <= 1.0


def test_side_on_walk_across_is_refused_loudly():
    # walk_across starts side-on (heading +-90 deg): nothing tells left from right.
    rng = np.random.default_rng(1)
    for seed in range(6):
        truth = make_motion('walk_across', Skeleton.from_height(1.75), 30.0, 0.1,
                            seed).joint_positions[0]
        labelling, _, _ = label_shuffled(truth, rng, noise_m=0.005)
        assert not labelling.ok
        assert 'side-on' in labelling.problems[-1], labelling.problems
        assert labelling.facing_error_deg > 80.0
        assert np.all(labelling.candidate_index == -1) and np.all(np.isnan(labelling.points))
        assert labelling.confidence == 0.0


def test_perturbed_start_poses():
    rng = np.random.default_rng(2)
    trials, correct = 200, 0
    for _ in range(trials):
        joints, height = start_pose(rng)
        labelling, got, expected = label_shuffled(joints, rng, noise_m=0.01)
        correct += labelling.ok and np.array_equal(got, expected)
        if labelling.ok:
            assert labelling.height_m == pytest.approx(height, rel=0.05)
    # Measured: 200 of 200 (and 300 of 300 with other seeds).
    assert correct / trials >= 0.98


def test_spurious_and_missing_candidates():
    rng = np.random.default_rng(3)
    trials, present_right, all_right = 300, 0, 0
    for _ in range(trials):
        joints, _ = start_pose(rng)
        labelling, got, expected = label_shuffled(joints, rng, noise_m=0.01, missing=2,
                                                  spurious=ghosts(joints, rng, 3))
        present = expected >= 0
        ok = labelling.ok and np.array_equal(got[present], expected[present])
        present_right += ok
        all_right += ok and np.all(got[~present] == -2)
        if labelling.ok:
            missing = [JOINT_NAMES[j] for j in np.flatnonzero(got == -2)]
            assert ', '.join(missing) in labelling.problems[-1]
    # Measured: present joints 98 %, and the missing ones also left unassigned 97 % (1000
    # trials, another seed: 98 % and 97 %).
    assert present_right / trials >= 0.95
    assert all_right / trials >= 0.95


def test_uniform_clutter_is_harder():
    # Clutter anywhere in the person's box is the worst case: a point that happens to sit
    # where a missing joint would be is indistinguishable from it.
    rng = np.random.default_rng(4)
    trials, with_missing, all_present = 200, 0, 0
    for _ in range(trials):
        joints, _ = start_pose(rng)
        labelling, got, expected = label_shuffled(joints, rng, noise_m=0.01, missing=2,
                                                  spurious=clutter(joints, rng, 3))
        with_missing += labelling.ok and np.array_equal(got, expected)
        labelling, got, expected = label_shuffled(joints, rng, noise_m=0.01,
                                                  spurious=clutter(joints, rng, 3))
        all_present += labelling.ok and np.array_equal(got, expected)
    # Measured (1000 trials): 89 % with two joints missing, 99 % with all present.
    assert with_missing / trials >= 0.85
    assert all_present / trials >= 0.95


def test_too_few_candidates():
    rng = np.random.default_rng(5)
    joints, _ = start_pose(rng)
    candidates = joints[rng.permutation(NUM_JOINTS)[:9]]
    labelling = label_candidates(candidates, VIEW)
    assert not labelling.ok
    assert 'only 9 candidate points' in labelling.problems[-1]
    assert 'check' in labelling.problems[-1]
    assert np.all(labelling.candidate_index == -1)
    # Non-finite rows do not count, and are reported.
    padded = np.vstack([candidates, np.full((4, 3), np.nan)])
    labelling = label_candidates(padded, VIEW)
    assert not labelling.ok and '4 non-finite candidate rows ignored' in labelling.problems
    assert 'only 0 candidate points' in label_candidates(np.zeros((0, 3)), VIEW).problems[-1]


def test_candidate_index_refers_to_the_callers_rows():
    rng = np.random.default_rng(6)
    joints, _ = start_pose(rng)
    candidates = np.vstack([np.full((2, 3), np.nan), joints[::-1]])
    labelling = label_candidates(candidates, VIEW)
    assert labelling.ok
    assert np.array_equal(labelling.candidate_index, 2 + np.arange(NUM_JOINTS)[::-1])
    assert np.allclose(candidates[labelling.candidate_index], labelling.points)


def test_any_world_heading_and_place():
    # Nothing depends on the world axes: turn and move the person and the rig together.
    rng = np.random.default_rng(7)
    for _ in range(20):
        joints, _ = start_pose(rng)
        turn = axis_rotation('z', rng.uniform(-np.pi, np.pi))
        shift = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), 0.0])
        labelling, got, expected = label_shuffled(joints @ turn.T + shift, rng, noise_m=0.01,
                                                  view=turn @ VIEW)
        assert labelling.ok and np.array_equal(got, expected), labelling.problems


def test_prior_size():
    rng = np.random.default_rng(8)
    joints, height = start_pose(rng)
    for prior in ({'body_height_m': height}, {'skeleton': Skeleton.from_height(height)}):
        labelling, got, expected = label_shuffled(joints, rng, noise_m=0.01, **prior)
        assert labelling.ok and np.array_equal(got, expected)
        assert labelling.height_m == pytest.approx(height)
    with pytest.raises(StereoMocapError, match='not both'):
        label_candidates(joints, VIEW, skeleton=Skeleton.from_height(), body_height_m=1.7)


def test_back_to_the_rig_is_refused():
    # Facing away, the labels would come out mirrored; bent elbows and knees give it away.
    rng = np.random.default_rng(9)
    refused = 0
    for _ in range(20):
        joints, _ = start_pose(rng, elbow_deg=(25.0, 60.0), knee_deg=(10.0, 30.0))
        pelvis = joints[J['pelvis']] * [1.0, 1.0, 0.0]
        away = (joints - pelvis) @ axis_rotation('z', np.pi).T + pelvis
        labelling, _, _ = label_shuffled(away, rng, noise_m=0.005)
        refused += not labelling.ok and 'back' in labelling.problems[-1]
    assert refused == 20


def test_bad_arguments():
    joints = Skeleton.from_height().rest_positions()
    with pytest.raises(StereoMocapError, match=r'\(M, 3\)'):
        label_candidates(joints[:, :2], VIEW)
    with pytest.raises(StereoMocapError, match='vertical'):
        label_candidates(joints, [0.0, 0.0, -1.0])
    with pytest.raises(StereoMocapError, match='3-vector'):
        label_candidates(joints, [1.0, 0.0])
    with pytest.raises(StereoMocapError, match='point_noise_m'):
        label_candidates(joints, VIEW, point_noise_m=-0.01)


def test_labelling_is_fast_enough_for_initialisation():
    rng = np.random.default_rng(10)
    poses = [start_pose(rng)[0] for _ in range(20)]
    start = time.perf_counter()
    for joints in poses:
        label_shuffled(joints, rng, noise_m=0.01, missing=2, spurious=ghosts(joints, rng, 3))
    # Measured: about 3 ms per labelling; initialisation runs once, so 50 ms is plenty.
    assert (time.perf_counter() - start) / len(poses) < 0.05
