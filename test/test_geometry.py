"""Camera model, stereo epipolar geometry and camera_info YAML files."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.camera_info_yaml import (
    CameraInfo,
    read_camera_info,
    read_stereo_calibration,
    stereo_camera_infos,
    synthetic_rig,
    write_camera_info,
    write_stereo_calibration,
    write_synthetic_calibration,
)
from stereo_mocap.core.geometry.stereo import StereoRig

CALIBRATION_DIR = Path(__file__).resolve().parents[1] / 'config' / 'calibration'

PIXEL_TOL = 1e-6          # px, projection <-> undistortion round trips
OPENCV_TOL = 1e-9         # px, our projection against cv2.projectPoints
NORMALISED_TOL = 1e-9     # dimensionless, normalised image coordinates and epipolar residuals
ROUND_TRIP_TOL = 1e-9     # K, D, R, P, R and T (m) through a YAML file

DISTORTION = np.array([-0.25, 0.08, 1e-3, -5e-4, 0.0])
# rational_polynomial (k1, k2, p1, p2, k3, k4, k5, k6): a barrel lens (radial factor 0.75 at
# the image corners) whose r_d(r) stays monotonic past them, so undistortion is unique.
RATIONAL = np.array([0.2, 0.01, 8e-4, -6e-4, 0.002, 0.45, 0.06, 0.003])
MODELS = {'plumb_bob': DISTORTION, 'rational_polynomial': RATIONAL}


def distorted_camera(name='distorted', fx=512.0, fy=508.0, cx=322.7, cy=236.1,
                     distortion=DISTORTION):
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return PinholeCamera(640, 480, k, distortion, name=name)


def tilted_rig():
    """A distorted rig with a small rotation about all three axes and an off-axis baseline."""
    rotation = axis_rotation('z', np.radians(0.7)) @ axis_rotation('y', np.radians(-2.5)) \
        @ axis_rotation('x', np.radians(1.2))
    centre = np.array([0.31, 0.012, -0.008])   # right optical centre in the left frame, m
    left = distorted_camera('tilted_left')
    right = distorted_camera('tilted_right', fx=505.0, fy=503.5, cx=318.2, cy=243.9)
    right = dataclasses.replace(right, distortion=np.array([-0.21, 0.05, -4e-4, 7e-4, 0.01]))
    return StereoRig(left, right, rotation, -rotation @ centre)


RIGS = {
    'parallel': lambda: StereoRig.parallel(640, 480, 500.0, 0.3),
    'converged': lambda: StereoRig.converged(640, 480, 500.0, 0.3, vergence_deg=10.0),
    'tilted': tilted_rig,
}


def points_seen_by(camera, rng, count, depth=(0.5, 10.0)):
    """(M, 3) random points in front of ``camera`` whose projections fall inside its image."""
    # The normalised box is wider than the image so that the barrel-distorted border is covered.
    xy = rng.uniform([-1.0, -0.8], [1.0, 0.8], size=(count, 2))
    z = rng.uniform(*depth, size=(count, 1))
    points = np.hstack([xy * z, z])
    return points[camera.contains(camera.project(points))]


# --- single camera -------------------------------------------------------------------------


def test_distortion_is_monotonic_over_the_image():
    # The round trips below need undistortion to be unique: d r_d / d r > 0 up to the largest
    # radius any image pixel undistorts to.
    camera = distorted_camera()
    corners = np.array([[-0.5, -0.5], [639.5, -0.5], [-0.5, 479.5], [639.5, 479.5]])
    r_max = np.linalg.norm(camera.undistort_pixels(corners), axis=1).max()
    k1, k2, _, _, k3 = DISTORTION
    r = np.linspace(0.0, 1.2 * r_max, 1000)
    slope = 1.0 + 3.0 * k1 * r**2 + 5.0 * k2 * r**4 + 7.0 * k3 * r**6
    assert slope.min() > 0.1


@pytest.mark.parametrize('model', MODELS)
def test_project_undistort_reproject_round_trip(model):
    camera = distorted_camera(distortion=MODELS[model])
    assert camera.distortion_model == model
    rng = np.random.default_rng(1)
    points = points_seen_by(camera, rng, 20000)
    assert len(points) > 5000
    pixels = camera.project(points)
    # The samples reach the image corners, where the distortion is strongest.
    assert pixels[:, 0].min() < 5 and pixels[:, 0].max() > 634
    assert pixels[:, 1].min() < 5 and pixels[:, 1].max() > 474
    normalised = camera.undistort_pixels(pixels)
    np.testing.assert_allclose(normalised, points[:, :2] / points[:, 2:], rtol=0,
                               atol=NORMALISED_TOL)
    rays = np.hstack([normalised, np.ones((len(normalised), 1))])
    np.testing.assert_allclose(camera.project(rays * 3.7), pixels, rtol=0, atol=PIXEL_TOL)


@pytest.mark.parametrize('model', MODELS)
def test_undistort_project_round_trip_at_image_corners_and_edges(model):
    camera = distorted_camera(distortion=MODELS[model])
    u, v = np.meshgrid(np.linspace(-0.5, 639.5, 33), np.linspace(-0.5, 479.5, 25))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    normalised = camera.undistort_pixels(pixels)
    np.testing.assert_allclose(camera.distort_normalized(normalised), pixels, rtol=0,
                               atol=PIXEL_TOL)


def test_distortion_coefficient_counts_name_the_two_models():
    k = distorted_camera().camera_matrix
    assert PinholeCamera(640, 480, k, []).distortion_model == 'plumb_bob'
    for count in (4, 6, 14):
        with pytest.raises(CalibrationError, match=rf'expected 5 .*\(plumb_bob: .* or 8 '
                                                   rf'\(rational_polynomial: .*got {count}$'):
            PinholeCamera(640, 480, k, np.zeros(count))


def test_undistort_with_skewed_camera_matrix():
    # OpenCV's undistortion ignores K[0, 1]; ours must invert the skew that project applies.
    k = np.array([[510.0, 3.0, 320.0], [0.0, 505.0, 240.0], [0.0, 0.0, 1.0]])
    camera = PinholeCamera(640, 480, k, DISTORTION)
    pixels = np.random.default_rng(2).uniform([0.0, 0.0], [639.0, 479.0], size=(500, 2))
    np.testing.assert_allclose(camera.distort_normalized(camera.undistort_pixels(pixels)),
                               pixels, rtol=0, atol=PIXEL_TOL)


@pytest.mark.parametrize('model', MODELS)
def test_project_matches_opencv(model):
    camera = distorted_camera(distortion=MODELS[model])
    rng = np.random.default_rng(3)
    points = np.hstack([rng.uniform(-2.0, 2.0, (1000, 2)), rng.uniform(0.5, 10.0, (1000, 1))])
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.camera_matrix,
                                    camera.distortion)
    np.testing.assert_allclose(camera.project(points), expected.reshape(-1, 2), rtol=0,
                               atol=OPENCV_TOL)


@pytest.mark.parametrize('camera', [distorted_camera(), PinholeCamera.ideal(64, 48, 50.0)],
                         ids=['distorted', 'ideal'])
def test_pixel_rays_reproject_to_pixel_centres(camera):
    rays = camera.pixel_rays()
    assert rays.shape == (camera.height, camera.width, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=2), 1.0, rtol=0, atol=1e-12)
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height,
                                                                        dtype=float))
    reprojected = camera.project(rays.reshape(-1, 3)).reshape(camera.height, camera.width, 2)
    np.testing.assert_allclose(reprojected[..., 0], u, rtol=0, atol=PIXEL_TOL)
    np.testing.assert_allclose(reprojected[..., 1], v, rtol=0, atol=PIXEL_TOL)


def test_points_at_or_behind_the_camera_project_to_nan():
    camera = distorted_camera()
    points = np.array([[0.1, 0.2, 2.0], [0.1, 0.2, -2.0], [0.0, 0.0, 0.0], [1.0, 0.0, -1e-3]])
    pixels = camera.project(points)
    assert np.all(np.isfinite(pixels[0]))
    assert np.all(np.isnan(pixels[1:]))
    assert not np.any(camera.contains(pixels[1:]))
    assert np.all(np.isnan(camera.undistort_pixels(pixels[1:])))


def test_stereo_projection_is_nan_behind_either_camera():
    rig = StereoRig.converged(640, 480, 500.0, 0.3, vergence_deg=10.0)
    # In front of the left camera but behind the right one (far to the right, near z = 0).
    beside = np.array([[20.0, 0.0, 1.0]])
    assert rig.left_to_right(beside)[0, 2] < 0
    left, right = rig.project(beside)
    assert np.all(np.isfinite(left)) and np.all(np.isnan(right))


# --- stereo epipolar geometry --------------------------------------------------------------


def stereo_observations(rig, seed=4, count=4000):
    """Points seen by both cameras: (M, 3) left-frame points, left and right pixels."""
    rng = np.random.default_rng(seed)
    points = points_seen_by(rig.left, rng, count, depth=(1.5, 8.0))
    left, right = rig.project(points)
    seen = rig.right.contains(right)
    assert seen.sum() > 500
    return points[seen], left[seen], right[seen]


def homogeneous(xy):
    return np.hstack([xy, np.ones((len(xy), 1))])


def epipolar_distance_px(f, left_px, right_px):
    """Distance of each right pixel from the epipolar line ``F p_l`` of its left pixel."""
    lines = homogeneous(left_px) @ f.T
    return np.abs(np.sum(homogeneous(right_px) * lines, axis=1)) / np.linalg.norm(lines[:, :2],
                                                                                    axis=1)


def normalised_residual(m, left, right):
    """|y_r^T M y_l| / (|M| |y_r| |y_l|) for homogeneous rows ``left`` and ``right``."""
    return (np.abs(np.sum(right * (left @ m.T), axis=1))
            / (np.linalg.norm(m) * np.linalg.norm(left, axis=1) * np.linalg.norm(right, axis=1)))


@pytest.mark.parametrize('rig_name', ['parallel', 'converged', 'tilted'])
def test_fundamental_matrix_holds_for_corresponding_pixels(rig_name):
    rig = RIGS[rig_name]()
    _, left, right = stereo_observations(rig)
    # F relates undistorted pixels: undistort, then map back through K.
    left_ideal = homogeneous(rig.left.undistort_pixels(left)) @ rig.left.camera_matrix.T
    right_ideal = homogeneous(rig.right.undistort_pixels(right)) @ rig.right.camera_matrix.T
    f = rig.fundamental_matrix
    assert np.linalg.norm(f) == pytest.approx(1.0, abs=1e-12)
    assert normalised_residual(f, left_ideal, right_ideal).max() < NORMALISED_TOL
    distance = epipolar_distance_px(f, left_ideal[:, :2], right_ideal[:, :2])
    assert distance.max() < 1e-6
    # A wrong pairing is far from its epipolar line.
    wrong = np.roll(right_ideal, 1, axis=0)
    # (Pixel vectors are ~400 long, so a wrong pair's normalised residual is ~1e-4 to 1e-3.)
    assert np.median(normalised_residual(f, left_ideal, wrong)) > 1e-5
    assert np.median(epipolar_distance_px(f, left_ideal[:, :2], wrong[:, :2])) > 10.0


@pytest.mark.parametrize('rig_name', ['parallel', 'converged', 'tilted'])
def test_essential_matrix_holds_for_normalised_coordinates(rig_name):
    rig = RIGS[rig_name]()
    points, left, right = stereo_observations(rig)
    y_left = homogeneous(rig.left.undistort_pixels(left))
    y_right = homogeneous(rig.right.undistort_pixels(right))
    right_points = rig.left_to_right(points)
    np.testing.assert_allclose(y_right[:, :2], right_points[:, :2] / right_points[:, 2:],
                               rtol=0, atol=NORMALISED_TOL)
    e = rig.essential_matrix
    assert normalised_residual(e, y_left, y_right).max() < NORMALISED_TOL
    assert np.median(normalised_residual(e, y_left, np.roll(y_right, 1, axis=0))) > 1e-3


@pytest.mark.parametrize('rig_name', ['parallel', 'converged', 'tilted'])
def test_fundamental_and_essential_matrices_have_rank_two(rig_name):
    rig = RIGS[rig_name]()
    # F's two non-zero singular values differ by ~1/f for pixel coordinates, hence 1e-5.
    for m in (rig.fundamental_matrix, rig.essential_matrix):
        s = np.linalg.svd(m, compute_uv=False)
        assert s[2] / s[0] < 1e-12
        assert s[1] / s[0] > 1e-5
    # E has two equal singular values (the baseline length) for a unit-free rotation.
    s = np.linalg.svd(rig.essential_matrix, compute_uv=False)
    assert s[:2] == pytest.approx([rig.baseline_m] * 2, abs=1e-12)


def test_parallel_rig_epipolar_lines_are_image_rows():
    rig = StereoRig.parallel(640, 480, 500.0, 0.3)
    _, left, right = stereo_observations(rig)
    np.testing.assert_allclose(right[:, 1], left[:, 1], rtol=0, atol=1e-9)
    assert np.all(left[:, 0] > right[:, 0])


# --- camera_info YAML: round trips ---------------------------------------------------------


def assert_camera_equal(actual, expected):
    assert actual.size == expected.size
    assert actual.name == expected.name
    np.testing.assert_allclose(actual.camera_matrix, expected.camera_matrix, rtol=0,
                               atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(actual.distortion, expected.distortion, rtol=0,
                               atol=ROUND_TRIP_TOL)


def assert_info_equal(actual, expected):
    assert_camera_equal(actual.camera, expected.camera)
    np.testing.assert_allclose(actual.rectification, expected.rectification, rtol=0,
                               atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(actual.projection, expected.projection, rtol=0,
                               atol=ROUND_TRIP_TOL)


@pytest.mark.parametrize('model', MODELS)
def test_single_camera_round_trip_with_distortion(tmp_path, model):
    camera = distorted_camera('front_cam', distortion=MODELS[model])
    rectification = axis_rotation('x', 0.02) @ axis_rotation('y', -0.01)
    projection = np.array([[498.25, 0.0, 321.5, 0.0], [0.0, 498.25, 240.25, 0.0],
                           [0.0, 0.0, 1.0, 0.0]])
    info = CameraInfo(camera, rectification, projection)
    path = tmp_path / 'front.yaml'
    write_camera_info(path, info)
    assert_info_equal(read_camera_info(path), info)


def test_monocular_camera_info_round_trip(tmp_path):
    info = CameraInfo.monocular(distorted_camera('mono'))
    np.testing.assert_array_equal(info.rectification, np.eye(3))
    np.testing.assert_array_equal(info.projection[:, :3], info.camera.camera_matrix)
    path = tmp_path / 'mono.yaml'
    write_camera_info(path, info)
    assert_info_equal(read_camera_info(path), info)


@pytest.mark.parametrize('model', MODELS)
def test_written_file_has_the_camera_calibration_layout(tmp_path, model):
    path = tmp_path / 'cam.yaml'
    write_camera_info(path, CameraInfo.monocular(distorted_camera('cam',
                                                                  distortion=MODELS[model])))
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == ['image_width', 'image_height', 'camera_name', 'camera_matrix',
                         'distortion_model', 'distortion_coefficients', 'rectification_matrix',
                         'projection_matrix']
    assert doc['distortion_model'] == model
    coefficients = MODELS[model].size
    for key, shape in [('camera_matrix', (3, 3)), ('distortion_coefficients', (1, coefficients)),
                       ('rectification_matrix', (3, 3)), ('projection_matrix', (3, 4))]:
        assert (doc[key]['rows'], doc[key]['cols']) == shape
        assert len(doc[key]['data']) == shape[0] * shape[1]


@pytest.mark.parametrize('rig_name', ['parallel', 'converged', 'tilted'])
def test_stereo_round_trip(tmp_path, rig_name):
    rig = RIGS[rig_name]()
    left_path, right_path = tmp_path / 'left.yaml', tmp_path / 'right.yaml'
    write_stereo_calibration(rig, left_path, right_path)
    back = read_stereo_calibration(left_path, right_path)
    assert_camera_equal(back.left, rig.left)
    assert_camera_equal(back.right, rig.right)
    np.testing.assert_allclose(back.rotation, rig.rotation, rtol=0, atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(back.translation, rig.translation, rtol=0, atol=ROUND_TRIP_TOL)
    # Each file carries the rig's rectification, as camera_info consumers expect.
    expected_left, expected_right = stereo_camera_infos(rig)
    assert_info_equal(read_camera_info(left_path), expected_left)
    assert_info_equal(read_camera_info(right_path), expected_right)
    # Writing the recovered rig again gives the same files.
    write_stereo_calibration(back, tmp_path / 'left2.yaml', tmp_path / 'right2.yaml')
    assert_info_equal(read_camera_info(tmp_path / 'right2.yaml'), expected_right)


def test_parallel_right_projection_carries_minus_fx_times_baseline():
    _, right = stereo_camera_infos(StereoRig.parallel(640, 480, 500.0, 0.3))
    assert right.projection[0, 0] == pytest.approx(500.0, abs=1e-9)
    assert right.projection[0, 3] == pytest.approx(-150.0, abs=1e-9)
    np.testing.assert_allclose(right.projection[1:, 3], 0.0, atol=1e-12)


# --- committed synthetic calibration -------------------------------------------------------


def test_committed_synthetic_calibration_matches_the_parallel_rig(tmp_path):
    left_path = CALIBRATION_DIR / 'synthetic_left.yaml'
    right_path = CALIBRATION_DIR / 'synthetic_right.yaml'
    rig = StereoRig.parallel(640, 480, 500.0, 0.3)
    r1, r2, p1, p2 = rig.rectification()
    left, right = read_camera_info(left_path), read_camera_info(right_path)
    assert (left.camera.name, right.camera.name) == ('synthetic_left', 'synthetic_right')
    for info, camera, r, p in [(left, rig.left, r1, p1), (right, rig.right, r2, p2)]:
        assert info.camera.size == camera.size == (640, 480)
        np.testing.assert_allclose(info.camera.camera_matrix, camera.camera_matrix, rtol=0,
                                   atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(info.camera.distortion, camera.distortion, rtol=0,
                                   atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(info.rectification, r, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(info.projection, p, rtol=0, atol=ROUND_TRIP_TOL)
    back = read_stereo_calibration(left_path, right_path)
    np.testing.assert_allclose(back.rotation, np.eye(3), rtol=0, atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(back.translation, [-0.3, 0.0, 0.0], rtol=0, atol=ROUND_TRIP_TOL)
    # Byte for byte what the generator writes today.
    fresh = write_synthetic_calibration(tmp_path)
    hint = 'regenerate: python -m stereo_mocap.core.geometry.camera_info_yaml config/calibration'
    assert fresh[0].read_text() == left_path.read_text(), hint
    assert fresh[1].read_text() == right_path.read_text(), hint


def test_synthetic_rig_is_the_parallel_rig():
    rig, reference = synthetic_rig(), StereoRig.parallel(640, 480, 500.0, 0.3)
    np.testing.assert_array_equal(rig.rotation, reference.rotation)
    np.testing.assert_array_equal(rig.translation, reference.translation)
    np.testing.assert_array_equal(rig.left.camera_matrix, reference.left.camera_matrix)
    np.testing.assert_array_equal(rig.right.camera_matrix, reference.right.camera_matrix)


# --- camera_info YAML: hand-written files --------------------------------------------------

HAND_WRITTEN = """\
# Written by the ROS camera_calibration tool, then annotated by hand.
image_width: 1280
image_height: 720
camera_name: narrow_stereo/left   # the name the driver publishes
camera_matrix:
  rows: 3
  cols: 3
  data:
    - 912.48117
    - 0            # no skew
    - 641.33921
    - 0
    - 913.02255
    - 357.80164
    - 0
    - 0
    - 1
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.31734, 0.11840,
         2.0e-04, -1.2e-04, 0.00000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [ 0.99998709, -0.00111987,  0.00495607,
          0.00111700,  0.99999921,  0.00058149,
         -0.00495671, -0.00057595,  0.99998755]
projection_matrix:
  rows: 3
  cols: 4
  data: [880.45219, 0, 636.18002, 0, 0, 880.45219, 361.20941, 0, 0, 0, 1, 0]
"""


def test_reads_a_hand_written_camera_calibration_file(tmp_path):
    path = tmp_path / 'left.yaml'
    path.write_text(HAND_WRITTEN)
    info = read_camera_info(path)
    assert info.camera.size == (1280, 720)
    assert info.camera.name == 'narrow_stereo/left'
    np.testing.assert_allclose(info.camera.camera_matrix,
                               [[912.48117, 0, 641.33921], [0, 913.02255, 357.80164], [0, 0, 1]],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(info.camera.distortion, [-0.31734, 0.11840, 2e-4, -1.2e-4, 0.0],
                               rtol=0, atol=1e-12)
    # R is printed with 8 decimals; it is snapped to the nearest rotation.
    r = info.rectification
    np.testing.assert_allclose(r @ r.T, np.eye(3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r[0], [0.99998709, -0.00111987, 0.00495607], rtol=0, atol=1e-7)
    assert info.projection[0, 0] == 880.45219 and info.projection[1, 2] == 361.20941


def test_camera_name_defaults_to_the_file_stem(tmp_path):
    path = tmp_path / 'wrist_cam.yaml'
    path.write_text(HAND_WRITTEN.replace('camera_name: narrow_stereo/left', ''))
    assert read_camera_info(path).camera.name == 'wrist_cam'


def test_accepts_yaml_1_2_exponents_that_pyyaml_reads_as_strings(tmp_path):
    # yaml-cpp (camera_calibration_parsers) may write 1e-05; PyYAML (YAML 1.1) loads a string.
    path = tmp_path / 'left.yaml'
    path.write_text(HAND_WRITTEN.replace('2.0e-04, -1.2e-04', '2e-04, -1.2E-4'))
    np.testing.assert_allclose(read_camera_info(path).camera.distortion[2:4], [2e-4, -1.2e-4],
                               rtol=0, atol=1e-15)


def format_like_camera_calibration(info):
    """camera_calibration's text layout: K, D, P with 5 decimals, R with 8, block mappings."""
    def matrix(key, m, decimals):
        rows, cols = np.atleast_2d(m).shape
        data = ', '.join(f'{value:.{decimals}f}' for value in np.ravel(m))
        return f'{key}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n'
    camera = info.camera
    return (f'image_width: {camera.width}\nimage_height: {camera.height}\n'
            f'camera_name: {camera.name}\n' + matrix('camera_matrix', camera.camera_matrix, 5)
            + 'distortion_model: plumb_bob\n'
            + matrix('distortion_coefficients', camera.distortion, 5)
            + matrix('rectification_matrix', info.rectification, 8)
            + matrix('projection_matrix', info.projection, 5))


def test_reads_a_rounded_stereo_calibration(tmp_path):
    # Rounded R1, R2 are not exactly orthonormal; the rig is still recovered to the rounding.
    rig = tilted_rig()
    left_info, right_info = stereo_camera_infos(rig)
    left_path, right_path = tmp_path / 'left.yaml', tmp_path / 'right.yaml'
    left_path.write_text(format_like_camera_calibration(left_info))
    right_path.write_text(format_like_camera_calibration(right_info))
    back = read_stereo_calibration(left_path, right_path)
    np.testing.assert_allclose(back.rotation, rig.rotation, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.translation, rig.translation, rtol=0, atol=1e-6)


# --- camera_info YAML: bad input -----------------------------------------------------------


def valid_doc():
    _, right = stereo_camera_infos(synthetic_rig())
    return {
        'image_width': 640,
        'image_height': 480,
        'camera_name': 'cam',
        'camera_matrix': {'rows': 3, 'cols': 3,
                          'data': [500.0, 0.0, 319.5, 0.0, 500.0, 239.5, 0.0, 0.0, 1.0]},
        'distortion_model': 'plumb_bob',
        'distortion_coefficients': {'rows': 1, 'cols': 5, 'data': DISTORTION.tolist()},
        'rectification_matrix': {'rows': 3, 'cols': 3, 'data': np.eye(3).ravel().tolist()},
        'projection_matrix': {'rows': 3, 'cols': 4,
                              'data': right.projection.ravel().tolist()},
    }


def set_entry(key, value):
    def mutate(doc):
        doc[key] = value
    return mutate


def set_item(key, field, value):
    def mutate(doc):
        doc[key][field] = value
    return mutate


def set_data(key, index, value):
    def mutate(doc):
        doc[key]['data'][index] = value
    return mutate


def delete(key):
    def mutate(doc):
        del doc[key]
    return mutate


REQUIRED_KEYS = ['image_width', 'image_height', 'camera_matrix', 'distortion_model',
                 'distortion_coefficients', 'rectification_matrix', 'projection_matrix']

# (id, mutation of valid_doc(), key the message must name, further text it must contain)
BAD_DOCS = [
    *[(f'missing-{key}', delete(key), key, 'missing') for key in REQUIRED_KEYS],
    ('K-3x4', lambda d: d['camera_matrix'].update(cols=4, data=list(range(1, 13))),
     'camera_matrix', 'expected rows: 3, cols: 3 with 9 numbers, got rows: 3, cols: 4'),
    ('K-8-numbers', lambda d: d['camera_matrix']['data'].pop(), 'camera_matrix',
     'with 8 numbers'),
    ('K-no-rows', lambda d: d['camera_matrix'].pop('rows'), 'camera_matrix', 'rows: None'),
    ('K-rows-string', set_item('camera_matrix', 'rows', 'three'), 'camera_matrix',
     "rows: 'three'"),
    ('K-flat-list', set_entry('camera_matrix', [500.0, 0, 319.5, 0, 500.0, 239.5, 0, 0, 1]),
     'camera_matrix', 'expected a mapping'),
    ('K-data-scalar', set_item('camera_matrix', 'data', 500.0), 'camera_matrix', 'data: 500.0'),
    ('K-text', set_data('camera_matrix', 2, 'abc'), 'camera_matrix', "data[2]"),
    ('K-null', set_data('camera_matrix', 0, None), 'camera_matrix', 'None'),
    ('K-bool', set_data('camera_matrix', 4, True), 'camera_matrix', 'True'),
    ('K-nested-list', set_data('camera_matrix', 4, [1.0]), 'camera_matrix', 'data[4]'),
    ('K-zero-fx', set_data('camera_matrix', 0, 0.0), 'camera_matrix', 'focal lengths > 0'),
    ('K-bad-last-row', set_data('camera_matrix', 8, 2.0), 'camera_matrix', 'expected'),
    ('D-4-coefficients', set_entry('distortion_coefficients',
                                   {'rows': 1, 'cols': 4, 'data': [0.1, 0.0, 0.0, 0.0]}),
     'distortion_coefficients', 'expected rows: 1, cols: 5 with 5 numbers'),
    ('D-column', lambda d: d['distortion_coefficients'].update(rows=5, cols=1),
     'distortion_coefficients', 'got rows: 5, cols: 1'),
    ('D-nan', set_data('distortion_coefficients', 0, float('nan')),
     'distortion_coefficients', 'nan'),
    ('D-nan-text', set_data('distortion_coefficients', 0, 'nan'), 'distortion_coefficients',
     'finite number'),
    ('R-3x4', lambda d: d['rectification_matrix'].update(cols=4), 'rectification_matrix',
     'expected rows: 3, cols: 3'),
    ('R-not-rotation', set_item('rectification_matrix', 'data', [2.0, 0, 0, 0, 2, 0, 0, 0, 2]),
     'rectification_matrix', 'rotation'),
    ('R-reflection', set_item('rectification_matrix', 'data', [-1.0, 0, 0, 0, 1, 0, 0, 0, 1]),
     'rectification_matrix', 'det'),
    ('P-3x3', set_entry('projection_matrix', {'rows': 3, 'cols': 3,
                                              'data': [500.0, 0, 319.5, 0, 500, 239.5, 0, 0, 1]}),
     'projection_matrix', 'expected rows: 3, cols: 4 with 12 numbers, got rows: 3, cols: 3'),
    ('P-inf', set_data('projection_matrix', 3, float('-inf')), 'projection_matrix', 'inf'),
    ('P-zero', set_item('projection_matrix', 'data', [0.0] * 12), 'projection_matrix',
     'focal lengths > 0'),
    ('P-Tz', set_data('projection_matrix', 11, 0.5), 'projection_matrix', 'P[2, 3]'),
    ('width-zero', set_entry('image_width', 0), 'image_width', 'got 0'),
    ('height-negative', set_entry('image_height', -480), 'image_height', 'got -480'),
    ('width-fraction', set_entry('image_width', 640.5), 'image_width', '640.5'),
    ('width-text', set_entry('image_width', '640'), 'image_width', "'640'"),
    ('width-bool', set_entry('image_width', True), 'image_width', 'True'),
    ('model-rational-with-5', set_entry('distortion_model', 'rational_polynomial'),
     'distortion_coefficients', 'cols: 8 with 8 numbers (distortion_model rational_polynomial '
     'has 8), got rows: 1, cols: 5'),
    ('model-equidistant', set_entry('distortion_model', 'equidistant'), 'distortion_model',
     "expected 'plumb_bob' or 'rational_polynomial', got 'equidistant'"),
    ('name-mapping', set_entry('camera_name', {'a': 1}), 'camera_name', 'expected a string'),
]


@pytest.mark.parametrize('mutate, key, detail', [case[1:] for case in BAD_DOCS],
                         ids=[case[0] for case in BAD_DOCS])
def test_bad_camera_info_is_rejected(tmp_path, mutate, key, detail):
    doc = valid_doc()
    mutate(doc)
    path = tmp_path / 'left.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(CalibrationError) as caught:
        read_camera_info(path)
    message = str(caught.value)
    assert str(path) in message and key in message and detail in message, message


BAD_TEXTS = [
    ('yaml-syntax', 'image_width: 640\ncamera_matrix: {rows: 3, cols: [3\n', 'not valid YAML'),
    ('yaml-tab-indent', 'image_width: 640\ncamera_matrix:\n\trows: 3\n', 'not valid YAML'),
    ('yaml-python-tag', 'image_width: !!python/object:os.system ls\n', 'not valid YAML'),
    ('empty', '', 'empty file'),
    ('top-level-list', '- 1\n- 2\n', 'got a list'),
    ('top-level-scalar', 'plumb_bob\n', 'got a str'),
    ('not-utf8', b'\xff\xfe\x00image_width', 'cannot read'),
]


@pytest.mark.parametrize('text, detail', [case[1:] for case in BAD_TEXTS],
                         ids=[case[0] for case in BAD_TEXTS])
def test_unparsable_camera_info_is_rejected(tmp_path, text, detail):
    path = tmp_path / 'left.yaml'
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(CalibrationError) as caught:
        read_camera_info(path)
    assert str(path) in str(caught.value) and detail in str(caught.value), str(caught.value)


def test_yaml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / 'left.yaml'
    path.write_text('image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: [3\n')
    with pytest.raises(CalibrationError, match='line 4'):
        read_camera_info(path)


def test_missing_and_unreadable_files_are_rejected(tmp_path):
    with pytest.raises(CalibrationError, match='nowhere.yaml: camera_info file not found'):
        read_camera_info(tmp_path / 'nowhere.yaml')
    with pytest.raises(CalibrationError, match='cannot read'):
        read_camera_info(tmp_path)
    with pytest.raises(CalibrationError, match='cannot write'):
        write_camera_info(tmp_path / 'no' / 'such' / 'dir.yaml',
                          CameraInfo.monocular(distorted_camera()))


def write_pair(tmp_path, mutate_left=None, mutate_right=None):
    left_info, right_info = stereo_camera_infos(synthetic_rig())
    paths = tmp_path / 'left.yaml', tmp_path / 'right.yaml'
    for path, info, mutate in zip(paths, (left_info, right_info), (mutate_left, mutate_right),
                                  strict=True):
        write_camera_info(path, info)
        if mutate is not None:
            doc = yaml.safe_load(path.read_text())
            mutate(doc)
            path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return paths


def resize(width, height):
    def mutate(doc):
        doc['image_width'], doc['image_height'] = width, height
    return mutate


# (id, left mutation, right mutation, file the message must name, key, further text)
BAD_PAIRS = [
    ('sizes-differ', None, resize(1280, 720), 'right.yaml', 'image_width',
     'expected 640x480'),
    ('no-baseline', None, set_data('projection_matrix', 3, 0.0), 'right.yaml',
     'projection_matrix', 'non-zero baseline'),
    ('swapped', set_data('projection_matrix', 3, -150.0), set_data('projection_matrix', 3, 0.0),
     'left.yaml', 'projection_matrix', 'swapped'),
    ('bad-right-file', None, delete('rectification_matrix'), 'right.yaml',
     'rectification_matrix', 'missing'),
    ('bad-left-file', set_item('camera_matrix', 'cols', 4), None, 'left.yaml', 'camera_matrix',
     'cols: 4'),
]


@pytest.mark.parametrize('mutate_left, mutate_right, file_name, key, detail',
                         [case[1:] for case in BAD_PAIRS], ids=[case[0] for case in BAD_PAIRS])
def test_bad_stereo_pair_is_rejected(tmp_path, mutate_left, mutate_right, file_name, key,
                                     detail):
    left_path, right_path = write_pair(tmp_path, mutate_left, mutate_right)
    with pytest.raises(CalibrationError) as caught:
        read_stereo_calibration(left_path, right_path)
    message = str(caught.value)
    assert str(tmp_path / file_name) in message and key in message and detail in message, \
        message


def test_missing_stereo_file_is_rejected(tmp_path):
    left_path, _ = write_pair(tmp_path)
    with pytest.raises(CalibrationError, match='absent.yaml: camera_info file not found'):
        read_stereo_calibration(left_path, tmp_path / 'absent.yaml')


def test_camera_info_rejects_wrong_matrix_shapes():
    camera = distorted_camera()
    with pytest.raises(CalibrationError, match='rectification'):
        CameraInfo(camera, np.eye(4), np.zeros((3, 4)))
    with pytest.raises(CalibrationError, match='projection'):
        CameraInfo(camera, np.eye(3), np.zeros((3, 3)))
