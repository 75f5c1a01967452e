"""`make bench-graph`: the node graph as separate processes over DDS at several frame rates.

For each rate, the graph of ``ros/graph.py`` runs a synthetic walk; a watcher in this
process counts the ``/skeleton/joint_states`` it receives (delivered rate, drops) and their
latency from the capture stamp, and each node's CPU use is read from ``/proc``. In the same
run the in-process pipeline's per-frame cost on the same frames gives the middleware
overhead (graph latency / in-process cost). Writes ``benchmarks/results/graph.md``.
"""

import argparse
import os
import random
import sys
import time
from pathlib import Path

import numpy as np

from stereo_mocap.cli.bench_accuracy import _commit
from stereo_mocap.cli.demo import _Watcher
from stereo_mocap.core.evaluation import render_frames, run_scene
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.ros.graph import GraphProcesses, local_ros_environment, stereo_graph

REPO_ROOT = Path(__file__).resolve().parents[2]
_TICKS = os.sysconf('SC_CLK_TCK')


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (Linux /proc)."""
    with open(f'/proc/{pid}/stat') as stat:
        fields = stat.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def run_rate(fps: float, duration_s: float, work_dir: Path) -> dict:
    """Run the graph once at ``fps``; returns delivered, drops, latencies and CPU."""
    import rclpy
    import rclpy.executors

    specs = stereo_graph({'fps': fps, 'duration_s': duration_s, 'motion': 'walk'})
    domain = random.randrange(100, 200)
    env = local_ros_environment(work_dir / f'logs_{fps:g}', domain)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    watcher = _Watcher(context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(watcher.node)
    expected = int(np.ceil(duration_s * fps - 1e-9))
    cpu = {}
    try:
        with GraphProcesses(specs, work_dir / f'logs_{fps:g}', env) as graph:
            start_cpu = {label: _cpu_seconds(p.pid) for label, p in graph.processes.items()}
            started = time.monotonic()
            while time.monotonic() - started < 60.0 + duration_s:
                executor.spin_once(timeout_sec=0.02)
                if watcher.joint_states >= expected or graph.exited():
                    break
                if watcher.last_receive and time.monotonic() - watcher.last_receive > 3.0:
                    break
            span = (watcher.last_receive or time.monotonic()) - (watcher.first_receive
                                                                 or started)
            for label, process in graph.processes.items():
                if process.poll() is None:
                    cpu[label] = 100.0 * (_cpu_seconds(process.pid) - start_cpu[label]) / max(
                        span, 1e-6)
    finally:
        executor.shutdown()
        watcher.node.destroy_node()
        rclpy.try_shutdown(context=context)
    latencies = np.asarray(watcher.latencies_ms)
    rate = ((watcher.joint_states - 1) / max(watcher.last_receive - watcher.first_receive, 1e-9)
            if watcher.joint_states > 1 else 0.0)
    return {
        'fps': fps, 'expected': expected, 'delivered': watcher.joint_states,
        'rate': rate, 'p50': np.percentile(latencies, 50) if latencies.size else np.nan,
        'p95': np.percentile(latencies, 95) if latencies.size else np.nan,
        'p99': np.percentile(latencies, 99) if latencies.size else np.nan, 'cpu': cpu}


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-graph', description=__doc__)
    parser.add_argument('--rates', default='30,60,120', help='comma-separated fps')
    parser.add_argument('--duration', type=float, default=5.0, help='seconds per rate')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'graph.md')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    work_dir = Path('runs') / f'bench-graph-{time.strftime("%Y%m%d-%H%M%S")}'
    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=args.duration))
    frames = render_frames(scene)
    in_process_ms = 1000.0 * float(np.mean(run_scene(scene, frames=frames).seconds_per_frame))
    render_ms = []
    for k in range(10):
        t0 = time.perf_counter()
        scene.frame(k)
        render_ms.append(1000.0 * (time.perf_counter() - t0))
    rows = []
    for fps in (float(r) for r in args.rates.split(',')):
        result = run_rate(fps, args.duration, work_dir)
        drops = result['expected'] - result['delivered']
        cpu = ', '.join(f'{label} {value:.0f}%' for label, value in result['cpu'].items())
        rows.append(f"| {fps:g} | {result['rate']:.1f} | {result['delivered']} / "
                    f"{result['expected']} | {drops} | {result['p50']:.1f} | "
                    f"{result['p95']:.1f} | {result['p99']:.1f} | "
                    f"{result['p50'] / in_process_ms:.1f} | {cpu} |")
        print(rows[-1], flush=True)
    text = '\n'.join([
        '# Graph benchmark', '',
        f'Command: `make bench-graph` ({args.duration:g} s of the synthetic walk per rate, '
        f'640x480, the graph of `ros/graph.py` without the recorder, default executor and '
        f'Fast DDS defaults). Commit measured: {_commit()}.', '',
        f'In-process pipeline (trackers + reconstruction + solver, same objects): '
        f'{in_process_ms:.1f} ms per stereo frame. The source renders each frame on the fly: '
        f'{np.median(render_ms):.1f} ms per stereo frame, so it alone caps the rate at about '
        f'{1000.0 / np.median(render_ms):.0f} fps on this machine.', '',
        '| target fps | delivered fps | joint states / frames | drops | latency p50 (ms) | '
        'p95 | p99 | p50 / in-process cost | CPU per process (% of one core) |',
        '|---|---|---|---|---|---|---|---|---|',
        *rows, ''])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f'written to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
