"""The one `main()` every stereo_mocap node shares: the Jazzy spin-and-shutdown idiom."""

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException

from stereo_mocap.core.errors import StereoMocapError


def run_node(node_class, name: str, args: list[str] | None = None) -> int:
    """Create a node and spin it until Ctrl-C or an external shutdown.

    Bad static configuration (a parameter out of range, an inconsistent core configuration)
    fails at start-up: a fatal log naming the problem and exit status 1.

    Args:
        node_class: the Node subclass (constructed without arguments).
        name: the logger name for a start-up failure (the node's default name).
        args: command-line arguments for ``rclpy.init`` (None: ``sys.argv``).

    Returns:
        0 on a normal shutdown, 1 when the parameters are invalid.
    """
    rclpy.init(args=args)
    try:
        node = node_class()
    except (ParameterException, StereoMocapError) as error:
        rclpy.logging.get_logger(name).fatal(f'invalid parameters: {error}')
        rclpy.try_shutdown()
        return 1
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
