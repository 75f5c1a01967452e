"""The single-frame oracle, and the method scored beside it on a realistic session scene."""

import math

import numpy as np
import pytest

from stereo_mocap.cli.bench_accuracy import VARIANTS
from stereo_mocap.core.evaluation import render_frames, run_scene, score
from stereo_mocap.core.oracle import label_blobs, run_oracle
from stereo_mocap.core.pipeline import PipelineConfig
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState


def cmu_scene(shared_data, clip, **overrides):
    path = shared_data / 'cmu_mocap_bvh' / f'{clip}.bvh'
    return SyntheticStereoScene(SceneConfig.realistic(path, **overrides))


def test_labels_go_to_the_nearest_blob_one_joint_each():
    truth = np.full((16, 2), 100.0) + np.arange(16)[:, None] * [30.0, 0.0]
    visible = np.ones(16, dtype=bool)
    visible[5] = False
    blobs = np.array([[100.4, 100.0],     # joint 0
                      [131.0, 101.0],     # joint 1, 1.4 px off
                      [160.0, 104.0],     # 4 px from joint 2: outside the gate
                      [250.0, 100.0],     # joint 5's place, but joint 5 is hidden
                      [285.0, 100.0]])    # 5 px from joint 6: outside the gate
    labelled = label_blobs(blobs, truth, visible, gate_px=3.0)
    assert np.allclose(labelled[0], blobs[0]) and np.allclose(labelled[1], blobs[1])
    assert np.all(np.isnan(labelled[2:]))
    # Two joints within the gate of one blob: only the nearer takes it.
    truth[8] = [500.0, 100.0]
    truth[9] = [502.5, 100.0]
    labelled = label_blobs(np.array([[501.0, 100.0]]), truth, visible, gate_px=3.0)
    assert np.allclose(labelled[8], [501.0, 100.0]) and np.all(np.isnan(labelled[9]))
    assert np.all(np.isnan(label_blobs(np.zeros((0, 2)), truth, visible)))


@pytest.fixture(scope='module')
def near_frames(shared_data):
    """20 frames of the realistic 01_01 session around its nearest approach (~2.3 m)."""
    scene = cmu_scene(shared_data, '01_01_forward_jumps_turn_around')
    depth = scene.world_to_left(scene.clip.joint_positions.reshape(-1, 3))[:, 2]
    nearest = int(depth.reshape(scene.num_frames, 16).max(axis=1).argmin())
    return scene, render_frames(scene, range(nearest - 10, nearest + 10))


def test_oracle_is_millimetre_accurate_and_covers_what_both_views_see(near_frames):
    scene, frames = near_frames
    run = run_oracle(scene, frames)
    assert run.points.shape == (20, 16, 3) and run.states.shape == (20, 16)
    tracked = run.states == TrackState.TRACKED
    assert np.all(tracked | (run.states == TrackState.LOST))
    assert np.array_equal(tracked, np.all(np.isfinite(run.points), axis=2))
    s = score(run)
    assert s.mpjpe_mean_mm < 3.0 and s.mpjpe_p95_mm < 8.0
    assert s.swaps == 0 and s.predicted_pct == 0.0
    # The detector refuses partly hidden blobs, so the oracle covers the markers fully seen
    # in both views (the evaluation's visibility), and never more than those more than half
    # seen (the ground truth's visible_*).
    fully = 100.0 * np.mean(run.truth_visible)
    half = 100.0 * np.mean([f.truth.visible_left & f.truth.visible_right for f in frames])
    assert s.coverage_pct == pytest.approx(fully, abs=3.0)
    assert s.coverage_pct <= half + 1e-9


@pytest.mark.parametrize('variant', sorted(VARIANTS))
def test_realistic_scene_scores_are_finite_and_consistent(shared_data, variant):
    scene = cmu_scene(shared_data, '131_01_start_walk_stop_mj_style', duration_s=0.5)
    frames = render_frames(scene)
    count = len(frames)
    for run in (run_scene(scene, VARIANTS[variant](PipelineConfig()), frames),
                run_oracle(scene, frames)):
        assert run.points.shape == (count, 16, 3) and run.fps == scene.fps
        s = score(run)
        assert s.tracked_pct + s.predicted_pct + s.lost_pct == pytest.approx(100.0)
        assert s.coverage_pct == pytest.approx(
            100.0 * np.mean((run.states != TrackState.LOST)
                            & np.all(np.isfinite(run.points), axis=2)))
        assert 0.0 <= s.coverage_pct <= s.tracked_pct + s.predicted_pct + 1e-9
        assert 0 <= s.longest_all_lost_frames <= count
        assert s.longest_all_lost_s == pytest.approx(s.longest_all_lost_frames / scene.fps)
        assert s.swaps >= 0 and s.reappearances >= 0
        assert 0.0 < s.ms_per_frame_median <= s.ms_per_frame_p99
        for value in (s.ms_per_frame, s.ms_per_frame_median, s.ms_per_frame_p99):
            assert math.isfinite(value)
        if s.coverage_pct > 0:
            assert math.isfinite(s.mpjpe_mean_mm) and math.isfinite(s.angle_rmse_deg)
        if s.tracked_pct > 0:
            assert math.isfinite(s.mpjpe_tracked_mm)
        assert math.isfinite(s.mpjpe_predicted_mm) == (s.predicted_pct > 0)
