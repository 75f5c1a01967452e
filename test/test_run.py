"""nodes/run.py: the executor the nodes spin in."""

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.nodes.run import make_executor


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
