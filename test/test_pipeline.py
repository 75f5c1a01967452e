"""The in-process pipeline (trackers -> reconstruction -> solver) on the synthetic scene."""

import numpy as np
import pytest

from stereo_mocap.core.evaluation import render_frames, run_scene, score
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.pipeline import StereoPipeline
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState


@pytest.fixture(scope='module')
def walk_scene():
    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=2.0))
    return scene, render_frames(scene)


def test_clean_walk_is_labelled_and_tracked_accurately(walk_scene):
    scene, frames = walk_scene
    run = run_scene(scene, frames=frames)
    assert np.all(run.states[0] == TrackState.TRACKED), 'the first frame should be labelled'
    scores = score(run)
    assert scores.mpjpe_mean_mm < 5.0
    assert scores.swaps == 0
    assert scores.tracked_pct > 95.0
    assert np.all(np.isfinite(run.dof_positions)) and np.all(np.isfinite(run.rotations))


def test_nan_observations_and_blank_frames_never_reach_the_outputs(walk_scene):
    scene, frames = walk_scene
    pipeline = StereoPipeline(scene.rig, (scene.world_from_left, scene.left_position))
    blank = np.zeros_like(frames[0].left_image)
    first = pipeline.process(0.0, blank, blank)
    assert not first.reconstruction.initialised
    assert any('cannot initialise' in w for w in first.reconstruction.warnings)
    assert np.all(np.isfinite(first.pose.dof_positions))
    for i, frame in enumerate(frames[:20]):
        result = pipeline.process(0.05 + i / 30.0, frame.left_image, frame.right_image)
    assert result.reconstruction.initialised
    # Frames with no markers at all: nothing is TRACKED, joints are predicted and then LOST
    # after the timeout, and the angles stay finite throughout (held once LOST).
    stamp = 0.05 + 20 / 30.0
    for _ in range(45):
        dark = pipeline.process(stamp, blank, blank)
        stamp += 1 / 30.0
        assert np.all(dark.reconstruction.states != TrackState.TRACKED)
        assert np.all(np.isfinite(dark.pose.dof_positions))
        assert np.all(np.isfinite(dark.pose.root_position))
    assert np.all(dark.reconstruction.states != TrackState.PREDICTED)


def test_inconsistent_calibration_is_reported():
    # Images of one rig reconstructed with another rig's calibration (right camera 8 cm
    # higher): every pair is off its epipolar line.
    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=1.0))
    good = scene.rig
    wrong = StereoRig(good.left, good.right, good.rotation, good.translation + [0.0, 0.08, 0.0])
    pipeline = StereoPipeline(wrong, (scene.world_from_left, scene.left_position))
    warnings = []
    for frame in render_frames(scene):
        result = pipeline.process(frame.truth.stamp_s, frame.left_image, frame.right_image)
        warnings.extend(result.reconstruction.warnings)
        assert np.all(np.isfinite(result.pose.dof_positions))
    assert any('calibration' in w for w in warnings), warnings[:3]
