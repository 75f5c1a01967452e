"""The node graph, described once: which executables, namespaces and parameters make it up.

``make demo`` starts it from this description (and so can tests and benchmarks), and
``launch/stereo_mocap.launch.py`` builds a ROS launch description from the same list for
users with a full ROS install. ``GraphProcesses`` runs the nodes as separate processes over
DDS here, where no ``ros2 launch`` exists.
"""

import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PARAMS_FILE = REPO_ROOT / 'config' / 'stereo_mocap.yaml'
FASTDDS_PROFILES_FILE = REPO_ROOT / 'config' / 'dds' / 'fastdds_profiles.xml'
#: The synthetic scene's rig in its world, as ``calibrate --world`` writes a rig's: the
#: triangulator gets it explicitly for ``source:=synthetic`` (any other source brings its own,
#: or the triangulator derives it from the person).
SYNTHETIC_WORLD_FILE = REPO_ROOT / 'config' / 'calibration' / 'synthetic_world.yaml'


@dataclass(frozen=True)
class NodeSpec:
    """One node process of the graph.

    Attributes:
        label: a short unique name for logs (``tracker_left``).
        executable: the node's executable and module name under ``stereo_mocap.nodes``.
        namespace: the node's namespace ('' for the root).
        parameters: parameter overrides on top of the parameters files.
        params_files: more parameters files, after the graph's (e.g. a world pose).
    """

    label: str
    executable: str
    namespace: str = ''
    parameters: dict = field(default_factory=dict)
    params_files: tuple[Path, ...] = ()


#: The links of the standard graph downstream of the source, as the source's
#: ``wait_for_topics`` start barrier takes them: (topic, min publishers, min subscribers).
#: The source counts its own subscribers itself (``min_*_subscribers``).
GRAPH_LINKS = (
    ('/stereo/left/joints_2d', 1, 1),          # tracker -> triangulator
    ('/stereo/right/joints_2d', 1, 1),
    ('/stereo/left/joints_2d_hint', 1, 1),     # triangulator -> tracker
    ('/stereo/right/joints_2d_hint', 1, 1),
    ('/skeleton/points', 1, 1),                # triangulator -> solver
    ('/skeleton/person', 1, 1),                # triangulator -> solver (latched)
    ('/skeleton/joint_states', 1, 0),          # solver -> whoever listens
)
#: The source's own topics; the recorder's subscriptions to them are counted by
#: ``min_image_subscribers`` / ``min_camera_info_subscribers``.
SOURCE_TOPICS = ('/stereo/left/image_raw', '/stereo/right/image_raw',
                 '/stereo/left/camera_info', '/stereo/right/camera_info')


#: The settle after the barrier (s), for the nodes to match each other (measured: no frame
#: lost inside the graph with 0.5 s). A watcher outside the graph (the demo's, a test's, the
#: benchmark's) is matched as fast only if its process loads the graph's Fast DDS profile too
#: (``use_graph_dds_profile``); one announcing every 3 s may miss the first frames.
GRAPH_SETTLE_S = 0.5


#: What the nodes log when they lose a frame (a count in the group), so a drop is always
#: attributed: node label -> patterns.
LOSS_PATTERNS = {
    'triangulator': (r'(\d+) joints_2d frames left unpaired', r'(\d+) frames skipped between',
                     r'\((\d+) joints_2d frames dropped while waiting'),
    'tracker_left': (r'bad image dropped \((\d+) so far', r'(\d+) hints older than'),
    'tracker_right': (r'bad image dropped \((\d+) so far', r'(\d+) hints older than'),
    'solver': (r'frame dropped',),
}


def wait_for_topics(record_topics: tuple[str, ...] = ()) -> list[str]:
    """The source's ``wait_for_topics`` entries for the standard graph and a recorder.

    Each recorded topic other than the source's own needs one more subscriber (the recorder)
    and a publisher (it subscribes only once it has seen one).
    """
    links = {topic: [publishers, subscribers] for topic, publishers, subscribers in GRAPH_LINKS}
    for topic in record_topics:
        if topic not in SOURCE_TOPICS:
            counts = links.setdefault(topic, [1, 0])
            counts[0], counts[1] = max(counts[0], 1), counts[1] + 1
    return [f'{topic} {publishers} {subscribers}'
            for topic, (publishers, subscribers) in links.items()]


def stereo_graph(source_parameters: dict | None = None,
                 record_topics: tuple[str, ...] = (),
                 record_output: str | None = None,
                 tracker_parameters: dict | None = None,
                 world_file: Path | None = None) -> tuple[NodeSpec, ...]:
    """The stereo motion-capture graph: source, two trackers, triangulator, solver.

    Args:
        source_parameters: overrides for ``stereo_source`` (e.g. motion, duration_s).
        record_topics: topics for a ``recorder`` node; none means no recorder.
        record_output: the recorder's bag folder.
        tracker_parameters: overrides for both ``lk_tracker`` nodes (e.g.
            ``image_transport``).
        world_file: the triangulator's world pose params file (``calibrate --world``);
            None: ``SYNTHETIC_WORLD_FILE`` for the synthetic source, else none (the
            triangulator derives the world from the person).
    """
    # Downstream first, the source last. The source starts its scene once the whole graph
    # is matched: its own subscribers (the trackers' images and camera_info, the
    # triangulator's camera_info, the recorder for what it records) and, through
    # wait_for_topics, every link further down (trackers -> triangulator -> solver), then
    # after a short settle for the other nodes to match each other. Counting fewer lets the
    # scene start before the triangulator has its calibration or the solver its points,
    # and the first frames are lost.
    records = {kind: any(topic.endswith(kind) for topic in record_topics)
               for kind in ('image_raw', 'camera_info')}
    source = {'min_image_subscribers': 1 + records['image_raw'],
              'min_camera_info_subscribers': 2 + records['camera_info'],
              'wait_for_topics': wait_for_topics(record_topics),
              'start_delay_s': GRAPH_SETTLE_S}
    source.update(source_parameters or {})
    if world_file is None and source.get('source', 'synthetic') == 'synthetic':
        world_file = SYNTHETIC_WORLD_FILE
    specs = []
    if record_topics:
        recorder = {'topics': list(record_topics)}
        if record_output:
            recorder['output'] = str(record_output)
        specs.append(NodeSpec('recorder', 'recorder', parameters=recorder))
    specs += [
        NodeSpec('solver', 'skeleton_solver'),
        NodeSpec('triangulator', 'triangulator',
                 params_files=(Path(world_file),) if world_file is not None else ()),
        NodeSpec('tracker_left', 'lk_tracker', namespace='/stereo/left',
                 parameters=dict(tracker_parameters or {})),
        NodeSpec('tracker_right', 'lk_tracker', namespace='/stereo/right',
                 parameters=dict(tracker_parameters or {})),
        NodeSpec('source', 'stereo_source', parameters=source),
    ]
    return tuple(specs)


def _parameter_text(value) -> str:
    """A parameter value as ``--ros-args -p name:=value`` expects it (YAML)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ','.join(_parameter_text(v) for v in value) + ']'
    if value == '':
        return "''"   # 'name:=' alone is refused by rcl's argument parser
    return str(value)


def node_command(spec: NodeSpec, params_file: Path = DEFAULT_PARAMS_FILE) -> list[str]:
    """The command line that runs one node here (``python -m``, as ``ros2 run`` would)."""
    command = [sys.executable, '-m', f'stereo_mocap.nodes.{spec.executable}', '--ros-args',
               '--params-file', str(params_file)]
    for extra in spec.params_files:
        command += ['--params-file', str(extra)]
    if spec.namespace:
        command += ['-r', f'__ns:={spec.namespace}']
    for name, value in spec.parameters.items():
        command += ['-p', f'{name}:={_parameter_text(value)}']
    return command


def use_graph_dds_profile() -> None:
    """Make this process's own ROS participants use the graph's Fast DDS profile.

    For the demo's, the tests' and the benchmark's watcher nodes: Fast DDS reads the profile
    once, when the process creates its first participant, so call this before ``rclpy.init``.
    A profile the user chose (``FASTRTPS_DEFAULT_PROFILES_FILE``) is kept.
    """
    os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(FASTDDS_PROFILES_FILE))


# Domain IDs whose DDS ports (7400 + 250 x ID + ..., RTPS's default port mapping) stay out of
# Linux's default ephemeral range, 32768-60999, where the kernel may give one to any outgoing
# socket: 0-101 and 215-232 (ROS 2's "The ROS_DOMAIN_ID" guidance), here without 0, the
# domain a user's own graph runs on by default.
ISOLATED_DOMAIN_IDS = tuple(range(1, 102)) + tuple(range(215, 233))


def _participants_on(domain_id: int, slots: int = 4) -> bool:
    """Whether a DDS participant of this host holds one of the domain's first discovery ports.

    Those are 7410 + 250 x ID + 2 x participant, for participants 0 to ``slots`` - 1; a
    participant binds its own exclusively (unlike the multicast port), so a bind fails.
    """
    for participant in range(slots):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(('127.0.0.1', 7410 + 250 * domain_id + 2 * participant))
            except OSError:
                return True
    return False


def pick_domain_id(rng: random.Random | None = None) -> int:
    """A ``ROS_DOMAIN_ID`` for a run of our own (a test, the demo, a benchmark).

    Random among ``ISOLATED_DOMAIN_IDS``, and one no participant of this host uses yet, so
    that runs side by side (or another program's DDS traffic) never cross-talk.
    """
    candidates = list(ISOLATED_DOMAIN_IDS)
    (rng or random).shuffle(candidates)
    return next((d for d in candidates if not _participants_on(d)), candidates[0])


def local_ros_environment(log_dir: Path, domain_id: int | None = None) -> dict:
    """This process's environment for the nodes: DDS kept on this host, logs in ``log_dir``.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set to LOCALHOST unless the user already set it;
    ``ROS_DOMAIN_ID`` is set only when given (tests give each run its own);
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` points at ``config/dds/fastdds_profiles.xml`` (faster
    re-discovery of a restarted node) unless the user already set it.
    """
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(FASTDDS_PROFILES_FILE))
    env['ROS_LOG_DIR'] = str(log_dir)
    env['PYTHONUNBUFFERED'] = '1'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    return env


class GraphProcesses:
    """The graph's nodes as running processes; a context manager that always stops them.

    Args:
        specs: the nodes to start.
        log_dir: each node's output goes to ``<log_dir>/<label>.log``.
        env: the processes' environment (see ``local_ros_environment``).
        params_file: the parameters file every node gets.
        command_prefix: words put before every node's command, e.g. an ``nsenter`` that runs
            the nodes in another network namespace (a second host); it must execute the
            command itself, so that the process started is the node and gets its signals.
    """

    def __init__(self, specs, log_dir: Path, env: dict,
                 params_file: Path = DEFAULT_PARAMS_FILE, command_prefix: tuple = ()):
        self.specs = tuple(specs)
        self.log_dir = Path(log_dir)
        self.env = env
        self.params_file = params_file
        self.command_prefix = list(command_prefix)
        self.processes: dict[str, subprocess.Popen] = {}

    def __enter__(self) -> 'GraphProcesses':
        self.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            for spec in self.specs:
                self._spawn(spec)
        except BaseException:
            self.stop()
            raise
        return self

    def _spawn(self, spec: NodeSpec, log_mode: str = 'wb') -> None:
        with open(self.log_dir / f'{spec.label}.log', log_mode) as log:
            # A process group of its own: a Ctrl-C in the terminal reaches only the process
            # that started the graph, which stops the nodes in its order (source first,
            # recorder last); sent to all at once, the recorder stopped with the source and
            # the run's last messages were lost.
            self.processes[spec.label] = subprocess.Popen(
                self.command_prefix + node_command(spec, self.params_file), cwd=REPO_ROOT,
                env=self.env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                process_group=0)

    def kill(self, label: str) -> int:
        """Kill one node at once (SIGKILL, as a crash would end it); returns its exit code."""
        process = self.processes[label]
        process.kill()
        return process.wait(timeout=15.0)

    def restart(self, label: str) -> None:
        """Start one node again with its spec (its log is appended to); it must have ended.

        Raises:
            RuntimeError: the node is still running.
        """
        if self.processes[label].poll() is None:
            raise RuntimeError(f'{label} is still running; stop or kill it first')
        spec = next(spec for spec in self.specs if spec.label == label)
        self._spawn(spec, log_mode='ab')

    def __exit__(self, *exc) -> None:
        self.stop()

    def exited(self) -> dict[str, int]:
        """Processes that have ended, with their exit codes."""
        return {label: p.returncode for label, p in self.processes.items()
                if p.poll() is not None}

    def log(self, label: str) -> str:
        """What one node has printed so far."""
        path = self.log_dir / f'{label}.log'
        return path.read_text(errors='replace') if path.exists() else ''

    def stop(self, timeout_s: float = 15.0, first: tuple[str, ...] = (),
             last: tuple[str, ...] = (), settle_s: float = 0.0) -> dict:
        """Stop every node: SIGINT to those in ``first``, then the rest, then ``last``.

        Each group is stopped (or killed after ``timeout_s``) before the next gets its
        SIGINT, ``settle_s`` later: what the earlier ones sent is processed meanwhile.

        Returns:
            Exit code per node; None for one that had to be killed.
        """
        codes = {}
        middle = tuple(label for label in self.processes
                       if label not in first and label not in last)
        groups = [[label for label in group if label in self.processes]
                  for group in (first, middle, last)]
        for index, group in enumerate(group for group in groups if group):
            if index and settle_s:
                time.sleep(settle_s)
            for label in group:
                if self.processes[label].poll() is None:
                    self.processes[label].send_signal(signal.SIGINT)
            deadline = time.monotonic() + timeout_s
            for label in group:
                process = self.processes[label]
                try:
                    codes[label] = process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(timeout=timeout_s)
                    codes[label] = None
        return codes


def logged_losses(graph: GraphProcesses) -> str:
    """The last count each node logged of each kind of loss (``LOSS_PATTERNS``; '' if none)."""
    found = []
    for label, patterns in LOSS_PATTERNS.items():
        text = graph.log(label)
        for pattern in patterns:
            matches = re.findall(pattern, text)
            if matches:
                count = matches[-1] if matches[-1] else str(len(matches))
                if count == '0':
                    continue
                found.append(f'{label}: {count} x "{pattern.split(")", 1)[-1].strip()}"')
    return '; '.join(found)
