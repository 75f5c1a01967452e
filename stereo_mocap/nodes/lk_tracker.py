"""lk_tracker: one camera's marker tracker (pyramidal LK snapped to blobs) as a ROS 2 node.

One executable, started once per camera in that camera's namespace, e.g.
``--ros-args -r __ns:=/stereo/left``. It wraps a core ``MarkerTracker``; the hints the
triangulator computes from frame t are used with frame t + 1 (as in ``core.pipeline``).

Topics (relative, so the namespace and remaps place them):

- ``image_raw`` (sub, ``sensor_msgs/Image``, sensor-data QoS: best effort, keep last 5; a
  reliable publisher is received too): mono8, bgr8 or rgb8 (colour is converted to grey).
  With ``image_transport:=compressed`` instead ``image_raw/compressed``
  (``sensor_msgs/CompressedImage``, the same QoS): JPEG or PNG, as image_transport's
  ``compressed`` transport publishes it, decoded to grey (``cv2.imdecode``, about 0.2-0.6 ms
  for a 640 x 480 JPEG, 0.5-2.5 ms for a PNG here; the node logs its own decode time per
  frame at the end).
- ``camera_info`` (sub, ``sensor_msgs/CameraInfo``, sensor-data QoS): only its image size is
  used, to check the images against it.
- ``joints_2d_hint`` (sub, ``sensor_msgs/PointCloud2``, reliable, keep last 10): labels and
  predictions from the triangulator (the joints_2d_hint layout of ``ros.conversions``:
  positions, image velocities, the stamp of the pair they were computed from).
- ``joints_2d`` (pub, ``sensor_msgs/PointCloud2``, reliable, keep last 100): the 16 joints
  and the unclaimed blobs, with the image's stamp and frame_id.
- ``/diagnostics`` (pub, ``diagnostic_msgs/DiagnosticArray``, about 1 Hz): this node's
  counters and OK/WARN/ERROR level (``nodes.diagnostics``; the README lists them).

A bad image (unsupported or unexpected encoding, a size differing from camera_info or from the
stream, truncated data; compressed: an unsupported format, data that does not decode) is
dropped with one throttled error naming the topic and the mismatch; the node stays alive.
Every dropped frame is counted in that error.
No image for more than ``IMAGES_TIMEOUT_S`` (5 s, steady clock) after the first (the camera,
its driver or a bag stopped, or this node stopped receiving) is a WARN on ``/diagnostics``
naming the topic and its publisher count; ``images_silent`` counts it.

Hints and images meet in a core ``sync.HintGate`` (the same one ``core.pipeline`` uses), so
the loop closes as in the pipeline: each image is tracked with the hints computed from the
image before it. An image whose hint is not there yet waits for it, at most ``hint_wait_s``
from its arrival (a timer releases it), then goes on with the newest hint there is; the core
tracker carries a hint to the image's stamp with its velocities, or ignores it if it is more
than ``hint_max_age_s`` old (counted and logged: "hints older than ... ignored"). After
``hint_wait_give_up`` waits in a row without any hint (no triangulator, the other tracker
gone) images stop waiting until hints come again. An image stamped at or before the last
(late, or delivered twice) is dropped and counted; one more than ``reset_jump_s`` before it
(a bag or scene starting again) resets the tracker, always logged (``sync.StampOrder``).

Parameters (read once at start-up; declared from the configs' tunable metadata by
``nodes.parameters.declare_config``, ranges checked then, combinations by the configs): the
tracker's ``TrackerConfig`` fields (``window_px``, ``pyramid_levels``, ``fb_max_error_px``,
``snap_radius_px``, ``search_radius_px``, ``predicted_timeout_frames``, ``lk_floor``,
``predict_motion``, ``lk_max_iterations``, ``lk_epsilon_px``, ``hint_max_age_s``) and its
blob detector's as ``detector.<field>`` (``detector.threshold_mode``, ``detector.threshold``,
``detector.min_area_px``, ``detector.max_area_px``, ``detector.min_roundness``, ...: real
cameras need them; ``core.tracking.detection.DetectorConfig``); the ``HintGateConfig``'s
``hint_wait_s``, ``hint_wait_give_up``, ``reset_jump_s``; ``image_transport`` ('raw' |
'compressed') and ``log_throttle_s``. Ranges and meanings: the README's lk_tracker table.

Single-threaded: one callback runs at a time, so the tracker state needs no lock.
"""

import sys
import time
from dataclasses import dataclass

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.health import WARN, CauseCounts, Health, HealthWatch
from stereo_mocap.core.sync import HintGate, HintGateConfig, ReleasedImage, SilenceWatch
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker, TrackerConfig
from stereo_mocap.core.tunables import tunable
from stereo_mocap.nodes.diagnostics import NodeDiagnostics, log_event
from stereo_mocap.nodes.parameters import LogSettings, declare_config
from stereo_mocap.nodes.run import CallbackCpu, run_node
from stereo_mocap.ros import conversions

#: image_transport transports the tracker can subscribe with (the suffix of the topic).
TRANSPORTS = ('raw', 'compressed')
#: No image for longer than this (steady clock, s) after the first is a WARN on /diagnostics.
IMAGES_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class LkTrackerSettings:
    """The tracker node's own parameter (the tracking ones are ``TrackerConfig``'s)."""

    image_transport: str = tunable(
        'raw', 'raw: subscribe image_raw (sensor_msgs/Image); compressed: image_raw/compressed '
        '(sensor_msgs/CompressedImage, JPEG or PNG)', choices=TRANSPORTS)


class LkTracker(Node):
    """Tracks the 16 joint markers through one camera's images.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: the parameters do not make a valid ``TrackerConfig``, or
            ``image_transport`` is not one of ``TRANSPORTS``.
    """

    def __init__(self, node_name: str = 'lk_tracker', **kwargs):
        super().__init__(node_name, **kwargs)
        settings = declare_config(self, LkTrackerSettings)
        self._throttle_s = declare_config(self, LogSettings).log_throttle_s
        self._compressed = settings.image_transport == 'compressed'
        self._gate = HintGate(declare_config(self, HintGateConfig))
        self._tracker = MarkerTracker(declare_config(self, TrackerConfig))
        self._hint_max_age_s = self._tracker.config.hint_max_age_s

        self._camera_size: tuple[int, int] | None = None
        self._bad_images = CauseCounts('bad_image.')   # dropped images by what was wrong
        self._bad_hints = 0
        self._stale_hints = 0
        self._processed = 0
        self._decode_s = 0.0   # time in compressed_to_array, for the shutdown summary
        self._decoded = 0
        self._cpu = CallbackCpu()
        self._silence = SilenceWatch(IMAGES_TIMEOUT_S, names=('images',))
        # Releases a waiting image when its wait ends: one timer, re-armed for each wait
        # (steady clock, not the node's: use_sim_time must not stretch a wait). A timer
        # created and destroyed per wait leaked: Jazzy's rclpy keeps a weak reference to
        # every timer a callback group ever had, and the trackers grew 11-12 MB in
        # make bench-soak's 30 minutes at 60 fps (about 90 000 waits each).
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(1.0, self._on_wait_over, clock=self._steady_clock,
                                        autostart=False)

        reliable = QoSProfile(depth=10)
        # Deep enough (~0.8 s at 120 fps) that a triangulator stalled by a re-initialisation
        # falls behind without a reliable writer overwriting unread frames; 2 KB each.
        self._pub = self.create_publisher(PointCloud2, 'joints_2d', QoSProfile(depth=100))
        # The joints_2d cloud published last, refilled for the next frame (publish() has
        # serialised it by then): no new message, PointFields and buffer per frame.
        self._joints_msg: PointCloud2 | None = None
        # REP 2003: consumers of sensor data use sensor-data QoS. The compressed topic is
        # image_transport's name for the raw one's compressed stream.
        self._image_sub = self.create_subscription(
            CompressedImage if self._compressed else Image,
            'image_raw/compressed' if self._compressed else 'image_raw', self._on_image,
            qos_profile_sensor_data,
            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self._info_sub = self.create_subscription(
            CameraInfo, 'camera_info', self._on_camera_info, qos_profile_sensor_data)
        self._hint_sub = self.create_subscription(
            PointCloud2, 'joints_2d_hint', self._on_hint, reliable)
        self._health = HealthWatch(warn_on=('late', 'duplicate', 'stale_hints', 'bad_hints'),
                                   error_on=('bad_image.',))
        self._diagnostics = NodeDiagnostics(self, self._report)
        self.get_logger().info(
            f'tracking markers in {self._image_sub.topic_name}, publishing '
            f'{self._pub.topic_name}')

    def _report(self) -> Health:
        """The counters and what is wrong now, for ``/diagnostics``.

        Images tracked, bad images by cause, the gate's and the hints', and the times the
        images stopped (``images_silent``); WARN while they have stopped, or before any
        camera_info.
        """
        now = time.monotonic()
        conditions = []
        if self._silence.silent(now):
            # Said from this end: a camera (or its driver, or a bag) that stopped sending
            # looks the same as a node that stopped receiving; the publisher count and the
            # other camera's tracker tell them apart.
            topic = self._image_sub.topic_name
            publishers = self.count_publishers(topic)
            conditions.append((WARN, f'no image on {topic} for '
                                     f'{self._silence.quiet_for("images", now):.1f} s ('
                                     + (f'{publishers} publisher(s) up: the camera stopped '
                                        f'sending, or this node stopped receiving' if publishers
                                        else 'no publisher') + ')'))
        counters = {'images': self._processed, **self._bad_images.counters(),
                    **self._gate.counters(), 'stale_hints': self._stale_hints,
                    'bad_hints': self._bad_hints, 'images_silent': self._silence.episodes}
        if self._camera_size is None:
            conditions.append((WARN, f'no camera_info yet on {self._info_sub.topic_name}: '
                                     f'image sizes are not checked'))
        return self._health.report(counters, conditions)

    def destroy_node(self) -> None:
        """Log the callbacks' CPU per frame (``make bench-graph`` reads it), then destroy."""
        self._cpu.log(self, self._processed)
        self._diagnostics.log_summary()
        if self._decoded:
            rclpy.logging.get_logger(f'{self.get_logger().name}.cpu').info(
                f'decode: {1e3 * self._decode_s / self._decoded:.2f} ms per compressed image '
                f'over {self._decoded} images (wall time, in the callbacks)')
        gate = self._gate
        rclpy.logging.get_logger(f'{self.get_logger().name}.hints').info(
            f'{self._processed} images: {gate.waits} waited for their hint, {gate.timeouts} '
            f'went on without the previous image\'s hint, {self._stale_hints} hints too old')
        super().destroy_node()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        with self._cpu:
            self._camera_size = (int(msg.width), int(msg.height))

    def _on_hint(self, msg: PointCloud2) -> None:
        with self._cpu:
            self._take_hint(msg)
            self._process_released()

    def _take_hint(self, msg: PointCloud2) -> None:
        try:
            hints = conversions.cloud_to_hints(msg)
        except StereoMocapError as error:
            self._bad_hints += 1
            log_event(self.get_logger(), 'error', f'{self._hint_sub.topic_name}: hint dropped '
                      f'({self._bad_hints} so far): {error}', self._bad_hints == 1,
                      self._throttle_s)
            return
        self._gate.offer(conversions.stamp_to_ns(msg.header.stamp), hints)

    def _on_image(self, msg: Image | CompressedImage) -> None:
        with self._cpu:
            self._silence.heard('images', time.monotonic())
            try:
                image = self._pixels(msg)
            except StereoMocapError as error:
                self._drop(error)
            else:
                stamp_ns = conversions.stamp_to_ns(msg.header.stamp)
                last_ns = self._gate.order.last_ns
                if not self._gate.push(stamp_ns, (msg, image), time.monotonic()):
                    cause = 'duplicate' if stamp_ns == last_ns else 'late'
                    log_event(
                        self.get_logger(), 'warn',
                        f'{self._image_sub.topic_name}: image stamped {stamp_ns * 1e-9:.6f} s, '
                        f'not after the last ({last_ns * 1e-9:.6f} s): late or duplicate, '
                        f'dropped ({self._gate.order.dropped} so far; this one {cause})',
                        self._gate.order.counters()[cause] == 1, self._throttle_s)
            self._process_released()

    def _pixels(self, msg: Image | CompressedImage):
        """The message's (H, W) uint8 grey image (decoded if compressed), checked."""
        started = time.perf_counter()
        image = conversions.grey_image(msg, expected_size=self._camera_size)
        if self._compressed:
            self._decode_s += time.perf_counter() - started
            self._decoded += 1
        return image

    def _drop(self, error: StereoMocapError, cause: str | None = None) -> None:
        """Count a dropped image by its cause (the conversion's, or ``cause``) and log it."""
        first = self._bad_images.add(cause or getattr(error, 'cause', 'invalid'))
        log_event(self.get_logger(), 'error',
                  f'{self._image_sub.topic_name}: bad image dropped '
                  f'({self._bad_images.total} so far): {error}', first, self._throttle_s)

    def _on_wait_over(self) -> None:
        with self._cpu:
            self._process_released()

    def _process_released(self) -> None:
        """Track every image the gate lets go now; set the timer for the one that waits."""
        for released in self._gate.release(time.monotonic()):
            self._track(released)
        deadline = self._gate.deadline()
        if deadline is None:
            self._timer.cancel()
        else:
            # A one-shot wake-up at the end of the head image's wait.
            self._timer.timer_period_ns = round(max(1e-4, deadline - time.monotonic()) * 1e9)
            self._timer.reset()

    def _track(self, released: ReleasedImage) -> None:
        msg, image = released.item
        try:
            if released.restart:
                # A new sequence (a bag or scene restarting): start tracking afresh. Every
                # reset is logged (a throttled line once hid a second one).
                self.get_logger().warn(
                    f'{self._image_sub.topic_name}: stamp jumped back more than '
                    f'{self._gate.config.reset_jump_s:g} s (a new sequence); tracker reset '
                    f'({self._gate.order.restarts} so far)')
                self._tracker.reset()
            stale = self._tracker.stale_hints
            observation = self._tracker.update(
                image, released.hints, conversions.stamp_to_seconds(msg.header.stamp))
        except StereoMocapError as error:
            self._drop(error, 'tracker')
            return
        if self._tracker.stale_hints > stale:
            self._stale_hints += 1
            log_event(self.get_logger(), 'warn',
                      f'{self._hint_sub.topic_name}: {self._stale_hints} hints older than '
                      f'{self._hint_max_age_s:g} s ignored (the triangulator is late)',
                      self._stale_hints == 1, self._throttle_s)
        self._processed += 1
        self._joints_msg = conversions.observation_to_cloud(
            observation, msg.header.stamp, msg.header.frame_id, out=self._joints_msg)
        self._pub.publish(self._joints_msg)


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(LkTracker, 'lk_tracker', args)

if __name__ == '__main__':
    sys.exit(main())
