"""Parity: one realistic bag through StereoPipeline and the node graph, on one host or two.

A realistic session (``SceneConfig.realistic`` on the CMU walk, 1.5 s of motion after the 1 s
A-pose hold and the 0.5 s blend: 90 stereo pairs at 30 fps, the rig fitted to the clip) is
written to a bag with ``BagWriter``. Neither side is given the world pose: both derive it from
the person's A-pose (``core.skeleton.world``), so the points agreeing in the world frame also
checks that the graph and the pipeline derive the same world. The bag is replayed through the
real graph (``stereo_source source:=bag``, both ``lk_tracker`` processes, the ``triangulator``
hosting the skeleton tracker, the ``skeleton_solver`` on the published person) over DDS, and
the same images, camera_info and stamps go through ``StereoPipeline`` in this process. The
pipeline rounds each stage's output as its message does (float32 pixels and metres), and the
graph closes its hint loop as the pipeline does (each image tracked with the hints computed
from the pair before it: the trackers' hint gate waits for them), so the joint states must
agree: per joint and frame the ``/skeleton/points`` state, the position within 1 mm and the
joint's angles of ``/skeleton/joint_states`` within ``ANGLE_TOLERANCE_RAD``, in at least 99 %
of the joint-frames (a frame the graph did not deliver counts as 16 disagreeing joint-frames).

The pairs are stamped 30 fps apart and replayed at ``BAG_RATE`` (0.3) of that speed, so that
this shared 2-core machine stays unsaturated: the triangulator (the skeleton tracker) took
20-48 ms of CPU a frame here, under the other sessions' load, and the five processes together
50-80 ms, more than a 30 fps frame interval on two cores. ``hint_wait_s`` is raised (10 s)
for the same reason: a wait that ends before the triangulator answers is a timing effect, not
what this test is about (so is the triangulator's ``camera_timeout_s``, raised as much: a
tracker stalled for half a second by the machine's load is not a camera gone), and the
trackers log every image that went on without its hint (the failure message quotes them).
``STEREO_MOCAP_PARITY_RATE`` and ``STEREO_MOCAP_PARITY_HINT_WAIT`` override the two, e.g.
1.0 and 0.05 for the graph's defaults at full speed (measured here, the graph saturated:
86-95 % before the skeleton tracker's hints carried velocities, 100 % in two runs since).

Two hosts. The same bag goes through the graph split across two hosts on this machine (two
network namespaces joined by a veth pair, ``two_hosts.py``): the source and both trackers on
``cameras``, the triangulator, the solver and a recorder on ``compute``, with DDS discovering
across them as it would between machines (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``, the
discovery multicast over the pair). Fast DDS's shared-memory transport is switched off
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``): both namespaces share ``/dev/shm``, and shared memory
would carry the data past the veth unseen. The recorder records the skeleton's outputs, and
the images too, as a camera host's recorder would: they cross the pair, so its counters must
show at least their bytes. Its joint states must be the one-host run's, by the criterion
above. Skipped, with the reason, where unprivileged user and network namespaces are refused.

Own ``ROS_DOMAIN_ID``, DDS on localhost (on one host), ROS logs in ``tmp_path``, bounded
waits; every process is stopped (SIGINT, then kill).
"""

import dataclasses
import os
import re
import signal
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
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2
from std_msgs.msg import String
from two_hosts import NamespacesUnavailableError, TwoHosts

from stereo_mocap.core.body.joint_angles import DOF_NAMES
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS
from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.pipeline import StereoPipeline
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.sync import ns_to_seconds
from stereo_mocap.ros import conversions
from stereo_mocap.ros.bag_io import BagReader, BagWriter
from stereo_mocap.ros.graph import (
    GRAPH_SETTLE_S,
    REPO_ROOT,
    GraphProcesses,
    local_ros_environment,
    pick_domain_id,
    stereo_graph,
    use_graph_dds_profile,
)

CLIP = REPO_ROOT.parent / 'shared' / 'data' / 'real' / 'cmu_mocap_bvh' / '02_01_walk.bvh'
# 1 s hold + 0.5 s blend + 1.5 s of walk = 90 frames; the person model's calibration ends at
# the last one. Its person and its points go out on two topics, which DDS does not order:
# before the solver waited for a pair's person while calibrating, the points came first in
# about one suite run in five, and that frame's angles differed.
MOTION_S = 1.5
EPOCH_NS = 1_700_000_000_000_000_000
BAG_RATE = float(os.environ.get('STEREO_MOCAP_PARITY_RATE', '0.3'))
HINT_WAIT_S = float(os.environ.get('STEREO_MOCAP_PARITY_HINT_WAIT', '10.0'))
STARTUP_TIMEOUT_S = 60.0
MIN_AGREEMENT = 0.99
POSITION_TOLERANCE_M = 1e-3
#: The pipeline rounds what crosses a node boundary as the messages do (float32 pixels and
#: metres; ``PipelineConfig.message_precision``), so the angles come out the same to the last
#: bit unless something differs (measured: 0.0 rad). Without that rounding they differed by up
#: to 9e-5 rad: float32 pixels move the fitted joints by micrometres. 1e-6 rad admits only
#: rounding; a blob assigned differently moves an angle by 1e-3 rad or more.
ANGLE_TOLERANCE_RAD = 1e-6
_FRAME_IDS = {'left': 'left_camera_optical_frame', 'right': 'right_camera_optical_frame'}
#: Joint of each DOF ('r_shoulder_x' -> r_shoulder).
_DOF_JOINT = np.array([JOINT_INDEX[name.rsplit('_', 1)[0]] for name in DOF_NAMES])


@dataclasses.dataclass
class _Session:
    bag: Path
    stamps: list[int]
    pipeline: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]   # points, states, angles
    world_from_left: tuple[np.ndarray, np.ndarray]   # as the pipeline derived it
    person_versions: int


@pytest.fixture(scope='module')
def session(tmp_path_factory) -> _Session:
    """The scene rendered once: its bag, and StereoPipeline's result on the same input."""
    scene = SyntheticStereoScene(SceneConfig.realistic(str(CLIP), duration_s=MOTION_S))
    fps = scene.config.fps
    infos = stereo_camera_infos(scene.rig)
    info_msgs = {side: conversions.camera_info_to_msg(info, EPOCH_NS, _FRAME_IDS[side])
                 for side, info in zip(('left', 'right'), infos, strict=True)}
    # The pipeline gets the rig the triangulator will get: from these camera_info messages.
    rig = conversions.stereo_rig_from_camera_infos(info_msgs['left'], info_msgs['right'])
    # No world pose, in both: each derives it from the person's A-pose, by the same code.
    pipeline = StereoPipeline(rig, None)
    bag = tmp_path_factory.mktemp('parity') / 'bag'
    stamps, results, versions = [], {}, set()
    with BagWriter(bag) as writer:
        for side in ('left', 'right'):
            writer.add_topic(f'/stereo/{side}/camera_info', CameraInfo)
            writer.add_topic(f'/stereo/{side}/image_raw', Image)
        for k in range(scene.num_frames):
            stamp = EPOCH_NS + round(k * 1e9 / fps)
            frame = scene.frame(k)
            for side, pixels in (('left', frame.left_image), ('right', frame.right_image)):
                info = conversions.camera_info_to_msg(infos[side == 'right'], stamp,
                                                      _FRAME_IDS[side])
                writer.write(f'/stereo/{side}/camera_info', info, stamp)
                writer.write(f'/stereo/{side}/image_raw', conversions.array_to_image(
                    pixels, 'mono8', stamp, _FRAME_IDS[side]), stamp)
            out = pipeline.process(ns_to_seconds(stamp), frame.left_image, frame.right_image)
            results[stamp] = (out.reconstruction.points_world, out.reconstruction.states,
                              np.asarray(out.pose.dof_positions, dtype=float))
            versions.add(pipeline.person.version)
            stamps.append(stamp)
    assert pipeline.reconstructor.derived_world.settled
    return _Session(bag, stamps, results, pipeline.reconstructor.world_from_left,
                    len(versions))


class _Watcher:
    """Joint states, points and persons by stamp, in a private rclpy context."""

    def __init__(self, domain_id: int):
        use_graph_dds_profile()
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('parity_watcher', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.joint_states: dict[int, np.ndarray] = {}
        self.points: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.persons: list = []
        deep = QoSProfile(depth=300)
        self.joint_sub = self.node.create_subscription(
            JointState, '/skeleton/joint_states', self._on_joints, deep)
        self.node.create_subscription(PointCloud2, '/skeleton/points', self._on_points, deep)
        self.node.create_subscription(String, '/skeleton/person', self._on_person, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_joints(self, msg: JointState) -> None:
        assert tuple(msg.name) == DOF_NAMES
        self.joint_states[conversions.stamp_to_ns(msg.header.stamp)] = np.array(msg.position)

    def _on_points(self, msg: PointCloud2) -> None:
        cloud = conversions.cloud_to_joints(msg)
        self.points[conversions.stamp_to_ns(msg.header.stamp)] = (cloud.points, cloud.states)

    def _on_person(self, msg: String) -> None:
        self.persons.append(conversions.person_from_msg(msg))

    def spin_until(self, graphs, done, timeout_s: float, what: str) -> bool:
        """Spin until ``done()`` (True) or ``timeout_s`` (False); fail if a node exits."""
        return wait_for_graph(done, timeout_s, graphs, what,
                              lambda: self.executor.spin_once(timeout_sec=0.05))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)



@dataclasses.dataclass
class _Outputs:
    """What one graph run delivered, by stamp, and its nodes' logs."""

    joint_states: dict[int, np.ndarray]                 # DOF angles (rad), DOF_NAMES order
    points: dict[int, tuple[np.ndarray, np.ndarray]]    # (16, 3) world points (m), states
    logs: dict[str, str]
    persons: int = 0                                    # /skeleton/person messages seen


def _graph_specs(session: _Session, record_topics: tuple[str, ...] = (),
                 record_output: Path | None = None):
    overrides = {
        'triangulator': {'camera_timeout_s': HINT_WAIT_S},
        'tracker_left': {'hint_wait_s': HINT_WAIT_S},
        'tracker_right': {'hint_wait_s': HINT_WAIT_S},
    }
    specs = stereo_graph({'source': 'bag', 'bag_path': str(session.bag),
                          'bag_rate': BAG_RATE, 'start_delay_s': GRAPH_SETTLE_S},
                         record_topics=record_topics,
                         record_output=None if record_output is None else str(record_output))
    return [dataclasses.replace(spec, parameters={**spec.parameters,
                                                  **overrides.get(spec.label, {})})
            for spec in specs]


def _replay_s(session: _Session) -> float:
    return len(session.stamps) / 30.0 / BAG_RATE


def _check_exit_codes(codes: dict, logs: dict[str, str]) -> None:
    assert all(code == 0 for code in codes.values()), (codes, {
        label: logs[label][-2000:] for label, code in codes.items() if code != 0})


@pytest.fixture(scope='module')
def one_host(session, tmp_path_factory) -> _Outputs:
    """The graph on this host, its outputs received by a watcher in this process."""
    log_dir = tmp_path_factory.mktemp('one_host') / 'logs'
    domain = pick_domain_id()
    env = local_ros_environment(log_dir, domain)
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    specs = _graph_specs(session)
    watcher = _Watcher(domain)
    graph = GraphProcesses([s for s in specs if s.label != 'source'], log_dir, env)
    source = GraphProcesses([s for s in specs if s.label == 'source'], log_dir, env)
    codes = {}
    try:
        with graph:
            # The source starts once this watcher's own subscription has matched the solver.
            if not watcher.spin_until([graph], lambda: watcher.joint_sub.get_publisher_count(),
                                      STARTUP_TIMEOUT_S, 'the solver to match the watcher'):
                pytest.fail(f'the watcher saw no solver within {STARTUP_TIMEOUT_S:g} s')
            with source:
                started = time.monotonic()
                if not watcher.spin_until([graph, source],
                                          lambda: 'replay finished' in source.log('source'),
                                          STARTUP_TIMEOUT_S + _replay_s(session),
                                          'the replay to end'):
                    pytest.fail('the replay did not finish:\n' + '\n'.join(
                        f'--- {spec.label}\n{graph.log(spec.label)[-2000:]}' for spec in specs
                        if spec.label != 'source'))
                # Both topics: the last frame's points may come after its joint state (two
                # writers), and stopping at the joint states alone lost them now and then.
                watcher.spin_until([graph], lambda: min(
                    len(watcher.joint_states), len(watcher.points)) >= len(session.stamps),
                    20.0, 'the last joint states and points')
                print(f'\none host: {len(watcher.joint_states)} joint states in '
                      f'{time.monotonic() - started:.1f} s')
                codes.update(source.stop())
            codes.update(graph.stop())
    finally:
        watcher.close()
    logs = {spec.label: (source if spec.label == 'source' else graph).log(spec.label)
            for spec in specs}
    _check_exit_codes(codes, logs)
    return _Outputs(watcher.joint_states, watcher.points, logs, len(watcher.persons))


def _agreement(reference: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
               outputs: _Outputs, stamps: list[int]) -> tuple[np.ndarray, str]:
    """Which joint-frames of ``outputs`` agree with ``reference``, and a line saying how well.

    Args:
        reference: per stamp, the (16, 3) points (m), their (16,) states and the DOF angles
            (rad) to agree with.
        outputs: the run compared.
        stamps: the frames compared; one missing from either side disagrees in every joint.

    Returns:
        ``(agree, summary)``: (frames, 16) booleans, and the figures as one line.
    """
    agree = np.zeros((len(stamps), NUM_JOINTS), dtype=bool)
    worst_position, worst_angle = 0.0, 0.0
    state_mismatches = identical = 0
    for f, stamp in enumerate(stamps):
        if (stamp not in reference or stamp not in outputs.joint_states
                or stamp not in outputs.points):
            continue
        points, states, angles = reference[stamp]
        graph_points, graph_states = outputs.points[stamp]
        same_state = graph_states == states
        state_mismatches += int(np.count_nonzero(~same_state))
        both_nan = np.all(np.isnan(points), axis=1) & np.all(np.isnan(graph_points), axis=1)
        distance = np.linalg.norm(graph_points - points, axis=1)
        close = both_nan | (distance <= POSITION_TOLERANCE_M)
        angle_error = np.abs(outputs.joint_states[stamp] - angles)
        joint_angle_error = np.zeros(NUM_JOINTS)
        np.maximum.at(joint_angle_error, _DOF_JOINT, angle_error)
        agree[f] = same_state & close & (joint_angle_error <= ANGLE_TOLERANCE_RAD)
        worst_position = max(worst_position, float(np.nanmax(np.where(both_nan, 0.0, distance))))
        worst_angle = max(worst_angle, float(angle_error.max()))
        identical += int(np.array_equal(outputs.joint_states[stamp], angles))
    summary = (f'{agree.sum()} of {agree.size} joint-frames agree ({agree.mean():.2%}); '
               f'{len(outputs.joint_states)} of {len(stamps)} frames delivered; '
               f'{state_mismatches} state mismatches; largest position difference '
               f'{worst_position * 1e3:.4f} mm, angle difference {worst_angle:.3g} rad '
               f'({identical} frames bit-identical)')
    return agree, summary


def _hint_waits(outputs: _Outputs) -> list[str]:
    return [line for label in ('tracker_left', 'tracker_right')
            for line in outputs.logs[label].splitlines() if 'waited for their hint' in line]


def _assert_agree(agree: np.ndarray, what: str, outputs: _Outputs) -> None:
    first_bad = np.flatnonzero(~agree.all(axis=1))
    # Both derived the world from the person (no world pose given to either): the points
    # agreeing in the world frame is the check that they derived the same one.
    assert 'world frame derived from the person\'s start pose' in outputs.logs['triangulator'], \
        outputs.logs['triangulator'][-3000:]
    assert agree.mean() >= MIN_AGREEMENT, (
        f'{what}: only {agree.mean():.2%} of the joint-frames agree (frames differing from '
        f'index {first_bad[:10].tolist()}); trackers: {_hint_waits(outputs)}\n'
        + outputs.logs['triangulator'][-3000:])


def test_graph_and_pipeline_give_the_same_joint_states(session, one_host):
    agree, summary = _agreement(session.pipeline, one_host, session.stamps)
    print(f'parity: {summary}; persons received {one_host.persons}, versions in-process '
          f'{session.person_versions}')
    print('\n'.join(_hint_waits(one_host)))
    _assert_agree(agree, 'one host against the pipeline', one_host)


#: The compute host's recorder: the skeleton's outputs, compared with the one host's, and the
#: images, which reach it only across the veth pair (the proof that the pair carried the data).
TWO_HOST_RECORD = ('/skeleton/joint_states', '/skeleton/points',
                   '/stereo/left/image_raw', '/stereo/right/image_raw')
CAMERA_HOST_NODES = ('source', 'tracker_left', 'tracker_right')
COUNTER = Path(__file__).with_name('joint_state_counter.py')
#: Between stopping the camera host, the compute host's nodes and its recorder, s (as the
#: demo stops its graph: what the earlier ones sent is processed meanwhile).
STOP_SETTLE_S = 0.3


@pytest.fixture
def two_hosts():
    """The ``cameras`` and ``compute`` hosts (``two_hosts.TwoHosts``); skipped where refused."""
    try:
        with TwoHosts() as hosts:
            yield hosts
    except NamespacesUnavailableError as why:
        pytest.skip(f'two hosts need network namespaces of their own: {why}')


def _two_host_environment(log_dir: Path, domain: int) -> dict:
    """The graph's environment with discovery across hosts and UDP only (no shared memory)."""
    env = local_ros_environment(log_dir, domain)
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    env.pop('ROS_STATIC_PEERS', None)
    return env


def _wait_until(done, timeout_s: float, graphs, what: str) -> None:
    """Poll ``done()`` until True; fail after ``timeout_s`` or when a node exits."""
    if not wait_for_graph(done, timeout_s, graphs, what, lambda: time.sleep(0.05)):
        pytest.fail(f'no {what} within {timeout_s:g} s:\n' + '\n'.join(
            f'--- {label}\n{graph.log(label)[-1500:]}' for graph in graphs
            for label in graph.processes))


def _recorded(bag: Path) -> tuple[_Outputs, dict[str, int], int]:
    """The recorded run: its outputs, the count per topic and the images' bytes."""
    joint_states, points, image_bytes = {}, {}, 0
    with BagReader(bag) as reader:
        counts = reader.message_counts()
        for _topic, _, data in reader.raw_messages([t for t in TWO_HOST_RECORD
                                                   if 'image' in t]):
            image_bytes += len(data)
        for topic, _, msg in reader.messages(['/skeleton/joint_states', '/skeleton/points']):
            stamp = conversions.stamp_to_ns(msg.header.stamp)
            if topic == '/skeleton/joint_states':
                joint_states[stamp] = np.array(msg.position)
            else:
                cloud = conversions.cloud_to_joints(msg)
                points[stamp] = (cloud.points, cloud.states)
    return _Outputs(joint_states, points, {}), counts, image_bytes


def test_two_hosts_give_the_one_host_joint_states(session, one_host, two_hosts, tmp_path):
    log_dir = tmp_path / 'logs'
    bag = tmp_path / 'bag'
    env = _two_host_environment(log_dir, pick_domain_id())
    specs = _graph_specs(session, TWO_HOST_RECORD, bag)
    cameras = GraphProcesses([s for s in specs if s.label in CAMERA_HOST_NODES], log_dir, env,
                             command_prefix=two_hosts.command_prefix('cameras'))
    compute = GraphProcesses([s for s in specs if s.label not in CAMERA_HOST_NODES], log_dir,
                             env, command_prefix=two_hosts.command_prefix('compute'))
    frames = len(session.stamps)
    counter_log = log_dir / 'counter.log'
    codes = {}
    with compute:
        with open(counter_log, 'wb') as out:
            counter = subprocess.Popen(
                two_hosts.command_prefix('compute') + [sys.executable, str(COUNTER)],
                env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

        def counted() -> int:
            found = re.findall(r'joint states: (\d+)', counter_log.read_text())
            return int(found[-1]) if found else 0

        try:
            # The counter subscribes before the source can start: the barrier waits for the
            # compute host, and the cameras host is started after it.
            _wait_until(lambda: 'publishers: 1' in counter_log.read_text(), STARTUP_TIMEOUT_S,
                        [compute], 'solver matched by the counter')
            with cameras:
                _wait_until(lambda: 'replay finished' in cameras.log('source'),
                            STARTUP_TIMEOUT_S + _replay_s(session), [cameras, compute],
                            'end of the replay')
                # Checked while they run, long after nsenter moved them (at their start, a
                # process can still be nsenter in this host's namespace).
                for graph, host in ((cameras, 'cameras'), (compute, 'compute')):
                    for label, process in graph.processes.items():
                        assert (str(Path(f'/proc/{process.pid}/ns/net').readlink())
                                == two_hosts.net_namespace(host)), f'{label} is not on {host}'
                _wait_until(lambda: counted() >= frames, 20.0, [cameras, compute],
                            f'{frames} joint states')
                codes.update(cameras.stop(first=('source',)))
            time.sleep(STOP_SETTLE_S)
            codes.update(compute.stop(last=('recorder',), settle_s=STOP_SETTLE_S))
        finally:
            if counter.poll() is None:
                counter.send_signal(signal.SIGINT)
            try:
                counter.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                counter.kill()
                counter.wait(timeout=15.0)
            codes['counter'] = counter.returncode
    received, sent = two_hosts.interface_bytes('compute')
    logs = {label: graph.log(label) for graph in (cameras, compute)
            for label in graph.processes}
    logs['counter'] = counter_log.read_text()
    _check_exit_codes(codes, logs)
    outputs, counts, image_bytes = _recorded(bag)
    outputs.logs = logs
    reference = {stamp: (*one_host.points[stamp], angles)
                 for stamp, angles in one_host.joint_states.items() if stamp in one_host.points}
    agree, summary = _agreement(reference, outputs, session.stamps)
    _, against_pipeline = _agreement(session.pipeline, outputs, session.stamps)
    print(f'\ntwo hosts against one host: {summary}\nagainst the pipeline: '
          f'{against_pipeline}\nrecorded {counts}; compute host veth: {received} bytes in, '
          f'{sent} out; the recorded images {image_bytes} bytes')
    print('\n'.join(_hint_waits(outputs)))
    assert counts == {topic: frames for topic in TWO_HOST_RECORD}, counts
    # Only what crossed the pair reached the compute host: at least the images' bytes (the
    # rest is the trackers' joints and DDS's own traffic). Over shared memory the pair would
    # have carried a few kilobytes of discovery only.
    assert received >= image_bytes, (received, image_bytes)
    _assert_agree(agree, 'two hosts against one host', outputs)
