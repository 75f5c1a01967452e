"""stereo_mocap: two calibrated cameras in, a live 3D human skeleton out.

Layers (arrows run one way): ``cli`` -> ``nodes`` -> ``ros`` -> ``core``. The core imports no
rclpy and no message types; see ``docs/architecture.md``.
"""
