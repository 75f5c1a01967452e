import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import REPO_ROOT

from stereo_mocap.cli import calibrate
from stereo_mocap.core.calibration.board import Board, common_corners
from stereo_mocap.core.calibration.stereo_calibration import (
    StereoCalibrationConfig,
    calibrate_stereo,
    detect_views,
)
from stereo_mocap.core.calibration.synthetic import (
    BoardRenderConfig,
    distorted_rig,
    random_board_poses,
    render_stereo_views,
)
from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera_info_yaml import (
    read_camera_info,
    read_stereo_calibration,
    write_stereo_calibration,
)
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import triangulate

FOCAL_PX = 600.0
BASELINE_M = 0.3
CHESSBOARD = Board('chessboard', 9, 6, 0.04)
CHARUCO = Board('charuco', 7, 5, 0.05, 0.035)


def _rig(vergence_deg: float) -> StereoRig:
    base = StereoRig.converged(640, 480, FOCAL_PX, BASELINE_M, vergence_deg)
    return distorted_rig(base, FOCAL_PX, (5.0, -4.0), [-0.16, 0.03, 0.0012, -0.0008, 0.0],
                         [-0.12, 0.02, -0.0006, 0.001, 0.0])


def _pairs(images):
    return [(f'pair {i}', left, right) for i, (left, right) in enumerate(images)]


@pytest.fixture(scope='module')
def parallel_chessboard():
    rig = _rig(0.0)
    return rig, render_stereo_views(rig, CHESSBOARD, random_board_poses(rig, CHESSBOARD, 15))


@pytest.fixture(scope='module')
def converged_chessboard():
    rig = _rig(6.0)
    poses = random_board_poses(rig, CHESSBOARD, 15, seed=3)
    return rig, render_stereo_views(rig, CHESSBOARD, poses)


@pytest.fixture(scope='module')
def parallel_charuco():
    rig = _rig(0.0)
    poses = random_board_poses(rig, CHARUCO, 15, seed=5)
    return rig, render_stereo_views(rig, CHARUCO, poses)


def _assert_recovers(rig, calibration):
    for truth, found in ((rig.left, calibration.rig.left), (rig.right, calibration.rig.right)):
        k_true, k = truth.camera_matrix, found.camera_matrix
        assert abs(k[0, 0] / k_true[0, 0] - 1) < 0.005
        assert abs(k[1, 1] / k_true[1, 1] - 1) < 0.005
    assert abs(calibration.rig.baseline_m / BASELINE_M - 1) < 0.01
    angle = np.arccos(np.clip((np.trace(rig.rotation.T @ calibration.rig.rotation) - 1) / 2,
                              -1, 1))
    assert np.degrees(angle) < 0.2
    for rms in (calibration.rms_left, calibration.rms_right, calibration.rms_stereo,
                calibration.rms_left_mono, calibration.rms_right_mono):
        assert rms < 0.3
    assert len(calibration.selection.held_out) >= 2
    assert np.median(calibration.held_out_epipolar_px) < 0.3


@pytest.mark.parametrize('case', ['parallel_chessboard', 'converged_chessboard',
                                  'parallel_charuco'])
def test_recovers_the_rig(case, request):
    rig, images = request.getfixturevalue(case)
    board = CHARUCO if 'charuco' in case else CHESSBOARD
    calibration = calibrate_stereo(detect_views(_pairs(images), board), board)
    _assert_recovers(rig, calibration)


def test_yaml_pair_round_trip(parallel_chessboard, tmp_path):
    _, images = parallel_chessboard
    calibration = calibrate_stereo(detect_views(_pairs(images), CHESSBOARD), CHESSBOARD)
    left_path, right_path = tmp_path / 'left.yaml', tmp_path / 'right.yaml'
    calibration.write_camera_infos(left_path, right_path)
    loaded = read_stereo_calibration(left_path, right_path)
    np.testing.assert_allclose(loaded.left.camera_matrix, calibration.rig.left.camera_matrix)
    np.testing.assert_allclose(loaded.right.distortion, calibration.rig.right.distortion)
    np.testing.assert_allclose(loaded.rotation, calibration.rig.rotation, atol=1e-9)
    np.testing.assert_allclose(loaded.translation, calibration.rig.translation, atol=1e-9)
    left_p = read_camera_info(left_path).projection
    right_p = read_camera_info(right_path).projection
    assert left_p[0, 3] == 0.0 and left_p[1, 3] == 0.0
    assert right_p[0, 3] == pytest.approx(-right_p[0, 0] * calibration.rig.baseline_m,
                                          rel=1e-9)
    assert right_p[0, 3] < 0


def test_too_few_views(parallel_chessboard):
    _, images = parallel_chessboard
    with pytest.raises(CalibrationError, match=r'too few views.* 4 of 4 .*at least 8'):
        calibrate_stereo(detect_views(_pairs(images[:4]), CHESSBOARD), CHESSBOARD)


def test_board_missing_in_one_camera(parallel_chessboard):
    _, images = parallel_chessboard
    blank = np.full_like(images[0][1], 110)
    pairs = [(f'pair {i}', left, blank) for i, (left, _) in enumerate(images[:10])]
    with pytest.raises(CalibrationError,
                       match=r'never found in the right camera .*check the board arguments'):
        calibrate_stereo(detect_views(pairs, CHESSBOARD), CHESSBOARD)


def test_wrong_board_arguments(parallel_chessboard):
    _, images = parallel_chessboard
    board = Board('chessboard', 7, 6, 0.04)
    with pytest.raises(CalibrationError, match='not found in any .*check the board'):
        calibrate_stereo(detect_views(_pairs(images[:5]), board), board)


def test_image_sizes_differ(parallel_chessboard):
    _, images = parallel_chessboard
    left, right = images[0]
    with pytest.raises(CalibrationError, match='image sizes differ between the cameras'):
        detect_views([('a', left, cv2.resize(right, (320, 240)))], CHESSBOARD)
    small = cv2.resize(left, (320, 240))
    with pytest.raises(CalibrationError, match='differs from 640x480 of the first pair'):
        detect_views([('a', left, right), ('b', small, small)], CHESSBOARD)


def test_symmetric_chessboard_refused():
    with pytest.raises(CalibrationError, match='symmetric under a half turn'):
        Board('chessboard', 8, 6, 0.04)


def test_too_few_distinct_views(parallel_chessboard):
    _, images = parallel_chessboard
    repeated = [images[0]] * 12
    config = StereoCalibrationConfig()
    with pytest.raises(CalibrationError, match='only 1 distinct views'):
        calibrate_stereo(detect_views(_pairs(repeated), CHESSBOARD), CHESSBOARD, config)


def _write_folders(root, images):
    for side, index in (('left', 0), ('right', 1)):
        (root / side).mkdir()
        for i, pair in enumerate(images):
            cv2.imwrite(str(root / side / f'{i:03d}.png'), pair[index])


def _run_cli(*args):
    return subprocess.run([sys.executable, '-m', 'stereo_mocap.cli.calibrate', *args],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)


def test_cli_writes_calibration_and_report(converged_chessboard, tmp_path):
    rig, images = converged_chessboard
    _write_folders(tmp_path, images)
    out = tmp_path / 'out'
    result = _run_cli('--left', str(tmp_path / 'left'), '--right', str(tmp_path / 'right/*.png'),
                      '--cols', '9', '--rows', '6', '--square', '0.04', '--out', str(out))
    assert result.returncode == 0, result.stderr
    for name in ('left.yaml', 'right.yaml', 'report.md', 'coverage.png', 'per_view_error.png'):
        assert (out / name).is_file(), name
    loaded = read_stereo_calibration(out / 'left.yaml', out / 'right.yaml')
    assert abs(loaded.baseline_m / BASELINE_M - 1) < 0.01
    report = (out / 'report.md').read_text()
    assert 'held-out epipolar error' in report and 'RMS reprojection' in report
    assert cv2.imread(str(out / 'coverage.png')).shape == (480, 1280, 3)
    assert 'detecting the board [' in result.stderr


def test_cli_bad_input_exits_2(converged_chessboard, tmp_path):
    _, images = converged_chessboard
    _write_folders(tmp_path, images[:3])
    result = _run_cli('--left', str(tmp_path / 'left'), '--right', str(tmp_path / 'right'),
                      '--cols', '9', '--rows', '6', '--square', '0.04',
                      '--out', str(tmp_path / 'out'))
    assert result.returncode == 2
    assert 'too few views' in result.stderr and 'Traceback' not in result.stderr
    (tmp_path / 'right' / '000.png').unlink()
    result = _run_cli('--left', str(tmp_path / 'left'), '--right', str(tmp_path / 'right'),
                      '--cols', '9', '--rows', '6', '--square', '0.04')
    assert result.returncode == 2
    assert '3 left images' in result.stderr and '2 right images' in result.stderr


def test_cli_reads_two_videos_with_step(parallel_chessboard, tmp_path):
    _, images = parallel_chessboard
    for side, index in (('left', 0), ('right', 1)):
        writer = cv2.VideoWriter(str(tmp_path / f'{side}.avi'), cv2.VideoWriter_fourcc(*'MJPG'),
                                 10, (640, 480))
        assert writer.isOpened()
        for pair in images[:10]:
            for _ in range(2):   # each pose twice: --step 2 reads each once
                writer.write(cv2.cvtColor(pair[index], cv2.COLOR_GRAY2BGR))
        writer.release()
    out = tmp_path / 'out'
    result = _run_cli('--left-video', str(tmp_path / 'left.avi'), '--right-video',
                      str(tmp_path / 'right.avi'), '--step', '2', '--cols', '9', '--rows', '6',
                      '--square', '0.04', '--out', str(out))
    assert result.returncode == 0, result.stderr
    assert 'image pairs read: 10' in result.stdout
    assert read_stereo_calibration(out / 'left.yaml', out / 'right.yaml').baseline_m > 0.29
    result = _run_cli('--left-video', str(tmp_path / 'missing.avi'), '--right-video',
                      str(tmp_path / 'right.avi'), '--cols', '9', '--rows', '6',
                      '--square', '0.04')
    assert result.returncode == 2 and 'cannot be opened' in result.stderr


# ------------------------------------------------------------------------------ bag input

BAG_START_NS = 1_700_000_000_000_000_000
BAG_PERIOD_NS = 100_000_000
RIGHT_LATE_NS = 400_000     # the right camera's stamps 0.4 ms after the left's: not synced


def _write_bag(path, images, colour_right=False, extra_topics=()):
    """A bag of the pairs on /stereo/{left,right}/image_raw (right bgr8 if ``colour_right``)
    and their PNGs on .../image_raw/compressed, the right stamps RIGHT_LATE_NS late, with a
    left image before the first pair that has no partner; ``extra_topics``: (topic, message)
    written once each."""
    from stereo_mocap.ros import conversions
    from stereo_mocap.ros.bag_io import BagWriter

    with BagWriter(path) as bag:
        for side in ('left', 'right'):
            bag.add_topic(f'/stereo/{side}/image_raw', 'sensor_msgs/msg/Image')
            bag.add_topic(f'/stereo/{side}/image_raw/compressed',
                          'sensor_msgs/msg/CompressedImage')
        for topic, message in extra_topics:
            bag.add_topic(topic, type(message))
            bag.write(topic, message, BAG_START_NS)
        lone = conversions.array_to_image(images[0][0], 'mono8', BAG_START_NS, 'left')
        bag.write('/stereo/left/image_raw', lone, BAG_START_NS)
        for i, pair in enumerate(images):
            for side, pixels, late in (('left', pair[0], 0), ('right', pair[1], RIGHT_LATE_NS)):
                stamp = BAG_START_NS + (i + 1) * BAG_PERIOD_NS + late
                if side == 'right' and colour_right:
                    raw = conversions.array_to_image(cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR),
                                                     'bgr8', stamp, side)
                else:
                    raw = conversions.array_to_image(pixels, 'mono8', stamp, side)
                bag.write(f'/stereo/{side}/image_raw', raw, stamp)
                bag.write(f'/stereo/{side}/image_raw/compressed',
                          conversions.array_to_compressed(pixels, 'png', stamp, side), stamp)
    return path


def test_cli_calibrates_from_a_bags_raw_or_compressed_topics(parallel_chessboard, tmp_path,
                                                             capsys):
    rig, images = parallel_chessboard
    bag = _write_bag(tmp_path / 'bag', images, colour_right=True)
    board = ['--cols', '9', '--rows', '6', '--square', '0.04']
    # Raw and compressed topics; and --distortion reaches the fit and the YAMLs.
    for suffix, model in (('', 'plumb_bob'), ('/compressed', 'plumb_bob'),
                          ('', 'rational_polynomial')):
        out = tmp_path / f'out{suffix.replace("/", "_")}_{model}'
        code = calibrate.main(['--bag', str(bag), '--left-topic',
                               f'/stereo/left/image_raw{suffix}', '--right-topic',
                               f'/stereo/right/image_raw{suffix}', *board, '--distortion',
                               model, '--out', str(out)])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        lone = 0 if suffix else 1     # the lone left image is raw only
        assert (f'{len(images)} pairs from bag {bag} (/stereo/left/image_raw{suffix}, '
                f'/stereo/right/image_raw{suffix}); unpaired images: {lone} left, 0 right'
                in captured.err)
        loaded = read_stereo_calibration(out / 'left.yaml', out / 'right.yaml')
        assert loaded.left.distortion_model == loaded.right.distortion_model == model
        for truth, found in ((rig.left, loaded.left), (rig.right, loaded.right)):
            for i in (0, 1):
                assert abs(found.camera_matrix[i, i] / truth.camera_matrix[i, i] - 1) < 0.005
        assert abs(loaded.baseline_m / BASELINE_M - 1) < 0.01
        assert f'image pairs read: {len(images)}' in captured.out
    # --step 3 takes every third pair: too few views then, the usual exit 2.
    code = calibrate.main(['--bag', str(bag), '--step', '3', *board, '--out', str(out)])
    assert code == 2 and 'too few views' in capsys.readouterr().err


def test_bag_input_errors_name_the_problem(parallel_chessboard, tmp_path, capsys):
    from sensor_msgs.msg import CameraInfo

    from stereo_mocap.ros import conversions
    from stereo_mocap.ros.bag_image_pairs import BagImagePairs

    small = [(cv2.resize(a, (64, 48)), cv2.resize(b, (64, 48)))
             for a, b in parallel_chessboard[1][:3]]
    depth = conversions.array_to_image(np.zeros((48, 64), np.uint16), 'mono16', BAG_START_NS,
                                       'depth')
    bag = _write_bag(tmp_path / 'bag', small, extra_topics=[
        ('/depth/image_raw', depth), ('/stereo/left/camera_info', CameraInfo())])
    with pytest.raises(CalibrationError, match=r'has no topic /cam/left; its image topics: '
                                               r'/depth/image_raw \(Image, 1 msgs\), '
                                               r'/stereo/left/image_raw \(Image, 4 msgs\), '
                                               r'/stereo/left/image_raw/compressed '
                                               r'\(CompressedImage, 3 msgs\), .*--left-topic'):
        BagImagePairs.open(bag, '/cam/left', '/stereo/right/image_raw')
    with pytest.raises(CalibrationError, match=r'camera_info holds sensor_msgs/msg/CameraInfo, '
                                               r'not images'):
        BagImagePairs.open(bag, '/stereo/left/camera_info', '/stereo/right/image_raw')
    with pytest.raises(CalibrationError, match=r"/depth/image_raw, image stamped "
                                               r"1700000000.000000000 s: image encoding: "
                                               r"expected .*got 'mono16'; calibrate reads "
                                               r"mono8 / bgr8 / rgb8 images, or JPEG / PNG"):
        BagImagePairs.open(bag, '/depth/image_raw', '/stereo/right/image_raw')
    code = calibrate.main(['--bag', str(bag), '--tolerance', '0.0001', '--cols', '9',
                           '--rows', '6', '--square', '0.04'])
    error = capsys.readouterr().err
    assert code == 2 and 'Traceback' not in error
    assert ('no left/right pair within the tolerance of 0.1 ms: 4 images on '
            '/stereo/left/image_raw, 3 on /stereo/right/image_raw, the closest stamps 0.400 ms '
            'apart; raise --tolerance') in error
    pairs = BagImagePairs.open(bag, '/stereo/left/image_raw', '/stereo/right/image_raw')
    assert pairs.stamps == tuple((BAG_START_NS + i * BAG_PERIOD_NS,
                                  BAG_START_NS + i * BAG_PERIOD_NS + RIGHT_LATE_NS)
                                 for i in (1, 2, 3))
    labels = [label for label, left, right in pairs]
    assert labels == ['1700000000.100000000 s', '1700000000.200000000 s',
                      '1700000000.300000000 s']


# ------------------------------------------------------------------------- rational_polynomial

WIDE_FOCAL_PX = 400.0
WIDE_BOARD = Board('chessboard', 9, 6, 0.06)
# A wide barrel lens (radial factor about 0.6 at the image corners) of the rational model:
# plumb_bob's polynomial in r^2 cannot follow it.
WIDE_LEFT = [0.8, 0.1, 8e-4, -6e-4, 0.0, 1.6, 0.5, 0.02]
WIDE_RIGHT = [0.7, 0.08, -5e-4, 7e-4, 0.0, 1.45, 0.42, 0.015]


def _triangulation_error_m(rig, calibration, poses):
    """(K,) distance of every board corner both cameras found, triangulated through ``rig``,
    from its true place, metres."""
    errors = []
    for i in calibration.views.both:
        ids, left_px, right_px = common_corners(calibration.views.left[i],
                                                calibration.views.right[i])
        truth = calibration.board.object_points[ids] @ poses[i].rotation.T + poses[i].translation
        errors.append(np.linalg.norm(triangulate(rig, left_px, right_px).points - truth, axis=1))
    return np.concatenate(errors)


def test_rational_model_fits_a_wide_lens_plumb_bob_cannot_and_round_trips(tmp_path):
    from stereo_mocap.ros import conversions

    rig = distorted_rig(StereoRig.converged(640, 480, WIDE_FOCAL_PX, BASELINE_M, 0.0),
                        WIDE_FOCAL_PX, (3.0, -2.0), WIDE_LEFT, WIDE_RIGHT)
    poses = random_board_poses(rig, WIDE_BOARD, 12, seed=7, distance_m=(0.6, 1.1))
    # One sample per pixel: a quarter of the rendering time; the corners alias a little
    # (0.17 px RMS where 2 x 2 samples give 0.07), the same for both models.
    images = render_stereo_views(rig, WIDE_BOARD, poses, BoardRenderConfig(supersampling=1))
    views = detect_views(_pairs(images), WIDE_BOARD)
    plumb_bob = calibrate_stereo(views, WIDE_BOARD)
    rational = calibrate_stereo(views, WIDE_BOARD,
                                StereoCalibrationConfig(distortion_model='rational_polynomial'))
    assert rational.rig.left.distortion_model == 'rational_polynomial'
    assert rational.rig.right.distortion.shape == (8,)
    assert plumb_bob.rig.left.distortion.shape == (5,)
    # Not worse, camera by camera, alone and jointly; here far better.
    for name in ('rms_left_mono', 'rms_right_mono', 'rms_left', 'rms_right', 'rms_stereo'):
        assert getattr(rational, name) <= getattr(plumb_bob, name), name
    assert rational.rms_stereo < 0.6 * plumb_bob.rms_stereo
    for truth, found in ((rig.left, rational.rig.left), (rig.right, rational.rig.right)):
        for i in (0, 1):
            assert abs(found.camera_matrix[i, i] / truth.camera_matrix[i, i] - 1) < 0.005
    assert abs(rational.rig.baseline_m / BASELINE_M - 1) < 0.01

    # The camera_info pair carries the model; read back, and relayed as the messages the
    # triangulator receives, it is the same rig, and it triangulates the corners.
    left_yaml, right_yaml = tmp_path / 'left.yaml', tmp_path / 'right.yaml'
    rational.write_camera_infos(left_yaml, right_yaml)
    assert 'distortion_model: rational_polynomial' in left_yaml.read_text()
    loaded = read_stereo_calibration(left_yaml, right_yaml)
    relayed = conversions.stereo_rig_from_camera_infos(*(
        conversions.camera_info_to_msg(read_camera_info(path), 0, path.stem)
        for path in (left_yaml, right_yaml)))
    for rig_read in (loaded, relayed):
        np.testing.assert_allclose(rig_read.left.distortion, rational.rig.left.distortion,
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(rig_read.right.distortion, rational.rig.right.distortion,
                                   rtol=0, atol=1e-12)
    error_rational = _triangulation_error_m(relayed, rational, poses)
    error_plumb_bob = _triangulation_error_m(plumb_bob.rig, plumb_bob, poses)
    assert np.sqrt(np.mean(error_rational ** 2)) < 0.004
    assert np.sqrt(np.mean(error_rational ** 2)) < 0.2 * np.sqrt(np.mean(error_plumb_bob ** 2))

    # The true rig through its YAML pair: raw pixels undistort to the true rays exactly.
    write_stereo_calibration(rig, left_yaml, right_yaml)
    true_read = read_stereo_calibration(left_yaml, right_yaml)
    corners = WIDE_BOARD.object_points @ poses[0].rotation.T + poses[0].translation
    for camera, read, points in ((rig.left, true_read.left, corners),
                                 (rig.right, true_read.right,
                                  corners @ rig.rotation.T + rig.translation)):
        np.testing.assert_allclose(read.undistort_pixels(camera.project(points)),
                                   points[:, :2] / points[:, 2:], rtol=0, atol=1e-9)
