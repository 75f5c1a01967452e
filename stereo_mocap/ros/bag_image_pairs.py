"""Image pairs for calibration from a bag's two image topics, paired by header stamp.

:class:`BagImagePairs` is the bag input of ``calibrate`` (and ``calibrate --world``), beside
the folders and videos of ``core.calibration.inputs``: it yields (label, left, right) with
(H, W) uint8 grey images, read lazily. Each topic holds ``sensor_msgs/Image`` (mono8, bgr8
or rgb8; colour is reduced to its luma) or ``sensor_msgs/CompressedImage`` (JPEG or PNG, as
image_transport records ``.../image_raw/compressed``), each side its own type.

Pairing. The two topics' ``header.stamp`` are paired by the graph's own ``StampPairer``
(``core.sync.pair_recorded_stamps``), in bag order, within a tolerance: a synchronised
stereo driver stamps both images of a pair alike, free-running cameras are up to half a
frame apart. Opening reads the stamps only (the first bytes of each message,
``bag_io.cdr_header_stamp_ns``) and decodes the first image of each topic, so a missing
topic, a bag without pairs or an unsupported encoding is an error before any board is
looked for; iterating reads the bag again and decodes the paired images only, every
``step``-th pair. Each pair's label is its left stamp in seconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rclpy.serialization import deserialize_message

from stereo_mocap.core.errors import CalibrationError, StereoMocapError
from stereo_mocap.core.sync import SIDES, pair_recorded_stamps, seconds_to_ns
from stereo_mocap.ros.bag_io import BagReader, cdr_header_stamp_ns, message_class
from stereo_mocap.ros.bag_replay import IMAGE_TYPES
from stereo_mocap.ros.conversions import GREY_SOURCE_ENCODINGS, grey_image

_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class BagImagePairs:
    """The paired images of two image topics of a bag.

    Attributes:
        path: the bag (folder, or a lone .mcap / .db3 file).
        topics: (left topic, right topic).
        types: their message types, ``sensor_msgs/msg/Image`` or ``.../CompressedImage``.
        stamps: (left stamp, right stamp) ns of the pairs read, in bag order.
        unpaired: images per topic left without a partner (left, right).
    """

    path: Path
    topics: tuple[str, str]
    types: tuple[str, str]
    stamps: tuple[tuple[int, int], ...]
    unpaired: tuple[int, int]

    @classmethod
    def open(cls, path, left_topic: str, right_topic: str, tolerance_s: float = 0.001,
             step: int = 1) -> BagImagePairs:
        """Pair the two topics' stamps and check that their images decode.

        Args:
            path: the bag.
            left_topic: the left image topic, e.g. ``/stereo/left/image_raw``.
            right_topic: the right image topic.
            tolerance_s: largest header stamp difference of a pair, seconds (>= 0).
            step: use every ``step``-th pair.

        Raises:
            CalibrationError: a topic is not in the bag or holds no images (the message lists
                the bag's image topics), no pair within the tolerance (it says how far
                apart the closest stamps are), an image the calibration cannot read (the
                encoding or format), or a bad tolerance or step.
            StereoMocapError: the bag cannot be read.
        """
        if not np.isfinite(tolerance_s) or tolerance_s < 0:
            raise CalibrationError(f'--tolerance {tolerance_s!r}: expected seconds >= 0')
        if step < 1:
            raise CalibrationError(f'--step {step}: expected a positive pair step')
        if left_topic == right_topic:
            raise CalibrationError(
                f'--left-topic and --right-topic are both {left_topic!r}: give each camera\'s '
                f'image topic')
        path = Path(path)
        topics = (left_topic, right_topic)
        with BagReader(path) as reader:
            types = _image_types(path, reader, topics)
            side_of = dict(zip(topics, SIDES, strict=True))
            checked: set[str] = set()

            def stamps() -> Iterator[tuple[str, int]]:
                for topic, _, data in reader.raw_messages(topics):
                    stamp_ns = cdr_header_stamp_ns(data)
                    if topic not in checked:   # the first image tells its encoding
                        _decode(path, topic, types[topic], data, stamp_ns)
                        checked.add(topic)
                    yield side_of[topic], stamp_ns

            recorded = pair_recorded_stamps(stamps(), seconds_to_ns(tolerance_s))
        counts = recorded.counts
        if not recorded.pairs:
            if not counts['left'] or not counts['right']:
                empty = [t for t, side in side_of.items() if not counts[side]]
                raise CalibrationError(f'bag {path}: no images on {", ".join(empty)}')
            raise CalibrationError(
                f'bag {path}: no left/right pair within the tolerance of '
                f'{tolerance_s * 1e3:g} ms: {counts["left"]} images on {left_topic}, '
                f'{counts["right"]} on {right_topic}, the closest stamps '
                f'{recorded.closest_gap_ns * 1e-6:.3f} ms apart; raise --tolerance (seconds) '
                f'for cameras that are not synchronised, or check that the two topics are '
                f'the same recording\'s')
        return cls(path, topics, (types[left_topic], types[right_topic]),
                   recorded.pairs[::step],
                   (recorded.unpaired('left'), recorded.unpaired('right')))

    def __len__(self) -> int:
        return len(self.stamps)

    def __iter__(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        # Each side's wanted stamps -> their pair's index; a stamp is taken once (a
        # duplicate of it later in the bag is not), and a pair goes out when both are in.
        wanted = tuple({pair[side]: i for i, pair in enumerate(self.stamps)} for side in (0, 1))
        held: dict[int, list] = {}
        types = dict(zip(self.topics, self.types, strict=True))
        with BagReader(self.path) as reader:
            for topic, _, data in reader.raw_messages(self.topics):
                side = self.topics.index(topic)
                stamp_ns = cdr_header_stamp_ns(data)
                index = wanted[side].pop(stamp_ns, None)
                if index is None:
                    continue
                images = held.setdefault(index, [None, None])
                images[side] = _decode(self.path, topic, types[topic], data, stamp_ns)
                if images[1 - side] is not None:
                    del held[index]
                    yield _label(self.stamps[index][0]), images[0], images[1]

    def describe(self) -> str:
        """One line: pairs used and images left unpaired per topic."""
        return (f'{len(self)} pairs from bag {self.path} ({self.topics[0]}, '
                f'{self.topics[1]}); unpaired images: {self.unpaired[0]} left, '
                f'{self.unpaired[1]} right')


def _image_types(path: Path, reader: BagReader, topics: tuple[str, str]) -> dict[str, str]:
    """Each topic's message type, checked to be an image type."""
    in_bag = reader.topics()
    counts = reader.message_counts()
    images = [f'{t} ({in_bag[t].rsplit("/", 1)[-1]}, {counts.get(t, 0)} msgs)'
              for t in in_bag if in_bag[t] in IMAGE_TYPES]
    listing = ', '.join(images) if images else 'none'
    for topic in topics:
        if topic not in in_bag:
            raise CalibrationError(
                f'bag {path} has no topic {topic}; its image topics: {listing} (pass them '
                f'with --left-topic and --right-topic)')
        if in_bag[topic] not in IMAGE_TYPES:
            raise CalibrationError(
                f'bag {path}: {topic} holds {in_bag[topic]}, not images (sensor_msgs/msg/'
                f'Image or CompressedImage); its image topics: {listing}')
    return {topic: in_bag[topic] for topic in topics}


def _decode(path: Path, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> np.ndarray:
    """The (H, W) uint8 grey image of one serialised message."""
    try:
        return grey_image(deserialize_message(data, message_class(msgtype)))
    except StereoMocapError as error:
        raise CalibrationError(
            f'bag {path}, {topic}, image stamped {_label(stamp_ns)}: {error}; calibrate '
            f'reads {" / ".join(GREY_SOURCE_ENCODINGS)} images, or JPEG / PNG ones on a '
            f'.../compressed topic') from None


def _label(stamp_ns: int) -> str:
    seconds, nanoseconds = divmod(int(stamp_ns), _NS_PER_S)
    return f'{seconds}.{nanoseconds:09d} s'
