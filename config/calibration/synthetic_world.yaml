# The built-in synthetic scene's rig in its world (rig_pose_in_world(3.0, 1.1, 0.3)): the
# left camera 3 m in front of the person's start, 1.1 m above the floor, looking back along -x.
# The graph passes it to the triangulator for source:=synthetic (ros/graph.py stereo_graph).
/**/triangulator:
  ros__parameters:
    world_from_left_rotation: [0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0]
    world_from_left_translation: [3.0, -0.15, 1.1]
