"""ROS message <-> array conversions (stereo_mocap.ros.conversions), on real message classes.

No ROS graph is needed: messages are built, converted and serialised in-process.
"""

import array
import dataclasses
import json
import math
import time

import cv2
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo as CameraInfoMsg
from sensor_msgs.msg import Image, JointState, PointCloud2, PointField
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from stereo_mocap.core.body.joint_angles import DOF_NAMES, NUM_DOFS, SkeletonPose
from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    SEGMENTS,
    Skeleton,
)
from stereo_mocap.core.errors import CalibrationError, StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.camera_info_yaml import CameraInfo, stereo_camera_infos
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.sync import PersonSkeleton
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation
from stereo_mocap.ros import conversions as conv
from stereo_mocap.ros.conversions import (
    BLOB_JOINT_INDEX,
    JOINTS_2D_HINT_LAYOUT,
    JOINTS_2D_LAYOUT,
    SKELETON_POINTS_LAYOUT,
    CloudConversionError,
    ImageConversionError,
    PersonConversionError,
)

TRACKED, PREDICTED, LOST = int(TrackState.TRACKED), int(TrackState.PREDICTED), int(TrackState.LOST)
STAMP = Time(sec=1_700_000_000, nanosec=123_456_789)
STAMP_NS = 1_700_000_000_123_456_789
FLOAT32_PX_TOL = 1e-4      # px, float32 on the wire at < 1000 px
FLOAT32_M_TOL = 1e-6       # m, float32 on the wire at < 10 m
RIG_TOL = 1e-9             # R (dimensionless) and T (m) through camera_info messages
# A 640x480 mono8 conversion is a memcpy; per-pixel Python would take ~100 ms.
IMAGE_TIME_LIMIT_S = 0.02


@pytest.fixture
def rng():
    return np.random.default_rng(7)


# ------------------------------------------------------------------------------------------
# Stamps
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize('ns', [0, 1, STAMP_NS, -1, -1_500_000_000, 2 ** 31 * 10 ** 9 - 1])
def test_stamp_ns_round_trip(ns):
    stamp = conv.ns_to_stamp(ns)
    assert 0 <= stamp.nanosec < 10 ** 9
    assert conv.stamp_to_ns(stamp) == ns


def test_stamp_ns_known_values():
    assert conv.stamp_to_ns(STAMP) == STAMP_NS
    assert conv.ns_to_stamp(-1) == Time(sec=-1, nanosec=999_999_999)
    assert conv.ns_to_stamp(np.int64(5)) == Time(sec=0, nanosec=5)


def test_stamp_seconds_helpers():
    assert conv.stamp_to_seconds(Time(sec=3, nanosec=250_000_000)) == pytest.approx(3.25,
                                                                                    abs=1e-12)
    assert conv.seconds_to_stamp(3.25) == Time(sec=3, nanosec=250_000_000)
    assert conv.seconds_to_stamp(-0.5) == Time(sec=-1, nanosec=500_000_000)
    stamp = conv.seconds_to_stamp(conv.stamp_to_seconds(STAMP))
    assert abs(conv.stamp_to_ns(stamp) - STAMP_NS) < 1_000   # float64 at 1.7e9 s: ~0.2 us


@pytest.mark.parametrize('bad, match', [
    (1.5, 'integer nanoseconds'),
    (True, 'integer nanoseconds'),
    (2 ** 31 * 10 ** 9, 'int32'),
])
def test_ns_to_stamp_rejects(bad, match):
    with pytest.raises(StereoMocapError, match=match):
        conv.ns_to_stamp(bad)


def test_seconds_to_stamp_rejects_nan():
    with pytest.raises(StereoMocapError, match='finite'):
        conv.seconds_to_stamp(math.nan)


def test_make_header_copies_stamp():
    header = conv.make_header(STAMP, 'left_optical')
    assert header.stamp == STAMP and header.stamp is not STAMP
    assert header.frame_id == 'left_optical'
    assert conv.make_header(STAMP_NS, 'x').stamp == STAMP
    with pytest.raises(StereoMocapError, match='frame_id'):
        conv.make_header(STAMP, None)


# ------------------------------------------------------------------------------------------
# Images
# ------------------------------------------------------------------------------------------

def _random_image(rng, encoding, height=7, width=5):
    if encoding in ('mono8', '8UC1'):
        return rng.integers(0, 256, (height, width), dtype=np.uint8)
    if encoding in ('bgr8', 'rgb8'):
        return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return rng.integers(0, 65536, (height, width), dtype=np.uint16)


def _padded_msg(pixels, encoding, pad, big_endian=False):
    """An Image with ``pad`` junk bytes at the end of every row."""
    wire = pixels.astype(pixels.dtype.newbyteorder('>' if big_endian else '<'))
    rows = wire.reshape(pixels.shape[0], -1).view(np.uint8)
    junk = np.full((rows.shape[0], pad), 0xAB, dtype=np.uint8)
    data = np.ascontiguousarray(np.hstack([rows, junk]))
    msg = Image(height=pixels.shape[0], width=pixels.shape[1], encoding=encoding,
                is_bigendian=int(big_endian), step=data.shape[1])
    msg.data = array.array('B', data.tobytes())
    return msg


@pytest.mark.parametrize('encoding', ['mono8', '8UC1', 'bgr8', 'rgb8', 'mono16', '16UC1'])
def test_image_round_trip(rng, encoding):
    pixels = _random_image(rng, encoding)
    msg = conv.array_to_image(pixels, encoding, STAMP, 'cam_optical')
    assert msg.encoding == encoding
    assert msg.header.stamp == STAMP and msg.header.frame_id == 'cam_optical'
    assert (msg.height, msg.width) == pixels.shape[:2]
    assert msg.step == pixels.shape[1] * pixels.itemsize * (3 if pixels.ndim == 3 else 1)
    assert msg.is_bigendian == 0
    out = conv.image_to_array(msg)
    assert out.dtype == pixels.dtype and out.shape == pixels.shape
    np.testing.assert_array_equal(out, pixels)


def test_array_to_image_reuses_out_buffer(rng):
    first = conv.array_to_image(_random_image(rng, 'mono16'), 'mono16', STAMP, 'cam')
    buffer = first.data
    pixels = _random_image(rng, 'mono16')
    second = conv.array_to_image(pixels, 'mono16', STAMP_NS + 1, 'cam2', out=first)
    assert second is first and second.data is buffer
    assert conv.stamp_to_ns(second.header.stamp) == STAMP_NS + 1
    assert second.header.frame_id == 'cam2'
    np.testing.assert_array_equal(conv.image_to_array(second), pixels)
    colour = _random_image(rng, 'bgr8', 8, 6)      # another size: a new buffer
    third = conv.array_to_image(colour, 'bgr8', STAMP, 'cam', out=first)
    assert third.data is not buffer and (third.width, third.height, third.step) == (6, 8, 18)
    np.testing.assert_array_equal(conv.image_to_array(third), colour)


def test_image_mono8_accepts_single_channel_3d(rng):
    pixels = _random_image(rng, 'mono8')
    msg = conv.array_to_image(pixels[:, :, None], 'mono8', STAMP, 'cam')
    np.testing.assert_array_equal(conv.image_to_array(msg), pixels)


@pytest.mark.parametrize('encoding, pad', [('mono8', 3), ('bgr8', 1), ('rgb8', 4),
                                           ('mono16', 2), ('mono16', 3)])
@pytest.mark.parametrize('big_endian', [False, True])
def test_image_row_padding_and_byte_order(rng, encoding, pad, big_endian):
    pixels = _random_image(rng, encoding, height=6, width=9)
    msg = _padded_msg(pixels, encoding, pad, big_endian)
    out = conv.image_to_array(msg)
    np.testing.assert_array_equal(out, pixels)
    assert out.flags.c_contiguous
    assert out.dtype.isnative


def test_image_mono16_big_endian_known_bytes():
    msg = Image(height=1, width=2, encoding='mono16', is_bigendian=1, step=4,
                data=bytes([0x01, 0x02, 0xFF, 0x00]))
    np.testing.assert_array_equal(conv.image_to_array(msg), [[0x0102, 0xFF00]])
    msg.is_bigendian = 0
    np.testing.assert_array_equal(conv.image_to_array(msg), [[0x0201, 0x00FF]])


def test_image_view_is_read_only_and_copy_is_writable(rng):
    msg = conv.array_to_image(_random_image(rng, 'mono8'), 'mono8', STAMP, 'cam')
    view = conv.image_to_array(msg)
    assert not view.flags.writeable
    owned = conv.image_to_array(msg, copy=True)
    owned[0, 0] ^= 0xFF
    assert owned.flags.writeable and owned[0, 0] != view[0, 0]


@pytest.mark.parametrize('encoding, code', [('bgr8', cv2.COLOR_BGR2GRAY),
                                            ('rgb8', cv2.COLOR_RGB2GRAY)])
def test_image_colour_to_mono(rng, encoding, code):
    pixels = _random_image(rng, encoding, height=8, width=6)
    for msg in (conv.array_to_image(pixels, encoding, STAMP, 'cam'),
                _padded_msg(pixels, encoding, 5)):
        mono = conv.image_to_array(msg, to_mono=True)
        assert mono.shape == (8, 6) and mono.dtype == np.uint8
        np.testing.assert_array_equal(mono, cv2.cvtColor(pixels, code))


def test_image_to_mono_uses_channel_order():
    blue = np.zeros((1, 1, 3), np.uint8)
    blue[..., 0] = 255                      # blue in bgr8, red in rgb8
    bgr = conv.image_to_array(conv.array_to_image(blue, 'bgr8', 0, 'c'), to_mono=True)
    rgb = conv.image_to_array(conv.array_to_image(blue, 'rgb8', 0, 'c'), to_mono=True)
    assert abs(int(bgr[0, 0]) - round(0.114 * 255)) <= 1      # BT.601 luma weights
    assert abs(int(rgb[0, 0]) - round(0.299 * 255)) <= 1


def test_image_to_mono_leaves_mono_unchanged(rng):
    pixels = _random_image(rng, 'mono16')
    msg = conv.array_to_image(pixels, 'mono16', STAMP, 'cam')
    np.testing.assert_array_equal(conv.image_to_array(msg, to_mono=True), pixels)


def test_image_expected_encoding_and_size(rng):
    msg = conv.array_to_image(_random_image(rng, '8UC1', 4, 3), '8UC1', STAMP, 'cam')
    assert conv.image_to_array(msg, 'mono8', expected_size=(3, 4)).shape == (4, 3)
    assert conv.image_to_array(msg, ('bgr8', 'mono8')).shape == (4, 3)
    with pytest.raises(ImageConversionError, match=r"expected 'bgr8', got '8UC1'"):
        conv.image_to_array(msg, 'bgr8')
    with pytest.raises(ImageConversionError, match=r'expected 640x480 \(camera_info\), got 3x4'):
        conv.image_to_array(msg, expected_size=(640, 480))


def _image(encoding='mono8', width=4, height=3, step=None, data_len=None):
    step = width if step is None else step
    return Image(height=height, width=width, encoding=encoding, step=step,
                 data=bytes(step * height if data_len is None else data_len))


@pytest.mark.parametrize('msg, match', [
    (_image(encoding='yuv422'), r"'yuv422' is not supported; expected one of mono8"),
    (_image(encoding='32FC1'), r"'32FC1' is not supported"),
    (_image(width=0, step=0), r'zero size: width 0, height 3'),
    (_image(height=0), r'zero size: width 4, height 0'),
    (_image(step=3), r'step: expected at least .* = 4, got 3'),
    (_image(encoding='bgr8', step=10), r'bgr8 image step: expected at least .*3 channels.* = 12'),
    (_image(encoding='mono16', step=6), r'mono16 image step: .*2 bytes = 8, got 6'),
    (_image(data_len=11), r'data: expected step \* height = 4 \* 3 = 12 bytes for 4x3, got 11'),
    (_image(step=5, data_len=12), r'expected step \* height = 5 \* 3 = 15 bytes .* got 12'),
])
def test_image_to_array_rejects(msg, match):
    with pytest.raises(ImageConversionError, match=match):
        conv.image_to_array(msg)


@pytest.mark.parametrize('pixels, encoding, match', [
    (np.zeros((3, 4), np.uint8), 'yuv422', "'yuv422' is not supported"),
    (np.zeros((3, 4), np.float32), 'mono8', r'mono8 image: expected a \(H, W\) uint8 array, '
                                            r'got \(3, 4\) float32'),
    (np.zeros((3, 4), np.uint16), 'mono8', r'uint8 array, got \(3, 4\) uint16'),
    (np.zeros((3, 4, 3), np.uint8), 'mono8', r'\(H, W\) uint8 array, got \(3, 4, 3\)'),
    (np.zeros((3, 4), np.uint8), 'bgr8', r'bgr8 image: expected a \(H, W, 3\) uint8'),
    (np.zeros((3, 4, 4), np.uint8), 'rgb8', r'\(H, W, 3\) uint8 array, got \(3, 4, 4\)'),
    (np.zeros((3, 4), np.uint8), 'mono16', r'mono16 image: expected a \(H, W\) uint16'),
    (np.zeros((0, 4), np.uint8), 'mono8', r'zero size: shape \(0, 4\)'),
])
def test_array_to_image_rejects(pixels, encoding, match):
    with pytest.raises(ImageConversionError, match=match):
        conv.array_to_image(pixels, encoding, STAMP, 'cam')


def test_image_error_is_a_package_error():
    assert issubclass(ImageConversionError, StereoMocapError)
    assert issubclass(CloudConversionError, StereoMocapError)


def test_image_serialisation_round_trip(rng):
    pixels = _random_image(rng, 'mono16', 12, 10)
    msg = conv.array_to_image(pixels, 'mono16', STAMP, 'left_optical')
    back = deserialize_message(serialize_message(msg), Image)
    assert back.header.stamp == STAMP and back.header.frame_id == 'left_optical'
    np.testing.assert_array_equal(conv.image_to_array(back, 'mono16', expected_size=(10, 12)),
                                  pixels)


def _best_time(function, repeats=20):
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def test_image_conversion_is_vectorised(rng):
    pixels = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    msg = conv.array_to_image(pixels, 'mono8', STAMP, 'cam')
    to_msg = _best_time(lambda: conv.array_to_image(pixels, 'mono8', STAMP, 'cam'))
    from_msg = _best_time(lambda: conv.image_to_array(msg, 'mono8', expected_size=(640, 480)))
    assert to_msg < IMAGE_TIME_LIMIT_S, f'array_to_image took {to_msg * 1e3:.2f} ms'
    assert from_msg < IMAGE_TIME_LIMIT_S, f'image_to_array took {from_msg * 1e3:.2f} ms'


# ------------------------------------------------------------------------------------------
# CameraInfo
# ------------------------------------------------------------------------------------------

def _distorted_camera(name='distorted', fx=512.0, fy=508.0, cx=322.7, cy=236.1,
                      distortion=(-0.25, 0.08, 1e-3, -5e-4, 0.0)):
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return PinholeCamera(640, 480, k, np.array(distortion), name=name)


def _tilted_rig():
    rotation = (axis_rotation('z', np.radians(0.7)) @ axis_rotation('y', np.radians(-2.5))
                @ axis_rotation('x', np.radians(1.2)))
    centre = np.array([0.31, 0.012, -0.008])   # right optical centre in the left frame, m
    left = _distorted_camera('tilted_left')
    right = _distorted_camera('tilted_right', 505.0, 503.5, 318.2, 243.9,
                              (-0.21, 0.05, -4e-4, 7e-4, 0.01))
    return StereoRig(left, right, rotation, -rotation @ centre)


def _camera_info_msg(**changes):
    info = CameraInfo.monocular(_distorted_camera())
    msg = conv.camera_info_to_msg(info, STAMP, 'cam_optical')
    for field, value in changes.items():
        setattr(msg, field, value)
    return msg


@pytest.mark.parametrize('model, distortion', [
    ('plumb_bob', (-0.25, 0.08, 1e-3, -5e-4, 0.0)),
    ('rational_polynomial', (0.9, -0.3, 1e-3, -5e-4, 0.02, 1.2, -0.1, 0.05))])
def test_camera_info_round_trip_distorted(model, distortion):
    camera = _distorted_camera(distortion=distortion)
    r = axis_rotation('x', 0.01) @ axis_rotation('y', -0.02)
    p = np.array([[500.0, 0.0, 320.5, 0.0], [0.0, 500.0, 240.5, 0.0], [0.0, 0.0, 1.0, 0.0]])
    info = CameraInfo(camera, r, p)
    msg = conv.camera_info_to_msg(info, STAMP, 'left_optical')
    assert msg.header.stamp == STAMP and msg.header.frame_id == 'left_optical'
    assert (msg.width, msg.height) == (640, 480)
    assert msg.distortion_model == model
    assert (len(msg.d), len(msg.k), len(msg.r), len(msg.p)) == (len(distortion), 9, 9, 12)
    back = conv.camera_info_from_msg(deserialize_message(serialize_message(msg), CameraInfoMsg))
    assert back.camera.size == (640, 480)
    assert back.camera.name == 'left_optical'
    np.testing.assert_array_equal(back.camera.camera_matrix, camera.camera_matrix)
    np.testing.assert_array_equal(back.camera.distortion, camera.distortion)
    np.testing.assert_allclose(back.rectification, r, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(back.projection, p)
    assert conv.camera_info_from_msg(msg, name='left').camera.name == 'left'


def test_camera_info_accepts_empty_distortion():
    msg = _camera_info_msg(d=[])
    assert not conv.camera_info_from_msg(msg).camera.has_distortion
    msg = _camera_info_msg(distortion_model='', d=[0.0] * 5)
    assert not conv.camera_info_from_msg(msg).camera.has_distortion


def test_stereo_rig_round_trips_through_camera_infos():
    rig = _tilted_rig()
    left, right = stereo_camera_infos(rig)
    left_msg = conv.camera_info_to_msg(left, STAMP, 'left_optical')
    right_msg = conv.camera_info_to_msg(right, STAMP, 'right_optical')
    back = conv.stereo_rig_from_camera_infos(left_msg, right_msg)
    np.testing.assert_allclose(back.rotation, rig.rotation, rtol=0, atol=RIG_TOL)
    np.testing.assert_allclose(back.translation, rig.translation, rtol=0, atol=RIG_TOL)
    np.testing.assert_array_equal(back.left.camera_matrix, rig.left.camera_matrix)
    np.testing.assert_array_equal(back.right.distortion, rig.right.distortion)
    assert (back.left.name, back.right.name) == ('left_optical', 'right_optical')


def _non_rotation():
    r = np.eye(3)
    r[0, 1] = 0.1
    return r.reshape(9)


@pytest.mark.parametrize('changes, match', [
    ({'width': 0}, r'width, height: expected a positive image size, got 0x480'),
    ({'height': 0}, r'width, height: .*got 640x0'),
    ({'d': [0.1, 0.0, 0.0, 0.0]}, r'd: expected 5 plumb_bob coefficients .* got 4'),
    ({'d': [0.1] * 8}, r'd: expected 5 plumb_bob .* got 8'),
    ({'d': [0.1, math.nan, 0.0, 0.0, 0.0]}, r'd: expected finite numbers, got nan at index 1'),
    ({'distortion_model': 'equidistant', 'd': [0.1] * 4},
     r"distortion_model: expected 'plumb_bob' or 'rational_polynomial', got 'equidistant'"),
    ({'distortion_model': 'rational_polynomial'},
     r'd: expected 8 rational_polynomial coefficients \(k1, .*, k6\), got 5'),
    ({'distortion_model': 'rational_polynomial', 'd': []},
     r'd: expected 8 rational_polynomial .* got 0'),
    ({'distortion_model': ''}, r"distortion_model: expected 'plumb_bob' or .*, got ''"),
    ({'k': np.zeros(9)}, r'k: expected \[fx, s, cx.* \(uncalibrated camera\?\)'),
    ({'k': np.array([512.0, 0, 320, 0, 508, 240, 0, 0, math.inf])},
     r'k: expected finite numbers, got inf at index 8'),
    ({'k': np.array([512.0, 0, 320, 0, -508, 240, 0, 0, 1])}, r'k: .*focal lengths > 0'),
    ({'p': np.array([500.0, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0.5])},
     r'p: expected P\[2, 3\] = 0'),
    ({'p': np.array([500.0, 0, 320, 0, 0, 500, 240, 0, 0.2, 0, 1, 0])}, r"p: expected \[fx'"),
    ({'r': np.full(9, math.nan)}, r'r: expected finite numbers'),
    ({'r': _non_rotation()}, r'r: expected a rotation'),
    ({'r': -np.eye(3).reshape(9)}, r'r: expected a rotation .*det -1'),
    ({'binning_x': 2}, r'binning_x, binning_y: expected 0 or 1'),
])
def test_camera_info_from_msg_rejects(changes, match):
    with pytest.raises(CalibrationError, match=match) as caught:
        conv.camera_info_from_msg(_camera_info_msg(**changes))
    assert "camera_info (frame 'cam_optical')" in str(caught.value)


def test_camera_info_from_msg_rejects_roi():
    msg = _camera_info_msg()
    msg.roi.x_offset, msg.roi.width, msg.roi.height = 10, 320, 240
    with pytest.raises(CalibrationError, match=r'roi: expected the full image .*320x240'):
        conv.camera_info_from_msg(msg)
    msg.roi.x_offset, msg.roi.width, msg.roi.height = 0, 640, 480
    assert conv.camera_info_from_msg(msg).camera.size == (640, 480)


def _stereo_msgs(rig=None):
    left, right = stereo_camera_infos(rig or StereoRig.parallel(640, 480, 500.0, 0.3))
    return (conv.camera_info_to_msg(left, STAMP, 'left_optical'),
            conv.camera_info_to_msg(right, STAMP, 'right_optical'))


def test_stereo_rig_rejects_size_mismatch():
    left, right = _stereo_msgs()
    right.width = 320
    with pytest.raises(CalibrationError, match=r'right camera_info: width, height: expected '
                                               r'640x480 .* got 320x480'):
        conv.stereo_rig_from_camera_infos(left, right)


def test_stereo_rig_rejects_swapped_cameras():
    left, right = _stereo_msgs()
    with pytest.raises(CalibrationError, match=r'left camera_info: p: expected Tx = Ty = 0 .*'
                                               r'swapped'):
        conv.stereo_rig_from_camera_infos(right, left)


def test_stereo_rig_rejects_missing_baseline():
    left, _ = _stereo_msgs()
    with pytest.raises(CalibrationError, match=r'right camera_info: p: .*baseline B > 0'):
        conv.stereo_rig_from_camera_infos(left, left)


def test_stereo_rig_rejects_an_invalid_side():
    left, right = _stereo_msgs()
    right.distortion_model = 'equidistant'
    with pytest.raises(CalibrationError, match=r"frame 'right_optical'.*distortion_model"):
        conv.stereo_rig_from_camera_infos(left, right)


# ------------------------------------------------------------------------------------------
# PointCloud2: joints_2d and hints
# ------------------------------------------------------------------------------------------

def _observation(rng, blobs=3):
    positions = rng.uniform(0.0, 640.0, (NUM_JOINTS, 2))
    states = np.full(NUM_JOINTS, TRACKED, np.uint8)
    states[[JOINT_INDEX['r_wrist'], JOINT_INDEX['l_ankle']]] = LOST
    states[JOINT_INDEX['head']] = PREDICTED
    positions[states == LOST] = np.nan
    errors = rng.uniform(0.0, 2.0, NUM_JOINTS)
    errors[states != TRACKED] = np.nan
    return ViewObservation(positions, states, errors, rng.uniform(0.0, 480.0, (blobs, 2)))


def _field_table(msg):
    return [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]


def test_joints_2d_layout_is_the_documented_one(rng):
    msg = conv.observation_to_cloud(_observation(rng, blobs=2), STAMP, 'left_optical')
    assert _field_table(msg) == [('x', 0, PointField.FLOAT32, 1), ('y', 4, PointField.FLOAT32, 1),
                                 ('error', 8, PointField.FLOAT32, 1),
                                 ('joint', 12, PointField.UINT8, 1),
                                 ('state', 13, PointField.UINT8, 1)]
    assert msg.point_step == 16 and JOINTS_2D_LAYOUT.point_step == 16
    assert (msg.height, msg.width, msg.row_step) == (1, NUM_JOINTS + 2, 16 * (NUM_JOINTS + 2))
    assert len(msg.data) == msg.row_step
    assert msg.is_dense is False and msg.is_bigendian is False
    assert msg.header.stamp == STAMP and msg.header.frame_id == 'left_optical'
    raw = np.frombuffer(msg.data, np.uint8).reshape(-1, 16)
    np.testing.assert_array_equal(raw[:NUM_JOINTS, 12], np.arange(NUM_JOINTS))
    np.testing.assert_array_equal(raw[NUM_JOINTS:, 12], BLOB_JOINT_INDEX)
    np.testing.assert_array_equal(raw[:, 14:], 0)      # padding
    x = np.frombuffer(msg.data, '<f4').reshape(-1, 4)[:, 0]
    assert np.isnan(x[JOINT_INDEX['r_wrist']]) and np.isfinite(x[JOINT_INDEX['head']])


def _assert_observation_equal(out, obs):
    np.testing.assert_allclose(out.positions, obs.positions, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_array_equal(np.isnan(out.positions), np.isnan(obs.positions))
    np.testing.assert_array_equal(out.states, obs.states)
    np.testing.assert_allclose(out.errors, obs.errors, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_allclose(out.blobs, obs.blobs, rtol=0, atol=FLOAT32_PX_TOL)


@pytest.mark.parametrize('blobs', [0, 1, 5])
def test_observation_round_trip(rng, blobs):
    obs = _observation(rng, blobs)
    out = conv.cloud_to_observation(conv.observation_to_cloud(obs, STAMP, 'cam'))
    _assert_observation_equal(out, obs)
    assert out.blobs.shape == (blobs, 2)


def test_observation_lost_positions_are_nan_on_the_wire(rng):
    obs = _observation(rng)
    positions = obs.positions.copy()
    positions[JOINT_INDEX['r_wrist']] = (10.0, 20.0)      # a held value, flagged LOST
    obs = dataclasses.replace(obs, positions=positions)
    out = conv.cloud_to_observation(conv.observation_to_cloud(obs, STAMP, 'cam'))
    assert np.all(np.isnan(out.positions[JOINT_INDEX['r_wrist']]))


def _reordered(msg, order):
    points = np.frombuffer(msg.data, JOINTS_2D_LAYOUT.dtype())[order]
    msg.data = array.array('B', points.tobytes())
    return msg


def test_observation_points_may_come_in_any_order(rng):
    obs = _observation(rng, blobs=4)
    msg = conv.observation_to_cloud(obs, STAMP, 'cam')
    _reordered(msg, rng.permutation(msg.width))
    _assert_observation_equal_unordered_blobs(conv.cloud_to_observation(msg), obs)


def _assert_observation_equal_unordered_blobs(out, obs):
    np.testing.assert_allclose(out.positions, obs.positions, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_array_equal(out.states, obs.states)
    np.testing.assert_allclose(np.sort(out.blobs, axis=0), np.sort(obs.blobs, axis=0), rtol=0,
                               atol=FLOAT32_PX_TOL)


def test_big_endian_cloud_is_read(rng):
    obs = _observation(rng)
    msg = conv.observation_to_cloud(obs, STAMP, 'cam')
    points = np.frombuffer(msg.data, JOINTS_2D_LAYOUT.dtype())
    msg.data = array.array('B', points.astype(JOINTS_2D_LAYOUT.dtype(big_endian=True)).tobytes())
    msg.is_bigendian = True
    _assert_observation_equal(conv.cloud_to_observation(msg), obs)


def test_empty_observation_round_trip():
    obs = ViewObservation.empty()
    out = conv.cloud_to_observation(conv.observation_to_cloud(obs, 0, 'cam'))
    assert np.all(np.isnan(out.positions)) and np.all(out.states == LOST)
    assert out.blobs.shape == (0, 2)


def _hints(rng) -> MarkerHints:
    positions = rng.uniform(0.0, 640.0, (NUM_JOINTS, 2))
    states = rng.choice([LOST, TRACKED, PREDICTED], NUM_JOINTS).astype(np.uint8)
    positions[states == LOST] = np.nan
    velocities = rng.uniform(-300.0, 300.0, (NUM_JOINTS, 2))
    return MarkerHints(positions, states, velocities=velocities)


def test_hint_layout_is_the_documented_one(rng):
    msg = conv.hints_to_cloud(_hints(rng), STAMP, 'right_optical')
    assert _field_table(msg) == [('x', 0, PointField.FLOAT32, 1), ('y', 4, PointField.FLOAT32, 1),
                                 ('error', 8, PointField.FLOAT32, 1),
                                 ('joint', 12, PointField.UINT8, 1),
                                 ('state', 13, PointField.UINT8, 1),
                                 ('vx', 16, PointField.FLOAT32, 1),
                                 ('vy', 20, PointField.FLOAT32, 1)]
    assert msg.point_step == 24 and JOINTS_2D_HINT_LAYOUT.point_step == 24
    assert (msg.height, msg.width, msg.row_step) == (1, NUM_JOINTS, 24 * NUM_JOINTS)


def test_hints_round_trip(rng):
    hints = _hints(rng)
    msg = conv.hints_to_cloud(hints, STAMP, 'right_optical')
    packed = np.frombuffer(msg.data, JOINTS_2D_HINT_LAYOUT.dtype())
    assert np.all(np.isnan(packed['error']))
    lost = hints.states == LOST
    assert np.all(packed['vx'][lost] == 0) and np.all(packed['vy'][lost] == 0)
    out = conv.cloud_to_hints(msg)
    np.testing.assert_allclose(out.positions, hints.positions, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_array_equal(np.isnan(out.positions[:, 0]), lost)
    np.testing.assert_array_equal(out.states, hints.states)
    np.testing.assert_allclose(out.velocities[~lost], hints.velocities[~lost], rtol=1e-6)
    assert np.all(out.velocities[lost] == 0)
    # The hints' stamp is the header's (float seconds, as stamp_to_seconds gives it).
    assert out.stamp_s == conv.stamp_to_seconds(STAMP)


def test_no_hints_round_trip():
    out = conv.cloud_to_hints(conv.hints_to_cloud(MarkerHints.none(), STAMP, 'cam'))
    assert np.all(np.isnan(out.positions)) and np.all(out.states == LOST)
    assert np.all(out.velocities == 0)


def test_cloud_to_hints_ignores_blobs(rng):
    hints = _hints(rng)
    msg = conv.hints_to_cloud(hints, STAMP, 'cam')
    blobs = np.zeros(2, JOINTS_2D_HINT_LAYOUT.dtype())
    blobs['x'], blobs['joint'] = (5.0, 6.0), BLOB_JOINT_INDEX
    msg.data = array.array('B', bytes(msg.data) + blobs.tobytes())
    msg.width += 2
    msg.row_step = msg.width * msg.point_step
    out = conv.cloud_to_hints(msg)
    np.testing.assert_allclose(out.positions, hints.positions, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_array_equal(out.states, hints.states)


def test_a_joints_2d_cloud_is_not_a_hint(rng):
    with pytest.raises(CloudConversionError, match=r"joints_2d_hint cloud: fields .*missing "
                                                   r"field 'vx'; missing field 'vy'"):
        conv.cloud_to_hints(conv.observation_to_cloud(_observation(rng), STAMP, 'cam'))


def test_cloud_serialisation_round_trip(rng):
    obs = _observation(rng, blobs=2)
    msg = conv.observation_to_cloud(obs, STAMP, 'left_optical')
    back = deserialize_message(serialize_message(msg), PointCloud2)
    assert back.header.stamp == STAMP and back.header.frame_id == 'left_optical'
    _assert_observation_equal(conv.cloud_to_observation(back), obs)


@pytest.mark.parametrize('blobs_before', [0, 2, 5])   # fewer, as many, more points than now
def test_refilled_clouds_equal_new_ones(rng, blobs_before):
    # A publisher refills the cloud it published last (out=): every field, the data bytes
    # included, must be those of a new message, whatever the previous cloud held. (Compared
    # as messages: the serialised bytes' alignment padding is not initialised.)
    obs = _observation(rng, blobs=2)
    previous = conv.observation_to_cloud(_observation(rng, blobs_before), 5, 'old')
    refilled = conv.observation_to_cloud(obs, STAMP, 'left_optical', out=previous)
    assert refilled is previous
    assert refilled == conv.observation_to_cloud(obs, STAMP, 'left_optical')
    hints = MarkerHints(obs.positions, obs.states, velocities=np.ones((NUM_JOINTS, 2)))
    previous = conv.hints_to_cloud(MarkerHints.none(), 5, 'old')
    assert (conv.hints_to_cloud(hints, STAMP, 'cam', out=previous)
            == conv.hints_to_cloud(hints, STAMP, 'cam'))
    points, states, reprojection, epipolar = _joints(rng)
    previous = conv.joints_to_cloud(*_joints(rng), 5, 'old')
    assert (conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world',
                                 out=previous)
            == conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world'))


# ------------------------------------------------------------------------------------------
# PointCloud2: /skeleton/points
# ------------------------------------------------------------------------------------------

def _joints(rng):
    points = rng.uniform(-2.0, 5.0, (NUM_JOINTS, 3))
    states = np.full(NUM_JOINTS, TRACKED, np.uint8)
    states[[1, 9]] = PREDICTED
    states[[6, 12]] = LOST
    points[states == LOST] = np.nan
    reprojection = rng.uniform(0.0, 1.0, NUM_JOINTS)
    epipolar = rng.uniform(0.0, 1.0, NUM_JOINTS)
    reprojection[states != TRACKED] = np.nan
    epipolar[states != TRACKED] = np.nan
    return points, states, reprojection, epipolar


def test_skeleton_points_layout_and_round_trip(rng):
    points, states, reprojection, epipolar = _joints(rng)
    msg = conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world')
    assert _field_table(msg) == [
        ('x', 0, PointField.FLOAT32, 1), ('y', 4, PointField.FLOAT32, 1),
        ('z', 8, PointField.FLOAT32, 1), ('reprojection_error', 12, PointField.FLOAT32, 1),
        ('epipolar_residual', 16, PointField.FLOAT32, 1), ('joint', 20, PointField.UINT8, 1),
        ('state', 21, PointField.UINT8, 1)]
    assert msg.point_step == 24 == SKELETON_POINTS_LAYOUT.point_step
    assert (msg.height, msg.width, msg.row_step, len(msg.data)) == (1, 16, 384, 384)
    assert msg.is_dense is False and msg.header.frame_id == 'world'
    back = deserialize_message(serialize_message(msg), PointCloud2)
    out = conv.cloud_to_joints(back)
    out_points, out_states, out_reprojection, out_epipolar = out
    np.testing.assert_allclose(out_points, points, rtol=0, atol=FLOAT32_M_TOL)
    np.testing.assert_array_equal(np.isnan(out_points), np.isnan(points))
    np.testing.assert_array_equal(out_states, states)
    np.testing.assert_allclose(out_reprojection, reprojection, rtol=0, atol=FLOAT32_PX_TOL)
    np.testing.assert_allclose(out_epipolar, epipolar, rtol=0, atol=FLOAT32_PX_TOL)
    assert out.points is out_points and out_points.dtype == np.float64


def test_skeleton_points_lost_rows_are_nan(rng):
    points, states, reprojection, epipolar = _joints(rng)
    points = np.nan_to_num(points, nan=1.0)
    out = conv.cloud_to_joints(conv.joints_to_cloud(points, states, reprojection, epipolar,
                                                    STAMP, 'world'))
    np.testing.assert_array_equal(np.all(np.isnan(out.points), axis=1), states == LOST)


def test_skeleton_points_any_order(rng):
    points, states, reprojection, epipolar = _joints(rng)
    msg = conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world')
    data = np.frombuffer(msg.data, SKELETON_POINTS_LAYOUT.dtype())[::-1]
    msg.data = array.array('B', data.tobytes())
    np.testing.assert_array_equal(conv.cloud_to_joints(msg).states, states)


@pytest.mark.parametrize('argument, value, match', [
    (0, np.zeros((15, 3)), r'points: expected shape \(16, 3\), got \(15, 3\)'),
    (1, np.zeros(16, np.uint8)[:, None], r'states: expected shape \(16,\)'),
    (1, np.full(16, 5), r'state: expected TrackState values \[0, 1, 2\], got 5 for pelvis'),
    (2, np.zeros(3), r'reprojection_error: expected shape \(16,\), got \(3,\)'),
    (3, np.zeros(17), r'epipolar_residual: expected shape \(16,\), got \(17,\)'),
])
def test_joints_to_cloud_rejects(rng, argument, value, match):
    arguments = list(_joints(rng))
    arguments[argument] = value
    with pytest.raises(CloudConversionError, match=match):
        conv.joints_to_cloud(*arguments, STAMP, 'world')


# ------------------------------------------------------------------------------------------
# PointCloud2: malformed clouds
# ------------------------------------------------------------------------------------------

def _joints_2d_msg(blobs=2):
    return conv.observation_to_cloud(_observation(np.random.default_rng(3), blobs), STAMP, 'c')


def _set_field(msg, name, **changes):
    fields = []
    for field in msg.fields:
        if field.name == name:
            field = PointField(name=changes.get('name', field.name),
                               offset=changes.get('offset', field.offset),
                               datatype=changes.get('datatype', field.datatype),
                               count=changes.get('count', field.count))
        fields.append(field)
    msg.fields = fields
    return msg


def _with_points(msg, edit):
    points = np.frombuffer(msg.data, JOINTS_2D_LAYOUT.dtype()).copy()
    edit(points)
    msg.data = array.array('B', points.tobytes())
    return msg


def _drop_field(msg, name):
    msg.fields = [f for f in msg.fields if f.name != name]
    return msg


def _add_field(msg):
    msg.fields = list(msg.fields) + [PointField(name='rgb', offset=14, datatype=PointField.UINT8,
                                                count=1)]
    return msg


def _truncate(msg):
    msg.data = msg.data[:-1]
    return msg


def _with_attribute(msg, **changes):
    for attribute, value in changes.items():
        setattr(msg, attribute, value)
    return msg


@pytest.mark.parametrize('make, match', [
    (lambda: _drop_field(_joints_2d_msg(), 'error'), r"joints_2d cloud: fields .*missing field "
                                                     r"'error'.*expected x@0:FLOAT32"),
    (lambda: _add_field(_joints_2d_msg()), r"unexpected field 'rgb'"),
    (lambda: _set_field(_joints_2d_msg(), 'x', datatype=PointField.FLOAT64),
     r"field 'x': expected offset 0 FLOAT32 count 1, got offset 0 FLOAT64 count 1"),
    (lambda: _set_field(_joints_2d_msg(), 'joint', offset=13),
     r"field 'joint': expected offset 12 UINT8 count 1, got offset 13 UINT8"),
    (lambda: _set_field(_joints_2d_msg(), 'state', datatype=42),
     r"field 'state': .*got offset 13 datatype 42"),
    (lambda: _set_field(_joints_2d_msg(), 'y', count=2), r"field 'y': .*count 2"),
    (lambda: _with_attribute(_joints_2d_msg(), point_step=20),
     r'point_step: expected 16, got 20'),
    (lambda: _with_attribute(_joints_2d_msg(), height=2, width=9, row_step=144),
     r'height: expected 1'),
    (lambda: _with_attribute(_joints_2d_msg(), row_step=100),
     r'row_step: expected point_step \* width = 16 \* 18 = 288, got 100'),
    (lambda: _truncate(_joints_2d_msg()), r'data: expected row_step \* height = 288 bytes for '
                                          r'18 points, got 287'),
    (lambda: _with_points(_joints_2d_msg(), lambda p: p['joint'].__setitem__(3, 2)),
     r"each of the 16 joints exactly once, got 16 joint points \(missing \['head'\], "
     r"repeated \['neck'\]\)"),
    (lambda: _with_points(_joints_2d_msg(), lambda p: p['joint'].__setitem__(0, 20)),
     r'joint: expected indices 0..15 \(JOINT_NAMES\) or 255 \(blob\), got \[20\]'),
    (lambda: _with_points(_joints_2d_msg(), lambda p: p['joint'].__setitem__(5, 255)),
     r"got 15 joint points \(missing \['r_elbow'\]"),
    (lambda: _with_points(_joints_2d_msg(), lambda p: p['state'].__setitem__(4, 9)),
     r'state: expected TrackState values \[0, 1, 2\], got 9 for r_shoulder'),
])
def test_cloud_to_observation_rejects(make, match):
    with pytest.raises(CloudConversionError, match=match):
        conv.cloud_to_observation(make())


def test_cloud_to_hints_rejects_a_wrong_layout(rng):
    points, states, reprojection, epipolar = _joints(rng)
    skeleton = conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world')
    with pytest.raises(CloudConversionError, match=r"joints_2d_hint cloud: fields .*missing "
                                                   r"field 'error'.*unexpected field 'z'"):
        conv.cloud_to_hints(skeleton)


def test_cloud_to_joints_rejects_joints_2d_and_blobs():
    with pytest.raises(CloudConversionError, match=r"skeleton points cloud: fields .*missing "
                                                   r"field 'z'"):
        conv.cloud_to_joints(_joints_2d_msg())
    points, states, reprojection, epipolar = _joints(np.random.default_rng(1))
    msg = conv.joints_to_cloud(points, states, reprojection, epipolar, STAMP, 'world')
    data = np.frombuffer(msg.data, SKELETON_POINTS_LAYOUT.dtype()).copy()
    data['joint'][2] = BLOB_JOINT_INDEX
    msg.data = array.array('B', data.tobytes())
    with pytest.raises(CloudConversionError, match=r'1 points with index 255 \(blobs\), '
                                                   r'expected only joint indices 0..15'):
        conv.cloud_to_joints(msg)


# ------------------------------------------------------------------------------------------
# Skeleton outputs
# ------------------------------------------------------------------------------------------

def _pose(rng, dofs=None):
    quaternion = np.array([0.1, -0.2, 0.3, 0.9])
    quaternion /= np.linalg.norm(quaternion)
    return SkeletonPose(
        root_position=np.array([0.5, -1.0, 0.95]),
        root_orientation=quaternion,
        dof_positions=rng.uniform(-np.pi, np.pi, NUM_DOFS) if dofs is None else dofs,
        dof_states=np.full(NUM_DOFS, TRACKED, np.uint8),
        local_rotations=np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)),
        joint_quaternions=np.tile([0.0, 0.0, 0.0, 1.0], (NUM_JOINTS, 1)),
        root_state=TRACKED)


def test_joint_state(rng):
    pose = _pose(rng)
    msg = conv.pose_to_joint_state(pose, STAMP)
    assert list(msg.name) == list(DOF_NAMES) == list(conv.JOINT_STATE_NAMES)
    assert len(msg.position) == len(msg.name) == NUM_DOFS
    np.testing.assert_array_equal(np.asarray(msg.position), pose.dof_positions)
    assert len(msg.velocity) == 0 and len(msg.effort) == 0
    assert msg.header.stamp == STAMP
    back = deserialize_message(serialize_message(msg), JointState)
    assert list(back.name) == list(DOF_NAMES)


@pytest.mark.parametrize('dofs, match', [
    (np.full(NUM_DOFS, np.nan), r'dof_positions: expected \(21,\) finite radians'),
    (np.zeros(20), r'got shape \(20,\)'),
])
def test_joint_state_rejects(rng, dofs, match):
    with pytest.raises(StereoMocapError, match=match):
        conv.pose_to_joint_state(_pose(rng, dofs), STAMP)


def test_root_pose(rng):
    pose = _pose(rng)
    msg = conv.pose_to_root_pose(pose, STAMP)
    assert msg.header.frame_id == 'world' and msg.header.stamp == STAMP
    position, orientation = msg.pose.position, msg.pose.orientation
    np.testing.assert_array_equal([position.x, position.y, position.z], pose.root_position)
    np.testing.assert_array_equal([orientation.x, orientation.y, orientation.z, orientation.w],
                                  pose.root_orientation)
    assert conv.pose_to_root_pose(pose, STAMP, 'map').header.frame_id == 'map'


def test_root_pose_rejects_nan(rng):
    pose = dataclasses.replace(_pose(rng), root_position=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(StereoMocapError, match='root pose: expected a finite'):
        conv.pose_to_root_pose(pose, STAMP)


def test_refilled_joint_state_and_root_pose_equal_new_ones(rng):
    pose = _pose(rng)
    previous_state = conv.pose_to_joint_state(_pose(rng), 5)
    previous_root = conv.pose_to_root_pose(_pose(rng), 5, 'old')
    assert (conv.pose_to_joint_state(pose, STAMP, out=previous_state)
            == conv.pose_to_joint_state(pose, STAMP))
    assert (conv.pose_to_root_pose(pose, STAMP, 'world', out=previous_root)
            == conv.pose_to_root_pose(pose, STAMP, 'world'))


def _marker_values(marker_array):
    for marker in marker_array.markers:
        for point in marker.points:
            yield from (point.x, point.y, point.z)
        yield from (marker.scale.x, marker.scale.y, marker.scale.z)
        yield from (marker.pose.position.x, marker.pose.orientation.w)


def test_skeleton_markers(rng):
    points, states, _, _ = _joints(rng)      # LOST: r_wrist (6), r_ankle (12), NaN rows
    points[JOINT_INDEX['pelvis']] = (0.0, 0.0, np.inf)
    states[JOINT_INDEX['pelvis']] = TRACKED  # non-finite but not LOST: also left out
    msg = conv.skeleton_markers(points, states, STAMP)
    assert isinstance(msg, MarkerArray) and len(msg.markers) == 2
    joints, bones = msg.markers
    assert all(np.isfinite(value) for value in _marker_values(msg))
    assert (joints.type, bones.type) == (Marker.SPHERE_LIST, Marker.LINE_LIST)
    assert (joints.id, bones.id) == (0, 1) and joints.ns == bones.ns == 'skeleton'
    assert joints.header.frame_id == 'world' and joints.header.stamp == STAMP
    assert joints.lifetime.sec == 0 and joints.lifetime.nanosec == 250_000_000
    visible = (states != LOST) & np.all(np.isfinite(points), axis=1)
    assert len(joints.points) == len(joints.colors) == int(visible.sum())
    shown = [(p.x, p.y, p.z) for p in joints.points]
    np.testing.assert_array_equal(shown, points[visible])
    for colour, state in zip(joints.colors, states[visible], strict=True):
        if state == TRACKED:
            assert (colour.r, colour.g) == pytest.approx((0.1, 0.85))
        else:
            assert (colour.r, colour.g, colour.b) == pytest.approx((1.0, 0.7, 0.0))
    expected_bones = [(a, b) for a, b in SEGMENTS if visible[a] and visible[b]]
    assert len(bones.points) == len(bones.colors) == 2 * len(expected_bones)
    chest_neck = expected_bones.index((JOINT_INDEX['chest'], JOINT_INDEX['neck']))
    assert bones.colors[2 * chest_neck].r == pytest.approx(1.0)   # chest is PREDICTED
    back = deserialize_message(serialize_message(msg), MarkerArray)
    assert len(back.markers[0].points) == len(joints.points)


def test_skeleton_markers_all_lost_deletes():
    msg = conv.skeleton_markers(np.full((NUM_JOINTS, 3), np.nan),
                                np.full(NUM_JOINTS, LOST, np.uint8), STAMP, 'map', 'person',
                                lifetime_s=1.5)
    assert [m.action for m in msg.markers] == [Marker.DELETE, Marker.DELETE]
    assert all(len(m.points) == 0 for m in msg.markers)
    assert msg.markers[0].ns == 'person' and msg.markers[0].header.frame_id == 'map'
    assert (msg.markers[0].lifetime.sec, msg.markers[0].lifetime.nanosec) == (1, 500_000_000)


def test_skeleton_markers_rejects_shapes():
    with pytest.raises(StereoMocapError, match=r'expected \(16, 3\) points and \(16,\) states, '
                                               r'got \(15, 3\)'):
        conv.skeleton_markers(np.zeros((15, 3)), np.zeros(16), STAMP)


def test_joint_names_cover_the_skeleton():
    assert len(JOINT_NAMES) == NUM_JOINTS < BLOB_JOINT_INDEX


# ------------------------------------------------------------------------------------------
# /skeleton/person
# ------------------------------------------------------------------------------------------

def _person() -> PersonSkeleton:
    rest = Skeleton.from_height(1.83)
    offsets = np.array(rest.offsets)
    offsets[1:] *= 1.0 + np.linspace(-0.05, 0.05, NUM_JOINTS - 1)[:, None] / 3.0
    return PersonSkeleton(Skeleton(offsets, rest.pelvis_height * 1.01), 17, True, STAMP_NS)


def test_person_round_trip_is_exact():
    person = _person()
    msg = conv.person_to_msg(person)
    assert isinstance(msg, String)
    back = conv.person_from_msg(msg)
    # Float64 through JSON's shortest round-trip repr: bit for bit.
    assert np.array_equal(back.skeleton.offsets, person.skeleton.offsets)
    assert back.skeleton.pelvis_height == person.skeleton.pelvis_height
    assert (back.version, back.calibrated, back.stamp_ns) == (17, True, STAMP_NS)
    # The layout of earlier recordings: the owner's model is still named (one model now).
    assert json.loads(msg.data)['model'] == conv.PERSON_MODEL == 'skeleton'
    unstamped = conv.person_from_msg(conv.person_to_msg(dataclasses.replace(
        person, stamp_ns=None, calibrated=False)))
    assert unstamped.stamp_ns is None and not unstamped.calibrated


@pytest.mark.parametrize('text, match', [
    ('not json', 'not JSON'),
    ('[1, 2]', 'expected a JSON object'),
    ('{"offsets": []}', r"missing keys \['joint_names', 'pelvis_height', 'version'"),
])
def test_person_from_msg_rejects_what_is_not_a_person(text, match):
    with pytest.raises(PersonConversionError, match=match):
        conv.person_from_msg(String(data=text))


def test_person_from_msg_rejects_wrong_names_shapes_and_types():
    good = json.loads(conv.person_to_msg(_person()).data)
    for change, match in ((dict(joint_names=list(reversed(JOINT_NAMES))), 'differ from'),
                          (dict(offsets=[[0.0, 0.0, 0.0]] * 3), 'offsets must be a finite'),
                          (dict(version='3'), 'version must be an integer'),
                          (dict(calibrated=1), 'calibrated a boolean')):
        with pytest.raises(PersonConversionError, match=match):
            conv.person_from_msg(String(data=json.dumps({**good, **change})))


def test_the_pipelines_message_rounding_is_the_clouds(rng):
    # StereoPipeline hands its stages what the graph's messages carry (core.sync.sent_*):
    # the same values as a trip through the clouds, bit for bit.
    from stereo_mocap.core.sync import sent_hints, sent_observation, sent_points

    obs = _observation(rng, blobs=4)
    read = conv.cloud_to_observation(conv.observation_to_cloud(obs, STAMP, 'cam'))
    sent = sent_observation(obs)
    for name in ('positions', 'errors', 'blobs'):
        np.testing.assert_array_equal(getattr(sent, name), getattr(read, name))
    hints = MarkerHints(_hints(rng).positions, _hints(rng).states,
                        conv.stamp_to_seconds(STAMP), rng.normal(0.0, 100.0, (NUM_JOINTS, 2)))
    read = conv.cloud_to_hints(conv.hints_to_cloud(hints, STAMP, 'cam'))
    sent = sent_hints(hints)
    np.testing.assert_array_equal(sent.positions, read.positions)
    np.testing.assert_array_equal(sent.velocities, read.velocities)
    assert sent.stamp_s == read.stamp_s
    points, states, reprojection, epipolar = _joints(rng)
    read = conv.cloud_to_joints(conv.joints_to_cloud(points, states, reprojection, epipolar,
                                                     STAMP, 'world'))
    np.testing.assert_array_equal(sent_points(points, states), read.points)
