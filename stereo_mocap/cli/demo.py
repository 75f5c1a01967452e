"""`make demo`: the live node graph on the built-in synthetic stereo scene.

Starts ``stereo_source`` (synthetic), two ``lk_tracker`` processes, the ``triangulator``, the
``skeleton_solver`` and a ``recorder`` as separate processes over DDS (``ros/graph.py``
describes the graph), watches ``/skeleton/joint_states`` and ``/skeleton/points`` against
``/ground_truth/points``, and prints a live one-line status: frame rate, latency from capture
stamp to reception, joints tracked / predicted / lost, and the position error against the
ground truth. It stops at the scene's end or on Ctrl-C (every process ended, the bag closed),
then prints a summary and where the bag and the logs are.

The scene is rendered ahead, with a progress bar, into the scene cache
(``core/scene/frame_cache.py``; ``--cache``), before the graph starts; the source reads it
from there and stamps each pair when it publishes it, so the scene holds real time and the
latency is the graph's. At the end each recorded topic's count in the bag is checked against
what was sent, and a short topic is named with its cause (the recorder's publication
sequence numbers: published before it was matched, lost in between; or sent after its last
message received; or the recorder stopped at a full disk); a short topic, a Python traceback
in any node's log, or a node exiting non-zero (printed with its first ERROR line) fails the
run (exit 1). ``run()`` returns all of it as a ``DemoRun`` (``make bench-demo-loop``).

``--record-images`` also records the raw image topics (about 18 MB/s at 30 fps);
``--record-images=jpeg`` (or ``png``) makes the source publish compressed copies on
``/stereo/{left,right}/image_raw/compressed`` too and records those instead (about 0.5 MB/s
for the default scene, either codec; the README has the figures).

With ``--bag PATH`` the source replays a recorded bag instead (``stereo_source source:=bag``,
e.g. the bag of an earlier ``--record-images`` run): the same graph, status and recording,
with the latency measured from the pair's camera_info reaching this process (the recorded
stamps are hours old), and the error against ground truth left out (the replay publishes
none). A bag whose images are compressed (``/stereo/{left,right}/image_raw/compressed``, as
``--record-images=jpeg`` records them) is replayed on the compressed topics, and the trackers
run with ``image_transport:=compressed``.

With ``--video LEFT RIGHT --calibration DIR`` the source plays two video files
(``stereo_source source:=video``, camera_info from ``DIR/left.yaml`` and ``DIR/right.yaml``,
what ``make calibrate`` writes), the graph runs on them as on a camera's, and the demo stops
at the videos' end. ``--world FILE`` gives the triangulator the rig's world pose (the
``world.yaml`` of ``make calibrate ARGS="--world ..."``); without it the world is derived from
the person's start pose, except for the synthetic scene, whose rig's pose is passed.
"""

import argparse
import os
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from stereo_mocap.cli.progress_line import ProgressLine
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState
from stereo_mocap.ros.graph import (
    GraphProcesses,
    local_ros_environment,
    logged_losses,
    pick_domain_id,
    stereo_graph,
    use_graph_dds_profile,
)

RECORDED_TOPICS = ('/stereo/left/camera_info', '/stereo/right/camera_info',
                   '/skeleton/joint_states', '/skeleton/root_pose', '/skeleton/points',
                   '/ground_truth/points', '/ground_truth/joint_states')
IMAGE_TOPICS = ('/stereo/left/image_raw', '/stereo/right/image_raw')
COMPRESSED_IMAGE_TOPICS = tuple(f'{topic}/compressed' for topic in IMAGE_TOPICS)
#: ``--record-images`` values: raw images, or compressed copies in one of these codecs.
RECORD_IMAGES = ('raw', 'jpeg', 'png')
STARTUP_TIMEOUT_S = 60.0
#: Between stopping the source, the rest of the graph and the recorder, s.
STOP_SETTLE_S = 0.3
#: Longest scene the synthetic source renders ahead (0.6 MB a pair in the scene cache: 30 s
#: at 30 fps, 550 MB); a longer one renders on the fly, and the source says when that falls
#: behind real time.
PRERENDER_MAX_FRAMES = 900
#: The source rendering ahead itself (no usable cache) adds up to this much to the wait for
#: the first joint states, s per frame.
PRERENDER_S_PER_FRAME = 0.1
IDLE_END_S = 3.0
#: What a node's log holds when Python printed an uncaught exception.
_TRACEBACK = 'Traceback (most recent call last)'


class _Watcher:
    """A node in this process that measures what the graph delivers."""

    def __init__(self, context, latency_from_camera_info: bool = False):
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, JointState, PointCloud2

        self.node = Node('stereo_mocap_demo_watcher', context=context)
        #: Receive time (ns) of a pair's first camera_info per stamp, when latency is taken from
        #: it (a replayed bag keeps its recorded stamps, so the capture stamp is no reference).
        self.info_received: dict[int, int] | None = {} if latency_from_camera_info else None
        self.joint_states = 0
        self.latencies_ms: list[float] = []
        self.truth: dict[int, np.ndarray] = {}
        self.errors_mm: list[float] = []
        self.states = np.zeros(3)
        self.last_receive = None
        self.first_receive = None
        self.node.create_subscription(JointState, '/skeleton/joint_states', self._on_joints, 50)
        self.node.create_subscription(PointCloud2, '/skeleton/points', self._on_points, 50)
        self.node.create_subscription(PointCloud2, '/ground_truth/points', self._on_truth, 50)
        if self.info_received is not None:
            for side in ('left', 'right'):   # both: the source's barrier counts each topic
                self.node.create_subscription(CameraInfo, f'/stereo/{side}/camera_info',
                                              self._on_camera_info, qos_profile_sensor_data)

    def _on_camera_info(self, msg) -> None:
        from stereo_mocap.ros.conversions import stamp_to_ns

        self.info_received.setdefault(stamp_to_ns(msg.header.stamp), time.time_ns())
        if len(self.info_received) > 300:
            self.info_received.pop(next(iter(self.info_received)))

    def _on_joints(self, msg) -> None:
        from stereo_mocap.ros.conversions import stamp_to_ns

        now = time.time_ns()
        self.joint_states += 1
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if self.info_received is None:
            self.latencies_ms.append((now - stamp_ns) / 1e6)
        elif stamp_ns in self.info_received:
            self.latencies_ms.append((now - self.info_received[stamp_ns]) / 1e6)
        self.first_receive = self.first_receive or time.monotonic()
        self.last_receive = time.monotonic()

    def _on_truth(self, msg) -> None:
        from stereo_mocap.ros.conversions import cloud_to_joints, stamp_to_ns

        self.truth[stamp_to_ns(msg.header.stamp)] = cloud_to_joints(msg).points
        if len(self.truth) > 300:
            self.truth.pop(next(iter(self.truth)))

    def _on_points(self, msg) -> None:
        from stereo_mocap.ros.conversions import cloud_to_joints, stamp_to_ns

        joints = cloud_to_joints(msg)
        for k, state in enumerate((TrackState.TRACKED, TrackState.PREDICTED, TrackState.LOST)):
            self.states[k] += np.count_nonzero(joints.states == state)
        truth = self.truth.get(stamp_to_ns(msg.header.stamp))
        if truth is not None:
            error = np.linalg.norm(joints.points - truth, axis=1)
            self.errors_mm.extend((1000.0 * error[np.isfinite(error)]).tolist())

    def rate(self) -> float:
        """Joint states a second between the first and the last received (0 before two)."""
        if self.first_receive and self.last_receive and self.joint_states > 1:
            return (self.joint_states - 1) / max(self.last_receive - self.first_receive, 1e-9)
        return 0.0

    def status(self) -> str:
        rate = self.rate()
        recent = self.latencies_ms[-30:]
        shares = 100.0 * self.states / max(self.states.sum(), 1.0)
        error = np.mean(self.errors_mm[-480:]) if self.errors_mm else float('nan')
        return (f'{self.joint_states:5d} joint states  {rate:5.1f} fps  latency '
                f'{np.median(recent) if recent else float("nan"):6.1f} ms  tracked '
                f'{shares[0]:5.1f}% predicted {shares[1]:4.1f}% lost {shares[2]:4.1f}%  '
                f'error {error:6.1f} mm')


def _bag_topics(path: Path) -> dict:
    """``stereo_source``'s ``bag_*_topic`` parameters for a bag this demo recorded.

    The default (raw image) topics, or the compressed ones when the bag holds only those
    (``--record-images=jpeg``).

    Raises:
        StereoMocapError: the bag cannot be read.
    """
    from stereo_mocap.nodes.stereo_source import DEFAULT_BAG_TOPICS
    from stereo_mocap.ros.bag_io import BagReader

    topics = dict(DEFAULT_BAG_TOPICS)
    with BagReader(path) as reader:
        in_bag = reader.topics()
    if IMAGE_TOPICS[0] not in in_bag and COMPRESSED_IMAGE_TOPICS[0] in in_bag:
        topics['bag_left_image_topic'], topics['bag_right_image_topic'] = \
            COMPRESSED_IMAGE_TOPICS
    return topics


def _pairs_in_bag(path: Path, topics: dict) -> int:
    """How many stereo pairs ``stereo_source`` will replay from the bag (``topics``).

    Raises:
        StereoMocapError: the bag cannot be read, lacks a topic, or holds no pair.
    """
    from stereo_mocap.nodes.stereo_source import DEFAULT_BAG_TOPICS
    from stereo_mocap.ros.bag_replay import StereoBagReplay

    replay = StereoBagReplay(path, *(topics[name] for name in DEFAULT_BAG_TOPICS), raw=True)
    count = sum(1 for _ in replay)
    if not count:
        raise StereoMocapError(f'no stereo pair in the bag: {replay.summary()}')
    return count


def _parse_args(argv):
    parser = argparse.ArgumentParser(
        prog='stereo_mocap demo',
        description='Run the live node graph on the built-in synthetic stereo scene.')
    parser.add_argument('--motion', default='walk',
                        help='walk, walk_across, arm_wave, turn, squat_jump (default walk)')
    parser.add_argument('--duration', type=float, default=10.0, help='seconds (default 10)')
    parser.add_argument('--fps', type=float, default=30.0)
    parser.add_argument('--noise', type=float, default=0.0, help='pixel noise sigma')
    parser.add_argument('--blur', type=float, default=0.0, help='Gaussian blur sigma, px')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--record-images', nargs='?', const='raw', default=None,
                        choices=RECORD_IMAGES,
                        help='also record the images: raw (the default; about 18 MB a second) '
                             'or compressed, jpeg or png (about 0.5 MB a second for the '
                             'default scene; --record-images=jpeg)')
    parser.add_argument('--bag', type=Path, default=None,
                        help='replay this rosbag2 folder (its stereo images and camera_info) '
                             'instead of the synthetic scene')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='with --bag or --video: speed factor (default 1.0, real time)')
    parser.add_argument('--video', nargs=2, type=Path, default=None, metavar=('LEFT', 'RIGHT'),
                        help='play these two video files (with --calibration) instead of the '
                             'synthetic scene')
    parser.add_argument('--calibration', type=Path, default=None,
                        help='with --video: the folder with the rig\'s left.yaml and '
                             'right.yaml (make calibrate writes them)')
    parser.add_argument('--world', type=Path, default=None,
                        help='the triangulator\'s world pose params file (make calibrate '
                             'ARGS="--world ..." writes world.yaml); default: derived from '
                             'the person (the synthetic scene: its rig\'s)')
    parser.add_argument('--out', type=Path, default=Path('runs'),
                        help='parent folder of the run folder (default runs/)')
    parser.add_argument('--cache', default='',
                        help='scene cache folder for the rendered-ahead scene (default '
                             '$STEREO_MOCAP_CACHE_DIR or ~/.cache/stereo_mocap/scenes; '
                             '"none": render into the source\'s memory every run)')
    args = parser.parse_args(argv)
    if (args.video is None) != (args.calibration is None):
        parser.error('--video and --calibration go together')
    if args.video is not None and args.bag is not None:
        parser.error('give --video or --bag, not both')
    return args


def _video_source(args) -> tuple[dict, int]:
    """``stereo_source`` parameters for ``--video`` and the pairs it will play.

    Raises:
        StereoMocapError: a video or a calibration YAML is missing or unreadable.
    """
    import cv2

    parameters = {'source': 'video', 'rate': args.rate}
    counts = []
    for side, video in zip(('left', 'right'), args.video, strict=True):
        capture = cv2.VideoCapture(str(video))
        opened = capture.isOpened()
        counts.append(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        capture.release()
        if not opened:
            raise StereoMocapError(f'{side} video {video}: cannot be opened')
        info = args.calibration / f'{side}.yaml'
        if not info.is_file():
            raise StereoMocapError(f'--calibration {args.calibration}: no {side}.yaml (make '
                                   f'calibrate writes left.yaml and right.yaml)')
        parameters[f'video_{side}_path'] = str(video.resolve())
        parameters[f'{side}_camera_info_url'] = f'file://{info.resolve()}'
    return parameters, min(counts)


@dataclass
class DemoRun:
    """What one demo run delivered and recorded (``make bench-demo-loop`` collects these).

    Attributes:
        code: the demo's exit status (0: every check passed).
        run_dir: the run's folder (bag, logs).
        expected_frames: the pairs the source was to publish.
        joint_states: joint states this process received.
        latency_ms: (p50, p95) from capture stamp (or camera_info) to joint state, ms.
        fps: joint states a second while they arrived.
        recorded: topic -> (messages in the bag, messages sent; None when unknown).
        shortfalls: topic -> why it is short (every short topic has one).
        tracebacks: labels of the nodes whose log holds a Python traceback.
        losses: what the nodes logged as lost inside the graph (``ros.graph.LOSS_PATTERNS``).
        exit_codes: each node's exit code (None: killed after the stop timeout).
        interrupted: stopped by Ctrl-C.
    """

    code: int
    run_dir: Path
    expected_frames: int
    joint_states: int = 0
    latency_ms: tuple[float, float] = (float('nan'), float('nan'))
    fps: float = 0.0
    recorded: dict = field(default_factory=dict)
    shortfalls: dict = field(default_factory=dict)
    tracebacks: list = field(default_factory=list)
    losses: str = ''
    exit_codes: dict = field(default_factory=dict)
    interrupted: bool = False


def main(argv=None) -> int:
    """Entry point (also the ``demo`` console script)."""
    return run(_parse_args(sys.argv[1:] if argv is None else argv)).code


def _render_scene_ahead(source_parameters: dict, cache: str) -> None:
    """Render the source's scene into the scene cache now, with a progress bar.

    The source then reads it from the cache (``prerender_cache_dir``) and starts at once;
    a scene rendered in an earlier run is not rendered again.

    Raises:
        StereoMocapError: the scene cannot be built or the cache not written.
    """
    from stereo_mocap.core.scene.frame_cache import progress_bar, rendered_frames
    from stereo_mocap.core.scene.synthetic import SyntheticStereoScene
    from stereo_mocap.nodes.stereo_source import synthetic_scene_config

    scene = SyntheticStereoScene(synthetic_scene_config(source_parameters))
    started = time.monotonic()
    line = ProgressLine()

    def show(done: int, total: int) -> None:
        line.update(f'Rendering the scene ahead {progress_bar(done, total, started)}')

    try:
        frames, cached = rendered_frames(scene, Path(cache) if cache else None, progress=show)
    finally:
        line.finish()
    print(('Scene read from the cache ' if cached else 'Scene cached in ')
          + f'{frames.entry} ({len(frames)} frames, {time.monotonic() - started:.1f} s)')


def run(args) -> DemoRun:
    """Run the demo once (see the module docstring); prints as it goes."""
    import rclpy
    import rclpy.executors
    import rclpy.signals

    tracker_parameters = {}
    if args.world is not None and not args.world.is_file():
        print(f'--world {args.world}: no such file (make calibrate ARGS="--world ..." writes '
              f'world.yaml)', file=sys.stderr)
        return DemoRun(2, args.world, 0)
    if args.video is not None:
        try:
            source_parameters, expected_frames = _video_source(args)
        except StereoMocapError as error:
            print(f'--video: {error}', file=sys.stderr)
            return DemoRun(2, args.video[0], 0)
        name = f'video-{args.video[0].stem}'
    elif args.bag is not None:
        try:
            bag_topics = _bag_topics(args.bag)
            expected_frames = _pairs_in_bag(args.bag, bag_topics)
        except StereoMocapError as error:
            print(f'--bag {args.bag}: {error}', file=sys.stderr)
            return DemoRun(2, args.bag, 0)
        name = f'replay-{args.bag.resolve().name}'
        source_parameters = {'source': 'bag', 'bag_path': str(args.bag.resolve()),
                             'bag_rate': args.rate, **bag_topics}
        if bag_topics['bag_left_image_topic'] in COMPRESSED_IMAGE_TOPICS:
            tracker_parameters['image_transport'] = 'compressed'
    else:
        expected_frames = int(np.ceil(args.duration * args.fps - 1e-9))
        name = f'live-{args.motion}'
        # Rendered ahead, so the scene holds real time and the latency is the graph's (on
        # the fly, 2 cores rendered 20 of the 30 frames a second and the demo reported the
        # source's backlog, seconds, as latency).
        source_parameters = {'motion': args.motion, 'duration_s': args.duration,
                             'fps': args.fps, 'noise_sigma': args.noise,
                             'blur_sigma_px': args.blur, 'seed': args.seed,
                             'prerender': bool(expected_frames <= PRERENDER_MAX_FRAMES),
                             'prerender_cache_dir': args.cache}
        if source_parameters['prerender'] and args.cache != 'none':
            try:
                _render_scene_ahead(source_parameters, args.cache)
            except StereoMocapError as error:   # the source renders into memory instead
                print(f'Scene cache: {error}')
    run_dir = (args.out / f'{datetime.now():%Y%m%d-%H%M%S}-{name}').resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    images = ()
    if args.record_images == 'raw':
        images = IMAGE_TOPICS
    elif args.record_images:
        images = COMPRESSED_IMAGE_TOPICS
        if args.bag is None:   # a bag's images are replayed as they are
            source_parameters.update(publish_compressed=True,
                                     compressed_format=args.record_images)
        elif 'image_transport' not in tracker_parameters:
            images = IMAGE_TOPICS   # a raw bag replayed: there are no compressed topics
    topics = RECORDED_TOPICS + images
    if args.bag is not None:   # a replay publishes no ground truth
        topics = tuple(topic for topic in topics if not topic.startswith('/ground_truth/'))
    if args.video is not None:   # no ground truth but the synthetic scene's
        topics = tuple(topic for topic in topics if not topic.startswith('/ground_truth/'))
    specs = stereo_graph(source_parameters=source_parameters, record_topics=topics,
                         record_output=str(run_dir / 'bag'),
                         tracker_parameters=tracker_parameters,
                         world_file=args.world.resolve() if args.world else None)
    if args.bag is not None:
        # The watcher's camera_info subscription is one more the start barrier must count.
        specs[-1].parameters['min_camera_info_subscribers'] += 1
    # A domain of its own unless the user chose one, so two demos never cross-talk.
    domain = None if 'ROS_DOMAIN_ID' in os.environ else pick_domain_id()
    env = local_ros_environment(run_dir / 'logs', domain)
    use_graph_dds_profile()       # the watcher is matched as fast as the nodes
    context = rclpy.Context()
    # No rclpy signal handlers: Python's KeyboardInterrupt stops the graph in order. Theirs
    # shut this context down on SIGINT even where Python ignores it (a background job): the
    # watcher went deaf, and the demo waited out IDLE_END_S and called the run finished.
    rclpy.init(context=context, domain_id=int(env.get('ROS_DOMAIN_ID', 0)),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    watcher = _Watcher(context, latency_from_camera_info=args.bag is not None)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(watcher.node)
    print(f'Starting {len(specs)} nodes (domain {env.get("ROS_DOMAIN_ID", 0)}); logs in '
          f'{run_dir / "logs"}', flush=True)
    interrupted = False
    startup_timeout_s = STARTUP_TIMEOUT_S + (
        PRERENDER_S_PER_FRAME * expected_frames if source_parameters.get('prerender') else 0.0)
    graph = GraphProcesses(specs, run_dir / 'logs', env)
    status = ProgressLine()
    try:
        with graph:
            try:
                _watch(graph, watcher, status, executor, expected_frames, startup_timeout_s,
                       args.duration if args.bag is None and args.video is None else 0.0)
            except KeyboardInterrupt:
                # Ctrl-C reaches this process alone (the nodes have a process group of
                # their own), so the graph is stopped in order here, as at the scene's end.
                interrupted = True
            codes = _stop(graph)
    except KeyboardInterrupt:   # a second Ctrl-C while stopping: every node at once
        interrupted = True
        codes = _stop(graph)
    finally:
        executor.shutdown()
        watcher.node.destroy_node()
        rclpy.try_shutdown(context=context)
    status.finish(watcher.status())
    delivered = 100.0 * watcher.joint_states / max(expected_frames, 1)
    latency = tuple(np.percentile(watcher.latencies_ms, [50, 95])) if watcher.latencies_ms \
        else (float('nan'),) * 2
    print(f'{"Interrupted" if interrupted else "Finished"}: {watcher.joint_states} of '
          f'{expected_frames} frames delivered ({delivered:.0f} %) at {watcher.rate():.1f} fps, '
          f'latency p50 {latency[0]:.1f} ms p95 {latency[1]:.1f} ms, mean joint error '
          + (f'{np.mean(watcher.errors_mm):.1f} mm.' if watcher.errors_mm else
             'n/a (no ground truth).'))
    print(f'Node exit codes: {codes}')
    recorded, shortfalls = _report_recording(run_dir / 'bag', topics, graph.log('source'),
                                             graph.log('recorder'), watcher.joint_states)
    tracebacks = [label for label in graph.processes if _TRACEBACK in graph.log(label)]
    if tracebacks:
        print(f'Tracebacks in the logs of: {", ".join(tracebacks)}')
    failed = _failed_nodes(codes, {label: graph.log(label) for label in codes})
    for line in failed:
        print(line)
    print(f'Bag: {run_dir / "bag"} (opens in ros2 bag, Foxglove, PlotJuggler); logs: '
          f'{run_dir / "logs"}')
    passed = (delivered >= 90.0 and not interrupted and not shortfalls and not tracebacks
              and not failed)
    return DemoRun(0 if passed else 1, run_dir, expected_frames, watcher.joint_states,
                   latency, watcher.rate(), recorded, shortfalls, tracebacks,
                   logged_losses(graph), codes, interrupted)


def _watch(graph, watcher: _Watcher, status: ProgressLine, executor, expected_frames: int,
           startup_timeout_s: float, scene_s: float) -> None:
    """Print the status line until the scene is delivered, idle, or a node stopped early.

    Idle: no joint state for ``IDLE_END_S``, and not before ``scene_s`` after the first (a
    graph stalled by a loaded machine for a few seconds is waited for while the scene plays).
    """
    started = time.monotonic()
    next_print = 0.0
    while True:
        executor.spin_once(timeout_sec=0.05)
        now = time.monotonic()
        if graph.exited():
            status.finish()
            print(f'A node stopped early: {graph.exited()} (see its log in '
                  f'{graph.log_dir})')
            return
        if watcher.joint_states == 0 and now - started > startup_timeout_s:
            status.finish()
            print(f'No joint states after {startup_timeout_s:.0f} s; see the logs in '
                  f'{graph.log_dir}')
            return
        if watcher.joint_states >= expected_frames or (
                watcher.last_receive and now - watcher.last_receive > IDLE_END_S
                and now - watcher.first_receive > scene_s):
            return
        if now >= next_print:
            status.update(watcher.status())
            next_print = now + 0.5


def _stop(graph) -> dict:
    """Stop the source first, then the graph, the recorder last.

    Each group after the earlier ones' last messages had time to go through (the recorder
    then drains), so the bag holds the whole run.
    """
    return graph.stop(first=('source',), last=('recorder',), settle_s=STOP_SETTLE_S)


def _failed_nodes(codes: dict, logs: dict) -> list[str]:
    """'Failed: <node> exited <code>: <its first ERROR line>' for each node that did not exit 0.

    Args:
        codes: each node's exit code (None: killed after the stop timeout).
        logs: each node's log text.
    """
    out = []
    for label, code in codes.items():
        if code == 0:
            continue
        # Its first error is the cause (a full disk: the recorder's one line naming it).
        errors = re.findall(r'\[ERROR\] \[[\d.]+\] \[[^]]+\]: (.*)', logs.get(label, ''))
        out.append(f'Failed: {label} ' + ('did not stop' if code is None else f'exited {code}')
                   + (f': {errors[0]}' if errors else ''))
    return out


def _report_recording(bag: Path, topics: tuple[str, ...], source_log: str, recorder_log: str,
                      joint_states: int) -> tuple[dict, dict]:
    """Print what the recorder wrote per topic against what was sent, and why any is short.

    Sent: the source's own topics carry one message per pair it published (its last log
    line says how many); the skeleton's topics one per joint state this process received
    (the recorder subscribes to the same publishers, reliably). The causes come from the
    recorder's log: the publication sequence numbers each topic covered, and its
    ``shortfall:`` lines (messages published before it was matched, or lost in between);
    what was sent after the last one it received is counted here.

    Returns:
        topic -> (recorded, sent or None), and topic -> cause for each short topic.
    """
    from stereo_mocap.ros.bag_io import BagReader

    found = re.findall(r'(\d+) stereo (?:frames|pairs) published', source_log)
    published = int(found[-1]) if found else None
    covered = {topic: int(last) for topic, last in
               re.findall(r'(/[\w/]+): \d+ \(sequence \d+-(\d+)\)', recorder_log)}
    missed = dict(re.findall(r'shortfall: (/[\w/]+): (.*)', recorder_log))
    disk_full = re.search(r'disk full.*recording stopped after', recorder_log) is not None
    try:
        with BagReader(bag) as reader:
            counts = reader.message_counts()
    except StereoMocapError as error:
        print(f'Recorded: cannot read the bag ({error})')
        return {}, {topic: f'the bag cannot be read ({error})' for topic in topics}
    recorded, shortfalls, cells = {}, {}, []
    for topic in topics:
        expected = joint_states if topic.startswith('/skeleton/') else published
        got = counts.get(topic, 0)
        recorded[topic] = (got, expected)
        cells.append(f'{topic} {got}' + ('' if expected is None else f'/{expected}'))
        causes = [missed[topic]] if topic in missed else []
        if expected is not None and got < expected:
            last = covered.get(topic)
            if disk_full:
                causes.append('the recorder stopped at a full disk (its ERROR line)')
            elif got == 0:
                causes.append('none received (so no sequence number says whether the '
                              'recorder was matched late or lost them all)')
            elif last is not None and last < expected:
                causes.append(f'{expected - last} sent after the last one received '
                              f'(sequence {last + 1}-{expected}): the recorder stopped first')
            causes = causes or [f'{expected - got} missing, cause unknown']
        if causes:
            shortfalls[topic] = '; '.join(causes)
    print('Recorded (got/sent): ' + ', '.join(cells))
    if shortfalls:
        print('The bag is short: ' + '; '.join(f'{topic}: {why}'
                                               for topic, why in shortfalls.items()))
    return recorded, shortfalls


if __name__ == '__main__':
    sys.exit(main())
