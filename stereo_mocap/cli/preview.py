"""`make preview`: render the built-in synthetic stereo scene and write a preview to a folder.

The run folder holds ``preview.mp4`` (left | right, ground-truth markers drawn: green where
the marker is visible in that view, red where it is hidden), one PNG a second, the rig's
camera_info YAMLs and ``ground_truth.npz``. No ROS graph is involved (``make demo`` runs it).
"""

import argparse
import sys
import time
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.body.skeleton import SEGMENTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import write_stereo_calibration
from stereo_mocap.core.scene.motions import MOTIONS
from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, StereoFrame, SyntheticStereoScene

_VISIBLE = (80, 220, 80)   # BGR
_HIDDEN = (60, 60, 230)


def _annotate(image: np.ndarray, pixels: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """BGR copy of a mono8 view with the ground-truth skeleton drawn over it."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    finite = np.all(np.isfinite(pixels), axis=1)
    for parent, child in SEGMENTS:
        if finite[parent] and finite[child]:
            a = tuple(int(round(c)) for c in pixels[parent])
            b = tuple(int(round(c)) for c in pixels[child])
            cv2.line(out, a, b, (150, 110, 40), 1, cv2.LINE_AA)
    for j in np.flatnonzero(finite):
        centre = tuple(int(round(c)) for c in pixels[j])
        cv2.circle(out, centre, 7, _VISIBLE if visible[j] else _HIDDEN, 1, cv2.LINE_AA)
    return out


def preview_image(frame: StereoFrame) -> np.ndarray:
    """(H, 2W, 3) BGR side-by-side preview of one stereo frame with its ground truth."""
    t = frame.truth
    left = _annotate(frame.left_image, t.pixels_left, t.visible_left)
    right = _annotate(frame.right_image, t.pixels_right, t.visible_right)
    pair = np.hstack([left, right])
    label = (f'frame {t.frame_index}  t={t.stamp_s:.2f}s  visible L {int(t.visible_left.sum())}'
             f'/16  R {int(t.visible_right.sum())}/16')
    cv2.putText(pair, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1,
                cv2.LINE_AA)
    return pair


def _parse_args(argv):
    parser = argparse.ArgumentParser(
        prog='stereo_mocap preview',
        description='Render the built-in synthetic stereo scene and write a preview.')
    parser.add_argument('--motion', default='walk', choices=sorted(MOTIONS))
    parser.add_argument('--bvh', default=None, help='play back this BVH file instead')
    parser.add_argument('--duration', type=float, default=None,
                        help='seconds (default: 10 s, or the whole BVH)')
    parser.add_argument('--fps', type=float, default=30.0)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--body-height', type=float, default=1.75, help='metres')
    parser.add_argument('--noise', type=float, default=0.0, help='pixel noise sigma, grey levels')
    parser.add_argument('--blur', type=float, default=0.0, help='Gaussian blur sigma, pixels')
    parser.add_argument('--out', type=Path, default=Path('runs'),
                        help='parent folder of the run folder (default: runs/)')
    return parser.parse_args(argv)


def main(argv=None) -> int:
    """Entry point (also the ``preview`` console script)."""
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    config = SceneConfig(
        motion=args.motion, bvh_path=args.bvh, duration_s=args.duration, fps=args.fps,
        seed=args.seed, body_height_m=args.body_height,
        render=RenderOptions(noise_sigma=args.noise, blur_sigma_px=args.blur))
    try:
        scene = SyntheticStereoScene(config)
    except StereoMocapError as error:
        print(f'preview: {error}', file=sys.stderr)
        return 2
    name = Path(args.bvh).stem if args.bvh else args.motion
    run_dir = args.out / f'{datetime.now():%Y%m%d-%H%M%S}-{name}'
    run_dir.mkdir(parents=True, exist_ok=True)
    write_stereo_calibration(scene.rig, run_dir / 'left.yaml', run_dir / 'right.yaml')

    width, height = scene.rig.left.size
    video = cv2.VideoWriter(str(run_dir / 'preview.mp4'), cv2.VideoWriter_fourcc(*'mp4v'),
                            scene.fps, (2 * width, height))
    truth = {key: [] for key in ('joints_world', 'pixels_left', 'pixels_right', 'visible_left',
                                 'visible_right', 'local_rotations', 'root_position')}
    png_every = max(1, int(round(scene.fps)))
    started = time.perf_counter()
    render_s = 0.0
    for index in range(scene.num_frames):
        t0 = time.perf_counter()
        frame = scene.frame(index)
        render_s += time.perf_counter() - t0
        preview = preview_image(frame)
        video.write(preview)
        if index % png_every == 0:
            cv2.imwrite(str(run_dir / f'frame_{index:05d}.png'), preview)
        for key, values in truth.items():
            values.append(getattr(frame.truth, key))
    video.release()
    np.savez_compressed(run_dir / 'ground_truth.npz', fps=scene.fps,
                        **{key: np.stack(values) for key, values in truth.items()})
    elapsed = time.perf_counter() - started
    print(f'Rendered {scene.num_frames} stereo frames of "{name}" '
          f'({width}x{height}, {scene.fps:g} fps) in {elapsed:.1f} s; '
          f'render {1000.0 * render_s / scene.num_frames:.1f} ms per stereo frame.')
    print(f'Preview written to {run_dir.resolve()}/ (preview.mp4, frame_*.png, left.yaml, '
          f'right.yaml, ground_truth.npz)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
