"""The one `main()` every stereo_mocap node shares: the Jazzy spin-and-shutdown idiom.

Nodes spin in rclpy's ``EventsExecutor`` (C++ event queue, callbacks run as their events
arrive) rather than the default ``SingleThreadedExecutor``, which rebuilds a wait set over
every subscription, timer and parameter service of the node on each spin in Python.
Measured here between two processes: 12 us instead of 107 us of executor work per message,
one-hop latency 0.21 ms instead of 0.38 ms (p50). ``STEREO_MOCAP_EXECUTOR=single`` selects
the default executor (for comparison measurements).
"""

import difflib
import faulthandler
import os
import re
import signal
import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.signals import SignalHandlerOptions

from stereo_mocap.core.errors import StereoMocapError

EXECUTORS = ('events', 'single')
_SPIN_TIMEOUT_S = 0.25   # how often the spin loop checks for shutdown, s
#: Longest wait at shutdown for the subscribers to acknowledge what a node published, s.
ACK_WAIT_S = 2.0
#: Longest a shutdown may take once the spin has ended, s: then every thread's stack is
#: written to stderr (the node's log) and the process exits with status 1.
SHUTDOWN_LIMIT_S = ACK_WAIT_S + 6.0


def make_executor(context=None, kind: str | None = None):
    """The executor the nodes spin in.

    Args:
        context: the rclpy context (None: the default context).
        kind: 'events' (``rclpy.experimental.EventsExecutor``) or 'single'
            (``SingleThreadedExecutor``); None reads ``STEREO_MOCAP_EXECUTOR`` (default
            'events').

    Raises:
        StereoMocapError: an unknown kind.
    """
    kind = kind or os.environ.get('STEREO_MOCAP_EXECUTOR', 'events') or 'events'
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    raise StereoMocapError(
        f'STEREO_MOCAP_EXECUTOR: expected one of {", ".join(EXECUTORS)}, got {kind!r}')


def run_node(node_class, name: str, args: list[str] | None = None) -> int:
    """Create a node and spin it until Ctrl-C or an external shutdown.

    Bad static configuration fails at start-up with one fatal log line naming the problem
    and exit status 1: a parameter out of range, an inconsistent core configuration, an
    override of a parameter the node does not have (with the nearest name it has), a
    params file that is missing or not valid YAML.

    Args:
        node_class: the Node subclass (constructed without arguments).
        name: the logger name for a start-up failure (the node's default name).
        args: command-line arguments for ``rclpy.init`` (None: ``sys.argv``).

    A shutdown that takes longer than ``SHUTDOWN_LIMIT_S`` after the spin has ended is cut
    short: every thread's stack goes to stderr and the process exits with status 1.

    Returns:
        0 on a normal shutdown (also Ctrl-C during start-up), 1 when the parameters are
        invalid.
    """
    if not init_ros(args, name):
        return 1
    node = None
    try:
        executor = make_executor()
        node = node_class()
        check_overrides(node)
    except (ParameterException, StereoMocapError) as error:
        rclpy.logging.get_logger(name).fatal(f'invalid parameters: {error}')
        if node is not None:
            # The one line says it all: not the shutdown summaries of a node that never ran
            # (its <name>.counters, .cpu, ... loggers are below its own).
            rclpy.logging.set_logger_level(node.get_logger().name,
                                           rclpy.logging.LoggingSeverity.WARN)
            node.destroy_node()
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:
        # Ctrl-C while the node is being built (a bag opened, a scene rendered): a stop.
        rclpy.logging.get_logger(name).info('stopped during start-up')
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        return 0
    stop_requested = _remember_sigint()
    try:
        executor.add_node(node)
        # spin() of these wheels' EventsExecutor never runs a callback (it busy-loops);
        # spin_once with a timeout runs every event it finds and returns to check shutdown.
        while rclpy.ok() and not stop_requested.is_set():
            try:
                executor.spin_once(timeout_sec=_SPIN_TIMEOUT_S)
            except RuntimeError:
                # When Ctrl-C's KeyboardInterrupt is raised while the EventsExecutor hands
                # an event to Python, it surfaces as "Unable to convert call argument"
                # instead (seen about once in thirty graph runs): that is the shutdown.
                if rclpy.ok() and not stop_requested.is_set():
                    raise
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # A stop that hangs is ended, and says where: seen once in a full test run, a
        # solver that had logged its shutdown summary never exited.
        faulthandler.dump_traceback_later(SHUTDOWN_LIMIT_S, exit=True)
        executor.shutdown()
        if hasattr(node, 'stop_publishing'):   # a source's own thread: nothing new meanwhile
            node.stop_publishing()
        wait_for_acknowledgements(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def wait_for_acknowledgements(node, timeout_s: float = ACK_WAIT_S) -> None:
    """Before a node goes, let its subscribers acknowledge what it published (reliable).

    A message lost on the way is sent again only while its writer exists: a source that
    exited right after its last pairs left them lost for a recorder that had not received
    them yet (make demo's loop under load: the last 34 ground-truth messages of a run). A
    stop waits at most ``timeout_s`` in all; what was not acknowledged by then is logged.
    """
    if not node.context.ok():
        return
    deadline = time.monotonic() + timeout_s
    waiting = []
    for publisher in node.publishers:
        left = Duration(seconds=max(0.0, deadline - time.monotonic()))
        if not publisher.wait_for_all_acked(left):
            waiting.append(publisher.topic_name)
    if waiting:
        rclpy.logging.get_logger(f'{node.get_logger().name}.shutdown').warn(
            f'not acknowledged by every subscriber within {timeout_s:g} s: '
            f'{", ".join(waiting)}')


def init_ros(args: list[str] | None, name: str, signal_handlers: bool = True) -> bool:
    """``rclpy.init``; False after one fatal line when the arguments cannot be used.

    A params file that is missing or not valid YAML makes rcl refuse the arguments.

    Args:
        args: the command line (None: ``sys.argv``).
        name: the logger name for the failure.
        signal_handlers: install rclpy's SIGINT/SIGTERM handlers (False: the caller has
            its own; rclpy's shut the context down at once).
    """
    options = SignalHandlerOptions.ALL if signal_handlers else SignalHandlerOptions.NO
    try:
        rclpy.init(args=args, signal_handler_options=options)
    except rclpy_implementation.RCLError as error:
        # rcl's message ends in source locations ("..., at /project/src/parser.c:271").
        reason = re.split(r', at /', str(error).replace('\n', ' '))[0]
        rclpy.logging.get_logger(name).fatal(
            f'cannot start: {reason} (check the --params-file path and that it is YAML '
            f'with the parameters under "<node name>: ros__parameters:")')
        return False
    return True


def check_overrides(node) -> None:
    """Refuse parameter overrides (command line, params file) the node never declared.

    rclpy ignores them silently: with ``-p pyramid_level:=2`` a tracker ran on its defaults.
    QoS overrides (``qos_overrides.*``) are rclpy's own and left alone.

    Raises:
        StereoMocapError: naming each unknown parameter and the nearest declared one.
    """
    declared = set(node._parameters)
    unknown = sorted(name for name in node._parameter_overrides
                     if name not in declared and not name.startswith('qos_overrides.'))
    if not unknown:
        return
    problems = []
    for name in unknown:
        near = difflib.get_close_matches(name, declared, n=1, cutoff=0.6)
        problems.append(f'{name!r}' + (f' (did you mean {near[0]!r}?)' if near else ''))
    raise StereoMocapError(
        f'{node.get_name()} has no parameter {", ".join(problems)}; its parameters: '
        f'{", ".join(sorted(declared))}')


def _remember_sigint() -> threading.Event:
    """Make SIGINT set the returned event; the main loop stops between callbacks.

    A Python-level handler that does not raise: a KeyboardInterrupt raised inside a callback
    cut the solver between its joint_states and its root_pose, and the last root pose of a
    run was lost (the demo's bag: 19 of 20). Our loop never blocks longer than
    ``_SPIN_TIMEOUT_S``, so it does not need rclpy's own SIGINT handler (which this replaces)
    to wake it. A second Ctrl-C raises KeyboardInterrupt, for a node stuck in a callback.
    """
    requested = threading.Event()

    def on_sigint(signum, frame):
        if requested.is_set():
            raise KeyboardInterrupt
        requested.set()

    signal.signal(signal.SIGINT, on_sigint)
    return requested


class CallbackCpu:
    """CPU time a node's callbacks use, for the summary it logs at shutdown.

    ``with meter:`` around a callback's body adds its thread CPU time (``time.thread_time``:
    this thread only, so DDS's own threads and waiting are left out). The process's CPU minus
    this is what the middleware and the executor cost (``make bench-graph`` reads the line).
    """

    def __init__(self):
        self.seconds = 0.0
        self._started = 0.0

    def __enter__(self) -> 'CallbackCpu':
        self._started = time.thread_time()
        return self

    def __exit__(self, *exc) -> None:
        self.seconds += time.thread_time() - self._started

    def summary(self, frames: int) -> str:
        """e.g. 'callback CPU: 1.92 ms per frame over 300 frames (thread time)'."""
        per_frame = 1000.0 * self.seconds / frames if frames else float('nan')
        return f'callback CPU: {per_frame:.2f} ms per frame over {frames} frames (thread time)'

    def log(self, node, frames: int) -> None:
        """Log the summary under ``<node logger>.cpu``.

        Not the node's own logger: at shutdown its context is gone, and a node logger would
        also try /rosout and print a failure to publish there.
        """
        rclpy.logging.get_logger(f'{node.get_logger().name}.cpu').info(self.summary(frames))
