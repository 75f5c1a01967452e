"""`make bench-calibration`: the calibration's accuracy on synthetic boards through known rigs.

Cases: parallel and converged (6 deg toe-in) rigs, 640 x 480, f = 600 px, B = 0.3 m, plumb_bob
distortion at two levels, chessboard and ChArUco boards, 25 poses each; rendered with the
supersampled renderer of ``core/calibration/synthetic.py`` (1 grey level of noise). Writes
``benchmarks/results/calibration.md``; the hand-written sections already in that file (from its
first ``## `` heading on) are kept.
"""

import argparse
import platform
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

from stereo_mocap.cli.bench_accuracy import _commit
from stereo_mocap.cli.bench_graph import write_results
from stereo_mocap.core.calibration.board import Board
from stereo_mocap.core.calibration.stereo_calibration import calibrate_stereo, detect_views
from stereo_mocap.core.calibration.synthetic import (
    distorted_rig,
    random_board_poses,
    render_stereo_views,
)
from stereo_mocap.core.geometry.stereo import StereoRig

FOCAL_PX = 600.0
BASELINE_M = 0.3
BOARDS = {'chessboard 9x6, 40 mm': Board('chessboard', 9, 6, 0.04),
          'ChArUco 7x5, 50/35 mm': Board('charuco', 7, 5, 0.05, 0.035)}
DISTORTION = {'k1 -0.16/-0.12': ([-0.16, 0.03, 0.0012, -0.0008, 0.0],
                                 [-0.12, 0.02, -0.0006, 0.001, 0.0]),
              'k1 -0.30/-0.25': ([-0.30, 0.09, 0.0015, -0.001, 0.0],
                                 [-0.25, 0.07, -0.001, 0.0012, 0.0])}
RIGS = {'parallel': 0.0, 'converged 6 deg': 6.0}


def _case(rig_name, vergence, distortion_name, board_name, poses_count, seed):
    left_d, right_d = DISTORTION[distortion_name]
    rig = distorted_rig(StereoRig.converged(640, 480, FOCAL_PX, BASELINE_M, vergence),
                        FOCAL_PX, (5.0, -4.0), left_d, right_d)
    board = BOARDS[board_name]
    images = render_stereo_views(rig, board, random_board_poses(rig, board, poses_count, seed))
    started = time.perf_counter()
    views = detect_views([(str(i), a, b) for i, (a, b) in enumerate(images)], board)
    calibration = calibrate_stereo(views, board)
    seconds = time.perf_counter() - started
    f_error = max(abs(c.camera_matrix[i, i] / FOCAL_PX - 1)
                  for c in (calibration.rig.left, calibration.rig.right) for i in (0, 1))
    epipolar = calibration.held_out_epipolar_px
    # Too few views to hold any out (a short --poses run): no held-out figure.
    held_out = (f'{np.median(epipolar):.3f} / {np.percentile(epipolar, 95):.3f}'
                if epipolar.size else 'none held out')
    return (f'| {rig_name} | {distortion_name} | {board_name} | {len(images)} / '
            f'{len(views.both)} / {len(calibration.selection.fit)} + '
            f'{len(calibration.selection.held_out)} | {calibration.rms_left:.3f} / '
            f'{calibration.rms_right:.3f} / {calibration.rms_stereo:.3f} | '
            f'{100 * f_error:.3f} | {100 * (calibration.rig.baseline_m / BASELINE_M - 1):+.3f} | '
            f'{held_out} | {seconds:.1f} |')


def main(argv=None) -> int:
    """Run every case and write the results table."""
    parser = argparse.ArgumentParser(prog='stereo_mocap bench-calibration')
    parser.add_argument('--poses', type=int, default=25, help='board poses per case')
    parser.add_argument('--out', type=Path, default=Path('benchmarks/results/calibration.md'))
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    commit = _commit()
    rows = []
    seed = 0
    for rig_name, vergence in RIGS.items():
        for distortion_name in DISTORTION:
            for board_name in BOARDS:
                seed += 1
                rows.append(_case(rig_name, vergence, distortion_name, board_name,
                                  args.poses, seed))
                print(rows[-1], flush=True)
    text = '\n'.join([
        '# Stereo calibration accuracy (synthetic)', '',
        f'Command: `make bench-calibration` (`python -m stereo_mocap.cli.bench_calibration '
        f'--poses {args.poses}`)  ',
        f'Commit: {commit}; date: {date.today().isoformat()}; machine: this 2-core machine, '
        f'shared (Python {platform.python_version()}).', '',
        f'Each case renders {args.poses} board poses (varied in position, 0.7-1.5 m distance, '
        f'tilts up to 35 deg) through a known rig: 640 x 480, f = {FOCAL_PX:g} px, principal '
        f'point 5/-4 px off centre, B = {BASELINE_M:g} m, the plumb_bob distortion listed '
        f'(left/right k1; small k2, p1, p2), supersampled 2 x 2 and 1 grey level of noise. The '
        f'tool then detects the board, selects views, holds out 20 % of them and fits '
        f'(plumb_bob, k1, k2, p1, p2). f error: the largest of fx, fy of both cameras. Time: '
        f'detection + fit (rendering excluded).', '',
        '| rig | distortion | board | pairs / board in both / fitted + held out | '
        'RMS left / right / stereo px | f error % | baseline error % | '
        'held-out epipolar median / p95 px | time s |',
        '|---|---|---|---|---|---|---|---|---|',
        *rows, '',
        'Targets (issue 9): f within 0.5 %, baseline within 1 %, RMS < 0.3 px.', ''])
    write_results(args.out, text, kept='\n## ')
    print(f'written {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
