# Parameters of the tracker node (hero_slam_ros.tracker), with their defaults:
#   ros2 run hero_slam_ros tracker --ros-args --params-file config/tracker.yaml
#   python -m hero_slam_ros.tracker --ros-args --params-file config/tracker.yaml -p device:=cpu
# Types are fixed by the defaults: write doubles with a decimal point (slop: 1.0, not 1).
# "read-only" parameters are set at startup only; the others can be changed with ros2 param set.
tracker:
  ros__parameters:
    # --- core configuration (the same stack as the hero-slam command line) --------------------
    # Tracking profile (config/profiles/): feature_metric = warping losses only, no field (live
    # CPU tracking); hybrid = rendering + warping losses (needs the field: the slam node);
    # rendering = Co-SLAM's rendering losses only. Read-only.
    profile: feature_metric
    # Base core configuration: a shipped name (tum, replica, scannet, synthetic) or the path of a
    # YAML file used in its place. Read-only.
    dataset_config: tum
    # Extra core YAML files merged on top, in order (as hero-slam --config). Read-only.
    config_files: []
    # Torch device: auto (CUDA when present), cpu, cuda or cuda:N. Read-only.
    device: auto
    # On a CPU, keep the configuration's full ray/iteration budget instead of config/cpu.yaml.
    # Read-only.
    full_budget: false
    # Warping losses switched on (any of rgb, depth, kp, feat); [] = the configuration's;
    # [none] = none. Read-only.
    losses: []

    # --- inputs: color/image, depth/image, color/camera_info (relative names, remap with -r) ---
    # Input QoS: sensor_data (best effort: matches every camera driver), reliable (only matches
    # reliable publishers), system_default. Read-only.
    qos: sensor_data
    # raw: sensor_msgs/Image on color/image and depth/image; compressed: image_transport's
    # compressed colour (JPEG or PNG) on color/image/compressed and compressedDepth (PNG or RVL) on
    # depth/image/compressedDepth, as recorded bags often carry them. Read-only.
    image_transport: raw
    # Per-topic synchroniser queue and input history depth, in messages (1-1000). Read-only.
    queue_size: 10
    # Largest stamp difference (s) between the colour and depth images of one frame (0-1).
    # Read-only.
    slop: 0.02
    # Frames are binned (each f x f block of pixels averaged; depth only where one surface, else
    # the block's centre pixel) by the whole factor f that brings their width nearest this, the
    # intrinsics with them, before tracking; keyframes go to the mapper binned. 1280x720 -> 640x360,
    # 848x480 stays; 0 = as received. The profiles are tuned at 640x480. Read-only.
    target_width: 640
    # Metres per depth unit; 0.0 = by encoding (16UC1: 0.001, 32FC1: 1). Read-only.
    depth_scale: 0.0

    # --- outputs (stamped with the colour image's stamp) ---------------------------------------
    # Frame of the published poses (header.frame_id of odometry, pose, transform, path). Read-only.
    odom_frame: odom
    # Child frame of odometry and transform; "" = the colour image's frame_id. Read-only.
    camera_frame: ""
    # nav_msgs/Odometry on 'odometry' for every frame; covariance by tracking state (lost: 1e6).
    # Read-only.
    publish_odometry: true
    # geometry_msgs/PoseStamped on 'pose' for tracked (init/ok/weak) frames. Read-only.
    publish_pose: true
    # geometry_msgs/TransformStamped on 'transform' (the TF-like message) for tracked frames.
    # Read-only.
    publish_transform: true
    # nav_msgs/Path on 'path' of the tracked frames. Read-only.
    publish_path: true
    # Poses kept in the published path (1-100000). Publishing it costs about 8 us per pose in
    # the tracking thread, only while someone subscribes (RViz).
    path_length: 500

    # --- live behaviour ------------------------------------------------------------------------
    # true: track only the newest frame while busy, dropping the backlog (live cameras); false:
    # every frame in order through a queue of max_backlog frames (bag replay). Read-only.
    drop_backlog: true
    # Frames waiting for the tracker when drop_backlog is false; beyond it the oldest is dropped
    # with a warning (1-10000). Read-only.
    max_backlog: 30
    # Warn, naming the silent topics, when no synchronised frame arrived for this long (s).
    sync_warning_s: 5.0
    # Log the tracked rate, dropped frames and latency this often (s); 0.0 = never. Read-only.
    stats_period_s: 5.0
    # Publish the node's health (diagnostic_msgs/DiagnosticArray: OK / WARN / ERROR, the reason,
    # rates and latency) on /diagnostics this often (s); 0.0 = never. Read-only.
    diagnostics_period_s: 1.0
    # Colour stamps going backwards (a restarted bag): reset = start a new trajectory, skip =
    # ignore frames until the stamps pass the last one.
    on_time_jump: reset
    # A colour stamp this much (s) after the previous one starts a new trajectory.
    max_forward_jump_s: 10.0
    # Write the trajectory (TUM format, atomically) here on shutdown; "" = do not. A reset or a
    # new camera ends a trajectory: it is kept as <name>.segment1.txt, .segment2.txt, ...
    trajectory_path: ""
    # While tracking, append the poses tracked since the last time to trajectory_path this often
    # (s): a node that is killed (no shutdown) keeps all but its last seconds; 0 = only at shutdown.
    trajectory_save_period_s: 10.0
