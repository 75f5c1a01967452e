"""Test-wide settings: keep ROS logs and DDS traffic local to each run."""

import array
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from stereo_mocap.ros.graph import pick_domain_id, use_graph_dds_profile

# rclpy writes logs under ~/.ros/log unless told otherwise; DDS stays on loopback.
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='stereo_mocap_ros_log_'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
# The test process's own watcher nodes use the graph's Fast DDS profile too (Fast DDS reads it
# once, at the first participant), so they discover restarted nodes as fast as the graph does.
use_graph_dds_profile()

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / 'shared' / 'data' / 'real'


@pytest.fixture(scope='session')
def shared_data() -> Path:
    """The shared real-data folder (../shared/data/real); a missing folder fails the test."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f'shared data folder {SHARED_DATA} is missing: clone the project with '
                    f'shared/ beside it (see README)')
    return SHARED_DATA


def plain_message(value):
    """A comparable value: ROS messages as dicts of fields, arrays as lists."""
    if hasattr(type(value), 'get_fields_and_field_types'):
        return {name: plain_message(getattr(value, name))
                for name in type(value).get_fields_and_field_types()}
    if isinstance(value, (array.array, np.ndarray)):
        return value.tolist()
    if isinstance(value, list):
        return [plain_message(v) for v in value]
    return value


@pytest.fixture
def context():
    """A private rclpy context on a random domain, for in-process node tests."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=pick_domain_id())
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def wait_for_graph(done, timeout_s: float, graphs, what: str, step) -> bool:
    """Call ``step()`` until ``done()`` (True) or ``timeout_s`` (False).

    Fails the test, with the node's log, as soon as a process of ``graphs``
    (``GraphProcesses``) has exited: waiting longer would only hide that.
    """
    deadline = time.monotonic() + timeout_s
    while not done():
        for graph in graphs:
            if graph.exited():
                pytest.fail(f'{graph.exited()} exited while waiting for {what}:\n'
                            + '\n'.join(graph.log(k)[-3000:] for k in graph.exited()))
        if time.monotonic() > deadline:
            return False
        step()
    return True
