"""Camera and stereo geometry: pinhole + plumb_bob model, stereo rig, camera_info YAML."""
