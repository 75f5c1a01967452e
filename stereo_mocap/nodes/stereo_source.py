"""stereo_source: publishes stereo image pairs and their camera_info, one stamp per pair.

Sources (``source`` parameter):

- ``synthetic`` (default): renders a ``SyntheticStereoScene`` (a marker-suit person in front
  of the calibrated synthetic rig) at ``fps``, and publishes its exact ground truth too.
- ``bag``: not implemented yet; start-up fails with 'source:=bag is not implemented yet'.

The scene begins only once every image topic has ``min_image_subscribers`` matched
subscribers and every camera_info topic ``min_camera_info_subscribers`` (or, logging it, after
``wait_for_subscribers_s``); until then the node says, throttled, which topics it waits for.
camera_info is volatile, as from a camera driver: a triangulator that subscribes after the
scene started gets the next frame's, so ``config/stereo_mocap.yaml`` asks for two camera_info
subscribers (tracker and triangulator): those nodes may start in any order.

Frames are then published in order, none skipped: stamps are
``start + frame_index / fps`` (ROS time at the start), so they stay on the frame grid even if
rendering (~13 ms a pair) is late; the frame index keeps counting across loops, so stamps only
grow.

Topics (relative; in the default namespace they are the architecture's names):

- ``stereo/left/image_raw``, ``stereo/right/image_raw`` (pub, ``sensor_msgs/Image``, mono8,
  default QoS: reliable, volatile, keep last 10; overridable per REP 2003 tooling).
- ``stereo/left/camera_info``, ``stereo/right/camera_info`` (pub, ``sensor_msgs/CameraInfo``,
  default QoS): the same stamp as the images.
- ``ground_truth/points`` (pub, ``sensor_msgs/PointCloud2``, the /skeleton/points layout,
  reliable keep last 10): the true 16 joints in ``world_frame``, all TRACKED.
- ``ground_truth/joint_states`` (pub, ``sensor_msgs/JointState``, reliable keep last 10): the
  joint angles that the solver computes from the true joints (names ``DOF_NAMES``).

Parameters (read once at start-up): ``source`` ('synthetic' | 'bag'), ``motion`` (see
``core.scene.motions.MOTIONS``), ``bvh_path`` ('' for a procedural motion), ``duration_s``
(0.1-3600 s), ``fps`` (1-240), ``seed`` (>= 0), ``noise_sigma`` (grey levels, 0-100),
``blur_sigma_px`` (0-20), ``body_height_m`` (0.3-3.0), ``loop`` (bool),
``left_frame_id``, ``right_frame_id``, ``world_frame``, ``wait_for_subscribers_s``
(0-3600 s), ``min_image_subscribers``, ``min_camera_info_subscribers`` (0-100),
``start_delay_s`` (0-60 s, after the subscribers match, for discovery to settle),
``publish_ground_truth`` (bool), ``log_throttle_s`` (s).
"""

import sys
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2

from stereo_mocap.core.body.joint_angles import JointAngleSolver
from stereo_mocap.core.body.skeleton import DEFAULT_BODY_HEIGHT_M, NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.scene.motions import MOTIONS
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState
from stereo_mocap.nodes.parameters import read_only_descriptor as _descriptor
from stereo_mocap.nodes.run import run_node
from stereo_mocap.ros import conversions

SOURCES = ('synthetic', 'bag')
_SIDES = ('left', 'right')
_WAIT_POLL_S = 0.1



class StereoSource(Node):
    """Stereo image source node (synthetic scene; bag replay to come).

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: an invalid source, motion or scene configuration.
    """

    def __init__(self, node_name: str = 'stereo_source', **kwargs):
        super().__init__(node_name, **kwargs)
        defaults = SceneConfig()
        params = {
            'source': ('synthetic', _descriptor(f'image source: {" or ".join(SOURCES)}')),
            'motion': (defaults.motion, _descriptor(
                f'synthetic motion: one of {", ".join(sorted(MOTIONS))}')),
            'bvh_path': ('', _descriptor('a BVH file to play instead of the motion ('
                                         '"" for none)')),
            'duration_s': (10.0, _descriptor('scene length, s', 0.1, 3600.0)),
            'fps': (defaults.fps, _descriptor('frame rate, frames per second', 1.0, 240.0)),
            'seed': (defaults.seed, _descriptor('seed of the motion variations and noise',
                                                0, 2 ** 31 - 1)),
            'noise_sigma': (defaults.render.noise_sigma, _descriptor(
                'additive Gaussian pixel noise, grey levels', 0.0, 100.0)),
            'blur_sigma_px': (defaults.render.blur_sigma_px, _descriptor(
                'Gaussian blur (defocus), pixels', 0.0, 20.0)),
            'body_height_m': (DEFAULT_BODY_HEIGHT_M, _descriptor(
                'the synthetic person\'s height, m', 0.3, 3.0)),
            'loop': (False, _descriptor('start the scene again when it ends')),
            'left_frame_id': ('left_camera_optical_frame', _descriptor(
                'frame_id of the left images and camera_info')),
            'right_frame_id': ('right_camera_optical_frame', _descriptor(
                'frame_id of the right images and camera_info')),
            'world_frame': ('world', _descriptor('frame_id of the ground truth (z up)')),
            'wait_for_subscribers_s': (30.0, _descriptor(
                'longest wait for image and camera_info subscribers before starting, s',
                0.0, 3600.0)),
            'min_image_subscribers': (1, _descriptor(
                'subscribers each image_raw topic needs before the scene starts', 0, 100)),
            'min_camera_info_subscribers': (1, _descriptor(
                'subscribers each camera_info topic needs before the scene starts (2 in the '
                'graph: the tracker and the triangulator)', 0, 100)),
            'start_delay_s': (0.5, _descriptor(
                'pause after the subscribers match, for discovery to settle, s', 0.0, 60.0)),
            'publish_ground_truth': (True, _descriptor(
                'publish ground_truth/points and ground_truth/joint_states')),
            'log_throttle_s': (2.0, _descriptor(
                'at most one log line per condition per this many seconds', 0.0, 3600.0)),
        }
        for name, (value, descriptor) in params.items():
            self.declare_parameter(name, value, descriptor)
        p = {name: self.get_parameter(name).value for name in params}
        if p['source'] == 'bag':
            raise StereoMocapError('source:=bag is not implemented yet (use source:=synthetic)')
        if p['source'] not in SOURCES:
            raise StereoMocapError(f'source:={p["source"]!r} is not one of '
                                   f'{", ".join(SOURCES)}')
        config = SceneConfig(
            motion=p['motion'], bvh_path=p['bvh_path'] or None, duration_s=p['duration_s'],
            fps=p['fps'], body_height_m=p['body_height_m'], seed=p['seed'],
            render=RenderOptions(noise_sigma=p['noise_sigma'],
                                 blur_sigma_px=p['blur_sigma_px']))
        self._scene = SyntheticStereoScene(config)
        self._loop = bool(p['loop'])
        self._frame_ids = {'left': p['left_frame_id'], 'right': p['right_frame_id']}
        self._world_frame = p['world_frame']
        self._wait_s = float(p['wait_for_subscribers_s'])
        self._start_delay_s = float(p['start_delay_s'])
        self._min_subscribers = (int(p['min_image_subscribers']),
                                 int(p['min_camera_info_subscribers']))
        self._ground_truth = bool(p['publish_ground_truth'])
        self._throttle_s = float(p['log_throttle_s'])

        default_qos = QoSProfile(depth=10)
        overrides = QoSOverridingOptions.with_default_policies()
        self._image_pubs = {side: self.create_publisher(
            Image, f'stereo/{side}/image_raw', default_qos, qos_overriding_options=overrides)
            for side in _SIDES}
        self._info_pubs = {side: self.create_publisher(
            CameraInfo, f'stereo/{side}/camera_info', default_qos) for side in _SIDES}
        self._truth_points_pub = self.create_publisher(PointCloud2, 'ground_truth/points',
                                                       default_qos)
        self._truth_joints_pub = self.create_publisher(JointState, 'ground_truth/joint_states',
                                                       default_qos)
        self._camera_infos = dict(zip(_SIDES, stereo_camera_infos(self._scene.rig), strict=True))
        self._images: dict[str, Image | None] = dict.fromkeys(_SIDES)
        self._truth_solver = JointAngleSolver(self._scene.skeleton)

        self.frames_published = 0
        self._start_ns: int | None = None
        self._waiting_since = time.monotonic()
        self._matched_at: float | None = None
        self._frame_timer = None
        self._wait_timer = self.create_timer(_WAIT_POLL_S, self._wait_for_subscribers)
        self.get_logger().info(
            f'synthetic scene: {config.motion if config.bvh_path is None else config.bvh_path}'
            f', {self._scene.num_frames} frames at {config.fps:g} fps'
            f'{" (looping)" if self._loop else ""}')

    def _unmatched_topics(self) -> list[str]:
        wanted = [(pub, self._min_subscribers[0]) for pub in self._image_pubs.values()]
        wanted += [(pub, self._min_subscribers[1]) for pub in self._info_pubs.values()]
        return [f'{pub.topic_name} ({pub.get_subscription_count()} of {count})'
                for pub, count in wanted if pub.get_subscription_count() < count]

    def _wait_for_subscribers(self) -> None:
        missing = self._unmatched_topics()
        waited = time.monotonic() - self._waiting_since
        if missing and waited < self._wait_s:
            self.get_logger().info(
                f'waiting for subscribers on {", ".join(missing)} before starting the scene '
                f'({waited:.0f} s of {self._wait_s:g} s)',
                throttle_duration_sec=self._throttle_s)
            return
        if missing:
            self.get_logger().warn(
                f'no subscriber on {", ".join(missing)} after {self._wait_s:g} s: starting '
                'the scene anyway')
        elif self._matched_at is None:
            self._matched_at = time.monotonic()
        if not missing and time.monotonic() - self._matched_at < self._start_delay_s:
            return
        self._wait_timer.cancel()
        self._start_ns = self.get_clock().now().nanoseconds
        self.get_logger().info(f'starting the scene: {self._scene.num_frames} frames')
        self._frame_timer = self.create_timer(1.0 / self._scene.fps, self._publish_frame)
        self._publish_frame()

    def _stamp_ns(self, frame_number: int) -> int:
        return self._start_ns + round(frame_number * 1e9 / self._scene.fps)

    def _publish_frame(self) -> None:
        number = self.frames_published
        index = number % self._scene.num_frames
        if number >= self._scene.num_frames and not self._loop:
            self._frame_timer.cancel()
            self.get_logger().info(f'scene finished: {number} stereo frames published')
            return
        frame = self._scene.frame(index)
        stamp = conversions.ns_to_stamp(self._stamp_ns(number))
        for side, pixels in (('left', frame.left_image), ('right', frame.right_image)):
            frame_id = self._frame_ids[side]
            self._info_pubs[side].publish(conversions.camera_info_to_msg(
                self._camera_infos[side], stamp, frame_id))
            # Reusing the previous message's buffer is safe: publish() serialises at once.
            self._images[side] = conversions.array_to_image(
                pixels, 'mono8', stamp, frame_id, out=self._images[side])
            self._image_pubs[side].publish(self._images[side])
        if self._ground_truth:
            self._publish_truth(frame.truth, stamp)
        self.frames_published += 1

    def _publish_truth(self, truth, stamp) -> None:
        states = np.full(NUM_JOINTS, int(TrackState.TRACKED), dtype=np.uint8)
        nan = np.full(NUM_JOINTS, np.nan)
        self._truth_points_pub.publish(conversions.joints_to_cloud(
            truth.joints_world, states, nan, nan, stamp, self._world_frame))
        try:
            pose = self._truth_solver.solve(truth.joints_world, states)
            self._truth_joints_pub.publish(conversions.pose_to_joint_state(pose, stamp))
        except StereoMocapError as error:
            self.get_logger().error(f'ground truth joint states not published: {error}',
                                    throttle_duration_sec=self._throttle_s)


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(StereoSource, 'stereo_source', args)

if __name__ == '__main__':
    sys.exit(main())
