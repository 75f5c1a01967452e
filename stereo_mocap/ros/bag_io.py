"""Rosbag2 bags (MCAP and sqlite3) read and written with rclpy message instances.

The storage layer is the pure-Python ``rosbags`` library; the message bytes are made and read by
``rclpy.serialization``, so they are exactly the CDR that ``ros2 bag record`` stores and
``ros2 bag play`` publishes. No typestore conversion happens on our side: rosbags' ROS 2 Jazzy
typestore only supplies the message definition text and the RIHS01 type hash that rosbag2
writes beside each topic (MCAP schemas, the sqlite3 ``message_definitions`` table,
``type_description_hash`` in metadata.yaml), which Foxglove and PlotJuggler need to decode.

Bags are written as rosbag2 metadata **version 9**, the version ROS 2 Jazzy's rosbag2 (0.26)
writes: ``offered_qos_profiles`` in metadata.yaml is a YAML list of maps whose policies are
names (``keep_last``, ``reliable``, ``volatile``, ...), and the same list, dumped as YAML text,
sits in the storage file (MCAP channel metadata, sqlite3 ``topics`` table) next to a
``rosbag2`` metadata record stamped with version 9. Jazzy's ``ros2 bag info/play`` read it
natively; Humble's rosbag2 cannot (it expects the pre-9 string form), which is accepted.

Timestamps are the bag's receive/log times in integer nanoseconds; our nodes use the capture
stamp of the image pair so a replay keeps the original timing.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import os
import re
import shutil
import sqlite3
import struct
from collections.abc import Iterable, Iterator, Sequence
from functools import cache
from numbers import Integral
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rclpy.duration import Duration
from rclpy.exceptions import InvalidTopicNameException
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSHistoryPolicy,
    QoSLivelinessPolicy,
    QoSProfile,
    QoSReliabilityPolicy,
)
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.validate_full_topic_name import validate_full_topic_name
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.typesys import Stores, get_typestore

from stereo_mocap.core.errors import StereoMocapError

if TYPE_CHECKING:
    from types import TracebackType
    from typing import Self

    from rosbags.typesys.store import Typestore

#: rosbag2 metadata version we write (what ROS 2 Jazzy's rosbag2 writes).
BAG_VERSION = 9
#: Storage plugins a bag can be written with (``ros2 bag record -s <storage>``).
STORAGES = ('mcap', 'sqlite3')
#: Compression settings accepted by :class:`BagWriter` (None or MCAP chunk compression).
COMPRESSIONS = (None, 'zstd')
#: The offered QoS recorded when ``add_topic`` is given none: rclpy's default publisher
#: profile (keep_last 10, reliable, volatile), what a plain ``create_publisher(..., 10)`` offers.
DEFAULT_QOS = QoSProfile(depth=10)

_STORAGE_PLUGINS = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
#: Room to close a bag, bytes, plus twice the largest message written: closing writes the
#: pending MCAP chunk (up to 1 MiB and one message), the summary and metadata.yaml. A writer
#: holds that much in a reserve file in the bag folder (freed to close), and refuses, as disk
#: full, a write that would leave less free: on a full disk rosbags leaves a half-written
#: chunk, or nothing at all (the pending chunk is in memory), and no metadata.yaml.
CLOSE_RESERVE_BYTES = 2 * 2**20
#: The reserve file's name, in the bag folder while it is written.
RESERVE_NAME = '.close_reserve'
#: errno values of a full filesystem (no space; quota exceeded).
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_MSGTYPE_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)$')
_NS_PER_S = 1_000_000_000


# ----------------------------------------------------------------------------------------------
# message types


@cache
def _typestore() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


def _msgtype_name(msgtype: str | type) -> str:
    """The ``pkg/msg/Name`` string of a type given as that string or as an rclpy class."""
    if isinstance(msgtype, type):
        package = msgtype.__module__.split('.')[0]
        name = f'{package}/msg/{msgtype.__name__}'
    elif isinstance(msgtype, str):
        name = msgtype
    else:
        raise StereoMocapError(
            f'message type {msgtype!r} is neither a "pkg/msg/Name" string nor a message class; '
            f'pass e.g. "sensor_msgs/msg/Image" or sensor_msgs.msg.Image')
    if not _MSGTYPE_RE.match(name):
        raise StereoMocapError(
            f'message type {name!r} is not of the form "pkg/msg/Name" '
            f'(e.g. "sensor_msgs/msg/Image"); only message types (not services or actions) '
            f'can be stored in a bag')
    return name


@cache
def message_class(msgtype: str) -> type:
    """The rclpy message class of a ``pkg/msg/Name`` type string.

    Args:
        msgtype: Type name as rosbag2 stores it, e.g. ``'sensor_msgs/msg/Image'``.

    Returns:
        The Python message class, e.g. ``sensor_msgs.msg.Image``.

    Raises:
        StereoMocapError: The string is malformed, or the message package is not installed or
            does not define the type.
    """
    match = _MSGTYPE_RE.match(msgtype)
    if not match:
        raise StereoMocapError(
            f'message type {msgtype!r} is not of the form "pkg/msg/Name" '
            f'(e.g. "sensor_msgs/msg/Image")')
    package, name = match.groups()
    try:
        module = importlib.import_module(f'{package}.msg')
    except ImportError as exc:
        raise StereoMocapError(
            f'unknown message type {msgtype!r}: the Python package {package!r} cannot be '
            f'imported ({exc}); install the ROS 2 Jazzy message package that defines it '
            f'(ros-jazzy-{package.replace("_", "-")}) or source the workspace that builds it'
        ) from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type) or not hasattr(cls, 'get_fields_and_field_types'):
        raise StereoMocapError(
            f'unknown message type {msgtype!r}: {package}.msg has no message class {name!r}; '
            f'check the spelling and the installed version of {package}')
    return cls


def _definition(msgtype: str, cls: type) -> tuple[str, str]:
    """(message definition text, RIHS01 hash) of a type, as rosbag2 Jazzy stores them."""
    store = _typestore()
    if msgtype not in store.fielddefs:
        raise StereoMocapError(
            f'message type {msgtype!r} is not in the ROS 2 Jazzy type store of rosbags, so its '
            f'definition cannot be written into the bag (Foxglove and ros2 bag need it); '
            f'bags can hold the standard ROS 2 message types only')
    ours = list(cls.get_fields_and_field_types())
    theirs = [name for name, _ in store.fielddefs[msgtype][1]]
    if ours != theirs:
        raise StereoMocapError(
            f'message type {msgtype!r}: the installed rclpy class has fields {ours} but the '
            f'ROS 2 Jazzy definition has {theirs}; install the Jazzy message packages')
    msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
    return msgdef, store.hash_rihs01(msgtype)


# ----------------------------------------------------------------------------------------------
# serialised messages

#: CDR encapsulation identifiers (the first two bytes of a serialised message) whose top-level
#: struct starts right after the 4-byte encapsulation header (plain CDR and plain XCDR2; not
#: the parameter-list or delimited forms), with their byte order.
_PLAIN_CDR = {b'\x00\x00': '>', b'\x00\x01': '<', b'\x00\x06': '>', b'\x00\x07': '<'}


def cdr_header_stamp_ns(data: bytes) -> int:
    """The ``header.stamp`` (ns since the epoch) of a serialised stamped message, not decoded.

    For types whose first field is a ``std_msgs/Header`` (``sensor_msgs/Image``,
    ``CameraInfo``, ...): the stamp is int32 seconds at byte 4 and uint32 nanoseconds at
    byte 8, in the byte order the encapsulation header names. Reading these 8 bytes costs
    microseconds where deserialising a 300 KB image costs a copy of it.

    Args:
        data: The serialised message (CDR, as :meth:`BagReader.raw_messages` yields it).

    Returns:
        ``sec * 1e9 + nanosec``, as ``conversions.stamp_to_ns`` of the decoded stamp.

    Raises:
        StereoMocapError: ``data`` is too short or not plain CDR / XCDR2.
    """
    order = _PLAIN_CDR.get(bytes(data[:2]))
    if order is None or len(data) < 12:
        raise StereoMocapError(
            f'serialised message ({len(data)} bytes, encapsulation {bytes(data[:4]).hex()}) is '
            f'not plain CDR starting with a std_msgs/Header; was the bag recorded from a '
            f'ROS 2 (Fast DDS / Cyclone DDS) publisher of a stamped message type?')
    sec, nanosec = struct.unpack_from(f'{order}iI', data, 4)
    return sec * _NS_PER_S + nanosec


def cdr_with_header_stamp(data: bytes, stamp_ns: int) -> bytes:
    """A copy of a serialised stamped message with its ``header.stamp`` replaced.

    The counterpart of :func:`cdr_header_stamp_ns` (same layout and checks): the 8 stamp bytes
    are rewritten in the message's byte order, the rest is copied unchanged.

    Args:
        data: The serialised message (plain CDR or XCDR2, starting with a std_msgs/Header).
        stamp_ns: The new stamp, ns since the epoch (its seconds must fit an int32).

    Raises:
        StereoMocapError: ``data`` is not such a message, or the stamp does not fit.
    """
    cdr_header_stamp_ns(data)  # checks the encapsulation and the length
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    if not -2**31 <= sec < 2**31:
        raise StereoMocapError(f'stamp {stamp_ns} ns does not fit a builtin_interfaces/Time')
    out = bytearray(data)
    struct.pack_into(f'{_PLAIN_CDR[bytes(data[:2])]}iI', out, 4, sec, nanosec)
    return bytes(out)


# ----------------------------------------------------------------------------------------------
# QoS


def _duration_to_qostime(duration: Duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), _NS_PER_S)
    return QosTime(sec, nsec)


def _to_rosbags_qos(profile: QoSProfile) -> Qos:
    if not isinstance(profile, QoSProfile):
        raise StereoMocapError(
            f'offered QoS {profile!r} is not an rclpy.qos.QoSProfile; pass a QoSProfile, a list '
            f'of them, or None for the default (keep_last 10, reliable, volatile)')
    policies = {
        'history': (profile.history, QoSHistoryPolicy, QosHistory),
        'reliability': (profile.reliability, QoSReliabilityPolicy, QosReliability),
        'durability': (profile.durability, QoSDurabilityPolicy, QosDurability),
        'liveliness': (profile.liveliness, QoSLivelinessPolicy, QosLiveliness),
    }
    converted = {}
    for key, (value, rclpy_enum, rosbags_enum) in policies.items():
        name = rclpy_enum(value).name
        if name == 'UNKNOWN':
            raise StereoMocapError(
                f'offered QoS {key} is UNKNOWN; ros2 bag play cannot create a publisher from it, '
                f'set a concrete {key} policy')
        converted[key] = rosbags_enum[name]
    return Qos(
        history=converted['history'],
        depth=int(profile.depth),
        reliability=converted['reliability'],
        durability=converted['durability'],
        deadline=_duration_to_qostime(profile.deadline),
        lifespan=_duration_to_qostime(profile.lifespan),
        liveliness=converted['liveliness'],
        liveliness_lease_duration=_duration_to_qostime(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _to_rclpy_qos(qos: Qos) -> QoSProfile:
    def duration(value: QosTime) -> Duration:
        return Duration(nanoseconds=min(value.sec * _NS_PER_S + value.nsec, 2**63 - 1))

    def policy(enum: Any, value: Any) -> Any:
        return enum[value.name] if value.name in enum.__members__ else enum['SYSTEM_DEFAULT']

    return QoSProfile(
        history=policy(QoSHistoryPolicy, qos.history),
        depth=qos.depth,
        reliability=policy(QoSReliabilityPolicy, qos.reliability),
        durability=policy(QoSDurabilityPolicy, qos.durability),
        deadline=duration(qos.deadline),
        lifespan=duration(qos.lifespan),
        liveliness=policy(QoSLivelinessPolicy, qos.liveliness),
        liveliness_lease_duration=duration(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )


# ----------------------------------------------------------------------------------------------
# writing


class BagFullError(StereoMocapError):
    """The bag's filesystem is full (ENOSPC), or too full to close the bag after one more write.

    Nothing more is written; ``BagWriter.close`` still finishes the bag with the messages
    written before (``CLOSE_RESERVE_BYTES``).
    """


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the filesystem holding ``path``."""
    stats = os.statvfs(path)
    return stats.f_bavail * stats.f_frsize


class BagWriter:
    """Write a new rosbag2 bag (a folder with the storage file and metadata.yaml).

    Use it as a context manager; leaving the ``with`` block normally writes the summary and
    metadata.yaml, leaving it with an exception aborts (the folder stays, without
    metadata.yaml, so it is not mistaken for a complete bag)::

        with BagWriter('out_bag', storage='mcap') as bag:
            bag.add_topic('/stereo/left/image_raw', 'sensor_msgs/msg/Image')
            bag.write('/stereo/left/image_raw', image_msg, stamp_ns)

    Args:
        path: Bag folder to create; it must not exist (its parent is created if needed).
        storage: ``'mcap'`` (default; what Jazzy's ``ros2 bag record`` writes) or
            ``'sqlite3'`` (``.db3``).
        compression: None, or ``'zstd'`` for zstd-compressed MCAP chunks (the form
            ``ros2 bag record --storage-preset-profile zstd_fast`` writes; ros2 bag, Foxglove
            and PlotJuggler read it, metadata.yaml keeps ``compression_mode: ''``). sqlite3
            bags are not compressed: rosbag2 could only compress them per message, which
            Foxglove and PlotJuggler cannot open.

    Disk full: the writer holds ``CLOSE_RESERVE_BYTES`` and twice the largest message in a
    reserve file in the bag folder (``RESERVE_NAME``; removed at close, so a full disk still
    leaves room to finish the bag). A write that would leave less than that free, or that
    fails with ENOSPC, raises ``BagFullError`` and nothing more is written; ``close`` then
    finishes the bag with what was written before, readable.

    Raises:
        StereoMocapError: The path exists, or the storage or compression is unknown.
    """

    def __init__(self, path: str | Path, storage: str = 'mcap',
                 compression: str | None = None) -> None:
        self.path = Path(path)
        if storage not in _STORAGE_PLUGINS:
            raise StereoMocapError(
                f'unknown bag storage {storage!r}; use one of {list(STORAGES)}')
        if compression not in COMPRESSIONS:
            raise StereoMocapError(
                f'unknown bag compression {compression!r}; use None or "zstd"')
        if compression is not None and storage != 'mcap':
            raise StereoMocapError(
                f'compression {compression!r} needs storage="mcap" (compressed chunks); '
                f'sqlite3 bags can only be compressed per message, which Foxglove and '
                f'PlotJuggler cannot read')
        if self.path.exists():
            raise StereoMocapError(
                f'bag output path {self.path} exists already; choose a new folder name or '
                f'remove the old bag (bags are never overwritten or appended to)')
        self.storage = storage
        self.compression = compression
        self._writer: Writer | None = None
        self._connections: dict[str, tuple[Connection, type]] = {}
        self._closed = False
        self._largest = 0   # bytes of the largest message written
        self._reserved = 0  # bytes held in the reserve file
        #: Why writing stopped (the disk is full), or None.
        self.full: BagFullError | None = None

    # -- lifecycle --

    def open(self) -> None:
        """Create the bag folder and storage file (done by ``with``).

        Raises:
            StereoMocapError: Already opened, or the folder cannot be created.
        """
        if self._writer is not None or self._closed:
            raise StereoMocapError(f'bag {self.path} was opened already; a BagWriter writes '
                                   f'one bag, create a new one for another')
        try:
            writer = Writer(self.path, version=BAG_VERSION,
                            storage_plugin=_STORAGE_PLUGINS[self.storage])
            if self.compression == 'zstd':
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            writer.open()
        except (WriterError, OSError) as exc:
            raise StereoMocapError(f'cannot create bag {self.path}: {exc}') from None
        self._writer = writer
        try:
            self._reserve(CLOSE_RESERVE_BYTES)
        except StereoMocapError as exc:   # disk full already: leave no folder behind
            with contextlib.suppress(OSError, sqlite3.Error):   # (its header cannot go)
                self.abort()
            shutil.rmtree(self.path, ignore_errors=True)
            raise StereoMocapError(f'cannot create bag {self.path}: {exc}') from None

    def close(self) -> None:
        """Finish the storage file and write metadata.yaml (done by leaving ``with``)."""
        writer = self._require_open()
        self._writer, self._closed = None, True
        self._release_reserve()
        try:
            writer.close()
        except (WriterError, OSError, sqlite3.Error) as exc:
            with contextlib.suppress(OSError, sqlite3.Error):
                writer.abort()
            raise StereoMocapError(f'cannot finish bag {self.path}: {exc}') from None

    def abort(self) -> None:
        """Stop writing without metadata.yaml (done when ``with`` exits on an exception)."""
        writer, self._writer, self._closed = self._writer, None, True
        self._release_reserve()
        if writer is not None:
            writer.abort()

    def _reserve(self, size: int) -> None:
        """Hold ``size`` bytes on the bag's filesystem in the reserve file (grow only)."""
        if size <= self._reserved:
            return
        try:
            fd = os.open(self.path / RESERVE_NAME, os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                os.posix_fallocate(fd, 0, size)
            finally:
                os.close(fd)
        except OSError as exc:
            if exc.errno not in _FULL_ERRNOS:
                raise StereoMocapError(f'bag {self.path}: cannot reserve room to close it: '
                                       f'{exc}') from None
            raise BagFullError(f'bag {self.path}: disk full ({exc.strerror}): no room for the '
                               f'{size / 2**20:.1f} MiB kept to close the bag') from None
        self._reserved = size

    def _release_reserve(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            (self.path / RESERVE_NAME).unlink()
        self._reserved = 0

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- topics and messages --

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics and their message types (``pkg/msg/Name``)."""
        return {topic: conn.msgtype for topic, (conn, _) in self._connections.items()}

    def add_topic(self, topic: str, msgtype: str | type,
                  qos: QoSProfile | Sequence[QoSProfile] | None = None) -> None:
        """Register a topic (one rosbag2 connection) before writing to it.

        Args:
            topic: Fully qualified topic name, e.g. ``'/stereo/left/image_raw'``.
            msgtype: ``'sensor_msgs/msg/Image'`` or the class ``sensor_msgs.msg.Image``.
            qos: The QoS profile(s) the original publisher(s) offered; ``ros2 bag play``
                republishes with them. None records :data:`DEFAULT_QOS`; an empty list records
                none (play then uses its own default).

        Raises:
            StereoMocapError: Bag not open, topic name invalid or already registered, message
                type unknown, or QoS not convertible.
        """
        writer = self._require_open()
        try:
            if not isinstance(topic, str):
                raise InvalidTopicNameException(topic, 'it is not a string', 0)
            validate_full_topic_name(topic)
        except InvalidTopicNameException as exc:
            reason = str(exc).splitlines()[0]
            raise StereoMocapError(
                f'topic name {topic!r} is not a fully qualified ROS topic name ({reason}); '
                f'use e.g. "/stereo/left/image_raw"') from None
        if topic in self._connections:
            raise StereoMocapError(
                f'topic {topic!r} is registered already (as '
                f'{self._connections[topic][0].msgtype}); call add_topic once per topic')
        name = _msgtype_name(msgtype)
        cls = message_class(name)
        msgdef, rihs01 = _definition(name, cls)
        if qos is None:
            profiles: Sequence[QoSProfile] = [DEFAULT_QOS]
        elif isinstance(qos, QoSProfile):
            profiles = [qos]
        elif isinstance(qos, Sequence) and not isinstance(qos, str):
            profiles = list(qos)
        else:
            profiles = [qos]  # rejected below with the accepted forms
        offered = [_to_rosbags_qos(profile) for profile in profiles]
        connection = writer.add_connection(topic, name, msgdef=msgdef, rihs01=rihs01,
                                           offered_qos_profiles=offered)
        self._connections[topic] = (connection, cls)

    def write(self, topic: str, message: Any, timestamp_ns: int) -> None:
        """Serialise one rclpy message and append it to a registered topic.

        Args:
            topic: A topic registered with :meth:`add_topic`.
            message: An rclpy message instance of the topic's type.
            timestamp_ns: Receive/log time in integer nanoseconds since the epoch (>= 0).

        Raises:
            StereoMocapError: Bag not open, topic not registered, wrong message class, or a bad
                timestamp.
        """
        writer = self._require_open()
        connection, cls = self._registered(topic)
        if type(message) is not cls:
            raise StereoMocapError(
                f'topic {topic!r} holds {connection.msgtype}, got a '
                f'{type(message).__module__}.{type(message).__name__}; write a {cls.__name__}')
        _check_timestamp(topic, timestamp_ns)
        self._append(writer, connection, int(timestamp_ns), serialize_message(message))

    def write_serialized(self, topic: str, data: bytes, timestamp_ns: int) -> None:
        """Append one already serialised (CDR) message to a registered topic, as is.

        This is how a recorder stores what a ``raw=True`` rclpy subscription receives without
        deserialising it. The bytes are not decoded here, so they must be the CDR of the
        topic's type (what DDS delivered for it); use :meth:`write` for message instances.

        Args:
            topic: A topic registered with :meth:`add_topic`.
            data: The serialised message (``bytes``, ``bytearray`` or ``memoryview``).
            timestamp_ns: Receive/log time in integer nanoseconds since the epoch (>= 0).

        Raises:
            StereoMocapError: Bag not open, topic not registered, ``data`` is not bytes or is
                too short to be CDR, or a bad timestamp.
        """
        writer = self._require_open()
        connection, _ = self._registered(topic)
        if not isinstance(data, bytes | bytearray | memoryview):
            raise StereoMocapError(
                f'serialised message for {topic!r} must be bytes, got {type(data).__name__}; '
                f'use write() for message instances')
        raw = bytes(data)
        if len(raw) < 4:  # every CDR payload starts with a 4-byte encapsulation header
            raise StereoMocapError(
                f'serialised message for {topic!r} is {len(raw)} bytes, too short for CDR '
                f'(a 4-byte encapsulation header comes first)')
        _check_timestamp(topic, timestamp_ns)
        self._append(writer, connection, int(timestamp_ns), raw)

    def _append(self, writer: Writer, connection: Connection, timestamp_ns: int,
                data: bytes) -> None:
        """Write one message unless the disk is (nearly) full.

        Raises:
            BagFullError: the filesystem is full, or would be too full to close the bag.
        """
        if self.full is not None:
            raise self.full
        self._largest = max(self._largest, len(data))
        needed = CLOSE_RESERVE_BYTES + 2 * self._largest
        try:
            self._reserve(needed)
            free = free_bytes(self.path)
            if free < needed:
                raise BagFullError(
                    f'bag {self.path}: disk full: {free / 2**20:.1f} MiB left on its '
                    f'filesystem, less than the {needed / 2**20:.1f} MiB a write may need')
            writer.write(connection, timestamp_ns, data)
        except BagFullError as exc:
            self.full = exc
            raise
        except (OSError, sqlite3.Error) as exc:
            full = (getattr(exc, 'errno', None) in _FULL_ERRNOS
                    or 'full' in str(exc))      # sqlite: 'database or disk is full'
            if not full:
                raise StereoMocapError(f'cannot write to bag {self.path}: {exc}') from None
            self.full = BagFullError(
                f'bag {self.path}: disk full ({getattr(exc, "strerror", None) or exc})')
            raise self.full from None

    def _registered(self, topic: str) -> tuple[Connection, type]:
        entry = self._connections.get(topic)
        if entry is None:
            raise StereoMocapError(
                f'topic {topic!r} is not registered in bag {self.path}; call '
                f'add_topic({topic!r}, <msgtype>) before writing to it '
                f'(registered: {sorted(self._connections) or "none"})')
        return entry

    def _require_open(self) -> Writer:
        if self._writer is None:
            state = 'closed' if self._closed else 'not open'
            raise StereoMocapError(
                f'bag {self.path} is {state}; write inside "with BagWriter(...) as bag:"')
        return self._writer


def _check_timestamp(topic: str, timestamp_ns: Any) -> None:
    if isinstance(timestamp_ns, bool) or not isinstance(timestamp_ns, Integral) \
            or timestamp_ns < 0:
        raise StereoMocapError(
            f'bag timestamp {timestamp_ns!r} for {topic!r} must be a non-negative integer '
            f'count of nanoseconds (e.g. Time.from_msg(msg.header.stamp).nanoseconds)')


# ----------------------------------------------------------------------------------------------
# reading


class BagReader:
    """Read a rosbag2 bag (MCAP or sqlite3, as written by ``ros2 bag record`` or BagWriter).

    The storage is detected from metadata.yaml. ``path`` is the bag folder; a lone ``.mcap`` or
    ``.db3`` storage file (a bag folder whose metadata.yaml was lost) is accepted too. Use it as
    a context manager::

        with BagReader('in_bag') as bag:
            for topic, stamp_ns, msg in bag.messages(['/stereo/left/image_raw']):
                ...

    Args:
        path: Bag folder (or storage file).

    Raises:
        StereoMocapError: Nothing at ``path``, or it is not a rosbag2 bag.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise StereoMocapError(
                f'bag {self.path} does not exist; check the path (a bag is the folder '
                f'"ros2 bag record -o <name>" created, holding metadata.yaml)')
        if self.path.is_dir() and not (self.path / 'metadata.yaml').is_file():
            stored = sorted(p.name for p in self.path.iterdir()
                            if p.suffix in ('.mcap', '.db3'))
            hint = (f'it holds {stored}: pass that file instead, or run '
                    f'"ros2 bag reindex {self.path}"' if stored
                    else 'check that this is the folder "ros2 bag record" wrote')
            raise StereoMocapError(f'{self.path} is not a rosbag2 bag: no metadata.yaml; {hint}')
        if self.path.is_file() and self.path.suffix not in ('.mcap', '.db3'):
            raise StereoMocapError(
                f'{self.path} is not a rosbag2 bag: pass the bag folder (with metadata.yaml) '
                f'or a .mcap / .db3 storage file')
        self._reader: Reader | None = None

    # -- lifecycle --

    def open(self) -> None:
        """Open the bag and read its metadata (done by ``with``).

        Raises:
            StereoMocapError: The metadata or storage file is unreadable or not a bag.
        """
        if self._reader is not None:
            raise StereoMocapError(f'bag {self.path} is open already')
        try:
            reader = Reader(self.path)
            reader.open()
        except (ReaderError, OSError, ValueError, KeyError) as exc:
            raise StereoMocapError(
                f'{self.path} is not a readable rosbag2 bag: {exc}; check that it was written '
                f'completely (metadata.yaml and the storage file it lists)') from None
        self._reader = reader

    def close(self) -> None:
        """Close the bag (done by leaving ``with``)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- metadata --

    def topics(self) -> dict[str, str]:
        """Topics in the bag and their message types (``pkg/msg/Name``), sorted by topic."""
        reader = self._require_open()
        return {topic: info.msgtype or '' for topic, info in sorted(reader.topics.items())}

    def message_counts(self) -> dict[str, int]:
        """Number of messages per topic."""
        reader = self._require_open()
        return {topic: info.msgcount for topic, info in sorted(reader.topics.items())}

    def offered_qos(self, topic: str) -> list[QoSProfile]:
        """The QoS profiles the topic's publishers offered when it was recorded.

        Args:
            topic: A topic in the bag.

        Returns:
            One rclpy QoSProfile per recorded publisher (may be empty).

        Raises:
            StereoMocapError: The topic is not in the bag.
        """
        conns = self._connections([topic])
        return [_to_rclpy_qos(qos) for conn in conns
                if isinstance(conn.ext, ConnectionExtRosbag2)
                for qos in conn.ext.offered_qos_profiles]

    @property
    def message_count(self) -> int:
        """Total number of messages."""
        return self._require_open().message_count

    @property
    def start_ns(self) -> int | None:
        """Timestamp of the first message (ns), None for an empty bag."""
        reader = self._require_open()
        return reader.start_time if reader.message_count else None

    @property
    def end_ns(self) -> int | None:
        """Timestamp of the last message (ns), None for an empty bag."""
        reader = self._require_open()
        return reader.end_time - 1 if reader.message_count else None

    @property
    def duration_ns(self) -> int:
        """Last minus first timestamp (ns), as ``ros2 bag info`` reports it; 0 if empty."""
        reader = self._require_open()
        return reader.end_time - 1 - reader.start_time if reader.message_count else 0

    # -- messages --

    def messages(self, topics: Iterable[str] | str | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """Iterate over messages in timestamp order, deserialised into rclpy messages.

        Topics and message types are checked when this is called, before iteration.

        Args:
            topics: Topics to read (a name or a collection of names); None reads all.
            start_ns: Only messages with timestamp >= start_ns.
            stop_ns: Only messages with timestamp < stop_ns.

        Returns:
            Iterator of ``(topic, timestamp_ns, message)``.

        Raises:
            StereoMocapError: A topic is not in the bag, or a topic's message type cannot be
                imported. Iterating raises it if a message does not deserialise.
        """
        conns, start_ns, stop_ns = self._selection(topics, start_ns, stop_ns)
        classes = {conn.id: self._class_for(conn) for conn in conns}
        return self._iterate(self._require_open(), conns, classes, start_ns, stop_ns)

    def raw_messages(self, topics: Iterable[str] | str | None = None,
                     start_ns: int | None = None,
                     stop_ns: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Iterate over messages in timestamp order as their stored CDR bytes, not decoded.

        The bytes are what DDS carries for the topic's type (a 4-byte encapsulation header,
        then the fields), so an rclpy ``Publisher.publish(data)`` sends them on as they are
        and :func:`cdr_header_stamp_ns` reads a stamped message's stamp from them. This is
        the cheap path for replaying images: deserialising a 640 x 480 image into an rclpy
        message and serialising it again costs more than reading it.

        Args:
            topics: Topics to read (a name or a collection of names); None reads all.
            start_ns: Only messages with timestamp >= start_ns.
            stop_ns: Only messages with timestamp < stop_ns.

        Returns:
            Iterator of ``(topic, timestamp_ns, data)`` with ``data`` of type ``bytes``.

        Raises:
            StereoMocapError: A topic is not in the bag (checked when this is called).
        """
        conns, start_ns, stop_ns = self._selection(topics, start_ns, stop_ns)
        return self._iterate(self._require_open(), conns, None, start_ns, stop_ns)

    def _selection(self, topics: Iterable[str] | str | None, start_ns: int | None,
                   stop_ns: int | None) -> tuple[list[Connection], int | None, int | None]:
        for name, value in (('start_ns', start_ns), ('stop_ns', stop_ns)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, Integral)):
                raise StereoMocapError(
                    f'{name}={value!r} must be None or an integer timestamp in nanoseconds')
        if isinstance(topics, str):
            topics = [topics]
        conns = self._connections(None if topics is None else list(topics))
        return (conns, None if start_ns is None else int(start_ns),
                None if stop_ns is None else int(stop_ns))

    def _iterate(self, reader: Reader, conns: list[Connection],
                 classes: dict[int, type] | None, start_ns: int | None,
                 stop_ns: int | None) -> Iterator[tuple[str, int, Any]]:
        """Messages of ``conns``: deserialised with ``classes``, or raw bytes if it is None."""
        if not conns:
            return
        closed = f'bag {self.path} was closed while reading it; consume messages() inside "with"'
        source = reader.messages(conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                conn, timestamp, data = next(source)
            except StopIteration:
                return
            except Exception:
                if self._reader is not reader:
                    raise StereoMocapError(closed) from None
                raise
            if self._reader is not reader:
                raise StereoMocapError(closed)
            raw = data if isinstance(data, bytes) else bytes(data)
            if classes is None:
                yield conn.topic, timestamp, raw
                continue
            try:
                message = deserialize_message(raw, classes[conn.id])
            except Exception as exc:
                raise StereoMocapError(
                    f'message on {conn.topic!r} at {timestamp} ns in {self.path} does not '
                    f'deserialise as {conn.msgtype} ({exc}); the bag was recorded with a '
                    f'different definition of that type or is corrupt') from None
            yield conn.topic, timestamp, message

    def _class_for(self, conn: Connection) -> type:
        try:
            return message_class(conn.msgtype)
        except StereoMocapError as exc:
            raise StereoMocapError(f'bag {self.path}, topic {conn.topic!r}: {exc}') from None

    def _connections(self, topics: list[str] | None) -> list[Connection]:
        reader = self._require_open()
        if topics is None:
            return list(reader.connections)
        available = {conn.topic for conn in reader.connections}
        missing = [topic for topic in topics if topic not in available]
        if missing:
            raise StereoMocapError(
                f'topic(s) {missing} not in bag {self.path}; it has {sorted(available)} '
                f'(check the name and namespace, e.g. with "ros2 bag info")')
        wanted = set(topics)
        return [conn for conn in reader.connections if conn.topic in wanted]

    def _require_open(self) -> Reader:
        if self._reader is None:
            raise StereoMocapError(
                f'bag {self.path} is not open; read inside "with BagReader(...) as bag:"')
        return self._reader
