"""nodes/run.py: the executor the nodes spin in, and a shutdown that cannot hang."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.nodes.run import SHUTDOWN_LIMIT_S, make_executor
from stereo_mocap.ros.graph import local_ros_environment, pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_executor_choice(monkeypatch):
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        monkeypatch.delenv('STEREO_MOCAP_EXECUTOR', raising=False)
        events = make_executor(context)
        assert not isinstance(events, SingleThreadedExecutor)
        assert type(events).__name__ == 'EventsExecutor'
        events.shutdown()
        monkeypatch.setenv('STEREO_MOCAP_EXECUTOR', 'single')
        single = make_executor(context)
        assert isinstance(single, SingleThreadedExecutor)
        single.shutdown()
        with pytest.raises(StereoMocapError, match='STEREO_MOCAP_EXECUTOR'):
            make_executor(context, 'threads')
    finally:
        rclpy.try_shutdown(context=context)


# A node whose destroy_node never returns (the hang the limit is for), run by run_node.
_HANGING_NODE = '''
import sys, time
from rclpy.node import Node
from stereo_mocap.nodes.run import run_node

class Hanging(Node):
    def __init__(self):
        super().__init__('hanging_node')
        # Said from the spin, so the test's SIGINT finds run_node's handler in place.
        self._said = False
        self.create_timer(0.05, self._say_spinning)

    def _say_spinning(self):
        if not self._said:
            self._said = True
            print('spinning', flush=True)

    def destroy_node(self):
        time.sleep(120.0)

sys.exit(run_node(Hanging, 'hanging_node'))
'''


def _interrupt(tmp_path, script: str, ready: str, timeout_s: float) -> tuple[int, float, str]:
    """Run a node script, SIGINT it once it prints ``ready``: (exit status, s to exit, output)."""
    env = local_ros_environment(tmp_path, pick_domain_id())
    process = subprocess.Popen([sys.executable, '-c', script], cwd=REPO_ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert process.stdout.readline().strip() == ready
        started = time.monotonic()
        process.send_signal(signal.SIGINT)
        code = process.wait(timeout=timeout_s)
        return code, time.monotonic() - started, process.stdout.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10.0)


def test_a_shutdown_that_hangs_ends_with_the_stacks_and_status_1(tmp_path):
    code, took, output = _interrupt(tmp_path, _HANGING_NODE, 'spinning', SHUTDOWN_LIMIT_S + 20.0)
    assert code == 1, output
    assert SHUTDOWN_LIMIT_S - 0.5 < took < SHUTDOWN_LIMIT_S + 15.0, took
    # faulthandler's dump: every thread's stack, the hanging call in it.
    assert 'Timeout' in output and 'in destroy_node' in output, output


# A node still being built when Ctrl-C comes (a source opening a large bag, say).
_SLOW_STARTING_NODE = '''
import sys, time
from rclpy.node import Node
from stereo_mocap.nodes.run import run_node

class SlowStart(Node):
    def __init__(self):
        super().__init__('slow_start_node')
        print('constructing', flush=True)
        time.sleep(60.0)

sys.exit(run_node(SlowStart, 'slow_start_node'))
'''


def test_ctrl_c_during_start_up_is_a_stop_without_a_traceback(tmp_path):
    code, _, output = _interrupt(tmp_path, _SLOW_STARTING_NODE, 'constructing', 20.0)
    assert code == 0, output
    assert 'stopped during start-up' in output and 'Traceback' not in output, output
