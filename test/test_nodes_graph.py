"""The node executables over real DDS: the whole graph, a bad image, a missing camera_info.

Each test starts the nodes as separate processes (``python -m stereo_mocap.nodes.<name>``)
in its own random ``ROS_DOMAIN_ID``, discovery limited to this host, logs in ``tmp_path``. The
test process watches the graph with its own rclpy context. Every wait is bounded, and every
process is stopped in a ``finally`` (SIGINT, then kill) and checked to have exited cleanly.
"""

import math
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2

from stereo_mocap.core.body.joint_angles import DOF_NAMES
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.tracking.observation import ViewObservation
from stereo_mocap.ros import conversions
from stereo_mocap.ros.graph import pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO_ROOT / 'config' / 'stereo_mocap.yaml'
STARTUP_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
SCENE_S, SCENE_FPS = 3.0, 20.0


class Graph:
    """Node processes of one test, and a watcher node in a private rclpy context."""

    def __init__(self, tmp_path: Path):
        self.tmp_path = tmp_path
        self.domain_id = pick_domain_id()
        self.env = dict(os.environ)
        self.env.update({
            'ROS_DOMAIN_ID': str(self.domain_id),
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
            'ROS_LOG_DIR': str(tmp_path / 'ros_log'),
            'PYTHONUNBUFFERED': '1',
            'RCUTILS_LOGGING_BUFFERED_STREAM': '0',
        })
        self.processes: dict[str, tuple[subprocess.Popen, Path]] = {}
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = Node('graph_test_watcher', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def start(self, label: str, module: str, *ros_args: str) -> None:
        """Start ``python -m stereo_mocap.nodes.<module> --ros-args ...``, output to a log."""
        log_path = self.tmp_path / f'{label}.log'
        with open(log_path, 'wb') as log:
            process = subprocess.Popen(
                [sys.executable, '-m', f'stereo_mocap.nodes.{module}', '--ros-args',
                 *ros_args],
                cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        self.processes[label] = (process, log_path)

    def log(self, label: str) -> str:
        """What a process has printed so far."""
        return self.processes[label][1].read_text(errors='replace')

    def spin_until(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Spin the watcher until ``done()``; fail naming ``what`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not done():
            for label, (process, _) in self.processes.items():
                if process.poll() is not None:
                    pytest.fail(f'{label} exited with {process.returncode} while waiting for '
                                f'{what}:\n{self.log(label)}')
            if time.monotonic() > deadline:
                logs = '\n'.join(f'--- {label}\n{self.log(label)[-3000:]}'
                                 for label in self.processes)
                pytest.fail(f'timed out after {timeout_s:g} s waiting for {what}\n{logs}')
            self.executor.spin_once(timeout_sec=0.05)

    def stop(self) -> dict[str, int | None]:
        """SIGINT every process; a second SIGINT, then kill, for those still running.

        Rarely (about one process in a hundred here) a node's first SIGINT is not acted on
        while it spins (rclpy's handler); ``ros2 launch`` escalates the same way. A process
        that needed the second SIGINT is reported as a warning, one that needed kill as hung.

        Returns:
            Exit code per process; None for one that hung and had to be killed.
        """
        codes: dict[str, int | None] = {}
        for attempt in range(2):
            running = {label: process for label, (process, _) in self.processes.items()
                       if label not in codes}
            for process in running.values():
                if process.poll() is None:
                    process.send_signal(signal.SIGINT)
            deadline = time.monotonic() + STOP_TIMEOUT_S / (1 + attempt)
            for label, process in running.items():
                try:
                    codes[label] = process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    continue
                if attempt:
                    warnings.warn(f'{label} stopped only on a second SIGINT', stacklevel=2)
        for label, (process, _) in self.processes.items():
            if label not in codes:
                process.kill()
                process.wait(timeout=STOP_TIMEOUT_S)
                codes[label] = None
        return codes

    def close(self) -> dict[str, int | None]:
        """Stop the processes and the watcher; returns the exit codes (see ``stop``)."""
        try:
            return self.stop()
        finally:
            self.executor.shutdown()
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)


@pytest.fixture
def graph(tmp_path):
    """A Graph whose processes must all have stopped cleanly on SIGINT at teardown."""
    graph = Graph(tmp_path)
    try:
        yield graph
    finally:
        codes = graph.close()
    hung = [label for label, code in codes.items() if code is None]
    assert not hung, f'processes did not stop on SIGINT: {hung}'
    failed = {label: code for label, code in codes.items() if code != 0}
    assert not failed, f'processes exited with errors: {failed}\n' + '\n'.join(
        graph.log(label)[-2000:] for label in failed)


def test_graph_publishes_joint_states_for_the_scene(graph):
    params = ('--params-file', str(PARAMS_FILE))
    graph.start('tracker_left', 'lk_tracker', *params, '-r', '__ns:=/stereo/left')
    graph.start('tracker_right', 'lk_tracker', *params, '-r', '__ns:=/stereo/right')
    graph.start('triangulator', 'triangulator', *params)
    graph.start('solver', 'skeleton_solver', *params)
    received: dict[int, JointState] = {}
    graph.node.create_subscription(
        JointState, '/skeleton/joint_states',
        lambda msg: received.setdefault(conversions.stamp_to_ns(msg.header.stamp), msg),
        QoSProfile(depth=200))
    node = graph.node
    # The source starts only when its own subscribers match; the rest of the chain must be up
    # before it, or the first frames would have nowhere to go.
    graph.spin_until(lambda: (
        node.count_subscribers('/stereo/left/joints_2d') >= 1
        and node.count_subscribers('/stereo/right/joints_2d') >= 1
        and node.count_subscribers('/skeleton/points') >= 1
        and node.count_publishers('/stereo/left/joints_2d') >= 1
        and node.count_publishers('/stereo/right/joints_2d') >= 1
        and node.count_publishers('/stereo/left/joints_2d_hint') >= 1
        and node.count_publishers('/skeleton/joint_states') >= 1),
        STARTUP_TIMEOUT_S, 'trackers, triangulator and solver in the graph')
    graph.start('source', 'stereo_source', *params, '-p', f'duration_s:={SCENE_S}',
                '-p', f'fps:={SCENE_FPS}', '-p', 'motion:=walk')
    num_frames = round(SCENE_S * SCENE_FPS)
    graph.spin_until(lambda: 'scene finished' in graph.log('source'), STARTUP_TIMEOUT_S,
                     'the source to finish its scene')
    # The last frames are still on their way through the chain.
    try:
        graph.spin_until(lambda: len(received) >= num_frames, 3.0, 'the last joint states')
    except pytest.fail.Exception:
        pass

    delivered = len(received) / num_frames
    print(f'\njoint states for {len(received)} of {num_frames} frames ({delivered:.0%})')
    assert delivered >= 0.9, (
        f'joint states for only {len(received)} of {num_frames} frames\n'
        + graph.log('triangulator')[-3000:])
    assert len(received) <= num_frames
    stamps = sorted(received)
    intervals = np.diff(stamps) * 1e-9
    # Stamps are the source's frame grid: multiples of 1/fps after the first.
    np.testing.assert_allclose(np.round(intervals * SCENE_FPS), intervals * SCENE_FPS,
                               atol=1e-6)
    for msg in received.values():
        assert tuple(msg.name) == DOF_NAMES
        assert len(msg.position) == len(DOF_NAMES)
        assert all(math.isfinite(value) for value in msg.position)
        assert len(msg.velocity) == 0 and len(msg.effort) == 0


def _camera_info_msgs(stamp_ns: int) -> tuple[CameraInfo, CameraInfo]:
    left, right = stereo_camera_infos(StereoRig.converged(640, 480, 500.0, 0.3, 0.0))
    return (conversions.camera_info_to_msg(left, stamp_ns, 'left_optical'),
            conversions.camera_info_to_msg(right, stamp_ns, 'right_optical'))


def test_tracker_drops_bad_images_and_stays_alive(graph):
    graph.start('tracker', 'lk_tracker', '-r', '__ns:=/stereo/left', '-p', 'log_throttle_s:=0.0')
    node = graph.node
    image_pub = node.create_publisher(Image, '/stereo/left/image_raw', 10)
    info_pub = node.create_publisher(CameraInfo, '/stereo/left/camera_info', 10)
    outputs: list[PointCloud2] = []
    node.create_subscription(PointCloud2, '/stereo/left/joints_2d', outputs.append, 10)
    graph.spin_until(lambda: (image_pub.get_subscription_count() >= 1
                              and info_pub.get_subscription_count() >= 1
                              and node.count_publishers('/stereo/left/joints_2d') >= 1),
                     STARTUP_TIMEOUT_S, 'the tracker to subscribe')
    stamp_ns = 1_000_000_000
    info = _camera_info_msgs(stamp_ns)[0]

    def wait(seconds: float) -> None:
        end = time.monotonic() + seconds
        graph.spin_until(lambda: time.monotonic() > end, seconds + 5.0, 'a pause')

    for _ in range(3):
        info_pub.publish(info)
        wait(0.2)
    good = np.full((480, 640), 16, np.uint8)
    wrong_encoding = conversions.array_to_image(good, 'mono8', stamp_ns, 'left_optical')
    wrong_encoding.encoding = '32FC1'
    wrong_size = conversions.array_to_image(good[:240, :320], 'mono8', stamp_ns + 1,
                                            'left_optical')
    truncated = conversions.array_to_image(good, 'mono8', stamp_ns + 2, 'left_optical')
    truncated.data = truncated.data[:1000]
    cases = ((wrong_encoding, "'32FC1' is not supported"),
             (wrong_size, 'expected 640x480 (camera_info), got 320x240'),
             (truncated, 'got 1000'))
    for msg, mismatch in cases:
        image_pub.publish(msg)
        graph.spin_until(lambda mismatch=mismatch: mismatch in graph.log('tracker'), 20.0,
                         f'the tracker to report {mismatch!r}')
    log = graph.log('tracker')
    errors = [line for line in log.splitlines() if '[ERROR]' in line]
    assert len(errors) == 3, log
    assert all('/stereo/left/image_raw' in line and 'dropped' in line for line in errors)
    assert not outputs, 'a bad image produced joints_2d'
    # Still alive and still working: a good image gets its joints_2d.
    image_pub.publish(conversions.array_to_image(good, 'mono8', stamp_ns + 3, 'left_optical'))
    graph.spin_until(lambda: len(outputs) == 1, 20.0, 'joints_2d of a good image')
    assert conversions.stamp_to_ns(outputs[0].header.stamp) == stamp_ns + 3
    assert graph.processes['tracker'][0].poll() is None


def test_triangulator_says_which_camera_info_it_waits_for(graph):
    graph.start('triangulator', 'triangulator', '-p', 'log_throttle_s:=0.0')
    node = graph.node
    both = ('waiting for camera_info on /stereo/left/camera_info and '
            '/stereo/right/camera_info')
    graph.spin_until(lambda: both in graph.log('triangulator'), STARTUP_TIMEOUT_S,
                     'the triangulator to say it waits for both camera_info')
    info_pub = node.create_publisher(CameraInfo, '/stereo/left/camera_info', 10)
    joints_pub = node.create_publisher(PointCloud2, '/stereo/left/joints_2d', 10)
    graph.spin_until(lambda: (info_pub.get_subscription_count() >= 1
                              and joints_pub.get_subscription_count() >= 1),
                     STARTUP_TIMEOUT_S, 'the triangulator to subscribe')
    left_info, _ = _camera_info_msgs(1_000_000_000)
    only_right = 'waiting for camera_info on /stereo/right/camera_info before'
    end = time.monotonic() + 20.0

    def left_info_taken() -> bool:
        if time.monotonic() < end:
            info_pub.publish(left_info)
        return only_right in graph.log('triangulator')

    graph.spin_until(left_info_taken, 25.0, 'the triangulator to wait for the right only')
    # joints_2d without calibration are held (10 by default) and counted as dropped once
    # they overflow, not lost silently.
    for k in range(11):
        joints_pub.publish(conversions.observation_to_cloud(
            ViewObservation.empty(), 1_000_000_000 + k * 50_000_000, 'left_optical'))
    graph.spin_until(lambda: '(1 joints_2d frames dropped so far)' in graph.log('triangulator'),
                     20.0, 'the triangulator to count the dropped joints_2d')


def test_parameters_out_of_range_are_refused_at_start_up(context):
    from rclpy.exceptions import ParameterException
    from rclpy.parameter import Parameter

    from stereo_mocap.nodes.lk_tracker import LkTracker
    from stereo_mocap.nodes.triangulator import Triangulator

    with pytest.raises(ParameterException, match='pyramid_levels'):
        LkTracker(context=context,
                  parameter_overrides=[Parameter('pyramid_levels', value=20)])
    with pytest.raises(ParameterException, match='window_px'):   # the ROS range has step 2
        LkTracker(context=context, parameter_overrides=[Parameter('window_px', value=16)])
    with pytest.raises(ParameterException, match='camera_timeout_s'):
        Triangulator(context=context,
                     parameter_overrides=[Parameter('camera_timeout_s', value=100.0)])
    # A combination a tracker part's config refuses (``AssignmentConfig.__post_init__``).
    with pytest.raises(StereoMocapError, match='max_gate_px must be at least min_gate_px'):
        Triangulator(context=context, parameter_overrides=[
            Parameter('skeleton.assignment.min_gate_px', value=50.0),
            Parameter('skeleton.assignment.max_gate_px', value=20.0)])


def test_triangulator_pairs_by_stamp_and_counts_what_it_cannot_pair(context):
    from rclpy.parameter import Parameter

    from stereo_mocap.nodes.triangulator import Triangulator

    # (camera_timeout_s 0: a silent camera keeps its partner's frames waiting, so they count
    # as unpaired; test_triangulator_goes_on_with_one_view_while_a_camera_is_silent has the
    # other case.)
    node = Triangulator(context=context,
                        parameter_overrides=[Parameter('sync_buffer_size', value=2),
                                             Parameter('camera_timeout_s', value=0.0)])
    try:
        def joints(stamp_ns: int) -> PointCloud2:
            return conversions.observation_to_cloud(ViewObservation.empty(), stamp_ns, 'cam')

        # Before the calibration, frames are held (a buffer of 2: the oldest is dropped) ...
        for k in (5, 6, 7):
            node._on_joints('left', joints(k * 10 ** 8))
        assert node.dropped_no_calibration == 1
        for side, info in zip(('left', 'right'), _camera_info_msgs(0), strict=True):
            node._on_camera_info(side, info)
        # ... and paired once it arrives; these two find no partner, and count as unpaired
        # when frame 0 pairs.
        step = 100_000_000   # 10 fps
        base = 2 * 10 ** 9

        def frame(k: int, right_offset_ns: int = 0) -> None:
            node._on_joints('left', joints(base + k * step))
            node._on_joints('right', joints(base + k * step + right_offset_ns))

        frame(0, 400_000)                       # within the 1 ms tolerance: a pair
        frame(1)
        assert (node.pairs, node.unpaired, node.skipped) == (2, 2, 0)
        frame(2, 2_000_000)                     # 2 ms apart: no pair, both kept
        assert (node.pairs, node.unpaired) == (2, 2)
        frame(3)                                # a pair: frame 2 can no longer pair
        assert (node.pairs, node.unpaired, node.skipped) == (3, 4, 1)
        for k in range(4, 7):                   # the right camera is silent
            node._on_joints('left', joints(base + k * step))
        assert node.unpaired == 5               # a buffer of 2: the oldest evicted
        frame(7)
        assert (node.pairs, node.unpaired, node.skipped) == (4, 7, 4)
    finally:
        node.destroy_node()
