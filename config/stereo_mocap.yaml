# Parameters of every stereo_mocap node, with their defaults (see each node's module docstring).
# Use: --ros-args --params-file config/stereo_mocap.yaml
# Each block matches its node in any namespace (the trackers run in /stereo/left, /stereo/right).
# Every parameter is read once at start-up (read-only afterwards); ranges are checked then.

/**/stereo_source:
  ros__parameters:
    source: synthetic            # synthetic (render the scene) | bag (replay bag_path) |
                                 # camera (two devices) | video (two files) | images (folders)
    loop: false                  # play the scene / bag / video / images again when it ends
    prerender: false             # synthetic: render every frame first, stamp pairs when published (real time)
    prerender_cache_dir: ''      # prerender: scene cache ('': ~/.cache/stereo_mocap/scenes; none: off)
    # -- synthetic
    motion: walk                 # arm_wave, squat_jump, turn, walk, walk_across
    bvh_path: ''                 # a BVH file to play instead of the motion ('' for none)
    duration_s: 10.0             # scene length, s
    fps: 30.0                    # frames per second (also source:=images: their frame rate)
    seed: 0
    noise_sigma: 0.0             # additive pixel noise, grey levels
    blur_sigma_px: 0.0           # defocus blur, pixels
    body_height_m: 1.75          # the synthetic person's height, m
    left_frame_id: left_camera_optical_frame     # frame_ids of the images and camera_info
    right_frame_id: right_camera_optical_frame   # (every source but bag)
    world_frame: world
    publish_ground_truth: true   # ground_truth/points and ground_truth/joint_states
    # -- compressed copies of the images (all but bag: a bag's images are replayed as they
    # are, raw on image_raw or compressed on image_raw/compressed, whichever the bag holds)
    publish_compressed: false    # also publish stereo/{left,right}/image_raw/compressed
                                 # (sensor_msgs/CompressedImage), e.g. to record them
    compressed_format: jpeg      # jpeg | png (lossless, about 4x the JPEG's size with noise)
    jpeg_quality: 90             # 1-100 (90: image_transport's default)
    # -- bag (stamps and frame_ids as recorded; /clock for use_sim_time:=true nodes)
    bag_path: ''                 # rosbag2 folder (MCAP or sqlite3), e.g. a recorder's output
    bag_left_image_topic: /stereo/left/image_raw     # topics in the bag (what the recorder
    bag_right_image_topic: /stereo/right/image_raw   # records from this node); Image or
                                 # CompressedImage (e.g. /stereo/left/image_raw/compressed)
    bag_left_info_topic: /stereo/left/camera_info
    bag_right_info_topic: /stereo/right/camera_info
    bag_rate: 1.0                # playback speed factor (2.0 = twice as fast)
    clock_hz: 100.0              # /clock messages a second between pairs (0: only at each pair)
    # -- camera, video, images: camera_info from the calibration YAMLs (make calibrate writes
    # them); required. file:///abs/path.yaml, package://<pkg>/<path> or a plain path. Their
    # image size must be the frames' size.
    left_camera_info_url: ''
    right_camera_info_url: ''
    side_by_side: false          # one input (the left_* one) holding left | right halves
    colour: false                # publish bgr8 instead of mono8
    # -- camera: each device read in its own thread, stamped at capture on the host clock,
    # paired by nearest stamp; frames unpaired or dropped are counted and logged
    camera_left_device: '0'      # an index ('0') or a path (/dev/video0)
    camera_right_device: '1'
    camera_width: 0              # px to ask for (0: the device default; side by side: whole)
    camera_height: 0
    camera_fps: 0.0              # frames per second to ask for (0: the device default)
    camera_exposure: -1.0        # manual exposure, the backend's units (V4L2: 100 us); < 0 auto
    camera_gain: -1.0            # the backend's units; < 0 untouched
    camera_fourcc: ''            # pixel format, e.g. MJPG ('' for the default)
    pair_tolerance_s: 0.0        # largest left-right stamp difference of a pair, s
                                 # (0: 0.45 of a frame period)
    # -- video: stamps are the start time + pair count / the file's fps
    video_left_path: ''
    video_right_path: ''
    video_right_offset_frames: 0 # right frame i + offset pairs with left frame i
    # -- video and images
    start_s: 0.0                 # first frame played, s into the left input
    end_s: 0.0                   # stop before the frame at this time, s (0: the end)
    rate: 1.0                    # playback speed factor (1 = real time at the fps)
    # -- images (frame rate: fps above)
    images_left: ''              # a folder or a glob pattern ('left/*.png'), sorted order
    images_right: ''
    # -- start barrier: start once these have matched (or after wait_for_subscribers_s)
    wait_for_subscribers_s: 30.0 # longest wait for the barrier, s (then start anyway, warning)
    min_image_subscribers: 1     # each image_raw topic: its tracker
    min_camera_info_subscribers: 2   # each camera_info topic: its tracker and the triangulator
    # The links further down the standard graph: "<topic> <min publishers> <min subscribers>"
    # (ros/graph.py GRAPH_LINKS; stereo_graph adds a recorder's subscriptions).
    wait_for_topics:
      - /stereo/left/joints_2d 1 1       # tracker -> triangulator
      - /stereo/right/joints_2d 1 1
      - /stereo/left/joints_2d_hint 1 1  # triangulator -> tracker
      - /stereo/right/joints_2d_hint 1 1
      - /skeleton/points 1 1             # triangulator -> solver
      - /skeleton/person 1 1             # triangulator -> solver (latched)
      - /skeleton/joint_states 1 0       # solver
    # Settle after the barrier, s: the other nodes matching each other (0.5 s measured enough
    # with the graph's Fast DDS profile, config/dds/fastdds_profiles.xml).
    start_delay_s: 0.5
    log_throttle_s: 2.0
    # Images each image writer keeps for a reader that has not acknowledged them yet (reliable,
    # keep last). The writer's memory grows to hold them the first time a reader lags and
    # stays at that mark: with both trackers stopped, measured +4.7 MB at 10 (+16.7 MB at 30;
    # benchmarks/results/soak.md). 10 lost no frame more than 30 did in make bench-graph at
    # 60 and 120 fps: a slow tracker's own reader queue (depth 10, below) takes them from the
    # writer.
    qos_overrides:
      /stereo/left/image_raw:
        publisher:
          depth: 10
      /stereo/right/image_raw:
        publisher:
          depth: 10
      /stereo/left/image_raw/compressed:
        publisher:
          depth: 10
      /stereo/right/image_raw/compressed:
        publisher:
          depth: 10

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
    # Marker blob detection (core/tracking/detection.py DetectorConfig): white markers on a
    # darker scene. Real cameras: lower threshold for dim markers, threshold_mode: local for
    # uneven light, the areas for the markers' size in pixels at the working distance.
    detector:
      threshold_mode: fixed      # fixed: brighter than threshold | local: than the local mean
      threshold: 150.0           # grey level a marker pixel exceeds (fixed)
      local_contrast: 60.0       # grey levels above the local mean (local)
      local_window_px: 31        # local-mean box side, px, odd (local)
      min_area_px: 6.0           # fewest pixels of a marker (rejects noise)
      max_area_px: 600.0         # most pixels of a marker (rejects lamps, reflections)
      min_roundness: 0.86        # minor/major axis ratio, 0-1 (refuses half-hidden markers)
      small_area_px: 30.0        # blobs smaller than this ...
      min_roundness_small: 0.75  # ... need only this roundness (the pixel grid elongates them)
      pre_blur_sigma_px: 0.0     # blur before thresholding, px (0: none; high noise)
      centroid_margin_px: 2.5    # centroid window beyond the blob, px
    hint_max_age_s: 0.1          # use hints up to this much older than the image, s
    hint_wait_s: 0.05            # longest wait of an image for the previous image's hint, s
    hint_wait_give_up: 3         # waits in a row without any hint before images stop waiting
    reset_jump_s: 1.0            # this far back (s): new sequence; less far, or equal: dropped
    log_throttle_s: 2.0
    image_transport: raw         # raw: image_raw (sensor_msgs/Image) | compressed:
                                 # image_raw/compressed (sensor_msgs/CompressedImage, JPEG/PNG)
    # REP 2003 makes the image subscription sensor-data QoS (best effort, depth 5) by default.
    # On one host, best effort loses about 10 % of the 300 KB frames between processes, so the
    # graph subscribes reliably; the source publishes reliably (the default profile) either
    # way. Depth 10, as the source's writers: each queued image is a 300 KB buffer that the
    # process keeps once a stall has filled the queue (a 1 s stall at 60 fps: +7.4 MB RSS for
    # good at depth 30, +0.6 MB at 10), and the first frames (labelling) lose none at 10.
    qos_overrides:
      /stereo/left/image_raw:
        subscription:
          reliability: reliable
          depth: 10
      /stereo/right/image_raw:
        subscription:
          reliability: reliable
          depth: 10
      /stereo/left/image_raw/compressed:     # the same with image_transport: compressed
        subscription:
          reliability: reliable
          depth: 10
      /stereo/right/image_raw/compressed:
        subscription:
          reliability: reliable
          depth: 10

/**/triangulator:
  ros__parameters:
    sync_tolerance_s: 0.001      # largest left/right stamp difference of a pair, s
    sync_buffer_size: 60         # unpaired frames kept per camera (0.5 s at 120 fps)
    camera_timeout_s: 0.5        # one camera silent this long: go on with the other view alone
    reset_jump_s: 1.0            # this far back (s): new sequence; less far, or equal: dropped
    world_frame: world
    # Pose of the left optical frame in the world (z up), world_from_left_rotation (9,
    # row-major) and world_from_left_translation (3, m): not set here. Give a rig's with the
    # params file `make calibrate ARGS="--world ..."` writes (--params-file world.yaml); the
    # synthetic scene's graph passes config/calibration/synthetic_world.yaml. Unset, the
    # tracker derives the world from the person's start pose (logged).
    # The skeleton tracker: every SkeletonTrackerConfig field is a parameter skeleton.<field>,
    # and every field of its parts skeleton.<part>.<field> (meanings: core/skeleton/*.py
    # docstrings, or the node's parameter descriptions). None is set here, so the graph runs
    # the code's defaults, as StereoPipeline does; they are listed below for reference (as
    # of this file's last edit). Uncomment a line (with its parents) to override one.
    # skeleton:
    #   fit:                      # the robust image-space fit
    #     pixel_sigma_px: 1.0
    #     robust_scale_px: 4.0
    #     iterations: 10
    #     tolerance: 0.001
    #     damping: 0.001
    #     min_depth_m: 0.2
    #   motion:                   # constant-velocity prediction and the pose prior
    #     velocity_smoothing: 0.7
    #     hidden_velocity_decay: 0.6
    #     position_sigma_m: 0.15
    #     rotation_sigma_rad: 0.5
    #     angle_sigma_rad: 1.0
    #     nominal_dt_s: 0.03333333333333333
    #     max_speed: [6.0, 25.0]
    #   assignment:               # gating and assignment with an "occluded" option, pixels
    #     min_gate_px: 10.0
    #     max_gate_px: 60.0
    #     speed_gate_factor: 0.5
    #     unseen_gate_px_per_s: 60.0
    #     lk_cost_factor: 0.2
    #     lk_gate_px: 80.0
    #     null_cost: 1.0
    #     occluded_null_cost: 0.05
    #     epipolar_tolerance_px: 3.0
    #   initialise:               # labelling of the start pose
    #     epipolar_tolerance_px: 2.0
    #     max_reprojection_px: 2.0
    #     body_depth_m: 0.8
    #     min_depth_m: 0.5
    #     max_depth_m: 15.0
    #     min_pairs: 10
    #   person:                   # the person model's start-pose calibration
    #     frames: 20
    #     trim: 0.2
    #     max_relative_change: 0.4
    #     max_torso_change_m: 0.2
    #     max_frames: 90
    #   reacquire:                # re-acquisition of limbs from free blobs
    #     bone_tolerance: 0.1
    #     max_root_distance_m: 1.2
    #     prediction_scale_m: 0.3
    #   hypotheses:               # left/right swap and folded-limb evidence
    #     sigma_m: 0.02
    #     decay: 0.8
    #     threshold: 8.0
    #     fold_sigma_m: 0.012
    #     fold_gate_m: 0.02
    #     fold_threshold: 2.5
    #   offsets:                  # markers' offsets from the model, for unmeasured joints
    #     smoothing: 0.3
    #   search:                   # the pose searched afresh (after a gap, or when markers
    #                             # stay unexplained), rivals followed
    #     yaw_steps: 8
    #     rounds: 3
    #     gate_px: 40.0
    #     inlier_px: 3.0
    #     position_sigma_m: 0.5
    #     rotation_sigma_rad: 1.0
    #     angle_sigma_rad: 1.5
    #     min_markers: 10
    #     rivals: 2
    #     rival_frames: 10
    #     heading_cost: 1.0
    #     min_gain: 1.0
    #     free_blobs: 2
    #     free_frames: 5
    #     cooldown_s: 1.0
    #     tracked_turn_deg: 45.0
    #   body_height_m: 1.75
    #   max_residual_px: 8.0
    #   seed_below_px: 1.0
    #   predicted_timeout_s: 1.0
    #   unexplained_timeout_s: 0.0
    #   max_predicted_sigma_m: 0.03
    #   lost_min_joints: 5
    #   lost_after_frames: 8
    #   restart_gap_s: 0.3
    #   start_prior_factor: 4.0
    log_throttle_s: 2.0

/**/skeleton_solver:
  ros__parameters:
    body_height_m: 1.75          # skeleton used until the person (/skeleton/person) arrives, m
    twist_min_bend_deg: 10.0
    robot_name: human
    publish_markers: true
    markers_rate_hz: 30.0        # skeleton/markers at most this often (0: every frame), Hz
    reset_jump_s: 1.0            # this far back (s): solver reset; less far, or equal: dropped
    log_throttle_s: 2.0
