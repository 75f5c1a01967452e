"""Compressed images (``sensor_msgs/CompressedImage``, JPEG or PNG) through the graph.

The conversions (round trip, errors), the tracker on ``image_transport:=compressed`` (in
process, on its own rclpy context: the same joints_2d as from the raw images), the bag
replay of a compressed bag (core, and ``stereo_source source:=bag`` as a real process over
DDS) and the synthetic source's compressed topics.
"""

import time

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, CompressedImage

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


# ------------------------------------------------------------------------------ bag replay

BAG_LEFT, BAG_RIGHT = '/cam/left/image_raw/compressed', '/cam/right/image_raw/compressed'
BAG_LEFT_INFO, BAG_RIGHT_INFO = '/cam/left/camera_info', '/cam/right/camera_info'
PAIRS, PERIOD_NS = 6, 50_000_000


def _compressed_bag(path, scene):
    """A camera driver's compressed recording: JPEG left, PNG right, camera_info each."""
    from stereo_mocap.ros.bag_io import BagWriter

    infos = stereo_camera_infos(scene.rig)
    with BagWriter(path) as bag:
        for topic, cls in ((BAG_LEFT, CompressedImage), (BAG_RIGHT, CompressedImage),
                           (BAG_LEFT_INFO, CameraInfo), (BAG_RIGHT_INFO, CameraInfo)):
            bag.add_topic(topic, cls)
        for k in range(PAIRS):
            stamp = STAMP0 + k * PERIOD_NS
            frame = scene.frame(k)
            for side, image, fmt, info in (('left', frame.left_image, 'jpeg', infos[0]),
                                           ('right', frame.right_image, 'png', infos[1])):
                bag.write(f'/cam/{side}/image_raw/compressed',
                          array_to_compressed(image, fmt, stamp, f'{side}_optical'),
                          stamp + 1_000_000)
                bag.write(f'/cam/{side}/camera_info', conversions.camera_info_to_msg(
                    info, stamp, f'{side}_optical'), stamp + 2_000_000)
    return path


def test_bag_replay_pairs_compressed_images_by_their_cdr_stamps(tmp_path, scene):
    from rclpy.serialization import deserialize_message

    from stereo_mocap.core.errors import StereoMocapError
    from stereo_mocap.ros.bag_replay import StereoBagReplay

    bag = _compressed_bag(tmp_path / 'bag', scene)
    replay = StereoBagReplay(bag, BAG_LEFT, BAG_RIGHT, BAG_LEFT_INFO, BAG_RIGHT_INFO, raw=True)
    assert replay.image_type == 'sensor_msgs/msg/CompressedImage'
    pairs = list(replay)
    # CompressedImage starts with its header like Image: the stamp read from the CDR bytes.
    assert [p.stamp_ns for p in pairs] == [STAMP0 + k * PERIOD_NS for k in range(PAIRS)]
    for pair in pairs:
        left = deserialize_message(pair.left, CompressedImage)
        assert conversions.stamp_to_ns(left.header.stamp) == pair.stamp_ns
        assert left.format == 'mono8; jpeg compressed mono8'
    assert replay.unmatched == {BAG_LEFT: 0, BAG_RIGHT: 0}
    # One side raw and the other compressed is no stereo pair.
    with pytest.raises(StereoMocapError, match='holds sensor_msgs/msg/CameraInfo, expected '
                       'sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage'):
        StereoBagReplay(bag, BAG_LEFT, BAG_RIGHT_INFO, BAG_LEFT_INFO, BAG_RIGHT)


def test_stereo_source_replays_a_compressed_bag_on_the_compressed_topics(tmp_path, scene):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from rclpy.serialization import deserialize_message

    from stereo_mocap.ros.bag_io import BagReader
    from stereo_mocap.ros.graph import (
        GraphProcesses,
        NodeSpec,
        local_ros_environment,
        pick_domain_id,
    )

    bag = _compressed_bag(tmp_path / 'bag', scene)
    with BagReader(bag) as reader:
        recorded = {topic: [bytes(data) for _, _, data in reader.raw_messages(topic)]
                    for topic in (BAG_LEFT, BAG_RIGHT)}
    domain = pick_domain_id()
    env = local_ros_environment(tmp_path / 'log', domain)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('compressed_watcher', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    # Images as the CDR bytes that arrive (raw subscription), camera_infos by stamp.
    received = {'left': [], 'right': [], 'left_info': {}, 'right_info': {}}
    for side in ('left', 'right'):
        node.create_subscription(
            CompressedImage, f'/stereo/{side}/image_raw/compressed', received[side].append,
            QoSProfile(depth=100), raw=True)
        node.create_subscription(
            CameraInfo, f'/stereo/{side}/camera_info',
            lambda msg, side=side: received[f'{side}_info'].setdefault(
                conversions.stamp_to_ns(msg.header.stamp), msg), QoSProfile(depth=100))
    spec = NodeSpec('source', 'stereo_source', parameters={
        'source': 'bag', 'bag_path': str(bag), 'bag_left_image_topic': BAG_LEFT,
        'bag_right_image_topic': BAG_RIGHT, 'bag_left_info_topic': BAG_LEFT_INFO,
        'bag_right_info_topic': BAG_RIGHT_INFO, 'min_image_subscribers': 1,
        'min_camera_info_subscribers': 1, 'start_delay_s': 0.3, 'wait_for_subscribers_s': 30.0})
    # Not the graph's params file: its wait_for_topics would wait for the trackers.
    params = tmp_path / 'params.yaml'
    params.write_text('/**/stereo_source:\n  ros__parameters:\n    log_throttle_s: 2.0\n')
    source = GraphProcesses([spec], tmp_path / 'log', env, params_file=params)
    try:
        with source:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and not (
                    all(len(v) == PAIRS for v in received.values())
                    and 'replay finished' in source.log('source')):
                assert not source.exited(), source.log('source')[-3000:]
                executor.spin_once(timeout_sec=0.05)
            codes = source.stop()
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    log = source.log('source')
    assert all(len(v) == PAIRS for v in received.values()), (
        {k: len(v) for k, v in received.items()}, log[-3000:])
    assert codes == {'source': 0}, log[-3000:]
    assert 'images compressed, published on /stereo/left/image_raw/compressed' in log, log
    # The recorded messages, unchanged (stamps, format, data), in order; camera_info as
    # before. (Compared decoded: DDS pads the serialised bytes it delivers to 4 bytes.)
    for side, topic in (('left', BAG_LEFT), ('right', BAG_RIGHT)):
        assert [deserialize_message(data, CompressedImage) for data in received[side]] == [
            deserialize_message(data, CompressedImage) for data in recorded[topic]]
    stamps = [STAMP0 + k * PERIOD_NS for k in range(PAIRS)]
    assert sorted(received['left_info']) == sorted(received['right_info']) == stamps


# ------------------------------------------------------------------------------ the source


@pytest.mark.parametrize('fmt', ['png', 'jpeg'])
def test_synthetic_source_also_publishes_the_images_compressed(context, fmt):
    from stereo_mocap.nodes.stereo_source import StereoSource

    node = StereoSource(context=context, parameter_overrides=[
        Parameter('duration_s', value=0.5), Parameter('publish_compressed', value=True),
        Parameter('compressed_format', value=fmt), Parameter('publish_ground_truth',
                                                             value=False)])
    sent = {}
    try:
        for kind, pubs in (('raw', node._image_pubs), ('compressed', node._compressed_pubs)):
            for side, pub in pubs.items():
                pub.publish = lambda msg, key=(kind, side): sent.setdefault(key, msg)
        assert node._compressed_pubs['left'].topic_name == '/stereo/left/image_raw/compressed'
        node._start_ns = STAMP0
        node._publish_frame()
    finally:
        node.destroy_node()
    for side in ('left', 'right'):
        raw, compressed = sent['raw', side], sent['compressed', side]
        assert compressed.header == raw.header and compressed.format.startswith(f'mono8; {fmt}')
        pixels = conversions.image_to_array(raw)
        decoded = compressed_to_array(compressed, expected_size=(raw.width, raw.height))
        assert np.abs(decoded.astype(int) - pixels).max() <= (0 if fmt == 'png' else 30)


def test_source_refuses_an_unknown_compressed_format(context):
    from stereo_mocap.core.errors import StereoMocapError
    from stereo_mocap.nodes.stereo_source import StereoSource

    with pytest.raises(StereoMocapError, match="compressed_format:='webp' is not one of jpeg, "
                       "png"):
        StereoSource(context=context, parameter_overrides=[
            Parameter('compressed_format', value='webp')])


def test_demo_records_images_raw_or_compressed():
    from stereo_mocap.cli import demo

    assert demo._parse_args([]).record_images is None
    assert demo._parse_args(['--record-images']).record_images == 'raw'
    assert demo._parse_args(['--record-images=jpeg']).record_images == 'jpeg'
    assert demo._parse_args(['--record-images', 'png']).record_images == 'png'
    assert demo.COMPRESSED_IMAGE_TOPICS == ('/stereo/left/image_raw/compressed',
                                            '/stereo/right/image_raw/compressed')
