"""`make example-videos`: the synthetic scene as two cameras' video files, for trying the tools.

Stands in for a real rig in the README's walk-through ("from two cameras to
/skeleton/joint_states"): writes into the output folder, all 640 x 480 mono FFV1 (lossless)
AVI files from the scene's rig (f = 500 px, B = 0.3 m, 3 m from the person, 1.1 m up):

- ``calib_left.avi`` / ``calib_right.avi``: a 9 x 6 chessboard (40 mm squares) held at
  ``--board-poses`` places, distances and tilts (for ``make calibrate``);
- ``floor_left.avi`` / ``floor_right.avi``: a 5 x 8 chessboard (200 mm squares) lying on the
  floor at the scene's world origin, its x along the world's x (for ``calibrate --world``);
- ``left.avi`` / ``right.avi``: the person (``--motion``, ``--duration``), at 30 fps, with
  the realistic sessions' images (2 cm markers, blur sigma 0.8 px, noise sigma 3 grey levels);
- ``ground_truth.npz``: ``joints_world`` (F, 16, 3) metres per video frame, and the rig's
  true ``world_from_left`` / ``left_position``.
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.calibration.board import Board
from stereo_mocap.core.calibration.synthetic import (
    floor_board_pose,
    random_board_poses,
    render_stereo_views,
)
from stereo_mocap.core.scene.session import REALISTIC_RENDER
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene

#: The boards the videos show, as ``calibrate`` takes them (kind, cols, rows, square m).
CALIBRATION_BOARD = ('chessboard', 9, 6, 0.04)
FLOOR_BOARD = ('chessboard', 5, 8, 0.2)
VIDEO_FPS = 30.0


def _write_pair(folder: Path, stem: str, pairs) -> None:
    """Write (left, right) (H, W) uint8 image pairs as ``<stem>left.avi``/``<stem>right.avi``."""
    writers = {}
    for left, right in pairs:
        for side, image in (('left', left), ('right', right)):
            if side not in writers:
                path = folder / f'{stem}{side}.avi'
                writers[side] = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'FFV1'),
                                                VIDEO_FPS, (image.shape[1], image.shape[0]),
                                                False)
                if not writers[side].isOpened():
                    raise OSError(f'{path}: OpenCV cannot write FFV1 video here')
            writers[side].write(image)
    for writer in writers.values():
        writer.release()


def example_scene_config(motion: str = 'walk', duration_s: float = 2.0,
                         seed: int = 0) -> SceneConfig:
    """The person's scene: the built-in rig, realistic images (2 cm markers, blur, noise)."""
    return SceneConfig(motion=motion, duration_s=duration_s, fps=VIDEO_FPS, seed=seed,
                       render=REALISTIC_RENDER)


def write_example_videos(out: Path, motion: str = 'walk', duration_s: float = 2.0,
                         board_poses: int = 20, seed: int = 0) -> SyntheticStereoScene:
    """Render the three video pairs and the ground truth into ``out``; returns the scene."""
    out.mkdir(parents=True, exist_ok=True)
    scene = SyntheticStereoScene(example_scene_config(motion, duration_s, seed))
    board = Board(*CALIBRATION_BOARD)
    poses = random_board_poses(scene.rig, board, board_poses, seed=seed)
    _write_pair(out, 'calib_', render_stereo_views(scene.rig, board, poses))
    floor = Board(*FLOOR_BOARD)
    pose = floor_board_pose(floor, (scene.world_from_left, scene.left_position))
    _write_pair(out, 'floor_', render_stereo_views(scene.rig, floor, [pose] * 5))
    frames = list(scene)
    _write_pair(out, '', ((f.left_image, f.right_image) for f in frames))
    np.savez(out / 'ground_truth.npz',
             joints_world=np.stack([f.truth.joints_world for f in frames]),
             world_from_left=scene.world_from_left, left_position=scene.left_position)
    return scene


def main(argv=None) -> int:
    """Entry point: 0 on success, 2 when a video cannot be written."""
    parser = argparse.ArgumentParser(
        prog='stereo_mocap example-videos',
        description='Render the synthetic scene as two cameras\' calibration, floor-board and '
                    'person videos.')
    parser.add_argument('--out', type=Path, default=Path('runs/example'),
                        help='output folder (default runs/example)')
    parser.add_argument('--motion', default='walk', help='the person\'s motion (default walk)')
    parser.add_argument('--duration', type=float, default=2.0,
                        help='seconds of the person (default 2)')
    parser.add_argument('--board-poses', type=int, default=20,
                        help='calibration board poses (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        write_example_videos(args.out, args.motion, args.duration, args.board_poses, args.seed)
    except OSError as error:
        print(f'example-videos: {error}', file=sys.stderr)
        return 2
    print(f'Written to {args.out.resolve()}/: calib_{{left,right}}.avi, '
          f'floor_{{left,right}}.avi, {{left,right}}.avi, ground_truth.npz')
    return 0


if __name__ == '__main__':
    sys.exit(main())
