"""skeleton_solver: joint angles, root pose and RViz markers from the triangulated joints.

It wraps a core ``JointAngleSolver`` on the person's skeleton the triangulator publishes
(``skeleton/person``: the person model is the one owner of the bone lengths; this node
measures none), as ``core.pipeline`` hands it the same skeleton. Until a person arrives it
uses the default proportions for ``body_height_m``. The triangulator publishes the person
before the points of the pair it changed in, from the same thread, so each frame is solved
on the skeleton the reconstruction had for it.

Topics (relative; in the default namespace they are the architecture's names):

- ``skeleton/points`` (sub, ``sensor_msgs/PointCloud2``, reliable, keep last 100): the 16
  joints in the world frame (the layout of ``ros.conversions``).
- ``skeleton/person`` (sub, ``std_msgs/String`` JSON, reliable, transient local, keep last
  100 on this side, so a burst of calibration frames' persons is not overwritten):
  the person's skeleton (``conversions.person_from_msg``); the latest one is used.
- ``skeleton/joint_states`` (pub, ``sensor_msgs/JointState``, reliable, keep last 100): the 21
  DOF, names ``DOF_NAMES`` (equal to the URDF's joints), radians, the capture stamp.
- ``skeleton/root_pose`` (pub, ``geometry_msgs/PoseStamped``, reliable, keep last 10): the
  pelvis in the points' frame.
- ``skeleton/markers`` (pub, ``visualization_msgs/MarkerArray``, reliable, keep last 10): at
  most ``markers_rate_hz`` a second (by the points' stamps): building and converting the
  ~60 nested Point and colour messages cost more than the joint angles themselves (about
  1 ms a frame here), and a display needs no more than its own refresh rate.
- ``skeleton/robot_description`` (pub, ``std_msgs/String``, reliable, transient local, depth
  1): the URDF (``core.body.urdf.skeleton_urdf``), sent at start-up (the default skeleton)
  and again for each calibrated person that arrives (not for the provisional skeletons of
  the calibration frames: a URDF costs about 3 ms and 14 KB).
- ``/diagnostics`` (pub, ``diagnostic_msgs/DiagnosticArray``, about 1 Hz): this node's
  counters and OK/WARN/ERROR level (``nodes.diagnostics``; the README lists them).

Parameters (read once at start-up): ``body_height_m`` (0.3-3.0 m), ``twist_min_bend_deg``
(0-89.9), ``robot_name`` (the URDF's robot name), ``publish_markers`` (bool),
``markers_rate_hz`` (0-1000 Hz; 0: every frame), ``reset_jump_s`` (s), ``log_throttle_s`` (s).

A cloud or person message that cannot be read is dropped with a throttled error. No
points for more than ``POINTS_TIMEOUT_S`` (1 s, steady clock: the triangulator killed, or
both cameras silent) is a WARN on ``/diagnostics`` saying so; ``points_silent`` counts it.
Stamps go through ``sync.StampOrder``: a cloud stamped at or before the last is late or a
duplicate and dropped (joint states stay strictly monotonic); a jump back of more than
``reset_jump_s`` (a loop) resets the solver's held angles, always logged (it keeps the
latest person, which the triangulator republishes when it starts again). Single-threaded:
no lock needed.
"""

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from stereo_mocap.core.body.joint_angles import DEFAULT_TWIST_MIN_BEND_RAD, JointAngleSolver
from stereo_mocap.core.body.skeleton import DEFAULT_BODY_HEIGHT_M, Skeleton
from stereo_mocap.core.body.urdf import skeleton_urdf
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.health import WARN, Health, HealthWatch
from stereo_mocap.core.sync import RESET_JUMP_S, SilenceWatch, StampOrder
from stereo_mocap.core.tunables import tunable
from stereo_mocap.nodes.diagnostics import NodeDiagnostics, log_event
from stereo_mocap.nodes.parameters import LogSettings, declare_config
from stereo_mocap.nodes.run import CallbackCpu, run_node
from stereo_mocap.ros import conversions

#: Longest wait of points for their pair's person during the calibration, s.
PERSON_WAIT_S = 0.1
#: Persons queued on the subscription (a burst of calibration frames; 1.5 KB each).
PERSON_QUEUE = 100
#: No skeleton/points for longer than this (steady clock) is a WARN on /diagnostics, s.
POINTS_TIMEOUT_S = 1.0


@dataclass(frozen=True)
class SolverSettings:
    """The solver node's parameters."""

    body_height_m: float = tunable(
        DEFAULT_BODY_HEIGHT_M, 'body height of the skeleton used until the person '
        '(skeleton/person) arrives', 'm', 0.3, 3.0)
    twist_min_bend_deg: float = tunable(
        math.degrees(DEFAULT_TWIST_MIN_BEND_RAD), 'a limb bent less than this keeps its last '
        'twist', 'deg', 0.0, 89.9)
    robot_name: str = tunable('human', 'robot name in the published URDF')
    publish_markers: bool = tunable(True, 'publish skeleton/markers for RViz')
    markers_rate_hz: float = tunable(
        30.0, "largest rate of skeleton/markers, by the points' stamps (0: every frame)", 'Hz',
        0.0, 1000.0)
    reset_jump_s: float = tunable(
        RESET_JUMP_S, 'points stamped more than this before the last start a new sequence '
        '(solver reset); less far back, or equal: late, dropped', 's', 1e-6, 1e6)


def _same_skeleton(a: Skeleton, b: Skeleton | None) -> bool:
    return (b is not None and a.pelvis_height == b.pelvis_height
            and np.array_equal(a.offsets, b.offsets))


class SkeletonSolver(Node):
    """Joint-angle node: /skeleton/points in, joint states, root pose, markers, URDF out.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: the parameters do not make a valid solver.
    """

    def __init__(self, node_name: str = 'skeleton_solver', **kwargs):
        super().__init__(node_name, **kwargs)
        settings = declare_config(self, SolverSettings)
        self._throttle_s = declare_config(self, LogSettings).log_throttle_s
        self._default_skeleton = Skeleton.from_height(settings.body_height_m)
        self._twist_rad = math.radians(settings.twist_min_bend_deg)
        self._robot_name = settings.robot_name
        self._publish_markers = settings.publish_markers
        rate_hz = settings.markers_rate_hz
        self._markers_period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._last_markers_ns: int | None = None
        self._solver = JointAngleSolver(self._default_skeleton, self._twist_rad)
        self._stamps = StampOrder(settings.reset_jump_s)
        # No points for a while (the triangulator gone, or both cameras): only a clock tells.
        self._silence = SilenceWatch(POINTS_TIMEOUT_S, names=('points',))
        self.person = None   # the latest PersonSkeleton received
        self._pending: PointCloud2 | None = None   # points held for their pair's person
        self._flush_timer = None
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._urdf_skeleton = None
        self._cpu = CallbackCpu()
        self.frames = 0
        self._bad_points = self._bad_person = 0

        reliable = QoSProfile(depth=10)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        # The per-frame streams are deep (~0.8 s at 120 fps, small messages), so a moment's
        # stall here or in a subscriber delays frames instead of overwriting unread ones.
        deep = QoSProfile(depth=100)
        self._joint_pub = self.create_publisher(JointState, 'skeleton/joint_states', deep)
        self._root_pub = self.create_publisher(PoseStamped, 'skeleton/root_pose', reliable)
        self._marker_pub = self.create_publisher(MarkerArray, 'skeleton/markers', reliable)
        self._urdf_pub = self.create_publisher(String, 'skeleton/robot_description', latched)
        # The messages published last, refilled for the next frame (publish() has serialised
        # them by then): no new messages per frame.
        self._joint_state: JointState | None = None
        self._root_pose: PoseStamped | None = None
        self._sub = self.create_subscription(PointCloud2, 'skeleton/points', self._on_points,
                                             deep)
        # Deep on this side: the triangulator publishes a person per calibration frame, and
        # after a stall it works through its backlog, several persons and points within a few
        # ms. A reader of depth 1 keeps only the last of such a burst if this node is busy
        # then, and that pair's points are solved on a later person (the likely cause of the
        # parity test's calibration frames differing, under load, in runs with /diagnostics).
        person_qos = QoSProfile(depth=PERSON_QUEUE, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._person_sub = self.create_subscription(String, 'skeleton/person',
                                                    self._on_person, person_qos)
        self._publish_urdf(self._default_skeleton)
        self._health = HealthWatch(warn_on=('late', 'duplicate'),
                                   error_on=('bad_points', 'bad_person'))
        self._diagnostics = NodeDiagnostics(self, self._report)

    def _report(self) -> Health:
        """The counters and what is wrong now (no points for a while), for ``/diagnostics``.

        Frames solved, the points' late, duplicate and reset, what was unreadable, and the
        times the points stopped (``points_silent``).
        """
        now = time.monotonic()
        conditions = []
        if self._silence.silent(now):
            conditions.append((WARN, f'no {self._sub.topic_name} for '
                                     f'{self._silence.quiet_for("points", now):.1f} s, so no '
                                     f'joint_states: is the triangulator running (and its '
                                     f'cameras)?'))
        return self._health.report({'frames': self.frames, **self._stamps.counters(),
                                    'bad_points': self._bad_points,
                                    'bad_person': self._bad_person,
                                    'points_silent': self._silence.episodes}, conditions)

    def _publish_urdf(self, skeleton) -> None:
        self._urdf_skeleton = skeleton
        self._urdf_pub.publish(String(data=skeleton_urdf(skeleton, self._robot_name)))

    def _on_person(self, msg: String) -> None:
        with self._cpu:
            try:
                person = conversions.person_from_msg(msg)
            except StereoMocapError as error:
                self._bad_person += 1
                log_event(self.get_logger(), 'error', f'{self._person_sub.topic_name}: person '
                          f'dropped ({self._bad_person} so far): {error}',
                          self._bad_person == 1, self._throttle_s)
                return
            self.person = person
            self._solver.skeleton = person.skeleton
            if self._pending is not None and person.stamp_ns is not None and \
                    person.stamp_ns >= conversions.stamp_to_ns(self._pending.header.stamp):
                self._solve_pending()
            if person.calibrated and not _same_skeleton(person.skeleton, self._urdf_skeleton):
                self._publish_urdf(person.skeleton)
                self.get_logger().info(
                    f'person calibrated (version {person.version}): robot_description updated')

    def destroy_node(self) -> None:
        """Log the callbacks' CPU per frame (``make bench-graph`` reads it), then destroy."""
        self._cpu.log(self, self.frames)
        self._diagnostics.log_summary()
        super().destroy_node()

    def _on_points(self, msg: PointCloud2) -> None:
        with self._cpu:
            self._silence.heard('points', time.monotonic())
            # Points held for their person get it from the next points at the latest: a
            # pair whose person did not change has none coming.
            self._solve_pending()
            if self._waits_for_person(conversions.stamp_to_ns(msg.header.stamp)):
                self._pending = msg
                # A steady timer: with use_sim_time and a paused /clock, a ROS one never fires.
                self._flush_timer = self.create_timer(PERSON_WAIT_S, self._solve_pending,
                                                      clock=self._steady_clock)
            else:
                self._solve(msg)

    def _waits_for_person(self, stamp_ns: int) -> bool:
        """While the person model calibrates, points wait for their pair's person.

        The triangulator publishes a changed person before that pair's points, but on another
        topic, which DDS does not order with them: under load the points came first and
        were solved on the previous person (the graph then differed from the pipeline at
        the calibration's last frame). Once calibrated the person no longer changes.
        """
        person = self.person
        return (person is not None and not person.calibrated
                and (person.stamp_ns is None or person.stamp_ns < stamp_ns))

    def _solve_pending(self) -> None:
        if self._flush_timer is not None:
            self.destroy_timer(self._flush_timer)
            self._flush_timer = None
        pending, self._pending = self._pending, None
        if pending is not None:
            self._solve(pending)

    def _solve(self, msg: PointCloud2) -> None:
        stamp_ns = conversions.stamp_to_ns(msg.header.stamp)
        try:
            joints = conversions.cloud_to_joints(msg)
            last_ns = self._stamps.last_ns
            order = self._stamps.check(stamp_ns)
            if order == StampOrder.LATE:
                cause = 'duplicate' if stamp_ns == last_ns else 'late'
                log_event(self.get_logger(), 'warn',
                          f'{self._sub.topic_name}: points stamped {stamp_ns * 1e-9:.6f} s, not '
                          f'after the last ({last_ns * 1e-9:.6f} s): late or duplicate, dropped '
                          f'({self._stamps.dropped} so far; this one {cause})',
                          self._stamps.counters()[cause] == 1, self._throttle_s)
                return
            if order == StampOrder.RESTART:
                self.get_logger().warn(
                    f'{self._sub.topic_name}: stamp jumped back more than '
                    f'{self._stamps.reset_jump_ns * 1e-9:g} s (a new sequence); solver reset '
                    f'({self._stamps.restarts} so far)')
                self._solver.reset()
            pose = self._solver.solve(joints.points, joints.states)
            joint_state = conversions.pose_to_joint_state(pose, msg.header.stamp,
                                                          out=self._joint_state)
            root = conversions.pose_to_root_pose(pose, msg.header.stamp, msg.header.frame_id,
                                                 out=self._root_pose)
            markers = (conversions.skeleton_markers(joints.points, joints.states,
                                                    msg.header.stamp, msg.header.frame_id)
                       if self._markers_due(stamp_ns) else None)
        except StereoMocapError as error:
            self._bad_points += 1
            log_event(self.get_logger(), 'error', f'{self._sub.topic_name}: frame dropped '
                      f'({self._bad_points} so far): {error}', self._bad_points == 1,
                      self._throttle_s)
            return
        self.frames += 1
        self._joint_state, self._root_pose = joint_state, root
        self._joint_pub.publish(joint_state)
        self._root_pub.publish(root)
        if markers is not None:
            self._last_markers_ns = stamp_ns
            self._marker_pub.publish(markers)

    def _markers_due(self, stamp_ns: int) -> bool:
        if not self._publish_markers:
            return False
        last = self._last_markers_ns
        # A stamp going back (a loop, a reset) starts the period again.
        return last is None or stamp_ns < last or stamp_ns - last >= self._markers_period_ns


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(SkeletonSolver, 'skeleton_solver', args)

if __name__ == '__main__':
    sys.exit(main())
