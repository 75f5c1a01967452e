"""Conversions between ROS messages and the core's arrays (the only module that knows both)."""
