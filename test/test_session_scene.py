"""The realistic session scene: real travel, one fitted rig, the calibration A-pose start."""

import numpy as np
import pytest

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.scene.session import (
    A_POSE_ARM_FROM_BODY_DEG,
    fit_rig,
    heading_rad,
    slerp_rotations,
    smoothstep,
)
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene

J = JOINT_INDEX
CLIPS = ('02_01_walk', 'run_excerpt_npybvh_example', '01_01_forward_jumps_turn_around',
         '131_01_start_walk_stop_mj_style')
MARGIN_PX = 20.0


def clip_path(shared_data, clip):
    return shared_data / 'cmu_mocap_bvh' / f'{clip}.bvh'


def projections(scene, joints_world):
    """(N, 2) left and right pixels of (N, 3) world points (no rendering)."""
    left = scene.world_to_left(joints_world)
    return scene.rig.left.project(left), scene.rig.right.project(scene.rig.left_to_right(left))


def inside(pixels, width, height, margin):
    return (np.all(pixels[:, 0] >= margin) and np.all(pixels[:, 0] <= width - 1 - margin)
            and np.all(pixels[:, 1] >= margin) and np.all(pixels[:, 1] <= height - 1 - margin))


@pytest.mark.parametrize('clip', CLIPS)
def test_travel_keeps_every_joint_in_both_images(shared_data, clip):
    scene = SyntheticStereoScene(SceneConfig.realistic(clip_path(shared_data, clip)))
    config = scene.config
    # Every joint of every frame, by projection: inside both images with the margin, and
    # never nearer than 2 m.
    joints = scene.clip.joint_positions.reshape(-1, 3)
    for pixels in projections(scene, joints):
        assert inside(pixels, config.width, config.height, MARGIN_PX - 1e-6)
    assert scene.world_to_left(joints)[:, 2].min() >= 2.0 - 1e-9
    assert scene.placement.nearest_m == pytest.approx(2.0, abs=0.3)
    # The ground-truth pixels of rendered frames agree, on a subsample that includes the
    # nearest and the farthest frame.
    depth = scene.world_to_left(joints).reshape(scene.num_frames, 16, 3)[..., 2]
    picks = {0, int(depth.min(axis=1).argmin()), int(depth.max(axis=1).argmax()),
             scene.num_frames - 1}
    for index in sorted(picks):
        truth = scene.frame(index).truth
        for pixels in (truth.pixels_left, truth.pixels_right):
            assert inside(pixels, config.width, config.height, MARGIN_PX - 1e-6), index


def test_travel_keeps_the_real_trajectory_and_faces_the_rig(shared_data):
    path = clip_path(shared_data, '02_01_walk')
    travel = SyntheticStereoScene(SceneConfig.realistic(path, calibration_hold_s=0.0))
    in_place = SyntheticStereoScene(SceneConfig(bvh_path=str(path)))
    assert travel.calibration.frames == 0
    # Only a turn about z and a shift: the same body shapes, and a walk of about 3.3 m.
    for k in (0, 40, travel.num_frames - 1):
        ours = travel.clip.joint_positions[k] - travel.clip.root_positions[k]
        theirs = in_place.clip.joint_positions[k] - in_place.clip.root_positions[k]
        assert np.allclose(ours, theirs, atol=1e-9)
    path_xy = travel.clip.root_positions[:, :2]
    assert np.allclose(path_xy[0], 0.0, atol=1e-12)
    assert np.linalg.norm(path_xy[-1] - path_xy[0]) > 2.5
    # The first frame faces +x, and the rig is there, looking back at it.
    assert heading_rad(travel.clip.joint_positions[0]) == pytest.approx(0.0, abs=1e-9)
    rig_centre = travel.left_position + 0.5 * travel.world_from_left @ travel.rig.right_centre
    assert rig_centre[0] > 2.0
    assert abs(np.degrees(np.arctan2(rig_centre[1], rig_centre[0]))) < 15.0
    assert np.allclose(travel.world_from_left[:, 2], [-1.0, 0.0, 0.0])


def test_a_capped_clip_keeps_the_whole_clips_rig(shared_data):
    path = clip_path(shared_data, '131_01_start_walk_stop_mj_style')
    whole = SyntheticStereoScene(SceneConfig.realistic(path))
    short = SyntheticStereoScene(SceneConfig.realistic(path, duration_s=1.0))
    assert short.num_frames == short.calibration.frames + 30
    assert np.array_equal(short.left_position, whole.left_position)
    assert np.array_equal(short.clip.joint_positions, whole.clip.joint_positions[:75])


def a_pose_checks(joints, heading):
    """The A-pose's geometry: arms 45 deg from the body, legs straight, facing ``heading``."""
    down = np.array([0.0, 0.0, -1.0])
    for side in ('l', 'r'):
        upper = joints[J[f'{side}_elbow']] - joints[J[f'{side}_shoulder']]
        fore = joints[J[f'{side}_wrist']] - joints[J[f'{side}_elbow']]
        angle = np.degrees(np.arccos(np.clip(upper @ down / np.linalg.norm(upper), -1.0, 1.0)))
        assert angle == pytest.approx(A_POSE_ARM_FROM_BODY_DEG, abs=1e-6)
        assert np.allclose(np.cross(upper, fore), 0.0, atol=1e-9)          # elbow straight
        leg = joints[[J[f'{side}_hip'], J[f'{side}_knee'], J[f'{side}_ankle']]]
        assert np.allclose(leg[:, :2], leg[0, :2], atol=1e-9)               # straight, vertical
    assert heading_rad(joints) == pytest.approx(heading, abs=1e-9)


@pytest.mark.parametrize('source', ['02_01_walk', 'turn'])
def test_the_a_pose_hold_is_static_and_the_blend_is_continuous(shared_data, source):
    path = source if source == 'turn' else clip_path(shared_data, source)
    scene = SyntheticStereoScene(SceneConfig.realistic(path, duration_s=0.5))
    start = scene.calibration
    assert (start.hold_frames, start.blend_frames) == (30, 15)
    assert scene.num_frames == 45 + 15
    joints = scene.clip.joint_positions
    rotations = scene.clip.local_rotations
    first = joints[start.frames]
    # Hold: every frame the same A-pose, standing where the motion starts, facing its way.
    assert np.all(joints[:start.hold_frames] == joints[0])
    assert np.all(rotations[:start.hold_frames] == rotations[0])
    a_pose_checks(joints[0], heading_rad(first))
    assert np.allclose(joints[0, J['pelvis'], :2], first[J['pelvis'], :2], atol=1e-12)
    ankles = [J['l_ankle'], J['r_ankle']]
    assert joints[0, ankles, 2].min() == pytest.approx(first[ankles, 2].min(), abs=1e-9)
    # Blend: from the last hold frame to the motion's first frame without a jump: each step
    # at most the eased blend's steepest share (1.5 / (n + 1)) of the whole way, plus slack
    # for the arcs the slerp moves joints along.
    segment = joints[start.hold_frames - 1:start.frames + 1]
    steps = np.linalg.norm(np.diff(segment, axis=0), axis=2).max(axis=1)
    whole_way = np.linalg.norm(first - joints[0], axis=1).max()
    assert steps.max() <= 2.0 * 1.5 * whole_way / (start.blend_frames + 1) + 1e-9
    assert steps[0] < 0.2 * steps.max() and steps[-1] < 0.2 * steps.max()  # eased ends


@pytest.mark.parametrize('source', ['02_01_walk', 'turn'])
def test_ground_truth_is_exact_through_the_hold_and_the_blend(shared_data, source):
    path = source if source == 'turn' else clip_path(shared_data, source)
    scene = SyntheticStereoScene(SceneConfig.realistic(path, duration_s=0.3))
    start = scene.calibration
    clip = scene.clip
    fk, _ = scene.skeleton.forward_kinematics(clip.root_positions, clip.local_rotations)
    residual = clip.joint_positions - fk
    # Hold: the joints are the forward kinematics of the rotations.
    assert np.allclose(residual[:start.hold_frames], 0.0, atol=1e-12)
    # Blend: plus the eased share of the first motion frame's BVH fitting residual (zero for
    # a procedural motion), so that the blend ends exactly on the BVH's own positions.
    weights = smoothstep(np.arange(1, start.blend_frames + 1) / (start.blend_frames + 1))
    expected = weights[:, None, None] * residual[start.frames]
    assert np.allclose(residual[start.hold_frames:start.frames], expected, atol=1e-12)
    if source == 'turn':
        assert np.allclose(residual, 0.0, atol=1e-12)
    # Rotations stay proper rotations; the rendered frame carries exactly the clip's values.
    r = clip.local_rotations[:start.frames + 1]
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-12)
    for index in (0, start.hold_frames + 3, start.frames):
        truth = scene.frame(index).truth
        assert np.array_equal(truth.joints_world, clip.joint_positions[index])
        assert np.array_equal(truth.local_rotations, clip.local_rotations[index])
        assert np.array_equal(truth.root_position, clip.root_positions[index])


def test_default_scenes_have_no_calibration_start():
    scene = SyntheticStereoScene(SceneConfig(motion='turn', duration_s=1.0))
    assert scene.calibration.frames == 0 and scene.num_frames == 30
    assert scene.placement.distance_m == pytest.approx(3.0)
    held = SyntheticStereoScene(SceneConfig(motion='turn', duration_s=1.0,
                                            calibration_hold_s=0.5))
    assert held.num_frames == 30 + 15 + 15


def test_slerp_and_rig_fit_helpers():
    a, b = axis_rotation('z', 0.2), axis_rotation('z', 1.4)
    assert np.allclose(slerp_rotations(a, b, 0.5), axis_rotation('z', 0.8), atol=1e-12)
    assert np.allclose(slerp_rotations(a, a, 0.3), a, atol=1e-12)
    rig = StereoRig.converged(640, 480, 600.0, 0.3, 0.0)
    joints = np.zeros((1, 16, 3))
    joints[0, :, 2] = np.linspace(0.1, 1.7, 16)
    placement = fit_rig(joints, rig, margin_px=20.0, min_distance_m=2.0)
    # A 1.6 m tall column: the vertical field (439 px between the margins, f = 600 px)
    # decides the distance.
    assert placement.nearest_m == pytest.approx(1.6 * 600.0 / 439.0, rel=1e-6)
    assert placement.camera_height_m == pytest.approx(0.9, abs=1e-9)
    with pytest.raises(StereoMocapError, match='parallel'):
        fit_rig(joints, StereoRig.converged(640, 480, 600.0, 0.3, 10.0))
    with pytest.raises(StereoMocapError, match='rig_placement'):
        SyntheticStereoScene(SceneConfig(rig_placement='anywhere'))
