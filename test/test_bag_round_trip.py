"""Bag round trip over real DDS: record the live graph's images, replay them, same angles.

The live graph (``ros.graph.stereo_graph``) runs a short synthetic scene while two recorders
store the source's image and camera_info topics, one as MCAP and one as sqlite3 (one live run
feeds both storages, which halves the test's time). Then each bag is replayed through
``stereo_source source:=bag`` into a fresh graph whose nodes run with ``use_sim_time:=true``
on the source's ``/clock``. The joint states must come back for the same stamps, with the
same angles: the images are the same bytes and the tracking, reconstruction and solver are
deterministic given the same images in the same order.

Each graph run has its own ``ROS_DOMAIN_ID``, DDS on localhost and ROS logs in ``tmp_path``;
every wait is bounded and ``GraphProcesses`` stops every process (SIGINT, then kill).

Also here: the bag mode's start-up errors (missing bag, wrong topic, no bag_path), in process
and through the executable's exit status, and the raw replay checked byte for byte in process.
"""

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from conftest import wait_for_graph
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.ros import conversions
from stereo_mocap.ros.bag_io import BagReader, BagWriter
from stereo_mocap.ros.bag_replay import StereoBagReplay
from stereo_mocap.ros.graph import (
    GRAPH_SETTLE_S,
    REPO_ROOT,
    SOURCE_TOPICS,
    SYNTHETIC_WORLD_FILE,
    GraphProcesses,
    NodeSpec,
    local_ros_environment,
    pick_domain_id,
    stereo_graph,
)

# 10 fps keeps the seven processes' graph unsaturated on 2 cores (the synthetic source renders
# each pair on the fly): at 15 fps the trackers' hints came late in some runs, and late hints
# make the angles depend on timing, which this test must not measure.
SCENE_S, SCENE_FPS = 3.0, 10.0
NUM_FRAMES = round(SCENE_S * SCENE_FPS)
STARTUP_TIMEOUT_S = 60.0
STORAGES = ('mcap', 'sqlite3')
#: Largest difference of a replayed joint angle from the live one (rad). The replay feeds the
#: trackers the same image bytes in the same order, and every stage after them is
#: deterministic (the same float64 numpy / OpenCV operations on the same input), so the angles
#: agree to the last bit (measured: 0.0 rad on both storages). 1e-9 rad admits nothing but
#: rounding; a single different blob assignment or LK result moves an angle by more than
#: 1e-4 rad. The one timing effect that could differ between the runs, a tracker ignoring a
#: hint that came too late, is logged by the trackers, and the failure message says if it was.
ANGLE_TOLERANCE_RAD = 1e-9


class _Collector:
    """A watcher node in a private context: joint states by stamp (and /clock, if asked)."""

    def __init__(self, domain_id: int):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('round_trip_watcher', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.joint_states: dict[int, np.ndarray] = {}
        self.subscription = self.node.create_subscription(
            JointState, '/skeleton/joint_states', self._on_joints, QoSProfile(depth=200))

    def _on_joints(self, msg: JointState) -> None:
        stamp = conversions.stamp_to_ns(msg.header.stamp)
        self.joint_states.setdefault(stamp, np.array(msg.position, dtype=float))

    def spin_until(self, graphs: list[GraphProcesses], done, timeout_s: float,
                   what: str) -> bool:
        """Spin until ``done()`` (True) or ``timeout_s`` (False); fail if a node exits."""
        return wait_for_graph(done, timeout_s, graphs, what,
                              lambda: self.executor.spin_once(timeout_sec=0.05))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _run(specs, log_dir: Path, finished: str, expected: int) -> tuple[dict, dict[str, str]]:
    """Run a graph until the source logs ``finished`` and the joint states stop coming.

    The source starts only once this process's own subscription has matched the solver: the
    source's start barrier sees the watcher in the graph, but whether the solver's publisher
    has matched it yet only the watcher can tell (under load it took seconds).

    Returns:
        The joint states by stamp, and every node's log by label.
    """
    domain = pick_domain_id()
    env = local_ros_environment(log_dir, domain)
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    collector = _Collector(domain)
    graph = GraphProcesses([s for s in specs if s.label != 'source'], log_dir, env)
    source = GraphProcesses([s for s in specs if s.label == 'source'], log_dir, env)
    codes = {}
    try:
        with graph:
            if not collector.spin_until(
                    [graph], lambda: collector.subscription.get_publisher_count() >= 1,
                    STARTUP_TIMEOUT_S, 'the solver to match the watcher'):
                pytest.fail(f'the watcher saw no solver within {STARTUP_TIMEOUT_S:g} s')
            with source:
                started = time.monotonic()
                if not collector.spin_until([graph, source],
                                            lambda: finished in source.log('source'),
                                            STARTUP_TIMEOUT_S, 'the source to finish'):
                    pytest.fail(f'the source did not finish within {STARTUP_TIMEOUT_S:g} s:\n'
                                + '\n'.join(f'--- {spec.label}\n{graph.log(spec.label)[-2000:]}'
                                            for spec in specs))
                # The last frames are still on their way through the chain.
                collector.spin_until([graph], lambda: len(collector.joint_states) >= expected,
                                     3.0, 'the last joint states')
                print(f'\n{log_dir.name}: {len(collector.joint_states)} joint states in '
                      f'{time.monotonic() - started:.1f} s')
                codes.update(source.stop())
            codes.update(graph.stop(first=tuple(s.label for s in specs
                                                if not s.label.startswith('recorder'))))
    finally:
        collector.close()
    logs = {spec.label: (source if spec.label == 'source' else graph).log(spec.label)
            for spec in specs}
    assert all(code == 0 for code in codes.values()), (codes, {
        label: logs[label][-2000:] for label, code in codes.items() if code != 0})
    return collector.joint_states, logs


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """The live graph on a short walk, recorded into an MCAP and a sqlite3 bag."""
    tmp = tmp_path_factory.mktemp('live')
    bags = {storage: tmp / f'bag_{storage}' for storage in STORAGES}
    specs = list(stereo_graph(
        {'duration_s': SCENE_S, 'fps': SCENE_FPS, 'motion': 'walk',
         # _run confirms its own subscription matched: the graph's own settle is enough
         'start_delay_s': GRAPH_SETTLE_S,
         # one more subscriber per topic: the second recorder
         'min_image_subscribers': 3, 'min_camera_info_subscribers': 4},
        record_topics=SOURCE_TOPICS, record_output=str(bags['mcap'])))
    specs.insert(0, NodeSpec('recorder_sqlite3', 'recorder', parameters={
        'topics': list(SOURCE_TOPICS), 'output': str(bags['sqlite3']), 'storage': 'sqlite3'}))
    joint_states, logs = _run(specs, tmp / 'logs', 'scene finished', NUM_FRAMES)
    return joint_states, bags, logs


def _replay_specs(bag: Path, record_output: Path) -> list[NodeSpec]:
    """The standard graph with the bag source; every other node on the source's /clock."""
    # The bag holds the synthetic scene: its rig's world pose, given as the live graph's was.
    specs = stereo_graph({'source': 'bag', 'bag_path': str(bag),
                          'start_delay_s': GRAPH_SETTLE_S},
                         record_topics=('/skeleton/joint_states',),
                         record_output=str(record_output), world_file=SYNTHETIC_WORLD_FILE)
    return [spec if spec.label == 'source' else dataclasses.replace(
        spec, parameters={**spec.parameters, 'use_sim_time': True}) for spec in specs]


@pytest.mark.parametrize('storage', STORAGES)
def test_replayed_bag_gives_the_live_joint_angles(live_run, storage, tmp_path):
    live, bags, live_logs = live_run
    with BagReader(bags[storage]) as bag:
        counts = bag.message_counts()
    assert all(counts[topic] >= 0.95 * NUM_FRAMES for topic in SOURCE_TOPICS), counts
    pairs = [pair.stamp_ns for pair in StereoBagReplay(bags[storage], *SOURCE_TOPICS)]
    assert len(live) >= 0.95 * NUM_FRAMES, f'live run: {len(live)} of {NUM_FRAMES}'

    replayed, logs = _run(_replay_specs(bags[storage], tmp_path / 'out'), tmp_path / 'logs',
                          'replay finished', len(pairs))
    print(logs['source'].splitlines()[-1])

    # The same stamps come back: the recorded ones, at least 95 % of what the live run gave.
    assert set(replayed) <= set(pairs)
    common = sorted(set(live) & set(replayed))
    assert len(common) >= 0.95 * len(live), (
        f'{len(common)} of {len(live)} live stamps replayed\n' + logs['triangulator'])
    differences = np.array([np.max(np.abs(live[s] - replayed[s])) for s in common])
    print(f'{storage}: {len(common)} stamps compared, largest angle difference '
          f'{differences.max():.3g} rad')
    late = [f'{run} {label}' for run, run_logs in (('live', live_logs), ('replay', logs))
            for label in ('tracker_left', 'tracker_right')
            if 'ignored (the triangulator is late)' in run_logs[label]]
    assert differences.max() <= ANGLE_TOLERANCE_RAD, (
        f'{np.count_nonzero(differences > ANGLE_TOLERANCE_RAD)} of {len(common)} frames '
        f'differ, by up to {differences.max():.3g} rad; late hints in: {late or "none"}')

    # The nodes ran on the replayed time: the recorder (use_sim_time) stamped what it
    # received with /clock time, i.e. near the recorded capture stamps, not now.
    with BagReader(tmp_path / 'out') as bag:
        received = [(stamp, conversions.stamp_to_ns(msg.header.stamp))
                    for _, stamp, msg in bag.messages('/skeleton/joint_states')]
    assert received, logs['recorder']
    lags_s = np.array([receive - capture for receive, capture in received]) * 1e-9
    assert np.all((lags_s >= -0.1) & (lags_s < 2.0)), lags_s


# ------------------------------------------------------------------------- start-up errors


def _tiny_bag(path: Path, pairs: int = 3, storage: str = 'mcap') -> Path:
    """A bag of small stereo pairs on the default topics (20 fps)."""
    types = (Image, Image, CameraInfo, CameraInfo)
    with BagWriter(path, storage=storage) as bag:
        for topic, cls in zip(SOURCE_TOPICS, types, strict=True):
            bag.add_topic(topic, cls)
        for i in range(pairs):
            stamp = 1_700_000_000_000_000_000 + i * 50_000_000
            for k, side in enumerate(('left', 'right')):
                pixels = np.full((6, 8), 10 * i + k, np.uint8)
                bag.write(SOURCE_TOPICS[k], conversions.array_to_image(
                    pixels, 'mono8', stamp, f'{side}_optical'), stamp + k)
                header = Header(stamp=conversions.ns_to_stamp(stamp), frame_id=f'{side}_optical')
                bag.write(SOURCE_TOPICS[2 + k], CameraInfo(header=header, width=8, height=6),
                          stamp + 2 + k)
    return path


def _source(context, **parameters):
    from stereo_mocap.nodes.stereo_source import StereoSource

    return StereoSource(context=context, parameter_overrides=[
        Parameter('source', value='bag'), *(Parameter(k, value=v) for k, v in parameters.items())])


def test_bag_mode_start_up_errors_name_the_problem_and_the_fix(context, tmp_path):
    with pytest.raises(StereoMocapError, match='set bag_path:='):
        _source(context)
    missing = tmp_path / 'nothing_here'
    with pytest.raises(StereoMocapError, match=f'bag {missing} does not exist; check the path'):
        _source(context, bag_path=str(missing))
    bag = _tiny_bag(tmp_path / 'bag')
    with pytest.raises(StereoMocapError) as error:
        _source(context, bag_path=str(bag), bag_left_image_topic='/cam0/image_raw')
    message = str(error.value)
    assert "no topic ['/cam0/image_raw']" in message
    assert '/stereo/left/image_raw (sensor_msgs/msg/Image, 3 msgs)' in message
    assert 'bag_left_image_topic' in message
    with pytest.raises(StereoMocapError, match='holds sensor_msgs/msg/CameraInfo'):
        _source(context, bag_path=str(bag), bag_left_image_topic='/stereo/left/camera_info',
                bag_left_info_topic='/stereo/left/image_raw')


def test_bag_without_camera_info_is_refused_at_start_up(context, tmp_path):
    images = tmp_path / 'images_only'
    with BagWriter(images) as bag:
        for topic in SOURCE_TOPICS[:2]:
            bag.add_topic(topic, Image)
        for topic in SOURCE_TOPICS[2:]:
            bag.add_topic(topic, CameraInfo)
        for k, topic in enumerate(SOURCE_TOPICS[:2]):
            bag.write(topic, conversions.array_to_image(np.zeros((6, 8), np.uint8), 'mono8',
                                                        10**18, 'cam'), 10**18 + k)
    with pytest.raises(StereoMocapError, match='has no camera_info on'):
        _source(context, bag_path=str(images))


def test_bag_mode_error_is_a_fatal_line_and_exit_status_1(tmp_path):
    env = local_ros_environment(tmp_path, pick_domain_id())
    result = subprocess.run(
        [sys.executable, '-m', 'stereo_mocap.nodes.stereo_source', '--ros-args', '-p',
         'source:=bag', '-p', f'bag_path:={tmp_path / "missing"}'],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert '[FATAL]' in output and 'does not exist; check the path' in output, output


# ------------------------------------------------------------------ raw replay, in process


def test_replay_publishes_the_recorded_bytes_and_a_clock_that_never_goes_back(context,
                                                                             tmp_path):
    bag = _tiny_bag(tmp_path / 'bag', pairs=5, storage='sqlite3')
    with BagReader(bag) as reader:
        recorded = {topic: [data for _, _, data in reader.raw_messages(topic)]
                    for topic in SOURCE_TOPICS}
    source = _source(context, bag_path=str(bag), bag_rate=4.0, min_image_subscribers=1,
                     min_camera_info_subscribers=1, start_delay_s=0.0)
    watcher = Node('raw_watcher', context=context)
    received: dict[str, list[bytes]] = {topic: [] for topic in SOURCE_TOPICS}
    for topic, cls in zip(SOURCE_TOPICS, (Image, Image, CameraInfo, CameraInfo), strict=True):
        watcher.create_subscription(cls, topic, received[topic].append, QoSProfile(depth=50),
                                    raw=True)
    clock: list[int] = []
    # /clock is offered best effort (as ros2 bag play does); one process, so nothing is lost.
    watcher.create_subscription(Clock, '/clock', lambda msg: clock.append(
        conversions.stamp_to_ns(msg.clock)), QoSProfile(
            depth=100, reliability=QoSReliabilityPolicy.BEST_EFFORT))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    executor.add_node(watcher)
    try:
        deadline = time.monotonic() + 20.0
        while len(received[SOURCE_TOPICS[1]]) < 5 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 0.3            # the last camera_info / clock
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        source.destroy_node()
        watcher.destroy_node()
    assert received == recorded
    assert clock == sorted(clock) and len(set(clock)) == len(clock)
    stamps = [1_700_000_000_000_000_000 + i * 50_000_000 for i in range(5)]
    assert clock[0] == stamps[0] and clock[-1] == stamps[-1]
    assert set(stamps) <= set(clock)
    # 100 Hz of replay clock between the pairs: 50 ms of bag time took 12.5 ms at rate 4.
    assert len(clock) > len(stamps)
    assert source.frames_published == 5


def test_yaml_lists_every_source_parameter_and_the_graph_links(context):
    import yaml

    from stereo_mocap.nodes.stereo_source import StereoSource
    from stereo_mocap.ros.graph import DEFAULT_PARAMS_FILE, wait_for_topics

    config = yaml.safe_load(DEFAULT_PARAMS_FILE.read_text())['/**/stereo_source'][
        'ros__parameters']
    node = StereoSource(context=context)
    try:
        declared = {name for name in node._parameters
                    if name not in ('use_sim_time', 'start_type_description_service')
                    and not name.startswith('qos_overrides.')}
        assert set(config) - {'qos_overrides'} == declared
        # Same types as declared (ROS refuses 1 for a double); the values may differ from
        # the node's defaults (the graph's camera_info subscriber count, say).
        for name in declared - {'wait_for_topics'}:
            assert type(config[name]) is type(node.get_parameter(name).value), name
    finally:
        node.destroy_node()
    assert config['wait_for_topics'] == wait_for_topics()
    assert os.path.isfile(DEFAULT_PARAMS_FILE)


# ------------------------------------------------------------------------ graph start barrier


def test_graph_barrier_lists_every_link_and_the_recorders_subscriptions():
    from stereo_mocap.nodes.stereo_source import parse_wait_for_topics
    from stereo_mocap.ros.graph import GRAPH_LINKS, wait_for_topics

    source = stereo_graph()[-1].parameters
    assert source['start_delay_s'] == GRAPH_SETTLE_S
    assert parse_wait_for_topics(source['wait_for_topics']) == list(GRAPH_LINKS)
    recorded = dict((t, (p, s)) for t, p, s in parse_wait_for_topics(wait_for_topics(
        ('/stereo/left/image_raw', '/skeleton/joint_states', '/skeleton/points',
         '/ground_truth/points'))))
    assert recorded['/skeleton/joint_states'] == (1, 1)      # + the recorder
    assert recorded['/skeleton/points'] == (1, 2)            # the solver + the recorder
    assert recorded['/ground_truth/points'] == (1, 1)
    assert '/stereo/left/image_raw' not in recorded           # min_image_subscribers counts it
    for bad in ('/a 1', '/a 1 x', '/a -1 0', '/a 1 1 1'):
        with pytest.raises(StereoMocapError, match='is not "<topic> <min publishers>'):
            parse_wait_for_topics([bad])


def test_source_waits_for_the_listed_links_and_says_which(context):
    from stereo_mocap.nodes.stereo_source import StereoSource

    source = StereoSource(context=context, parameter_overrides=[
        Parameter('min_image_subscribers', value=0),
        Parameter('min_camera_info_subscribers', value=0),
        Parameter('wait_for_topics', value=['/skeleton/points 1 1']),
        Parameter('start_delay_s', value=0.0), Parameter('duration_s', value=0.2)])
    other = Node('link_owner', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    executor.add_node(other)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)

    try:
        spin(0.5)
        assert source.frames_published == 0
        assert source._unmatched_topics() == [
            '/skeleton/points (0 of 1 publishers, 0 of 1 subscribers)']
        other.create_publisher(JointState, '/skeleton/points', 10)
        spin(0.5)
        assert source.frames_published == 0                 # a subscriber is missing still
        other.create_subscription(JointState, '/skeleton/points', lambda _: None, 10)
        deadline = time.monotonic() + 10.0
        while source.frames_published == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        assert source.frames_published > 0
    finally:
        executor.shutdown()
        source.destroy_node()
        other.destroy_node()


def test_a_looping_replay_restamps_later_passes_on_the_replay_clock(context, tmp_path):
    bag = _tiny_bag(tmp_path / 'bag', pairs=2)
    source = _source(context, bag_path=str(bag), bag_rate=5.0, loop=True, clock_hz=0.0,
                     min_camera_info_subscribers=1, start_delay_s=0.0)
    watcher = Node('loop_watcher', context=context)
    images: list[Image] = []
    infos: list[CameraInfo] = []
    watcher.create_subscription(Image, SOURCE_TOPICS[0], images.append, QoSProfile(depth=50))
    watcher.create_subscription(CameraInfo, SOURCE_TOPICS[2], infos.append,
                                QoSProfile(depth=50))
    for topic, cls in ((SOURCE_TOPICS[1], Image), (SOURCE_TOPICS[3], CameraInfo)):
        watcher.create_subscription(cls, topic, lambda _: None, QoSProfile(depth=50))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    executor.add_node(watcher)
    try:
        deadline = time.monotonic() + 20.0
        while (len(images) < 6 or len(infos) < 6) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
    finally:
        executor.shutdown()
        source.destroy_node()
        watcher.destroy_node()
    t0, frame = 1_700_000_000_000_000_000, 50_000_000
    period = 2 * frame                 # first to last stamp plus one frame
    expected = [t0, t0 + frame, t0 + period, t0 + period + frame, t0 + 2 * period,
                t0 + 2 * period + frame]
    assert [conversions.stamp_to_ns(m.header.stamp) for m in images[:6]] == expected
    assert [conversions.stamp_to_ns(m.header.stamp) for m in infos[:6]] == expected
    assert [bytes(m.data)[0] for m in images[:6]] == [0, 10] * 3   # the recorded pixels
    assert {m.header.frame_id for m in images} == {'left_optical'}
