"""The ROS-free core: all math and state (no rclpy, no message types)."""
