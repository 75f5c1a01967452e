"""lk_tracker: one camera's marker tracker (pyramidal LK snapped to blobs) as a ROS 2 node.

One executable, started once per camera in that camera's namespace, e.g.
``--ros-args -r __ns:=/stereo/left``. It wraps a core ``MarkerTracker``; the hints the
triangulator computes from frame t are used with frame t + 1 (as in ``core.pipeline``).

Topics (relative, so the namespace and remaps place them):

- ``image_raw`` (sub, ``sensor_msgs/Image``, sensor-data QoS: best effort, keep last 5; a
  reliable publisher is received too): mono8, bgr8 or rgb8 (colour is converted to grey).
- ``camera_info`` (sub, ``sensor_msgs/CameraInfo``, sensor-data QoS): only its image size is
  used, to check the images against it.
- ``joints_2d_hint`` (sub, ``sensor_msgs/PointCloud2``, reliable, keep last 10): labels and
  predictions from the triangulator (the joints_2d layout of ``ros.conversions``). The newest
  hints are used once, with the next image, if they were computed from an image this node
  processed at most ``hint_max_age_s`` before its latest one: at high frame rates the round
  trip to the triangulator takes longer than one frame, and when the graph is busy several.
  A hint a few frames old (0.07 s: 2 frames at 30 fps, 8 at 120 fps; markers move a few
  pixels a frame at 120 fps, inside ``search_radius_px``) still labels and re-acquires
  markers. Ignoring it left the trackers without labels, so the triangulator matched the
  unclaimed blobs in 3D every frame, fell further behind and made every hint late (measured:
  at 90 fps p50 latency 189 ms with only hints up to 3 frames old, 31 ms with 8). Older hints
  are ignored and counted.
- ``joints_2d`` (pub, ``sensor_msgs/PointCloud2``, reliable, keep last 100): the 16 joints
  and the unclaimed blobs, with the image's stamp and frame_id.

A bad image (unsupported or unexpected encoding, a size differing from camera_info or from the
stream, truncated data) is dropped with one throttled error naming the topic and the mismatch;
the node stays alive. Every dropped frame is counted in that error.

Parameters (read once at start-up; ranges checked by ROS, combinations by ``TrackerConfig``):
``window_px`` (5-101, odd), ``pyramid_levels`` (1-8), ``fb_max_error_px``,
``snap_radius_px``, ``search_radius_px`` (px, > 0), ``predicted_timeout_frames`` (>= 0),
``lk_floor`` (0-254), ``predict_motion`` (bool), ``lk_max_iterations`` (1-1000),
``lk_epsilon_px`` (> 0), ``hint_max_age_s`` (0-10 s; 0 = only hints from the previous
image, as ``core.pipeline`` uses them), ``log_throttle_s`` (s). Meanings:
``core.tracking.lk_tracker``.

Single-threaded: one callback runs at a time, so the tracker state needs no lock.
"""

import sys
from collections import deque

from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker, TrackerConfig
from stereo_mocap.core.tracking.observation import MarkerHints
from stereo_mocap.nodes.parameters import read_only_descriptor as _descriptor
from stereo_mocap.nodes.run import CallbackCpu, run_node
from stereo_mocap.ros import conversions

_ENCODINGS = ('mono8', 'bgr8', 'rgb8')
_RECENT_FRAMES = 64   # images whose stamps a hint may carry (beyond hint_max_age_s anyway)


class LkTracker(Node):
    """Tracks the 16 joint markers through one camera's images.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: the parameters do not make a valid ``TrackerConfig``.
    """

    def __init__(self, node_name: str = 'lk_tracker', **kwargs):
        super().__init__(node_name, **kwargs)
        defaults = TrackerConfig()
        params = {
            'window_px': (defaults.window_px, _descriptor(
                'LK window side at every pyramid level, pixels (odd)', 5, 101, 2)),
            'pyramid_levels': (defaults.pyramid_levels, _descriptor(
                'pyramid levels (1 = single-level LK)', 1, 8)),
            'fb_max_error_px': (defaults.fb_max_error_px, _descriptor(
                'largest accepted forward-backward LK error, pixels', 1e-6, 1000.0)),
            'snap_radius_px': (defaults.snap_radius_px, _descriptor(
                'a tracked joint snaps to the nearest blob within this distance, pixels',
                1e-6, 1000.0)),
            'search_radius_px': (defaults.search_radius_px, _descriptor(
                'radius searched around a hint for a blob, pixels', 1e-6, 1000.0)),
            'predicted_timeout_frames': (defaults.predicted_timeout_frames, _descriptor(
                'frames a joint without marker stays PREDICTED before it is LOST',
                0, 1_000_000)),
            'lk_floor': (defaults.lk_floor, _descriptor(
                'grey level subtracted before LK so it follows the markers', 0.0, 254.0)),
            'predict_motion': (defaults.predict_motion, _descriptor(
                'start LK at the constant-velocity prediction')),
            'lk_max_iterations': (defaults.lk_max_iterations, _descriptor(
                'LK iterations per pyramid level', 1, 1000)),
            'lk_epsilon_px': (defaults.lk_epsilon_px, _descriptor(
                'LK convergence threshold, pixels', 1e-9, 10.0)),
            'hint_max_age_s': (0.07, _descriptor(
                'use hints computed from an image at most this much older than the latest one, '
                's (0: the previous image only)', 0.0, 10.0)),
            'log_throttle_s': (2.0, _descriptor(
                'at most one log line per condition per this many seconds', 0.0, 3600.0)),
        }
        for name, (value, descriptor) in params.items():
            self.declare_parameter(name, value, descriptor)
        value = {name: self.get_parameter(name).value for name in params}
        self._throttle_s = float(value.pop('log_throttle_s'))
        # Stamps of the last images processed, newest last: a hint from one of them at most
        # hint_max_age_s older than the newest is used.
        self._hint_max_age_ns = round(float(value.pop('hint_max_age_s')) * 1e9)
        self._recent_stamps: deque[int] = deque(maxlen=_RECENT_FRAMES)
        self._tracker = MarkerTracker(TrackerConfig(**value))

        self._camera_size: tuple[int, int] | None = None
        self._hint: tuple[int, MarkerHints] | None = None   # (stamp ns, hints)
        self._last_stamp_ns: int | None = None
        self._dropped = 0
        self._stale_hints = 0
        self._processed = 0
        self._cpu = CallbackCpu()

        reliable = QoSProfile(depth=10)
        # Deep enough (~0.8 s at 120 fps) that a triangulator stalled by a re-initialisation
        # falls behind without a reliable writer overwriting unread frames; 2 KB each.
        self._pub = self.create_publisher(PointCloud2, 'joints_2d', QoSProfile(depth=100))
        # The joints_2d cloud published last, refilled for the next frame (publish() has
        # serialised it by then): no new message, PointFields and buffer per frame.
        self._joints_msg: PointCloud2 | None = None
        # REP 2003: consumers of sensor data use sensor-data QoS.
        self._image_sub = self.create_subscription(
            Image, 'image_raw', self._on_image, qos_profile_sensor_data,
            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self._info_sub = self.create_subscription(
            CameraInfo, 'camera_info', self._on_camera_info, qos_profile_sensor_data)
        self._hint_sub = self.create_subscription(
            PointCloud2, 'joints_2d_hint', self._on_hint, reliable)
        self.get_logger().info(
            f'tracking markers in {self._image_sub.topic_name}, publishing '
            f'{self._pub.topic_name}')

    def destroy_node(self) -> None:
        """Log the callbacks' CPU per frame (``make bench-graph`` reads it), then destroy."""
        self._cpu.log(self, self._processed)
        super().destroy_node()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        with self._cpu:
            self._camera_size = (int(msg.width), int(msg.height))

    def _on_hint(self, msg: PointCloud2) -> None:
        with self._cpu:
            self._take_hint(msg)

    def _take_hint(self, msg: PointCloud2) -> None:
        try:
            hints = conversions.cloud_to_hints(msg)
        except StereoMocapError as error:
            self.get_logger().error(f'{self._hint_sub.topic_name}: hint dropped: {error}',
                                    throttle_duration_sec=self._throttle_s)
            return
        self._hint = (conversions.stamp_to_ns(msg.header.stamp), hints)

    def _hints_for_next_frame(self) -> MarkerHints | None:
        """The hints computed from the previous frame, if they arrived in time (used once)."""
        if self._hint is None:
            return None
        stamp_ns, hints = self._hint
        self._hint = None
        if (stamp_ns not in self._recent_stamps
                or self._recent_stamps[-1] - stamp_ns > self._hint_max_age_ns):
            self._stale_hints += 1
            self.get_logger().warn(
                f'{self._hint_sub.topic_name}: {self._stale_hints} hints older than '
                f'{self._hint_max_age_ns * 1e-9:g} s ignored (the triangulator is late)',
                throttle_duration_sec=self._throttle_s)
            return None
        return hints

    def _on_image(self, msg: Image) -> None:
        with self._cpu:
            self._track(msg)

    def _track(self, msg: Image) -> None:
        stamp_ns = conversions.stamp_to_ns(msg.header.stamp)
        try:
            image = conversions.image_to_array(msg, _ENCODINGS, to_mono=True,
                                               expected_size=self._camera_size)
            if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
                # A new sequence (a bag or scene restarting): start tracking afresh.
                self.get_logger().warn(
                    f'{self._image_sub.topic_name}: stamp went back; tracker reset',
                    throttle_duration_sec=self._throttle_s)
                self._tracker.reset()
                self._hint = None
                self._last_stamp_ns = None
                self._recent_stamps.clear()
            hints = self._hints_for_next_frame()
            observation = self._tracker.update(image, hints)
        except StereoMocapError as error:
            self._dropped += 1
            self.get_logger().error(
                f'{self._image_sub.topic_name}: bad image dropped ({self._dropped} so far): '
                f'{error}', throttle_duration_sec=self._throttle_s)
            return
        self._last_stamp_ns = stamp_ns
        self._recent_stamps.append(stamp_ns)
        self._processed += 1
        self._joints_msg = conversions.observation_to_cloud(
            observation, msg.header.stamp, msg.header.frame_id, out=self._joints_msg)
        self._pub.publish(self._joints_msg)


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(LkTracker, 'lk_tracker', args)

if __name__ == '__main__':
    sys.exit(main())
