"""Launch the planner node with config/planner.yaml (needs ROS 2 launch + launch_ros).

    ros2 launch offroad_vla_planner planner.launch.py adapter:=/path/to/adapter
    ros2 launch offroad_vla_planner planner.launch.py namespace:=robot1 \
        remappings:='camera/image_raw:=/front/image_raw;odom:=/robot1/odometry' \
        compressed:=true output_frame:=odom
    ros2 launch offroad_vla_planner planner.launch.py use_sim_time:=true lifecycle:=true

The parameters file's key is ``/**``, so it applies under any namespace; topics are relative
and follow ``namespace`` (``/diagnostics`` stays absolute). ``remappings``: ``from:=to`` pairs
separated by ``;``. ``lifecycle:=true`` starts the managed node (``planner_lifecycle_node``):
configure and activate it with ``ros2 lifecycle set``. Other arguments given here override the
parameters file; left empty they keep the file's value.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node

PACKAGE = 'offroad_vla_planner'

# Launch arguments that override the same-named parameter of the file when not empty.
OVERRIDABLE = ('model', 'adapter', 'device', 'dtype', 'mode', 'image_topic', 'compressed',
               'frame_id', 'output_frame', 'odom_topic')
BOOLEANS = ('compressed',)


def parse_remappings(text):
    """``'a:=b;c:=d'`` -> ``[('a', 'b'), ('c', 'd')]`` (empty text: none)."""
    pairs = []
    for item in text.replace('\n', ';').split(';'):
        item = item.strip()
        if not item:
            continue
        source, sep, target = item.partition(':=')
        if not sep or not source.strip() or not target.strip():
            raise ValueError(f'remappings: expected from:=to pairs separated by ";", got '
                             f'{item!r}')
        pairs.append((source.strip(), target.strip()))
    return pairs


def _flag(context, name):
    value = LaunchConfiguration(name).perform(context).strip().lower()
    if value not in ('true', 'false'):
        raise ValueError(f'{name} must be true or false, got {value!r}')
    return value == 'true'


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
    parameters = [params_file, {'use_sim_time': _flag(context, 'use_sim_time')}, overrides]
    namespace = LaunchConfiguration('namespace').perform(context)
    name = LaunchConfiguration('node_name').perform(context)
    remappings = parse_remappings(LaunchConfiguration('remappings').perform(context))
    if _flag(context, 'lifecycle'):
        return [LifecycleNode(package=PACKAGE, executable='planner_lifecycle_node', name=name,
                              namespace=namespace, output='screen', emulate_tty=True,
                              parameters=parameters, remappings=remappings)]
    return [Node(package=PACKAGE, executable='planner_node', name=name, namespace=namespace,
                 output='screen', emulate_tty=True, parameters=parameters,
                 remappings=remappings)]


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config',
                                  'planner.yaml')
    arguments = [
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='planner parameters (YAML, key /**)'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the node and its relative topics'),
        DeclareLaunchArgument('node_name', default_value='planner_node',
                              description='node name'),
        DeclareLaunchArgument('remappings', default_value='',
                              description='topic remappings, from:=to pairs separated by ;'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='use /clock (replayed bags: offroad_vla_replay '
                                          '--clock)'),
        DeclareLaunchArgument('lifecycle', default_value='false',
                              description='start the managed (lifecycle) node'),
    ]
    for name in OVERRIDABLE:
        arguments.append(DeclareLaunchArgument(
            name, default_value='', description=f'override {name} (empty: keep the file)'))
    return LaunchDescription(arguments + [OpaqueFunction(function=_planner_node)])
