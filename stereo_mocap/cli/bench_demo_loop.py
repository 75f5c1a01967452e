"""`make bench-demo-loop`: ``make demo`` N times in a row, and whether the recorder lost anything.

Each run is the whole demo (``cli/demo.py``: the graph started, the scene played, the graph
stopped source first and recorder last, the bag read back), on a private ROS domain. Per run
it lists the joint states delivered, the frame rate and latency the demo printed, each
recorded topic's count against what was sent, every shortfall with its cause (from the
recorder's publication sequence numbers and the source's pair count: published before the
recorder was matched, lost in between, sent after the recorder stopped), the nodes whose logs
hold a traceback, and exit codes other than 0. Writes a Markdown report (default
``benchmarks/results/demo_loop.md``; its "## Notes" section, written by hand after a run, is
kept); each run's own output goes to ``<out>/run-NN.txt``.
Exit status 1 when any run failed its checks.
"""

import argparse
import contextlib
import io
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo_mocap.cli import demo
from stereo_mocap.cli.bench_accuracy import _commit
from stereo_mocap.cli.bench_graph import write_results

REPO_ROOT = Path(__file__).resolve().parents[2]
#: Where the hand-written part of the report begins; it is kept when the tables are remade.
NOTES_HEADING = '\n## Notes'


def run_loop(runs: int, demo_argv: list[str], out: Path) -> list[demo.DemoRun]:
    """Run the demo ``runs`` times with ``demo_argv`` (``--out`` is set to ``out``)."""
    results = []
    for number in range(1, runs + 1):
        captured = io.StringIO()
        started = time.monotonic()
        with contextlib.redirect_stdout(captured):
            result = demo.run(demo._parse_args([*demo_argv, '--out', str(out)]))
        (out / f'run-{number:02d}.txt').write_text(captured.getvalue())
        results.append(result)
        if result.interrupted:   # Ctrl-C: the loop stops with the run it was in
            print(f'run {number:2d}/{runs}: interrupted')
            break
        print(f'run {number:2d}/{runs}: {_verdict(result)} ({time.monotonic() - started:.0f} s, '
              f'{result.joint_states}/{result.expected_frames} joint states, p95 '
              f'{result.latency_ms[1]:.0f} ms)', flush=True)
    return results


def _verdict(result: demo.DemoRun) -> str:
    problems = [f'{topic} short: {why}' for topic, why in result.shortfalls.items()]
    problems += [f'traceback in {label}' for label in result.tracebacks]
    problems += [f'{label} exited {code}' for label, code in result.exit_codes.items()
                 if code != 0]
    published = next((sent for topic, (_, sent) in result.recorded.items()
                      if topic.endswith('/camera_info')), None)
    if published is not None and published < result.expected_frames:
        problems.append(f'the source published {published} of {result.expected_frames} pairs '
                        f'(the run ended early: no joint state for {demo.IDLE_END_S:g} s)')
    if result.joint_states < (published or result.expected_frames):
        problems.append(f'{(published or result.expected_frames) - result.joint_states} of the '
                        f'pairs published gave no joint state here (lost inside the graph, '
                        f'not by the recorder)')
    excess = {topic: got - sent for topic, (got, sent) in result.recorded.items()
              if topic.startswith('/skeleton/') and sent is not None and got > sent}
    if excess:   # not a loss: the graph published some stamps twice (the bag has them all)
        problems.append('more in the bag than the demo received: ' + ', '.join(
            f'{topic} +{count}' for topic, count in excess.items()))
    return '; '.join(problems) or 'ok'


def report(results: list[demo.DemoRun], demo_argv: list[str], commit: str,
           load: tuple[float, float]) -> str:
    """The Markdown report of a loop (``load``: the 1-minute load average before, after)."""
    clean = sum(1 for r in results if not r.shortfalls)
    topics = list(results[0].recorded) if results else []
    p95 = [r.latency_ms[1] for r in results]
    lines = [
        '# Demo loop: does the recorder lose anything?', '',
        f'Command: `make bench-demo-loop ARGS="'
        f'{" ".join([f"--runs {len(results)}", *demo_argv])}"` '
        f'(`python -m stereo_mocap.cli.bench_demo_loop`): the whole '
        f'`make demo` {len(results)} times in a row, each on its own ROS domain. Commit '
        f'{commit}. Machine: {os.cpu_count()} cores ({platform.machine()}), shared with other '
        f'work (load average {load[0]:.1f} at the start, {load[1]:.1f} at the end).', '',
        f'**{clean} of {len(results)} runs without shortfall** '
        f'({sum(len(r.shortfalls) for r in results)} short topics in all); '
        f'{sum(1 for r in results if r.tracebacks)} runs with a traceback in a node log; '
        f'{sum(1 for r in results if r.code)} runs failed a check. Latency p95 over the runs: '
        f'median {np.median(p95):.0f} ms, worst {max(p95):.0f} ms.', '',
        'Recorded: messages in the bag / sent (the source\'s topics: the pairs it '
        'published; the skeleton\'s: the joint states the demo received). A shortfall names '
        'its cause, from the recorder\'s publication sequence numbers.', '',
        '| run | joint states | fps | latency p50 / p95 (ms) | '
        + ' | '.join(topics) + ' | verdict | losses the nodes logged |',
        '|---|---|---|---|' + '---|' * len(topics) + '---|---|',
    ]
    for number, r in enumerate(results, 1):
        cells = [f'{got}/{"?" if sent is None else sent}' for got, sent in r.recorded.values()]
        lines.append(f'| {number} | {r.joint_states}/{r.expected_frames} | {r.fps:.1f} | '
                     f'{r.latency_ms[0]:.0f} / {r.latency_ms[1]:.0f} | ' + ' | '.join(cells)
                     + f' | {_verdict(r)} | {r.losses or "-"} |')
    return '\n'.join(lines) + '\n'


def main(argv=None) -> int:
    """Entry point: run the loop, write the report; 1 when any run failed a check."""
    parser = argparse.ArgumentParser(
        prog='stereo_mocap bench-demo-loop',
        description='Run make demo N times and report every recorded topic\'s shortfall.')
    parser.add_argument('--runs', type=int, default=20)
    parser.add_argument('--out', type=Path, default=None,
                        help='folder of the runs (default: a new temporary folder)')
    parser.add_argument('--results', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'demo_loop.md')
    args, demo_argv = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    demo._parse_args(demo_argv)   # the demo's own options, checked before the first run
    out = args.out or Path(tempfile.mkdtemp(prefix='stereo_mocap_demo_loop_'))
    out.mkdir(parents=True, exist_ok=True)
    print(f'{args.runs} demo runs ({" ".join(demo_argv) or "defaults"}) in {out}', flush=True)
    load_before = os.getloadavg()[0]
    results = run_loop(args.runs, demo_argv, out)
    load = (load_before, os.getloadavg()[0])
    write_results(args.results, report(results, demo_argv, _commit(), load), kept=NOTES_HEADING)
    print(f'written to {args.results}')
    return 1 if any(r.code for r in results) else 0


if __name__ == '__main__':
    sys.exit(main())
