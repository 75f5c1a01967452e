"""Compressed images (``sensor_msgs/CompressedImage``, JPEG or PNG) through the graph.

The conversions (round trip, errors), the tracker on ``image_transport:=compressed`` (in
process, on its own rclpy context: the same joints_2d as from the raw images), the bag
replay of a compressed bag (core, and ``stereo_source source:=bag`` as a real process over
DDS) and the synthetic source's compressed topics.
"""

import random

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import CompressedImage

from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.ros import conversions
from stereo_mocap.ros.conversions import (
    ImageConversionError,
    array_to_compressed,
    compressed_format,
    compressed_to_array,
)

STAMP0 = 1_700_000_000_000_000_000


@pytest.fixture(scope='module')
def scene():
    return SyntheticStereoScene(SceneConfig(motion='walk', duration_s=2.0))


@pytest.fixture
def context():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=100 + random.randrange(100))
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


# ------------------------------------------------------------------------------ conversions


def test_png_round_trip_is_exact_and_jpeg_within_a_few_grey_levels(scene):
    image = scene.frame(10).left_image
    png = array_to_compressed(image, 'png', STAMP0, 'left_optical')
    assert png.format == 'mono8; png compressed mono8'
    assert png.header.frame_id == 'left_optical'
    assert conversions.stamp_to_ns(png.header.stamp) == STAMP0
    np.testing.assert_array_equal(compressed_to_array(png, expected_size=(640, 480)), image)
    jpeg = array_to_compressed(image, 'jpeg', STAMP0, 'left_optical', quality=90)
    assert jpeg.format == 'mono8; jpeg compressed mono8'
    decoded = compressed_to_array(jpeg)
    error = np.abs(decoded.astype(int) - image)
    # JPEG rings a little at the markers' hard edges (255 on 16); elsewhere it is exact.
    assert error.mean() < 0.5 and np.percentile(error, 99) <= 5 and error.max() <= 30
    assert len(jpeg.data) < image.nbytes / 10 and len(png.data) < image.nbytes / 10


def test_colour_is_decoded_to_grey_and_every_format_spelling_is_read():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    msg = array_to_compressed(bgr, 'png', 0, 'cam')
    assert msg.format == 'bgr8; png compressed bgr8'
    grey = compressed_to_array(msg)
    assert grey.shape == (24, 32) and grey.dtype == np.uint8
    import cv2
    assert np.abs(grey.astype(int) - cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)).max() <= 1
    for fmt, codec in (('jpeg', 'jpeg'), ('JPG', 'jpeg'), ('png', 'png'), ('', ''),
                       ('mono8; jpeg compressed mono8', 'jpeg'),
                       ('rgb8; png compressed bgr8', 'png')):
        assert compressed_format(fmt) == codec
    # A format that is not said: the data decides.
    msg.format = ''
    np.testing.assert_array_equal(compressed_to_array(msg), grey)


def _compressed(data: bytes, fmt: str = 'png') -> CompressedImage:
    msg = CompressedImage(format=fmt)
    msg.data = bytes(data)
    return msg


@pytest.mark.parametrize('case, match', [
    ('empty', 'no data'),
    ('garbage', 'neither JPEG nor PNG: it starts with 67 61 72 62'),
    ('truncated', 'could not be decoded'),
    ('mislabelled', "format says jpeg .* but the data is png"),
    ('depth', 'compressedDepth'),
    ('tiff', "format 'tiff' is not supported"),
    ('size', r'expected 640x480 \(camera_info\), got 32x24'),
])
def test_bad_compressed_images_are_clear_errors(case, match):
    png = bytes(array_to_compressed(np.zeros((24, 32), np.uint8), 'png', 0, 'c').data)
    msg = {'empty': _compressed(b''), 'garbage': _compressed(b'garbage data'),
           'truncated': _compressed(png[:len(png) // 2]),
           'mislabelled': _compressed(png, 'mono8; jpeg compressed mono8'),
           'depth': _compressed(png, '16UC1; compressedDepth png'),
           'tiff': _compressed(png, 'tiff'), 'size': _compressed(png)}[case]
    with pytest.raises(ImageConversionError, match=match):
        compressed_to_array(msg, expected_size=(640, 480))


def test_encoder_refuses_what_it_cannot_write():
    image = np.zeros((4, 4), np.uint8)
    with pytest.raises(ImageConversionError, match="'bmp' is not supported"):
        array_to_compressed(image, 'bmp', 0, 'c')
    with pytest.raises(ImageConversionError, match='quality 0: expected 1-100'):
        array_to_compressed(image, 'jpeg', 0, 'c', quality=0)
    with pytest.raises(ImageConversionError, match=r'\(4, 4\) uint16'):
        array_to_compressed(image.astype(np.uint16), 'png', 0, 'c')
    with pytest.raises(ImageConversionError, match='level 10'):
        array_to_compressed(image, 'png', 0, 'c', png_level=10)


# ------------------------------------------------------------------------------ the tracker


def _track(context, scene, namespace: str, transport: str, to_msg, frames: int):
    """Feed ``frames`` left images (``to_msg(image, stamp_ns)``) and truth labels as hints
    through an in-process ``lk_tracker``; its joints_2d observations, by stamp."""
    from stereo_mocap.core.states import TrackState
    from stereo_mocap.core.tracking.observation import MarkerHints
    from stereo_mocap.nodes.lk_tracker import LkTracker

    node = LkTracker(context=context, namespace=namespace, parameter_overrides=[
        Parameter('image_transport', value=transport), Parameter('hint_wait_s', value=0.0)])
    published = {}
    node._pub.publish = lambda msg: published.setdefault(
        conversions.stamp_to_ns(msg.header.stamp), conversions.cloud_to_observation(msg))
    left_info = stereo_camera_infos(scene.rig)[0]
    try:
        node._on_camera_info(conversions.camera_info_to_msg(left_info, STAMP0, 'left'))
        for k in range(frames):
            frame = scene.frame(k)
            stamp_ns = STAMP0 + round(frame.truth.stamp_s * 1e9)
            if k:
                # The labels the triangulator would send from the pair before: the truth.
                previous = scene.frame(k - 1).truth
                previous_ns = STAMP0 + round(previous.stamp_s * 1e9)
                states = np.where(previous.visible_left, TrackState.TRACKED,
                                  TrackState.LOST).astype(np.uint8)
                node._on_hint(conversions.hints_to_cloud(
                    MarkerHints(previous.pixels_left, states), previous_ns, 'left'))
            node._on_image(to_msg(frame.left_image, stamp_ns))
    finally:
        node.destroy_node()
    assert len(published) == frames, sorted(published)
    return published


def test_tracker_on_compressed_images_gives_the_raw_images_joints(context, scene):
    frames = 20

    def raw(image, stamp_ns):
        return conversions.array_to_image(image, 'mono8', stamp_ns, 'left')

    def compressed(fmt):
        return lambda image, stamp_ns: array_to_compressed(image, fmt, stamp_ns, 'left')

    reference = _track(context, scene, '/raw', 'raw', raw, frames)
    png = _track(context, scene, '/png', 'compressed', compressed('png'), frames)
    jpeg = _track(context, scene, '/jpeg', 'compressed', compressed('jpeg'), frames)
    tracked = sum(int(np.count_nonzero(o.states == 1)) for o in reference.values())
    assert tracked > 10 * frames                       # the comparison is not of nothing
    for stamp, want in reference.items():
        # PNG is lossless: the very same joints_2d.
        got = png[stamp]
        np.testing.assert_array_equal(got.states, want.states)
        np.testing.assert_array_equal(got.positions, want.positions)
        np.testing.assert_array_equal(got.blobs, want.blobs)
    # JPEG (quality 90) moves a marker's centroid by hundredths of a pixel.
    same_state = np.mean([np.mean(jpeg[s].states == reference[s].states) for s in reference])
    offsets = np.concatenate([np.linalg.norm(jpeg[s].positions - reference[s].positions,
                                             axis=1) for s in reference])
    offsets = offsets[np.isfinite(offsets)]
    print(f'\nJPEG q90 vs raw: {100 * same_state:.1f} % same states, joint offset median '
          f'{np.median(offsets):.4f} px, max {offsets.max():.4f} px')
    assert same_state >= 0.98
    assert np.median(offsets) < 0.05 and offsets.max() < 0.5


def test_tracker_drops_a_bad_compressed_image_and_goes_on(context, scene):
    from stereo_mocap.nodes.lk_tracker import LkTracker

    node = LkTracker(context=context, namespace='/stereo/left', parameter_overrides=[
        Parameter('image_transport', value='compressed'), Parameter('hint_wait_s', value=0.0)])
    errors, published = [], []
    node.get_logger().error = lambda text, **_: errors.append(text)
    node._pub.publish = lambda msg: published.append(conversions.stamp_to_ns(msg.header.stamp))
    try:
        assert node._image_sub.topic_name == '/stereo/left/image_raw/compressed'
        image = scene.frame(0).left_image
        node._on_image(_compressed(b'not an image at all'))
        node._on_image(array_to_compressed(image, 'jpeg', STAMP0, 'left'))
    finally:
        node.destroy_node()
    assert published == [STAMP0]
    assert len(errors) == 1 and errors[0].startswith(
        '/stereo/left/image_raw/compressed: bad image dropped (1 so far): compressed image '
        "(format 'png') data (19 bytes) is neither JPEG nor PNG"), errors
