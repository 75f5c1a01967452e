"""`make bench-accuracy`: the in-process pipeline against ground truth on the benchmark scenes.

Each scene is rendered once and run three times: the full method, single-level LK
(``maxLevel=0``) and no occlusion prediction, so the table shows what the pyramid and the
prediction buy. Prints the table and writes it, with the command and the commit measured, to
``benchmarks/results/accuracy.md``.
"""

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from stereo_mocap.core.evaluation import Scores, render_frames, run_scene, score
from stereo_mocap.core.pipeline import PipelineConfig
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene

REPO_ROOT = Path(__file__).resolve().parents[2]
CMU_DIR = REPO_ROOT.parent / 'shared' / 'data' / 'real' / 'cmu_mocap_bvh'
NOISY = RenderOptions(noise_sigma=5.0, blur_sigma_px=1.0)


@dataclass(frozen=True)
class BenchScene:
    """One benchmark row: a name and the scene it renders."""

    name: str
    config: SceneConfig


def benchmark_scenes(duration_s: float) -> list[BenchScene]:
    """The synthetic scenes and the shared CMU clips (rendered by the same scene)."""
    scenes = [
        BenchScene('walk (clean)', SceneConfig(motion='walk', duration_s=duration_s)),
        BenchScene('walk, noise+blur', SceneConfig(motion='walk', duration_s=duration_s,
                                                   render=NOISY)),
        BenchScene('arm_wave (fast swings), noise+blur',
                   SceneConfig(motion='arm_wave', duration_s=duration_s, render=NOISY)),
        BenchScene('turn 360, noise+blur', SceneConfig(motion='turn', duration_s=duration_s,
                                                       render=NOISY)),
        BenchScene('squat_jump, noise+blur',
                   SceneConfig(motion='squat_jump', duration_s=duration_s, render=NOISY)),
    ]
    for clip in ('02_01_walk', 'run_excerpt_npybvh_example', '131_01_start_walk_stop_mj_style'):
        path = CMU_DIR / f'{clip}.bvh'
        scenes.append(BenchScene(f'CMU {clip}', SceneConfig(bvh_path=str(path),
                                                           duration_s=duration_s)))
    return scenes


VARIANTS = {
    'method': lambda c: c,
    # Plain single-level LK: no pyramid, and no constant-velocity start guess either.
    'maxLevel=0': lambda c: replace(c, tracker=replace(c.tracker, pyramid_levels=1,
                                                       predict_motion=False)),
    'no prediction': lambda c: replace(
        c, reconstruction=replace(c.reconstruction, predictor='none')),
    # Both: the 2D tracker has neither the pyramid nor motion-compensated hints to lean on.
    'maxLevel=0, no prediction': lambda c: replace(
        c, tracker=replace(c.tracker, pyramid_levels=1, predict_motion=False),
        reconstruction=replace(c.reconstruction, predictor='none')),
}


def _row(scene: str, variant: str, s: Scores) -> str:
    reacq = ('-' if s.reappearances == 0
             else f'{s.reacquisition_mean_frames:.1f} / {s.reacquisition_max_frames:.0f}')
    return (f'| {scene} | {variant} | {s.mpjpe_mean_mm:.1f} | {s.mpjpe_p95_mm:.1f} | '
            f'{s.angle_rmse_deg:.2f} | {s.tracked_pct:.1f} / {s.predicted_pct:.1f} / '
            f'{s.lost_pct:.1f} | {s.swaps} | {reacq} ({s.reappearances}) | '
            f'{s.ms_per_frame:.1f} |')


HEADER = ('| scene | variant | MPJPE mean (mm) | MPJPE p95 (mm) | angle RMSE (deg) | '
          '% tracked / predicted / lost | swaps | re-acquisition mean / max frames (events) '
          '| pipeline ms/frame |\n|---|---|---|---|---|---|---|---|---|')


def _commit() -> str:
    try:
        out = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() + (' (with uncommitted changes)' if dirty.stdout else '')
    except (OSError, subprocess.SubprocessError):
        return 'unknown'


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-accuracy', description=__doc__)
    parser.add_argument('--duration', type=float, default=10.0, help='seconds per scene')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'accuracy.md')
    parser.add_argument('--only', default=None, help='run only scenes whose name contains this')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not CMU_DIR.is_dir():
        print(f'bench-accuracy: {CMU_DIR} is missing (the shared CMU clips)', file=sys.stderr)
        return 2
    base = PipelineConfig()
    rows = [HEADER]
    print(HEADER, flush=True)
    started = time.perf_counter()
    for bench in benchmark_scenes(args.duration):
        if args.only and args.only not in bench.name:
            continue
        scene = SyntheticStereoScene(bench.config)
        frames = render_frames(scene)
        for variant, make in VARIANTS.items():
            result = score(run_scene(scene, make(base), frames))
            rows.append(_row(f'{bench.name} ({len(frames)} frames)', variant, result))
            print(rows[-1], flush=True)
    elapsed = time.perf_counter() - started
    command = 'make bench-accuracy' + (f' ARGS="--only {args.only}"' if args.only else '')
    text = '\n'.join([
        '# Accuracy benchmark',
        '',
        f'Command: `{command}` (scenes of {args.duration:g} s at 30 fps, 640x480, baseline '
        f'0.3 m, person about 3 m away). Commit measured: {_commit()}. Run time: '
        f'{elapsed:.0f} s on this 2-core machine.',
        '',
        'Noise+blur: Gaussian pixel noise sigma 5 grey levels and blur sigma 1 px. MPJPE is '
        'over joint-frames with an estimate (TRACKED or PREDICTED); angle RMSE is the '
        'geodesic error of the local rotations of the non-leaf joints (pelvis orientation '
        'included), leaving out the twist point markers cannot observe (about a straight '
        'limb, or the neck). Re-acquisition: frames from a marker being fully visible in both '
        'views again to TRACKED. Baselines: plain single-level LK (`maxLevel=0`, no '
        'constant-velocity start guess), no occlusion prediction, and both together.',
        '',
        *rows,
        '',
    ])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f'\nwritten to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
