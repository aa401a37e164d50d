# Parameters of the slam executable (hero_slam_ros.slam): the tracker and the mapper in one
# process, sharing one map (the paper's full method), with their defaults:
#   ros2 run hero_slam_ros slam --ros-args --params-file config/slam.yaml
#   hero-slam-slam --ros-args --params-file config/slam.yaml -p save_dir:=/tmp/map
# The tracker section is config/tracker.yaml with profile hybrid; its core configuration also
# builds the map (bundle adjustment in a background thread). The mapper section has only the
# publishing and saving parameters of config/mapper.yaml: keyframes stay in the process.
# A -p name:=value reaches both nodes (odom_frame, for one, should agree); use this file to set
# one node's parameter only.
# Types are fixed by the defaults: write doubles with a decimal point (slop: 1.0, not 1).
# "read-only" parameters are set at startup only; the others can be changed with ros2 param set.
tracker:
  ros__parameters:
    # --- core configuration (the same stack as the hero-slam command line) --------------------
    # Tracking profile (config/profiles/): feature_metric = warping losses only, no field (live
    # CPU tracking); hybrid = rendering + warping losses (needs the field: the slam node);
    # rendering = Co-SLAM's rendering losses only. Read-only.
    profile: hybrid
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
mapper:
  ros__parameters:
    # --- outputs -------------------------------------------------------------------------------
    # Marching-cubes voxel of the published and saved mesh (m); 0.0 = the configuration's
    # output.mesh_voxel.
    voxel: 0.0
    # Publish the mesh at most this often (s), only while subscribed and when the map changed;
    # 0.0 = never (marching cubes runs in the publishing thread, beside mapping: it costs CPU).
    mesh_period_s: 5.0
    # Publish the cloud at most this often (s), only while subscribed and when the map changed;
    # 0.0 = never.
    cloud_period_s: 2.0
    # Frame of the mesh, the cloud and map_to_odom's parent (header.frame_id). Read-only.
    map_frame: map
    # The tracker's frame (its odom_frame): map_to_odom's child_frame_id. Read-only.
    odom_frame: odom
    # Folder for ~/save_mesh (mesh.ply), ~/save_cloud (cloud.ply) and, on shutdown, mesh.ply and
    # keyframe_trajectory.txt (TUM); a map that a reset or a new camera ends is kept as
    # mesh.segment1.ply and keyframe_trajectory.segment1.txt (then .segment2, ...); "" = no saving.
    save_dir: ""
    # While the map changes, also write mesh.ply and keyframe_trajectory.txt into save_dir this
    # often (s), atomically: a mapper that is killed (no shutdown) keeps its map up to then;
    # 0.0 = only on shutdown.
    save_period_s: 60.0
    # Publish the node's health (diagnostic_msgs/DiagnosticArray: OK / WARN / ERROR, the reason,
    # the map's size, what was published) on /diagnostics this often (s); 0.0 = never. Read-only.
    diagnostics_period_s: 1.0
