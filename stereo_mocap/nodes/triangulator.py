"""triangulator: pairs the two trackers' joints by stamp and reconstructs the 3D skeleton.

The only node that knows both cameras. It hosts the per-frame stereo core object, the
skeleton tracker (``core.skeleton.tracker.SkeletonTracker``, as ``core.pipeline`` runs it),
built once both camera_info messages have arrived
(``conversions.stereo_rig_from_camera_infos``); until then it says, throttled, which
camera_info it waits for, and holds the joints_2d frames that arrive meanwhile
(``sync_buffer_size`` per camera; the overflow is counted as dropped).

Per frame, as ``core.pipeline.StereoPipeline`` does it: the joints_2d clouds go to a core
``sync.StampPairer``; a completed pair is reconstructed (a pair that starts a new sequence,
its stamp before the last pair's, resets the reconstruction first); the hints for each
tracker's next image and ``skeleton/points`` are published; and when the person model's
skeleton changed (``sync.PersonWatch``), it is published on ``skeleton/person`` first.

Topics (relative; in the default namespace they are the architecture's names):

- ``stereo/left/joints_2d``, ``stereo/right/joints_2d`` (sub, ``sensor_msgs/PointCloud2``,
  reliable, keep last 100): the trackers' joints, paired by exact stamp within
  ``sync_tolerance_s`` from a bounded buffer of ``sync_buffer_size`` frames per camera.
  Frames that find no partner (too old, evicted) are counted and reported, throttled, and so
  are the frames whose stamps are skipped between two consecutive pairs (lost upstream).
- ``stereo/left/camera_info``, ``stereo/right/camera_info`` (sub, ``sensor_msgs/CameraInfo``,
  sensor-data QoS).
- ``skeleton/points`` (pub, ``sensor_msgs/PointCloud2``, reliable, keep last 100): the 16 joints
  in ``world_frame`` with states and diagnostics, the pair's capture stamp.
- ``stereo/left/joints_2d_hint``, ``stereo/right/joints_2d_hint`` (pub, ``PointCloud2``,
  reliable, keep last 10): labels and predictions for each tracker's next frame (positions,
  image velocities), with the pair's stamp and that camera's frame_id.
- ``skeleton/person`` (pub, ``std_msgs/String``, reliable, transient local, depth 1): the
  person model's skeleton as JSON (``conversions.person_to_msg``: offsets, pelvis height,
  version, calibrated), the one source of this person's bone lengths for the solver.
  Published when the reconstruction is built (the prior) and then whenever it changes,
  before the points of the pair it changed in: every frame of the start-pose calibration
  (about 1.5 KB each), then once more when it is calibrated and held.
- ``/diagnostics`` (pub, ``diagnostic_msgs/DiagnosticArray``, about 1 Hz): this node's
  counters and OK/WARN/ERROR level (``nodes.diagnostics``; the README lists them).

Parameters (read once at start-up, ranges checked by ROS, combinations by the core's config
dataclasses):

- ``sync_tolerance_s`` (0-1, default 0.001): largest stamp difference of a left/right pair.
- ``sync_buffer_size`` (1-1000, default 10): unpaired frames kept per camera
  (``config/stereo_mocap.yaml`` sets 60, 0.5 s at 120 fps: one tracker may fall that far
  behind the other before frames are lost).
- ``camera_timeout_s`` (0-60, default 0.5): when one camera's joints_2d stop for longer than
  this (measured on the other camera's stamps), its pairs are released alone: the
  reconstruction goes on with one view (joints PREDICTED or LOST), the silent camera is
  named in a warning, and both views are used again from its first frame back
  (``sync.StampPairer``). A frame of that camera stamped at or before the last pair out (a
  lagging tracker's backlog) is stale: dropped and counted, never released back in time.
  When both stop for this long (0: 1 s) on the node's steady clock
  (``sync.SilenceWatch``), ``/diagnostics`` is ERROR naming both; no points, so no joint
  states, go out.
- ``reset_jump_s`` (default 1): a frame stamped more than this before its camera's last
  starts a new sequence (the reconstruction resets, always logged); one less far back, or
  equal, is late or a duplicate: dropped and counted (``sync.StampOrder``).
- ``world_frame`` (default 'world'): frame_id of ``skeleton/points``.
- ``world_from_left_rotation`` (9 doubles, row-major) and ``world_from_left_translation``
  (3 doubles, m): the left optical frame's pose in the world frame (z up), both or neither;
  ``calibrate --world`` writes them as a params file from a board on the floor, and the
  synthetic scene's graph passes its rig's (``config/calibration/synthetic_world.yaml``).
  Unset (the default), the tracker derives the world from the person's start pose
  (``core.skeleton.world``: up from the ankles to the head, origin on the floor under the
  pelvis, x the facing direction) and logs each step.
- every ``SkeletonTrackerConfig`` field as ``skeleton.<field>``, its parts' fields as
  ``skeleton.<part>.<field>`` (``skeleton.body_height_m``, ``skeleton.fit.iterations``,
  ``skeleton.person.frames``, ...; see ``core.skeleton``), declared from the dataclasses
  themselves, so a new field is a parameter at once; their defaults are the code's
  (``config/stereo_mocap.yaml`` lists them commented out).
- ``log_throttle_s`` (s): at most one log line per condition per this period.

Single-threaded: one callback runs at a time, so the buffers and the reconstructor need no lock.
"""

import sys
import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import String

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.health import ERROR, WARN, CauseCounts, Health, HealthWatch
from stereo_mocap.core.pipeline import person_of
from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.skeleton.tracker import SkeletonTracker
from stereo_mocap.core.skeleton.world import describe_world
from stereo_mocap.core.sync import (
    RESET_JUMP_S,
    SIDES,
    PersonWatch,
    SilenceWatch,
    StampPair,
    StampPairer,
)
from stereo_mocap.core.tracking.observation import ViewObservation
from stereo_mocap.core.tunables import tunable
from stereo_mocap.nodes.diagnostics import NodeDiagnostics, log_event
from stereo_mocap.nodes.parameters import LogSettings, declare_config
from stereo_mocap.nodes.run import CallbackCpu, run_node
from stereo_mocap.ros import conversions


@dataclass(frozen=True)
class TriangulatorSettings:
    """The triangulator's own parameters (the tracker's are its config dataclasses')."""

    sync_tolerance_s: float = tunable(
        0.001, 'largest stamp difference of a left/right joints_2d pair', 's', 0.0, 1.0)
    sync_buffer_size: int = tunable(10, 'unpaired joints_2d frames kept per camera', '', 1,
                                    1000)
    camera_timeout_s: float = tunable(
        0.5, "when one camera's joints_2d stop for longer than this (by the other's stamps), go "
        'on with the other view alone (0: never)', 's', 0.0, 60.0)
    reset_jump_s: float = tunable(
        RESET_JUMP_S, "a joints_2d frame stamped more than this before its camera's last starts "
        'a new sequence (reconstruction reset); one less far back, or equal, is late: '
        'dropped', 's', 1e-6, 1e6)
    world_frame: str = tunable('world', 'frame_id of skeleton/points (z up)')
    # No default: unset, the tracker derives the world from the person.
    world_from_left_rotation: tuple[float, ...] = tunable(
        (), 'world-from-left-optical rotation (z up), 9 numbers, row-major; both world_from_'
        'left_* or neither (calibrate --world writes them; the synthetic graph passes '
        'config/calibration/synthetic_world.yaml); unset: derived from the person (logged)',
        item_type=float)
    world_from_left_translation: tuple[float, ...] = tunable(
        (), 'left optical centre in the world frame, 3 numbers (unset: as the rotation)', 'm',
        item_type=float)


SKELETON_PREFIX = 'skeleton.'


def _world_from_left(settings: TriangulatorSettings) -> tuple[np.ndarray, np.ndarray] | None:
    """The left optical frame's (3, 3) rotation and (3,) position (m) in the world frame.

    None when neither parameter is set (the tracker then derives the world).
    """
    values = {name: value for name, value in (
        ('world_from_left_rotation', settings.world_from_left_rotation),
        ('world_from_left_translation', settings.world_from_left_translation)) if value}
    if not values:
        return None
    if len(values) == 1:
        given, = values
        other = ('world_from_left_translation' if given.endswith('rotation')
                 else 'world_from_left_rotation')
        raise StereoMocapError(
            f'{given} is set but not {other}: give both (calibrate --world writes them) '
            f'or neither (the world is then derived from the person)')
    rotation = np.asarray(values['world_from_left_rotation'], float)
    translation = np.asarray(values['world_from_left_translation'], float)
    if rotation.shape != (9,) or translation.shape != (3,):
        raise StereoMocapError(
            f'world_from_left_rotation must hold 9 numbers and world_from_left_translation '
            f'3, got {rotation.size} and {translation.size}')
    rotation = rotation.reshape(3, 3)
    if (not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) <= 0):
        raise StereoMocapError(
            f'world_from_left_rotation is not a rotation (R R^T = I, det +1): '
            f'{rotation.tolist()}')
    return rotation, translation


class Triangulator(Node):
    """Stereo reconstruction node: joints_2d pairs in, /skeleton/points, hints, person out.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: the parameters do not make a valid configuration.
    """

    def __init__(self, node_name: str = 'triangulator', **kwargs):
        super().__init__(node_name, **kwargs)
        settings = declare_config(self, TriangulatorSettings)
        self._throttle_s = declare_config(self, LogSettings).log_throttle_s
        self._skeleton_config = declare_config(self, SkeletonTrackerConfig, SKELETON_PREFIX)

        self._buffer_size = settings.sync_buffer_size
        self._reset_jump_s = settings.reset_jump_s
        self._pairer = StampPairer(round(settings.sync_tolerance_s * 1e9), self._buffer_size,
                                   self._reset_jump_s, settings.camera_timeout_s)
        self._silent: str | None = None     # the camera whose joints_2d stopped, if one did
        # Both cameras silent leaves no stamps to judge by: the steady clock tells.
        self._silence = SilenceWatch(settings.camera_timeout_s or 1.0)
        self._bad_pairs = 0
        # Why frames were left unpaired, so each reason's first line is logged.
        self._unpaired_causes = CauseCounts()
        self._world_frame = settings.world_frame
        self._world_from_left = _world_from_left(settings)
        self._world_version = 0

        self._reconstructor = None
        self._person_watch = PersonWatch()
        self._camera_info: dict[str, CameraInfo | None] = dict.fromkeys(SIDES)
        # Per camera, before the calibration: the joints_2d messages held, oldest first.
        self._held: dict[str, dict[int, PointCloud2]] = {side: {} for side in SIDES}
        self.dropped_no_calibration = 0
        self._cpu = CallbackCpu()

        reliable = QoSProfile(depth=10)
        # The per-frame streams are deep (~0.8 s at 120 fps, small messages): a node that
        # stalls for a moment falls behind instead of having unread frames overwritten.
        deep = QoSProfile(depth=100)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._points_pub = self.create_publisher(PointCloud2, 'skeleton/points', deep)
        self._person_pub = self.create_publisher(String, 'skeleton/person', latched)
        # The clouds published last, refilled for the next pair (publish() has serialised
        # them by then): no new messages, PointFields and buffers per frame.
        self._points_msg: PointCloud2 | None = None
        self._hint_msgs: dict[str, PointCloud2 | None] = dict.fromkeys(SIDES)
        self._hint_pubs = {side: self.create_publisher(
            PointCloud2, f'stereo/{side}/joints_2d_hint', reliable) for side in SIDES}
        self._joint_subs = {side: self.create_subscription(
            PointCloud2, f'stereo/{side}/joints_2d',
            lambda msg, side=side: self._on_joints(side, msg), deep) for side in SIDES}
        self._info_subs = {side: self.create_subscription(
            CameraInfo, f'stereo/{side}/camera_info',
            lambda msg, side=side: self._on_camera_info(side, msg), qos_profile_sensor_data)
            for side in SIDES}
        self._wait_timer = self.create_timer(1.0, self._report_waiting)
        self._report_waiting()
        self._health = HealthWatch(
            warn_on=('unpaired', 'skipped', 'late', 'duplicate', 'stale', 'one_view',
                     'dropped_no_calibration'), error_on=('bad_pairs',))
        self._diagnostics = NodeDiagnostics(self, self._report)

    def _report(self) -> Health:
        """The counters and what is wrong now, for ``/diagnostics``.

        The pairer's counters, the frames dropped before the calibration, the pairs that
        could not be reconstructed, the times both cameras fell silent.
        """
        silent = self._silence.silent(time.monotonic())
        counters = {**self._pairer.counters(),
                    'dropped_no_calibration': self.dropped_no_calibration,
                    'bad_pairs': self._bad_pairs, 'both_silent': self._silence.episodes}
        return self._health.report(counters, self._conditions(silent))

    def _conditions(self, silent: tuple[str, ...]) -> list[tuple[int, str]]:
        """What is wrong now: no calibration, one camera silent, or both."""
        now = time.monotonic()
        quiet = {side: (f'{self._joint_subs[side].topic_name} for '
                        f'{self._silence.quiet_for(side, now):.1f} s') for side in silent}
        out = []
        if self._reconstructor is None:
            missing = [self._info_subs[side].topic_name for side in SIDES
                       if self._camera_info[side] is None]
            out.append((WARN, f'waiting for camera_info on {" and ".join(missing)}'))
        if len(silent) == len(SIDES):
            out.append((ERROR, f'both cameras silent: no joints_2d on {quiet["left"]} and '
                               f'{quiet["right"]}; no skeleton/points, so no joint_states'))
            return out
        for side in set(silent) | ({self._pairer.silent} - {None}):
            other = 'right' if side == 'left' else 'left'
            since = f' (no joints_2d on {quiet[side]})' if side in quiet else ''
            out.append((WARN, f'{side} camera silent{since}: tracking on the {other} view '
                              f'alone, its joints PREDICTED or LOST'))
        return out

    # The pairer's counters, under the names the node has always had.

    @property
    def pairs(self) -> int:
        """Pairs reconstructed so far."""
        return self._pairer.pairs

    @property
    def unpaired(self) -> int:
        """joints_2d frames given up on (no partner)."""
        return self._pairer.unpaired

    @property
    def skipped(self) -> int:
        """Stamps missing between consecutive pairs."""
        return self._pairer.skipped

    # -- calibration --------------------------------------------------------------------------

    def _report_waiting(self) -> None:
        if self._reconstructor is not None:
            self._wait_timer.cancel()
            return
        missing = [self._info_subs[side].topic_name for side in SIDES
                   if self._camera_info[side] is None]
        if missing:
            self.get_logger().info(
                f'waiting for camera_info on {" and ".join(missing)} before triangulating '
                f'({self.dropped_no_calibration} joints_2d frames dropped so far)',
                throttle_duration_sec=self._throttle_s)

    def _on_camera_info(self, side: str, msg: CameraInfo) -> None:
        if self._reconstructor is not None:
            return
        self._camera_info[side] = msg
        if any(info is None for info in self._camera_info.values()):
            return
        try:
            rig = conversions.stereo_rig_from_camera_infos(self._camera_info['left'],
                                                           self._camera_info['right'])
        except StereoMocapError as error:
            self.get_logger().error(f'camera_info pair rejected, still waiting: {error}',
                                    throttle_duration_sec=self._throttle_s)
            return
        self._reconstructor = SkeletonTracker(rig, self._world_from_left,
                                              self._skeleton_config)
        self._publish_person_if_changed(None)
        world = (f'world frame from world_from_left_*: {describe_world(self._world_from_left)}'
                 if self._world_from_left is not None else
                 'no world_from_left_* given: the world frame will be derived from the '
                 'person in the start pose (stand still in the A-pose, whole body in both '
                 'images)')
        self.get_logger().info(
            f'stereo rig from camera_info: {rig.left.width}x{rig.left.height}, baseline '
            f'{rig.baseline_m:.3f} m; skeleton tracker, triangulating into '
            f'{self._points_pub.topic_name} ({self.dropped_no_calibration} joints_2d frames '
            f'dropped while waiting); {world}')
        # Pair and reconstruct, oldest first, the frames that waited for the calibration.
        waiting = sorted((stamp, side, msg) for side in SIDES
                         for stamp, msg in self._held[side].items())
        for held in self._held.values():
            held.clear()
        for _, side, msg in waiting:
            self._pair(side, msg)

    # -- pairing ------------------------------------------------------------------------------

    def destroy_node(self) -> None:
        """Log the callbacks' CPU per frame and the joints_2d still waiting, then destroy.

        ``make bench-graph`` reads the CPU line; ``make bench-soak`` the waiting count, so that
        no frame goes unaccounted. Waiting: in the pairer for a partner, or held until both
        camera_info have come.
        """
        # Per frame reconstructed: two views or one (a silent camera's frames cost as much).
        self._cpu.log(self, self._pairer.pairs + self._pairer.alone)
        partner = {side: self._pairer.buffered(side) for side in SIDES}
        held = sum(len(msgs) for msgs in self._held.values())
        self.get_logger().info(
            f'{sum(partner.values()) + held} joints_2d still waiting at the stop, not '
            f'reconstructed: for a partner (left {partner["left"]}, right {partner["right"]}), '
            f'for camera_info ({held})')
        self._diagnostics.log_summary()
        super().destroy_node()

    def _on_joints(self, side: str, msg: PointCloud2) -> None:
        with self._cpu:
            self._silence.heard(side, time.monotonic())
            if self._reconstructor is None:
                self._hold(side, msg)
            else:
                self._pair(side, msg)

    def _hold(self, side: str, msg: PointCloud2) -> None:
        # Keep the frame (bounded) until the calibration arrives: a tracker's first
        # joints_2d can beat the camera_info of the same pair to this node.
        held = self._held[side]
        held[conversions.stamp_to_ns(msg.header.stamp)] = msg
        while len(held) > self._buffer_size:
            del held[min(held)]
            self.dropped_no_calibration += 1
        self._report_waiting()

    def _pair(self, side: str, msg: PointCloud2) -> None:
        stamp_ns = conversions.stamp_to_ns(msg.header.stamp)
        last_out_ns = self._pairer.last_pair_ns
        outcome = self._pairer.add(side, stamp_ns, msg)
        if outcome.dropped == 'stale':
            other = 'right' if side == 'left' else 'left'
            log_event(self.get_logger(), 'warn',
                      f'{self._joint_subs[side].topic_name}: joints_2d stamped '
                      f'{stamp_ns * 1e-9:.6f} s, not after the last pair out '
                      f'({last_out_ns * 1e-9:.6f} s, the {other} view went on alone): stale, '
                      f'dropped ({self._pairer.stale} so far; that tracker is behind, both '
                      f'views again from its first frame after the last pair)',
                      self._pairer.stale == 1, self._throttle_s)
        elif outcome.dropped:
            counts = self._pairer.counters()
            so_far = counts['late'] + counts['duplicate']
            log_event(self.get_logger(), 'warn',
                      f'{self._joint_subs[side].topic_name}: joints_2d stamped '
                      f'{stamp_ns * 1e-9:.6f} s, not after the last of that side: late or '
                      f'duplicate, dropped ({so_far} so far; this one {outcome.dropped})',
                      counts[outcome.dropped] == 1, self._throttle_s)
        if outcome.restarted:
            # Every reset is logged (a throttled line once hid a second one).
            self.get_logger().warn(
                f'{self._joint_subs[side].topic_name}: stamp jumped back more than '
                f'{self._reset_jump_s:g} s (a new sequence); pairing and reconstruction start '
                f'again ({self._pairer.restarts} so far)')
        for count, why in outcome.unpaired:
            log_event(self.get_logger(), 'warn',
                      f'{self.unpaired} joints_2d frames left unpaired so far ({count} now: '
                      f'{why}; tolerance {self._pairer.tolerance_ns * 1e-9:g} s, {self.pairs} '
                      f'pairs)', self._unpaired_causes.add(why, count), self._throttle_s)
        for pair in outcome.alone + ((outcome.pair,) if outcome.pair is not None else ()):
            self._reconstruct(pair)

    # -- reconstruction -----------------------------------------------------------------------

    def _reconstruct(self, pair: StampPair) -> None:
        left_msg, right_msg = pair.left, pair.right
        stamp = (left_msg or right_msg).header.stamp
        if pair.missing != self._silent:
            self._report_silence(pair.missing)
        if pair.skipped:
            log_event(self.get_logger(), 'warn',
                      f'{self.skipped} frames skipped between pairs so far ({pair.skipped} '
                      f'before stamp {pair.stamp_ns * 1e-9:.6f} s)',
                      self.skipped == pair.skipped, self._throttle_s)
        if pair.restarted:
            self._reconstructor.reset()
            self._person_watch.reset()
        try:
            # A silent camera's view has nothing: the fit goes on with the other one, and
            # its joints are PREDICTED (one view) or LOST.
            left, right = (conversions.cloud_to_observation(msg) if msg is not None
                           else ViewObservation.empty() for msg in (left_msg, right_msg))
            result = self._reconstructor.update(conversions.stamp_to_seconds(stamp), left,
                                                right)
        except StereoMocapError as error:
            self._bad_pairs += 1
            log_event(self.get_logger(), 'error', f'joints_2d pair dropped ({self._bad_pairs} '
                      f'so far): {error}', self._bad_pairs == 1, self._throttle_s)
            return
        for warning in result.warnings:
            self.get_logger().warn(f'reconstruction: {warning}',
                                   throttle_duration_sec=self._throttle_s)
        self._report_world()
        # The person first: the solver must have this pair's skeleton before its points.
        self._publish_person_if_changed(pair.stamp_ns)
        for side, hints, msg in (('left', result.hints_left, left_msg),
                                 ('right', result.hints_right, right_msg)):
            if msg is None:
                continue          # that camera's tracker is silent
            frame_id = msg.header.frame_id
            self._hint_msgs[side] = conversions.hints_to_cloud(
                hints, stamp, frame_id, out=self._hint_msgs[side])
            self._hint_pubs[side].publish(self._hint_msgs[side])
        self._points_msg = conversions.joints_to_cloud(
            result.points_world, result.states, result.reprojection_error_px,
            result.epipolar_residual_px, stamp, self._world_frame, out=self._points_msg)
        self._points_pub.publish(self._points_msg)

    def _report_world(self) -> None:
        """Log each change of a world frame derived from the person (never throttled)."""
        tracker = self._reconstructor
        if tracker.derived_world is not None and tracker.world_version != self._world_version:
            self._world_version = tracker.world_version
            if tracker.derived_world.known:
                self.get_logger().info(f'world frame {tracker.derived_world.describe()}')

    def _report_silence(self, missing: str | None) -> None:
        """Log when a camera falls silent (one-view pairs begin) and when it is back."""
        if missing is not None:
            self.get_logger().warn(
                f'{missing} camera silent: no joints_2d on {self._joint_subs[missing].topic_name} '
                f'for more than camera_timeout_s={self._pairer.camera_timeout_ns * 1e-9:g} s; '
                f'tracking on the {"right" if missing == "left" else "left"} view alone '
                f'(its joints PREDICTED or LOST) until it returns')
        else:
            self.get_logger().info(f'{self._silent} camera back: tracking on both views')
        self._silent = missing

    def _publish_person_if_changed(self, stamp_ns: int | None) -> None:
        person = person_of(self._reconstructor, stamp_ns)
        if not self._person_watch.changed(person):
            return
        self._person_pub.publish(conversions.person_to_msg(person))
        if person.calibrated:
            self.get_logger().info(
                f'person calibrated (version {person.version}): published on '
                f'{self._person_pub.topic_name}')


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(Triangulator, 'triangulator', args)

if __name__ == '__main__':
    sys.exit(main())
