"""ROS 2 launch file for a full ROS install: the stereo_mocap graph from its one description.

    ros2 launch stereo_mocap stereo_mocap.launch.py

The nodes, namespaces and parameter overrides come from ``stereo_mocap.ros.graph`` (the same
description ``make demo`` runs); every node gets the installed ``config/stereo_mocap.yaml``.
``launch`` and ``launch_ros`` are imported only inside ``generate_launch_description``, so the
node list can be built and checked where they are not installed.
"""

import os

from stereo_mocap.ros.graph import REPO_ROOT, stereo_graph


def node_arguments(params_file: str) -> list[dict]:
    """Keyword arguments of one ``launch_ros.actions.Node`` per node of the graph.

    A node's extra params files (the synthetic rig's world pose) are taken from the same
    installed ``config/`` folder as ``params_file``.
    """
    config = os.path.dirname(params_file)
    nodes = []
    for spec in stereo_graph():
        files = [os.path.join(config, *extra.relative_to(REPO_ROOT / 'config').parts)
                 for extra in spec.params_files]
        nodes.append({
            'package': 'stereo_mocap',
            'executable': spec.executable,
            'name': spec.executable,
            'namespace': spec.namespace or '',
            'parameters': [params_file, *files] + ([dict(spec.parameters)]
                                                   if spec.parameters else []),
            'output': 'screen',
        })
    return nodes


def generate_launch_description():
    """The launch description (needs ``launch`` and ``launch_ros``)."""
    from ament_index_python.packages import get_package_share_directory
    from launch_ros.actions import Node

    from launch import LaunchDescription

    params_file = os.path.join(get_package_share_directory('stereo_mocap'), 'config',
                               'stereo_mocap.yaml')
    return LaunchDescription([Node(**kwargs) for kwargs in node_arguments(params_file)])
