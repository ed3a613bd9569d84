# Parameters of the onboard planner node (offroad_vla_planner/planner_node.py repeats these
# defaults; a test keeps them equal). Use with:
#   ros2 run offroad_vla_planner planner_node --ros-args --params-file config/planner.yaml
#   ros2 launch offroad_vla_planner planner.launch.py namespace:=robot1
# The key /** applies to the node whatever its name and namespace; topics are relative, so
# under -r __ns:=/robot1 they become /robot1/camera/image_raw, /robot1/planner/path, ...
# (/diagnostics stays absolute, as the diagnostic aggregator expects).
# Model and wiring parameters are read at start-up (read_only; in lifecycle mode they can
# change while the node is unconfigured and are read at configure); the rest below
# frame_id change at run time (ros2 param set).
/**:
  ros__parameters:
    # Base model: Hugging Face id (needs the weights in the local cache: no downloads
    # onboard) or a local folder; the paper fine-tunes Qwen3-VL-2B-Instruct.
    model: Qwen/Qwen3-VL-2B-Instruct
    # LoRA adapter folder from offroad_vla_sft / offroad_vla_orpo; empty = base model only.
    adapter: ''
    device: auto            # auto | cpu | cuda | cuda:N | mps
    dtype: auto             # auto | float32 | float16 | bfloat16
    # The trajectory and image settings default to the adapter's train/serve contract
    # (answer_format.json beside it); a value set here that contradicts it is refused.
    mode: ''                # '' = from the adapter (else reason) | reason | trajectory_only
    num_waypoints: 0        # 0 = from the adapter (else 8, 0.5 s apart); 0..64
    decimals: -1            # -1 = from the adapter (else 2); -1..6
    image_max_pixels: 0     # 0 = from the adapter (else 65536); else >= 1024
    max_new_tokens: 0       # 0 = the planner's own budget for the mode and waypoint count
    image_topic: camera/image_raw
    compressed: false       # true: sensor_msgs/CompressedImage on <image_topic>/compressed
    path_topic: planner/path              # in output_frame if set, else frame_id
    local_path_topic: planner/path_local  # in frame_id, only with output_frame
    reasoning_topic: planner/reasoning
    marker_topic: planner/markers         # visualization_msgs/MarkerArray (RViz, Foxglove)
    diagnostics_topic: /diagnostics
    diagnostics_period_s: 1.0
    # Fixed frame the Path is transformed into at the image stamp (e.g. odom), from the
    # nav_msgs/Odometry on odom_topic (header.frame_id = output_frame, child = frame_id).
    output_frame: ''        # '' = publish in frame_id
    # Odometry is subscribed with output_frame set, and for an adapter trained with the
    # vehicle's speed in its prompt (ego_speed in its answer_format.json): the speed then comes
    # from these positions (never the twist), 0.1 s before and after the image stamp.
    odom_topic: odom
    # Debug view (off by default): the camera frame with the planned path drawn, projected
    # with the intrinsics from camera_info_topic and the camera pose below (in frame_id).
    debug_image: false
    debug_image_topic: planner/debug_image
    camera_info_topic: camera/camera_info
    # ---- changeable at run time
    frame_id: base_link     # REP-103 vehicle frame the model plans in
    min_period_s: 0.0       # least time between plan starts (0 = plan whenever idle)
    max_plan_age_s: 0.0     # drop plans older than this at publication (0 = off)
    max_frame_age_s: 1.0    # diagnostics WARN for input older than this (0 = off)
    no_plan_error_s: 10.0   # diagnostics ERROR without a valid plan this long (0 = off)
    min_plan_rate_hz: 0.0   # diagnostics WARN below this plan rate (0 = off)
    max_error_ratio: 0.5    # diagnostics WARN above this share of failed inputs
    odom_timeout_s: 0.2     # wait for odometry at/after the image stamp (+0.1 s: speed)
    camera_xyz: [0.0, 0.0, 1.5]   # metres
    camera_rpy: [0.0, 0.0, 0.0]   # radians
