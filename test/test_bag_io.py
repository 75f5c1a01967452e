"""Bag I/O: rclpy messages through rosbag2 MCAP and sqlite3 bags, checked independently."""


import subprocess

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from conftest import plain_message as _plain
from rclpy.duration import Duration
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header, String

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.ros.bag_io import (
    BAG_VERSION,
    RESERVE_NAME,
    BagFullError,
    BagReader,
    BagWriter,
    cdr_header_stamp_ns,
    cdr_with_header_stamp,
    message_class,
)

STORAGES = ['mcap', 'sqlite3']
IMAGE = '/stereo/left/image_raw'
INFO = '/stereo/left/camera_info'
JOINTS = '/skeleton/joint_states'
T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)


def _image(i: int, stamp_ns: int) -> Image:
    pixels = np.random.default_rng(i).integers(0, 256, (480, 640), dtype=np.uint8)
    return Image(header=_header(stamp_ns, 'left_optical'), height=480, width=640,
                 encoding='mono8', is_bigendian=0, step=640, data=pixels.tobytes())


def _camera_info(stamp_ns: int) -> CameraInfo:
    return CameraInfo(header=_header(stamp_ns, 'left_optical'), height=480, width=640,
                      distortion_model='plumb_bob', d=[-0.1, 0.01, 0.001, -0.002, 0.0],
                      k=[600.0, 0.0, 320.5, 0.0, 601.0, 240.5, 0.0, 0.0, 1.0],
                      r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      p=[600.0, 0.0, 320.5, -72.0, 0.0, 601.0, 240.5, 0.0, 0.0, 0.0, 1.0, 0.0],
                      binning_x=1, binning_y=1)


def _joints(i: int, stamp_ns: int) -> JointState:
    names = ['pelvis_rx', 'pelvis_ry', 'l_knee', 'r_elbow']
    return JointState(header=_header(stamp_ns, 'world'), name=names,
                      position=[0.1 * i + k for k in range(4)], velocity=[0.5, -0.5, 0.0, 1.5],
                      effort=[])


def _sample() -> list[tuple[str, int, object]]:
    """Interleaved frames: 4 images, 2 camera infos, 4 joint states (timestamps distinct)."""
    out = []
    for i in range(4):
        stamp = T0 + i * FRAME_NS
        out.append((IMAGE, stamp, _image(i, stamp)))
        out.append((JOINTS, stamp + 1_000_000, _joints(i, stamp)))
        if i % 2 == 0:
            out.append((INFO, stamp + 10, _camera_info(stamp)))
    return out


def _write(path, storage, records, compression=None):
    with BagWriter(path, storage=storage, compression=compression) as bag:
        bag.add_topic(IMAGE, 'sensor_msgs/msg/Image')
        bag.add_topic(INFO, CameraInfo)
        bag.add_topic(JOINTS, 'sensor_msgs/msg/JointState')
        for topic, stamp, msg in records:
            bag.write(topic, msg, stamp)
    return path


@pytest.fixture(params=STORAGES)
def storage(request):
    return request.param


@pytest.fixture
def records():
    return _sample()


@pytest.fixture
def bag(tmp_path, storage, records):
    return _write(tmp_path / f'bag_{storage}', storage, records)



# ------------------------------------------------------------------------------------ round trip


def test_round_trip_field_by_field(bag, records):
    with BagReader(bag) as reader:
        assert reader.topics() == {IMAGE: 'sensor_msgs/msg/Image',
                                   INFO: 'sensor_msgs/msg/CameraInfo',
                                   JOINTS: 'sensor_msgs/msg/JointState'}
        assert reader.message_count == len(records) == 10
        assert reader.message_counts() == {IMAGE: 4, INFO: 2, JOINTS: 4}
        stamps = sorted(stamp for _, stamp, _ in records)
        assert reader.start_ns == stamps[0]
        assert reader.end_ns == stamps[-1]
        assert reader.duration_ns == stamps[-1] - stamps[0]
        read = list(reader.messages())

    expected = sorted(records, key=lambda r: r[1])
    assert [(t, s) for t, s, _ in read] == [(t, s) for t, s, _ in expected]
    for (_, _, got), (_, _, want) in zip(read, expected, strict=True):
        assert type(got) is type(want)
        assert _plain(got) == _plain(want)
        assert got == want
    images = [(m, w) for (t, _, m), (_, _, w) in zip(read, expected, strict=True) if t == IMAGE]
    assert len(images) == 4
    for got, want in images:
        assert (got.width, got.height, got.encoding, got.step) == (640, 480, 'mono8', 640)
        assert bytes(got.data) == bytes(want.data)


def test_metadata_yaml_lists_topics_types_and_counts(bag, storage):
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == BAG_VERSION == 9
    assert meta['storage_identifier'] == storage
    assert meta['message_count'] == 10
    assert meta['compression_mode'] == '' and meta['compression_format'] == ''
    files = meta['relative_file_paths']
    assert len(files) == 1 and (bag / files[0]).is_file()
    assert files[0].endswith('.mcap' if storage == 'mcap' else '.db3')
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert {name: (t['topic_metadata']['type'], t['message_count'])
            for name, t in topics.items()} == {IMAGE: ('sensor_msgs/msg/Image', 4),
                                              INFO: ('sensor_msgs/msg/CameraInfo', 2),
                                              JOINTS: ('sensor_msgs/msg/JointState', 4)}
    image = topics[IMAGE]['topic_metadata']
    assert image['serialization_format'] == 'cdr'
    assert image['type_description_hash'] == get_typestore(Stores.ROS2_JAZZY).hash_rihs01(
        'sensor_msgs/msg/Image')
    # Jazzy (version 9): a YAML list of profiles with policy names, not a YAML-in-a-string.
    (qos,) = image['offered_qos_profiles']
    assert (qos['history'], qos['depth'], qos['reliability'], qos['durability']) == (
        'keep_last', 10, 'reliable', 'volatile')
    assert qos['deadline'] == {'sec': 0, 'nsec': 0}


def test_independent_rosbags_reader_decodes_image(bag, records):
    store = get_typestore(Stores.ROS2_JAZZY)
    want = [m for t, _, m in records if t == IMAGE]
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections}[IMAGE] == 'sensor_msgs/msg/Image'
        conns = [c for c in reader.connections if c.topic == IMAGE]
        # the message definition is stored beside the data (what Foxglove decodes with)
        assert 'uint8[] data' in reader.topics[IMAGE].msgdef.data
        decoded = [store.deserialize_cdr(data, conn.msgtype)
                   for conn, _, data in reader.messages(connections=conns)]
    assert len(decoded) == 4
    for got, ref in zip(decoded, want, strict=True):
        assert (got.width, got.height, got.encoding, got.step) == (640, 480, 'mono8', 640)
        assert got.data.tobytes() == bytes(ref.data)
        assert got.header.stamp.sec == ref.header.stamp.sec
        assert got.header.frame_id == 'left_optical'


def test_storage_file_alone_is_readable(bag, storage):
    (storage_file,) = [p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3')]
    with BagReader(storage_file) as reader:
        assert reader.message_count == 10
        assert set(reader.topics()) == {IMAGE, INFO, JOINTS}
        assert len(list(reader.messages(JOINTS))) == 4


def test_out_of_order_writes_read_back_sorted(tmp_path, storage):
    with BagWriter(tmp_path / 'b', storage=storage) as writer:
        writer.add_topic('/s', String)
        for stamp in [50, 10, 40, 20, 30]:
            writer.write('/s', String(data=str(stamp)), stamp)
    with BagReader(tmp_path / 'b') as reader:
        assert [(s, m.data) for _, s, m in reader.messages()] == [
            (s, str(s)) for s in (10, 20, 30, 40, 50)]


# --------------------------------------------------------------------------------- filtering


def test_filter_by_topic_and_time(bag, records):
    stamps = sorted(stamp for _, stamp, _ in records)
    with BagReader(bag) as reader:
        only_joints = list(reader.messages(topics=[JOINTS]))
        assert [t for t, _, _ in only_joints] == [JOINTS] * 4
        assert all(isinstance(m, JointState) for _, _, m in only_joints)
        assert [t for t, _, _ in reader.messages(INFO)] == [INFO] * 2
        two = {t for t, _, _ in reader.messages(topics={IMAGE, INFO})}
        assert two == {IMAGE, INFO}
        assert list(reader.messages(topics=[])) == []

        # [start, stop): start inclusive, stop exclusive
        window = [s for _, s, _ in reader.messages(start_ns=stamps[2], stop_ns=stamps[6])]
        assert window == stamps[2:6]
        assert [s for _, s, _ in reader.messages(start_ns=stamps[7])] == stamps[7:]
        assert [s for _, s, _ in reader.messages(stop_ns=stamps[3])] == stamps[:3]
        both = [(t, s) for t, s, _ in reader.messages([IMAGE], T0 + FRAME_NS, T0 + 3 * FRAME_NS)]
        assert both == [(IMAGE, T0 + FRAME_NS), (IMAGE, T0 + 2 * FRAME_NS)]


# ------------------------------------------------------------------------------ QoS, compression


def test_offered_qos_round_trip(tmp_path, storage):
    sensor = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.BEST_EFFORT,
                        durability=QoSDurabilityPolicy.TRANSIENT_LOCAL,
                        deadline=Duration(seconds=1, nanoseconds=500_000_000))
    path = tmp_path / 'qos'
    with BagWriter(path, storage=storage) as writer:
        writer.add_topic('/a', String, qos=sensor)
        writer.add_topic('/b', String, qos=[])
        writer.add_topic('/c', String)
        assert writer.topics == {'/a': 'std_msgs/msg/String', '/b': 'std_msgs/msg/String',
                                 '/c': 'std_msgs/msg/String'}
        writer.write('/a', String(data='x'), 1)
    with BagReader(path) as reader:
        (got,) = reader.offered_qos('/a')
        assert (got.depth, got.reliability, got.durability) == (
            5, QoSReliabilityPolicy.BEST_EFFORT, QoSDurabilityPolicy.TRANSIENT_LOCAL)
        assert got.deadline.nanoseconds == 1_500_000_000
        assert reader.offered_qos('/b') == []
        (default,) = reader.offered_qos('/c')
        assert (default.depth, default.reliability) == (10, QoSReliabilityPolicy.RELIABLE)
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in meta['topics_with_message_count']}
    (qos_a,) = topics['/a']['offered_qos_profiles']
    assert (qos_a['reliability'], qos_a['durability'], qos_a['deadline']) == (
        'best_effort', 'transient_local', {'sec': 1, 'nsec': 500_000_000})
    assert topics['/b']['offered_qos_profiles'] == []


def test_zstd_mcap_chunks(tmp_path, records):
    for i, (topic, stamp, _) in enumerate(records):  # smooth images, as a camera sees
        if topic == IMAGE:
            ramp = np.add.outer(np.arange(480), np.arange(640)).astype(np.uint8) // 4 + i
            records[i] = (topic, stamp, Image(header=_header(stamp, 'left_optical'), height=480,
                                              width=640, encoding='mono8', step=640,
                                              data=ramp.tobytes()))
    plain = _write(tmp_path / 'plain', 'mcap', records)
    packed = _write(tmp_path / 'packed', 'mcap', records, compression='zstd')
    size = {p.name: sum(f.stat().st_size for f in p.iterdir()) for p in (plain, packed)}
    assert size['packed'] < size['plain'] / 5
    assert b'zstd' in (packed / 'packed.mcap').read_bytes()  # the chunks' compression field
    assert b'zstd' not in (plain / 'plain.mcap').read_bytes()
    with BagReader(packed) as reader:
        read = list(reader.messages())
    assert [_plain(m) for _, _, m in read] == [
        _plain(m) for _, _, m in sorted(records, key=lambda r: r[1])]
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(packed) as reader:
        assert not reader.compression_mode  # chunk compression is internal to MCAP
        conn, _, data = next(iter(reader.messages()))
        assert store.deserialize_cdr(data, conn.msgtype).width == 640


def test_message_class_resolves_type_strings():
    assert message_class('sensor_msgs/msg/Image') is Image
    assert message_class('std_msgs/msg/String') is String


# ------------------------------------------------------------------------------ writer errors


def test_writer_refuses_existing_path(tmp_path):
    (tmp_path / 'old').mkdir()
    with pytest.raises(StereoMocapError, match=r'exists already.*new folder name'):
        BagWriter(tmp_path / 'old')


def test_writer_refuses_unknown_storage_and_compression(tmp_path):
    with pytest.raises(StereoMocapError, match=r"unknown bag storage 'rosbag1'.*mcap.*sqlite3"):
        BagWriter(tmp_path / 'b', storage='rosbag1')
    with pytest.raises(StereoMocapError, match=r"unknown bag compression 'lz4'"):
        BagWriter(tmp_path / 'b', compression='lz4')
    with pytest.raises(StereoMocapError, match=r'needs storage="mcap"'):
        BagWriter(tmp_path / 'b', storage='sqlite3', compression='zstd')
    assert not (tmp_path / 'b').exists()


def test_writer_topic_errors(tmp_path, storage):
    with BagWriter(tmp_path / 'b', storage=storage) as writer:
        writer.add_topic(JOINTS, JointState)
        with pytest.raises(StereoMocapError, match=r"'/nope' is not registered.*add_topic"):
            writer.write('/nope', JointState(), 1)
        with pytest.raises(StereoMocapError, match=r'registered already'):
            writer.add_topic(JOINTS, JointState)
        for bad in ['no_slash', '/a//b', '/a/', '/1st', 3]:
            with pytest.raises(StereoMocapError, match=r'not a fully qualified ROS topic name'):
                writer.add_topic(bad, JointState)
        with pytest.raises(StereoMocapError, match=r"'nonexistent_pkg' cannot be imported"):
            writer.add_topic('/x', 'nonexistent_pkg/msg/Thing')
        with pytest.raises(StereoMocapError, match=r'sensor_msgs.msg has no message class'):
            writer.add_topic('/x', 'sensor_msgs/msg/Nope')
        with pytest.raises(StereoMocapError, match=r'not of the form "pkg/msg/Name"'):
            writer.add_topic('/x', 'sensor_msgs/Image')
        with pytest.raises(StereoMocapError, match=r'not an rclpy.qos.QoSProfile'):
            writer.add_topic('/x', Image, qos=['reliable'])
        with pytest.raises(StereoMocapError, match=r'not an rclpy.qos.QoSProfile'):
            writer.add_topic('/x', Image, qos='reliable')
        with pytest.raises(StereoMocapError, match=r'holds sensor_msgs/msg/JointState.*Image'):
            writer.write(JOINTS, Image(), 1)
        for stamp in [-1, 1.5, None, True]:
            with pytest.raises(StereoMocapError, match=r'non-negative integer'):
                writer.write(JOINTS, JointState(), stamp)
        writer.write(JOINTS, JointState(name=['a'], position=[1.0]), np.int64(7))
        assert writer.topics == {JOINTS: 'sensor_msgs/msg/JointState'}
    with pytest.raises(StereoMocapError, match=r'is closed'):
        writer.write(JOINTS, JointState(), 8)
    with BagReader(tmp_path / 'b') as reader:
        assert [(s, list(m.position)) for _, s, m in reader.messages()] == [(7, [1.0])]


def test_writer_needs_open(tmp_path):
    writer = BagWriter(tmp_path / 'b')
    with pytest.raises(StereoMocapError, match=r'not open.*with BagWriter'):
        writer.add_topic('/a', String)


def test_exception_inside_with_aborts_without_metadata(tmp_path, storage):
    path = tmp_path / 'b'
    with pytest.raises(RuntimeError, match='boom'), BagWriter(path, storage=storage) as writer:
        writer.add_topic('/a', String)
        writer.write('/a', String(data='x'), 1)
        raise RuntimeError('boom')
    assert path.is_dir() and not (path / 'metadata.yaml').exists()
    with pytest.raises(StereoMocapError, match=r'no metadata.yaml'):
        BagReader(path)


# ------------------------------------------------------------------------------ reader errors


def test_reader_missing_and_non_bag_paths(tmp_path):
    with pytest.raises(StereoMocapError, match=r'does not exist; check the path'):
        BagReader(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(StereoMocapError, match=r'not a rosbag2 bag: no metadata.yaml'):
        BagReader(tmp_path / 'empty')
    text = tmp_path / 'notes.txt'
    text.write_text('hello')
    with pytest.raises(StereoMocapError, match=r'notes.txt is not a rosbag2 bag'):
        BagReader(text)
    fake = tmp_path / 'fake.mcap'
    fake.write_bytes(b'not an mcap file at all')
    with pytest.raises(StereoMocapError, match=r'fake.mcap is not a readable rosbag2 bag'):
        BagReader(fake).open()
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text('rosbag2_bagfile_information: [this is: not, valid')
    with pytest.raises(StereoMocapError, match=r'broken is not a readable rosbag2 bag'):
        with BagReader(broken):
            pass


def test_reader_hints_at_storage_file_without_metadata(bag):
    (bag / 'metadata.yaml').unlink()
    with pytest.raises(StereoMocapError, match=r'no metadata.yaml; it holds .*pass that file'):
        BagReader(bag)


def test_reader_topic_errors(bag):
    with BagReader(bag) as reader:
        with pytest.raises(StereoMocapError, match=r"\['/left/image'\] not in bag.*ros2 bag info"):
            reader.messages(topics=['/left/image', IMAGE])
        with pytest.raises(StereoMocapError, match=r'not in bag'):
            reader.offered_qos('/nope')
        with pytest.raises(StereoMocapError, match=r'start_ns=1.5 must be None or an integer'):
            reader.messages(start_ns=1.5)
        iterator = reader.messages(JOINTS)
        next(iterator)
    with pytest.raises(StereoMocapError, match=r'closed while reading'):
        next(iterator)
    with pytest.raises(StereoMocapError, match=r'not open'):
        reader.topics()


def test_reader_unknown_message_type(tmp_path, storage):
    path = tmp_path / 'custom'
    with Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()]) as writer:
        thing = writer.add_connection('/thing', 'nonexistent_pkg/msg/Thing', msgdef='int32 x\n',
                                      rihs01='RIHS01_' + '0' * 64)
        strings = writer.add_connection('/chatter', 'std_msgs/msg/String',
                                        typestore=get_typestore(Stores.ROS2_JAZZY))
        writer.write(thing, 5, b'\x00\x01\x00\x00\x2a\x00\x00\x00')
        writer.write(strings, 6, bytes.fromhex('000100000300000068690000'))
    with BagReader(path) as reader:
        assert reader.topics() == {'/chatter': 'std_msgs/msg/String',
                                   '/thing': 'nonexistent_pkg/msg/Thing'}
        with pytest.raises(StereoMocapError,
                           match=r"topic '/thing'.*'nonexistent_pkg/msg/Thing'.*install"):
            reader.messages(['/thing'])
        with pytest.raises(StereoMocapError, match=r'nonexistent_pkg/msg/Thing'):
            reader.messages()
        assert [(t, m.data) for t, _, m in reader.messages('/chatter')] == [('/chatter', 'hi')]


def test_reader_reports_undecodable_message(tmp_path, storage):
    path = tmp_path / 'bad'
    with Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()]) as writer:
        conn = writer.add_connection(IMAGE, 'sensor_msgs/msg/Image',
                                     typestore=get_typestore(Stores.ROS2_JAZZY))
        writer.write(conn, 9, b'\x00\x01\x00\x00garbage')
    with BagReader(path) as reader, pytest.raises(
            StereoMocapError, match=r"on '/stereo/left/image_raw' at 9 ns.*does not deserialise"):
        list(reader.messages())


# ------------------------------------------------------------------------- serialised writes


def test_write_serialized_round_trip(tmp_path, storage):
    joints = [_joints(i, T0 + i) for i in range(3)]
    path = tmp_path / 'raw'
    with BagWriter(path, storage=storage) as writer:
        writer.add_topic(JOINTS, JointState)
        writer.write_serialized(JOINTS, serialize_message(joints[0]), T0)
        writer.write_serialized(JOINTS, bytearray(serialize_message(joints[1])), T0 + 1)
        writer.write_serialized(JOINTS, memoryview(serialize_message(joints[2])), T0 + 2)
        with pytest.raises(StereoMocapError, match=r"'/nope' is not registered"):
            writer.write_serialized('/nope', serialize_message(joints[0]), T0)
        with pytest.raises(StereoMocapError, match=r'must be bytes, got JointState.*write\(\)'):
            writer.write_serialized(JOINTS, joints[0], T0)
        with pytest.raises(StereoMocapError, match=r'2 bytes, too short for CDR'):
            writer.write_serialized(JOINTS, b'\x00\x01', T0)
        with pytest.raises(StereoMocapError, match=r'non-negative integer'):
            writer.write_serialized(JOINTS, serialize_message(joints[0]), -5)
    with pytest.raises(StereoMocapError, match=r'is closed'):
        writer.write_serialized(JOINTS, serialize_message(joints[0]), T0)
    with BagReader(path) as reader:
        read = list(reader.messages())
    assert [s for _, s, _ in read] == [T0, T0 + 1, T0 + 2]
    assert [_plain(m) for _, _, m in read] == [_plain(m) for m in joints]


# ------------------------------------------------------------------------------ raw access


def test_raw_messages_are_the_serialised_bytes_and_carry_the_header_stamp(bag, records):
    with BagReader(bag) as reader:
        raw = list(reader.raw_messages([IMAGE, INFO], start_ns=T0 + 1))
    expected = [(t, s, m) for t, s, m in sorted(records, key=lambda r: r[1])
                if t in (IMAGE, INFO) and s >= T0 + 1]
    assert [(t, s) for t, s, _ in raw] == [(t, s) for t, s, _ in expected]
    assert all(type(data) is bytes for _, _, data in raw)
    # Compared decoded: CDR padding bytes are not defined, so two serialisations of one
    # message may differ in them.
    assert [deserialize_message(data, type(m)) for (_, _, data), (_, _, m)
            in zip(raw, expected, strict=True)] == [m for _, _, m in expected]
    assert [cdr_header_stamp_ns(data) for _, _, data in raw] == [
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in expected]
    with BagReader(bag) as reader, pytest.raises(StereoMocapError, match='not in bag'):
        reader.raw_messages('/nope')


def test_cdr_header_stamp_reads_both_byte_orders_and_refuses_other_data():
    little = serialize_message(_joints(0, T0 + 5))
    assert cdr_header_stamp_ns(little) == T0 + 5
    sec, nanosec = divmod(T0 + 5, 10**9)
    big = b'\x00\x00\x00\x00' + sec.to_bytes(4, 'big') + nanosec.to_bytes(4, 'big')
    assert cdr_header_stamp_ns(big) == T0 + 5
    for data in (b'\x00\x01\x00', b'\x00\x03' + little[2:], b''):
        with pytest.raises(StereoMocapError, match='not plain CDR'):
            cdr_header_stamp_ns(data)


def test_cdr_with_header_stamp_rewrites_only_the_stamp():
    message = _image(3, T0)
    data = serialize_message(message)
    moved = cdr_with_header_stamp(data, T0 + 123_456_789_012)
    assert type(moved) is bytes and len(moved) == len(data)
    assert cdr_header_stamp_ns(moved) == T0 + 123_456_789_012
    assert moved[:4] == data[:4] and moved[12:] == data[12:]
    decoded = deserialize_message(moved, Image)
    assert decoded.data == message.data and decoded.header.frame_id == 'left_optical'
    with pytest.raises(StereoMocapError, match='does not fit'):
        cdr_with_header_stamp(data, 2**31 * 10**9)
    with pytest.raises(StereoMocapError, match='not plain CDR'):
        cdr_with_header_stamp(b'\x00\x03' + data[2:], T0)


# ------------------------------------------------------------------------------------ disk full


@pytest.fixture
def small_disk(tmp_path):
    """A 16 MiB tmpfs of this test's own (root only: mounting is the one way to fill a disk)."""
    mount = tmp_path / 'disk'
    mount.mkdir()
    done = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=16m', 'tmpfs', str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f'cannot mount a small tmpfs here (needs root): {done.stderr.strip()}')
    try:
        yield mount
    finally:
        subprocess.run(['umount', '-l', str(mount)], check=True)   # -l: even if still open


def _fill(path) -> None:
    """Write a file until the filesystem refuses (another program filling the disk)."""
    with open(path, 'wb', buffering=0) as filler:
        block = bytes(2**16)
        try:
            while filler.write(block):
                pass
        except OSError:
            pass


@pytest.mark.parametrize('who', ['the bag', 'another program'])
def test_a_bag_on_a_disk_that_fills_up_is_closed_and_readable(small_disk, storage, who):
    # The bag itself filling the disk (its images), or another program filling it while
    # the joint states wait in memory for their chunk: either way the writer stops with
    # BagFullError, and close() finishes the bag in its reserve with every message written.
    path = small_disk / 'bag'
    written = []
    with BagWriter(path, storage=storage) as bag:
        assert (path / RESERVE_NAME).is_file()
        bag.add_topic(IMAGE, Image)
        bag.add_topic(JOINTS, JointState)
        with pytest.raises(BagFullError, match=f'bag {path}: disk full'):
            for i in range(10_000):
                stamp = T0 + i * FRAME_NS
                if who == 'the bag':
                    topic, msg = IMAGE, _image(i % 4, stamp)
                else:
                    topic, msg = JOINTS, _joints(i, stamp)
                    if i == 50:
                        _fill(small_disk / 'filler')
                bag.write(topic, msg, stamp)
                written.append((topic, stamp))
        with pytest.raises(BagFullError):          # and nothing more after that
            bag.write(JOINTS, _joints(0, T0), T0)
    assert len(written) >= 10 and not (path / RESERVE_NAME).exists()
    with Reader(path) as reader:
        assert [(c.topic, t) for c, t, _ in reader.messages()] == written


def test_a_bag_is_not_started_on_a_full_disk_and_leaves_no_folder(small_disk):
    _fill(small_disk / 'filler')
    with pytest.raises(StereoMocapError, match='cannot create bag .*disk full'):
        BagWriter(small_disk / 'bag').open()
    assert not (small_disk / 'bag').exists()
