"""Image pairs for calibration from two folders (or glob patterns) or two video files.

Pairs are (label, left image, right image) with (H, W) uint8 grey images, read lazily so a
long video is never held in memory. Folders pair their images by sorted file name order.
"""

import glob
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.errors import CalibrationError

IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.pgm', '.ppm')


def image_files(pattern: str, side: str) -> list[Path]:
    """The image files of a folder or a glob pattern, sorted by name.

    Args:
        pattern: a folder (its files with an image suffix) or a glob pattern.
        side: 'left' or 'right', for the error message.

    Raises:
        CalibrationError: not a folder nor a pattern, or no image in it.
    """
    path = Path(pattern)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    elif any(c in pattern for c in '*?['):
        files = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_file())
    else:
        raise CalibrationError(
            f'{side} images {pattern!r}: not a folder nor a glob pattern (e.g. '
            f'"left/*.png")')
    if not files:
        raise CalibrationError(
            f'{side} images {pattern!r}: no image files found (looked for '
            f'{", ".join(IMAGE_SUFFIXES)})')
    return files


@dataclass(frozen=True)
class FolderPairs:
    """Image pairs from two folders or glob patterns, paired in sorted order.

    Attributes:
        left_files, right_files: the image files, row i of each a pair.
    """

    left_files: tuple[Path, ...]
    right_files: tuple[Path, ...]

    @classmethod
    def open(cls, left: str, right: str) -> 'FolderPairs':
        """List both folders' images.

        Raises:
            CalibrationError: a folder is missing or empty, or the counts differ.
        """
        left_files = image_files(left, 'left')
        right_files = image_files(right, 'right')
        if len(left_files) != len(right_files):
            raise CalibrationError(
                f'{len(left_files)} left images ({left}) but {len(right_files)} right images '
                f'({right}): the folders must hold the same pairs, matched in sorted order')
        return cls(tuple(left_files), tuple(right_files))

    def __len__(self) -> int:
        return len(self.left_files)

    def __iter__(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for left, right in zip(self.left_files, self.right_files, strict=True):
            yield f'{left.name} | {right.name}', _read(left), _read(right)


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationError(f'{path}: cannot read the image (not an image OpenCV reads?)')
    return image


@dataclass(frozen=True)
class VideoPairs:
    """Frame pairs from two video files read in step, every ``step``-th frame.

    Attributes:
        left_path, right_path: the video files.
        step: take frames 0, step, 2 * step, ... (the others are skipped undecoded).
    """

    left_path: str
    right_path: str
    step: int = 1

    @classmethod
    def open(cls, left: str, right: str, step: int = 1) -> 'VideoPairs':
        """Check that both videos open.

        Raises:
            CalibrationError: a video cannot be opened, or ``step`` < 1.
        """
        if step < 1:
            raise CalibrationError(f'--step {step}: expected a positive frame step')
        for side, path in (('left', left), ('right', right)):
            capture = cv2.VideoCapture(str(path))
            opened = capture.isOpened()
            capture.release()
            if not opened:
                raise CalibrationError(
                    f'{side} video {path!r}: cannot be opened (missing file or a codec '
                    f'OpenCV lacks)')
        return cls(str(left), str(right), step)

    def __len__(self) -> int:
        counts = []
        for path in (self.left_path, self.right_path):
            capture = cv2.VideoCapture(path)
            counts.append(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
            capture.release()
        return max(0, (min(counts) + self.step - 1) // self.step)

    def __iter__(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        left = cv2.VideoCapture(self.left_path)
        right = cv2.VideoCapture(self.right_path)
        try:
            index = 0
            while True:
                if index % self.step:
                    if not (left.grab() and right.grab()):
                        return
                else:
                    ok_left, left_frame = left.read()
                    ok_right, right_frame = right.read()
                    if not (ok_left and ok_right):
                        return
                    yield (f'frame {index}', cv2.cvtColor(left_frame, cv2.COLOR_BGR2GRAY),
                           cv2.cvtColor(right_frame, cv2.COLOR_BGR2GRAY))
                index += 1
        finally:
            left.release()
            right.release()
