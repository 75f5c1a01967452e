"""ROS 2 launch file for a full ROS install: the stereo_mocap graph from its one description.

    ros2 launch stereo_mocap stereo_mocap.launch.py [model:=points]

The nodes, namespaces and parameter overrides come from ``stereo_mocap.ros.graph`` (the same
description ``make demo`` runs); every node gets the installed ``config/stereo_mocap.yaml``.
The launch argument ``model`` (``skeleton``, the default, or ``points``) sets the
triangulator's reconstruction model.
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
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from launch import LaunchDescription
    from stereo_mocap.core.pipeline import MODELS
    from stereo_mocap.nodes.triangulator import TriangulatorSettings

    params_file = os.path.join(get_package_share_directory('stereo_mocap'), 'config',
                               'stereo_mocap.yaml')
    # The triangulator's own choices and default (TriangulatorSettings), not a copy of them.
    actions = [DeclareLaunchArgument('model', default_value=TriangulatorSettings.model,
                                     choices=list(MODELS),
                                     description=f'triangulator model: {" | ".join(MODELS)}')]
    for kwargs in node_arguments(params_file):
        if kwargs['executable'] == 'triangulator':
            kwargs['parameters'] = [*kwargs['parameters'],
                                    {'model': LaunchConfiguration('model')}]
        actions.append(Node(**kwargs))
    return LaunchDescription(actions)
