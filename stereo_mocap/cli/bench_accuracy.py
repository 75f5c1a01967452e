"""`make bench-accuracy`: the method against ground truth, beside a single-frame oracle.

Scenes: the procedural motions as before (the person in place about 3 m away, f = 500 px),
then the four shared CMU clips and the 360 deg turn rendered the way a user's session looks
(``SceneConfig.realistic``: real travel, one rig fitted to the whole clip, a 1 s A-pose hold
and a 0.5 s blend, f = 600 px, 2 cm markers, blur and noise). Each scene is rendered once;
the oracle (``core/oracle.py``: the detector's blobs given their true labels, triangulated
frame by frame) runs first, then each method variant of ``VARIANTS``, every figure also given
as a ratio to the oracle's. Prints the tables and writes them, with the command, the commit
and the date, and the verdict against issue 8's targets, to ``benchmarks/results/accuracy.md``.
"""

import argparse
import math
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from stereo_mocap.core.evaluation import (
    Scores,
    after_frame,
    core_cost,
    render_frames,
    run_scene,
    score,
)
from stereo_mocap.core.oracle import detection_by_depth, run_oracle
from stereo_mocap.core.pipeline import PipelineConfig
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.session import (
    A_POSE_ARM_FROM_BODY_DEG,
    REALISTIC_BASELINE_M,
    REALISTIC_BLEND_S,
    REALISTIC_FOCAL_PX,
    REALISTIC_HOLD_S,
    REALISTIC_RENDER,
)
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.skeleton.search import SearchConfig
from stereo_mocap.core.states import TrackState

REPO_ROOT = Path(__file__).resolve().parents[2]
CMU_DIR = REPO_ROOT.parent / 'shared' / 'data' / 'real' / 'cmu_mocap_bvh'
NOISY = RenderOptions(noise_sigma=5.0, blur_sigma_px=1.0)
PROCEDURAL_DURATION_S = 10.0
QUICK_DURATION_S = 3.0
# Scenes whose per-frame core cost is measured (a walk and the hardest motion).
COST_SCENES = ('CMU 02_01_walk, realistic', 'CMU 01_01_forward_jumps_turn_around, realistic')
# Gaps in the input (frames first..last-1 never arrive: both cameras out) per scene, to
# measure what the search after a gap recovers. Every gap tried while building it is here.
GAPS = {
    'turn 360, realistic': ((60, 90), (100, 130), (150, 190), (200, 230), (240, 270)),
    'CMU 02_01_walk, realistic': ((60, 80),),
    'CMU 01_01_forward_jumps_turn_around, realistic': ((150, 180), (300, 340), (400, 430),
                                                       (500, 530), (600, 630)),
    'CMU 131_01_start_walk_stop_mj_style, realistic': ((100, 130), (200, 230)),
}
# The search switched off: no heading can explain this many markers.
NO_SEARCH = SearchConfig(min_markers=10 ** 6)
CMU_CLIPS = ('02_01_walk', 'run_excerpt_npybvh_example', '01_01_forward_jumps_turn_around',
             '131_01_start_walk_stop_mj_style')
ORACLE = 'oracle'
# Depth bins (m) of the detector-at-distance table, and the share of frames it samples.
DEPTH_EDGES_M = np.array([2.0, 3.0, 4.0, 5.0, 5.5, 6.0, 6.5])
DETECTION_FRAME_STEP = 3

# Method variants: name -> how it changes the pipeline's configuration. A variant is one line;
# the first is the method the targets are judged on (the skeleton tracker as configured).
VARIANTS: dict[str, Callable[[PipelineConfig], PipelineConfig]] = {
    'skeleton': lambda c: c,
}


@dataclass(frozen=True)
class BenchScene:
    """One benchmark scene: a name, the scene it renders, and whether it is realistic."""

    name: str
    config: SceneConfig
    realistic: bool = False


def benchmark_scenes(duration_s: float | None) -> list[BenchScene]:
    """The procedural scenes, then the realistic turn and the four shared CMU clips.

    Args:
        duration_s: seconds of motion per scene; None for 10 s of each procedural motion and
            the whole of each CMU clip (the realistic scenes add their 1.5 s start).
    """
    procedural = PROCEDURAL_DURATION_S if duration_s is None else duration_s
    scenes = [
        BenchScene('walk (clean)', SceneConfig(motion='walk', duration_s=procedural)),
        BenchScene('walk, noise+blur', SceneConfig(motion='walk', duration_s=procedural,
                                                   render=NOISY)),
        BenchScene('arm_wave (fast swings), noise+blur',
                   SceneConfig(motion='arm_wave', duration_s=procedural, render=NOISY)),
        BenchScene('turn 360, noise+blur', SceneConfig(motion='turn', duration_s=procedural,
                                                       render=NOISY)),
        BenchScene('squat_jump, noise+blur',
                   SceneConfig(motion='squat_jump', duration_s=procedural, render=NOISY)),
        BenchScene('turn 360, realistic', SceneConfig.realistic('turn', procedural), True),
    ]
    for clip in CMU_CLIPS:
        scenes.append(BenchScene(f'CMU {clip}, realistic',
                                 SceneConfig.realistic(CMU_DIR / f'{clip}.bvh', duration_s),
                                 True))
    return scenes


def _ratio(value: float, reference: float) -> str:
    if not (math.isfinite(value) and math.isfinite(reference)) or reference == 0.0:
        return '-'
    return f'{value / reference:.2f}x'


def _number(value: float, digits: int = 1) -> str:
    return f'{value:.{digits}f}' if math.isfinite(value) else '-'


HEADER = ('| scene | row | MPJPE mean mm (x oracle) | MPJPE p95 mm (x oracle) | '
          'MPJPE tracked / predicted mm | angle RMSE deg (x oracle) | coverage % (x oracle) '
          '| % tracked / predicted / lost | swaps | longest all-LOST frames (s) | '
          're-acquisition mean / max frames (events) | ms/frame median / p99 |\n'
          '|---|---|---|---|---|---|---|---|---|---|---|---|')


def _row(scene: str, variant: str, s: Scores, oracle: Scores) -> str:
    def with_ratio(value, reference, digits=1):
        if variant == ORACLE:
            return _number(value, digits)
        return f'{_number(value, digits)} ({_ratio(value, reference)})'

    reacq = ('-' if s.reappearances == 0
             else f'{s.reacquisition_mean_frames:.1f} / {s.reacquisition_max_frames:.0f}')
    return (f'| {scene} | {variant} | {with_ratio(s.mpjpe_mean_mm, oracle.mpjpe_mean_mm)} | '
            f'{with_ratio(s.mpjpe_p95_mm, oracle.mpjpe_p95_mm)} | '
            f'{_number(s.mpjpe_tracked_mm)} / {_number(s.mpjpe_predicted_mm)} | '
            f'{with_ratio(s.angle_rmse_deg, oracle.angle_rmse_deg, 2)} | '
            f'{with_ratio(s.coverage_pct, oracle.coverage_pct)} | '
            f'{s.tracked_pct:.1f} / {s.predicted_pct:.1f} / {s.lost_pct:.1f} | {s.swaps} | '
            f'{s.longest_all_lost_frames} ({s.longest_all_lost_s:.2f}) | '
            f'{reacq} ({s.reappearances}) | '
            f'{s.ms_per_frame_median:.1f} / {s.ms_per_frame_p99:.1f} |')


SCENE_HEADER = ('| scene | frames (A-pose hold + blend + motion) | rig: distance / height m | '
                'joint depth nearest / farthest m | markers visible in both views (truth) % | '
                'joints labelled at the end of the hold: oracle / ' + ' / '.join(VARIANTS)
                + ' | first frame with a TRACKED joint: ' + ' / '.join(VARIANTS) + ' |\n'
                '|---|---|---|---|---|---|---|')


@dataclass
class SceneResult:
    """Everything measured on one scene."""

    bench: BenchScene
    frames: int
    scores: dict[str, Scores]
    scene_row: str
    markers_by_depth: np.ndarray | None = None
    found_by_depth: np.ndarray | None = None
    gap_rows: tuple[str, ...] = ()


def _first_tracked(states: np.ndarray) -> str:
    frames = np.flatnonzero(np.any(states == TrackState.TRACKED, axis=1))
    return str(int(frames[0])) if frames.size else 'never'


def measure(bench: BenchScene, base: PipelineConfig) -> SceneResult:
    """Render one scene, run the oracle and every variant on it, score them."""
    scene = SyntheticStereoScene(bench.config)
    frames = render_frames(scene)
    runs = {ORACLE: run_oracle(scene, frames)}
    for variant, make in VARIANTS.items():
        runs[variant] = run_scene(scene, make(base), frames)
    visible = np.mean([f.truth.visible_left & f.truth.visible_right for f in frames])
    start = scene.calibration
    hold_end = start.hold_frames - 1 if start.hold_frames else 0
    labelled = ' / '.join(str(int(np.count_nonzero(run.states[hold_end] == TrackState.TRACKED)))
                          for run in runs.values())
    first = ' / '.join(_first_tracked(runs[v].states) for v in VARIANTS)
    p = scene.placement
    scene_row = (f'| {bench.name} | {len(frames)} ({start.hold_frames} + {start.blend_frames} + '
                 f'{len(frames) - start.frames}) | {p.distance_m:.2f} / {p.camera_height_m:.2f} | '
                 f'{p.nearest_m:.2f} / {p.farthest_m:.2f} | {100.0 * visible:.1f} | '
                 f'{labelled}{"" if start.hold_frames else " (frame 0, no hold)"} | {first} |')
    detection = (detection_by_depth(frames[::DETECTION_FRAME_STEP], DEPTH_EDGES_M)
                 if bench.realistic else (None, None))
    gap_rows = tuple(_gap_row(bench.name, scene, frames, gap, base)
                     for gap in GAPS.get(bench.name, ()))
    return SceneResult(bench, len(frames), {name: score(run) for name, run in runs.items()},
                       scene_row, *detection, gap_rows=gap_rows)


def _gap_row(name: str, scene: SyntheticStereoScene, frames: list, gap: tuple[int, int],
             base: PipelineConfig) -> str:
    """The skeleton tracker after a gap in the input, with and without the search."""
    first, last = gap
    kept = [f for f in frames if not first <= f.truth.frame_index < last]
    cells, switched = [], False
    for search in (NO_SEARCH, base.skeleton.search):
        config = replace(base, skeleton=replace(base.skeleton, search=search))
        run = after_frame(run_scene(scene, config, kept), last)
        s = score(run)
        cells.append(f'{_number(s.mpjpe_mean_mm)} / {_number(s.mpjpe_tracked_mm)} / '
                     f'{_number(s.coverage_pct)}')
        switched = any('switched to it' in text for _, text in run.warnings)   # with it
    return (f'| {name} | {first}-{last - 1} ({(last - first) / scene.fps:.1f} s) | {cells[0]} | '
            f'{cells[1]} | {"yes" if switched else "no"} |')


def detection_table(results: list[SceneResult]) -> list[str]:
    """Share of fully visible markers the default detector finds, by depth (realistic)."""
    realistic = [r for r in results if r.markers_by_depth is not None]
    if not realistic:
        return []
    markers = np.sum([r.markers_by_depth for r in realistic], axis=0)
    found = np.sum([r.found_by_depth for r in realistic], axis=0)
    rows = ['| marker depth m | fully visible marker-views | found by the detector % |',
            '|---|---|---|']
    for low, high, n, k in zip(DEPTH_EDGES_M[:-1], DEPTH_EDGES_M[1:], markers, found,
                               strict=True):
        rows.append(f'| {low:g}-{high:g} | {n} | {_number(100.0 * k / n) if n else "-"} |')
    return rows


def _verdict(ok: bool) -> str:
    return 'met' if ok else 'missed'


def targets_table(results: list[SceneResult], variant: str) -> list[str]:
    """Issue 8's targets, each with what ``variant`` measured and whether it is met."""
    rows = ['| target | measured (' + variant + ') | verdict |', '|---|---|---|']
    realistic = [r for r in results if r.bench.realistic]
    if realistic:
        ratios = [(r.bench.name, r.scores[variant].mpjpe_mean_mm / r.scores[ORACLE].mpjpe_mean_mm)
                  for r in realistic]
        text = '; '.join(f'{name}: {_number(ratio, 2)}x' for name, ratio in ratios)
        rows.append(f'| MPJPE <= 1.5x the oracle on every CMU clip and the turn (realistic) | '
                    f'{text} | {_verdict(all(ratio <= 1.5 for _, ratio in ratios))} |')
    coverage = [(r.bench.name, r.scores[variant].coverage_pct, r.scores[ORACLE].coverage_pct)
                for r in results]
    short = [f'{name}: {mine:.2f} < {oracle:.2f} %' for name, mine, oracle in coverage
             if mine < oracle]
    rows.append(f'| coverage >= the oracle\'s (every scene) | '
                f'{"; ".join(short) if short else "all scenes"} | {_verdict(not short)} |')
    swaps = [(r.bench.name, r.scores[variant].swaps) for r in results]
    bad = [f'{name}: {n}' for name, n in swaps if n]
    rows.append(f'| zero swaps (every scene) | {"; ".join(bad) if bad else "0 everywhere"} | '
                f'{_verdict(not bad)} |')
    lost = [(r.bench.name, r.scores[variant].longest_all_lost_s) for r in results]
    bad = [f'{name}: {s:.2f} s' for name, s in lost if s > 0.5]
    rows.append(f'| no all-LOST run longer than 0.5 s (every scene) | '
                f'{"; ".join(bad) if bad else "none"} | {_verdict(not bad)} |')
    reacq = [(r.bench.name, r.scores[variant].reacquisition_max_frames) for r in results]
    bad = [f'{name}: max {v:.0f}' for name, v in reacq if math.isfinite(v) and v > 10]
    rows.append(f'| re-acquisition <= 10 frames (max, every scene) | '
                f'{"; ".join(bad) if bad else "all within 10"} | {_verdict(not bad)} |')
    clean = [r for r in results if r.bench.name == 'walk (clean)']
    if clean:
        s = clean[0].scores[variant]
        rows.append(f'| clean synthetic walk: MPJPE <= 1 mm, angle RMSE <= 1 deg | '
                    f'{s.mpjpe_mean_mm:.2f} mm, {s.angle_rmse_deg:.2f} deg | '
                    f'{_verdict(s.mpjpe_mean_mm <= 1.0 and s.angle_rmse_deg <= 1.0)} |')
    return rows


def _commit() -> str:
    try:
        out = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() + (' (with uncommitted changes)' if dirty.stdout else '')
    except (OSError, subprocess.SubprocessError):
        return 'unknown'


def _description() -> list[str]:
    r = REALISTIC_RENDER
    return [
        '## The scenes',
        '',
        'Procedural rows (unchanged): the person in place, facing a fixed rig 3 m away, '
        '640x480, f = 500 px, B = 0.3 m, 2.5 cm markers; noise+blur is Gaussian pixel noise '
        'sigma 5 grey levels and blur sigma 1 px.',
        '',
        'Realistic rows (`SceneConfig.realistic(source)`, `core/scene/session.py`): how a '
        'user\'s session looks.',
        '',
        f'- Cameras: 640x480, f = {REALISTIC_FOCAL_PX:.0f} px, B = {REALISTIC_BASELINE_M} m, '
        f'parallel axes; markers of {100 * r.marker_radius_m:.0f} cm radius; blur sigma '
        f'{r.blur_sigma_px} px, noise sigma {r.noise_sigma:g} grey levels.',
        '- Travel: a CMU clip keeps its real root trajectory (`bvh_placement=\'travel\'`), '
        'only turned so that its first frame faces +x and shifted to start at the origin.',
        '- One fixed rig for the whole clip (`rig_placement=\'fit\'`): looking back along -x '
        '(the side the person faces in the first frame), at the smallest distance at which '
        'every joint of every frame (calibration start included) projects inside both images '
        '20 px from the border and no joint comes nearer than 2 m; lateral offset and height '
        'in the middle of what keeps everything in view. The scenes table gives the '
        'resulting distance and the joints\' depth range.',
        f'- Calibration start: {REALISTIC_HOLD_S:g} s in an A-pose (arms '
        f'{A_POSE_ARM_FROM_BODY_DEG:g} deg from the body, legs straight, standing where the '
        f'clip starts and facing as its first frame), then a {REALISTIC_BLEND_S:g} s blend '
        'into the first frame (slerped local rotations, lerped root, eased), then the clip. '
        'All frames are scored, the start included.',
        '',
        'The oracle row: per frame, the project\'s detector on the same images, each joint '
        'given the blob nearest its true projection (within 3 px, only where the truth says '
        'the marker is visible in that view), triangulated where labelled in both views; no '
        'tracking, no prediction. Its coverage is the coverage target; a method row\'s '
        '`(x oracle)` is its figure divided by the oracle\'s.',
        '',
        'MPJPE is over joint-frames with an estimate (TRACKED or PREDICTED), and split by '
        'state; angle RMSE is the geodesic error of the local rotations of the non-leaf '
        'joints (pelvis orientation included), leaving out the twist point markers cannot '
        'observe; coverage is the share of joint-frames with an estimate; re-acquisition '
        'counts frames from a marker being fully visible in both views again to TRACKED; '
        'ms/frame is the pipeline (or oracle) time per stereo pair, measured on 2 cores '
        'shared with other jobs (an upper bound).',
        '',
        'On the CMU clips the true local rotations are themselves fitted to the BVH (our torso '
        'is two rigid bodies where CMU\'s spine bends, `core/body/bvh.py`), and a joint '
        'without an estimate holds its angles, so even the oracle\'s angle RMSE is large '
        'there: read the angle column by its ratio to the oracle\'s.',
    ]


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-accuracy', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--duration', type=float, default=None,
                        help='seconds of motion per scene (default: 10 s procedural, whole '
                             'CMU clips; this caps both)')
    parser.add_argument('--quick', action='store_true',
                        help=f'{QUICK_DURATION_S:g} s of motion per scene (a smoke run)')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'accuracy.md')
    parser.add_argument('--only', default=None, help='run only scenes whose name contains this')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not CMU_DIR.is_dir():
        print(f'bench-accuracy: {CMU_DIR} is missing (the shared CMU clips)', file=sys.stderr)
        return 2
    duration = QUICK_DURATION_S if args.quick and args.duration is None else args.duration
    base = PipelineConfig()
    rows, scene_rows, results = [HEADER], [SCENE_HEADER], []
    print(HEADER, flush=True)
    commit = _commit()     # the code loaded now is what is measured, whatever HEAD is later
    started = time.perf_counter()
    for bench in benchmark_scenes(duration):
        if args.only and args.only not in bench.name:
            continue
        result = measure(bench, base)
        results.append(result)
        name = f'{bench.name} ({result.frames} frames)'
        for variant, scores in result.scores.items():
            rows.append(_row(name, variant, scores, result.scores[ORACLE]))
            print(rows[-1], flush=True)
        scene_rows.append(result.scene_row)
    cost_rows = ['| scene | median ms/frame | p99 ms/frame |', '|---|---|---|']
    for bench in benchmark_scenes(duration):
        if bench.name in COST_SCENES and (not args.only or args.only in bench.name):
            scene = SyntheticStereoScene(bench.config)
            cost = core_cost(scene, render_frames(scene), base)
            cost_rows.append(f'| {bench.name} | {cost.median_ms:.1f} | {cost.p99_ms:.1f} |')
    elapsed = time.perf_counter() - started
    print('\n' + '\n'.join(cost_rows))
    print('\n' + '\n'.join(scene_rows))
    targets = targets_table(results, next(iter(VARIANTS))) if results else []
    detection = detection_table(results)
    gap_rows = ['| scene | gap frames (s) | without the search: MPJPE / tracked mm / coverage % '
                '| with the search | switched to a rival |', '|---|---|---|---|---|']
    gap_rows += [row for result in results for row in result.gap_rows]
    print('\n' + '\n'.join(gap_rows))
    print('\n' + '\n'.join(detection))
    print('\n' + '\n'.join(targets))
    print(f'\nbench-accuracy took {elapsed:.0f} s', flush=True)
    options = ' '.join(part for part in (
        f'--only "{args.only}"' if args.only else '',
        '--quick' if args.quick else '',
        f'--duration {args.duration:g}' if args.duration is not None else '') if part)
    command = 'make bench-accuracy' + (f" ARGS='{options}'" if options else '')
    date = datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')
    text = '\n'.join([
        '# Accuracy benchmark',
        '',
        f'Command: `{command}`. Commit measured: {commit}. Date: {date}. Run time: '
        f'{elapsed:.0f} s on this 2-core machine (shared). 30 fps throughout.',
        '',
        *_description(),
        '',
        '## Results',
        '',
        *rows,
        '',
        '## Scenes',
        '',
        'Joints labelled at the end of the hold: TRACKED joints in the last A-pose frame '
        '(frame 0 for scenes without a calibration start).',
        '',
        *scene_rows,
        '',
        '## Cost of the per-frame core',
        '',
        'The skeleton tracker alone, replaying the LK trackers\' observations recorded in a '
        'first pass (`evaluation.core_cost`; their own time is not included). Target: median '
        '<= 5 ms, p99 <= 15 ms. Until the run at commit 087ad29 (this file as committed in '
        '3947fcd) the table also timed the per-joint reconstruction the tracker replaced, on '
        'the same observations; that reconstruction has since been removed '
        '(`docs/architecture.md`, "Departures from the target design").',
        '',
        *cost_rows,
        '',
        '## Recovery after a gap in the input',
        '',
        'Both cameras out for the frames given (they never reach the pipeline), then back; '
        'figures over the frames after the gap, to the end of the scene. Without the search '
        'the tracker goes on from the last pose; with it (`core/skeleton/search.py`) it also '
        'follows the best headings found about the last pose as rivals for '
        f'{SearchConfig().rival_frames} frames and keeps the one that explained the most '
        'markers (less a cost per radian of turn); "without" switches the search off '
        'altogether, so the search while tracking (blobs left free for a few frames) is in '
        'the "with" column too, and "switched" counts either. Every gap tried while '
        'building the search is listed.',
        '',
        *gap_rows,
        '',
        '## The marker detector at distance',
        '',
        'Realistic scenes, every third frame: markers at least 95 % visible in a view, and '
        'the share of them the default detector (`core/tracking/detection.py`) finds within '
        '3 px of the true projection. This bounds the oracle\'s coverage (and the method\'s).',
        '',
        *detection,
        '',
        '## Targets (issue 8)',
        '',
        *targets,
        '',
    ])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f'written to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
