"""`make bench-soak`: the node graph for half an hour at 60 fps on a looping bag.

The synthetic walk is rendered once, ``--clip-s`` (10) seconds of it at ``--fps`` (60), and
written to a bag (``bench_graph.write_bag``), which ``stereo_source source:=bag loop:=true``
replays at its recorded rate for ``--duration`` seconds (1800) through the graph of
``ros/graph.py``, with a recorder of the skeleton's outputs (``--no-record`` leaves it out;
its bag is removed at the end, its counts kept). A watcher in this process receives
``/stereo/{left,right}/camera_info`` (one per pair published), ``/skeleton/joint_states``,
``/skeleton/points`` and ``/diagnostics``, if any node publishes it.

Every ``--sample-s`` (10) seconds it records, per process, the resident memory (``VmRSS``)
and the CPU used (``/proc``), and the pairs published and joint states received so far.
At the end the graph is stopped as the demo stops it (the source, then the rest, the recorder
last), and each node's own totals are read from its log: its shutdown lines (pairs
published, images tracked, pairs reconstructed, frames solved, messages recorded) and the
last of each counter it logs as it goes ("... so far": bad, late or duplicate frames, resets,
unpaired and skipped frames). Those give the frames' way from the source to this watcher,
stage by stage, so that a frame lost is lost at a named stage. Throttled lines (every
``log_throttle_s``, 2 s) can be up to that much behind a counter's final value.

Loops. The source stamps each pass after the first on its replay clock (the recorded stamp
plus the passes' length, ``stereo_source`` docstring), so stamps keep growing across a loop:
no node sees a jump back, none resets (the reset counters must stay 0), and joint states
stay strictly increasing (checked here). What each loop does test is the person jumping from
the clip's last pose to its first between two frames: the time from each seam until all 16
joints are TRACKED again is reported.

Stalls (``--stall-at``, none by default). At each time given both trackers are stopped
(SIGSTOP) for ``--stall-s`` (3) seconds and let go on (SIGCONT): the source's reliable image
writers then keep every image they may for the readers that stopped acknowledging (keep last
10 per topic). Stalls after the first minute make the memory that takes count in the growth,
instead of the target depending on whether the machine's load happens to make the trackers lag
as much. The frames a stall costs are lost at the trackers (in "never reached it" below). Not
the default: 2 stalls in 36 left the stopped tracker deaf for good (likely Fast DDS's
shared-memory transport; soak.md, "Reading it").

Targets (issue 10): after the first minute, RSS growth <= 10 MB per process; no crash (every
process running until stopped, exit status 0); no unexplained drop. Writes
``benchmarks/results/soak.md``; a "## Reading it" section already in that file is kept.
"""

import argparse
import os
import re
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from stereo_mocap.cli.bench_accuracy import _commit
from stereo_mocap.cli.bench_graph import (
    _cpu_seconds,
    _machine_cpu_seconds,
    write_bag,
    write_results,
)
from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.evaluation import render_frames
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.states import TrackState
from stereo_mocap.ros.graph import (
    DEFAULT_PARAMS_FILE,
    SYNTHETIC_WORLD_FILE,
    GraphProcesses,
    local_ros_environment,
    pick_domain_id,
    stereo_graph,
    use_graph_dds_profile,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
RECORD_TOPICS = ('/skeleton/joint_states', '/skeleton/points')
#: RSS growth allowed per process after the first minute (issue 10), MB.
RSS_GROWTH_TARGET_MB = 10.0
#: After the source stops, the rest runs on until no joint state came for this long (s), at
#: most DRAIN_LIMIT_S.
DRAIN_QUIET_S = 2.0
DRAIN_LIMIT_S = 60.0
#: The memory baseline: the first sample at least this long after frames began, s.
WARM_UP_S = 60.0
#: The processes a stall stops: the readers of the images.
STALLED = ('tracker_left', 'tracker_right')
#: Each node's totals, from the lines it logs at shutdown: (label, name, pattern).
TOTALS = (
    ('source', 'pairs published', r'(\d+) stereo pairs published'),
    ('tracker_left', 'images tracked', r'(\d+) images: \d+ waited'),
    ('tracker_right', 'images tracked', r'(\d+) images: \d+ waited'),
    # Two-view pairs only, from its counters line (its CPU line counts one-view frames too).
    ('triangulator', 'pairs reconstructed', r'triangulator\.counters\]: \w+: pairs (\d+)'),
    ('triangulator', 'joints_2d waiting at the stop', r'(\d+) joints_2d still waiting'),
    ('solver', 'frames solved', r'ms per frame over (\d+) frames'),
    ('recorder', 'joint states recorded', r'/skeleton/joint_states: (\d+)'),
    ('recorder', 'points recorded', r'/skeleton/points: (\d+)'),
)
#: The counters the nodes log as they go ("... so far") or at shutdown, the last value of
#: each: (label, name, pattern). A count that never appears in the log is 0.
COUNTERS = tuple(
    (f'tracker_{side}', name, pattern) for side in ('left', 'right') for name, pattern in (
        ('bad images', r'bad image dropped \((\d+) so far'),
        ('late or duplicate images', r'late or duplicate, dropped \((\d+) so far'),
        ('resets', r'tracker reset \((\d+) so far'),
        ('hints too old', r'(\d+) hints older than'),
        ('images without their hint', r'(\d+) went on without'))) + (
    # The triangulator's and the solver's from their counters line at shutdown: exact, where
    # a throttled "... so far" line can be up to log_throttle_s behind.
    *(('triangulator', name, rf'triangulator\.counters\]: .*?\b{key} (\d+)') for name, key in (
        ('joints_2d left unpaired', 'unpaired'), ('frames skipped between pairs', 'skipped'),
        ('late joints_2d', 'late'), ('duplicate joints_2d', 'duplicate'),
        ('stale joints_2d', 'stale'), ('resets', 'reset'))),
    ('triangulator', 'camera silent', r'(camera silent)'),
    *(('solver', name, rf'skeleton_solver\.counters\]: .*?\b{key} (\d+)') for name, key in (
        ('late points', 'late'), ('duplicate points', 'duplicate'), ('resets', 'reset'))),
    ('recorder', 'dropped', r'messages \(.*\), (\d+) dropped'),
)


def _rss_mb(pid: int) -> float:
    """A process's resident memory now (``VmRSS``), MB; NaN once it has gone."""
    try:
        with open(f'/proc/{pid}/status') as status:
            for line in status:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def last_count(text: str, pattern: str) -> int:
    """The last count ``pattern`` (one group) found in a log; lines counted if not a number."""
    found = re.findall(pattern, text)
    if not found:
        return 0
    return int(found[-1]) if found[-1].isdigit() else len(found)


@dataclass
class _Sample:
    """One sample of the run."""

    elapsed_s: float                 # since the first pair was received
    published: int                   # pairs (left camera_info received here)
    received: int                    # joint states received here
    rss_mb: dict[str, float]         # per process
    cpu_s: dict[str, float]          # per process, so far
    machine_cpu_s: float             # every process on the machine, all cores, so far


@dataclass
class _Seams:
    """What the loop seams do to the tracking, from /skeleton/points."""

    period_ns: int
    first_ns: int | None = None
    recovery_s: dict[int, float] = field(default_factory=dict)   # pass -> s to all TRACKED
    tracked_after: list[int] = field(default_factory=lambda: [0, 0])   # tracked, joint-frames
    tracked_rest: list[int] = field(default_factory=lambda: [0, 0])

    def add(self, stamp_ns: int, states: np.ndarray) -> None:
        if self.first_ns is None:
            self.first_ns = stamp_ns
        loop, into_ns = divmod(stamp_ns - self.first_ns, self.period_ns)
        tracked = int(np.count_nonzero(states == TrackState.TRACKED))
        bucket = self.tracked_after if loop and into_ns < 1e9 else self.tracked_rest
        bucket[0] += tracked
        bucket[1] += states.size
        if loop and loop not in self.recovery_s and tracked == NUM_JOINTS:
            self.recovery_s[loop] = into_ns / 1e9


class _Watcher:
    """Counts pairs and joint states, checks stamp order, follows seams and /diagnostics."""

    def __init__(self, context, loop_period_ns: int):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import CameraInfo, JointState, PointCloud2

        self.node = Node('stereo_mocap_soak_watcher', context=context)
        self.published = self.received = self.not_increasing = 0
        self.first_s: float | None = None
        self.last_received_s = 0.0
        self.last_stamp_ns = 0
        self.seams = _Seams(loop_period_ns)
        self.diagnostics: dict[str, dict] = {}   # status name -> level, message, values
        depth = QoSProfile(depth=1000)
        # One camera_info a pair; the start barrier does not wait for this subscription, so
        # the first pairs may go uncounted here (the source's own count is the total).
        self.node.create_subscription(CameraInfo, '/stereo/left/camera_info', self._on_info,
                                      depth)
        self.node.create_subscription(JointState, '/skeleton/joint_states', self._on_joints,
                                      depth)
        self.node.create_subscription(PointCloud2, '/skeleton/points', self._on_points, depth)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      depth)

    @staticmethod
    def _stamp(msg) -> int:
        return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)

    def _on_info(self, msg) -> None:
        self.published += 1
        if self.first_s is None:
            self.first_s = time.monotonic()

    def _on_joints(self, msg) -> None:
        self.received += 1
        self.last_received_s = time.monotonic()
        stamp = self._stamp(msg)
        self.not_increasing += stamp <= self.last_stamp_ns
        self.last_stamp_ns = stamp

    def _on_points(self, msg) -> None:
        # The state byte of each 24-byte point (the /skeleton/points layout, offset 21).
        self.seams.add(self._stamp(msg), np.frombuffer(msg.data, np.uint8)[21::24])

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            self.diagnostics[status.name] = {
                'level': int.from_bytes(status.level, 'little')
                if isinstance(status.level, bytes) else int(status.level),
                'message': status.message,
                'values': {kv.key: kv.value for kv in status.values}}


def _sample(watcher: _Watcher, graph: GraphProcesses) -> _Sample:
    running = {label: p.pid for label, p in graph.processes.items() if p.poll() is None}
    return _Sample(time.monotonic() - (watcher.first_s or time.monotonic()),
                   watcher.published, watcher.received,
                   {label: _rss_mb(pid) for label, pid in running.items()},
                   {label: _cpu_seconds(pid) for label, pid in running.items()},
                   _machine_cpu_seconds())


class _Stalls:
    """Stops the trackers at the given times of the run and lets them go on ``stall_s`` later.

    A context manager: leaving it lets a stopped tracker go on, so that it can take the SIGINT
    that stops the graph.
    """

    def __init__(self, graph: GraphProcesses, at_s: list[float], stall_s: float):
        self.graph, self.pending, self.stall_s = graph, sorted(at_s), stall_s
        self.done: list[tuple[float, float]] = []     # (start, end) s into the run
        self._since: float | None = None
        self._elapsed_s = 0.0

    def __enter__(self) -> '_Stalls':
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _signal(self, signum: int) -> None:
        for label in STALLED:
            if self.graph.processes[label].poll() is None:
                self.graph.processes[label].send_signal(signum)

    def update(self, elapsed_s: float) -> None:
        """Start or end a stall, as ``elapsed_s`` (since the first pair) calls for."""
        self._elapsed_s = elapsed_s
        if self._since is None and self.pending and elapsed_s >= self.pending[0]:
            self.pending.pop(0)
            self._signal(signal.SIGSTOP)
            self._since = elapsed_s
            print(f'{elapsed_s:7.0f} s: trackers stopped for {self.stall_s:g} s', flush=True)
        elif self._since is not None and elapsed_s >= self._since + self.stall_s:
            self.release()

    def release(self) -> None:
        """End the stall in progress, if any."""
        if self._since is not None:
            self._signal(signal.SIGCONT)
            self.done.append((self._since, self._elapsed_s))
            self._since = None


def run_soak(bag: Path, loop_period_ns: int, duration_s: float, sample_s: float,
             work_dir: Path, record: bool, stall_at_s: list[float] = (), stall_s: float = 3.0,
             startup_timeout_s: float = 120.0) -> dict:
    """Run the graph on the looping bag for ``duration_s`` of frames; samples and counts.

    Args:
        bag: the bag to loop.
        loop_period_ns: one pass's length on the replay clock, ns.
        duration_s: how long frames flow before the graph is stopped, s.
        sample_s: the sampling period, s.
        work_dir: logs go to ``work_dir/logs``, the recorder's bag to ``work_dir/bag``.
        record: run the recorder of ``RECORD_TOPICS``.
        stall_at_s: when to stop the trackers, s after the first pair (module docstring).
        stall_s: how long each stall lasts, s.
        startup_timeout_s: longest wait for the first pair, s.
    """
    import rclpy

    from stereo_mocap.nodes.run import make_executor

    # The bag is the synthetic scene: its rig's world pose is known, as for source:=synthetic.
    specs = stereo_graph({'source': 'bag', 'bag_path': str(bag), 'loop': True},
                         record_topics=RECORD_TOPICS if record else (),
                         record_output=str(work_dir / 'bag'), world_file=SYNTHETIC_WORLD_FILE)
    # One no participant of this host is on, so a test running meanwhile cannot cross-talk.
    domain = pick_domain_id()
    env = local_ros_environment(work_dir / 'logs', domain)
    use_graph_dds_profile()       # the watcher is matched as fast as the nodes
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    watcher = _Watcher(context, loop_period_ns)
    executor = make_executor(context, 'events')
    executor.add_node(watcher.node)
    samples: list[_Sample] = []
    crashed, codes, load, stalled = {}, {}, [os.getloadavg()[0]], []
    try:
        with (GraphProcesses(specs, work_dir / 'logs', env) as graph,
              _Stalls(graph, list(stall_at_s), stall_s) as stalls):
            started = time.monotonic()
            while watcher.first_s is None and not graph.exited():
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() - started > startup_timeout_s:
                    raise SystemExit(f'no pair within {startup_timeout_s:g} s; logs in '
                                     f'{work_dir / "logs"}')
            if watcher.first_s is None:
                raise SystemExit(f'the graph stopped before the first pair (exit codes '
                                 f'{graph.exited()}); logs in {work_dir / "logs"}')
            next_sample = watcher.first_s
            while not graph.exited():
                now = time.monotonic()
                stalls.update(now - watcher.first_s)
                if now >= next_sample:
                    samples.append(_sample(watcher, graph))
                    print(_progress(samples[-1]), flush=True)
                    next_sample += sample_s
                    if samples[-1].elapsed_s >= duration_s:
                        break
                executor.spin_once(timeout_sec=min(0.05, max(0.0, next_sample - now)))
            stalls.release()
            stalled = stalls.done
            crashed = graph.exited()
            load.append(os.getloadavg()[0])
            # The source first, then the rest once what it sent has gone through (no joint
            # state for DRAIN_QUIET_S): the counts then chain, with nothing still queued.
            source = graph.processes['source']
            source.send_signal(signal.SIGINT)
            source.wait(timeout=15.0)
            drain_until = time.monotonic() + DRAIN_LIMIT_S
            while (time.monotonic() < drain_until
                   and time.monotonic() - watcher.last_received_s < DRAIN_QUIET_S):
                executor.spin_once(timeout_sec=0.05)
            codes = graph.stop(last=('recorder',), settle_s=0.3)
            logs = {label: graph.log(label) for label in graph.processes}
    finally:
        executor.shutdown()
        watcher.node.destroy_node()
        rclpy.try_shutdown(context=context)
    return {'samples': samples, 'watcher': watcher, 'logs': logs, 'crashed': crashed,
            'codes': codes, 'load': load, 'domain': domain, 'stalls': stalled}


def _progress(sample: _Sample) -> str:
    rss = ', '.join(f'{label} {mb:.0f}' for label, mb in sample.rss_mb.items())
    return (f'{sample.elapsed_s:7.0f} s: {sample.published} pairs, {sample.received} joint '
            f'states; RSS MB {rss}')


def memory_growth(samples: list[_Sample]) -> dict[str, dict[str, float]]:
    """Per process, RSS at the first sample after ``WARM_UP_S``, and what it grew by after.

    Returns:
        label -> {'start', 'end', 'max' (MB), 'growth' (end - start), 'peak_growth'
        (max - start), 'slope' (MB per 10 min, a least-squares line through those samples)}.
    """
    after = [s for s in samples if s.elapsed_s >= WARM_UP_S] or samples[-1:]
    growth = {}
    for label in samples[0].rss_mb:
        times = np.array([s.elapsed_s for s in after if label in s.rss_mb])
        rss = np.array([s.rss_mb[label] for s in after if label in s.rss_mb])
        if not rss.size:
            continue
        slope = np.polyfit(times, rss, 1)[0] * 600.0 if rss.size > 2 else float('nan')
        growth[label] = {'start': rss[0], 'end': rss[-1], 'max': rss.max(),
                         'growth': rss[-1] - rss[0], 'peak_growth': rss.max() - rss[0],
                         'slope': slope}
    return growth


def node_counts(logs: dict[str, str]) -> tuple[dict, dict]:
    """Each node's totals and counters from its log (``TOTALS``, ``COUNTERS``)."""
    totals = {(label, name): last_count(logs[label], pattern)
              for label, name, pattern in TOTALS if label in logs}
    counters = {(label, name): last_count(logs[label], pattern)
                for label, name, pattern in COUNTERS if label in logs}
    return totals, counters


def _image_queue_depths(params_file: Path = DEFAULT_PARAMS_FILE) -> tuple[int, int]:
    """(tracker's reader, source's writer) keep-last depth of the left image topic."""
    params = yaml.safe_load(params_file.read_text())
    topic = '/stereo/left/image_raw'

    def depth(node: str, side: str) -> int:
        return params[node]['ros__parameters']['qos_overrides'][topic][side]['depth']

    return depth('/**/lk_tracker', 'subscription'), depth('/**/stereo_source', 'publisher')


def _drop_chain(result: dict, totals: dict, counters: dict) -> list[str]:
    """The frames' way from the source to the watcher, as table rows: count, lost, account."""
    reader_depth, writer_depth = _image_queue_depths()
    def total(label: str, name: str) -> int:
        return totals.get((label, name), 0)

    def counter(label: str, name: str) -> int:
        return counters.get((label, name), 0)

    published = total('source', 'pairs published')
    rows = [f'| source: pairs published | {published} | | |']
    for side in ('left', 'right'):
        label = f'tracker_{side}'
        tracked = total(label, 'images tracked')
        refused = counter(label, 'bad images') + counter(label, 'late or duplicate images')
        rows.append(f'| {label}: images tracked | {tracked} | {published - tracked} | '
                    f'{refused} refused (bad, late or duplicate); '
                    f'{published - tracked - refused} never reached it: dropped from its '
                    f'image queue (keep last {reader_depth}) while it was behind, or from '
                    f'the source\'s image writer (keep last {writer_depth}) while it was stopped '
                    f'({len(result["stalls"])} stalls) |')
    pairs = total('triangulator', 'pairs reconstructed')
    solved = total('solver', 'frames solved')
    late = counter('solver', 'late points') + counter('solver', 'duplicate points')
    # Points published: what the recorder got, or what the solver took.
    points = total('recorder', 'points recorded') or solved + late
    one_view = points - pairs
    tracked = total('tracker_left', 'images tracked') + total('tracker_right', 'images tracked')
    not_paired = tracked - 2 * pairs - one_view
    given_up = counter('triangulator', 'joints_2d left unpaired')
    late_joints = (counter('triangulator', 'late joints_2d')
                   + counter('triangulator', 'duplicate joints_2d'))
    stale = counter('triangulator', 'stale joints_2d')
    waiting = total('triangulator', 'joints_2d waiting at the stop')
    unreached = not_paired - given_up - late_joints - stale - waiting
    rows.append(f'| triangulator: frames reconstructed | {points} ({pairs} pairs, {one_view} '
                f'one view) | {published - points} | '
                f'{counter("triangulator", "frames skipped between pairs")} frames skipped '
                f'between pairs; of the {tracked} joints_2d tracked, {not_paired} made no pair: '
                f'{given_up} given up by the pairer (their partner lost at the other tracker), '
                f'{late_joints} late or duplicate, {stale} stale (a lagging tracker\'s, '
                f'behind the other view\'s one-view frames), {waiting} still waiting at the '
                f'stop (for a partner or for camera_info), the other {unreached} never '
                f'reached it (its joints_2d queue overflowed while it was behind); one-view '
                f'frames while a camera was silent '
                f'({counter("triangulator", "camera silent")} times) |')
    rows.append(f'| solver: frames solved | {solved} | {points - solved} | {late} late or '
                f'duplicate points dropped |')
    if ('recorder', 'joint states recorded') in totals:
        recorded = total('recorder', 'joint states recorded')
        rows.append(f'| recorder: joint states recorded | {recorded} | {solved - recorded} | '
                    f'{counter("recorder", "dropped")} dropped by the recorder |')
    received = result['watcher'].received
    rows.append(f'| this watcher: joint states received | {received} | {solved - received} | '
                f'a reader in the benchmark\'s own process, not part of the graph |')
    return rows


def stall_rows(samples: list[_Sample], stalls: list[tuple[float, float]]) -> list[str]:
    """Per stall, each process's RSS from the last sample before it to the first after it."""
    rows = []
    for start_s, end_s in stalls:
        before = [s for s in samples if s.elapsed_s <= start_s]
        after = [s for s in samples if s.elapsed_s >= end_s]
        if not before or not after:
            continue
        change = ', '.join(
            f'{label} {after[0].rss_mb[label] - mb:+.1f}'
            for label, mb in before[-1].rss_mb.items() if label in after[0].rss_mb)
        rows.append(f'| {start_s:.0f}-{end_s:.0f} | {before[-1].elapsed_s:.0f} -> '
                    f'{after[0].elapsed_s:.0f} | {change} |')
    return rows


def report(result: dict, args, clip_frames: int) -> str:
    """soak.md's text for one run."""
    samples, watcher = result['samples'], result['watcher']
    totals, counters = node_counts(result['logs'])
    growth = memory_growth(samples)
    last = samples[-1]
    span_s = max(last.elapsed_s - samples[0].elapsed_s, 1e-6)
    graph_cpu = sum(last.cpu_s[k] - samples[0].cpu_s.get(k, 0.0) for k in last.cpu_s)
    other = 100.0 * max(last.machine_cpu_s - samples[0].machine_cpu_s - graph_cpu, 0.0) / span_s
    rate = (last.received - samples[0].received) / span_s
    worst = max(growth.values(), key=lambda g: g['growth'])
    memory_ok = all(g['growth'] <= RSS_GROWTH_TARGET_MB for g in growth.values())
    crashed = result['crashed']
    bad_exit = {label: code for label, code in result['codes'].items() if code != 0}
    recovery = np.array(list(watcher.seams.recovery_s.values()))
    passes = int(last.elapsed_s * 1e9 // watcher.seams.period_ns)
    busy = 100.0 * (last.machine_cpu_s - samples[0].machine_cpu_s) / span_s / os.cpu_count()
    recorder = f', with a recorder of {", ".join(RECORD_TOPICS)}' if args.record else ''
    after, rest = watcher.seams.tracked_after, watcher.seams.tracked_rest
    resets = {label: count for (label, name), count in counters.items() if name == 'resets'}
    memory_rows = [
        f'| {label} | {g["start"]:.1f} | {g["end"]:.1f} | {g["max"]:.1f} | '
        f'{g["growth"]:+.1f} | {g["peak_growth"]:+.1f} | {g["slope"]:+.2f} | '
        f'{"yes" if g["growth"] <= RSS_GROWTH_TARGET_MB else "**no**"} |'
        for label, g in growth.items()]
    labels = list(samples[0].rss_mb)
    series = []
    for previous, sample in zip([None] + samples[:-1], samples, strict=True):
        interval = sample.elapsed_s - previous.elapsed_s if previous else 0.0
        fps = ((sample.received - previous.received) / interval if previous and interval
               else float('nan'))
        cpu = ' | '.join(
            f'{100.0 * (sample.cpu_s[k] - previous.cpu_s.get(k, 0.0)) / interval:.0f}'
            if previous and interval and k in sample.cpu_s else '' for k in labels)
        series.append(f'| {sample.elapsed_s:.0f} | {sample.published} | {sample.received} | '
                      f'{fps:.1f} | '
                      + ' | '.join(f'{sample.rss_mb.get(k, float("nan")):.1f}' for k in labels)
                      + f' | {cpu} |')
    counter_rows = [f'| {label} | {name} | {count} |'
                    for (label, name), count in counters.items()]
    diagnostics = (['| status | level | message | values |', '|---|---|---|---|'] + [
        f'| {name} | {d["level"]} | {d["message"]} | '
        + ', '.join(f'{k}={v}' for k, v in d['values'].items()) + ' |'
        for name, d in sorted(watcher.diagnostics.items())]
        if watcher.diagnostics else ['No node published `/diagnostics` at this commit.'])
    command = ' '.join(sys.argv[1:]) if sys.argv[1:] else ''
    return '\n'.join([
        '# Soak benchmark', '',
        f'Command: `make bench-soak` (`python -m stereo_mocap.cli.bench_soak'
        f'{" " + command if command else ""}`): {args.clip_s:g} s of the synthetic walk '
        f'rendered at {args.fps:g} fps ({clip_frames} pairs) into a bag, replayed by '
        f'`stereo_source source:=bag loop:=true` through the graph of `ros/graph.py` '
        f'({len(labels)} processes{recorder}) '
        f'for {last.elapsed_s:.0f} s of frames ({passes} passes of the bag), sampled every '
        f'{args.sample_s:g} s. Commit measured: {_commit()}. Machine: this shared '
        f'{os.cpu_count()}-core one, under other sessions\' load meanwhile (load average '
        f'{result["load"][0]:.1f} at the start, {result["load"][-1]:.1f} at the end; the cores '
        f'were {busy:.0f} % busy on average, and the rest of the machine used {other:.0f} % of '
        f'one core of it, out of {100 * os.cpu_count()} %).', '',
        '## Verdict', '',
        f'- **Memory: {"met" if memory_ok else "missed"}.** Largest RSS growth after the first '
        f'minute: {worst["growth"]:+.1f} MB '
        f'({max(growth, key=lambda k: growth[k]["growth"])}; target <= '
        f'{RSS_GROWTH_TARGET_MB:g} MB per process).',
        f'- **Crashes: {"none" if not crashed and not bad_exit else "YES"}.** Processes that '
        f'ended before the stop: {crashed or "none"}; exit codes at the stop: '
        f'{result["codes"]}.',
        f'- **Frames:** {totals.get(("solver", "frames solved"), 0)} joint states for '
        f'{totals.get(("source", "pairs published"), 0)} pairs published (the nodes\' counts), '
        f'{rate:.1f} a second on average as received here against {args.fps:g} sent; where '
        f'the rest went is below.',
        f'- **Stamps:** {watcher.not_increasing} joint states not after the one before; '
        f'resets logged: {resets}.',
        f'- **Loop seams:** {len(recovery)} of {passes} seams seen back to 16 TRACKED '
        f'joints, after {np.median(recovery) if recovery.size else float("nan"):.2f} s '
        f'(median; max {recovery.max() if recovery.size else float("nan"):.2f} s); '
        f'joints TRACKED in the first second after a seam: '
        f'{100.0 * after[0] / max(after[1], 1):.1f} %, elsewhere '
        f'{100.0 * rest[0] / max(rest[1], 1):.1f} %.', '',
        '## Memory (RSS, MB)', '',
        f'From the first sample at least {WARM_UP_S:g} s into the run to the last; slope: '
        f'least squares over those samples, MB per 10 min.', '',
        '| process | after 1 min | end | max | growth | peak growth | slope | <= 10 MB |',
        '|---|---|---|---|---|---|---|---|', *memory_rows, '',
        '### Stalls', '',
        f'Both trackers stopped for {args.stall_s:g} s at each time below (`--stall-at`): RSS '
        'change per process (MB) from the sample before the stall to the sample after it.', '',
        '| stall (s) | samples (s) | RSS change |', '|---|---|---|',
        *(stall_rows(samples, result['stalls']) or ['| none | | |']), '',
        '## Where the frames went', '',
        'Counts from the nodes\' shutdown lines; "lost" is the stage before it minus this one.',
        '', '| stage | count | lost | the node\'s own account |', '|---|---|---|---|',
        *_drop_chain(result, totals, counters), '',
        '## Counters the nodes logged (last value)', '',
        '| node | counter | count |', '|---|---|---|', *counter_rows, '',
        '## /diagnostics (last status per name)', '', *diagnostics, '',
        f'## Every {args.sample_s:g} s', '',
        '<details><summary>pairs, joint states, RSS (MB) and CPU (% of one core over the '
        'interval) per process</summary>', '',
        '| t (s) | pairs | joint states | fps | ' + ' | '.join(f'RSS {k}' for k in labels)
        + ' | ' + ' | '.join(f'CPU {k}' for k in labels) + ' |',
        '|' + '---|' * (4 + 2 * len(labels)), *series, '', '</details>', ''])


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-soak', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--duration', type=float, default=1800.0,
                        help='seconds of frames before the graph is stopped (1800)')
    parser.add_argument('--fps', type=float, default=60.0, help='frame rate of the bag (60)')
    parser.add_argument('--clip-s', type=float, default=10.0,
                        help='seconds of scene in the bag, one pass of the loop (10)')
    parser.add_argument('--sample-s', type=float, default=10.0,
                        help='seconds between samples of memory and counts (10)')
    parser.add_argument('--stall-at', default='',
                        help='comma-separated times (s into the run) to stop both trackers '
                             'for --stall-s, e.g. 600,1200 (none)')
    parser.add_argument('--stall-s', type=float, default=3.0,
                        help='how long each stall lasts, s (3)')
    parser.add_argument('--no-record', dest='record', action='store_false',
                        help='run the graph without its recorder')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'soak.md')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        stall_at = [float(t) for t in args.stall_at.split(',') if t.strip()]
    except ValueError:
        parser.error(f'--stall-at {args.stall_at!r} is not comma-separated seconds, e.g. 600,1200')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # Absolute: the nodes run in the repository's root, not here.
    work_dir = Path('runs').resolve() / f'bench-soak-{time.strftime("%Y%m%d-%H%M%S")}'
    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=args.clip_s,
                                             fps=args.fps))
    print(f'rendering {scene.num_frames} pairs ...', flush=True)
    frames = render_frames(scene)
    bag = work_dir / 'clip'
    count = write_bag(bag, scene, frames, args.fps, args.clip_s)
    del frames
    # The replay's pass length: first to last stamp plus one frame (bag_replay).
    loop_period_ns = round(count * 1e9 / args.fps)
    try:
        result = run_soak(bag, loop_period_ns, args.duration, args.sample_s, work_dir,
                          args.record, stall_at, args.stall_s)
    finally:
        shutil.rmtree(bag, ignore_errors=True)
        shutil.rmtree(work_dir / 'bag', ignore_errors=True)   # its counts are in the log
    text = report(result, args, count)
    write_results(args.out, text)
    print(text.split('## Every')[0])
    print(f'written to {args.out}; logs in {work_dir / "logs"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
