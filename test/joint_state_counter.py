"""Counts the joint states of /skeleton/joint_states in a process of its own.

For a test whose graph runs where the test process cannot listen (a network namespace of its
own, see ``two_hosts.py``): started there, it prints ``publishers: N`` whenever the number of
publishers it has matched changes (checked every 0.1 s) and ``joint states: N`` on every
message (flushed), so the test can wait for both in its output. Reliable, keep last 300, as
the parity test's in-process watcher; the environment gives the domain and DDS settings.
SIGINT ends it with status 0.

    python test/joint_state_counter.py
"""

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState


def main() -> int:
    rclpy.init()
    node = rclpy.create_node('joint_state_counter')
    count = 0

    def on_joint_states(_msg: JointState) -> None:
        nonlocal count
        count += 1
        print(f'joint states: {count}', flush=True)

    subscription = node.create_subscription(JointState, '/skeleton/joint_states',
                                            on_joint_states, QoSProfile(depth=300))
    publishers = 0

    def check_publishers() -> None:
        nonlocal publishers
        if subscription.get_publisher_count() != publishers:
            publishers = subscription.get_publisher_count()
            print(f'publishers: {publishers}', flush=True)

    node.create_timer(0.1, check_publishers)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
