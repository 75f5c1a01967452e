"""The benchmark's coverage, per-state MPJPE, all-LOST runs and timing columns, by hand."""

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.evaluation import SequenceRun, after_frame, score
from stereo_mocap.core.metrics import (
    coverage_pct,
    longest_all_lost_run,
    longest_run,
    mean_error_mm,
)
from stereo_mocap.core.states import TrackState

T, P, L = TrackState.TRACKED, TrackState.PREDICTED, TrackState.LOST


def test_longest_runs():
    assert longest_run(np.array([], dtype=bool)) == 0
    assert longest_run([False, False]) == 0
    assert longest_run([True, False, True, True, True, False, True, True]) == 3
    assert longest_run([True] * 5) == 5
    states = np.full((10, 16), T, dtype=np.uint8)
    states[2:4] = L                    # 2 frames all LOST
    states[5:9] = L                    # 4 frames, but one joint is still PREDICTED in frame 6
    states[6, 3] = P
    assert longest_all_lost_run(states) == 2
    states[6, 3] = L
    assert longest_all_lost_run(states) == 4
    assert longest_all_lost_run(np.zeros((0, 16))) == 0


def test_coverage_and_errors_by_state():
    states = np.array([[T, P, L, T], [L, L, P, T]], dtype=np.uint8)
    points = np.zeros((2, 4, 3))
    points[1, 2] = np.nan              # PREDICTED but without a position: no estimate
    assert coverage_pct(points, states) == pytest.approx(100.0 * 4 / 8)
    errors = np.array([[1.0, 10.0, 99.0, 3.0], [99.0, 99.0, np.nan, 5.0]])
    assert mean_error_mm(errors, states, T) == pytest.approx(3.0)
    assert mean_error_mm(errors, states, P) == pytest.approx(10.0)
    assert np.isnan(mean_error_mm(errors, np.full_like(states, L), P))


def test_score_reports_the_new_columns():
    frames = 6
    truth = np.zeros((frames, 16, 3))
    points = truth.copy()
    states = np.full((frames, 16), T, dtype=np.uint8)
    points[:, :8, 0] = 0.002           # TRACKED joints 2 mm off
    states[:, 8:] = P
    points[:, 8:, 0] = 0.010           # PREDICTED joints 10 mm off
    states[2:5] = L                    # three frames with everything lost
    points[2:5] = np.nan
    rotations = np.broadcast_to(np.eye(3), (frames, 16, 3, 3)).copy()
    run = SequenceRun(truth, rotations, np.ones((frames, 16), dtype=bool), points, states,
                      rotations, np.zeros((frames, 21)),
                      np.array([0.010, 0.012, 0.011, 0.013, 0.010, 0.050]), (),
                      Skeleton.from_height(1.75), fps=30.0)
    s = score(run)
    assert s.coverage_pct == pytest.approx(50.0)
    assert s.mpjpe_tracked_mm == pytest.approx(2.0)
    assert s.mpjpe_predicted_mm == pytest.approx(10.0)
    assert s.mpjpe_mean_mm == pytest.approx(6.0)
    assert s.longest_all_lost_frames == 3 and s.longest_all_lost_s == pytest.approx(0.1)
    assert s.ms_per_frame_median == pytest.approx(11.5)
    assert s.ms_per_frame_p99 == pytest.approx(np.percentile(
        [10.0, 12.0, 11.0, 13.0, 10.0, 50.0], 99))
    assert s.swaps == 0
    # Without a frame rate the run length is still counted; its duration is unknown.
    unknown = score(SequenceRun(*[getattr(run, f) for f in (
        'truth_points', 'truth_rotations', 'truth_visible', 'points', 'states', 'rotations',
        'dof_positions', 'seconds_per_frame', 'warnings', 'skeleton')]))
    assert unknown.longest_all_lost_frames == 3 and np.isnan(unknown.longest_all_lost_s)


def test_after_frame_cuts_at_a_scene_frame_not_a_row():
    # Frames 2-4 never arrived: row 2 is scene frame 5.
    indices = np.array([0, 1, 5, 6])
    frames = len(indices)
    truth = np.zeros((frames, 16, 3))
    rotations = np.broadcast_to(np.eye(3), (frames, 16, 3, 3)).copy()
    states = np.full((frames, 16), T, dtype=np.uint8)
    run = SequenceRun(truth, rotations, np.ones((frames, 16), dtype=bool), truth.copy(),
                      states, rotations, np.zeros((frames, 21)), np.zeros(frames),
                      ((1, 'before the gap'), (5, 'after the gap')),
                      Skeleton.from_height(1.75), fps=30.0, frame_indices=indices)
    after = after_frame(run, 5)
    assert list(after.frame_indices) == [5, 6] and after.points.shape[0] == 2
    assert after.warnings == ((5, 'after the gap'),)
