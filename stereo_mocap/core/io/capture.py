"""Stereo frame capture: cameras, video files and image folders, stamped and paired.

ROS-free (``stereo_source`` publishes what this module reads). Images are (H, W) uint8 grey
or (H, W, 3) uint8 BGR (``colour``); stamps are integer nanoseconds.

Two ways to get pairs:

- ``LiveStereoCapture`` (cameras): one thread per ``VideoCaptureReader``, so each camera
  delivers at its own pace; each frame is stamped on the host clock (``time.time_ns``) the
  moment ``grab()`` returns, before it is decoded, and the two streams are paired by nearest
  stamp within a tolerance with ``core.sync.StampPairer``. A side-by-side camera is one
  reader whose frames are split in halves, both halves with the frame's stamp. Frames that
  fail to read, pairs the consumer did not take in time and frames left unpaired are counted
  (``CaptureStats``). A regular file opened as a "device" goes through exactly this code
  (open, read, stamp, pair); only, since a file would decode as fast as the CPU allows, its
  thread paces it at the file's (or the requested) fps, as a camera paces itself.
- ``PlaybackPairs`` (video files, image folders): frames read in lock step, the right stream
  ``right_offset_frames`` ahead of the left, between ``start_s`` and ``end_s``, looping if
  asked. Stamps come from the frame count and the fps (``stamp_offset_ns``); the caller adds
  the origin and paces the pairs.
"""

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

# The calibration tool's folder listing: the same folders and patterns work for both.
from stereo_mocap.core.calibration.inputs import image_files
from stereo_mocap.core.errors import CaptureError
from stereo_mocap.core.sync import SIDES, StampPair, StampPairer

_NS_PER_S = 1_000_000_000


# ------------------------------------------------------------------------------ images


def parse_device(text: str) -> int | str:
    """A device as ``cv2.VideoCapture`` takes it: '0' -> index 0, anything else a path."""
    text = str(text).strip()
    return int(text) if text.isdigit() else text


def to_output(image: np.ndarray, colour: bool) -> np.ndarray:
    """An image in the published layout: (H, W) grey, or (H, W, 3) BGR if ``colour``.

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA, uint8.
        colour: BGR output instead of grey.

    Raises:
        CaptureError: not a uint8 image of one of those shapes.
    """
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (
            image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise CaptureError(f'expected a uint8 (H, W[, 1|3|4]) image, got {image.shape} '
                           f'{image.dtype}')
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if colour else image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR if colour else cv2.COLOR_BGRA2GRAY)
    return image if colour else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def split_side_by_side(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left and right halves of a side-by-side frame (views, no copy).

    Args:
        image: (H, 2W[, C]); the left camera's image is the left half.

    Raises:
        CaptureError: an odd width (the halves would differ).
    """
    width = image.shape[1]
    if width % 2:
        raise CaptureError(f'side-by-side frame of odd width {width}: expected two halves of '
                           f'equal width')
    half = width // 2
    return image[:, :half], image[:, half:]


def image_size(image: np.ndarray) -> tuple[int, int]:
    """(width, height) of an image, in pixels."""
    return int(image.shape[1]), int(image.shape[0])


# ------------------------------------------------------------------------------ readers


@dataclass(frozen=True)
class DeviceSettings:
    """What to ask a camera for; 0 (or negative for exposure / gain) leaves the default.

    Each is set through ``cv2.VideoCapture.set``; backends refuse what they cannot do (the
    reader lists those in ``refused``). Exposure and gain units are the backend's (V4L2:
    exposure in 100 us steps).

    Attributes:
        width, height: frame size, pixels (of the whole frame, for a side-by-side camera).
        fps: frames per second.
        exposure: manual exposure (negative: automatic, untouched).
        gain: gain (negative: untouched).
        fourcc: pixel format, e.g. 'MJPG' (USB cameras need it for high frame rates); ''
            leaves the default.
    """

    width: int = 0
    height: int = 0
    fps: float = 0.0
    exposure: float = -1.0
    gain: float = -1.0
    fourcc: str = ''

    def __post_init__(self):
        if self.width < 0 or self.height < 0 or self.fps < 0:
            raise CaptureError(f'camera width, height and fps must be >= 0 (0: the device '
                               f'default), got {self.width}, {self.height}, {self.fps}')
        if self.fourcc and len(self.fourcc) != 4:
            raise CaptureError(f'camera fourcc {self.fourcc!r}: expected 4 characters, e.g. '
                               f'MJPG, or "" for the default')


class VideoCaptureReader:
    """One ``cv2.VideoCapture``: a camera (index or /dev/videoN) or a video file.

    Args:
        source: a device index, a device path or a video file.
        settings: what to ask a camera for (ignored for files, which have their own).
        what: how errors name it (``'left camera'``, ``'left video'``).

    Raises:
        CaptureError: it cannot be opened.
    """

    def __init__(self, source: int | str, settings: DeviceSettings = DeviceSettings(),
                 what: str = 'camera'):
        self.source = source
        self.what = what
        # A regular file is a recording, not a live camera: it has a frame count and fps of
        # its own, and must be paced by whoever reads it as live.
        self.is_file = isinstance(source, str) and Path(source).is_file()
        self._capture = cv2.VideoCapture(source)
        if not self._capture.isOpened():
            self._capture.release()
            hint = ('check the path and that OpenCV can decode it' if self.is_file
                    or isinstance(source, str) and not source.startswith('/dev/')
                    else 'check that the camera is plugged in and not in use (v4l2-ctl '
                         '--list-devices)')
            raise CaptureError(f'{what} {source!r} cannot be opened: {hint}')
        self.refused: tuple[str, ...] = () if self.is_file else self._apply(settings)

    def _apply(self, settings: DeviceSettings) -> tuple[str, ...]:
        wanted = []
        if settings.fourcc:
            wanted.append(('fourcc', cv2.CAP_PROP_FOURCC,
                           cv2.VideoWriter_fourcc(*settings.fourcc)))
        if settings.width:
            wanted.append(('width', cv2.CAP_PROP_FRAME_WIDTH, settings.width))
        if settings.height:
            wanted.append(('height', cv2.CAP_PROP_FRAME_HEIGHT, settings.height))
        if settings.fps:
            wanted.append(('fps', cv2.CAP_PROP_FPS, settings.fps))
        if settings.exposure >= 0:
            # V4L2's manual mode is 1 (3 is aperture priority, i.e. automatic).
            wanted.append(('auto exposure off', cv2.CAP_PROP_AUTO_EXPOSURE, 1))
            wanted.append(('exposure', cv2.CAP_PROP_EXPOSURE, settings.exposure))
        if settings.gain >= 0:
            wanted.append(('gain', cv2.CAP_PROP_GAIN, settings.gain))
        return tuple(name for name, prop, value in wanted
                     if not self._capture.set(prop, float(value)))

    @property
    def fps(self) -> float:
        """The frame rate the backend reports (0 if unknown), frames per second."""
        fps = self._capture.get(cv2.CAP_PROP_FPS)
        return float(fps) if math.isfinite(fps) and fps > 0 else 0.0

    @property
    def frame_count(self) -> int:
        """Frames in a file (as its header says; 0 for a camera or if unknown)."""
        count = self._capture.get(cv2.CAP_PROP_FRAME_COUNT) if self.is_file else 0
        return int(count) if math.isfinite(count) and count > 0 else 0

    def seek(self, index: int) -> None:
        """Make ``index`` (from 0) the next frame read (files only)."""
        self._capture.set(cv2.CAP_PROP_POS_FRAMES, float(index))

    def grab(self) -> bool:
        """Take the next frame without decoding it (a camera blocks until it has one)."""
        return bool(self._capture.grab())

    def retrieve(self) -> np.ndarray | None:
        """Decode the frame grabbed last; None if that failed."""
        ok, image = self._capture.retrieve()
        return image if ok else None

    def read(self) -> np.ndarray | None:
        """The next frame, decoded; None at the end of a file or on a failed read."""
        return self.retrieve() if self.grab() else None

    def release(self) -> None:
        """Close the device or file."""
        self._capture.release()


class ImageFilesReader:
    """A folder or glob pattern of images read as a video: ``seek`` and ``read`` in order.

    Args:
        pattern: a folder (its images sorted by name) or a glob pattern (sorted).
        fps: the frame rate the images were taken at, frames per second.
        side: 'left', 'right' (or 'side-by-side'): how errors name it.

    Raises:
        CaptureError: fps <= 0.
        CalibrationError: neither a folder nor a pattern, or no image file in it.
    """

    is_file = True

    def __init__(self, pattern: str, fps: float, side: str = 'left'):
        if not fps > 0:
            raise CaptureError(f'{side} images: fps must be > 0, got {fps!r}')
        self.what = f'{side} images'
        self.source = pattern
        self.files = image_files(pattern, side)
        self.fps = float(fps)
        self._next = 0

    @property
    def frame_count(self) -> int:
        """The number of images."""
        return len(self.files)

    def seek(self, index: int) -> None:
        """Make image ``index`` (from 0, in sorted order) the next one read."""
        self._next = int(index)

    def read(self) -> np.ndarray | None:
        """The next image (unchanged, BGR or grey as stored); None after the last.

        Raises:
            CaptureError: a file is not an image OpenCV reads.
        """
        if not 0 <= self._next < len(self.files):
            return None
        path = self.files[self._next]
        self._next += 1
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise CaptureError(f'{self.what}: {path}: cannot read the image (not an image '
                               f'OpenCV reads?)')
        return image

    def release(self) -> None:
        """Nothing to close."""


# ------------------------------------------------------------------------------ playback


@dataclass(frozen=True)
class PlaybackConfig:
    """Which frames of two recordings make the pairs.

    Attributes:
        right_offset_frames: right frame ``i + right_offset_frames`` pairs with left frame
            ``i`` (positive: the right recording started earlier). Frames without a partner
            at either end are not played.
        start_s: the first left frame played is at ``start_s`` (the left recording's time,
            frame index / fps), seconds >= 0.
        end_s: play up to, not including, the left frame at ``end_s`` seconds (0: to the end).
        loop: start again at ``start_s`` after the last frame.
    """

    right_offset_frames: int = 0
    start_s: float = 0.0
    end_s: float = 0.0
    loop: bool = False

    def __post_init__(self):
        if int(self.right_offset_frames) != self.right_offset_frames:
            raise CaptureError(f'right_offset_frames must be an integer, got '
                               f'{self.right_offset_frames!r}')
        if not self.start_s >= 0 or not self.end_s >= 0:
            raise CaptureError(f'start_s and end_s must be >= 0 s, got {self.start_s!r}, '
                               f'{self.end_s!r}')
        if self.end_s and self.end_s <= self.start_s:
            raise CaptureError(f'end_s ({self.end_s:g} s) must be after start_s '
                               f'({self.start_s:g} s), or 0 for the end of the recording')


@dataclass(frozen=True)
class PlaybackFrame:
    """One pair read from two recordings.

    Attributes:
        number: pairs played before this one (across loops), from 0.
        left_index, right_index: the frames' indices in their recordings.
        stamp_offset_ns: ``number / fps`` in integer nanoseconds: the pair's time after the
            first pair (add the origin to get the stamp).
        left, right: the images, (H, W) grey or (H, W, 3) BGR uint8.
    """

    number: int
    left_index: int
    right_index: int
    stamp_offset_ns: int
    left: np.ndarray
    right: np.ndarray


class PlaybackPairs:
    """Pairs from two recordings (or one side-by-side), stamped by frame count and fps.

    Args:
        left: the left reader (a ``VideoCaptureReader`` of a file, an ``ImageFilesReader``),
            or the side-by-side one.
        right: the right reader; None when ``left`` is side by side.
        fps: frames per second of the recordings (None: the left reader's).
        config: offset, start, end, loop.
        colour: BGR images instead of grey.

    Raises:
        CaptureError: no fps known, or no frame in the range asked for.
    """

    def __init__(self, left, right=None, fps: float | None = None,
                 config: PlaybackConfig = PlaybackConfig(), colour: bool = False):
        self.left, self.right, self.config, self.colour = left, right, config, colour
        self.fps = float(fps or left.fps)
        if not self.fps > 0:
            raise CaptureError(f'{left.what}: the frame rate is unknown (the file has none)')
        offset = int(config.right_offset_frames) if right is not None else 0
        self.offset = offset
        counts = [left.frame_count, right.frame_count if right is not None else 0]
        # Left frames [first, stop): both frames exist and lie between start_s and end_s.
        self.first = max(round(config.start_s * self.fps), -offset)
        stop = counts[0] or math.inf
        if right is not None and counts[1]:
            stop = min(stop, counts[1] - offset)
        if config.end_s:
            stop = min(stop, round(config.end_s * self.fps))
        self.stop = stop
        if self.stop <= self.first:
            raise CaptureError(
                f'{left.what}: no frame to play: left frames {self.first} to {self.stop} '
                f'(counts {counts[0]}{f", {counts[1]}" if right is not None else ""}, '
                f'start_s {config.start_s:g}, end_s {config.end_s:g}, right offset '
                f'{offset} frames)')

    @property
    def length(self) -> int | float:
        """Pairs in one pass (inf if the file does not say its frame count)."""
        return self.stop - self.first

    def frame_ns(self, number: int) -> int:
        """The stamp offset of pair ``number``: ``number / fps``, integer nanoseconds."""
        return round(number * _NS_PER_S / self.fps)

    def __iter__(self) -> Iterator[PlaybackFrame]:
        number = 0
        while True:
            played = 0
            self.left.seek(self.first)
            if self.right is not None:
                self.right.seek(self.first + self.offset)
            for index in range(self.first, self.stop) if self.stop != math.inf else _count(
                    self.first):
                left = self.left.read()
                right = self.right.read() if self.right is not None else None
                if left is None or (self.right is not None and right is None):
                    break   # the header's frame count was too high, or the file is cut
                if self.right is None:
                    left, right = split_side_by_side(left)
                yield PlaybackFrame(number, index, index + self.offset, self.frame_ns(number),
                                    to_output(left, self.colour), to_output(right, self.colour))
                number += 1
                played += 1
            if not self.config.loop or played == 0:
                return

    def close(self) -> None:
        """Close the readers."""
        self.left.release()
        if self.right is not None:
            self.right.release()


def _count(start: int) -> Iterator[int]:
    while True:
        yield start
        start += 1


# ------------------------------------------------------------------------------ live


@dataclass(frozen=True)
class LiveCaptureConfig:
    """Tunables of live capture.

    Attributes:
        tolerance_ns: largest stamp difference of a pair, nanoseconds. Free-running cameras
            are up to a frame period apart, so it must be near half the period: more pairs
            frames a period apart, less leaves frames unpaired.
        buffer_size: unpaired frames kept per side (a camera far ahead of the other).
        queue_size: pairs kept for a consumer that has not taken them; beyond it the oldest
            is dropped (and counted), so a slow consumer gets recent pairs, not a backlog.
        max_read_failures: failed reads in a row after which a camera counts as lost (a
            camera can fail one read and recover; a file's end is one failure).
    """

    tolerance_ns: int = 15_000_000
    buffer_size: int = 4
    queue_size: int = 4
    max_read_failures: int = 30

    def __post_init__(self):
        if int(self.tolerance_ns) != self.tolerance_ns or self.tolerance_ns < 0:
            raise CaptureError(f'tolerance_ns must be an integer >= 0, got '
                               f'{self.tolerance_ns!r}')
        for name in ('buffer_size', 'queue_size', 'max_read_failures'):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise CaptureError(f'{name} must be an integer >= 1, got {value!r}')


def tolerance_for_fps(fps: float) -> int:
    """A pairing tolerance for free-running cameras at ``fps``: 0.45 of a period, ns."""
    return round(0.45 * _NS_PER_S / fps)


@dataclass
class CaptureStats:
    """What live capture has counted so far.

    Attributes:
        frames: frames captured per side (a side-by-side frame counts once per side).
        read_failures: failed reads per side.
        pairs: pairs made.
        unpaired: frames given up on by the pairer (no partner within the tolerance).
        skipped: stamps missing between consecutive pairs (frames the cameras dropped or
            that were left unpaired), estimated from the frame period.
        dropped: pairs the consumer did not take before newer ones pushed them out.
    """

    frames: dict
    read_failures: dict
    pairs: int = 0
    unpaired: int = 0
    skipped: int = 0
    dropped: int = 0

    def summary(self) -> str:
        """One line: frames, pairs, unpaired, skipped, dropped, failures."""
        return (f'{self.frames["left"]} left and {self.frames["right"]} right frames, '
                f'{self.pairs} pairs, {self.unpaired} frames unpaired, {self.skipped} '
                f'stamps skipped between pairs, {self.dropped} pairs dropped (consumer '
                f'late), read failures {self.read_failures["left"]} left / '
                f'{self.read_failures["right"]} right')


class LiveStereoCapture:
    """Two cameras (or one side by side) read in their own threads, stamped, paired.

    Args:
        left: the left camera's reader, or the side-by-side one.
        right: the right camera's reader; None when ``left`` is side by side.
        config: pairing and queue tunables.
        colour: BGR images instead of grey.
        clock: the host clock that stamps a frame when ``grab()`` returns, integer ns.
        pace_fps: frames per second to pace a reader that is a file at (0: the file's fps);
            cameras are never paced (``grab`` blocks until the camera has a frame).

    Use: ``start()``, then ``get(timeout_s)`` pairs (``core.sync.StampPair`` with the two
    images; its stamp is the left frame's) until ``ended``; ``stop()``.
    """

    def __init__(self, left, right=None, config: LiveCaptureConfig = LiveCaptureConfig(),
                 colour: bool = False, clock: Callable[[], int] = time.time_ns,
                 pace_fps: float = 0.0):
        self.readers = {'left': left, 'right': right} if right is not None else {'both': left}
        self.config, self.colour, self.clock, self.pace_fps = config, colour, clock, pace_fps
        self.pairer = StampPairer(config.tolerance_ns, config.buffer_size)
        self._frames = dict.fromkeys(SIDES, 0)
        self._failures = dict.fromkeys(SIDES, 0)
        self._dropped = 0
        self._pairs: deque[StampPair] = deque()
        self._lock = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._running = 0
        self.errors: list[str] = []   # why a stream ended early (a lost camera, bad frames)

    def start(self) -> None:
        """Start one capture thread per reader."""
        self._running = len(self.readers)
        for name, reader in self.readers.items():
            thread = threading.Thread(target=self._capture, args=(name, reader),
                                      name=f'capture_{name}', daemon=True)
            self._threads.append(thread)
            thread.start()

    @property
    def ended(self) -> bool:
        """A stream ended (a camera lost, a file's end) and every pair was taken."""
        with self._lock:
            return self._running < len(self.readers) and not self._pairs

    def stats(self) -> CaptureStats:
        """The counts so far."""
        with self._lock:
            return CaptureStats(dict(self._frames), dict(self._failures), self.pairer.pairs,
                                self.pairer.unpaired, self.pairer.skipped, self._dropped)

    def add(self, side: str, stamp_ns: int, image: np.ndarray) -> None:
        """Hand one stamped frame to the pairer (what the capture threads call).

        A completed pair goes to the queue (the oldest queued pair is dropped if full).
        """
        with self._lock:
            self._frames[side] += 1
            result = self.pairer.add(side, stamp_ns, image)
            if result.pair is not None:
                self._pairs.append(result.pair)
                while len(self._pairs) > self.config.queue_size:
                    self._pairs.popleft()
                    self._dropped += 1
                self._lock.notify_all()

    def get(self, timeout_s: float) -> StampPair | None:
        """The oldest pair not taken yet, waiting at most ``timeout_s``; None if none came."""
        with self._lock:
            if not self._pairs:
                self._lock.wait_for(lambda: self._pairs or self._running < len(
                    self.readers) or self._stop.is_set(), timeout=timeout_s)
            return self._pairs.popleft() if self._pairs else None

    def _capture(self, name: str, reader) -> None:
        sides = SIDES if name == 'both' else (name,)
        period_s = 0.0
        if reader.is_file:
            fps = self.pace_fps or reader.fps
            period_s = 1.0 / fps if fps > 0 else 0.0
        due = time.monotonic()
        failures = 0
        try:
            while not self._stop.is_set():
                if period_s:
                    # A recording read as a camera: wait for the frame's time, as grab()
                    # waits for a camera's next exposure.
                    if self._stop.wait(max(0.0, due - time.monotonic())):
                        return
                    due += period_s
                grabbed = reader.grab()
                stamp_ns = self.clock()   # at capture, before the decode
                image = reader.retrieve() if grabbed else None
                if image is None:
                    if reader.is_file:
                        return   # the recording's end, not a failure
                    failures += 1
                    with self._lock:
                        for side in sides:
                            self._failures[side] += 1
                    if failures >= self.config.max_read_failures:
                        self.errors.append(f'{reader.what} {reader.source!r}: {failures} '
                                           f'reads in a row failed')
                        return
                    continue
                failures = 0
                image = to_output(image, self.colour)
                halves = split_side_by_side(image) if name == 'both' else (image,)
                for side, half in zip(sides, halves, strict=True):
                    self.add(side, stamp_ns, half)
        except CaptureError as error:
            self.errors.append(f'{reader.what} {reader.source!r}: {error}')
        finally:
            with self._lock:
                self._running -= 1
                self._lock.notify_all()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads and close the readers."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        for thread in self._threads:
            thread.join(timeout=timeout_s)
        for reader in self.readers.values():
            reader.release()
