"""Marker detection and the per-camera pyramidal LK tracker, on the synthetic stereo scene.

Ground truth is the scene's projected marker centres (``frame.truth.pixels_left``); all
tolerances are in pixels.
"""

import time

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.detection import Detections, DetectorConfig, detect_markers
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker, TrackerConfig
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation

TRACKED, PREDICTED, LOST = TrackState.TRACKED, TrackState.PREDICTED, TrackState.LOST
R_WRIST, L_WRIST = JOINT_INDEX['r_wrist'], JOINT_INDEX['l_wrist']
# Markers closer than this (centre to centre, px) share a centroid window: not "isolated".
ISOLATION_PX = 14.0


def _render(motion: str, frames, **config) -> list:
    render = config.pop('render', RenderOptions())
    scene = SyntheticStereoScene(SceneConfig(motion=motion, render=render, **config))
    return [scene.frame(i) for i in frames]


@pytest.fixture(scope='module')
def walk():
    return _render('walk', range(90), duration_s=3.0)


@pytest.fixture(scope='module')
def arm_wave():
    return _render('arm_wave', range(90), duration_s=3.0, fps=30.0)


@pytest.fixture(scope='module')
def turn():
    # Frames 25-70 of a turn: the left arm and hip pass behind the body and come back.
    return _render('turn', range(25, 71), duration_s=2.5)


def _views(frame):
    truth = frame.truth
    return ((frame.left_image, truth.pixels_left, truth.visible_fraction_left),
            (frame.right_image, truth.pixels_right, truth.visible_fraction_right))


def _isolated(pixels: np.ndarray, visible_fraction: np.ndarray) -> np.ndarray:
    distance = np.linalg.norm(pixels[:, None] - pixels[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    return (visible_fraction > 0.999) & (distance.min(axis=1) > ISOLATION_PX)


def _detection_errors(frames) -> np.ndarray:
    """Centroid error of every isolated, fully visible marker; fails on a miss or a spurious."""
    errors = []
    for frame in frames:
        for image, pixels, visible_fraction in _views(frame):
            found = detect_markers(image)
            distance = np.linalg.norm(pixels[:, None] - found.centres[None], axis=2)
            # Every detection is a marker (at least partly seen), none is a speck.
            near = distance.min(axis=0)
            assert np.all(near < 3.0), f'spurious detections at {found.centres[near >= 3.0]}'
            isolated = _isolated(pixels, visible_fraction)
            assert isolated.sum() >= 8
            errors.extend(distance[isolated].min(axis=1))
    return np.array(errors)


def _labels(pixels: np.ndarray, visible: np.ndarray) -> MarkerHints:
    """TRACKED hints at the true positions of the visible joints (initial labelling)."""
    return MarkerHints(np.where(visible[:, None], pixels, np.nan),
                       np.where(visible, TRACKED, LOST).astype(np.uint8))


def _predictions(pixels: np.ndarray, which: np.ndarray, offset=(2.0, -2.0)) -> MarkerHints:
    """PREDICTED hints near the true positions of the joints in ``which``."""
    return MarkerHints(np.where(which[:, None], pixels + np.asarray(offset), np.nan),
                       np.where(which, PREDICTED, LOST).astype(np.uint8))


def _assert_no_shared_blob(obs: ViewObservation):
    tracked = obs.positions[obs.tracked]
    if len(tracked) > 1:
        distance = np.linalg.norm(tracked[:, None] - tracked[None], axis=2)
        np.fill_diagonal(distance, np.inf)
        assert distance.min() > 1.0, 'two joints share a blob'


def _swapped(obs: ViewObservation, pixels: np.ndarray) -> np.ndarray:
    """(16,) bool: TRACKED joints whose position is nearer another joint's true marker."""
    distance = np.linalg.norm(obs.positions[:, None] - pixels[None], axis=2)
    nearest = np.argmin(np.where(np.isfinite(distance), distance, np.inf), axis=1)
    return obs.tracked & (nearest != np.arange(NUM_JOINTS))


def _blank(image: np.ndarray, centre: np.ndarray, radius: float = 7.0) -> np.ndarray:
    """A copy of ``image`` with the marker at ``centre`` painted over with its surround."""
    out = image.copy()
    rows, cols = np.mgrid[:image.shape[0], :image.shape[1]]
    distance = np.hypot(cols - centre[0], rows - centre[1])
    ring = image[(distance > radius + 1) & (distance < radius + 3)]
    out[distance <= radius] = np.median(ring)
    return out


# --- detection -------------------------------------------------------------------------------

def test_detection_is_unbiased_without_noise(walk, arm_wave):
    frames = walk[::9] + arm_wave[::9]
    errors = _detection_errors(frames)
    assert errors.max() < 0.1, f'max centroid error {errors.max():.3f} px'
    assert errors.mean() < 0.03


def test_detection_with_blur():
    frames = _render('walk', range(0, 90, 9), duration_s=3.0,
                     render=RenderOptions(blur_sigma_px=1.0))
    errors = _detection_errors(frames)
    assert errors.max() < 0.1, f'max centroid error {errors.max():.3f} px'


def test_detection_with_noise_and_blur():
    frames = _render('arm_wave', range(0, 90, 9), duration_s=3.0,
                     render=RenderOptions(noise_sigma=5.0, blur_sigma_px=1.0))
    errors = _detection_errors(frames)
    assert errors.max() < 0.3, f'max centroid error {errors.max():.3f} px'
    assert errors.mean() < 0.08


def test_detection_rejects_specks_but_keeps_round_blobs(walk):
    image = walk[0].left_image
    clean = detect_markers(image)
    assert len(clean) == NUM_JOINTS
    dirty = image.copy()
    dirty[20, 20] = dirty[40, 60] = dirty[300, 30] = 255        # single hot pixels
    dirty[60:62, 30:32] = 255                                  # 2 x 2 speck (area 4)
    dirty[100:102, 20:34] = 255                                # 2 x 14 bar
    dirty[140:150, 40:43] = 255                                # 3 x 10 bar
    for k in range(20):                                        # a thin diagonal scratch
        dirty[200 + k, 20 + k] = 255
    dirty[400:430, 40:70] = 255                                # a 30 x 30 lamp (area 900)
    found = detect_markers(dirty)
    assert len(found) == len(clean)
    np.testing.assert_allclose(found.centres, clean.centres, atol=1e-9)
    # A round blob of the same brightness in the same empty region is kept.
    rows, cols = np.mgrid[:image.shape[0], :image.shape[1]]
    dirty[np.hypot(cols - 80.3, rows - 250.6) <= 4.2] = 255
    found = detect_markers(dirty)
    assert len(found) == len(clean) + 1
    assert np.min(np.linalg.norm(found.centres - [80.3, 250.6], axis=1)) < 0.2


def test_detection_outputs_and_empty_image(walk):
    found = detect_markers(walk[0].left_image)
    assert isinstance(found, Detections)
    assert found.centres.shape == (NUM_JOINTS, 2) and found.centres.dtype == np.float64
    assert found.areas.shape == found.roundness.shape == found.peak.shape == (NUM_JOINTS,)
    assert np.all(found.roundness > 0.8) and np.all(found.peak == 255)
    # A 2.5 cm marker at ~3 m with f = 500 px is ~4.2 px in radius: ~55 px^2.
    assert np.all((found.areas > 35) & (found.areas < 80))
    assert len(detect_markers(np.full((48, 64), 16, dtype=np.uint8))) == 0


def test_local_threshold_mode_finds_the_markers(walk):
    frame = walk[0]
    found = detect_markers(frame.left_image, DetectorConfig(threshold_mode='local'))
    distance = np.linalg.norm(frame.truth.pixels_left[:, None] - found.centres[None], axis=2)
    assert len(found) == NUM_JOINTS and distance.min(axis=1).max() < 0.1


@pytest.mark.parametrize('bad', [np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64)),
                                 np.zeros(64, np.uint8), [[0, 1], [2, 3]]])
def test_detection_rejects_bad_images(bad):
    with pytest.raises(StereoMocapError, match='image must'):
        detect_markers(bad)


@pytest.mark.parametrize('kwargs, name', [
    ({'threshold_mode': 'otsu'}, 'threshold_mode'),
    ({'threshold': 300}, 'threshold'),
    ({'min_area_px': 0}, 'min_area_px'),
    ({'min_area_px': 50, 'max_area_px': 10}, 'max_area_px'),
    ({'min_roundness': 1.5}, 'min_roundness'),
    ({'local_window_px': 30}, 'local_window_px'),
    ({'pre_blur_sigma_px': -1.0}, 'pre_blur_sigma_px'),
    ({'centroid_margin_px': float('nan')}, 'centroid_margin_px'),
])
def test_detector_config_validation(kwargs, name):
    with pytest.raises(StereoMocapError, match=name):
        DetectorConfig(**kwargs)


# --- tracking --------------------------------------------------------------------------------

def test_walk_is_tracked_exactly_after_labelling(walk):
    for view in (0, 1):
        tracker = MarkerTracker()
        first_image, first_pixels, first_fraction = _views(walk[0])[view]
        obs = tracker.update(first_image, _labels(first_pixels, first_fraction > 0.5))
        assert np.all(obs.tracked)
        for frame in walk[1:]:
            image, pixels, fraction = _views(frame)[view]
            obs = tracker.update(image)
            visible = fraction > 0.5
            assert np.all(obs.tracked[visible]), f'frame {frame.truth.frame_index} lost'
            error = np.linalg.norm(obs.positions - pixels, axis=1)
            assert error[visible].max() < 0.5, f'frame {frame.truth.frame_index}'
            assert not np.any(_swapped(obs, pixels))
            _assert_no_shared_blob(obs)
            # errors: how far the snap moved each LK track; all blobs are claimed.
            assert np.all(obs.errors[obs.tracked] < 0.5)
            assert obs.blobs.shape == (0, 2)


def _wrist_track(frames, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Right-wrist state and error per frame, labelled in frame 0 then left to LK alone."""
    tracker = MarkerTracker(TrackerConfig(pyramid_levels=levels))
    first = frames[0].truth
    tracker.update(frames[0].left_image, _labels(first.pixels_left, first.visible_left))
    states, errors = [], []
    for frame in frames[1:]:
        obs = tracker.update(frame.left_image)
        states.append(obs.states[R_WRIST])
        errors.append(np.linalg.norm(obs.positions[R_WRIST] - frame.truth.pixels_left[R_WRIST]))
    return np.array(states), np.array(errors)


def test_pyramid_follows_a_fast_swing_that_single_level_lk_loses(arm_wave):
    speed = np.linalg.norm(np.diff([f.truth.pixels_left[R_WRIST] for f in arm_wave], axis=0),
                           axis=1)
    assert speed.max() > 35.0     # px/frame at 30 fps: far beyond a 15 px LK window
    assert TrackerConfig(pyramid_levels=1).max_level == 0
    assert TrackerConfig().max_level == 3

    states, errors = _wrist_track(arm_wave, levels=1)
    lost_or_wrong = (states != TRACKED) | (errors > 1.0)
    assert np.any(lost_or_wrong), 'single-level LK kept a 35+ px/frame wrist'

    states, errors = _wrist_track(arm_wave, levels=4)
    assert np.all(states == TRACKED), f'pyramid lost the wrist at {np.flatnonzero(states != 1)}'
    assert errors.max() < 0.5


def test_hidden_markers_are_reacquired_from_predictions(turn):
    tracker = MarkerTracker()
    first = turn[0].truth
    obs = tracker.update(turn[0].left_image, _labels(first.pixels_left, first.visible_left))
    states = [obs.states]
    for frame in turn[1:]:
        # As the reconstruction would: predictions for the joints the tracker lost.
        obs = tracker.update(frame.left_image,
                             _predictions(frame.truth.pixels_left, ~obs.tracked))
        states.append(obs.states)
        assert not np.any(_swapped(obs, frame.truth.pixels_left))
        _assert_no_shared_blob(obs)
        error = np.linalg.norm(obs.positions - frame.truth.pixels_left, axis=1)
        assert np.all(error[obs.tracked & frame.truth.visible_left] < 2.5)
    states = np.array(states)
    fraction = np.array([f.truth.visible_fraction_left for f in turn])
    events = 0
    for joint in range(NUM_JOINTS):
        hidden = np.flatnonzero(fraction[:, joint] == 0.0)
        if hidden.size == 0:
            continue
        # While fully hidden it is not TRACKED (the hint keeps it PREDICTED).
        assert np.all(states[hidden[hidden > 0], joint] == PREDICTED)
        # Partly hidden blobs are refused on purpose (their centroids are biased), so a
        # marker counts as back once it is fully in view.
        back = np.flatnonzero((np.arange(len(turn)) > hidden[-1]) & (fraction[:, joint] > 0.95))
        if back.size == 0:
            continue
        events += 1
        assert np.any(states[back[0]:back[0] + 2, joint] == TRACKED), (
            f'joint {joint} reappeared in frame {back[0]} but was not re-acquired')
    assert events >= 4       # l_shoulder, l_elbow, l_wrist, l_hip at least


def test_blanked_marker_predicts_times_out_and_is_reacquired(walk):
    config = TrackerConfig(predicted_timeout_frames=3)
    tracker = MarkerTracker(config)
    first = walk[0].truth
    tracker.update(walk[0].left_image, _labels(first.pixels_left, first.visible_left))
    for frame in walk[1:10]:
        tracker.update(frame.left_image)
    # Frames 10-17: the left wrist's marker is painted over; no hints.
    seen = []
    for frame in walk[10:18]:
        obs = tracker.update(_blank(frame.left_image, frame.truth.pixels_left[L_WRIST]))
        seen.append((obs.states[L_WRIST], obs.positions[L_WRIST].copy()))
        assert np.all(obs.tracked[np.arange(NUM_JOINTS) != L_WRIST])
    assert [state for state, _ in seen[:3]] == [PREDICTED] * 3
    for _, position in seen[:3]:
        assert np.linalg.norm(position - walk[10].truth.pixels_left[L_WRIST]) < 5.0
    assert all(state == LOST and np.all(np.isnan(position)) for state, position in seen[3:])
    # Back in frame 18: without a hint the tracker does not guess whose blob it is...
    obs = tracker.update(walk[18].left_image)
    assert obs.states[L_WRIST] == LOST
    assert len(obs.blobs) == 1
    # ...and with a prediction near it, the neighbourhood search takes it back at once.
    which = np.arange(NUM_JOINTS) == L_WRIST
    obs = tracker.update(walk[19].left_image, _predictions(walk[19].truth.pixels_left, which,
                                                           offset=(5.0, 4.0)))
    assert obs.states[L_WRIST] == TRACKED and len(obs.blobs) == 0
    assert np.linalg.norm(obs.positions[L_WRIST] - walk[19].truth.pixels_left[L_WRIST]) < 0.5
    assert obs.errors[L_WRIST] == pytest.approx(np.hypot(5.0, 4.0), abs=0.5)


def test_prediction_hint_keeps_a_hidden_joint_predicted_at_the_hint(walk):
    tracker = MarkerTracker()
    first = walk[0].truth
    tracker.update(walk[0].left_image, _labels(first.pixels_left, first.visible_left))
    frame = walk[1]
    hint = _predictions(frame.truth.pixels_left, np.arange(NUM_JOINTS) == L_WRIST,
                        offset=(30.0, 0.0))     # far outside the search radius
    obs = tracker.update(_blank(frame.left_image, frame.truth.pixels_left[L_WRIST]), hint)
    assert obs.states[L_WRIST] == PREDICTED
    np.testing.assert_allclose(obs.positions[L_WRIST], hint.positions[L_WRIST])


def test_labels_correct_a_swap_and_blobs_are_never_shared(walk):
    tracker = MarkerTracker()
    first = walk[0].truth
    tracker.update(walk[0].left_image, _labels(first.pixels_left, first.visible_left))
    truth = walk[1].truth.pixels_left
    swapped = truth.copy()
    swapped[[L_WRIST, R_WRIST]] = truth[[R_WRIST, L_WRIST]]
    obs = tracker.update(walk[1].left_image, MarkerHints(swapped, np.full(16, TRACKED, np.uint8)))
    np.testing.assert_allclose(obs.positions[[L_WRIST, R_WRIST]], truth[[R_WRIST, L_WRIST]],
                               atol=0.1)
    # The labels stick: LK follows the swapped identities...
    obs = tracker.update(walk[2].left_image)
    assert list(np.flatnonzero(_swapped(obs, walk[2].truth.pixels_left))) == [R_WRIST, L_WRIST]
    # ...until a correction swaps them back.
    obs = tracker.update(walk[3].left_image, _labels(walk[3].truth.pixels_left,
                                                     np.ones(16, dtype=bool)))
    assert not np.any(_swapped(obs, walk[3].truth.pixels_left)) and np.all(obs.tracked)
    # Two labels on one marker: one joint gets it, the other does not share it.
    both = walk[4].truth.pixels_left.copy()
    both[R_WRIST] = both[L_WRIST] + 0.5
    obs = tracker.update(walk[4].left_image, MarkerHints(both, np.full(16, TRACKED, np.uint8)))
    _assert_no_shared_blob(obs)
    assert obs.states[L_WRIST] == TRACKED and obs.states[R_WRIST] == PREDICTED
    assert len(obs.blobs) == 1      # the right wrist's own marker, unclaimed


def test_tracker_keeps_its_own_copy_of_the_previous_image(walk):
    tracker = MarkerTracker()
    buffer = walk[0].left_image.copy()
    first = walk[0].truth
    tracker.update(buffer, _labels(first.pixels_left, first.visible_left))
    buffer[:] = 0      # a driver reusing its buffer for the next capture
    obs = tracker.update(walk[1].left_image)
    assert np.all(obs.tracked)


def test_bad_input_is_refused_and_leaves_the_state_intact(walk):
    tracker = MarkerTracker()
    first = walk[0].truth
    tracker.update(walk[0].left_image, _labels(first.pixels_left, first.visible_left))
    assert tracker.image_shape == (480, 640)
    with pytest.raises(StereoMocapError, match='2-D'):
        tracker.update(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(StereoMocapError, match='uint8'):
        tracker.update(walk[1].left_image.astype(np.float32))
    with pytest.raises(StereoMocapError, match='size changed'):
        tracker.update(np.zeros((240, 320), np.uint8))
    with pytest.raises(StereoMocapError, match='MarkerHints'):
        tracker.update(walk[1].left_image, hints=np.zeros((16, 2)))
    obs = tracker.update(walk[1].left_image)
    assert np.all(obs.tracked)
    error = np.linalg.norm(obs.positions - walk[1].truth.pixels_left, axis=1)
    assert error.max() < 0.5
    # reset() forgets the stream, so a new image size is accepted.
    tracker.reset()
    obs = tracker.update(np.zeros((240, 320), np.uint8))
    assert np.all(obs.states == LOST) and tracker.image_shape == (240, 320)


@pytest.mark.parametrize('kwargs, name', [
    ({'window_px': 16}, 'window_px'),
    ({'window_px': 3}, 'window_px'),
    ({'pyramid_levels': 0}, 'pyramid_levels'),
    ({'pyramid_levels': 2.5}, 'pyramid_levels'),
    ({'fb_max_error_px': 0.0}, 'fb_max_error_px'),
    ({'snap_radius_px': -1.0}, 'snap_radius_px'),
    ({'search_radius_px': float('inf')}, 'search_radius_px'),
    ({'predicted_timeout_frames': -1}, 'predicted_timeout_frames'),
    ({'lk_floor': 255}, 'lk_floor'),
    ({'predict_motion': 'yes'}, 'predict_motion'),
    ({'detector': {'threshold': 100}}, 'detector'),
])
def test_tracker_config_validation(kwargs, name):
    with pytest.raises(StereoMocapError, match=name):
        TrackerConfig(**kwargs)


def test_per_frame_cost(walk):
    """Detection and a full tracker update for 16 markers at 640 x 480 (printed with -s)."""
    images = [frame.left_image for frame in walk[:30]]
    detect_markers(images[0])
    start = time.perf_counter()
    for image in images:
        detect_markers(image)
    detect_ms = (time.perf_counter() - start) / len(images) * 1e3
    tracker = MarkerTracker()
    first = walk[0].truth
    tracker.update(images[0], _labels(first.pixels_left, first.visible_left))
    start = time.perf_counter()
    for image in images[1:]:
        obs = tracker.update(image)
    update_ms = (time.perf_counter() - start) / (len(images) - 1) * 1e3
    assert np.all(obs.tracked)
    print(f'\ndetect_markers: {detect_ms:.2f} ms/frame; MarkerTracker.update (16 markers, '
          f'640 x 480, {TrackerConfig().pyramid_levels} levels): {update_ms:.2f} ms/frame')
    # Generous bounds: they catch an accidental per-pixel Python loop, not a busy machine.
    assert detect_ms < 20.0 and update_ms < 50.0


def test_a_late_hint_is_carried_to_the_image_with_its_velocity(arm_wave):
    # Labels computed at frame 0's stamp, with the markers' true image velocity: used for
    # frame 2 (two frames late), they land on frame 2's markers only once carried forward.
    frame0, frame2 = arm_wave[0].truth, arm_wave[2].truth
    velocity = (frame2.pixels_left - frame0.pixels_left) / (frame2.stamp_s - frame0.stamp_s)
    visible = frame0.visible_left & frame2.visible_left
    hints = MarkerHints(np.where(visible[:, None], frame0.pixels_left, np.nan),
                        np.where(visible, TRACKED, LOST).astype(np.uint8), frame0.stamp_s,
                        velocity)
    config = TrackerConfig(search_radius_px=2.0)
    obs = MarkerTracker(config).update(arm_wave[2].left_image, hints, frame2.stamp_s)
    moving = visible & (np.linalg.norm(frame2.pixels_left - frame0.pixels_left, axis=1) > 4.0)
    assert moving.sum() >= 2
    assert np.all(obs.states[visible] == TRACKED)
    np.testing.assert_allclose(obs.positions[visible], frame2.pixels_left[visible], atol=0.2)
    # Without the image's stamp the hint is used where it is: the moving joints miss.
    plain = MarkerTracker(config).update(arm_wave[2].left_image, hints)
    assert np.all(plain.states[moving] != TRACKED)


def test_a_hint_older_than_hint_max_age_is_ignored_and_counted(walk):
    truth = walk[0].truth
    hints = MarkerHints(np.where(truth.visible_left[:, None], truth.pixels_left, np.nan),
                        np.where(truth.visible_left, TRACKED, LOST).astype(np.uint8),
                        truth.stamp_s - 0.2)
    tracker = MarkerTracker(TrackerConfig(hint_max_age_s=0.1))
    obs = tracker.update(walk[0].left_image, hints, truth.stamp_s)
    assert not np.any(obs.tracked) and tracker.stale_hints == 1
    obs = MarkerTracker(TrackerConfig(hint_max_age_s=0.25)).update(walk[0].left_image, hints,
                                                                   truth.stamp_s)
    assert np.all(obs.states[truth.visible_left] == TRACKED)
    with pytest.raises(StereoMocapError, match='hint_max_age_s'):
        TrackerConfig(hint_max_age_s=-0.1)
