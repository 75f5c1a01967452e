"""stereo_source: publishes stereo image pairs and their camera_info, one stamp per pair.

Sources (``source`` parameter):

- ``synthetic`` (default): renders a ``SyntheticStereoScene`` (a marker-suit person in front
  of the calibrated synthetic rig) at ``fps``, and publishes its exact ground truth too.
  Stamps are ``start + frame_index / fps`` (ROS time at the start), so they stay on the frame
  grid even if rendering (~13 ms a pair) is late; the frame index keeps counting across loops,
  so stamps only grow. With ``prerender`` every frame is rendered before the start barrier,
  into the scene cache (``core.scene.frame_cache``, ``prerender_cache_dir``: a scene rendered
  before, by this node or ``make demo``, is read from it memory-mapped), the true joint
  angles solved ahead too, and each pair is stamped when it is published, as a camera's.
- ``bag``: replays the stereo pairs of a rosbag2 bag (``bag_path``: the folder, MCAP or
  sqlite3, e.g. one the ``recorder`` node wrote) with ``ros.bag_replay.StereoBagReplay``:
  left and right images paired by equal stamp, each with its camera_info. Each pair is
  published with its ORIGINAL header stamps and frame_ids (the recorded bytes, unchanged), at
  the recorded spacing divided by ``bag_rate``. The messages are never deserialised: the CDR
  bytes in the bag go to ``Publisher.publish`` as they are (measured at 120 pairs/s of
  640 x 480 mono8 beside the four other nodes on 2 cores: about 0.9 ms of replay-thread CPU
  per pair, 1.1-1.6 ms for the whole process with the DDS threads; the four publishes are
  most of it, reading a pair from the bag about 0.1 ms). ``/clock``
  (``rosgraph_msgs/Clock``, best effort, keep last 1, as ``ros2 bag play`` offers it) carries
  the replay time: the first pair's stamp while waiting for subscribers, then the time at
  ``bag_rate`` every ``1 / clock_hz`` s and each pair's stamp just before the pair (it never
  goes back), so nodes run with ``use_sim_time:=true`` see the recorded time. With ``loop``
  the bag starts again after one frame period; the passes after the first are restamped on
  the replay clock (recorded stamp + loop x pass length, ``StereoPair.clock_ns``), so stamps
  keep growing with ``/clock`` as in synthetic mode (the triangulator's motion model needs
  time to run forward). Image topics holding ``sensor_msgs/CompressedImage`` (a camera driver's
  image_transport recording, or ``make demo ARGS="--record-images=jpeg"``) are replayed the
  same way, on ``stereo/{left,right}/image_raw/compressed`` instead of ``image_raw``. No
  ground truth is published in bag
  mode. A missing or unreadable bag, a missing topic (the error lists the bag's topics) or a
  pair without camera_info stops the node at start-up (exit status 1) with the parameter to
  fix. At the end the node logs the pairs published and the source's own CPU per pair.
- ``camera``: two cameras (``camera_left_device``, ``camera_right_device``: an index or
  /dev/videoN), or one side-by-side camera (``side_by_side``) split in halves, read with
  ``core.io.capture.LiveStereoCapture``: one thread per device, each frame stamped on the
  host clock when ``grab()`` returns, the streams paired by nearest stamp within
  ``pair_tolerance_s`` (``core.sync.StampPairer``). Both images of a pair are published with
  the left frame's stamp. Frames that failed to read, were left unpaired, or pairs this
  node did not take in time (the queue keeps the 4 newest) are counted and logged
  (throttled) and at the end. ``camera_width``, ``camera_height``, ``camera_fps``,
  ``camera_exposure``, ``camera_gain``, ``camera_fourcc`` are asked of the backend; what it
  refuses is logged. A regular file given as a device is read through the same code, paced
  at ``camera_fps`` (or its own fps), which is how the camera path is tested.
- ``video``: two video files (``video_left_path``, ``video_right_path``), or one side by
  side; right frame ``i + video_right_offset_frames`` pairs with left frame ``i``; left
  frames from ``start_s`` to ``end_s`` (0: the end); ``loop``. ``images``: two folders or
  glob patterns (``images_left``, ``images_right``, sorted order, equal counts) at ``fps``.
  Both are read with ``core.io.capture.PlaybackPairs`` and paced in their own thread at
  the fps times ``rate``; stamps are the node clock at the start plus pair count / fps (the
  file's fps for video), so they stay on the frame grid and keep growing across loops.

The camera, video and images sources need ``left_camera_info_url`` and
``right_camera_info_url`` (``file:///abs/path.yaml``, ``package://<pkg>/<path>`` or a plain
path, as ``camera_info_manager`` takes them; ``make calibrate`` writes them): their K, D, R,
P and image size go into every camera_info published. Missing or invalid YAMLs, a pair that
does not make a rig, frames whose size differs from the YAMLs', an input that cannot be
opened or gives no frame, or folders of different counts stop the node at start-up (exit
status 1) with the parameter to fix. ``colour`` publishes bgr8 instead of mono8.

Start barrier. The scene (or replay) begins only once every image topic has
``min_image_subscribers`` matched subscribers, every camera_info topic
``min_camera_info_subscribers``, and every ``wait_for_topics`` entry its publishers and
subscribers in the ROS graph (or, logging it, after ``wait_for_subscribers_s``), then
``start_delay_s`` later. ``wait_for_topics`` lets the source wait for the whole chain, not
only its own subscribers: entries are ``'<topic> <min publishers> <min subscribers>'``, e.g.
``'/skeleton/points 1 1'`` (the triangulator publishes it, the solver subscribes);
``config/stereo_mocap.yaml`` and ``ros.graph.stereo_graph`` list the standard graph's links.
The counts are what this node's graph cache sees; two other nodes match each other at about
the same moment, which the short ``start_delay_s`` covers. Until then the node says, throttled,
which topics it waits for and how many endpoints they have. camera_info is volatile, as from
a camera driver, so the barrier asks for two camera_info subscribers (tracker and
triangulator): a triangulator that subscribes late would otherwise miss the first frames.
Frames are then published in order, none skipped.

Topics (relative; in the default namespace they are the architecture's names):

- ``stereo/left/image_raw``, ``stereo/right/image_raw`` (pub, ``sensor_msgs/Image``, mono8
  (bgr8 with ``colour``),
  default QoS: reliable, volatile, keep last 10; overridable per REP 2003 tooling).
- ``stereo/left/image_raw/compressed``, ``stereo/right/image_raw/compressed`` (pub,
  ``sensor_msgs/CompressedImage``, default QoS): with ``publish_compressed`` (not bag) a
  JPEG (``jpeg_quality``) or PNG copy of each image (``compressed_format``), same stamp; in
  bag mode the bag's compressed images instead of ``image_raw``. The start barrier counts a
  side's raw and compressed subscribers together against ``min_image_subscribers``.
- ``stereo/left/camera_info``, ``stereo/right/camera_info`` (pub, ``sensor_msgs/CameraInfo``,
  reliable, volatile, keep last 100): the same stamp as the images, published just after each.
- ``ground_truth/points`` (pub, ``sensor_msgs/PointCloud2``, the /skeleton/points layout,
  reliable keep last 100; synthetic only): the true 16 joints in ``world_frame``, all TRACKED.
- ``ground_truth/joint_states`` (pub, ``sensor_msgs/JointState``, reliable keep last 100;
  synthetic only): the joint angles that the solver computes from the true joints (names
  ``DOF_NAMES``).
- ``/clock`` (pub, ``rosgraph_msgs/Clock``, bag mode only; absolute name, like ROS's time
  source).
- ``/diagnostics`` (pub, ``diagnostic_msgs/DiagnosticArray``, about 1 Hz): this node's
  counters and OK/WARN/ERROR level (``nodes.diagnostics``; the README lists them).

Parameters (read once at start-up): ``source`` ('synthetic' | 'bag' | 'camera' | 'video' |
'images'); synthetic: ``motion``
(see ``core.scene.motions.MOTIONS``), ``bvh_path`` ('' for a procedural motion),
``duration_s`` (0.1-3600 s), ``fps`` (1-240), ``seed`` (>= 0), ``noise_sigma`` (grey levels,
0-100), ``blur_sigma_px`` (0-20), ``body_height_m`` (0.3-3.0), ``left_frame_id``,
``right_frame_id``, ``world_frame``, ``publish_ground_truth`` (bool), ``prerender`` (bool),
``prerender_cache_dir`` ('': the default cache, 'none': none); all but bag:
``publish_compressed`` (bool), ``compressed_format`` ('jpeg' | 'png'), ``jpeg_quality``
(1-100); bag: ``bag_path``,
``bag_left_image_topic``, ``bag_right_image_topic``, ``bag_left_info_topic``,
``bag_right_info_topic`` (the topics in the bag; defaults: what the recorder records,
``/stereo/{left,right}/{image_raw,camera_info}``), ``bag_rate`` (0.01-100, 1 = real time),
``clock_hz`` (0-1000; 0: ``/clock`` only at each pair); camera / video / images: see
above (``config/stereo_mocap.yaml`` lists them with their ranges); all: ``loop`` (bool),
``wait_for_subscribers_s`` (0-3600 s), ``min_image_subscribers``,
``min_camera_info_subscribers`` (0-100), ``wait_for_topics`` (string array, see above),
``start_delay_s`` (0-60 s, after the barrier), ``log_throttle_s`` (s).
"""

import math
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
from rclpy import logging as rclpy_logging
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState, PointCloud2

from stereo_mocap.core.body.joint_angles import JointAngleSolver
from stereo_mocap.core.body.skeleton import DEFAULT_BODY_HEIGHT_M, NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import (
    read_camera_info,
    stereo_camera_infos,
    stereo_rig_from_infos,
)
from stereo_mocap.core.health import WARN, Health, HealthWatch
from stereo_mocap.core.io import capture
from stereo_mocap.core.scene.frame_cache import progress_bar, rendered_frames
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState
from stereo_mocap.nodes.diagnostics import NodeDiagnostics, log_event
from stereo_mocap.nodes.parameters import LogSettings, declare_config
from stereo_mocap.nodes.run import run_node
from stereo_mocap.nodes.stereo_source_settings import (
    DEFAULT_BAG_TOPICS,
    StereoSourceSettings,
)
from stereo_mocap.ros import conversions
from stereo_mocap.ros.bag_io import cdr_with_header_stamp
from stereo_mocap.ros.bag_replay import StereoBagReplay, clock_message

#: The sources whose frames come from files or devices, with camera_info from YAML files.
CAPTURE_SOURCES = ('camera', 'video', 'images')
_SIDES = ('left', 'right')
#: History of the small per-pair topics (camera_info, ground truth). A reliable keep-last
#: writer drops what a slow reader has not acknowledged once its history is full: with 10,
#: a recorder starved on a loaded machine lost 5 of 300 camera_info (its sequence numbers
#: showed the gaps); 100 is 3.3 s at 30 fps, a few kB a message.
SMALL_TOPIC_DEPTH = 100
#: The ground truth's states: every joint TRACKED.
_ALL_TRACKED = np.full(NUM_JOINTS, int(TrackState.TRACKED), dtype=np.uint8)
_WAIT_POLL_S = 0.1
#: ``/clock`` QoS, as ``ros2 bag play`` offers it (rclcpp::ClockQoS); ROS's time source
#: subscribes best effort, keep last 1.
CLOCK_QOS = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.BEST_EFFORT)


def parse_wait_for_topics(entries: list[str] | None) -> list[tuple[str, int, int]]:
    """``wait_for_topics`` entries as (topic, min publishers, min subscribers).

    Args:
        entries: strings ``'<topic> <min publishers> <min subscribers>'`` (None: none).

    Raises:
        StereoMocapError: an entry is not of that form or a count is negative.
    """
    parsed = []
    for entry in entries or []:
        fields = entry.split()
        try:
            topic, publishers, subscribers = fields[0], int(fields[1]), int(fields[2])
            if len(fields) != 3 or publishers < 0 or subscribers < 0:
                raise ValueError
        except (IndexError, ValueError):
            raise StereoMocapError(
                f'wait_for_topics entry {entry!r} is not "<topic> <min publishers> '
                f'<min subscribers>" with counts >= 0, e.g. "/skeleton/points 1 1"') from None
        parsed.append((topic, publishers, subscribers))
    return parsed


def synthetic_scene_config(parameters: dict) -> SceneConfig:
    """The synthetic scene of this node's parameters (``make demo`` renders the same one).

    Args:
        parameters: ``motion``, ``duration_s``, ``fps`` and optionally ``bvh_path``,
            ``body_height_m``, ``seed``, ``noise_sigma``, ``blur_sigma_px`` (the node's
            defaults otherwise).
    """
    render = RenderOptions()
    return SceneConfig(
        motion=parameters['motion'], bvh_path=parameters.get('bvh_path') or None,
        duration_s=float(parameters['duration_s']), fps=float(parameters['fps']),
        body_height_m=float(parameters.get('body_height_m', DEFAULT_BODY_HEIGHT_M)),
        seed=int(parameters.get('seed', SceneConfig.seed)),
        render=RenderOptions(
            noise_sigma=float(parameters.get('noise_sigma', render.noise_sigma)),
            blur_sigma_px=float(parameters.get('blur_sigma_px', render.blur_sigma_px))))


def camera_info_path(url: str) -> str:
    """The file of a camera_info URL, as ``camera_info_manager`` reads them.

    Args:
        url: ``file:///abs/path.yaml``, ``package://<package>/<path in its share folder>``
            or a plain path.

    Raises:
        StereoMocapError: another scheme, or a package that is not installed.
    """
    if url.startswith('file://'):
        return url[len('file://'):]
    if url.startswith('package://'):
        package, _, rest = url[len('package://'):].partition('/')
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )
        try:
            return os.path.join(get_package_share_directory(package), rest)
        except PackageNotFoundError:
            raise StereoMocapError(f'{url}: package {package!r} is not installed (source its '
                                   f'install tree, or give a file:// URL)') from None
    if '://' in url:
        raise StereoMocapError(f'{url}: only file:// and package:// URLs (or a plain path) '
                               f'are supported')
    return url


class StereoSource(Node):
    """Stereo image source node: a synthetic scene, a bag replay, cameras, videos or images.

    Args:
        node_name: the node's name.
        **kwargs: forwarded to ``rclpy.node.Node`` (namespace, parameter_overrides, context).

    Raises:
        rclpy.exceptions.ParameterException: a parameter is out of range or of the wrong type.
        StereoMocapError: an invalid source, motion or scene configuration; in bag mode a
            missing or unreadable bag, a missing topic or a pair without camera_info; for
            camera, video and images missing or invalid camera_info YAMLs, an input that
            cannot be opened, or frames of another size than the YAMLs'.
    """

    def __init__(self, node_name: str = 'stereo_source', **kwargs):
        super().__init__(node_name, **kwargs)
        p = self._declare_parameters()
        self._source = p['source']
        self._bag_mode = p['source'] == 'bag'
        self._loop = bool(p['loop'])
        self._wait_s = float(p['wait_for_subscribers_s'])
        self._start_delay_s = float(p['start_delay_s'])
        self._min_subscribers = (int(p['min_image_subscribers']),
                                 int(p['min_camera_info_subscribers']))
        self._graph_topics = [(self.resolve_topic_name(topic), pubs, subs) for topic, pubs, subs
                              in parse_wait_for_topics(p['wait_for_topics'])]
        self._throttle_s = float(p['log_throttle_s'])

        self._info_pubs = {side: self.create_publisher(
            CameraInfo, f'stereo/{side}/camera_info', QoSProfile(depth=SMALL_TOPIC_DEPTH))
            for side in _SIDES}
        # Bag mode publishes what the bag holds (raw or compressed images), so its image
        # publishers are made once the bag is open.
        self._image_pubs: dict = {}
        if not self._bag_mode:
            self._image_pubs = self._image_publishers(Image)
        # Compressed copies of the images (synthetic, camera, video, images), for a
        # compressed recording or trackers on image_transport:=compressed.
        self._compressed_pubs: dict = {}
        self._compressed_format = p['compressed_format']
        self._jpeg_quality = int(p['jpeg_quality'])
        if p['publish_compressed'] and not self._bag_mode:
            self._compressed_pubs = self._image_publishers(CompressedImage)
        self.frames_published = 0
        self._size_errors = 0
        self._capture = None
        self._frame_timer = None
        if self._bag_mode:
            self._init_bag(p)
        elif self._source in CAPTURE_SOURCES:
            self._init_capture(p)
        else:
            self._init_synthetic(p)

        self._waiting_since = time.monotonic()
        self._matched_at: float | None = None
        # A steady timer: with use_sim_time and no /clock yet, a ROS-time timer never fires.
        self._steady = RosClock(clock_type=ClockType.STEADY_TIME)
        self._wait_timer = self.create_timer(_WAIT_POLL_S, self._wait_for_subscribers,
                                             clock=self._steady)
        self._health = HealthWatch(
            warn_on=('camera.unpaired', 'camera.skipped', 'camera.dropped'),
            error_on=('size_mismatch', 'camera.read_failures'))
        self._diagnostics = NodeDiagnostics(self, self._report)

    def _report(self) -> Health:
        """Counters: pairs published, pairs of the wrong size; the cameras' (source:=camera)."""
        counters = {'pairs_published': self.frames_published,
                    'size_mismatch': self._size_errors}
        if self._capture is not None:
            stats = self._capture.stats()
            counters.update({'camera.pairs': stats.pairs, 'camera.unpaired': stats.unpaired,
                             'camera.skipped': stats.skipped, 'camera.dropped': stats.dropped,
                             'camera.read_failures': sum(stats.read_failures.values())})
        conditions = []
        if self._wait_timer is not None and not self._wait_timer.is_canceled():
            conditions.append((WARN, 'waiting for the start barrier (subscribers and '
                                     'wait_for_topics)'))
        return self._health.report(counters, conditions)

    def _image_publishers(self, msg_type: type) -> dict:
        """Per side, an image publisher (default QoS, overridable).

        ``stereo/<side>/image_raw`` for ``Image``, image_transport's
        ``stereo/<side>/image_raw/compressed`` for ``CompressedImage``.
        """
        suffix = '/compressed' if msg_type is CompressedImage else ''
        overrides = QoSOverridingOptions.with_default_policies()
        return {side: self.create_publisher(
            msg_type, f'stereo/{side}/image_raw{suffix}', QoSProfile(depth=10),
            qos_overriding_options=overrides) for side in _SIDES}

    def _publish_compressed(self, side: str, pixels: np.ndarray, stamp) -> None:
        """The compressed copy of one image, if asked for (``publish_compressed``)."""
        if self._compressed_pubs:
            self._compressed_pubs[side].publish(conversions.array_to_compressed(
                pixels, self._compressed_format, stamp, self._frame_ids[side],
                self._jpeg_quality))

    def _declare_parameters(self) -> dict:
        """Every parameter's value by name (``StereoSourceSettings``, ``log_throttle_s``)."""
        settings = declare_config(self, StereoSourceSettings)
        values = {field.name: getattr(settings, field.name) for field in fields(settings)}
        values['log_throttle_s'] = declare_config(self, LogSettings).log_throttle_s
        return values

    # -- synthetic scene --

    def _init_synthetic(self, p: dict) -> None:
        config = synthetic_scene_config(p)
        self._scene = SyntheticStereoScene(config)
        self._frame_ids = {'left': p['left_frame_id'], 'right': p['right_frame_id']}
        self._world_frame = p['world_frame']
        self._ground_truth = bool(p['publish_ground_truth'])
        deep = QoSProfile(depth=SMALL_TOPIC_DEPTH)
        self._truth_points_pub = self.create_publisher(PointCloud2, 'ground_truth/points', deep)
        self._truth_joints_pub = self.create_publisher(JointState, 'ground_truth/joint_states',
                                                       deep)
        self._camera_infos = dict(zip(_SIDES, stereo_camera_infos(self._scene.rig), strict=True))
        self._encoding = 'mono8'
        self._images: dict[str, Image | None] = dict.fromkeys(_SIDES)
        self._truth_solver = JointAngleSolver(self._scene.skeleton)
        self._start_ns: int | None = None
        self._frames = self._render_ahead(p['prerender_cache_dir']) if p['prerender'] else None
        # Rendered ahead, the true joint angles are solved ahead too (2.3 ms a frame here,
        # which the source would otherwise spend beside the graph at publication).
        self._truth_poses = ([self._truth_pose(frame.truth) for frame in self._frames]
                             if self._frames is not None and self._ground_truth else None)
        self._behind_warned = False
        self.get_logger().info(
            f'synthetic scene: {config.motion if config.bvh_path is None else config.bvh_path}'
            f', {self._scene.num_frames} frames at {config.fps:g} fps'
            f'{" (looping)" if self._loop else ""}')

    def _render_ahead(self, cache_dir: str) -> Sequence:
        """Every frame of the scene: from the scene cache, or rendered now (into it).

        Before the start barrier, so the scene then plays at its rate. An unusable cache
        folder is logged, and the scene rendered into memory instead.
        """
        started = next_report = time.monotonic()

        def report(done: int, total: int) -> None:
            nonlocal next_report
            if time.monotonic() >= next_report or done == total:
                self.get_logger().info(
                    f'rendering the scene ahead {progress_bar(done, total, started)}')
                next_report = time.monotonic() + 2.0

        if cache_dir != 'none':
            try:
                frames, cached = rendered_frames(self._scene, Path(cache_dir) if cache_dir
                                                 else None, progress=report)
            except StereoMocapError as error:
                self.get_logger().warn(f'{error}: rendering the scene into memory instead')
            else:
                self.get_logger().info(
                    f'scene {"read from" if cached else "rendered into"} the cache '
                    f'{frames.entry} ({time.monotonic() - started:.1f} s)')
                return frames
        frames = []
        for index in range(self._scene.num_frames):
            frames.append(self._scene.frame(index))
            report(index + 1, self._scene.num_frames)
        return frames

    def _start_scene(self) -> None:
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
        if self._frames is not None:
            # Rendered ahead: the pair is captured now, as a camera's would be.
            frame = self._frames[index]
            stamp_ns = self.get_clock().now().nanoseconds
        else:
            frame = self._scene.frame(index)
            stamp_ns = self._stamp_ns(number)
            self._check_real_time(number, stamp_ns)
        self._publish_pair(stamp_ns, frame.left_image, frame.right_image)
        if self._ground_truth:
            pose = (self._truth_poses[index] if self._truth_poses is not None
                    else self._truth_pose(frame.truth))
            self._publish_truth(frame.truth, pose, conversions.ns_to_stamp(stamp_ns))

    def _check_real_time(self, number: int, stamp_ns: int) -> None:
        """Say so, once, when rendering on the fly falls behind the scene clock."""
        behind_s = (self.get_clock().now().nanoseconds - stamp_ns) * 1e-9
        if behind_s > 2.0 / self._scene.fps and not self._behind_warned:
            self._behind_warned = True
            self.get_logger().warn(
                f'rendering on the fly is slower than {self._scene.fps:g} fps: frame {number} '
                f'goes out {1000.0 * behind_s:.0f} ms after its stamp, and latency measured '
                f'from these stamps includes that; prerender:=true renders the scene first')

    def _truth_pose(self, truth):
        """The joint angles the solver finds from the true joints, or why it found none."""
        try:
            return self._truth_solver.solve(truth.joints_world, _ALL_TRACKED)
        except StereoMocapError as error:
            return error

    def _publish_truth(self, truth, pose, stamp) -> None:
        nan = np.full(NUM_JOINTS, np.nan)
        self._truth_points_pub.publish(conversions.joints_to_cloud(
            truth.joints_world, _ALL_TRACKED, nan, nan, stamp, self._world_frame))
        if isinstance(pose, StereoMocapError):
            self.get_logger().error(f'ground truth joint states not published: {pose}',
                                    throttle_duration_sec=self._throttle_s)
        else:
            self._truth_joints_pub.publish(conversions.pose_to_joint_state(pose, stamp))

    # -- bag replay --

    def _init_bag(self, p: dict) -> None:
        path = p['bag_path']
        if not path:
            raise StereoMocapError(
                'source:=bag needs the bag to replay: set bag_path:=<rosbag2 folder> (e.g. the '
                '"bag" folder of a make demo run recorded with --record-images)')
        topics = [p[name] for name in DEFAULT_BAG_TOPICS]
        try:
            # raw: the recorded CDR bytes are published as they are, never deserialised.
            self._replay = StereoBagReplay(path, *topics, rate=p['bag_rate'],
                                           loop=self._loop, raw=True)
            self._pairs = iter(self._replay)
            # Reading the first pair now turns a bag without pairs or camera_info into a
            # start-up error instead of a silent replay of nothing.
            self._first_pair = next(self._pairs, None)
        except StereoMocapError as error:
            raise StereoMocapError(f'source:=bag, bag_path:={path}: {error}') from None
        if self._first_pair is None:
            raise StereoMocapError(
                f'source:=bag, bag_path:={path}: no stereo pair (left and right images with '
                f'equal stamps) on {topics[:2]}; {self._replay.summary()}; check '
                f'bag_left_image_topic and bag_right_image_topic')
        # The images go out as the bag holds them: raw on image_raw, compressed on
        # image_raw/compressed (image_transport's names), their CDR bytes unchanged.
        compressed = self._replay.image_type == 'sensor_msgs/msg/CompressedImage'
        self._image_pubs = self._image_publishers(CompressedImage if compressed else Image)
        self._clock_period_s = 1.0 / p['clock_hz'] if p['clock_hz'] > 0 else math.inf
        self._clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        self._publishers_in_order = (self._image_pubs['left'], self._info_pubs['left'],
                                     self._image_pubs['right'], self._info_pubs['right'])
        self._last_clock_ns = 0
        self._stop = threading.Event()
        self._replay_thread: threading.Thread | None = None
        self.replay_cpu_s = 0.0
        self.get_logger().info(
            f'bag replay: {path} ({", ".join(topics)}; images '
            f'{"compressed" if compressed else "raw"}, published on '
            f'{self._image_pubs["left"].topic_name}, ...) at rate {p["bag_rate"]:g}'
            f'{" (looping)" if self._loop else ""}')

    def _publish_clock(self, time_ns: int) -> None:
        """Publish ``/clock``, never going back (a late pair's stamp may lie behind it)."""
        if time_ns > self._last_clock_ns:
            self._last_clock_ns = time_ns
            self._clock_pub.publish(clock_message(time_ns))

    def _start_replay(self) -> None:
        self.get_logger().info('starting the replay')
        self._replay_thread = threading.Thread(target=self._run_replay, name='bag_replay',
                                               daemon=True)
        self._replay_thread.start()

    def _run_replay(self) -> None:
        """Publish the pairs on their schedule, and /clock between them (its own thread).

        A thread sleeping until the next due time keeps the schedule to a fraction of a
        millisecond and costs nothing while it sleeps; an executor timer would wake the
        executor at a fixed period and add its dispatch cost to every pair.
        """
        cpu_start, process_start = time.thread_time(), time.process_time()
        start = time.monotonic()
        next_clock = start
        pair = self._first_pair
        try:
            while pair is not None:
                due = start + pair.due_s
                while (now := time.monotonic()) < due:
                    if now >= next_clock:
                        self._publish_clock(self._replay.clock_at(now - start))
                        next_clock = max(next_clock + self._clock_period_s, now)
                    if self._stop.wait(min(due, next_clock) - now):
                        return
                if self._stop.is_set():
                    return
                self._publish_clock(pair.clock_ns)
                messages = (pair.left, pair.left_info, pair.right, pair.right_info)
                if pair.loop:
                    # Later passes are stamped on the replay clock, so stamps keep growing
                    # like /clock (the triangulator's motion model needs time to run forward).
                    messages = [cdr_with_header_stamp(data, pair.clock_ns) for data in messages]
                # Each image, then its camera_info, as the synthetic source: with camera_info
                # first, a recorder alongside the graph kept only the first camera_info of
                # each side (1 of 20 in test_demo_replays_a_bag_through_the_graph; cause in
                # the middleware not found); the nodes hold early frames for it anyway.
                for publisher, data in zip(self._publishers_in_order, messages, strict=True):
                    publisher.publish(data)
                self.frames_published += 1
                pair = next(self._pairs, None)
        except StereoMocapError as error:
            self.get_logger().error(f'bag replay stopped after {self.frames_published} pairs: '
                                    f'{error}')
            return
        except Exception:  # the context was shut down while publishing (Ctrl-C)
            if self._stop.is_set() or not self.context.ok():
                return
            raise
        self.replay_cpu_s = time.thread_time() - cpu_start
        process_cpu_s = time.process_time() - process_start
        count = max(self.frames_published, 1)
        self.get_logger().info(
            f'replay finished: {self.frames_published} stereo pairs published in '
            f'{time.monotonic() - start:.2f} s ({self._replay.summary()}); source CPU per '
            f'pair: {self.replay_cpu_s / count * 1e3:.3f} ms replay thread, '
            f'{process_cpu_s / count * 1e3:.3f} ms whole process (pid {os.getpid()})')


    # -- camera, video and images --

    def _init_capture(self, p: dict) -> None:
        source = self._source
        self._frame_ids = {'left': p['left_frame_id'], 'right': p['right_frame_id']}
        self._encoding = 'bgr8' if p['colour'] else 'mono8'
        self._camera_infos = self._read_camera_infos(p)
        self._stop = threading.Event()
        self._replay_thread: threading.Thread | None = None
        self._images: dict[str, Image | None] = dict.fromkeys(_SIDES)
        self._playback = None
        self._readers = []
        side_by_side = bool(p['side_by_side'])
        try:
            if source == 'camera':
                first = self._init_camera(p, side_by_side)
            else:
                first = self._init_playback(p, side_by_side)
        except StereoMocapError as error:
            self._close_capture()
            raise StereoMocapError(f'source:={source}: {error}') from None
        # The calibration is only right for the image size it was made at.
        for side, image in zip(_SIDES, first, strict=True):
            size, info = capture.image_size(image), self._camera_infos[side].camera
            if size != info.size:
                self._close_capture()
                raise StereoMocapError(
                    f'source:={source}: the {side} frames are {size[0]}x{size[1]} but '
                    f'{p[f"{side}_camera_info_url"]} is for {info.width}x{info.height}: give '
                    f'the calibration made with this camera at this resolution'
                    f'{" (camera_width, camera_height)" if source == "camera" else ""}')

    def _read_camera_infos(self, p: dict) -> dict:
        urls = {side: p[f'{side}_camera_info_url'] for side in _SIDES}
        if not all(urls.values()):
            raise StereoMocapError(
                f'source:={self._source} needs the cameras\' calibration: set '
                f'left_camera_info_url:=file:///abs/left.yaml and right_camera_info_url:='
                f'file:///abs/right.yaml (make calibrate writes them; '
                f'config/calibration/synthetic_*.yaml are the synthetic rig\'s)')
        paths = {side: camera_info_path(url) for side, url in urls.items()}
        try:
            infos = {side: read_camera_info(path) for side, path in paths.items()}
            # The pair must make a rig: the triangulator would refuse it later, frame by frame.
            stereo_rig_from_infos(infos['left'], infos['right'], paths['left'], paths['right'])
        except StereoMocapError as error:
            raise StereoMocapError(f'source:={self._source}: {error} (left_camera_info_url, '
                                   f'right_camera_info_url; make calibrate writes them)') from None
        return infos

    def _init_camera(self, p: dict, side_by_side: bool) -> tuple:
        settings = capture.DeviceSettings(
            width=p['camera_width'], height=p['camera_height'], fps=p['camera_fps'],
            exposure=p['camera_exposure'], gain=p['camera_gain'], fourcc=p['camera_fourcc'])
        inputs = ({'side-by-side camera': 'camera_left_device'} if side_by_side else
                  {'left camera': 'camera_left_device', 'right camera': 'camera_right_device'})
        devices = [p[parameter] for parameter in inputs.values()]
        for (name, parameter), device in zip(inputs.items(), devices, strict=True):
            self._readers.append(capture.VideoCaptureReader(
                capture.parse_device(device), settings, f'{name} ({parameter})'))
            if self._readers[-1].refused:
                self.get_logger().warn(f'{name} {device!r}: the backend refused '
                                       f'{", ".join(self._readers[-1].refused)}')
        # One frame each now: a camera that opens but gives nothing, or frames of the wrong
        # size, is a start-up error instead of a silent source of nothing.
        first = []
        for reader in self._readers:
            image = reader.read()
            if image is None:
                raise StereoMocapError(f'{reader.what} {reader.source!r}: opened but gave no '
                                       f'frame')
            image = capture.to_output(image, p['colour'])
            first.extend(capture.split_side_by_side(image) if side_by_side else (image,))
        fps = p['camera_fps'] or self._readers[0].fps or 30.0
        tolerance_ns = (round(p['pair_tolerance_s'] * 1e9) if p['pair_tolerance_s'] > 0
                        else capture.tolerance_for_fps(fps))
        self._capture = capture.LiveStereoCapture(
            *self._readers, config=capture.LiveCaptureConfig(tolerance_ns=tolerance_ns),
            colour=bool(p['colour']), pace_fps=p['camera_fps'])
        self.get_logger().info(
            f'camera source: {" + ".join(repr(d) for d in devices)}'
            f'{" (side by side)" if side_by_side else ""}, {fps:g} fps, paired within '
            f'{tolerance_ns * 1e-6:.1f} ms, {self._encoding}')
        return tuple(first)

    def _init_playback(self, p: dict, side_by_side: bool) -> tuple:
        config = capture.PlaybackConfig(
            right_offset_frames=p['video_right_offset_frames'] if self._source == 'video'
            else 0, start_s=p['start_s'], end_s=p['end_s'], loop=self._loop)
        video = self._source == 'video'
        prefix, what = ('video_', 'video file') if video else ('images_', 'folder or pattern')
        names = {'left': f'{prefix}left{"_path" if video else ""}',
                 'right': f'{prefix}right{"_path" if video else ""}'}
        if side_by_side:
            names = {'side-by-side': names['left']}
        for side, name in names.items():
            if not p[name]:
                also = ' (or side_by_side:=true with one input)' if side == 'right' else ''
                raise StereoMocapError(f'set {name}:=<{what}>{also}')
        for side, name in names.items():
            try:
                if video:
                    self._readers.append(capture.VideoCaptureReader(
                        p[name], what=f'{side} video'))
                else:
                    self._readers.append(capture.ImageFilesReader(p[name], p['fps'], side))
            except StereoMocapError as error:
                raise StereoMocapError(f'{name}: {error}') from None
        inputs = ', '.join(p[name] for name in names.values())
        if len(self._readers) == 2 and self._source == 'images':
            counts = [reader.frame_count for reader in self._readers]
            if counts[0] != counts[1]:
                raise StereoMocapError(
                    f'{counts[0]} left images ({p["images_left"]}) but {counts[1]} right '
                    f'images ({p["images_right"]}): the folders must hold the same pairs, '
                    f'matched in sorted order')
        fps = p['fps'] if self._source == 'images' else None
        self._playback = capture.PlaybackPairs(*self._readers, fps=fps, config=config,
                                               colour=bool(p['colour']))
        self._rate = float(p['rate'])
        self._frames = iter(self._playback)
        # The first pair now: an input that gives no frame fails at start-up.
        self._first_frame = next(self._frames, None)
        if self._first_frame is None:
            raise StereoMocapError(f'{inputs}: no frame could be read')
        playback = self._playback
        last = playback.stop - 1 if playback.stop != math.inf else 'the end'
        offset = f', right offset {playback.offset} frames' if playback.offset else ''
        self.get_logger().info(
            f'{self._source} source: {inputs}, left frames {playback.first} to {last} at '
            f'{playback.fps:g} fps, rate {self._rate:g}{offset}'
            f'{" (looping)" if self._loop else ""}, {self._encoding}')
        return self._first_frame.left, self._first_frame.right

    def _start_capture(self) -> None:
        target = self._run_camera if self._source == 'camera' else self._run_playback
        self.get_logger().info(f'starting the {self._source} source')
        self._replay_thread = threading.Thread(target=target, name=f'{self._source}_source',
                                               daemon=True)
        self._replay_thread.start()

    def _publish_pair(self, stamp_ns: int, left: np.ndarray, right: np.ndarray) -> None:
        """Publish one pair: per side the image, then its camera_info (as the bag replay).

        With camera_info first, a recorder beside the graph kept only the first camera_info
        of each side (the bag replay's 1 of 20); the nodes hold early frames for it anyway.
        """
        stamp = conversions.ns_to_stamp(stamp_ns)
        pixels = {'left': left, 'right': right}
        for side in _SIDES:
            if capture.image_size(pixels[side]) != self._camera_infos[side].camera.size:
                self._size_errors += 1
                info = self._camera_infos[side].camera
                log_event(self.get_logger(), 'error',
                          f'{side} frame of {pixels[side].shape[1]}x{pixels[side].shape[0]} '
                          f'does not match its camera_info ({info.width}x{info.height}): pair '
                          f'dropped ({self._size_errors} so far)', self._size_errors == 1,
                          self._throttle_s)
                return
        for side in _SIDES:
            # Reusing the previous message's buffer is safe: publish() serialises at once.
            self._images[side] = conversions.array_to_image(
                pixels[side], self._encoding, stamp, self._frame_ids[side],
                out=self._images[side])
            self._image_pubs[side].publish(self._images[side])
            self._publish_compressed(side, pixels[side], stamp)
            self._info_pubs[side].publish(conversions.camera_info_to_msg(
                self._camera_infos[side], stamp, self._frame_ids[side]))
        self.frames_published += 1

    def _run_playback(self) -> None:
        """Publish the recordings' pairs at their fps times ``rate`` (its own thread).

        Stamps: the node clock at the start plus ``number / fps`` (the pair count, across
        loops), so they stay on the frame grid however late a decode is, and keep growing.
        """
        origin_ns = self.get_clock().now().nanoseconds
        start = time.monotonic()
        frame = self._first_frame
        try:
            while frame is not None:
                due = start + frame.stamp_offset_ns * 1e-9 / self._rate
                if self._stop.wait(max(0.0, due - time.monotonic())):
                    return
                self._publish_pair(origin_ns + frame.stamp_offset_ns, frame.left, frame.right)
                frame = next(self._frames, None)
        except StereoMocapError as error:
            self.get_logger().error(f'{self._source} source stopped after '
                                    f'{self.frames_published} pairs: {error}')
            return
        except Exception:  # the context was shut down while publishing (Ctrl-C)
            if self._stop.is_set() or not self.context.ok():
                return
            raise
        self.get_logger().info(
            f'{self._source} finished: {self.frames_published} stereo pairs published in '
            f'{time.monotonic() - start:.2f} s')

    def _run_camera(self) -> None:
        """Take the capture's pairs and publish them, logging its counts (its own thread)."""
        self._capture.start()
        last = None
        try:
            while not self._stop.is_set():
                pair = self._capture.get(timeout_s=0.25)
                if pair is not None:
                    self._publish_pair(pair.stamp_ns, pair.left, pair.right)
                elif self._capture.ended:
                    break
                stats = self._capture.stats()
                losses = (stats.unpaired, stats.skipped, stats.dropped, stats.read_failures)
                if losses != last and last is not None:
                    self.get_logger().warn(f'camera: {stats.summary()}',
                                           throttle_duration_sec=self._throttle_s)
                last = losses
        except Exception:  # the context was shut down while publishing (Ctrl-C)
            if self._stop.is_set() or not self.context.ok():
                return
            raise
        for error in self._capture.errors:
            self.get_logger().error(f'camera stream ended: {error}')
        self.get_logger().info(f'camera finished: {self.frames_published} stereo pairs '
                               f'published; {self._capture.stats().summary()}')

    def _close_capture(self) -> None:
        if self._capture is not None:
            self._capture.stop()
            # Not the node's logger: at shutdown its context is gone (see CallbackCpu.log).
            get_logger(f'{self.get_logger().name}.camera').info(
                f'camera stopped: {self._capture.stats().summary()}')
            self._capture = None
        for reader in self._readers:
            reader.release()

    # -- start barrier --

    def _unmatched_topics(self) -> list[str]:
        missing = []
        for side, pub in self._image_pubs.items():
            # A tracker may take either transport of a side's images: both count.
            pubs = [pub] + ([self._compressed_pubs[side]] if self._compressed_pubs else [])
            have = sum(p.get_subscription_count() for p in pubs)
            if have < self._min_subscribers[0]:
                missing.append(f'{" + ".join(p.topic_name for p in pubs)} ({have} of '
                               f'{self._min_subscribers[0]} subscribers)')
        missing += [f'{pub.topic_name} ({pub.get_subscription_count()} of '
                    f'{self._min_subscribers[1]} subscribers)' for pub in self._info_pubs.values()
                    if pub.get_subscription_count() < self._min_subscribers[1]]
        for topic, publishers, subscribers in self._graph_topics:
            have = (self.count_publishers(topic), self.count_subscribers(topic))
            if have[0] < publishers or have[1] < subscribers:
                missing.append(f'{topic} ({have[0]} of {publishers} publishers, {have[1]} of '
                               f'{subscribers} subscribers)')
        return missing

    def _wait_for_subscribers(self) -> None:
        if self._bag_mode:
            # Sim-time nodes get the replay's start time at once, not 0 until the first pair.
            self._publish_clock(self._first_pair.clock_ns)
        missing = self._unmatched_topics()
        waited = time.monotonic() - self._waiting_since
        if missing and waited < self._wait_s:
            self.get_logger().info(
                f'waiting for {", ".join(missing)} before starting '
                f'({waited:.0f} s of {self._wait_s:g} s)',
                throttle_duration_sec=self._throttle_s)
            return
        if missing:
            self.get_logger().warn(
                f'still missing {", ".join(missing)} after {self._wait_s:g} s: starting '
                'anyway')
        elif self._matched_at is None:
            self._matched_at = time.monotonic()
            self.get_logger().info(
                f'start barrier met after {self._matched_at - self._waiting_since:.2f} s '
                f'({4 + len(self._graph_topics)} topics); starting in {self._start_delay_s:g} s')
        if not missing and time.monotonic() - self._matched_at < self._start_delay_s:
            return
        self._wait_timer.cancel()
        if self._bag_mode:
            self._start_replay()
        elif self._source in CAPTURE_SOURCES:
            self._start_capture()
        else:
            self._start_scene()

    def stop_publishing(self) -> None:
        """Stop the replay or capture thread (if any); ``run_node`` calls it first at a stop.

        So nothing more is published while the subscribers acknowledge the last pairs.
        """
        if self._bag_mode or self._source in CAPTURE_SOURCES:
            self._stop.set()
            if self._replay_thread is not None:
                self._replay_thread.join(timeout=5.0)
        elif self._frame_timer is not None:
            self._frame_timer.cancel()

    def destroy_node(self) -> None:
        """Stop the replay or capture thread (if any), then destroy the node."""
        self.stop_publishing()
        if self._source in CAPTURE_SOURCES:
            self._close_capture()
        # The count a recorder is checked against (``make demo``); not the node's own
        # logger: at shutdown its context may be gone.
        rclpy_logging.get_logger(f'{self.get_logger().name}.summary').info(
            f'{self.frames_published} stereo pairs published')
        self._diagnostics.log_summary()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the node until shut down (Ctrl-C or an external shutdown); 1 on bad parameters."""
    return run_node(StereoSource, 'stereo_source', args)

if __name__ == '__main__':
    sys.exit(main())
