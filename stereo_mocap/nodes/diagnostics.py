"""A node's counters on ``/diagnostics`` about once a second, and in one line at shutdown.

Each node hands ``NodeDiagnostics`` a function that returns its ``core.health.Health`` (the
counters of its core objects, the level ``HealthWatch`` makes of them); this publishes it as
one ``diagnostic_msgs/DiagnosticStatus`` in a ``DiagnosticArray`` on ``/diagnostics``
(absolute, as ``diagnostic_updater`` publishes it, so an aggregator or ``rqt_robot_monitor``
sees every node): name the node's fully qualified name, level OK/WARN/ERROR, the message,
one key/value per counter. ``log_summary`` prints the counters when the node is destroyed.

``log_event`` is the rule for a counted problem's log line: its first occurrence is always
logged, the rest throttled (a throttled line once hid six different bad images behind one).
"""

import math
import sys
import time
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.qos import QoSProfile

from stereo_mocap.core.health import Health

TOPIC = '/diagnostics'
PERIOD_S = 1.0

# When each log_event call site (logger, file, line) last logged, time.monotonic() seconds.
# Not rclpy's throttle: it ties a call site to one set of filters, and a cause's first
# line must pass unthrottled where the later ones are throttled.
_LAST_LOGGED: dict[tuple[str, str, int], float] = {}


class NodeDiagnostics:
    """Publishes a node's health on ``/diagnostics`` every ``period_s`` (steady clock).

    Args:
        node: the rclpy node.
        health: returns the node's health now (called once per period, and at shutdown).
        period_s: seconds between reports.
    """

    def __init__(self, node, health: Callable[[], Health], period_s: float = PERIOD_S):
        self._node = node
        self._health = health
        self.last: Health | None = None
        self._pub = node.create_publisher(DiagnosticArray, TOPIC, QoSProfile(depth=10))
        # Steady: with use_sim_time and a paused /clock a ROS-time timer would stop, and a
        # stopped stream is what the report must show.
        self._timer = node.create_timer(period_s, self.publish,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def publish(self) -> Health:
        """Report the health now (the timer calls it); returns it."""
        health = self.last = self._health()
        status = DiagnosticStatus(
            level=bytes([health.level]), name=self._node.get_fully_qualified_name(),
            message=health.message, hardware_id='',
            values=[KeyValue(key=name, value=_text(value))
                    for name, value in health.counters.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._pub.publish(array)
        return health

    def log_summary(self) -> None:
        """One line of every counter, under ``<node logger>.counters`` (at shutdown)."""
        # Not the node's own logger: at shutdown its context may be gone (see CallbackCpu).
        health = self._health()
        rclpy.logging.get_logger(f'{self._node.get_logger().name}.counters').info(
            f'{health.level_name}: {health.summary()}')


def log_event(logger, level: str, message: str, first: bool, throttle_s: float) -> None:
    """Log a counted problem: always its cause's first occurrence, the rest throttled.

    Args:
        logger: the node's logger.
        level: 'info', 'warn' or 'error'.
        message: the line.
        first: it is the first occurrence of its cause.
        throttle_s: at most one line per ``throttle_s`` seconds from one call site for the
            later ones.
    """
    caller = sys._getframe(1)
    site = (logger.name, caller.f_code.co_filename, caller.f_lineno)
    now = time.monotonic()
    if first or now - _LAST_LOGGED.get(site, -math.inf) >= throttle_s:
        _LAST_LOGGED[site] = now
        # One line per severity: rclpy ties each call site to one severity.
        if level == 'error':
            logger.error(message)
        elif level == 'warn':
            logger.warn(message)
        else:
            logger.info(message)


def _text(value) -> str:
    return f'{value:g}' if isinstance(value, float) else str(value)
