"""The built-in synthetic stereo scene: procedural and BVH motions, renderer, ground truth."""
