"""The core is ROS-free: importing every core module must not import rclpy or messages."""

import subprocess
import sys

from conftest import REPO_ROOT

_CHECK = """
import importlib, pkgutil, sys
import stereo_mocap.core as core
names = [m.name for m in pkgutil.walk_packages(core.__path__, 'stereo_mocap.core.')]
for name in names:
    importlib.import_module(name)
ros = sorted(m for m in sys.modules
             if m.split('.')[0] in ('rclpy', 'sensor_msgs', 'geometry_msgs', 'std_msgs',
                                    'visualization_msgs', 'builtin_interfaces'))
print(len(names), ros)
sys.exit(1 if ros else 0)
"""


def test_core_imports_without_rclpy():
    result = subprocess.run([sys.executable, '-c', _CHECK], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    count = int(result.stdout.split()[0])
    assert count >= 8, f'expected the core modules to be found, got {result.stdout!r}'
