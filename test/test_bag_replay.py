"""Stereo bag replay: pairing by stamp, camera_info, schedule, loop, clock and errors."""

import itertools

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.ros.bag_io import BagWriter
from stereo_mocap.ros.bag_replay import (
    MAX_WAITING_PAIRS,
    SINGLE_PAIR_PERIOD_NS,
    StereoBagReplay,
    StereoPair,
    clock_message,
)

LEFT, RIGHT = '/stereo/left/image_raw', '/stereo/right/image_raw'
LEFT_INFO, RIGHT_INFO = '/stereo/left/camera_info', '/stereo/right/camera_info'
TOPICS = (LEFT, RIGHT, LEFT_INFO, RIGHT_INFO)
T0 = 1_700_000_000_000_000_000
FRAME_NS = 50_000_000  # 20 fps
N_PAIRS = 4


def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)


def _image(stamp_ns: int, side: str, seed: int) -> Image:
    pixels = np.random.default_rng(seed).integers(0, 256, (48, 64), dtype=np.uint8)
    return Image(header=_header(stamp_ns, f'{side}_optical'), height=48, width=64,
                 encoding='mono8', is_bigendian=0, step=64, data=pixels.tobytes())


def _info(stamp_ns: int, side: str, fx: float = 60.0) -> CameraInfo:
    tx = 0.0 if side == 'left' else -fx * 0.12
    return CameraInfo(header=_header(stamp_ns, f'{side}_optical'), height=48, width=64,
                      distortion_model='plumb_bob', d=[0.0] * 5,
                      k=[fx, 0.0, 32.0, 0.0, fx, 24.0, 0.0, 0.0, 1.0],
                      r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      p=[fx, 0.0, 32.0, tx, 0.0, fx, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0])


def _write(path, records, topics=None):
    types = {LEFT: Image, RIGHT: Image, LEFT_INFO: CameraInfo, RIGHT_INFO: CameraInfo}
    with BagWriter(path) as bag:
        for topic in topics or TOPICS:
            bag.add_topic(topic, types.get(topic, JointState))
        for topic, bag_ns, msg in records:
            bag.write(topic, msg, bag_ns)
    return path


def _stereo_records():
    """4 pairs (left image, left info, right image, right info, a few ms apart per frame), the
    calibration changing at frame 2, and one unmatched left image between frames 1 and 2."""
    records = []
    for i in range(N_PAIRS):
        stamp = T0 + i * FRAME_NS
        fx = 60.0 if i < 2 else 61.0
        records += [(LEFT, stamp + 1_000_000, _image(stamp, 'left', 2 * i)),
                    (LEFT_INFO, stamp + 1_100_000, _info(stamp, 'left', fx)),
                    (RIGHT, stamp + 2_000_000, _image(stamp, 'right', 2 * i + 1)),
                    (RIGHT_INFO, stamp + 2_100_000, _info(stamp, 'right', fx))]
        if i == 1:
            lone = stamp + FRAME_NS // 2
            records.append((LEFT, lone + 1_000_000, _image(lone, 'left', 99)))
    return records


@pytest.fixture
def stereo_bag(tmp_path):
    return _write(tmp_path / 'stereo', _stereo_records())


def _replay(path, **kwargs):
    return StereoBagReplay(path, LEFT, RIGHT, LEFT_INFO, RIGHT_INFO, **kwargs)


def test_pairs_in_order_with_stamps_images_and_latest_camera_info(stereo_bag):
    replay = _replay(stereo_bag)
    pairs = list(replay)
    assert [type(p) for p in pairs] == [StereoPair] * N_PAIRS
    assert [p.stamp_ns for p in pairs] == [T0 + i * FRAME_NS for i in range(N_PAIRS)]
    for i, pair in enumerate(pairs):
        stamp = T0 + i * FRAME_NS
        assert pair.left == _image(stamp, 'left', 2 * i)
        assert pair.right == _image(stamp, 'right', 2 * i + 1)
        assert pair.left.header.stamp == pair.right.header.stamp == _header(stamp, '').stamp
        assert pair.left_info.header.frame_id == 'left_optical'
        assert pair.right_info.p[3] == pytest.approx(-pair.right_info.k[0] * 0.12)
        assert pair.left_info.k[0] == (60.0 if i < 2 else 61.0)
        # the right camera_info of a frame is recorded after its right image: waited for
        assert pair.left_info.header.stamp == pair.right_info.header.stamp \
            == pair.left.header.stamp
        assert pair.loop == 0 and pair.clock_ns == stamp
    assert replay.unmatched == {LEFT: 1, RIGHT: 0}
    assert replay.pair_count == N_PAIRS and replay.loop_count == 0
    assert replay.summary() == (f'4 stereo pairs from {stereo_bag} (0 restarts); unmatched '
                                f'images: {LEFT}: 1, {RIGHT}: 0')


def test_schedule_follows_stamps_divided_by_rate(stereo_bag):
    for rate in (1.0, 2.0, 0.5):
        due = [p.due_s for p in _replay(stereo_bag, rate=rate)]
        assert due == pytest.approx([i * FRAME_NS / 1e9 / rate for i in range(N_PAIRS)])


def test_loop_restarts_with_loop_count_and_continuing_clock(stereo_bag):
    replay = _replay(stereo_bag, loop=True, rate=2.0)
    pairs = list(itertools.islice(replay, 3 * N_PAIRS + 1))
    assert [p.loop for p in pairs] == [0] * 4 + [1] * 4 + [2] * 4 + [3]
    assert [p.stamp_ns for p in pairs] == [T0 + (i % 4) * FRAME_NS for i in range(13)]
    # one pass lasts 4 frames (3 intervals plus one frame period) on the replay clock
    assert replay.loop_period_ns == N_PAIRS * FRAME_NS
    assert [p.clock_ns for p in pairs] == [T0 + i * FRAME_NS for i in range(13)]
    assert [p.due_s for p in pairs] == pytest.approx([i * FRAME_NS / 1e9 / 2 for i in range(13)])
    assert replay.loop_count == 3
    assert replay.unmatched == {LEFT: 3, RIGHT: 0}  # the lone image, once per finished pass
    assert pairs[4].left == pairs[0].left


def test_clock_at_runs_at_rate_and_stops_at_the_end(stereo_bag):
    replay = _replay(stereo_bag, rate=2.0)
    assert replay.clock_at(0.0) is None
    iterator = iter(replay)
    next(iterator)
    assert replay.clock_at(0.0) == T0
    assert replay.clock_at(0.05) == T0 + 100_000_000  # 0.05 s of wall time = 0.1 s of bag
    assert replay.clock_at(-1.0) == T0
    list(iterator)
    last = T0 + (N_PAIRS - 1) * FRAME_NS
    assert replay.clock_at(100.0) == last
    assert clock_message(last) == Clock(clock=_header(last, '').stamp)

    looping = _replay(stereo_bag, loop=True)
    list(itertools.islice(looping, 2 * N_PAIRS))
    assert looping.clock_at(100.0) == T0 + 100 * 10**9  # keeps running while looping


def test_camera_info_recorded_after_the_images_is_used(tmp_path):
    stamp = T0
    bag = _write(tmp_path / 'late_info', [
        (LEFT, 1, _image(stamp, 'left', 0)), (RIGHT, 2, _image(stamp, 'right', 1)),
        (RIGHT_INFO, 3, _info(stamp, 'right')), (LEFT_INFO, 4, _info(stamp, 'left'))])
    (pair,) = list(_replay(bag))
    assert pair.stamp_ns == stamp and pair.left_info.header.frame_id == 'left_optical'


def test_pair_without_any_camera_info_names_the_topic(tmp_path):
    records = [(LEFT_INFO, 1, _info(T0, 'left'))]
    for i in range(2):
        stamp = T0 + i * FRAME_NS
        records += [(LEFT, stamp + 2, _image(stamp, 'left', 0)),
                    (RIGHT, stamp + 3, _image(stamp, 'right', 1))]
    bag = _write(tmp_path / 'no_right_info', records)
    with pytest.raises(StereoMocapError,
                       match=rf"pair stamped {T0} ns has no camera_info on \['{RIGHT_INFO}'\]"):
        list(_replay(bag))
    single = _write(tmp_path / 'single', records[:3])
    with pytest.raises(StereoMocapError, match=r'has no camera_info on'):
        list(_replay(single))


def test_out_of_order_and_duplicate_images_are_unmatched(tmp_path):
    a, b, c = T0, T0 + FRAME_NS, T0 + 2 * FRAME_NS
    bag = _write(tmp_path / 'messy', [
        (LEFT_INFO, 1, _info(a, 'left')), (RIGHT_INFO, 2, _info(a, 'right')),
        (LEFT, 10, _image(a, 'left', 0)),     # its right image comes after pair b: given up
        (LEFT, 11, _image(b, 'left', 1)), (RIGHT, 12, _image(b, 'right', 2)),
        (RIGHT, 13, _image(a, 'right', 3)),   # pending until the end: unmatched
        (RIGHT, 14, _image(c, 'right', 4)), (RIGHT, 15, _image(c, 'right', 5)),  # duplicate
        (LEFT, 16, _image(c, 'left', 6))])
    replay = _replay(bag)
    pairs = list(replay)
    assert [p.stamp_ns for p in pairs] == [b, c]
    assert pairs[1].right == _image(c, 'right', 5)  # the later duplicate wins
    assert replay.unmatched == {LEFT: 1, RIGHT: 2}


def test_single_pair_loops_once_per_second(tmp_path):
    bag = _write(tmp_path / 'one', [
        (LEFT_INFO, 1, _info(T0, 'left')), (RIGHT_INFO, 2, _info(T0, 'right')),
        (LEFT, 3, _image(T0, 'left', 0)), (RIGHT, 4, _image(T0, 'right', 1))])
    pairs = list(itertools.islice(_replay(bag, loop=True), 3))
    assert [p.due_s for p in pairs] == [0.0, 1.0, 2.0]
    assert [p.clock_ns - T0 for p in pairs] == [0, SINGLE_PAIR_PERIOD_NS,
                                                2 * SINGLE_PAIR_PERIOD_NS]


def test_errors(tmp_path, stereo_bag):
    with pytest.raises(StereoMocapError, match=r'does not exist'):
        _replay(tmp_path / 'missing')
    with pytest.raises(StereoMocapError, match=(
            r"has no topic \['/cam/left'\]; it has: /stereo/left/camera_info "
            r'\(sensor_msgs/msg/CameraInfo, 4 msgs\).*/stereo/right/image_raw '
            r'\(sensor_msgs/msg/Image, 4 msgs\)')):
        StereoBagReplay(stereo_bag, '/cam/left', RIGHT, LEFT_INFO, RIGHT_INFO)
    with pytest.raises(StereoMocapError, match=r'four different topics'):
        StereoBagReplay(stereo_bag, LEFT, LEFT, LEFT_INFO, RIGHT_INFO)
    mixed = _write(tmp_path / 'mixed', [], topics=[LEFT, RIGHT, RIGHT_INFO, '/joints'])
    with pytest.raises(StereoMocapError, match=(
            r'/joints holds sensor_msgs/msg/JointState, expected sensor_msgs/msg/CameraInfo')):
        StereoBagReplay(mixed, LEFT, RIGHT, '/joints', RIGHT_INFO)
    with pytest.raises(StereoMocapError, match=(
            rf'{RIGHT_INFO} holds sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image')):
        StereoBagReplay(stereo_bag, LEFT, RIGHT_INFO, LEFT_INFO, RIGHT)
    for rate in (0.0, -1.0, float('inf'), float('nan'), '2', True):
        with pytest.raises(StereoMocapError, match=r'rate .* must be a positive finite number'):
            _replay(stereo_bag, rate=rate)
    joints = _write(tmp_path / 'joints', [], topics=[*TOPICS[:3], '/joints'])
    with pytest.raises(StereoMocapError, match=r"no topic \['/stereo/right/camera_info'\]"):
        _replay(joints)


def test_looping_a_bag_without_pairs_fails_instead_of_spinning(tmp_path):
    bag = _write(tmp_path / 'unpaired', [
        (LEFT_INFO, 1, _info(T0, 'left')), (RIGHT_INFO, 2, _info(T0, 'right')),
        (LEFT, 3, _image(T0, 'left', 0)), (RIGHT, 4, _image(T0 + 1, 'right', 1))])
    replay = _replay(bag)
    assert list(replay) == [] and replay.unmatched == {LEFT: 1, RIGHT: 1}
    with pytest.raises(StereoMocapError, match=r'has no stereo pair .* cannot be looped'):
        list(_replay(bag, loop=True))


def test_camera_info_of_the_pair_is_preferred_and_older_ones_are_reused(tmp_path):
    records = []
    for i in range(3):
        stamp = T0 + i * FRAME_NS
        records += [(LEFT, stamp + 1, _image(stamp, 'left', i)),
                    (RIGHT, stamp + 2, _image(stamp, 'right', i))]
        if i < 2:  # camera_info for frames 0 and 1 only, recorded after both images
            records += [(RIGHT_INFO, stamp + 3, _info(stamp, 'right', 60.0 + i)),
                        (LEFT_INFO, stamp + 4, _info(stamp, 'left', 60.0 + i))]
    pairs = list(_replay(_write(tmp_path / 'infos', records)))
    assert [p.stamp_ns for p in pairs] == [T0, T0 + FRAME_NS, T0 + 2 * FRAME_NS]
    assert [(p.left_info.k[0], p.right_info.k[0]) for p in pairs] == [
        (60.0, 60.0), (61.0, 61.0), (61.0, 61.0)]


def test_raw_replay_gives_the_same_pairs_as_serialised_bytes(tmp_path):
    records = _stereo_records()
    path = _write(tmp_path / 'stereo', records)
    pairs = list(_replay(path))
    raw_replay = _replay(path, raw=True, loop=True)
    raw = list(itertools.islice(raw_replay, 2 * N_PAIRS))
    assert [p.stamp_ns for p in raw] == [p.stamp_ns for p in pairs] * 2
    assert [(p.due_s, p.loop, p.clock_ns) for p in raw[:N_PAIRS]] == [
        (p.due_s, p.loop, p.clock_ns) for p in pairs]
    for message, data in zip(pairs, raw[N_PAIRS:], strict=True):
        fields = ('left', 'right', 'left_info', 'right_info')
        assert all(type(getattr(data, name)) is bytes for name in fields)
        assert [deserialize_message(getattr(data, name), type(getattr(message, name)))
                for name in fields] == [getattr(message, name) for name in fields]
    assert raw_replay.unmatched == {LEFT: 2, RIGHT: 0}


def test_first_camera_info_received_after_later_images_is_waited_for(tmp_path):
    records = [(RIGHT_INFO, 1, _info(T0, 'right'))]
    for i in range(3):
        stamp = T0 + i * FRAME_NS
        records += [(LEFT, stamp + 2, _image(stamp, 'left', i)),
                    (RIGHT, stamp + 3, _image(stamp, 'right', i))]
    # The left camera_info of frame 0 arrives only after frame 2's images, then frame 2's.
    records += [(LEFT_INFO, T0 + 3 * FRAME_NS, _info(T0, 'left', 60.0)),
                (LEFT_INFO, T0 + 3 * FRAME_NS + 1, _info(T0 + 2 * FRAME_NS, 'left', 62.0))]
    pairs = list(_replay(_write(tmp_path / 'late_first_info', records)))
    assert [p.stamp_ns for p in pairs] == [T0 + i * FRAME_NS for i in range(3)]
    assert [p.left_info.k[0] for p in pairs] == [60.0, 60.0, 62.0]
    assert {p.right_info.k[0] for p in pairs} == {60.0}
    # Never any left camera_info: an error naming it, once MAX_WAITING_PAIRS are held.
    many = [(RIGHT_INFO, 1, _info(T0, 'right'))]
    for i in range(MAX_WAITING_PAIRS + 2):
        stamp = T0 + i * FRAME_NS
        many += [(LEFT, stamp + 2, _image(stamp, 'left', 0)),
                 (RIGHT, stamp + 3, _image(stamp, 'right', 1))]
    replay = _replay(_write(tmp_path / 'no_left_info', many))
    with pytest.raises(StereoMocapError, match=rf"stamped {T0} ns has no camera_info on "
                                               rf"\['{LEFT_INFO}'\]"):
        list(replay)
