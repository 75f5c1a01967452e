"""`make bench-compressed`: what compressed images cost and save, per 640 x 480 mono8 frame.

For each scene (the default demo's: no noise or blur; and a realistic one: noise sigma 3,
blur sigma 0.8 px, as ``SceneConfig.realistic``) it renders frames of the left camera,
encodes each as JPEG (quality 90) and PNG (zlib level 3, image_transport's defaults) with
``ros.conversions.array_to_compressed`` and decodes it with ``compressed_to_array`` (the
tracker's path: ``cv2.imdecode`` to mono8). Printed per scene and codec: the median encode
and decode time per frame (ms, wall clock, one thread), the mean size per frame (KB), the
stereo stream at 30 fps (MB/s, both cameras) against raw mono8, and the largest and mean
grey-level error of the decoded image.

Timing is of this machine, not asserted anywhere: the figures go into the README.
"""

import argparse
import statistics
import sys
import time

import numpy as np

from stereo_mocap.core.scene.renderer import RenderOptions
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.ros import conversions

SCENES = {
    'demo (no noise)': RenderOptions(),
    'realistic (noise 3, blur 0.8)': RenderOptions(noise_sigma=3.0, blur_sigma_px=0.8),
}


def measure(images: list[np.ndarray], fmt: str, repeats: int = 3) -> dict:
    """Encode and decode every image ``repeats`` times; the figures of one codec.

    Args:
        images: (H, W) uint8 frames.
        fmt: 'jpeg' or 'png'.
        repeats: timing passes (the median over all frames and passes is reported).

    Returns:
        encode_ms, decode_ms (median per frame), size_kb (mean per frame), max_error and
        mean_error (grey levels, decoded vs the original).
    """
    encode, decode, sizes, max_error, mean_error = [], [], [], 0, []
    for _ in range(repeats):
        for image in images:
            started = time.perf_counter()
            msg = conversions.array_to_compressed(image, fmt, 0, 'camera')
            encode.append(time.perf_counter() - started)
            started = time.perf_counter()
            decoded = conversions.compressed_to_array(msg, expected_size=image.shape[::-1])
            decode.append(time.perf_counter() - started)
            sizes.append(len(msg.data))
            error = np.abs(decoded.astype(np.int16) - image)
            max_error = max(max_error, int(error.max()))
            mean_error.append(float(error.mean()))
    return {'encode_ms': 1e3 * statistics.median(encode),
            'decode_ms': 1e3 * statistics.median(decode),
            'size_kb': statistics.fmean(sizes) / 1e3, 'max_error': max_error,
            'mean_error': statistics.fmean(mean_error)}


def main(argv=None) -> int:
    """Print the table (markdown) for ``--frames`` frames of each scene."""
    parser = argparse.ArgumentParser(prog='bench_compressed', description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=30, help='frames per scene (default 30)')
    parser.add_argument('--fps', type=float, default=30.0,
                        help='stream rate for the MB/s column (default 30)')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    print('| scene | codec | encode ms | decode ms | KB / frame | stereo MB/s at '
          f'{args.fps:g} fps | max / mean error (grey levels) |')
    print('|---|---|---|---|---|---|---|')
    for name, render in SCENES.items():
        scene = SyntheticStereoScene(SceneConfig(render=render))
        step = max(1, scene.num_frames // args.frames)
        images = [scene.frame(i).left_image for i in range(0, scene.num_frames, step)]
        images = images[:args.frames]
        raw_kb = images[0].nbytes / 1e3
        print(f'| {name} | raw mono8 | - | - | {raw_kb:.0f} | {2 * raw_kb * args.fps / 1e3:.1f} '
              f'| 0 |')
        for fmt in conversions.COMPRESSED_FORMATS:
            m = measure(images, fmt)
            print(f'| {name} | {fmt} | {m["encode_ms"]:.2f} | {m["decode_ms"]:.2f} | '
                  f'{m["size_kb"]:.1f} | {2 * m["size_kb"] * args.fps / 1e3:.2f} | '
                  f'{m["max_error"]} / {m["mean_error"]:.2f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
