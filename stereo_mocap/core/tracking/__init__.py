"""Per-camera marker tracking: blob detection, pyramidal LK tracking, occlusion prediction."""
