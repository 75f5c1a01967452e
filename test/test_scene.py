"""The synthetic stereo scene: rendering against its own exact ground truth."""

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.scene.motions import MOTIONS, make_motion
from stereo_mocap.core.scene.renderer import RenderOptions, ViewRenderer, segment_radii
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene

J = JOINT_INDEX
CAMERA = PinholeCamera.ideal(640, 480, 500.0)


def facing_camera_pose(distance=3.0):
    """T-pose-ish joints in a camera's optical frame: the person faces the camera."""
    skeleton = Skeleton.from_height(1.75)
    body = skeleton.rest_positions() - [0.0, 0.0, 1.1]   # camera at 1.1 m height
    # Body (x fwd, y left, z up) facing the camera: x -> -z_opt, y -> +x_opt, z -> -y_opt.
    joints = np.stack([body[:, 1], -body[:, 2], distance - body[:, 0]], axis=1)
    return skeleton, joints


def blob_centroid(image, centre, radius=7, threshold=100.0):
    u, v = np.rint(centre).astype(int)
    window = image[v - radius:v + radius + 1, u - radius:u + radius + 1].astype(float)
    weights = np.clip(window - threshold, 0.0, None)
    gy, gx = np.mgrid[v - radius:v + radius + 1, u - radius:u + radius + 1]
    return np.array([(weights * gx).sum(), (weights * gy).sum()]) / weights.sum()


@pytest.mark.parametrize('motion', sorted(MOTIONS))
def test_unoccluded_marker_centroids_match_projected_truth(motion):
    scene = SyntheticStereoScene(SceneConfig(motion=motion, duration_s=1.0))
    checked = 0
    for index in range(0, scene.num_frames, 5):
        frame = scene.frame(index)
        t = frame.truth
        for image, pixels, fraction in ((frame.left_image, t.pixels_left,
                                         t.visible_fraction_left),
                                        (frame.right_image, t.pixels_right,
                                         t.visible_fraction_right)):
            for j in range(NUM_JOINTS):
                others = np.delete(np.linalg.norm(pixels - pixels[j], axis=1), j)
                if fraction[j] < 0.999 or others.min() < 16.0:
                    continue   # partly hidden, or another blob inside the window
                error = np.linalg.norm(blob_centroid(image, pixels[j]) - pixels[j])
                assert error < 0.1, (motion, index, j, error)
                checked += 1
    assert checked > 40


def test_ground_truth_is_self_consistent():
    scene = SyntheticStereoScene(SceneConfig(motion='squat_jump', duration_s=1.0, seed=4))
    for index in (0, 13, 29):
        t = scene.frame(index).truth
        positions, _ = scene.skeleton.forward_kinematics(t.root_position, t.local_rotations)
        assert np.allclose(positions, t.joints_world, atol=1e-12)
        assert np.allclose(scene.world_to_left(t.joints_world), t.joints_left)
        left, right = scene.rig.project(t.joints_left)
        assert np.allclose(left, t.pixels_left) and np.allclose(right, t.pixels_right)
        assert t.stamp_s == pytest.approx(index / 30.0)
        assert np.array_equal(t.visible_left, t.visible_fraction_left > 0.5)


def test_scene_defaults_follow_the_brief():
    scene = SyntheticStereoScene()
    assert scene.rig.left.size == (640, 480)
    assert scene.rig.baseline_m == pytest.approx(0.3)
    assert np.allclose(scene.rig.rotation, np.eye(3))          # parallel axes
    depth = np.stack([scene.frame(i).truth.joints_left[:, 2] for i in range(0, 300, 30)])
    assert 2.5 <= depth.min() and depth.max() <= 3.5
    frame = scene.frame(0)
    assert np.median(frame.left_image) < 40                    # dark background
    assert frame.truth.visible_left.all() and frame.truth.visible_right.all()


def test_same_config_renders_identical_frames_and_seed_changes_them():
    config = SceneConfig(motion='walk', duration_s=1.0, seed=7,
                         render=RenderOptions(noise_sigma=4.0))
    a, b = SyntheticStereoScene(config).frame(11), SyntheticStereoScene(config).frame(11)
    assert np.array_equal(a.left_image, b.left_image)
    assert np.array_equal(a.truth.joints_world, b.truth.joints_world)
    other = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=1.0, seed=8)).frame(11)
    assert not np.allclose(other.truth.joints_world, a.truth.joints_world)


def test_noise_and_blur_options():
    clean = SyntheticStereoScene(SceneConfig(duration_s=0.1)).frame(0).left_image
    noisy = SyntheticStereoScene(SceneConfig(
        duration_s=0.1, render=RenderOptions(noise_sigma=5.0))).frame(0).left_image
    blurred = SyntheticStereoScene(SceneConfig(
        duration_s=0.1, render=RenderOptions(blur_sigma_px=1.5))).frame(0).left_image
    background = (slice(0, 60), slice(0, 200))               # empty corner
    assert np.std(clean[background]) == 0.0
    assert np.std(noisy[background].astype(float)) == pytest.approx(5.0, rel=0.1)
    assert blurred.max() < clean.max()                       # blobs spread out
    assert abs(float(blurred.astype(float).sum()) - float(clean.astype(float).sum())) \
        < 0.01 * clean.astype(float).sum()


def test_constructed_occlusion_flags():
    skeleton, joints = facing_camera_pose()
    renderer = ViewRenderer(CAMERA, segment_radii(skeleton), RenderOptions())
    clear = renderer.render(joints)
    assert np.all(clear.visible_fraction > 0.999), clear.visible_fraction
    # Bring the right forearm across the chest marker's line of sight, 0.4 m in front of it.
    blocked = joints.copy()
    chest = joints[J['chest']]
    towards_camera = chest - 0.4 * chest / np.linalg.norm(chest)
    blocked[J['r_elbow']] = towards_camera + [-0.15, 0.0, 0.0]
    blocked[J['r_wrist']] = towards_camera + [0.15, 0.0, 0.0]
    occluded = renderer.render(blocked)
    assert occluded.visible_fraction[J['chest']] == 0.0
    assert occluded.visible_fraction[J['r_elbow']] > 0.999   # the occluder itself is seen
    assert occluded.visible_fraction[J['pelvis']] > 0.999    # and the rest is untouched
    u, v = np.rint(occluded.pixels[J['chest']]).astype(int)
    assert occluded.image[v, u] < 150 < clear.image[v, u]    # no white blob where it hides
    # A marker behind the camera, or outside the image, is not visible either.
    off = joints.copy()
    off[J['l_wrist']] = [5.0, 0.0, 3.0]                      # far right of the image
    off[J['head']] = [0.0, 0.0, -1.0]
    far = renderer.render(off)
    assert far.visible_fraction[J['l_wrist']] == 0.0 and far.visible_fraction[J['head']] == 0.0
    assert np.all(np.isnan(far.pixels[J['head']]))


def test_marker_blob_size_follows_distance():
    skeleton, near = facing_camera_pose(2.0)
    _, far = facing_camera_pose(4.0)
    renderer = ViewRenderer(CAMERA, segment_radii(skeleton), RenderOptions(body_intensity=0))
    near_area = np.count_nonzero(renderer.render(near).image > 128)
    far_area = np.count_nonzero(renderer.render(far).image > 128)
    assert near_area / far_area == pytest.approx(4.0, rel=0.15)


def test_arm_wave_moves_the_wrist_at_least_30_px_per_frame():
    scene = SyntheticStereoScene(SceneConfig(motion='arm_wave', duration_s=2.0, fps=30.0))
    wrist = np.stack([scene.frame(i).truth.pixels_left[J['r_wrist']]
                      for i in range(scene.num_frames)])
    speed = np.linalg.norm(np.diff(wrist, axis=0), axis=1)
    assert speed.max() >= 30.0


def test_turn_makes_a_full_circle_with_self_occlusion():
    scene = SyntheticStereoScene(SceneConfig(motion='turn', duration_s=7.0, fps=10.0))
    hidden = 0
    headings = []
    for index in range(scene.num_frames):
        t = scene.frame(index).truth
        hidden += int((~t.visible_left).sum())
        forward = t.local_rotations[0][:, 0]
        headings.append(np.arctan2(forward[1], forward[0]))
    turned = np.abs(np.sum(np.diff(np.unwrap(headings))))
    assert turned >= 2 * np.pi
    assert hidden > 20


def test_walk_across_crosses_the_view_and_squat_jump_moves_vertically():
    across = make_motion('walk_across', Skeleton.from_height(), 30.0, 6.0)
    assert np.ptp(across.root_positions[:, 1]) > 2.0
    skeleton = Skeleton.from_height()
    jump = make_motion('squat_jump', skeleton, 60.0, 3.2)
    heights = jump.root_positions[:, 2]
    assert heights.min() < skeleton.pelvis_height - 0.2
    assert heights.max() > skeleton.pelvis_height + 0.15


def test_bad_scene_configuration_is_rejected():
    with pytest.raises(StereoMocapError, match='walk_across'):
        SyntheticStereoScene(SceneConfig(motion='moonwalk'))
    with pytest.raises(StereoMocapError, match='does not exist'):
        SyntheticStereoScene(SceneConfig(bvh_path='/nonexistent/clip.bvh'))
    with pytest.raises(StereoMocapError, match='fps'):
        SyntheticStereoScene(SceneConfig(fps=0.0))


@pytest.mark.parametrize('placement', ['in_place', 'across'])
def test_bvh_clips_are_placed_in_front_of_the_rig(shared_data, placement):
    from stereo_mocap.core.body.bvh import BvhMotion

    path = shared_data / 'cmu_mocap_bvh' / '02_01_walk.bvh'
    scene = SyntheticStereoScene(SceneConfig(bvh_path=str(path), duration_s=2.0,
                                             bvh_placement=placement))
    motion = BvhMotion.from_file(path)
    pelvis = scene.clip.root_positions
    first = scene.clip.joint_positions[0]
    if placement == 'in_place':
        assert np.allclose(pelvis[:, :2], 0.0, atol=1e-12)
        left = first[J['l_hip']] - first[J['r_hip']]
        assert left[1] > 0.9 * np.linalg.norm(left[:2])      # facing +x: left is +y
    else:
        assert np.ptp(pelvis[:, 1]) > 1.5 and np.ptp(pelvis[:, 0]) < 0.3
    # Only a turn and a per-frame shift: the body's own geometry is the BVH's.
    source = np.floor(np.arange(scene.num_frames) / 30.0 * motion.fps + 1e-9).astype(int)
    for k in (0, scene.num_frames // 2, scene.num_frames - 1):
        ours = scene.clip.joint_positions[k] - scene.clip.root_positions[k]
        theirs = motion.joint_positions[source[k]] - motion.root_positions[source[k]]
        assert np.allclose(np.linalg.norm(ours, axis=1), np.linalg.norm(theirs, axis=1),
                           atol=1e-9)
    depth = np.stack([scene.frame(k).truth.joints_left[:, 2] for k in (0, 30, 59)])
    assert 2.0 < depth.min() and depth.max() < 4.0
