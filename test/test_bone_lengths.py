"""Person-specific bone lengths from the first tracked frames."""

import numpy as np
import pytest

from stereo_mocap.core.body.bone_lengths import BoneLengthEstimator
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, SEGMENTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene.motions import make_motion
from stereo_mocap.core.states import TrackState

J = JOINT_INDEX
ALL = np.ones(NUM_JOINTS, dtype=bool)
CHILDREN = [child for _, child in SEGMENTS]


def noisy_walk(height_m=1.62, seconds=2.0, noise_m=0.01, seed=0):
    person = Skeleton.from_height(height_m)
    truth = make_motion('walk', person, 30.0, seconds, seed=seed).joint_positions
    rng = np.random.default_rng(seed)
    return person, truth + rng.normal(0.0, noise_m, truth.shape)


def test_median_of_the_first_frames_then_frozen():
    person, frames = noisy_walk()
    # Outliers: a few frames with the wrists swapped and one with a wild knee.
    frames = frames.copy()
    for k in (3, 11, 17):
        frames[k, [J['l_wrist'], J['r_wrist']]] = frames[k, [J['r_wrist'], J['l_wrist']]]
    frames[8, J['l_knee']] += 0.5
    estimator = BoneLengthEstimator(num_frames=30)
    for k in range(29):
        estimator.update(frames[k], ALL)
    assert not estimator.is_ready and np.all(np.isnan(estimator.lengths[CHILDREN]))
    assert np.all(estimator.sample_counts[CHILDREN] == 29)
    estimator.update(frames[29], ALL)
    assert estimator.is_ready
    lengths = estimator.lengths
    assert lengths[0] == 0.0
    # 1 cm noise per axis on both ends (a length's spread is 1.4 cm; the median of 30 has
    # about 3 mm) and 4 outlier frames: every segment within 1 cm, most far better.
    errors = np.abs(lengths[CHILDREN] - person.bone_lengths[CHILDREN])
    assert errors.max() < 0.010 and np.median(errors) < 0.004
    # Held: later frames (here a different person altogether) change nothing.
    for points in frames[30:] * 1.3:
        sampled = estimator.update(points, ALL)
        assert not sampled.any()
    assert np.array_equal(estimator.lengths, lengths)


def test_only_tracked_ends_count_and_unknown_is_nan():
    person, frames = noisy_walk(noise_m=0.0)
    estimator = BoneLengthEstimator(num_frames=5)
    states = np.full(NUM_JOINTS, TrackState.TRACKED, dtype=np.uint8)
    states[J['l_wrist']] = TrackState.PREDICTED           # predicted: not a measurement
    states[J['r_knee']] = TrackState.LOST
    for points in frames[:10]:
        points = points.copy()
        points[J['r_knee']] = np.nan
        estimator.update(points, states)
    lengths = estimator.lengths
    unknown = [J['l_wrist'], J['r_knee'], J['r_ankle']]    # segments touching those joints
    assert np.all(np.isnan(lengths[unknown]))
    assert not estimator.is_ready
    known = [c for c in CHILDREN if c not in unknown]
    assert np.allclose(lengths[known], person.bone_lengths[known], atol=1e-9)
    # A NaN point flagged as tracked is not a measurement either.
    points = frames[10].copy()
    points[J['head']] = np.nan
    tracked = ALL.copy()
    sampled = BoneLengthEstimator().update(points, tracked)
    assert not sampled[J['head']] and sampled[J['neck']]


def test_person_specific_skeleton():
    person, frames = noisy_walk(height_m=1.62, noise_m=0.002)
    default = Skeleton.from_height(1.75)
    estimator = BoneLengthEstimator(num_frames=20)
    for points in frames[:20]:
        estimator.update(points, ALL)
    fitted = estimator.skeleton(default)
    assert np.allclose(fitted.bone_lengths, person.bone_lengths, atol=0.003)
    # The default's rest directions: the same T-pose, scaled to this person.
    assert np.allclose(fitted.offsets, person.offsets, atol=0.003)
    assert fitted.pelvis_height == pytest.approx(person.pelvis_height, abs=0.005)
    assert np.allclose(fitted.rest_positions(), person.rest_positions(), atol=0.006)


def test_skeleton_falls_back_to_the_default_per_segment():
    person, frames = noisy_walk(height_m=1.62, noise_m=0.0)
    default = Skeleton.from_height(1.75)
    estimator = BoneLengthEstimator(num_frames=30)
    tracked = ALL.copy()
    tracked[J['l_wrist']] = False                          # never seen
    for points in frames[:10]:                             # fewer than num_frames
        estimator.update(points, tracked)
    fitted = estimator.skeleton(default)
    lengths = fitted.bone_lengths
    # Never measured: the default's length. Measured 10 times: the provisional median.
    assert lengths[J['l_wrist']] == pytest.approx(default.bone_lengths[J['l_wrist']])
    assert lengths[J['r_wrist']] == pytest.approx(person.bone_lengths[J['r_wrist']], abs=1e-9)
    assert np.all(np.isnan(estimator.lengths[CHILDREN]))   # nothing frozen yet
    assert estimator.provisional_lengths[J['r_wrist']] == pytest.approx(
        person.bone_lengths[J['r_wrist']])
    # With nothing measured at all, the skeleton is the default.
    blank = BoneLengthEstimator().skeleton(default)
    assert np.allclose(blank.offsets, default.offsets)
    assert blank.pelvis_height == pytest.approx(default.pelvis_height)
    estimator.reset()
    assert np.all(estimator.sample_counts == 0)


def test_bad_input():
    with pytest.raises(StereoMocapError, match='num_frames'):
        BoneLengthEstimator(num_frames=0)
    estimator = BoneLengthEstimator()
    with pytest.raises(StereoMocapError, match=r'\(16, 3\)'):
        estimator.update(np.zeros((16, 2)), ALL)
    with pytest.raises(StereoMocapError, match='tracked'):
        estimator.update(np.zeros((16, 3)), ALL[:3])
