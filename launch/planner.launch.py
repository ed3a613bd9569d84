"""Launch the planner node with config/planner.yaml (needs ROS 2 launch + launch_ros).

    ros2 launch offroad_vla_planner planner.launch.py adapter:=/path/to/adapter
    ros2 launch offroad_vla_planner planner.launch.py params_file:=/my/planner.yaml \
        image_topic:=/front/image_raw compressed:=true

Arguments given here override the parameters file; left empty they keep the file's value.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'offroad_vla_planner'

# Launch arguments that override the same-named parameter of the file when not empty.
OVERRIDABLE = ('model', 'adapter', 'device', 'dtype', 'mode', 'image_topic', 'compressed',
               'frame_id')
BOOLEANS = ('compressed',)


def _planner_node(context):
    overrides = {}
    for name in OVERRIDABLE:
        value = LaunchConfiguration(name).perform(context)
        if value == '':
            continue
        if name in BOOLEANS:
            if value.lower() not in ('true', 'false'):
                raise ValueError(f'{name} must be true or false, got {value!r}')
            overrides[name] = value.lower() == 'true'
        else:
            overrides[name] = value
    params_file = LaunchConfiguration('params_file').perform(context)
    return [Node(package=PACKAGE, executable='planner_node', name='planner_node',
                 output='screen', emulate_tty=True, parameters=[params_file, overrides])]


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config',
                                  'planner.yaml')
    arguments = [DeclareLaunchArgument('params_file', default_value=default_params,
                                       description='planner parameters (YAML)')]
    for name in OVERRIDABLE:
        arguments.append(DeclareLaunchArgument(
            name, default_value='', description=f'override {name} (empty: keep the file)'))
    return LaunchDescription(arguments + [OpaqueFunction(function=_planner_node)])
