"""ament_python packaging for stereo_mocap (colcon build, ros2 run)."""

import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'stereo_mocap'


def config_data_files():
    """Install everything under config/ into share/stereo_mocap/config, keeping sub-folders."""
    entries = {}
    for path in glob.glob('config/**/*', recursive=True):
        if os.path.isfile(path):
            entries.setdefault(os.path.join('share', PACKAGE, os.path.dirname(path)), []).append(
                path)
    return sorted(entries.items())


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/launch', glob.glob('launch/*.launch.py')),
        *config_data_files(),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='stereo_mocap developers',
    maintainer_email='stereo-mocap@example.org',
    description='Stereo marker motion capture: pyramidal LK tracking, epipolar triangulation '
                'and hierarchical joint rotations published as sensor_msgs/JointState.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'demo = stereo_mocap.cli.demo:main',
            'preview = stereo_mocap.cli.preview:main',
            'generate_urdf = stereo_mocap.core.body.urdf:main',
            'stereo_source = stereo_mocap.nodes.stereo_source:main',
            'lk_tracker = stereo_mocap.nodes.lk_tracker:main',
            'triangulator = stereo_mocap.nodes.triangulator:main',
            'skeleton_solver = stereo_mocap.nodes.skeleton_solver:main',
            'recorder = stereo_mocap.nodes.recorder:main',
        ],
    },
)
