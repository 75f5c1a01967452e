r"""recorder: record topics into a rosbag2 bag (MCAP or sqlite3), like ``ros2 bag record``.

The ``ros2 bag`` CLI and ``rosbag2_py`` have no wheels on this platform, so this node records
what a run of the graph publishes (stereo images and camera_info for later replay through
``stereo_source``, or the skeleton outputs for evaluation). The bag is written with
:class:`stereo_mocap.ros.bag_io.BagWriter` (rosbag2 metadata version 9, as Jazzy writes), so it
opens in ``ros2 bag``, Foxglove and PlotJuggler.

Messages are stored exactly as they arrive: the subscriptions are ``raw=True``, so the CDR bytes
DDS delivered go into the bag without being deserialised and serialised again.

Topics
------
Subscribes to every topic in the ``topics`` parameter (names are resolved against the node's
namespace and remappings; the bag stores the resolved, fully qualified names), with the message
type the ROS graph reports for it. Publishes only ``/diagnostics`` (about 1 Hz: messages written
per topic, dropped, disk_full; ``nodes.diagnostics``).

Type discovery: a topic is subscribed once ``get_topic_names_and_types()`` reports its type
and ``get_publishers_info_by_topic()`` at least one publisher (polled every 0.1 s; the topics
still waiting are logged every 2 s). A topic reporting more than one type is an error. If some
topic has no publisher after ``discovery_timeout_s``, the recorder logs which ones (and the
topics it can see), closes the bag with what it recorded so far and exits with status 1.

Timestamps: each message is stored with its **receive time**, the node clock's ``now()`` in
nanoseconds when the subscription callback runs (system time, or ``/clock`` time with
``use_sim_time``), as ``ros2 bag record`` stores it. The capture time stays in the messages'
headers.

QoS
---
Each subscription is keep-last 100. Reliability is reliable unless a publisher of the topic
offers best-effort (found with ``get_publishers_info_by_topic`` when the topic is subscribed),
in which case the subscription is best-effort, which matches reliable and best-effort
publishers alike. Durability is transient-local when every publisher offers it (so latched
data is recorded), volatile otherwise. The publishers' offered profiles are written into the
bag, so ``ros2 bag play`` republishes with them; DDS discovery does not announce a publisher's
history and depth, so those are recorded as keep-last 10 (the rclpy default). If a publisher that
appears later offers an incompatible reliability (best-effort) or durability (volatile), the
incompatible-QoS event makes the recorder subscribe again with the permissive policy (messages
in between are lost); the offered QoS stored in the bag stays what was seen first.

Parameters (all read-only, validated at start-up; a bad value stops the node with an error)
--------------------------------------------------------------------------------------------
- ``topics`` (string array, required, non-empty): topics to record, e.g. ``[/a, /b]``.
- ``output`` (string, default ``''``): the bag folder to create; ``''`` means
  ``runs/<YYYYmmdd>-<HHMMSS>-bag`` under the working directory. An existing path is refused.
- ``storage`` (string, default ``mcap``): ``mcap`` or ``sqlite3``.
- ``discovery_timeout_s`` (double, default 10.0, 0 to 3600): how long (steady clock) to wait
  for a publisher of every topic; 0 waits forever.
- ``max_duration_s`` (double, default 0.0, 0 to 1e6): stop recording this many seconds (steady
  clock) after start-up; 0 records until shut down.

Shutdown: on SIGINT/SIGTERM, an external rclpy shutdown, ``max_duration_s`` or a discovery
failure the bag is closed in a ``finally`` block (summary and metadata.yaml written; a second
Ctrl-C during closing is ignored), and the node logs the bag path and per-topic message counts,
each with the publication sequence numbers it covered (``/a: 300 (sequence 1-300)``).

Shortfall: every DDS publisher numbers its messages 1, 2, 3, ... and the number comes with each
message, so for a topic with one publisher the recorder knows, at close, how many were
published before its subscription was matched (first number - 1) and how many were lost in
between (skipped numbers); each topic that missed some is logged as a warning
``shortfall: <topic>: <how many, and where>`` and ``Recorder.close()`` returns them. What a
publisher sent after the last message that arrived only its own count shows (``make demo``
compares the bag with the source's pair count and names those too; see ``ros.delivery``).
A bag that got no message at all is removed (the recorder created its folder; left behind it
would only block a rerun with the same ``output``).

Disk full: when a write fails with ENOSPC, or would leave the bag's filesystem too little room
to close the bag (``bag_io.BagWriter`` keeps that room in a reserve file), the recorder stops
recording (unsubscribes), closes the bag with every message written before, readable, and
logs one ERROR line naming the bag, "disk full" and what was kept. It keeps running, its
``/diagnostics`` ERROR ("disk full: ...", ``disk_full`` 1, ``dropped`` the messages it could
not write), so the rest of the graph is not disturbed, and exits with status 1 when shut
down.

Run::

    python -m stereo_mocap.nodes.recorder --ros-args -p 'topics:=[/stereo/left/image_raw]' \
        -p output:=runs/my_bag
"""

from __future__ import annotations

import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import QoSRequestedIncompatibleQoSInfo, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidTopicNameException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSHistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    QoSReliabilityPolicy,
)
from rclpy.task import Future

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.health import ERROR, WARN, Health, HealthWatch
from stereo_mocap.core.tunables import tunable
from stereo_mocap.nodes.diagnostics import NodeDiagnostics
from stereo_mocap.nodes.parameters import declare_config
from stereo_mocap.nodes.run import check_overrides, init_ros
from stereo_mocap.ros.bag_io import (
    DEFAULT_QOS,
    STORAGES,
    BagFullError,
    BagWriter,
    message_class,
)
from stereo_mocap.ros.delivery import DeliveryLedger

#: History depth of every recording subscription.
QUEUE_DEPTH = 100
#: How often the graph is polled for the types of topics not yet subscribed (s).
DISCOVERY_PERIOD_S = 0.1
#: How often the still unknown topics are logged while waiting (s).
WAITING_LOG_PERIOD_S = 2.0
#: After SIGINT/SIGTERM the recorder records on until no message came for this long ...
DRAIN_QUIET_S = 0.3
#: ... but stops this long after the request at the latest, s.
DRAIN_LIMIT_S = 3.0


#: Policies a recording subscription relaxes when a publisher offers less: (attribute, value).
_PERMISSIVE = {
    QoSPolicyKind.RELIABILITY: ('reliability', QoSReliabilityPolicy.BEST_EFFORT),
    QoSPolicyKind.DURABILITY: ('durability', QoSDurabilityPolicy.VOLATILE),
}


def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """The QoS a recorder subscribes with, given the profiles a topic's publishers offer.

    Args:
        offered: The publishers' QoS profiles (may be empty: no publisher known yet).

    Returns:
        Keep-last :data:`QUEUE_DEPTH`; best-effort if any publisher offers best-effort, else
        reliable; transient-local if every publisher (at least one) offers it, else volatile.
    """
    best_effort = any(p.reliability == QoSReliabilityPolicy.BEST_EFFORT for p in offered)
    latched = bool(offered) and all(
        p.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=QoSHistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH,
        reliability=(QoSReliabilityPolicy.BEST_EFFORT if best_effort
                     else QoSReliabilityPolicy.RELIABLE),
        durability=(QoSDurabilityPolicy.TRANSIENT_LOCAL if latched
                    else QoSDurabilityPolicy.VOLATILE))


def recordable_qos(offered: QoSProfile) -> QoSProfile:
    """A publisher's discovered QoS profile in a form the bag's metadata can hold.

    DDS discovery reports history UNKNOWN and depth 0 (the history is local to the publisher);
    those become keep-last with :data:`~stereo_mocap.ros.bag_io.DEFAULT_QOS`'s depth. The other
    policies are kept.

    Args:
        offered: ``TopicEndpointInfo.qos_profile`` of a publisher.

    Returns:
        A new profile (``offered`` is not modified).
    """
    history, depth = offered.history, offered.depth
    if history not in (QoSHistoryPolicy.KEEP_LAST, QoSHistoryPolicy.KEEP_ALL):
        history, depth = QoSHistoryPolicy.KEEP_LAST, DEFAULT_QOS.depth
    return QoSProfile(
        history=history, depth=depth, reliability=offered.reliability,
        durability=offered.durability, deadline=offered.deadline, lifespan=offered.lifespan,
        liveliness=offered.liveliness,
        liveliness_lease_duration=offered.liveliness_lease_duration,
        avoid_ros_namespace_conventions=offered.avoid_ros_namespace_conventions)


@dataclass(frozen=True)
class RecorderSettings:
    """The recorder's parameters."""

    topics: tuple[str, ...] = tunable(
        (), 'topics to record (required, non-empty), e.g. [/a, /b]; resolved against the '
        'namespace and remappings', item_type=str)
    output: str = tunable(
        '', 'bag folder to create (must not exist); empty: runs/<YYYYmmdd>-<HHMMSS>-bag in the '
        'working directory')
    # Checked by the node (its message lists STORAGES), not as ``choices``.
    storage: str = tunable('mcap', f'rosbag2 storage plugin: {" or ".join(STORAGES)}')
    discovery_timeout_s: float = tunable(
        10.0, 'how long to wait for a publisher of every topic, then fail naming the topics '
        'without one (0: forever)', 's', 0.0, 3600.0)
    max_duration_s: float = tunable(
        0.0, 'stop recording this long after start-up (0: until shut down)', 's', 0.0, 1e6)


def default_output(now: datetime | None = None) -> Path:
    """The default bag folder, ``runs/<YYYYmmdd>-<HHMMSS>-bag`` (local time)."""
    return Path('runs') / f'{(now or datetime.now()):%Y%m%d-%H%M%S}-bag'


class Recorder(Node):
    """Record the ``topics`` parameter's topics into a new rosbag2 bag.

    Args:
        node_name: The node's name.
        **kwargs: Forwarded to :class:`rclpy.node.Node` (``parameter_overrides``, ``context``,
            ``namespace``, ...).

    Raises:
        StereoMocapError: A parameter is missing or invalid, or the bag cannot be created.
    """

    def __init__(self, node_name: str = 'recorder', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            settings = declare_config(self, RecorderSettings)
        except ParameterException as exc:
            raise StereoMocapError(f'recorder: invalid parameter: {exc}') from None
        self.topics = self._requested_topics(settings.topics)
        storage = settings.storage
        if storage not in STORAGES:
            raise StereoMocapError(
                f'recorder: storage {storage!r} is not one of {list(STORAGES)}')
        output = settings.output or str(default_output())
        self.output = Path(output).absolute()
        if self.output.exists():
            raise StereoMocapError(
                f'recorder: output {self.output} exists already; bags are never overwritten '
                f'or appended to: pass a new path with -p output:=<path> or remove the old one')
        self.discovery_timeout_s = settings.discovery_timeout_s
        self.max_duration_s = settings.max_duration_s

        #: Resolves to the exit status (0 done, 1 failed) when the recorder stops by itself.
        self.finished = Future()
        #: Messages written per topic (only subscribed topics appear).
        self.counts: dict[str, int] = {}
        #: What each topic delivered, by publication sequence number (what it missed).
        self.delivery = DeliveryLedger()
        self._dropped = 0
        #: Why recording stopped early (the disk is full), or None.
        self.full: BagFullError | None = None
        #: 1 once recording failed (disk full, the bag not finished): main's exit status.
        self.exit_status = 0
        self._subscriptions_by_topic: dict[str, Any] = {}
        self._classes: dict[str, type] = {}
        self._forced: dict[str, set[QoSPolicyKind]] = {}  # policies relaxed per topic
        self._resubscribe: set[str] = set()
        self._all_subscribed = False
        self._started = time.monotonic()
        self._bag = BagWriter(self.output, storage=storage)
        self._bag.open()
        self._closed = False
        self._health = HealthWatch(error_on=('dropped',))
        self._diagnostics = NodeDiagnostics(self, self._report)
        try:
            # Steady timers: with use_sim_time and no /clock yet, ROS-time timers never fire.
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self._discovery_timer = self.create_timer(DISCOVERY_PERIOD_S, self._discover,
                                                      clock=steady)
            if self.max_duration_s > 0:
                self._stop_timer = self.create_timer(self.max_duration_s,
                                                     self._max_duration_reached, clock=steady)
            self.get_logger().info(f'recording {self.topics} to {self.output} ({storage})')
        except BaseException:  # e.g. Ctrl-C right now: main() has no node to close yet
            self.close()
            raise

    # -- start-up --

    def _requested_topics(self, requested: tuple[str, ...]) -> list[str]:
        if not requested:
            raise StereoMocapError(
                "recorder: parameter 'topics' is required and must list at least one topic, "
                "e.g. --ros-args -p 'topics:=[/stereo/left/image_raw, /stereo/right/image_raw]'")
        topics: list[str] = []
        for name in requested:
            try:
                resolved = self.resolve_topic_name(name)
            except (InvalidTopicNameException, RuntimeError) as exc:
                reason = str(exc).splitlines()[0]
                raise StereoMocapError(
                    f'recorder: topic {name!r} is not a valid topic name ({reason})') from None
            if resolved in topics:
                self.get_logger().warn(f'topic {resolved} is listed twice; recording it once')
            else:
                topics.append(resolved)
        return topics

    def _report(self) -> Health:
        """Counters: messages written per topic (messages.<topic>), dropped, disk_full."""
        counters = {f'messages.{topic}': count for topic, count in self.counts.items()}
        counters['dropped'] = self._dropped
        counters['disk_full'] = int(self.full is not None)
        pending = [t for t in self.topics if t not in self.counts]
        conditions = [(WARN, f'no publisher yet of {", ".join(pending)}')] if pending else []
        if self.full is not None:
            conditions.append((ERROR, f'{self.full}: recording stopped, the bag closed with '
                                      f'{sum(self.counts.values())} messages'))
        return self._health.report(counters, conditions)

    # -- discovery --

    def _discover(self) -> None:
        if self.full is not None:
            # Disk full: close here, not in the subscription callback that found it (it
            # destroys the subscriptions).
            self.close()
            return
        for topic in sorted(self._resubscribe):
            self._resubscribe_permissive(topic)
        self._resubscribe.clear()
        pending = [t for t in self.topics if t not in self._subscriptions_by_topic]
        if not pending:
            if not self._all_subscribed:
                self._all_subscribed = True
                self.get_logger().info(f'recording all {len(self.topics)} topics')
            return
        known = dict(self.get_topic_names_and_types())
        for topic in pending:
            if topic not in known:
                continue
            # The graph also knows types from subscribers (another recorder, say); wait for a
            # publisher so the subscription's QoS can be matched to what is offered.
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            try:
                self._subscribe(topic, known[topic], [info.qos_profile for info in publishers])
            except StereoMocapError as exc:
                self._fail(str(exc))
                return
        pending = [t for t in self.topics if t not in self._subscriptions_by_topic]
        waited = time.monotonic() - self._started
        if pending and 0 < self.discovery_timeout_s <= waited:
            visible = sorted(t for t in known if t not in self.topics)
            self._fail(f'no publisher of {pending} appeared within '
                       f'discovery_timeout_s={self.discovery_timeout_s:g} s, so their types are '
                       f'unknown; check the names and ROS_DOMAIN_ID (other topics on the graph: '
                       f'{visible or "none"})')
        elif pending:
            self.get_logger().info(f'waiting for publishers of {pending} ({waited:.1f} s)',
                                   throttle_duration_sec=WAITING_LOG_PERIOD_S)

    def _subscribe(self, topic: str, types: list[str], offered: list[QoSProfile]) -> None:
        if len(types) != 1:
            raise StereoMocapError(
                f'topic {topic} is published with several types {types}; a bag topic has one '
                f'type, so fix the publishers')
        msgtype = types[0]
        cls = message_class(msgtype)
        try:
            self._bag.add_topic(topic, msgtype, qos=[recordable_qos(p) for p in offered])
        except StereoMocapError as exc:
            if topic in self._bag.topics:
                raise
            # A profile rosbag2 cannot express (e.g. an UNKNOWN reliability) is not worth losing
            # the topic over: record it without offered QoS; ros2 bag play uses its default.
            self.get_logger().warn(f'{topic}: offered QoS not recorded ({exc})')
            self._bag.add_topic(topic, msgtype, qos=[])
        self.counts[topic] = 0
        self.delivery.saw_publishers(topic, len(offered))
        self._classes[topic] = cls
        qos = subscription_qos(offered)
        self._create_subscription(topic, qos)
        self.get_logger().info(
            f'subscribed {topic} ({msgtype}, {qos.reliability.name.lower()}, '
            f'{qos.durability.name.lower()}, {len(offered)} publisher(s))')

    def _create_subscription(self, topic: str, qos: QoSProfile) -> None:
        events = SubscriptionEventCallbacks(
            incompatible_qos=partial(self._on_incompatible_qos, topic))
        self._subscriptions_by_topic[topic] = self.create_subscription(
            self._classes[topic], topic, partial(self._on_message, topic), qos,
            event_callbacks=events, raw=True)

    def _on_incompatible_qos(self, topic: str, info: QoSRequestedIncompatibleQoSInfo) -> None:
        kind = QoSPolicyKind(info.last_policy_kind)
        if kind in _PERMISSIVE and kind not in self._forced.setdefault(topic, set()):
            self._forced[topic].add(kind)
            self._resubscribe.add(topic)  # not from inside the subscription's own callback
            self.get_logger().warn(
                f'{topic}: a publisher offers an incompatible {kind.name.lower()}; '
                f'subscribing again with the permissive policy')
        else:
            self.get_logger().error(
                f'{topic}: a publisher offers an incompatible {kind.name.lower()}; its messages '
                f'are not recorded', throttle_duration_sec=WAITING_LOG_PERIOD_S)

    def _resubscribe_permissive(self, topic: str) -> None:
        qos = subscription_qos(
            [info.qos_profile for info in self.get_publishers_info_by_topic(topic)])
        for kind in self._forced.get(topic, ()):
            name, value = _PERMISSIVE[kind]
            setattr(qos, name, value)
        self.destroy_subscription(self._subscriptions_by_topic.pop(topic))
        self._create_subscription(topic, qos)
        self.get_logger().info(
            f'subscribed {topic} again ({qos.reliability.name.lower()}, '
            f'{qos.durability.name.lower()})')

    # -- recording --

    def _on_message(self, topic: str, data: bytes, info: dict) -> None:
        if self.full is not None:   # arrived before the subscriptions were removed
            self._dropped += 1
            return
        stamp_ns = self.get_clock().now().nanoseconds
        self.delivery.add(topic, info.get('publication_sequence_number'))
        try:
            self._bag.write_serialized(topic, data, stamp_ns)
        except BagFullError as exc:   # logged once, when the bag is closed
            self._dropped += 1
            self.full = exc
            self.exit_status = 1
            return
        except StereoMocapError as exc:
            self._dropped += 1
            self.get_logger().error(f'message dropped: {exc}', throttle_duration_sec=1.0)
            return
        self.counts[topic] += 1

    def _max_duration_reached(self) -> None:
        self._stop_timer.cancel()
        self.get_logger().info(f'max_duration_s={self.max_duration_s:g} s reached')
        if not self.finished.done():
            self.finished.set_result(0)

    def _fail(self, reason: str) -> None:
        self._discovery_timer.cancel()
        self.get_logger().error(reason)
        if not self.finished.done():
            self.finished.set_result(1)

    # -- shutdown --

    def close(self) -> dict[str, str]:
        """Close the bag (summary and metadata.yaml), log its counts and what was missed.

        Each topic's count comes with the publication sequence numbers it covered; a topic
        that is known to have missed messages (published before it was matched, or lost in
        between: see ``ros.delivery``) is logged as a warning ``shortfall: <topic>: ...``.
        Idempotent.

        Returns:
            Topic -> what it missed, for the topics known to have missed messages.
        """
        if self._closed:
            return self.delivery.shortfalls()
        self._closed = True
        # After Ctrl-C the context is shut down and the node logger cannot reach /rosout.
        alive = self.context.ok()
        for topic in self._subscriptions_by_topic if alive else ():
            # A second publisher seen only now makes the sequence numbers meaningless.
            self.delivery.saw_publishers(topic, self.count_publishers(topic))
        for subscription in self._subscriptions_by_topic.values():
            self.destroy_subscription(subscription)
        self._subscriptions_by_topic.clear()
        logger = (self.get_logger() if alive
                  else rclpy.logging.get_logger(f'{self.get_name()}_shutdown'))
        total = sum(self.counts.values())
        try:
            self._bag.close()
            unfinished = None
        except StereoMocapError as exc:
            self.exit_status = 1
            unfinished = f'{exc}: the bag has no metadata.yaml and may not be readable'
        if self.full is not None:
            # One line: the cause, what is kept, what to do.
            logger.error(f'{self.full}: recording stopped after {total} messages; ' + (
                unfinished or 'the bag is closed with them, readable') + '. Free some space, '
                'then record again into a new output')
        elif unfinished:
            logger.error(unfinished)
        per_topic = ', '.join(
            f'{t}: {n} {self.delivery.topics[t].summary()}'.rstrip()
            for t, n in self.counts.items()) or 'no topic'
        dropped = f', {self._dropped} dropped' if self._dropped else ''
        stopped = '; recording stopped early: disk full' if self.full is not None else ''
        logger.info(
            f'bag {self.output} closed: {total} messages ({per_topic}){dropped}{stopped}')
        shortfalls = self.delivery.shortfalls()
        for topic, missed in shortfalls.items():
            logger.warn(f'shortfall: {topic}: {missed}')
        if total == 0:
            # The folder is ours (an existing path is refused) and holds nothing: left
            # behind, it would only block a rerun with the same output.
            shutil.rmtree(self.output, ignore_errors=True)
            logger.info(f'no message recorded: removed the empty bag {self.output}')
        return shortfalls

    def drain(self, quiet_s: float = DRAIN_QUIET_S, limit_s: float = DRAIN_LIMIT_S) -> None:
        """Record on after a stop request until no message came for ``quiet_s`` seconds.

        At most ``limit_s`` seconds: so what the graph sent just before it stopped is in the
        bag.
        """
        before = total = sum(self.counts.values())
        start = last_change = time.monotonic()
        while rclpy.ok(context=self.context):
            now = time.monotonic()
            if now - last_change >= quiet_s or now - start >= limit_s:
                break
            rclpy.spin_once(self, timeout_sec=0.02)
            if sum(self.counts.values()) != total:
                total, last_change = sum(self.counts.values()), time.monotonic()
        self.get_logger().info(f'stop requested: {total - before} more messages recorded '
                               f'while draining ({time.monotonic() - start:.2f} s)')

    def destroy_node(self) -> None:
        """Close the bag, log the counters, then destroy the node."""
        try:
            self.close()
            self._diagnostics.log_summary()
        finally:
            super().destroy_node()


def _stop_on_signals(node: Recorder) -> threading.Event:
    """SIGINT and SIGTERM end the recording (exit status 0) after a drain; returns the flag."""
    requested = threading.Event()

    def on_signal(signum, frame):
        requested.set()
        if not node.finished.done():
            node.finished.set_result(0)

    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, on_signal)
    return requested


def _ignore_sigint() -> None:
    """Let a second Ctrl-C not interrupt closing the bag (main thread only)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def main(args: list[str] | None = None) -> int:
    """Run the recorder until Ctrl-C, shutdown, ``max_duration_s`` or a discovery failure.

    Returns:
        The exit status: 0 when recording ended normally, 1 on a configuration or discovery
        error, or when recording failed (disk full).
    """
    # Our own SIGINT/SIGTERM handling: rclpy's would shut the context down at once, and the
    # messages still on their way (the last frames of a graph stopped just before) be lost.
    if not init_ros(args, 'recorder', signal_handlers=False):
        return 1
    node = None
    status = 0
    try:
        node = Recorder()
        check_overrides(node)
        stop = _stop_on_signals(node)
        while not node.finished.done() and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
        status = node.finished.result() if node.finished.done() else 0
        if stop.is_set():
            node.drain()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StereoMocapError as exc:
        rclpy.logging.get_logger('recorder').error(str(exc))
        status = 1
    except RuntimeError:
        # A SIGTERM that shuts the context down while the executor builds its wait set
        # surfaces as RCLError ("the given context is not valid"), a RuntimeError, instead of
        # ExternalShutdownException (seen once in about fifteen suite runs): that is the
        # shutdown asked for. Anything else with the context still valid is a real error.
        if rclpy.ok():
            raise
    finally:
        _ignore_sigint()
        if node is not None:
            node.destroy_node()
            status = max(status, node.exit_status)
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
