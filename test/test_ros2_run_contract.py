"""The `ros2 run` contract: colcon builds the ament install tree, executables resolve the way
`ros2 run` resolves them (package prefix from the ament index, then lib/<package>/<exe>), and
they run with --ros-args (params file, namespace, remaps) and deliver JointState over DDS.
"""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from stereo_mocap.core.body.joint_angles import DOF_NAMES
from stereo_mocap.ros.graph import pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ('stereo_source', 'lk_tracker', 'triangulator', 'skeleton_solver', 'recorder',
               'demo', 'preview', 'generate_urdf')


@pytest.fixture(scope='module')
def install_tree(tmp_path_factory):
    work = tmp_path_factory.mktemp('colcon')
    colcon = Path(sys.executable).with_name('colcon')
    result = subprocess.run(
        [str(colcon), 'build', '--paths', str(REPO_ROOT), '--build-base', str(work / 'build'),
         '--install-base', str(work / 'install'), '--event-handlers', 'console_direct-'],
        cwd=work, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    prefix = work / 'install' / 'stereo_mocap'
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(prefix)] + ([env['AMENT_PREFIX_PATH']] if env.get('AMENT_PREFIX_PATH') else []))
    env['PYTHONPATH'] = os.pathsep.join([str(site)] + (
        [env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    yield prefix, env
    shutil.rmtree(work / 'build', ignore_errors=True)


def resolve(env: dict, executable: str) -> Path:
    """What `ros2 run stereo_mocap <executable>` runs: the ament prefix, then lib/<pkg>/."""
    out = subprocess.run(
        [sys.executable, '-c', 'from ament_index_python.packages import get_package_prefix;'
                               "print(get_package_prefix('stereo_mocap'))"],
        env=env, capture_output=True, text=True, timeout=60, cwd='/')
    assert out.returncode == 0, out.stderr
    return Path(out.stdout.strip()) / 'lib' / 'stereo_mocap' / executable


def test_install_tree_has_executables_and_shared_files(install_tree):
    prefix, env = install_tree
    for name in EXECUTABLES:
        path = resolve(env, name)
        assert path.is_file() and os.access(path, os.X_OK), path
    share = prefix / 'share' / 'stereo_mocap'
    for rel in ('package.xml', 'config/stereo_mocap.yaml', 'config/urdf/human.urdf',
                'config/calibration/synthetic_left.yaml', 'launch/stereo_mocap.launch.py'):
        assert (share / rel).is_file(), rel
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'stereo_mocap'
    assert marker.is_file()


def test_installed_executables_run_the_graph_with_ros_args(install_tree, tmp_path):
    prefix, env = install_tree
    domain = pick_domain_id()
    env = dict(env, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_LOG_DIR=str(tmp_path / 'log'), PYTHONUNBUFFERED='1')
    params = prefix / 'share' / 'stereo_mocap' / 'config' / 'stereo_mocap.yaml'
    # The solver's output is remapped, to prove remaps reach the installed executables.
    # Downstream first, so the chain is up when the source starts its scene. The source waits
    # for one subscriber per topic (the trackers), not for the triangulator's camera_info
    # subscription, which discovery may match a second or two later: hence 6 s for 15 frames.
    nodes = [
        ('skeleton_solver', ['-r', 'skeleton/joint_states:=/person/joint_states']),
        ('triangulator', []),
        ('lk_tracker', ['-r', '__ns:=/stereo/left']),
        ('lk_tracker', ['-r', '__ns:=/stereo/right']),
        ('stereo_source', ['-p', 'duration_s:=6.0', '-p', 'fps:=10.0']),
    ]
    processes = []
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = Node('contract_watcher', context=context)
    received = []
    node.create_subscription(JointState, '/person/joint_states', received.append, 50)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        for i, (exe, args) in enumerate(nodes):
            log = open(tmp_path / f'{i}-{exe}.log', 'wb')
            processes.append(subprocess.Popen(
                [str(resolve(env, exe)), '--ros-args', '--params-file', str(params), *args],
                env=env, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path))
        deadline = time.monotonic() + 90.0
        while len(received) < 15 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            for p in processes:
                assert p.poll() is None, f'a node exited early; logs in {tmp_path}'
        assert len(received) >= 15, f'only {len(received)} joint states; logs in {tmp_path}'
        assert list(received[-1].name) == list(DOF_NAMES)
    finally:
        for p in processes:
            if p.poll() is None:
                p.send_signal(2)
        for p in processes:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=15)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
