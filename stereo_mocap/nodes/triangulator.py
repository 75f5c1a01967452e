"""triangulator: pairs the two trackers' joints by stamp and reconstructs the 3D skeleton.

The only node that knows both cameras. It wraps a core ``StereoReconstructor``, built once both
camera_info messages have arrived (``conversions.stereo_rig_from_camera_infos``); until then it
says, throttled, which camera_info it waits for, and holds the joints_2d frames that arrive
meanwhile (``sync_buffer_size`` per camera; the overflow is counted as dropped).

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
  reliable, keep last 10): labels and predictions for each tracker's next frame, with the
  pair's stamp and that camera's frame_id.

Parameters (read once at start-up, ranges checked by ROS, combinations by
``ReconstructionConfig``):

- ``sync_tolerance_s`` (0-1, default 0.001): largest stamp difference of a left/right pair.
- ``sync_buffer_size`` (1-1000, default 10): unpaired frames kept per camera
  (``config/stereo_mocap.yaml`` sets 60, 0.5 s at 120 fps: one tracker may fall that far
  behind the other before frames are lost).
- ``world_frame`` (default 'world'): frame_id of ``skeleton/points``.
- ``world_from_left_rotation`` (9 doubles, row-major) and ``world_from_left_translation``
  (3 doubles, m): the left optical frame's pose in the world frame; default the synthetic
  scene's rig pose ``rig_pose_in_world(3.0, 1.1, 0.3)``.
- every ``ReconstructionConfig`` field under its own name (``epipolar_tolerance_px``,
  ``max_reprojection_px``, ``bone_tolerance``, ``predictor``, ...; see
  ``core.reconstruction``).
- ``log_throttle_s`` (s): at most one log line per condition per this period.

Single-threaded: one callback runs at a time, so the buffers and the reconstructor need no lock.
"""

import dataclasses
import sys
from collections import OrderedDict

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, PointCloud2

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.reconstruction import (
    PREDICTOR_CHOICES,
    ReconstructionConfig,
    StereoReconstructor,
)
from stereo_mocap.core.scene.synthetic import rig_pose_in_world
from stereo_mocap.nodes.parameters import read_only_descriptor as _descriptor
from stereo_mocap.nodes.run import CallbackCpu, run_node
from stereo_mocap.ros import conversions

_SIDES = ('left', 'right')
# Ranges of the ReconstructionConfig parameters (low, high); ints get an integer range.
_RANGES = {
    'epipolar_tolerance_px': (1e-6, 1000.0),
    'max_reprojection_px': (1e-6, 1000.0),
    'bone_tolerance': (1e-6, 10.0),
    'torso_bone_tolerance': (1e-6, 10.0),
    'max_jump_m': (1e-6, 100.0),
    'reacquire_radius_m': (1e-6, 100.0),
    'max_extrapolation_s': (1e-6, 100.0),
    'predicted_timeout_s': (1e-6, 3600.0),
    'stale_after_s': (1e-6, 3600.0),
    'search_radius_px': (1e-6, 1000.0),
    'body_depth_m': (1e-6, 100.0),
    'min_depth_m': (1e-6, 1000.0),
    'max_depth_m': (1e-6, 1000.0),
    'reinitialise_below': (1, 16),
    'reinitialise_after_frames': (1, 1_000_000),
    'bone_length_frames': (1, 100_000),
    'body_height_m': (0.3, 3.0),
    'calibration_warning_factor': (1e-6, 1000.0),
}



def _field_description(name: str) -> str:
    """The ReconstructionConfig docstring's entry for a field (the parameter description)."""
    lines = (ReconstructionConfig.__doc__ or '').splitlines()
    for index, line in enumerate(lines):
        stripped = line.strip()
        head = stripped.split(':', 1)[0] if ':' in stripped else ''
        if name not in (part.strip() for part in head.split(',')):
            continue
        indent = len(line) - len(line.lstrip())
        text = [stripped.split(':', 1)[1].strip()]
        for following in lines[index + 1:]:
            if not following.strip() or len(following) - len(following.lstrip()) <= indent:
                break
            text.append(following.strip())
        return ' '.join(text)
    return f'ReconstructionConfig.{name} (see core.reconstruction)'


class Triangulator(Node):
    """Stereo reconstruction node: joints_2d pairs in, /skeleton/points and hints out.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: the parameters do not make a valid configuration.
    """

    def __init__(self, node_name: str = 'triangulator', **kwargs):
        super().__init__(node_name, **kwargs)
        rotation, translation = rig_pose_in_world(3.0, 1.1, 0.3)
        self.declare_parameter('sync_tolerance_s', 0.001, _descriptor(
            'largest stamp difference of a left/right joints_2d pair, s', 0.0, 1.0))
        self.declare_parameter('sync_buffer_size', 10, _descriptor(
            'unpaired joints_2d frames kept per camera', 1, 1000))
        self.declare_parameter('world_frame', 'world', _descriptor(
            'frame_id of skeleton/points (z up)'))
        self.declare_parameter('world_from_left_rotation', rotation.reshape(-1).tolist(),
                               _descriptor('world-from-left-optical rotation, 9 numbers, '
                                           'row-major'))
        self.declare_parameter('world_from_left_translation', translation.tolist(),
                               _descriptor('left optical centre in the world frame, m'))
        self.declare_parameter('log_throttle_s', 2.0, _descriptor(
            'at most one log line per condition per this many seconds', 0.0, 3600.0))
        defaults = ReconstructionConfig()
        config = {}
        for field in dataclasses.fields(ReconstructionConfig):
            default = getattr(defaults, field.name)
            if field.name == 'predictor':
                descriptor = _descriptor(
                    f'{_field_description(field.name)}; one of {", ".join(PREDICTOR_CHOICES)}')
            else:
                descriptor = _descriptor(_field_description(field.name),
                                         *_RANGES[field.name])
            self.declare_parameter(field.name, default, descriptor)
            config[field.name] = self.get_parameter(field.name).value
        self._config = ReconstructionConfig(**config)

        self._tolerance_ns = round(self.get_parameter('sync_tolerance_s').value * 1e9)
        self._buffer_size = int(self.get_parameter('sync_buffer_size').value)
        self._world_frame = self.get_parameter('world_frame').value
        self._throttle_s = float(self.get_parameter('log_throttle_s').value)
        rotation = np.asarray(self.get_parameter('world_from_left_rotation').value, float)
        translation = np.asarray(self.get_parameter('world_from_left_translation').value,
                                 float)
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
        self._world_from_left = (rotation, translation)

        self._reconstructor: StereoReconstructor | None = None
        self._camera_info: dict[str, CameraInfo | None] = dict.fromkeys(_SIDES)
        # Per camera: stamp ns -> joints_2d message, oldest first.
        self._buffers: dict[str, OrderedDict] = {side: OrderedDict() for side in _SIDES}
        self.unpaired = 0
        self.dropped_no_calibration = 0
        self.pairs = 0
        self.skipped = 0
        self._cpu = CallbackCpu()
        self._last_pair_ns: int | None = None
        self._interval_ns: int | None = None   # the shortest pair interval seen: 1 / fps

        reliable = QoSProfile(depth=10)
        # The per-frame streams are deep (~0.8 s at 120 fps, small messages): a node that
        # stalls for a moment falls behind instead of having unread frames overwritten.
        deep = QoSProfile(depth=100)
        self._points_pub = self.create_publisher(PointCloud2, 'skeleton/points', deep)
        # The clouds published last, refilled for the next pair (publish() has serialised
        # them by then): no new messages, PointFields and buffers per frame.
        self._points_msg: PointCloud2 | None = None
        self._hint_msgs: dict[str, PointCloud2 | None] = dict.fromkeys(_SIDES)
        self._hint_pubs = {side: self.create_publisher(
            PointCloud2, f'stereo/{side}/joints_2d_hint', reliable) for side in _SIDES}
        self._joint_subs = {side: self.create_subscription(
            PointCloud2, f'stereo/{side}/joints_2d',
            lambda msg, side=side: self._on_joints(side, msg), deep) for side in _SIDES}
        self._info_subs = {side: self.create_subscription(
            CameraInfo, f'stereo/{side}/camera_info',
            lambda msg, side=side: self._on_camera_info(side, msg), qos_profile_sensor_data)
            for side in _SIDES}
        self._wait_timer = self.create_timer(1.0, self._report_waiting)
        self._report_waiting()

    # -- calibration --------------------------------------------------------------------------

    def _report_waiting(self) -> None:
        if self._reconstructor is not None:
            self._wait_timer.cancel()
            return
        missing = [self._info_subs[side].topic_name for side in _SIDES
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
        self._reconstructor = StereoReconstructor(rig, self._world_from_left, self._config)
        self.get_logger().info(
            f'stereo rig from camera_info: {rig.left.width}x{rig.left.height}, baseline '
            f'{rig.baseline_m:.3f} m; triangulating into {self._points_pub.topic_name} '
            f'({self.dropped_no_calibration} joints_2d frames dropped while waiting)')
        # Pair and reconstruct, oldest first, the frames that waited for the calibration.
        waiting = sorted((stamp, side, msg) for side in _SIDES
                         for stamp, msg in self._buffers[side].items())
        for buffer in self._buffers.values():
            buffer.clear()
        for _, side, msg in waiting:
            self._on_joints(side, msg)

    # -- pairing ------------------------------------------------------------------------------

    def destroy_node(self) -> None:
        """Log the callbacks' CPU per frame (``make bench-graph`` reads it), then destroy."""
        self._cpu.log(self, self.pairs)
        super().destroy_node()

    def _on_joints(self, side: str, msg: PointCloud2) -> None:
        with self._cpu:
            self._pair(side, msg)

    def _pair(self, side: str, msg: PointCloud2) -> None:
        if self._reconstructor is None:
            # Keep the frame (bounded) until the calibration arrives: a tracker's first
            # joints_2d can beat the camera_info of the same pair to this node.
            buffer = self._buffers[side]
            buffer[conversions.stamp_to_ns(msg.header.stamp)] = msg
            while len(buffer) > self._buffer_size:
                buffer.popitem(last=False)
                self.dropped_no_calibration += 1
            self._report_waiting()
            return
        stamp_ns = conversions.stamp_to_ns(msg.header.stamp)
        other = 'right' if side == 'left' else 'left'
        match = self._find_partner(self._buffers[other], stamp_ns)
        if match is None:
            buffer = self._buffers[side]
            buffer[stamp_ns] = msg
            while len(buffer) > self._buffer_size:
                buffer.popitem(last=False)
                self._count_unpaired(1, f'{side} buffer full')
            return
        partner = self._buffers[other].pop(match)
        # Everything older than this pair can no longer be paired (stamps only grow).
        for name in _SIDES:
            stale = [s for s in self._buffers[name] if s < min(stamp_ns, match)]
            for s in stale:
                del self._buffers[name][s]
            if stale:
                self._count_unpaired(len(stale), f'{name} frames older than the last pair')
        left, right = (msg, partner) if side == 'left' else (partner, msg)
        self._reconstruct(left, right)

    def _find_partner(self, buffer: OrderedDict, stamp_ns: int) -> int | None:
        best = None
        for candidate in buffer:
            gap = abs(candidate - stamp_ns)
            if gap <= self._tolerance_ns and (best is None or gap < abs(best - stamp_ns)):
                best = candidate
        return best

    def _count_unpaired(self, count: int, why: str) -> None:
        self.unpaired += count
        self.get_logger().warn(
            f'{self.unpaired} joints_2d frames left unpaired so far ({why}; tolerance '
            f'{self._tolerance_ns * 1e-9:g} s, {self.pairs} pairs)',
            throttle_duration_sec=self._throttle_s)

    # -- reconstruction -----------------------------------------------------------------------

    def _reconstruct(self, left_msg: PointCloud2, right_msg: PointCloud2) -> None:
        stamp = left_msg.header.stamp
        try:
            left = conversions.cloud_to_observation(left_msg)
            right = conversions.cloud_to_observation(right_msg)
            result = self._reconstructor.update(conversions.stamp_to_seconds(stamp), left,
                                                right)
        except StereoMocapError as error:
            self.get_logger().error(f'joints_2d pair dropped: {error}',
                                    throttle_duration_sec=self._throttle_s)
            return
        self.pairs += 1
        self._note_skipped_frames(conversions.stamp_to_ns(stamp))
        for warning in result.warnings:
            self.get_logger().warn(f'reconstruction: {warning}',
                                   throttle_duration_sec=self._throttle_s)
        for side, hints, frame_id in (
                ('left', result.hints_left, left_msg.header.frame_id),
                ('right', result.hints_right, right_msg.header.frame_id)):
            self._hint_msgs[side] = conversions.hints_to_cloud(
                hints, stamp, frame_id, out=self._hint_msgs[side])
            self._hint_pubs[side].publish(self._hint_msgs[side])
        self._points_msg = conversions.joints_to_cloud(
            result.points_world, result.states, result.reprojection_error_px,
            result.epipolar_residual_px, stamp, self._world_frame, out=self._points_msg)
        self._points_pub.publish(self._points_msg)


    def _note_skipped_frames(self, stamp_ns: int) -> None:
        """Count frames whose stamps never came as a pair (lost upstream, or unpaired)."""
        last, self._last_pair_ns = self._last_pair_ns, stamp_ns
        if last is None or stamp_ns <= last:
            return
        gap = stamp_ns - last
        if self._interval_ns is None or gap < self._interval_ns:
            self._interval_ns = gap
        missing = round(gap / self._interval_ns) - 1
        if missing > 0:
            self.skipped += missing
            self.get_logger().warn(
                f'{self.skipped} frames skipped between pairs so far ({missing} before stamp '
                f'{stamp_ns * 1e-9:.6f} s, frame interval {self._interval_ns * 1e-9:.4f} s)',
                throttle_duration_sec=self._throttle_s)


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(Triangulator, 'triangulator', args)

if __name__ == '__main__':
    sys.exit(main())
