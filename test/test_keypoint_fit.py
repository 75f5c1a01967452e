"""The keypoint fit (core/skeleton/keypoint_fit.py): synthetic keypoints and the Pose2Sim demo.

Synthetic: a known skeleton moving through a known motion, projected through two calibrated
views with Gaussian noise; the fit must recover the 3D joints better than a DLT of the same
keypoints. Real: one camera pair of the Pose2Sim demo, against the bench's figure
(benchmarks/results/pose2sim.md).
"""

import math

import numpy as np
import pytest

from stereo_mocap.cli import bench_pose2sim
from stereo_mocap.core.body.joint_angles import DOF_INDEX, NUM_DOFS
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.views import CalibratedView
from stereo_mocap.core.skeleton.keypoint_fit import (
    KeypointFitConfig,
    KeypointSequenceFitter,
    fit_keypoints,
)
from stereo_mocap.core.skeleton.keypoint_skeleton import (
    UNMEASURED,
    calibrate_skeleton,
    torso_placement,
    triangulate_keypoints,
)
from stereo_mocap.core.skeleton.kinematics import BodyKinematics

J = JOINT_INDEX
KEYPOINT_JOINTS = [j for j in range(NUM_JOINTS) if j not in UNMEASURED]


def _look_at(name: str, centre, target=(0.0, 0.0, 1.0)) -> CalibratedView:
    """A 1088x1920 portrait camera at ``centre`` looking at ``target`` (world Z up)."""
    centre = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])           # rows: the camera axes in the world
    camera = PinholeCamera(1088, 1920, np.array([[1680.0, 0.0, 543.5], [0.0, 1680.0, 959.5],
                                                 [0.0, 0.0, 1.0]]), np.zeros(5), name)
    return CalibratedView(name, camera, rotation, -rotation @ centre)


def _truth_skeleton() -> Skeleton:
    """Default proportions, hips and chest placed as the fitter's conventions put them."""
    skeleton = Skeleton.from_height(1.75)
    offsets = np.array(skeleton.offsets)
    trunk = float(offsets[J['chest'], 2] + offsets[J['r_shoulder'], 2] - offsets[J['r_hip'], 2])
    config = KeypointFitConfig()
    for hip in ('r_hip', 'l_hip'):
        offsets[J[hip], 2] = -config.pelvis_above_hips * trunk
    chest = config.chest_along_trunk * trunk
    for child in ('neck', 'r_shoulder', 'l_shoulder'):
        offsets[J[child], 2] += offsets[J['chest'], 2] - chest
    offsets[J['neck'], 0] = 0.04             # an upper neck: in front of the shoulder line
    offsets[J['chest'], 2] = chest
    return Skeleton(offsets=offsets, pelvis_height=skeleton.pelvis_height)


def _motion(num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Root positions (F, 3), rotations (F, 3, 3) and DOFs (F, 21): arms and legs swinging."""
    t = np.arange(num_frames) / 60.0
    dofs = np.zeros((num_frames, NUM_DOFS))
    swing = np.sin(2.0 * math.pi * 0.8 * t)
    dofs[:, DOF_INDEX['r_shoulder_x']] = 1.2 + 0.2 * swing      # arms half down
    dofs[:, DOF_INDEX['l_shoulder_x']] = -1.2 - 0.2 * swing
    dofs[:, DOF_INDEX['r_shoulder_z']] = 0.5 * swing
    dofs[:, DOF_INDEX['l_shoulder_z']] = -0.5 * swing
    dofs[:, DOF_INDEX['r_elbow_z']] = 0.8 + 0.4 * swing
    dofs[:, DOF_INDEX['l_elbow_z']] = -0.8 + 0.4 * swing
    dofs[:, DOF_INDEX['r_hip_y']] = -0.4 * (1.0 + swing)
    dofs[:, DOF_INDEX['r_knee_y']] = 0.5 * (1.0 + swing)
    dofs[:, DOF_INDEX['l_knee_y']] = 0.1
    dofs[:, DOF_INDEX['chest_y']] = 0.1 * swing
    dofs[:, DOF_INDEX['neck_y']] = 0.15
    yaw = 0.3 * t
    rotations = np.array([[[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                           [0.0, 0.0, 1.0]] for a in yaw])
    roots = np.stack([0.1 * t, 0.05 * np.sin(t), np.full_like(t, 0.95)], axis=1)
    return roots, rotations, dofs


@pytest.fixture(scope='module')
def synthetic():
    skeleton = _truth_skeleton()
    kinematics = BodyKinematics(skeleton)
    roots, rotations, dofs = _motion(40)
    truth = np.stack([kinematics.forward(r, q, d)[0]
                      for r, q, d in zip(roots, rotations, dofs, strict=True)])
    views = [_look_at('front', (3.5, -0.5, 1.6)), _look_at('side', (0.4, 3.4, 1.8))]
    rng = np.random.default_rng(3)
    pixels = np.stack([view.project(truth.reshape(-1, 3)).reshape(truth.shape[:2] + (2,))
                       for view in views])
    pixels += rng.normal(0.0, 4.0, pixels.shape)
    confidences = np.full(pixels.shape[:-1], 0.8)
    pixels[:, :, list(UNMEASURED)] = np.nan
    confidences[:, :, list(UNMEASURED)] = 0.0
    return skeleton, views, truth, pixels, confidences


def _median_cm(estimate, truth):
    error = 100.0 * np.linalg.norm(estimate[:, KEYPOINT_JOINTS] - truth[:, KEYPOINT_JOINTS],
                                   axis=-1)
    return float(np.median(error))


def test_triangulate_keypoints_is_exact_without_noise(synthetic):
    _, views, truth, _, _ = synthetic
    pixels = np.stack([view.project(truth.reshape(-1, 3)).reshape(truth.shape[:2] + (2,))
                       for view in views])
    use = np.ones(pixels.shape[:-1], dtype=bool)
    np.testing.assert_allclose(triangulate_keypoints(views, pixels, use), truth, atol=1e-9)
    use[1] = False                                     # one view: no point
    assert np.all(np.isnan(triangulate_keypoints(views, pixels, use)))


def test_calibration_recovers_the_skeleton(synthetic):
    skeleton, views, truth, _, _ = synthetic
    points = truth.copy()
    points[:, list(UNMEASURED)] = np.nan
    config = KeypointFitConfig()
    calibrated = calibrate_skeleton(points, config.trim, config.pelvis_above_hips,
                                    config.chest_along_trunk)
    np.testing.assert_allclose(calibrated.offsets, skeleton.offsets, atol=2e-3)
    pelvis, frame, chest, _ = torso_placement(points, -skeleton.offsets[J['r_hip'], 2],
                                              skeleton.offsets[J['chest'], 2])
    # The placement takes the trunk (hips -> shoulders) as the pelvis's z axis: exact with
    # a straight spine, a few mm off while the chest bends (0.1 rad here).
    np.testing.assert_allclose(pelvis, truth[:, J['pelvis']], atol=5e-3)
    np.testing.assert_allclose(np.linalg.det(frame), 1.0, atol=1e-9)


def test_fit_beats_dlt_on_noisy_synthetic_keypoints(synthetic):
    skeleton, views, truth, pixels, confidences = synthetic
    fit = KeypointSequenceFitter(views).fit(pixels, confidences)
    dlt = triangulate_keypoints(views, pixels, confidences > 0.5)
    dlt_cm = _median_cm(dlt, truth)
    model_cm = _median_cm(fit.positions, truth)
    refined_cm = _median_cm(fit.refined, truth)
    assert 0.4 < dlt_cm < 2.0
    assert model_cm < 0.8 * dlt_cm
    assert refined_cm < dlt_cm
    lengths = np.abs(fit.skeleton.bone_lengths - skeleton.bone_lengths)[KEYPOINT_JOINTS]
    assert lengths.max() < 0.02
    assert np.all(np.isfinite(fit.positions)) and np.all(np.isfinite(fit.costs))
    assert fit.keypoint_seen[:, KEYPOINT_JOINTS].all()
    assert not fit.keypoint_seen[:, list(UNMEASURED)].any()
    assert np.nanmedian(fit.residuals_px) < 8.0
    joints = fit_keypoints(views, pixels, confidences)
    assert np.all(np.isnan(joints[:, list(UNMEASURED)]))
    np.testing.assert_allclose(joints[:, KEYPOINT_JOINTS], fit.positions[:, KEYPOINT_JOINTS])


def test_fit_survives_a_frame_seen_by_one_view(synthetic):
    _, views, truth, pixels, confidences = synthetic
    pixels, confidences = pixels.copy(), confidences.copy()
    pixels[1, 20], confidences[1, 20] = np.nan, 0.0     # the second view loses the person
    confidences[:, 10, J['r_wrist']] = 0.2               # below min_confidence: not used
    fit = KeypointSequenceFitter(views).fit(pixels, confidences)
    assert not fit.keypoint_seen[10, J['r_wrist']]      # placed by the model, not reported
    assert np.all(np.isfinite(fit.positions[10, J['r_wrist']]))
    assert np.all(np.isnan(fit.measured_joints()[10, J['r_wrist']]))
    assert fit.keypoint_seen[20, KEYPOINT_JOINTS].all()  # one view still gives the joints
    one_view = 100.0 * np.linalg.norm(fit.positions[20] - truth[20], axis=-1)[KEYPOINT_JOINTS]
    assert np.median(one_view) < 5.0                     # depth from the previous pose


def test_fit_rejects_bad_shapes(synthetic):
    _, views, _, pixels, confidences = synthetic
    with pytest.raises(StereoMocapError, match='keypoints must be'):
        KeypointSequenceFitter(views).fit(pixels[:1], confidences[:1])
    with pytest.raises(StereoMocapError, match='min_confidence'):
        KeypointFitConfig(min_confidence=0.6, calibration_confidence=0.5)


def test_pose2sim_pair_as_the_bench_reports(shared_data):
    """cam_02 + cam_04, benchmarks/results/pose2sim.md: refined 3.15 cm, DLT 3.27 cm."""
    demo = bench_pose2sim.load_demo(shared_data / 'pose2sim_demo')
    pair = (1, 3)
    dlt = bench_pose2sim.error_stats(
        bench_pose2sim.run_method(demo, pair, bench_pose2sim.triangulate_opencv_dlt))
    model = bench_pose2sim.error_stats(bench_pose2sim.run_method(
        demo, pair, bench_pose2sim.METHODS[bench_pose2sim.SKELETON_FIT]))
    refined = bench_pose2sim.error_stats(bench_pose2sim.run_method(
        demo, pair, bench_pose2sim.METHODS[bench_pose2sim.SKELETON_FIT_REFINED]))
    assert refined.count == model.count == 14 * 100      # every joint with a keypoint, always
    assert refined.median_cm == pytest.approx(3.15, abs=0.05)
    assert model.median_cm == pytest.approx(3.33, abs=0.05)
    assert refined.median_cm < dlt.median_cm
    assert refined.p90_cm < dlt.p90_cm
