"""The ROS 2 nodes: thin adapters that declare parameters, subscribe, call core, publish."""
