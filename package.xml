<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>offroad_vla_planner</name>
  <version>0.1.0</version>
  <description>
    Onboard off-road 3D trajectory planning with a LoRA-tuned vision-language model
    (Qwen3-VL): camera image in, terrain-aware description and nav_msgs/Path out; plus the
    offline tooling (ORAD-3D and rosbag2 conversion, language refinement, SFT, ORPO and
    terrain-aware evaluation) that produces the model.
  </description>
  <maintainer email="maintainers@offroad-vla-planner.invalid">offroad_vla_planner maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key below resolves with rosdep (test/test_packaging.py lists each with its
       source). The model stack (torch, transformers, peft, safetensors, accelerate, trl) and
       the bag tools (rosbags, mcap) have no usable rosdep key (torch none, the versions
       pinned), so they come from the package's pip extras: see README "Install". -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pil</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-flake8</test_depend>
  <test_depend>python3-psutil</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
