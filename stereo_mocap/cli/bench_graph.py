"""`make bench-graph`: the node graph as separate processes over DDS at several frame rates.

The synthetic walk is rendered once at ``--render-fps`` (120) and written to a bag per rate
(``ros.bag_io.BagWriter``): for a rate up to the render rate, the frames nearest each frame
time of that rate, stamped on its grid; above it, every rendered frame, replayed faster
(``bag_rate``). The graph of ``ros/graph.py`` then runs with ``stereo_source source:=bag``,
which publishes the recorded bytes without rendering or deserialising, so the benchmark
measures the trackers, triangulator, solver and the middleware between them, not the renderer.

For each rate a watcher in this process receives ``/stereo/{left,right}/camera_info``
(published by the source just before the pair's images, same stamp), ``/skeleton/points`` and
``/skeleton/joint_states``:

- delivered: joint states received, against the frames replayed; drops are the difference,
  with the nodes' own counts of what they lost (from their logs) so none goes unexplained;
- latency: from the moment the source is due to publish a pair (its "capture": the replay
  schedule, fixed from the least delayed camera_info received) to the pair's JointState
  arriving, on this host's monotonic clock (p50 / p95 / p99, ms). Bag stamps are the
  recording's, so the stamp itself cannot serve as the capture time;
- CPU per process: user + system time from ``/proc`` between the first camera_info and the
  last joint state received, as % of one core and as ms per frame.

Rates: ``--rates`` (30, 60, 120), then the highest rate the graph sustains: a rate is
sustained when every frame is delivered and p95 stays under ``--backlog-ms`` (a growing queue
means the graph falls behind; p99 would judge a few outliers); the search goes up by
``--step`` from the highest sustained rate, or bisects below the lowest failed one, for
``--search`` runs. In the same run the
in-process pipeline (``core.pipeline``, the same objects in one process) processes the same
frames, giving its per-frame cost; graph latency / in-process cost is the middleware's factor.
Writes ``benchmarks/results/graph.md``.
"""

import argparse
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from stereo_mocap.cli.bench_accuracy import _commit
from stereo_mocap.core.evaluation import render_frames, run_scene
from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.ros.graph import (
    GraphProcesses,
    local_ros_environment,
    logged_losses,
    pick_domain_id,
    stereo_graph,
    use_graph_dds_profile,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
_TICKS = os.sysconf('SC_CLK_TCK')
_SIDES = ('left', 'right')
_FRAME_IDS = {'left': 'left_camera_optical_frame', 'right': 'right_camera_optical_frame'}
# Bag stamps start here (2026-01-01), any fixed epoch does: the latency is not taken from them.
_BAG_EPOCH_NS = 1_767_225_600 * 1_000_000_000
def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (Linux /proc)."""
    with open(f'/proc/{pid}/stat') as stat:
        fields = stat.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def _machine_cpu_seconds() -> float:
    """CPU seconds all processes of this machine have used so far, all cores (/proc/stat)."""
    with open('/proc/stat') as stat:
        fields = stat.readline().split()[1:]
    busy = sum(int(value) for value in fields[:8]) - int(fields[3]) - int(fields[4])
    return busy / _TICKS


def write_results(path: Path, text: str, kept: str = '\n## Reading it') -> None:
    """Write a results file, keeping the hand-written part of the old one from ``kept`` on."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        old = path.read_text()
        if kept in old:
            text += old[old.index(kept):]
    path.write_text(text)


def write_bag(path: Path, scene: SyntheticStereoScene, frames: list, fps: float,
              duration_s: float) -> int:
    """Write the stereo pairs of one rate to a bag; returns the number of pairs.

    Args:
        path: the bag folder to create.
        scene: the rendered scene (its rig gives the camera_info).
        frames: the scene's frames, rendered at ``scene.fps``.
        fps: the rate the bag's stamps are spaced for (at most ``scene.fps``: frames are
            picked at the nearest render time; above it every frame, spaced at the render rate).
        duration_s: seconds of scene time (below the render rate).
    """
    from stereo_mocap.ros import conversions
    from stereo_mocap.ros.bag_io import BagWriter

    step_fps = min(fps, scene.fps)
    count = min(len(frames), int(round(duration_s * step_fps)))
    infos = dict(zip(_SIDES, stereo_camera_infos(scene.rig), strict=True))
    with BagWriter(path) as bag:
        for side in _SIDES:
            bag.add_topic(f'/stereo/{side}/image_raw', 'sensor_msgs/msg/Image')
            bag.add_topic(f'/stereo/{side}/camera_info', 'sensor_msgs/msg/CameraInfo')
        for k in range(count):
            frame = frames[min(len(frames) - 1, int(round(k * scene.fps / step_fps)))]
            stamp_ns = _BAG_EPOCH_NS + int(round(k * 1e9 / step_fps))
            for side, pixels in (('left', frame.left_image), ('right', frame.right_image)):
                bag.write(f'/stereo/{side}/camera_info', conversions.camera_info_to_msg(
                    infos[side], stamp_ns, _FRAME_IDS[side]), stamp_ns)
                bag.write(f'/stereo/{side}/image_raw', conversions.array_to_image(
                    pixels, 'mono8', stamp_ns, _FRAME_IDS[side]), stamp_ns)
    return count


class _Watcher:
    """Receive times of each pair's camera_info and of its joint state (monotonic, ns)."""

    def __init__(self, context):
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import CameraInfo, JointState, PointCloud2

        self.node = Node('stereo_mocap_bench_watcher', context=context)
        self.published: dict[int, int] = {}   # stamp ns -> camera_info receive ns
        self.received: dict[int, int] = {}    # stamp ns -> joint state receive ns
        self.states = np.zeros(3)             # joint-frames LOST, TRACKED, PREDICTED
        self.first_info_s: float | None = None
        self.last_joint_s: float | None = None
        depth = QoSProfile(depth=1000)   # this process is never the bottleneck it measures
        for side in _SIDES:   # both: the source's start barrier counts this watcher on each
            self.node.create_subscription(CameraInfo, f'/stereo/{side}/camera_info',
                                          self._on_info, depth)
        self.node.create_subscription(JointState, '/skeleton/joint_states', self._on_joints,
                                      depth)
        self.node.create_subscription(PointCloud2, '/skeleton/points', self._on_points, depth)

    @staticmethod
    def _stamp(msg) -> int:
        return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)

    def _on_info(self, msg) -> None:
        self.published.setdefault(self._stamp(msg), time.monotonic_ns())
        if self.first_info_s is None:
            self.first_info_s = time.monotonic()

    def _on_joints(self, msg) -> None:
        self.received.setdefault(self._stamp(msg), time.monotonic_ns())
        self.last_joint_s = time.monotonic()

    def _on_points(self, msg) -> None:
        # The state byte of each 24-byte point (the /skeleton/points layout, offset 21).
        states = np.frombuffer(msg.data, np.uint8)[21::24]
        self.states += np.bincount(states, minlength=3)[:3]

    def latencies_ms(self, bag_rate: float) -> np.ndarray:
        """Each joint state's latency from its pair's scheduled publication, ms.

        The source publishes the pair stamped s at ``t0 + (s - s0) / bag_rate``; t0 is taken
        from the camera_info that arrived least delayed (the smallest offset), so a pair the
        source itself published late counts that lateness too, as a late camera would.
        """
        if not self.published or not self.received:
            return np.zeros(0)
        first = min(self.published)
        offsets = [received - (stamp - first) / bag_rate
                   for stamp, received in self.published.items()]
        t0 = min(offsets)
        return np.asarray([(received - t0 - (stamp - first) / bag_rate) / 1e6
                           for stamp, received in self.received.items()])


def run_rate(fps: float, bag: Path, frames: int, bag_rate: float, render_fps: float,
             work_dir: Path, node_env: dict, idle_timeout_s: float = 3.0) -> dict:
    """Run the graph once, replaying ``bag`` at ``bag_rate``; what was delivered and how fast.

    Args:
        fps: the resulting frame rate (for the report).
        bag: the bag to replay.
        frames: stereo pairs in the bag.
        bag_rate: the source's playback speed factor.
        render_fps: the rate the bag's frames were rendered at (its stamps' spacing above).
        work_dir: logs go to ``work_dir/logs_<fps>``.
        node_env: extra environment variables for the nodes.
        idle_timeout_s: stop waiting when no joint state came for this long, s.
    """
    import rclpy

    from stereo_mocap.nodes.run import make_executor

    # Three camera_info subscribers: the tracker, the triangulator and this watcher.
    specs = stereo_graph({'source': 'bag', 'bag_path': str(bag), 'bag_rate': bag_rate,
                          'min_camera_info_subscribers': 3})
    # One no participant of this host is on, so a test running meanwhile cannot cross-talk.
    domain = pick_domain_id()
    log_dir = work_dir / f'logs_{fps:g}'
    env = local_ros_environment(log_dir, domain)
    env.update(node_env)
    use_graph_dds_profile()       # the watcher is matched as fast as the nodes
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    watcher = _Watcher(context)
    executor = make_executor(context, 'events')
    executor.add_node(watcher.node)
    cpu_start, cpu_end, span_s, losses, callbacks = {}, {}, 0.0, '', {}
    machine_start = machine_end = (0.0, 0.0, 0.0)
    try:
        with GraphProcesses(specs, log_dir, env) as graph:
            started = time.monotonic()
            while time.monotonic() - started < 60.0 + frames / fps:
                executor.spin_once(timeout_sec=0.01)
                if watcher.first_info_s is not None and not cpu_start:
                    cpu_start = {label: _cpu_seconds(p.pid)
                                 for label, p in graph.processes.items()}
                    machine_start = (_machine_cpu_seconds(), _cpu_seconds(os.getpid()),
                                     time.monotonic())
                if len(watcher.received) >= frames or graph.exited():
                    break
                last = watcher.last_joint_s or watcher.first_info_s
                if last is not None and time.monotonic() - last > idle_timeout_s:
                    break
            cpu_end = {label: _cpu_seconds(p.pid) for label, p in graph.processes.items()
                       if p.poll() is None}
            machine_end = (_machine_cpu_seconds(), _cpu_seconds(os.getpid()), time.monotonic())
            if watcher.first_info_s is not None and watcher.last_joint_s is not None:
                span_s = max(watcher.last_joint_s - watcher.first_info_s, 1e-6)
            exited = graph.exited()
            graph.stop()
            losses = logged_losses(graph)
            callbacks = {}
            for label in graph.processes:
                found = re.findall(r'callback CPU: ([\d.]+) ms per frame', graph.log(label))
                if found:
                    callbacks[label] = float(found[-1])
    finally:
        executor.shutdown()
        watcher.node.destroy_node()
        rclpy.try_shutdown(context=context)
    latencies = watcher.latencies_ms(bag_rate)
    delivered = len(watcher.received)
    times = sorted(watcher.received.values())
    rate = (delivered - 1) / ((times[-1] - times[0]) / 1e9) if delivered > 1 else 0.0
    cpu = {label: (cpu_end[label] - cpu_start[label]) for label in cpu_end
           if label in cpu_start}
    # The rest of the machine while frames flowed: this watcher, and anything else running
    # (another test, a stray process), which the nodes had to share the cores with.
    # Over the same interval as the machine's total (to after the last frame, when the nodes
    # are idle): the share of the cores that neither the graph nor the watcher used.
    machine_s = max(machine_end[2] - machine_start[2], 1e-6)
    watcher_cpu = machine_end[1] - machine_start[1]
    other_cpu = machine_end[0] - machine_start[0] - watcher_cpu - sum(cpu.values())
    missing = sorted(set(range(frames)) - {
        round((stamp - _BAG_EPOCH_NS) * min(fps, render_fps) / 1e9)
        for stamp in watcher.received})
    percentiles = (np.percentile(latencies, [50, 95, 99]) if latencies.size
                   else np.full(3, np.nan))
    return {'fps': fps, 'expected': frames, 'delivered': delivered, 'rate': rate,
            'p50': percentiles[0], 'p95': percentiles[1], 'p99': percentiles[2],
            'cpu_percent': {k: 100.0 * v / span_s for k, v in cpu.items()} if span_s else {},
            'cpu_ms_per_frame': {k: 1000.0 * v / max(delivered, 1) for k, v in cpu.items()},
            'watcher_percent': 100.0 * watcher_cpu / machine_s,
            'other_percent': 100.0 * max(other_cpu, 0.0) / machine_s,
            'missing': _ranges(missing),
            'tracked': 100.0 * watcher.states[1] / max(watcher.states.sum(), 1.0),
            'callback_ms': callbacks, 'losses': losses, 'exited': exited}


def _ranges(indices: list[int]) -> str:
    """Frame indices as ranges, e.g. '0-6, 41'."""
    runs: list[list[int]] = []
    for index in indices:
        if runs and index == runs[-1][1] + 1:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return ', '.join(f'{a}-{b}' if b > a else f'{a}' for a, b in runs)


def _sustained(result: dict, backlog_ms: float) -> bool:
    return result['delivered'] == result['expected'] and result['p95'] < backlog_ms


def _row(result: dict, in_process_ms: float, backlog_ms: float) -> str:
    drops = result['expected'] - result['delivered']
    def callbacks(label: str) -> str:
        value = result['callback_ms'].get(label)
        return '' if value is None else f'; callbacks {value:.1f}'

    cpu = ', '.join(f'{label} {value:.0f}% ({result["cpu_ms_per_frame"][label]:.1f}'
                    f'{callbacks(label)})' for label, value in result['cpu_percent'].items())
    cpu += (f'; watcher {result["watcher_percent"]:.0f}%, rest of the machine '
            f'{result["other_percent"]:.0f}%')
    return (f"| {result['fps']:g} | {result['rate']:.1f} | {result['delivered']} / "
            f"{result['expected']} | {drops} | {result['p50']:.1f} | {result['p95']:.1f} | "
            f"{result['p99']:.1f} | {result['p50'] / in_process_ms:.1f} | "
            f"{'yes' if _sustained(result, backlog_ms) else 'no'} | {result['tracked']:.0f} | "
            f"{cpu} | "
            f"{result['losses'] or '-'}{'; frames missing: ' if result['missing'] else ''}"
            f"{result['missing']} |")


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-graph', description=__doc__)
    parser.add_argument('--rates', default='30,60,120', help='comma-separated fps')
    parser.add_argument('--duration', type=float, default=5.0,
                        help='seconds of scene per rate (up to the render rate)')
    parser.add_argument('--render-fps', type=float, default=120.0,
                        help='rate the scene is rendered at')
    parser.add_argument('--search', type=int, default=3,
                        help='extra runs searching the highest sustained rate')
    parser.add_argument('--step', type=float, default=1.25,
                        help='factor between search rates above the highest sustained one')
    parser.add_argument('--backlog-ms', type=float, default=100.0,
                        help='p95 latency above which a rate counts as not sustained, ms')
    parser.add_argument('--env', action='append', default=[], metavar='NAME=VALUE',
                        help='environment variable for the nodes (e.g. '
                             'STEREO_MOCAP_EXECUTOR=single), repeatable')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'graph.md')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    node_env = dict(item.split('=', 1) for item in args.env)
    work_dir = Path('runs').resolve() / f'bench-graph-{time.strftime("%Y%m%d-%H%M%S")}'
    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=args.duration,
                                             fps=args.render_fps))
    frames = render_frames(scene)
    in_process_ms = 1000.0 * float(np.mean(run_scene(scene, frames=frames).seconds_per_frame))
    print(f'in-process pipeline: {in_process_ms:.2f} ms per stereo frame', flush=True)

    results: dict[float, dict] = {}

    def measure(fps: float) -> dict:
        bag = work_dir / f'bag_{fps:g}'
        count = write_bag(bag, scene, frames, fps, args.duration)
        bag_rate = max(1.0, fps / scene.fps)
        try:
            results[fps] = run_rate(fps, bag, count, bag_rate, scene.fps, work_dir, node_env)
        finally:
            shutil.rmtree(bag, ignore_errors=True)   # 50-360 MB each; the logs stay
        print(_row(results[fps], in_process_ms, args.backlog_ms), flush=True)
        return results[fps]

    for fps in (float(r) for r in args.rates.split(',')):
        measure(fps)
    for _ in range(args.search):
        passed = [fps for fps, r in results.items() if _sustained(r, args.backlog_ms)]
        failed = [fps for fps, r in results.items() if not _sustained(r, args.backlog_ms)]
        best = max(passed, default=0.0)
        above = [fps for fps in failed if fps > best]
        if above:
            low, high = best, min(above)
            if high - low <= max(2.0, 0.05 * high):
                break
            candidate = round((low + high) / 2.0) if low else round(high / 2.0)
        else:
            candidate = round(best * args.step)
        if candidate in results or candidate > 240:
            break
        measure(float(candidate))
    passed = [fps for fps, r in results.items() if _sustained(r, args.backlog_ms)]
    best = max(passed, default=None)

    env_text = (', node environment ' + ' '.join(f'`{item}`' for item in args.env)
                if args.env else '')
    rows = [_row(results[fps], in_process_ms, args.backlog_ms) for fps in sorted(results)]
    text = '\n'.join([
        '# Graph benchmark', '',
        f'Command: `make bench-graph` (`python -m stereo_mocap.cli.bench_graph'
        f'{" " + " ".join(sys.argv[1:]) if argv is None and sys.argv[1:] else ""}`): the '
        f'synthetic walk rendered once at {args.render_fps:g} fps, {args.duration:g} s of it '
        f'per rate written to a bag and replayed by `stereo_source source:=bag` through the '
        f'graph of `ros/graph.py` (5 processes, no recorder){env_text}. Commit measured: '
        f'{_commit()}. Machine: {os.cpu_count()} cores.', '',
        f'In-process pipeline (trackers + reconstruction + solver, same objects, one '
        f'process): **{in_process_ms:.1f} ms per stereo frame** on the same frames.', '',
        f'Highest rate sustained (every frame delivered, p95 < {args.backlog_ms:g} ms): '
        f'**{f"{best:g} fps" if best else "none of those run"}**.', '',
        'Latency: from the source\'s scheduled publication of a pair (the replay schedule, '
        'fixed by the least delayed camera_info received here) to its JointState received '
        'here. Joints tracked: share of the joint-frames of /skeleton/points that are '
        'TRACKED (the rest PREDICTED or LOST). CPU: % of one core while frames flow '
        '(in brackets: ms of CPU per delivered frame, and of it the ms the node\'s callbacks '
        'took on their own thread, as the node logs it at shutdown: the rest is the executor '
        'and DDS), then this benchmark\'s watcher and '
        'whatever else ran on the machine meanwhile (out of 100 % x cores). Losses: what '
        'the nodes logged.', '',
        '| target fps | delivered fps | joint states / frames | drops | latency p50 (ms) | '
        'p95 | p99 | p50 / in-process cost | sustained | joints tracked (%) | CPU per process | '
        'losses logged, frames missing |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|',
        *rows, ''])
    write_results(args.out, text)
    print(f'written to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
