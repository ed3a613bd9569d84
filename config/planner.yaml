# Parameters of the onboard planner node (offroad_vla_planner/planner_node.py repeats these
# defaults; a test keeps them equal). Use with:
#   ros2 run offroad_vla_planner planner_node --ros-args --params-file config/planner.yaml
#   ros2 launch offroad_vla_planner planner.launch.py
# Only frame_id, min_period_s, camera_xyz and camera_rpy can change while the node runs; the
# others are read at start-up (changing them at run time is rejected: restart the node).
planner_node:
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
    num_waypoints: 0        # 0 = from the adapter (else 8, 0.5 s apart)
    decimals: -1            # -1 = from the adapter (else 2)
    image_max_pixels: 0     # 0 = from the adapter (else 65536)
    max_new_tokens: 0       # 0 = the planner's own budget for the mode and waypoint count
    image_topic: /camera/image_raw
    compressed: false       # true: sensor_msgs/CompressedImage on <image_topic>/compressed
    path_topic: /planner/path
    reasoning_topic: /planner/reasoning
    diagnostics_topic: /diagnostics
    frame_id: base_link     # REP-103 frame of the published Path
    min_period_s: 0.0       # least time between plan starts (0 = plan whenever idle)
    # Debug view (off by default): the camera frame with the planned path drawn, projected
    # with the intrinsics from camera_info_topic and the camera pose below (in frame_id).
    debug_image: false
    debug_image_topic: /planner/debug_image
    camera_info_topic: /camera/camera_info
    camera_xyz: [0.0, 0.0, 1.5]   # metres
    camera_rpy: [0.0, 0.0, 0.0]   # radians
