"""3D occlusion prediction against the procedural motions' exact ground truth."""

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene.motions import MOTIONS, make_motion
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.prediction import (
    ConstantVelocityKalmanPredictor,
    OcclusionPredictor,
    RootRelativePredictor,
    WeightedHistoryPredictor,
    make_predictor,
    track_states,
)

FPS = 30.0
GAPS = (3, 10, 20)
WARM_UP = 20          # measured frames between two gaps
NAMES = ('weighted', 'kalman')
TORSO = [JOINT_INDEX[n] for n in ('pelvis', 'chest', 'neck', 'head', 'r_shoulder', 'l_shoulder',
                                  'r_hip', 'l_hip')]
ALL = np.ones(NUM_JOINTS, dtype=bool)
NONE = np.zeros(NUM_JOINTS, dtype=bool)


@pytest.fixture(scope='module')
def clips():
    skeleton = Skeleton.from_height(1.75)
    return {name: make_motion(name, skeleton, FPS, 4.0, seed=1).joint_positions
            for name in MOTIONS}


def gap_errors(predictor, truth, gap, keep_root=False):
    """(n_gaps, 16) metres: errors at the last frame of each occlusion gap.

    The sequence alternates WARM_UP measured frames with ``gap`` frames in which every joint
    (or every joint but the root) is hidden; the filters are per joint, so hiding all at
    once equals hiding each on its own.
    """
    period = WARM_UP + gap
    errors = []
    for frame, points in enumerate(truth):
        stamp = frame / FPS
        phase = frame % period
        measured = ALL.copy()
        if phase >= WARM_UP:
            measured[1 if keep_root else 0:] = False
            if phase == period - 1:
                errors.append(np.linalg.norm(predictor.predict(stamp) - points, axis=1))
        predictor.update(stamp, points, measured)
    return np.array(errors)


@pytest.mark.parametrize('name', NAMES)
def test_error_grows_with_gap_length(clips, name):
    # Measured (cm, mean over motions and joints at the gap's last frame), weighted/kalman:
    # 3 frames 4.1/3.3, 10 frames 19.1/17.8, 20 frames 48.5/51.4.
    means = []
    for gap in GAPS:
        per_motion = [gap_errors(make_predictor(name), truth, gap).mean()
                      for truth in clips.values()]
        means.append(np.mean(per_motion))
    assert means[0] < means[1] < means[2], means
    assert means[0] < 0.06 and means[1] < 0.25, means
    for motion, truth in clips.items():
        short, long = (gap_errors(make_predictor(name), truth, g).mean() for g in (3, 20))
        assert short < long, (motion, short, long)


def test_kalman_ten_frame_gap_on_walk(clips):
    errors = gap_errors(make_predictor('kalman'), clips['walk'], 10)
    # Measured: 14.1 cm mean over all joints (the feet and hands swing through a third of a
    # stride in 0.33 s, which no constant-velocity model follows), 5.7 cm over the trunk.
    assert errors.mean() < 0.17
    assert errors[:, TORSO].mean() < 0.07
    # Holding the velocity for at most 0.1 s helps the swinging limbs: measured 11.9 cm.
    capped = gap_errors(make_predictor('kalman', max_extrapolation_s=0.1), clips['walk'], 10)
    assert capped.mean() < 0.14
    assert capped.mean() < errors.mean()


def test_root_relative_prediction_helps_while_the_pelvis_is_seen(clips):
    # A walk across the view: the body moves on while a hidden limb swings about it.
    truth = clips['walk_across']
    plain = gap_errors(make_predictor('kalman', max_extrapolation_s=0.1), truth, 10, True)
    relative = gap_errors(make_predictor('kalman', root_relative=True, max_extrapolation_s=0.1),
                          truth, 10, True)
    # Measured: 20.0 cm (the hold leaves the limbs behind the walking body) vs 7.2 cm.
    assert relative[:, 1:].mean() < 0.10
    assert relative[:, 1:].mean() < 0.5 * plain[:, 1:].mean()
    assert relative[:, 0].max() < 0.003     # the root, seen until the frame before


@pytest.mark.parametrize('name', NAMES + ('relative',))
def test_constant_velocity_trajectory_is_predicted_exactly(name):
    rng = np.random.default_rng(3)
    start = rng.uniform(-1.0, 1.0, (NUM_JOINTS, 3))
    velocity = rng.uniform(-2.0, 2.0, (NUM_JOINTS, 3))       # m/s
    stamps = np.cumsum(rng.uniform(0.02, 0.05, 40))           # uneven steps, s
    predictor = (make_predictor('kalman', root_relative=True) if name == 'relative'
                 else make_predictor(name))
    for stamp in stamps:
        predictor.update(stamp, start + velocity * stamp, ALL)
    for gap in (1.0 / FPS, 10.0 / FPS, 20.0 / FPS, 2.0):
        stamp = stamps[-1] + gap
        assert np.allclose(predictor.predict(stamp), start + velocity * stamp, atol=1e-9)


@pytest.mark.parametrize('name', NAMES)
def test_non_finite_input_is_rejected_and_does_not_poison(name):
    predictor, clean = make_predictor(name), make_predictor(name)
    truth = make_motion('walk', Skeleton.from_height(1.75), FPS, 1.0).joint_positions
    bad_frame, head, elbow = 15, JOINT_INDEX['head'], JOINT_INDEX['r_elbow']
    for frame, points in enumerate(truth):
        stamp = frame / FPS
        measured = ALL.copy()
        clean_measured = ALL.copy()
        if frame == bad_frame:
            points = points.copy()
            points[head] = np.nan
            points[elbow, 1] = np.inf
            clean_measured[[head, elbow]] = False
        report = predictor.update(stamp, points, measured)
        clean.update(stamp, points, clean_measured)
        if frame == bad_frame:
            assert np.flatnonzero(report.rejected).tolist() == [head, elbow]
            assert not report.used[[head, elbow]].any() and report.used.sum() == NUM_JOINTS - 2
            assert 'head' in report.problems[0] and 'r_elbow' in report.problems[0]
            assert predictor.time_since_measured(stamp)[head] == pytest.approx(1.0 / FPS)
        else:
            assert not report.rejected.any() and not report.problems
    stamp = truth.shape[0] / FPS
    assert np.all(np.isfinite(predictor.predict(stamp)))
    # Exactly as if the bad rows had been flagged unmeasured.
    assert np.allclose(predictor.predict(stamp), clean.predict(stamp), atol=1e-12)


@pytest.mark.parametrize('name', NAMES)
def test_stamps_must_increase(name):
    predictor = make_predictor(name)
    points = np.zeros((NUM_JOINTS, 3))
    predictor.update(1.0, points, ALL)
    with pytest.raises(StereoMocapError, match='stamps must increase'):
        predictor.update(1.0, points, ALL)
    with pytest.raises(StereoMocapError, match='stamps must increase'):
        predictor.update(0.5, points, ALL)
    with pytest.raises(StereoMocapError, match='before the latest update'):
        predictor.predict(0.9)
    with pytest.raises(StereoMocapError, match='finite'):
        predictor.update(np.nan, points, ALL)
    predictor.reset()                         # e.g. a bag looping back in time
    predictor.update(0.5, points, ALL)
    assert predictor.last_stamp_s == 0.5


@pytest.mark.parametrize('name', NAMES)
def test_never_seen_joints_and_ages(name):
    predictor = make_predictor(name)
    assert isinstance(predictor, OcclusionPredictor)
    assert np.all(np.isnan(predictor.predict(0.0)))
    measured = ALL.copy()
    measured[JOINT_INDEX['l_wrist']] = False
    points = np.ones((NUM_JOINTS, 3))
    points[JOINT_INDEX['l_wrist']] = np.nan              # unmeasured rows may be NaN
    predictor.update(0.0, points, measured)
    predictor.update(0.1, points, NONE)
    prediction = predictor.predict(0.2)
    assert np.all(np.isnan(prediction[JOINT_INDEX['l_wrist']]))
    assert np.allclose(np.delete(prediction, JOINT_INDEX['l_wrist'], axis=0), 1.0)
    age = predictor.time_since_measured(0.2)
    assert np.isinf(age[JOINT_INDEX['l_wrist']]) and np.allclose(np.delete(age, 9), 0.2)
    states = track_states(age, timeout_s=0.15)
    assert np.all(states == TrackState.LOST)
    states = track_states(predictor.time_since_measured(0.1), timeout_s=0.15)
    assert states[0] == TrackState.PREDICTED and states[JOINT_INDEX['l_wrist']] == TrackState.LOST
    predictor.update(0.3, points, measured)
    assert track_states(predictor.time_since_measured(0.3), 0.15)[0] == TrackState.TRACKED
    predictor.reset()
    assert np.all(np.isnan(predictor.predict(1.0)))


def test_bad_shapes_and_names():
    predictor = make_predictor('weighted')
    with pytest.raises(StereoMocapError, match=r'\(16, 3\)'):
        predictor.update(0.0, np.zeros((15, 3)), ALL)
    with pytest.raises(StereoMocapError, match='bool'):
        predictor.update(0.0, np.zeros((16, 3)), np.ones(16))
    with pytest.raises(StereoMocapError, match='unknown predictor'):
        make_predictor('particle')
    with pytest.raises(StereoMocapError, match='bad parameters'):
        make_predictor('kalman', weights=(1.0,))
    with pytest.raises(StereoMocapError, match='weights'):
        WeightedHistoryPredictor(weights=(0.5, -0.5))
    with pytest.raises(StereoMocapError, match='process_noise'):
        ConstantVelocityKalmanPredictor(process_noise=0.0)
    assert isinstance(make_predictor('kalman', root_relative=True), RootRelativePredictor)


def test_weighted_predictor_is_the_papers_formula_on_even_steps():
    weights = (0.5, 0.3, 0.2)
    predictor = WeightedHistoryPredictor(weights=weights)
    rng = np.random.default_rng(0)
    history = rng.normal(size=(5, NUM_JOINTS, 3))            # p(t-4) .. p(t)
    for k, points in enumerate(history):
        predictor.update(k / FPS, points, ALL)
    # p_hat(t+1) = p(t) + sum_k w_k (p(t-k+1) - p(t-k)), newest step first.
    steps = history[:0:-1] - history[-2::-1]                 # (4, 16, 3), newest first
    expected = history[-1] + np.einsum('k,kij->ij', weights, steps[:3])
    assert np.allclose(predictor.predict(5 / FPS), expected, atol=1e-12)
    # A step longer than max_step_s (the joint was hidden) restarts that joint's history.
    later = history[-1] + 1.0
    predictor.update(2.0, later, ALL)
    assert np.allclose(predictor.predict(2.5), later)


def test_kalman_uncertainty_grows_while_hidden():
    predictor = ConstantVelocityKalmanPredictor(measurement_noise=0.005)
    truth = make_motion('turn', Skeleton.from_height(1.75), FPS, 1.0).joint_positions
    for frame, points in enumerate(truth):
        predictor.update(frame / FPS, points, ALL)
    last = (truth.shape[0] - 1) / FPS
    now, later = predictor.position_std(last), predictor.position_std(last + 10 / FPS)
    assert np.all(now < 0.005) and np.all(later > 2 * now)
    assert np.all(np.isnan(ConstantVelocityKalmanPredictor().position_std(0.0)))
