"""The human body: skeleton model and forward kinematics, rotations, BVH playback."""
