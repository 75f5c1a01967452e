# Parameters of every stereo_mocap node, with their defaults (see each node's module docstring).
# Use: --ros-args --params-file config/stereo_mocap.yaml
# Each block matches its node in any namespace (the trackers run in /stereo/left, /stereo/right).
# Every parameter is read once at start-up (read-only afterwards); ranges are checked then.

/**/stereo_source:
  ros__parameters:
    source: synthetic            # synthetic | bag (bag is not implemented yet)
    motion: walk                 # arm_wave, squat_jump, turn, walk, walk_across
    bvh_path: ''                 # a BVH file to play instead of the motion ('' for none)
    duration_s: 10.0             # scene length, s
    fps: 30.0                    # frames per second
    seed: 0
    noise_sigma: 0.0             # additive pixel noise, grey levels
    blur_sigma_px: 0.0           # defocus blur, pixels
    body_height_m: 1.75          # the synthetic person's height, m
    loop: false                  # play the scene again when it ends (stamps keep growing)
    left_frame_id: left_camera_optical_frame
    right_frame_id: right_camera_optical_frame
    world_frame: world
    wait_for_subscribers_s: 30.0 # longest wait for image and camera_info subscribers, s
    min_image_subscribers: 1     # each image_raw topic: its tracker
    min_camera_info_subscribers: 2   # each camera_info topic: its tracker and the triangulator
    start_delay_s: 0.5           # pause after they match, for discovery to settle, s
    publish_ground_truth: true   # ground_truth/points and ground_truth/joint_states
    log_throttle_s: 2.0
    # Keep as many images for a slow subscriber as it keeps (see lk_tracker below).
    qos_overrides:
      /stereo/left/image_raw:
        publisher:
          depth: 30
      /stereo/right/image_raw:
        publisher:
          depth: 30

/**/lk_tracker:
  ros__parameters:
    window_px: 15                # LK window, pixels, odd
    pyramid_levels: 4
    fb_max_error_px: 1.0
    snap_radius_px: 3.0
    search_radius_px: 12.0
    predicted_timeout_frames: 15
    lk_floor: 100.0
    predict_motion: true
    lk_max_iterations: 30
    lk_epsilon_px: 0.01
    log_throttle_s: 2.0
    # REP 2003 makes the image subscription sensor-data QoS (best effort, depth 5) by default.
    # On one host, best effort loses about 10 % of the 300 KB frames between processes, so the
    # graph subscribes reliably; the source publishes reliably (the default profile) either
    # way. Depth 30 (1 s at 30 fps) absorbs the slow first frames (labelling) without loss.
    qos_overrides:
      /stereo/left/image_raw:
        subscription:
          reliability: reliable
          depth: 30
      /stereo/right/image_raw:
        subscription:
          reliability: reliable
          depth: 30

/**/triangulator:
  ros__parameters:
    sync_tolerance_s: 0.001      # largest left/right stamp difference of a pair, s
    sync_buffer_size: 10         # unpaired frames kept per camera
    world_frame: world
    # Pose of the left optical frame in the world (z up): the synthetic rig,
    # rig_pose_in_world(3.0, 1.1, 0.3). Rotation row-major; translation in metres.
    world_from_left_rotation: [0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0]
    world_from_left_translation: [3.0, -0.15, 1.1]
    epipolar_tolerance_px: 2.0
    max_reprojection_px: 2.0
    bone_tolerance: 0.08
    torso_bone_tolerance: 0.2
    max_jump_m: 0.3
    reacquire_radius_m: 0.3
    predictor: kalman            # kalman | weighted | none
    max_extrapolation_s: 0.05
    predicted_timeout_s: 1.0
    stale_after_s: 0.3
    search_radius_px: 20.0
    body_depth_m: 0.6
    min_depth_m: 0.5
    max_depth_m: 15.0
    reinitialise_below: 6
    reinitialise_after_frames: 5
    bone_length_frames: 30
    body_height_m: 1.75
    calibration_warning_factor: 4.0
    log_throttle_s: 2.0

/**/skeleton_solver:
  ros__parameters:
    body_height_m: 1.75          # skeleton used until the bone lengths are measured, m
    bone_length_frames: 30
    twist_min_bend_deg: 10.0
    robot_name: human
    publish_markers: true
    log_throttle_s: 2.0
