"""The skeleton tracker on realistic scenes, beside the single-frame oracle."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import JOINT_INDEX, Skeleton
from stereo_mocap.core.evaluation import render_frames, run_scene, score
from stereo_mocap.core.oracle import oracle_points, run_oracle
from stereo_mocap.core.pipeline import PipelineConfig
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.hypotheses import HypothesesConfig
from stereo_mocap.core.skeleton.initialise import InitialiseConfig, initialise
from stereo_mocap.core.skeleton.search import SearchConfig
from stereo_mocap.core.skeleton.tracker import SkeletonTracker
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.detection import detect_markers
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker

CMU_DIR = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'real' / 'cmu_mocap_bvh'
CLIPS = ('02_01_walk', 'run_excerpt_npybvh_example', '01_01_forward_jumps_turn_around',
         '131_01_start_walk_stop_mj_style')


@pytest.mark.parametrize('clip', CLIPS)
def test_the_a_pose_is_labelled_wherever_the_oracle_sees_a_marker(clip):
    scene = SyntheticStereoScene(SceneConfig.realistic(CMU_DIR / f'{clip}.bvh', 0.1))
    frame = scene.frame(0)
    left, right = (detect_markers(image).centres
                   for image in (frame.left_image, frame.right_image))
    start = initialise(scene.rig, (scene.world_from_left, scene.left_position), left, right,
                       Skeleton.from_height(1.75), True, InitialiseConfig())
    assert start.ok, start.problems
    seen = np.all(np.isfinite(oracle_points(scene, frame)), axis=1)
    labelled = np.all(np.isfinite(start.points), axis=1)
    assert np.all(labelled[seen]), f'seen in both views but not labelled: {~labelled & seen}'
    error_mm = 1000.0 * np.linalg.norm(start.points[seen] - frame.truth.joints_world[seen],
                                       axis=1)
    assert error_mm.max() < 30.0                       # right labels, not just any blob


def test_realistic_session_tracks_near_the_oracle():
    scene = SyntheticStereoScene(SceneConfig.realistic(
        CMU_DIR / '131_01_start_walk_stop_mj_style.bvh', duration_s=2.0))
    frames = render_frames(scene)
    run = run_scene(scene, PipelineConfig(), frames)
    scores = score(run)
    oracle = np.stack([oracle_points(scene, frame) for frame in frames])
    truth = np.stack([frame.truth.joints_world for frame in frames])
    seen = np.all(np.isfinite(oracle), axis=2)
    oracle_error = 1000.0 * np.linalg.norm(oracle - truth, axis=2)[seen]
    oracle_coverage = 100.0 * np.mean(seen)
    assert scores.coverage_pct >= oracle_coverage
    assert scores.swaps == 0 and scores.longest_all_lost_frames == 0
    assert scores.mpjpe_tracked_mm <= 1.5 * np.mean(oracle_error)
    assert scores.mpjpe_mean_mm <= 4.0 * np.mean(oracle_error)


def test_turn_tracks_at_the_oracles_accuracy():
    # The 360 deg turn hides half the markers behind the body in turn; the per-joint
    # reconstruction this tracker replaced was 7.8x the oracle's MPJPE here (accuracy.md at
    # 087ad29), the tracker 1.01x (measured on these 6 s: 1.89 against 1.87 mm).
    scene = SyntheticStereoScene(SceneConfig(motion='turn', duration_s=6.0,
                                             render=RenderOptions(noise_sigma=5.0,
                                                                  blur_sigma_px=1.0)))
    frames = render_frames(scene)
    skeleton = score(run_scene(scene, PipelineConfig(), frames))
    oracle = score(run_oracle(scene, frames))
    assert skeleton.swaps == 0
    assert skeleton.mpjpe_mean_mm <= 1.5 * oracle.mpjpe_mean_mm
    assert skeleton.coverage_pct >= oracle.coverage_pct


def test_a_stamp_going_back_resets_with_a_warning():
    scene = SyntheticStereoScene(SceneConfig(duration_s=0.2))
    tracker = SkeletonTracker(scene.rig, (scene.world_from_left, scene.left_position))
    trackers = (MarkerTracker(), MarkerTracker())
    hints = (None, None)
    for frame in render_frames(scene):
        left = trackers[0].update(frame.left_image, hints[0])
        right = trackers[1].update(frame.right_image, hints[1])
        result = tracker.update(frame.truth.stamp_s, left, right)
        hints = (result.hints_left, result.hints_right)
    assert tracker.initialised and not result.warnings
    assert np.count_nonzero(result.states == TrackState.TRACKED) == 16
    result = tracker.update(0.0, left, right)
    assert any('not after the previous' in w for w in result.warnings)


def test_after_a_gap_mid_turn_the_turned_body_is_found():
    # 1 s without pairs while the person turns about 36 deg: going on from the last pose
    # labels the turned markers with an unturned body and stays wrong (about 35 cm); the
    # search's rival headings find the turned body within its 10 frames.
    scene = SyntheticStereoScene(SceneConfig.realistic('turn', 10.0))
    frames = render_frames(scene, [i for i in range(170) if not 100 <= i < 130])
    run = run_scene(scene, PipelineConfig(), frames)
    assert any('switched to it' in text for _, text in run.warnings), run.warnings
    after = slice(-20, None)                       # frames 150-169
    tracked = run.states[after] == TrackState.TRACKED
    error_mm = 1000.0 * np.linalg.norm(run.points[after] - run.truth_points[after], axis=2)
    assert tracked.mean() > 0.8
    assert np.mean(error_mm[tracked]) < 10.0


def test_a_wrist_on_its_elbows_marker_is_undone_by_the_search_while_tracking():
    # CMU 01_01, no gap: at frame ~90 the left wrist takes its elbow's marker (the LK
    # trackers follow the wrong labels) and its own marker stays free in both views; going
    # on from the prediction keeps it there for a second (about 20 cm off). Five frames
    # with free blobs start the search, and its rival, explaining every marker, wins. (The
    # folded-limb check, off for this part, undoes it sooner: the last run.)
    scene = SyntheticStereoScene(SceneConfig.realistic(
        CMU_DIR / '01_01_forward_jumps_turn_around.bvh', duration_s=4.5))
    frames = render_frames(scene)
    wrist = JOINT_INDEX['l_wrist']
    no_folds = HypothesesConfig(fold_gate_m=1e-9)     # a fold never fits: never evidence
    errors = {}
    for name, search, hypotheses in (('off', SearchConfig(min_markers=10 ** 6), no_folds),
                                     ('on', SearchConfig(), no_folds),
                                     ('folds', SearchConfig(), HypothesesConfig())):
        config = PipelineConfig()
        config = replace(config, skeleton=replace(config.skeleton, search=search,
                                                  hypotheses=hypotheses))
        run = run_scene(scene, config, frames)
        errors[name] = 1000.0 * np.linalg.norm(run.points[110:126, wrist]
                                               - run.truth_points[110:126, wrist], axis=1)
        if name == 'on':
            assert any('markers the pose does not explain' in text
                       for _, text in run.warnings), run.warnings
        if name == 'folds':
            assert any('left arm was labelled folded' in text
                       for _, text in run.warnings), run.warnings
    assert np.nanmean(errors['off']) > 100.0          # the failure the search is for
    assert np.nanmean(errors['on']) < 10.0
    assert np.nanmean(errors['folds']) < 10.0


def test_a_static_reflection_makes_searches_that_leave_the_tracking_alone():
    # A reflection seen by both cameras (a blob pair no joint can take) stays free: the
    # tracker searches, first about its heading, then, as nothing explains it better, over
    # every heading; no hypothesis beats the tracked pose, so the joints stay as without it.
    scene = SyntheticStereoScene(SceneConfig.realistic('turn', 3.0))
    frames = render_frames(scene)
    views = CameraViews.from_stereo(scene.rig, (scene.world_from_left, scene.left_position))
    glint, _ = views.project(np.array([[0.8, 1.2, 1.4]]))    # beside the person, metres

    def track(reflection: bool):
        tracker = SkeletonTracker(scene.rig, (scene.world_from_left, scene.left_position))
        trackers = (MarkerTracker(), MarkerTracker())
        hints, points, warnings = (None, None), [], []
        for k, frame in enumerate(frames):
            seen = [trackers[v].update(image, hints[v])
                    for v, image in enumerate((frame.left_image, frame.right_image))]
            if reflection and k >= 40:
                seen = [replace(obs, blobs=np.vstack([obs.blobs, glint[v]]))
                        for v, obs in enumerate(seen)]
            result = tracker.update(frame.truth.stamp_s, *seen)
            hints = (result.hints_left, result.hints_right)
            points.append(result.points_world)
            warnings += [text for text in result.warnings
                         if 'markers the pose does not explain' in text]
        return np.array(points), warnings

    clean, none = track(False)
    glinting, searches = track(True)
    assert not none
    assert len(searches) >= 2 and 'within 45 deg' in searches[0], searches
    assert any('over every heading' in text for text in searches[1:]), searches
    np.testing.assert_allclose(glinting, clean, atol=1e-3)    # metres, NaN where LOST in both


def test_a_second_gap_during_the_rivalry_starts_it_again():
    scene = SyntheticStereoScene(SceneConfig.realistic('turn', 10.0))
    frames = render_frames(scene, [i for i in range(190)
                                   if not (100 <= i < 130 or 134 <= i < 150)])
    run = run_scene(scene, PipelineConfig(), frames)
    gaps = [text for _, text in run.warnings if 'other headings followed' in text]
    assert len(gaps) == 2
    after = slice(-20, None)
    tracked = run.states[after] == TrackState.TRACKED
    error_mm = 1000.0 * np.linalg.norm(run.points[after] - run.truth_points[after], axis=2)
    assert tracked.mean() > 0.5 and np.mean(error_mm[tracked]) < 10.0
