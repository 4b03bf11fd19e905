# scafusion_node parameters for the lunar rover rig (one camera; matches `scafusion sim`).
# Load with: scafusion node --ros-args --params-file scafusion_ros/config/scafusion_node.yaml
# Every key is documented in scafusion_ros/params.py (PARAMS); nested keys become dotted names.
scafusion_node:
  ros__parameters:
    use_sim_time: false             # true when a bag is played with /clock (scafusion play)
    input:
      pointcloud: /pc_scan          # sensor_msgs/PointCloud2 (x, y, z, intensity), frame lidar
      odometry: /odom               # nav_msgs/Odometry odom <- base_link, >= 20 Hz
    cameras:
      names: [front]                # model camera order
      front:
        image_topic: /rgb_data
        camera_info_topic: /rgb_data/camera_info
        # base_link <- camera optical frame (z forward, x right, y down), row-major 4x4
        T_base_camera: [0.0, -0.13917310096006544, 0.9902680687415704, 0.45,
                        -1.0, 0.0, 0.0, 0.0,
                        0.0, -0.9902680687415704, -0.13917310096006544, 1.35,
                        0.0, 0.0, 0.0, 1.0]
    use_compressed_images: false    # true: subscribe <image_topic>/compressed instead
    image_resize: model             # model (the model file's input spec) | fit | preset | a number
    intensity_field: intensity      # PointCloud2 field read as intensity (kitti2bag: i)
    intensity_scale: 1.0            # the model expects 0-255 (255 for a 0-1 reflectance)
    checkpoint: ''                  # '' = shipped scafusion_core/weights/lunar_lite.safetensors
    preset: ''                      # '' = the checkpoint's preset (lunar-lite)
    device: cpu                     # cpu | cuda
    score_threshold:                # chosen on the validation scenes (seeds 5001-5004 and
      default: 0.3                  # 5101-5106, tools/hazard_thresholds.py): the highest
      meteor: 0.15                  # hazard recall at >= 90 % precision on both sets
      platform: 0.1                 # (docs/detection_quality.md)
    max_camera_lidar_delay: 0.12    # s; older camera frames are masked (output degraded)
    sweeps: -1                      # past sweeps merged; -1 = the model file's (lunar-lite: 3)
    max_sweep_age: -1.0             # s; -1 = the model file's input spec (1.0)
    remove_close: -1.0              # m; -1 = the model file's input spec (1.0)
    T_base_lidar: [1.0, 0.0, 0.0, 0.0,
                   0.0, 1.0, 0.0, 0.0,
                   0.0, 0.0, 1.0, 1.6,
                   0.0, 0.0, 0.0, 1.0]
    base_frame: base_link
    tf:
      enabled: true                 # extrinsics from /tf_static + /tf when present (the
                                    # matrices above are the fallback); missing -> diagnostics
      odom_frame: odom              # odometry_source tf: odom_frame -> base_frame on /tf
      cache_time: 10.0              # s of /tf history
    odometry_source: odom           # odom (input.odometry topic) | tf
    output_frame: ''                # '' = the cloud frame (lidar); or base_link
    marker:
      lifetime: 0.3                 # s, 3 LiDAR periods
      mode: replace                 # replace | deleteall
    hazard:
      resolution: 0.2               # m/cell
      size: 64.0                    # m, square map centred on the output frame
      inflation_radius: 0.5         # m
      sensor_range: 32.0            # m; farther cells are unknown (-1)
      min_score: 0.0
      classes: ['']                 # [''] = every class is a hazard
    sync:
      mode: lidar_triggered         # lidar_triggered | approximate
      slop: 0.06                    # s (approximate mode)
      queue_size: 5                 # (approximate mode)
      safe: true                    # approximate mode: safe or bug-compatible replica
    evaluation_mode: false          # true: infer even when nobody subscribes
    lidar_timeout: 0.5              # s (wall) without a usable cloud -> outputs cleared
    time_jump_tolerance: 0.5        # s backwards on one input -> that input resets (bag loop)
    odom_buffer_size: 400
    odom_qos_depth: 50
    diagnostics:
      period: 1.0
      max_processing_time_ms: 5000.0
    # robustness (issue 12; see scafusion_ros/params.py)
    camera_wait: 0.05               # s (wall); LiDAR-triggered frames wait this long for a camera
    lidar_min_points: 1             # fewer valid points in range: LiDAR blind (ERROR, unknown map)
    max_future_stamp: 5.0           # s ahead of the node clock: outlier stamp (malformed)
    max_image_pixels: 16777216      # compressed images claiming more are never decoded
    camera_timeout: 1.0             # s (wall) without an image: camera silent (WARN)
    transport:
      profile: ''                   # '' middleware defaults | shm (big clouds) | a Fast DDS XML
