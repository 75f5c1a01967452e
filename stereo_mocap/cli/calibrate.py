"""`make calibrate`: calibrate a stereo rig from views of a chessboard or ChArUco board.

Reads two image folders (or glob patterns), two videos, or a bag's two image topics (paired
by header stamp, ``ros.bag_image_pairs``), detects the board, keeps a diverse subset of
views, fits both cameras (plumb_bob, or rational_polynomial with ``--distortion``) and their
pose, and writes ``left.yaml`` / ``right.yaml`` (camera_info, camera_calibration format, the
right P with ``Tx = -fx' * B``), ``report.md``,
``coverage.png`` and ``per_view_error.png`` into the output folder. Bad input ends with a
message naming the problem and exit status 2.

With ``--world`` it finds the rig's pose in the world instead, from image pairs of one board
lying flat on the floor in view of both cameras (``core.calibration.world``) and the rig's
calibration (``--calibration``: the folder with left.yaml / right.yaml), and writes
``world.yaml``: the triangulator's ``world_from_left_*`` parameters (z up, the origin on the
floor at the centre of the board's corner grid, x along the board's rows), to pass as
``--params-file``.
"""

import argparse
import shlex
import sys
import time
from datetime import datetime
from pathlib import Path

from stereo_mocap.cli.progress_line import ProgressLine
from stereo_mocap.core.calibration.board import BOARD_KINDS, CHARUCO, Board
from stereo_mocap.core.calibration.inputs import FolderPairs, VideoPairs
from stereo_mocap.core.calibration.report import summary_rows, write_report
from stereo_mocap.core.calibration.stereo_calibration import (
    StereoCalibrationConfig,
    calibrate_stereo,
    detect_views,
)
from stereo_mocap.core.calibration.views import ViewSelectionConfig
from stereo_mocap.core.calibration.world import world_from_floor_board
from stereo_mocap.core.errors import CalibrationError, StereoMocapError
from stereo_mocap.core.geometry.camera import DISTORTION_MODELS, PLUMB_BOB
from stereo_mocap.core.geometry.camera_info_yaml import read_stereo_calibration
from stereo_mocap.core.geometry.world_pose_yaml import write_world_pose
from stereo_mocap.core.skeleton.world import describe_world

#: The world pose file ``--world`` writes into the output folder.
WORLD_FILE = 'world.yaml'
#: ``--bag``'s image topics unless told (stereo_source's and the recorder's).
BAG_TOPICS = ('/stereo/left/image_raw', '/stereo/right/image_raw')
#: ``--bag``'s pairing tolerance unless told, seconds (the triangulator's sync_tolerance_s).
BAG_TOLERANCE_S = 0.001

_BAR_WIDTH = 30


class TextProgress:
    """A one-line text progress bar on stderr (in place on a terminal: ``ProgressLine``)."""

    def __init__(self, title: str, stream=None):
        self.title = title
        self.line = ProgressLine(stream if stream is not None else sys.stderr)
        self.started = time.perf_counter()

    def __call__(self, done: int, total: int | None) -> None:
        """Redraw the bar after ``done`` of ``total`` items (total None: unknown)."""
        elapsed = time.perf_counter() - self.started
        if total:
            filled = int(_BAR_WIDTH * min(done, total) / total)
            bar = '#' * filled + '-' * (_BAR_WIDTH - filled)
            text = f'{self.title} [{bar}] {done}/{total} {elapsed:.0f} s'
        else:
            text = f'{self.title} {done} {elapsed:.0f} s'
        self.line.update(text)

    def finish(self) -> None:
        """End the bar's line."""
        self.line.finish()


def _parse_args(argv):
    parser = argparse.ArgumentParser(
        prog='stereo_mocap calibrate',
        description='Calibrate a stereo rig from image pairs of a chessboard or ChArUco board.')
    source = parser.add_argument_group('input (two folders/globs, two videos, or a bag)')
    source.add_argument('--left', help='left images: a folder or a glob pattern')
    source.add_argument('--right', help='right images: a folder or a glob pattern')
    source.add_argument('--left-video', help='left video file')
    source.add_argument('--right-video', help='right video file')
    source.add_argument('--bag', type=Path,
                        help='a rosbag2 bag (folder, or .mcap / .db3) with both cameras\' '
                             'images (sensor_msgs/Image or CompressedImage)')
    source.add_argument('--left-topic', help=f'--bag: the left image topic (default '
                                             f'{BAG_TOPICS[0]}; .../compressed for JPEG/PNG)')
    source.add_argument('--right-topic', help=f'--bag: the right image topic (default '
                                              f'{BAG_TOPICS[1]})')
    source.add_argument('--tolerance', type=float,
                        help=f'--bag: largest left/right header stamp difference of a pair, '
                             f's (default {BAG_TOLERANCE_S:g})')
    source.add_argument('--step', type=int, default=1,
                        help='videos: use every Nth frame; bag: every Nth pair')
    board = parser.add_argument_group('board')
    board.add_argument('--board', choices=BOARD_KINDS, default='chessboard')
    board.add_argument('--cols', type=int, required=True,
                       help='chessboard: inner corners per row; charuco: squares per row')
    board.add_argument('--rows', type=int, required=True,
                       help='chessboard: inner corners per column; charuco: squares per column')
    board.add_argument('--square', type=float, required=True, help='square side, metres')
    board.add_argument('--marker', type=float, default=0.0,
                       help='charuco: marker side, metres')
    board.add_argument('--dictionary', default='DICT_4X4_50',
                       help='charuco: ArUco dictionary name (default DICT_4X4_50)')
    fit = parser.add_argument_group('fit')
    fit.add_argument('--max-views', type=int, default=40,
                     help='most views kept, fitted + held out (default 40)')
    fit.add_argument('--min-views', type=int, default=8,
                     help='fewest fitted views accepted (default 8)')
    fit.add_argument('--holdout', type=float, default=0.2,
                     help='share of the kept views held out for the epipolar check (0.2)')
    fit.add_argument('--distortion', choices=tuple(DISTORTION_MODELS), default=PLUMB_BOB,
                     help='lens model: plumb_bob (k1, k2, [k3], p1, p2; default) or '
                          'rational_polynomial (k1-k6, p1, p2; for wide lenses)')
    fit.add_argument('--radial', type=int, choices=(2, 3), default=2,
                     help='plumb_bob radial terms: 2 (k1, k2) or 3 (k1, k2, k3); with '
                          'rational_polynomial, those of the plumb_bob fit it starts from')
    fit.add_argument('--no-tangential', action='store_true', help='fix p1 = p2 = 0')
    world = parser.add_argument_group('world pose (--world)')
    world.add_argument('--world', action='store_true',
                       help='find the rig\'s pose in the world from a board lying on the '
                            'floor (instead of calibrating the cameras); writes world.yaml')
    world.add_argument('--calibration', type=Path, default=None,
                       help='--world: the folder with the rig\'s <left-name>.yaml and '
                            '<right-name>.yaml (what calibrate wrote)')
    out = parser.add_argument_group('output')
    out.add_argument('--left-name', default='left', help='left camera_name (default left)')
    out.add_argument('--right-name', default='right', help='right camera_name (default right)')
    out.add_argument('--out', type=Path, default=None,
                     help='output folder (default runs/<date>-<time>-calibration/; '
                          '--world: the --calibration folder)')
    args = parser.parse_args(argv)
    folders = args.left is not None or args.right is not None
    videos = args.left_video is not None or args.right_video is not None
    bag = args.bag is not None
    if folders + videos + bag != 1 or (folders and None in (args.left, args.right)) or (
            videos and None in (args.left_video, args.right_video)):
        parser.error('give one input: --left and --right (folders or globs), --left-video and '
                     '--right-video, or --bag (with --left-topic and --right-topic)')
    bag_only = [name for name in ('left_topic', 'right_topic', 'tolerance')
                if getattr(args, name) is not None]
    if bag_only and not bag:
        parser.error(f'--{bag_only[0].replace("_", "-")} goes with --bag')
    if args.board == CHARUCO and args.marker <= 0:
        parser.error('--board charuco needs --marker (the marker side, metres)')
    if args.world and args.calibration is None:
        parser.error('--world needs --calibration: the folder with the rig\'s left.yaml and '
                     'right.yaml (make calibrate writes them)')
    return args


def main(argv=None) -> int:
    """Entry point: 0 on success, 2 on bad input (the message names the problem)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parse_args(argv)
    if args.world:
        return _world(args, argv)
    try:
        board = Board(args.board, args.cols, args.rows, args.square, args.marker,
                      args.dictionary)
        config = StereoCalibrationConfig(
            min_views=args.min_views, distortion_model=args.distortion,
            radial_coefficients=args.radial,
            fix_tangential=args.no_tangential, left_name=args.left_name,
            right_name=args.right_name,
            selection=ViewSelectionConfig(max_views=args.max_views,
                                          holdout_share=args.holdout))
        pairs = _pairs(args)
        progress = TextProgress('detecting the board')
        started = time.perf_counter()
        try:
            views = detect_views(pairs, board, config.detection, progress, len(pairs))
        finally:
            progress.finish()
        calibration = calibrate_stereo(views, board, config)
        out = args.out or Path('runs') / f'{datetime.now():%Y%m%d-%H%M%S}-calibration'
        out.mkdir(parents=True, exist_ok=True)
        left_yaml, right_yaml = out / f'{args.left_name}.yaml', out / f'{args.right_name}.yaml'
        calibration.write_camera_infos(left_yaml, right_yaml)
        command = 'python -m stereo_mocap.cli.calibrate ' + shlex.join(argv)
        written = write_report(out, calibration, command)
    except (StereoMocapError, OSError) as error:
        print(f'calibrate: {error}', file=sys.stderr)
        return 2
    for name, value in summary_rows(calibration):
        print(f'{name}: {value}')
    print(f'Calibrated in {time.perf_counter() - started:.1f} s; written to {out.resolve()}/: '
          f'{left_yaml.name}, {right_yaml.name}, ' + ', '.join(p.name for p in written))
    return 0


def _pairs(args):
    """The input's image pairs: two folders / globs, two videos, or a bag's two topics."""
    if args.left is not None:
        return FolderPairs.open(args.left, args.right)
    if args.bag is not None:
        # Imported here: the bag reader loads rclpy and the message packages, which a
        # folder or video input does not need (about 2 s on this machine).
        from stereo_mocap.ros.bag_image_pairs import BagImagePairs

        pairs = BagImagePairs.open(
            args.bag, args.left_topic or BAG_TOPICS[0], args.right_topic or BAG_TOPICS[1],
            BAG_TOLERANCE_S if args.tolerance is None else args.tolerance, args.step)
        print(pairs.describe(), file=sys.stderr)
        return pairs
    return VideoPairs.open(args.left_video, args.right_video, args.step)


def _world(args, argv) -> int:
    """``--world``: the rig's pose from a floor board, written as ``world.yaml``."""
    try:
        board = Board(args.board, args.cols, args.rows, args.square, args.marker,
                      args.dictionary)
        folder = args.calibration
        left_yaml = folder / f'{args.left_name}.yaml'
        right_yaml = folder / f'{args.right_name}.yaml'
        for path in (left_yaml, right_yaml):
            if not path.is_file():
                raise CalibrationError(
                    f'--calibration {folder}: no {path.name} there (calibrate the rig first: '
                    f'make calibrate writes {args.left_name}.yaml and {args.right_name}.yaml)')
        rig = read_stereo_calibration(left_yaml, right_yaml)
        pairs = _pairs(args)
        progress = TextProgress('finding the floor board')
        try:
            found = world_from_floor_board(pairs, board, rig, progress, len(pairs))
        finally:
            progress.finish()
        out = args.out or folder
        out.mkdir(parents=True, exist_ok=True)
        command = 'python -m stereo_mocap.cli.calibrate ' + shlex.join(argv)
        path = write_world_pose(out / WORLD_FILE, found.world_from_left, (
            f'The rig\'s pose in the world (z up; origin on the floor at the centre of the '
            f'board\'s corner grid; x along its rows),\n'
            f'from {found.used_pairs} of {found.pairs} pairs of a {board.describe()} on the '
            f'floor, {found.corners} corners,\n'
            f'reprojection RMS {found.reprojection_rms_px:.3f} px; '
            f'{describe_world(found.world_from_left)}.\n'
            f'Written on {datetime.now():%Y-%m-%d %H:%M} by: {command}\n'
            f'Use: --ros-args --params-file {WORLD_FILE} (the triangulator).'))
    except (StereoMocapError, OSError) as error:
        print(f'calibrate --world: {error}', file=sys.stderr)
        return 2
    print(f'board found in both cameras in {found.used_pairs} of {found.pairs} pairs, '
          f'{found.corners} corners, reprojection RMS {found.reprojection_rms_px:.3f} px, '
          f'corners {1000 * found.residual_rms_m:.1f} mm RMS off the board plane fit')
    print(f'{describe_world(found.world_from_left)}')
    print(f'Written to {path.resolve()}: pass it to the triangulator with --params-file')
    return 0


if __name__ == '__main__':
    sys.exit(main())
