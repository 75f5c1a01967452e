"""recorder node: topics recorded over real DDS into MCAP and sqlite3 bags, and its errors."""

import errno
import os
import re
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from builtin_interfaces.msg import Time
from conftest import plain_message as _plain
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSHistoryPolicy,
    QoSProfile,
    QoSReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.health import ERROR
from stereo_mocap.nodes.recorder import (
    QUEUE_DEPTH,
    Recorder,
    default_output,
    recordable_qos,
    subscription_qos,
)
from stereo_mocap.ros import bag_io
from stereo_mocap.ros.bag_io import BagReader
from stereo_mocap.ros.bag_replay import StereoBagReplay
from stereo_mocap.ros.graph import pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]
N_MESSAGES = 6
T0 = 1_700_000_000_000_000_000


# ------------------------------------------------------------------------------ helpers


def _header(i: int, frame_id: str) -> Header:
    stamp = T0 + i * 33_333_333
    return Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame_id)


def _image(i: int) -> Image:
    pixels = np.random.default_rng(i).integers(0, 256, (48, 64), dtype=np.uint8)
    return Image(header=_header(i, 'left_optical'), height=48, width=64, encoding='mono8',
                 is_bigendian=0, step=64, data=pixels.tobytes())


def _joints(i: int) -> JointState:
    return JointState(header=_header(i, 'world'), name=['l_knee', 'r_elbow'],
                      position=[0.1 * i, -0.2 * i], velocity=[], effort=[])


def _wait_for(condition, timeout_s: float, what: str, spin=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        if spin is not None:
            spin()
        else:
            time.sleep(0.05)


def _wait_subscribed(executor, publisher) -> None:
    """Spin until the recorder subscribed to ``publisher``'s topic, and matched it."""
    _wait_for(lambda: publisher.get_subscription_count() == 1, 15.0,
              f'the recorder to subscribe {publisher.topic_name}',
              lambda: executor.spin_once(0.05))
    time.sleep(0.3)                 # the recorder's reader matches our writer too


@pytest.fixture
def domain_id():
    return pick_domain_id()


@pytest.fixture
def recorder_env(tmp_path, domain_id):
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_LOG_DIR=str(tmp_path / 'ros_log'), PYTHONUNBUFFERED='1')
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get('PYTHONPATH')]))
    return env


class Recorders:
    """Recorder subprocesses, every one terminated at the end of the test."""

    def __init__(self, tmp_path: Path, env: dict[str, str]) -> None:
        self.tmp_path, self.env, self.procs = tmp_path, env, []

    def start(self, name: str, *params: str) -> subprocess.Popen:
        args = [sys.executable, '-m', 'stereo_mocap.nodes.recorder', '--ros-args',
                '-r', f'__node:=recorder_{name}']
        for param in params:
            args += ['-p', param]
        log = open(self.tmp_path / f'{name}.log', 'wb')  # closed in terminate_all
        proc = subprocess.Popen(args, env=self.env, cwd=self.tmp_path, stdout=log,
                                stderr=subprocess.STDOUT)
        proc.log_file = log
        self.procs.append(proc)
        return proc

    def finish(self, proc: subprocess.Popen, timeout_s: float = 15.0,
               interrupt: bool = False) -> tuple[int, str]:
        if interrupt:
            proc.send_signal(signal.SIGINT)
        try:
            status = proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
            pytest.fail(f'recorder did not exit within {timeout_s} s:\n{self.output(proc)}')
        return status, self.output(proc)

    @staticmethod
    def output(proc: subprocess.Popen) -> str:
        proc.log_file.flush()
        return Path(proc.log_file.name).read_text(errors='replace')

    def terminate_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            proc.log_file.close()


@pytest.fixture
def recorders(tmp_path, recorder_env):
    procs = Recorders(tmp_path, recorder_env)
    try:
        yield procs
    finally:
        procs.terminate_all()


@pytest.fixture
def ros(domain_id):
    """A private rclpy context on the test's domain, with a node and an executor."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node('recorder_test_publisher', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


# ------------------------------------------------------------------------------ over DDS


def test_records_images_and_joint_states_in_both_storages(tmp_path, recorders, ros):
    node, executor = ros
    images = node.create_publisher(Image, '/a', 10)                     # reliable
    joints = node.create_publisher(JointState, '/b', qos_profile_sensor_data)  # best effort
    bags = {storage: tmp_path / f'bag_{storage}' for storage in ('mcap', 'sqlite3')}
    procs = {storage: recorders.start(storage, 'topics:=[/a,/b]', f'output:={bag}',
                                      f'storage:={storage}', 'discovery_timeout_s:=20.0')
             for storage, bag in bags.items()}

    _wait_for(lambda: images.get_subscription_count() >= 2
              and joints.get_subscription_count() >= 2, 20.0,
              'both recorders to subscribe /a and /b', lambda: executor.spin_once(0.05))
    time.sleep(0.5)  # let the recorders' readers finish matching our writers too
    sent_from = time.time_ns()
    for i in range(N_MESSAGES):
        images.publish(_image(i))
        joints.publish(_joints(i))
        executor.spin_once(0.02)
    time.sleep(0.5)
    sent_to = time.time_ns()
    results = {storage: recorders.finish(proc, interrupt=True)
               for storage, proc in procs.items()}

    for storage, bag in bags.items():
        status, log = results[storage]
        assert status == 0, log
        # /a is reliable: every message. /b is best effort, which may drop a sample when the
        # machine is loaded: at most one lost, and what arrived is what was sent, in order.
        assert f'bag {bag} closed: ' in log, log
        assert (bag / 'metadata.yaml').is_file()
        with BagReader(bag) as reader:
            assert reader.topics() == {'/a': 'sensor_msgs/msg/Image',
                                       '/b': 'sensor_msgs/msg/JointState'}
            counts = reader.message_counts()
            assert counts['/a'] == N_MESSAGES and N_MESSAGES - 1 <= counts['/b'] <= N_MESSAGES
            read = list(reader.messages())
            (qos_a,) = reader.offered_qos('/a')
            (qos_b,) = reader.offered_qos('/b')
        got_images = [m for t, _, m in read if t == '/a']
        got_joints = [m for t, _, m in read if t == '/b']
        assert [_plain(m) for m in got_images] == [_plain(_image(i)) for i in range(N_MESSAGES)]
        sent_joints = [_plain(_joints(i)) for i in range(N_MESSAGES)]
        positions = [sent_joints.index(_plain(m)) for m in got_joints]
        assert positions == sorted(set(positions)), positions
        # bag timestamps are receive times (system clock), not the header stamps
        stamps = [s for _, s, _ in read]
        assert all(sent_from <= s <= sent_to for s in stamps), (sent_from, stamps, sent_to)
        assert qos_a.reliability == QoSReliabilityPolicy.RELIABLE
        assert qos_b.reliability == QoSReliabilityPolicy.BEST_EFFORT
        assert 'subscribed /b (sensor_msgs/msg/JointState, best_effort' in log, log
        assert 'subscribed /a (sensor_msgs/msg/Image, reliable' in log, log
        # Every message of the reliable /a, numbered from the publisher's first: no shortfall.
        assert f'/a: {N_MESSAGES} (sequence 1-{N_MESSAGES})' in log, log
        assert 'shortfall: /a' not in log, log
        meta = yaml.safe_load((bag / 'metadata.yaml').read_text())
        assert meta['rosbag2_bagfile_information']['storage_identifier'] == storage


def test_discovery_timeout_names_unknown_topic_and_removes_the_empty_bag(
        tmp_path, recorders, ros):
    node, executor = ros
    node.create_publisher(JointState, '/known', 10)
    bag = tmp_path / 'partial'
    proc = recorders.start('timeout', 'topics:=[/known,/nobody_publishes]', f'output:={bag}',
                           'discovery_timeout_s:=2.0')
    deadline = time.monotonic() + 15.0
    while proc.poll() is None and time.monotonic() < deadline:
        executor.spin_once(0.05)
    status, log = recorders.finish(proc)
    assert status == 1, log
    assert "no publisher of ['/nobody_publishes'] appeared within " \
           'discovery_timeout_s=2 s' in log, log
    assert re.search(r"waiting for publishers of \[.*'/nobody_publishes'\]", log), log
    assert 'subscribed /known' in log
    # Nothing was recorded: the folder it made would only block a rerun.
    assert f'no message recorded: removed the empty bag {bag}' in log, log
    assert not bag.exists()


def test_late_best_effort_publisher_makes_the_recorder_subscribe_again(
        tmp_path, recorders, ros):
    node, executor = ros
    reliable = node.create_publisher(JointState, '/j', 10)
    bag = tmp_path / 'late'
    proc = recorders.start('late', 'topics:=[/j]', f'output:={bag}')
    spin = lambda: executor.spin_once(0.05)  # noqa: E731
    _wait_for(lambda: reliable.get_subscription_count() >= 1, 20.0, 'the recorder', spin)
    # The match can be seen here before the recorder's log line reaches its output file.
    _wait_for(lambda: 'subscribed /j (sensor_msgs/msg/JointState, reliable'
              in recorders.output(proc), 10.0, 'the recorder to log its subscription', spin)
    best_effort = node.create_publisher(JointState, '/j', qos_profile_sensor_data)
    _wait_for(lambda: best_effort.get_subscription_count() >= 1
              and reliable.get_subscription_count() >= 1, 20.0,
              'the recorder to subscribe again, best effort', spin)
    time.sleep(0.5)
    for i in range(N_MESSAGES):
        (reliable if i % 2 else best_effort).publish(_joints(i))
        executor.spin_once(0.02)
    time.sleep(0.5)
    status, log = recorders.finish(proc, interrupt=True)
    assert status == 0, log
    assert 'a publisher offers an incompatible reliability' in log, log
    assert 'subscribed /j again (best_effort, volatile)' in log, log
    with BagReader(bag) as reader:
        got = [m for _, _, m in reader.messages()]
    # The subscription is best effort now: under load one sample may be lost, never reordered
    # or altered.
    sent = [_plain(_joints(i)) for i in range(N_MESSAGES)]
    positions = [sent.index(_plain(m)) for m in got]
    assert len(got) >= N_MESSAGES - 1 and positions == sorted(set(positions)), positions


def test_max_duration_stops_and_closes(tmp_path, recorders):
    bag = tmp_path / 'short'
    started = time.monotonic()
    proc = recorders.start('short', 'topics:=[/x]', f'output:={bag}',
                           'discovery_timeout_s:=0.0', 'max_duration_s:=1.5')
    status, log = recorders.finish(proc)
    assert status == 0, log
    assert time.monotonic() - started >= 1.5
    assert 'max_duration_s=1.5 s reached' in log
    assert f'bag {bag} closed: 0 messages (no topic)' in log, log
    assert not bag.exists()


def test_sigterm_closes_the_bag(tmp_path, recorders):
    bag = tmp_path / 'terminated'
    proc = recorders.start('term', 'topics:=[/x]', f'output:={bag}', 'discovery_timeout_s:=0.0')
    _wait_for(lambda: 'recording' in recorders.output(proc) or proc.poll() is not None, 15.0,
              'the recorder to start')
    proc.send_signal(signal.SIGTERM)
    status, log = recorders.finish(proc)
    assert status == 0, log
    assert f'bag {bag} closed: 0 messages' in log, log
    assert not bag.exists()


def test_start_up_errors_exit_with_status_1(tmp_path, recorders):
    (tmp_path / 'taken').mkdir()
    cases = {
        'exists': (['topics:=[/a]', f'output:={tmp_path / "taken"}'],
                   r'exists already; bags are never overwritten'),
        'no_topics': ([f'output:={tmp_path / "n"}'], "parameter 'topics' is required"),
        'storage': (['topics:=[/a]', f'output:={tmp_path / "s"}', 'storage:=rosbag1'],
                    "storage 'rosbag1' is not one of ['mcap', 'sqlite3']"),
    }
    procs = {name: recorders.start(name, *params) for name, (params, _) in cases.items()}
    for name, (_, message) in cases.items():
        status, log = recorders.finish(procs[name])
        assert status == 1, log
        assert message in log, log
        assert 'Traceback' not in log, log
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ['ros_log', 'taken']


# ------------------------------------------------------------------------------ in process


def _params(**values):
    return [Parameter(name, value=value) for name, value in values.items()]


def test_node_parameters_and_topic_resolution(tmp_path, context):
    node = Recorder(context=context, namespace='/stereo',
                    parameter_overrides=_params(topics=['left/image_raw', '/abs', '/abs'],
                                                output=str(tmp_path / 'b'), storage='sqlite3'))
    try:
        assert node.topics == ['/stereo/left/image_raw', '/abs']
        assert node.output == tmp_path / 'b' and (tmp_path / 'b').is_dir()
        assert node.discovery_timeout_s == 10.0 and node.max_duration_s == 0.0
        descriptor = node.describe_parameter('discovery_timeout_s')
        assert descriptor.read_only and descriptor.floating_point_range[0].to_value == 3600.0
    finally:
        node.destroy_node()
    assert not (tmp_path / 'b').exists()       # closed without a message: removed
    node.close()  # idempotent


def test_close_names_the_messages_published_before_the_subscription(tmp_path, context):
    # The "whole topic with 0 messages" risk: a volatile topic subscribed after its publisher
    # started. The publication sequence numbers tell the recorder what it never saw.
    publisher_node = rclpy.create_node('late_publisher', context=context)
    late = publisher_node.create_publisher(JointState, '/late', 10)
    for i in range(4):                  # nobody subscribes yet: these are gone
        late.publish(_joints(i))
    node = Recorder(context=context, parameter_overrides=_params(
        topics=['/late'], output=str(tmp_path / 'late')))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(publisher_node)
    try:
        _wait_subscribed(executor, late)
        for i in range(4, 10):
            late.publish(_joints(i))
        _wait_for(lambda: node.counts.get('/late') == 6, 15.0, 'six messages recorded',
                  lambda: executor.spin_once(0.05))
        assert node.close() == {
            '/late': '4 published before the subscription was matched (sequence 1-4)'}
    finally:
        executor.shutdown()
        node.destroy_node()
        publisher_node.destroy_node()


@pytest.mark.parametrize('how', ['ENOSPC', 'low space'])
def test_disk_full_stops_recording_and_leaves_a_readable_bag(tmp_path, context, capfd,
                                                             monkeypatch, how):
    # ENOSPC: the storage's write fails as on a full disk. Low space: the filesystem has
    # less left than closing the bag needs, so the writer refuses before rosbags can leave
    # a half-written chunk (what a real full disk did: no metadata.yaml, unreadable).
    publisher_node = rclpy.create_node('full_publisher', context=context)
    pub = publisher_node.create_publisher(JointState, '/full', 10)
    output = tmp_path / 'full'
    node = Recorder(context=context, parameter_overrides=_params(
        topics=['/full'], output=str(output)))
    writes = []
    if how == 'ENOSPC':
        storage_write = node._bag._writer.write

        def write(*args):
            if len(writes) == 4:
                raise OSError(errno.ENOSPC, 'No space left on device')
            writes.append(args)
            storage_write(*args)
        monkeypatch.setattr(node._bag._writer, 'write', write)
    else:
        free = bag_io.free_bytes

        def nearly_full(path):
            writes.append(path)
            return free(path) if len(writes) <= 4 else 1_000_000
        monkeypatch.setattr(bag_io, 'free_bytes', nearly_full)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(publisher_node)
    try:
        _wait_subscribed(executor, pub)
        for i in range(8):
            pub.publish(_joints(i))
            executor.spin_once(0.05)
        _wait_for(lambda: node._closed, 15.0, 'the recorder to close the bag',
                  lambda: executor.spin_once(0.05))
        health = node._report()
        assert health.level == ERROR and 'disk full' in health.message
        assert health.counters['disk_full'] == 1 and health.counters['dropped'] >= 1
        assert health.counters['messages./full'] == 4 and node.exit_status == 1
        # The rest of the graph is not disturbed: the recorder is still there.
        assert not node.finished.done() and pub.get_subscription_count() == 0
    finally:
        executor.shutdown()
        node.destroy_node()
        publisher_node.destroy_node()
    errors = [line for line in capfd.readouterr().err.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1, errors
    assert f'bag {output}' in errors[0] and 'disk full' in errors[0], errors
    # Everything written before is there, readable by rosbags.
    with Reader(output) as reader:
        got = [deserialize_message(data, JointState) for _, _, data in reader.messages()]
    assert [_plain(msg) for msg in got] == [_plain(_joints(i)) for i in range(4)]


@pytest.mark.parametrize(('values', 'message'), [
    ({'topics': ['/a'], 'discovery_timeout_s': -1.0}, r'invalid parameter'),
    ({'topics': ['/a'], 'max_duration_s': 'soon'}, r'invalid parameter'),
    ({'topics': ['bad name!']}, r"topic 'bad name!' is not a valid topic name"),
    ({'topics': ['']}, r'not a valid topic name'),
])
def test_node_rejects_bad_parameters(tmp_path, context, values, message):
    with pytest.raises(StereoMocapError, match=message):
        Recorder(context=context, parameter_overrides=_params(output=str(tmp_path / 'b'),
                                                              **values))
    assert not (tmp_path / 'b').exists()


def test_subscription_qos_matches_publishers():
    reliable = QoSProfile(depth=10)
    best_effort = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=1, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    for offered, want in [
        ([], (QoSReliabilityPolicy.RELIABLE, QoSDurabilityPolicy.VOLATILE)),
        ([reliable], (QoSReliabilityPolicy.RELIABLE, QoSDurabilityPolicy.VOLATILE)),
        ([best_effort], (QoSReliabilityPolicy.BEST_EFFORT, QoSDurabilityPolicy.VOLATILE)),
        ([reliable, best_effort], (QoSReliabilityPolicy.BEST_EFFORT,
                                   QoSDurabilityPolicy.VOLATILE)),
        ([latched], (QoSReliabilityPolicy.RELIABLE, QoSDurabilityPolicy.TRANSIENT_LOCAL)),
        ([latched, reliable], (QoSReliabilityPolicy.RELIABLE, QoSDurabilityPolicy.VOLATILE)),
    ]:
        qos = subscription_qos(offered)
        assert (qos.reliability, qos.durability) == want, offered
        assert (qos.history, qos.depth) == (QoSHistoryPolicy.KEEP_LAST, QUEUE_DEPTH)


def test_recordable_qos_fills_in_the_unannounced_history():
    discovered = QoSProfile(history=QoSHistoryPolicy.UNKNOWN, depth=0,
                            reliability=QoSReliabilityPolicy.BEST_EFFORT)
    fixed = recordable_qos(discovered)
    assert (fixed.history, fixed.depth, fixed.reliability) == (
        QoSHistoryPolicy.KEEP_LAST, 10, QoSReliabilityPolicy.BEST_EFFORT)
    assert discovered.history == QoSHistoryPolicy.UNKNOWN
    kept = recordable_qos(QoSProfile(depth=3))
    assert (kept.history, kept.depth) == (QoSHistoryPolicy.KEEP_LAST, 3)


def test_default_output_is_a_dated_runs_folder():
    assert default_output(datetime(2026, 12, 13, 9, 5, 7)) == Path('runs/20261213-090507-bag')


def test_recorded_stereo_stream_replays_as_pairs(tmp_path, recorders, ros):
    node, executor = ros
    names = ['/stereo/left/image_raw', '/stereo/right/image_raw', '/stereo/left/camera_info',
             '/stereo/right/camera_info']
    pubs = [node.create_publisher(Image, names[0], 10), node.create_publisher(Image, names[1], 10),
            node.create_publisher(CameraInfo, names[2], 10),
            node.create_publisher(CameraInfo, names[3], 10)]
    bag = tmp_path / 'stereo'
    proc = recorders.start('stereo', f'topics:=[{",".join(names)}]', f'output:={bag}')
    _wait_for(lambda: all(p.get_subscription_count() >= 1 for p in pubs), 20.0,
              'the recorder to subscribe the stereo topics', lambda: executor.spin_once(0.05))
    time.sleep(0.5)
    for i in range(N_MESSAGES):
        left = _image(i)
        right = Image(header=Header(stamp=left.header.stamp, frame_id='right_optical'),
                      height=48, width=64, encoding='mono8', step=64, data=_image(i + 100).data)
        info = CameraInfo(header=left.header, height=48, width=64)
        pubs[0].publish(left)
        pubs[2].publish(info)
        pubs[1].publish(right)
        pubs[3].publish(info)
        time.sleep(0.02)
    time.sleep(0.5)
    status, log = recorders.finish(proc, interrupt=True)
    assert status == 0, log
    replay = StereoBagReplay(bag, *names)
    pairs = list(replay)
    assert [p.stamp_ns for p in pairs] == [T0 + i * 33_333_333 for i in range(N_MESSAGES)]
    assert [p.right.header.frame_id for p in pairs] == ['right_optical'] * N_MESSAGES
    assert [bytes(p.left.data) for p in pairs] == [bytes(_image(i).data)
                                                    for i in range(N_MESSAGES)]
    assert [bytes(p.right.data) for p in pairs] == [bytes(_image(i + 100).data)
                                                     for i in range(N_MESSAGES)]
    assert [p.left_info.header.stamp for p in pairs] == [p.left.header.stamp for p in pairs]
    assert replay.unmatched == {names[0]: 0, names[1]: 0}
