"""Stereo pairs replayed from a rosbag2 bag, with their wall-clock schedule and bag time.

``stereo_source``'s bag mode uses :class:`StereoBagReplay` to turn a bag (recorded by the
``recorder`` node, by ``ros2 bag record``, or written with :class:`~.bag_io.BagWriter`) back
into the stream the trackers expect. There is no Node here: the class reads, pairs and
schedules; the node publishes.

Pairing. Messages are read in bag order (receive time). A left and a right image form a pair
when their ``header.stamp`` is exactly equal (a stereo driver stamps both images of a pair with
one capture time). Pairs come out in the order they complete. An image that never finds its
partner is counted in :attr:`StereoBagReplay.unmatched`; an image older than a pair that
completed later is given up on then (images are not held for ever), and so is an image replaced
by another one with the same stamp on the same side.

Calibration. Each pair carries, per side, the most recent ``CameraInfo`` in bag order that is
not newer than the pair. The four topics of one frame reach a recorder in any order (a driver
publishes an image, then its camera_info), so a completed pair is held, reading on, until the
camera_infos with its own stamp arrived on both sides or the next pair completes (or the bag
ends). A side with no camera_info before the pair takes the first one after it: the pair,
and the ones completing after it, wait for it (a recorder under load may receive the first
camera_info after the next images), up to ``MAX_WAITING_PAIRS``; if there is none by then or
by the end of the bag, :class:`StereoMocapError` names the camera_info topic that has no
message.

Timing. The original header stamps are kept in the messages. ``StereoPair.due_s`` is when the
pair should be published, in wall-clock seconds after the replay started, spaced like the
capture stamps and divided by ``rate`` (2.0 plays twice as fast); it never decreases. With
``loop`` the bag restarts at the beginning after one frame period (the median spacing of the
pairs, 1 s for a single pair); ``StereoPair.loop`` counts the restarts.

Bag time and ``/clock``. ``StereoPair.clock_ns`` is the pair's time on a continuous replay
clock: its stamp on the first pass, its stamp plus ``loop * loop_period_ns`` later, so it keeps
increasing across loops. :meth:`StereoBagReplay.clock_at` gives that clock at any wall time, so a
source node can publish ``rosgraph_msgs/Clock`` for nodes running with ``use_sim_time``::

    replay = StereoBagReplay(path, '/stereo/left/image_raw', '/stereo/right/image_raw',
                             '/stereo/left/camera_info', '/stereo/right/camera_info')
    start = time.monotonic()
    # a timer at e.g. 100 Hz:
    now_ns = replay.clock_at(time.monotonic() - start)
    if now_ns is not None:
        clock_pub.publish(clock_message(now_ns))
    # and for each pair, once time.monotonic() - start >= pair.due_s: publish pair.left, ...

A node that wants stamps that keep increasing across loops restamps the headers with
``pair.clock_ns``; by default the recorded stamps are published as they are.

Compressed images. The image topics may hold ``sensor_msgs/CompressedImage`` instead of
``Image`` (a camera driver's ``image_transport`` recorded, e.g.
``/stereo/left/image_raw/compressed``; both sides the same type): pairing, camera_info and
schedule are the same, since its first field is a ``std_msgs/Header`` too, and the images come
out as recorded (:attr:`StereoBagReplay.image_type` says which type they are).

Raw mode. With ``raw=True`` the pair's images and camera_infos are the serialised CDR
``bytes`` stored in the bag (``BagReader.raw_messages``), never deserialised: the stamps are
read from the first bytes of each message (``bag_io.cdr_header_stamp_ns``), and an rclpy
publisher sends the bytes on as they are (``Publisher.publish(data)``). Pairing, camera_info
choice and schedule are the same as with messages. ``stereo_source`` uses it: a 640 x 480
mono8 pair then costs the source a read and two raw publishes, not a deserialise, a
conversion and a serialise per image.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from numbers import Real
from pathlib import Path
from typing import Any

from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.ros.bag_io import BagReader, cdr_header_stamp_ns
from stereo_mocap.ros.conversions import ns_to_stamp, stamp_to_ns

__all__ = ['IMAGE_TYPES', 'StereoBagReplay', 'StereoPair', 'clock_message']

_IMAGE = 'sensor_msgs/msg/Image'
_COMPRESSED_IMAGE = 'sensor_msgs/msg/CompressedImage'
#: The image types a bag's image topics may hold.
IMAGE_TYPES = (_IMAGE, _COMPRESSED_IMAGE)
_CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
_NS_PER_S = 1_000_000_000
#: Loop period added after the last pair when the bag holds a single pair (ns).
SINGLE_PAIR_PERIOD_NS = _NS_PER_S
#: Pairs held at most while a side has had no camera_info yet in the pass (then it is an
#: error naming the camera_info topic).
MAX_WAITING_PAIRS = 30


@dataclass(frozen=True, slots=True)
class StereoPair:
    """One stereo frame from the bag.

    Attributes:
        stamp_ns: The capture stamp both images share (ns since the epoch), as recorded.
        left: Left image, as recorded (an ``Image`` or ``CompressedImage``, or its CDR
            ``bytes`` in raw mode).
        right: Right image, as recorded (the same).
        left_info: The most recent left camera_info not newer than the pair (see above; a
            ``CameraInfo``, or its CDR ``bytes`` in raw mode).
        right_info: The same for the right camera.
        due_s: When to publish it: wall-clock seconds after the replay started (>= 0).
        loop: 0 on the first pass through the bag, then 1, 2, ... after each restart.
        clock_ns: Its time on the replay clock (``stamp_ns`` plus the loop offset), the value
            to publish on ``/clock`` at ``due_s``.
    """

    stamp_ns: int
    left: Image | CompressedImage | bytes
    right: Image | CompressedImage | bytes
    left_info: CameraInfo | bytes
    right_info: CameraInfo | bytes
    due_s: float
    loop: int
    clock_ns: int


def clock_message(time_ns: int) -> Clock:
    """A ``rosgraph_msgs/Clock`` holding ``time_ns`` (ns since the epoch)."""
    return Clock(clock=ns_to_stamp(time_ns))


class StereoBagReplay:
    """Iterate over the stereo pairs of a bag in bag order, with their replay schedule.

    Iterating starts a replay (the schedule's zero is the first pair; counters restart); each
    pass reads the bag again, so it holds one pass's pending images only.

    Args:
        path: Bag folder (or ``.mcap`` / ``.db3`` file).
        left_image_topic: ``sensor_msgs/Image`` (or ``CompressedImage``) topic of the left
            camera.
        right_image_topic: the right camera's, of the same type as the left's.
        left_info_topic: ``sensor_msgs/CameraInfo`` topic of the left camera.
        right_info_topic: ``sensor_msgs/CameraInfo`` topic of the right camera.
        rate: Playback speed factor (> 0): 1.0 real time, 2.0 twice as fast.
        loop: Restart at the beginning after the last pair, for ever.
        raw: Yield the images and camera_infos as their serialised CDR ``bytes`` (see "Raw
            mode" above) instead of rclpy messages.

    Raises:
        StereoMocapError: The bag cannot be read, a topic is missing (the message lists the
            bag's topics) or holds another message type, the image topics hold different
            types, two topics are the same, or ``rate`` is not a positive finite number.
    """

    def __init__(self, path: str | Path, left_image_topic: str, right_image_topic: str,
                 left_info_topic: str, right_info_topic: str, rate: float = 1.0,
                 loop: bool = False, raw: bool = False) -> None:
        if isinstance(rate, bool) or not isinstance(rate, Real) or not math.isfinite(rate) \
                or rate <= 0:
            raise StereoMocapError(
                f'replay rate {rate!r} must be a positive finite number (1.0 is real time)')
        self.path = Path(path)
        self.rate = float(rate)
        self.loop = bool(loop)
        self.raw = bool(raw)
        self.images = (left_image_topic, right_image_topic)
        self.infos = (left_info_topic, right_info_topic)
        wanted = {left_image_topic: IMAGE_TYPES, right_image_topic: IMAGE_TYPES,
                  left_info_topic: (_CAMERA_INFO,), right_info_topic: (_CAMERA_INFO,)}
        if len(wanted) != 4:
            raise StereoMocapError(
                f'stereo replay needs four different topics, got left/right image '
                f'{left_image_topic!r}/{right_image_topic!r} and camera_info '
                f'{left_info_topic!r}/{right_info_topic!r}')
        with BagReader(self.path) as reader:
            in_bag = reader.topics()
            counts = reader.message_counts()
        missing = [topic for topic in wanted if topic not in in_bag]
        if missing:
            listing = ', '.join(f'{t} ({in_bag[t]}, {counts.get(t, 0)} msgs)' for t in in_bag)
            raise StereoMocapError(
                f'bag {self.path} has no topic {missing}; it has: {listing or "no topics"} '
                f'(use names from this list; for stereo_source: bag_left_image_topic, '
                f'bag_right_image_topic, bag_left_info_topic, bag_right_info_topic)')
        wrong = [f'{t} holds {in_bag[t]}, expected {" or ".join(want)}'
                 for t, want in wanted.items() if in_bag[t] not in want]
        if wrong:
            raise StereoMocapError(f'bag {self.path}: {"; ".join(wrong)}')
        if in_bag[left_image_topic] != in_bag[right_image_topic]:
            raise StereoMocapError(
                f'bag {self.path}: the left images ({left_image_topic}) are '
                f'{in_bag[left_image_topic]} but the right ({right_image_topic}) '
                f'{in_bag[right_image_topic]}; a stereo pair needs one type')
        #: ``'sensor_msgs/msg/Image'`` or ``'sensor_msgs/msg/CompressedImage'``: what the
        #: image topics hold.
        self.image_type = in_bag[left_image_topic]
        self._reset()

    def _reset(self) -> None:
        #: Images that never found a partner, per image topic (all passes so far).
        self.unmatched: dict[str, int] = dict.fromkeys(self.images, 0)
        #: Pairs yielded so far (all passes).
        self.pair_count = 0
        #: Restarts so far (the loop number of the pass being read).
        self.loop_count = 0
        #: Length of one pass on the replay clock (ns); known after the first pass.
        self.loop_period_ns: int | None = None
        self._first_ns: int | None = None
        self._last_clock_ns: int | None = None
        self._finished = False

    # -- schedule and clock --

    def clock_at(self, elapsed_s: float) -> int | None:
        """The replay clock (ns) ``elapsed_s`` wall seconds after the replay started.

        It runs at ``rate`` from the first pair's stamp, continues across loops, and stops at
        the last pair's clock once a non-looping replay is exhausted.

        Returns:
            Nanoseconds since the epoch, or None before the first pair was read.
        """
        if self._first_ns is None:
            return None
        now_ns = self._first_ns + round(max(0.0, elapsed_s) * self.rate * _NS_PER_S)
        if self._finished and self._last_clock_ns is not None:
            now_ns = min(now_ns, self._last_clock_ns)
        return now_ns

    def summary(self) -> str:
        """A one-line report: pairs, loops and unmatched images per topic."""
        unmatched = ', '.join(f'{t}: {n}' for t, n in self.unmatched.items())
        return (f'{self.pair_count} stereo pairs from {self.path} ({self.loop_count} restarts); '
                f'unmatched images: {unmatched}')

    # -- iteration --

    def __iter__(self) -> Iterator[StereoPair]:
        """Yield the pairs (all passes when looping), scheduled from the first pair.

        Raises:
            StereoMocapError: A pair has no camera_info of a side yet, or a looping replay
                found no pair in a whole pass.
        """
        self._reset()
        due_s = 0.0
        stamps: list[int] = []
        # One open reader for all passes: opening parses metadata.yaml (about 0.1 s), which
        # would stall a looping replay at every restart.
        with BagReader(self.path) as reader:
            yield from self._passes(reader, due_s, stamps)

    def _passes(self, reader: BagReader, due_s: float,
                stamps: list[int]) -> Iterator[StereoPair]:
        while True:
            offset_ns = 0 if self.loop_count == 0 else self.loop_count * self.loop_period_ns
            found = 0
            for stamp_ns, left, right, left_info, right_info in self._pass(reader):
                found += 1
                if self._first_ns is None:
                    self._first_ns = stamp_ns
                if self.loop_count == 0:
                    stamps.append(stamp_ns)
                clock_ns = stamp_ns + offset_ns
                due_s = max(due_s, (clock_ns - self._first_ns) / (self.rate * _NS_PER_S))
                self._last_clock_ns = clock_ns
                self.pair_count += 1
                yield StereoPair(stamp_ns, left, right, left_info, right_info, due_s,
                                 self.loop_count, clock_ns)
            if not self.loop:
                self._finished = True
                return
            if not found:
                raise StereoMocapError(
                    f'bag {self.path} has no stereo pair (left and right images with equal '
                    f'stamps on {list(self.images)}), so it cannot be looped; '
                    f'{self.summary()}')
            if self.loop_period_ns is None:
                self.loop_period_ns = _loop_period_ns(stamps)
            self.loop_count += 1

    def _pass(self, reader: BagReader) -> Iterator[tuple[int, Any, Any, Any, Any]]:
        """One pass over the bag: complete pairs in completion order.

        A completed pair is held until camera_infos with its own stamp arrived on both sides,
        or the next pair completes, or the bag ends; it then takes, per side, the most recent
        camera_info not newer than itself (or, if none came before it, the first one after).
        A pair with no camera_info at all yet on a side (the recorder received the first
        camera_info after the next images, say) waits for that side's first one, and so do
        the pairs after it, up to :data:`MAX_WAITING_PAIRS`.
        """
        left_topic, right_topic = self.images
        side_of = {left_topic: 0, right_topic: 1, self.infos[0]: 0, self.infos[1]: 1}
        pending: tuple[dict[int, Any], dict[int, Any]] = ({}, {})
        # camera_infos as (stamp ns, message): the most recent per side in bag order.
        latest: list[tuple[int, Any] | None] = [None, None]
        # Completed pairs not yet released, oldest first: [stamp, left, right, chosen infos].
        waiting: deque[list] = deque()

        def releasable(entry: list, last: bool) -> bool:
            chosen = entry[3]
            if None in chosen:
                return False
            return not last or all(info[0] == entry[0] for info in chosen)

        def release(entry: list) -> tuple[int, Any, Any, Any, Any]:
            stamp_ns, left, right, chosen = entry
            if None in chosen:
                self._missing_info([info and info[1] for info in chosen], stamp_ns)
            return stamp_ns, left, right, chosen[0][1], chosen[1][1]

        def ready() -> Iterator[tuple[int, Any, Any, Any, Any]]:
            while waiting and releasable(waiting[0], last=len(waiting) == 1):
                yield release(waiting.popleft())
            if len(waiting) > MAX_WAITING_PAIRS:
                yield release(waiting.popleft())  # raises: no camera_info on a side

        topics = [*self.images, *self.infos]
        if self.raw:
            messages = ((topic, cdr_header_stamp_ns(data), data)
                        for topic, _, data in reader.raw_messages(topics))
        else:
            messages = ((topic, stamp_to_ns(msg.header.stamp), msg)
                        for topic, _, msg in reader.messages(topics))
        for topic, stamp_ns, msg in messages:
            side = side_of[topic]
            if topic in self.infos:
                latest[side] = (stamp_ns, msg)
                for entry in waiting:
                    if entry[3][side] is None or stamp_ns <= entry[0]:
                        entry[3][side] = latest[side]
                yield from ready()
                continue
            other = pending[1 - side]
            if stamp_ns not in other:
                if stamp_ns in pending[side]:
                    self.unmatched[topic] += 1  # replaced by a second image of that stamp
                pending[side][stamp_ns] = msg
                continue
            partner = other.pop(stamp_ns)
            left, right = (msg, partner) if side == 0 else (partner, msg)
            for images, name in zip(pending, self.images, strict=True):
                stale = [s for s in images if s < stamp_ns]
                for s in stale:
                    del images[s]
                self.unmatched[name] += len(stale)
            waiting.append([stamp_ns, left, right, list(latest)])
            yield from ready()
        while waiting:
            yield release(waiting.popleft())
        for images, name in zip(pending, self.images, strict=True):
            self.unmatched[name] += len(images)

    def _missing_info(self, infos: list[CameraInfo | None], stamp_ns: int) -> None:
        missing = [topic for topic, info in zip(self.infos, infos, strict=True) if info is None]
        raise StereoMocapError(
            f'bag {self.path}: the stereo pair stamped {stamp_ns} ns has no camera_info on '
            f'{missing} (none recorded before it or right after it); record the camera_info '
            f'topics together with the images')


def _loop_period_ns(stamps: list[int]) -> int:
    """One pass's length on the replay clock: first to last stamp plus one frame period."""
    if len(stamps) < 2:
        return SINGLE_PAIR_PERIOD_NS
    steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False) if b > a]
    frame_ns = int(statistics.median(steps)) if steps else SINGLE_PAIR_PERIOD_NS
    return max(stamps) - stamps[0] + frame_ns
