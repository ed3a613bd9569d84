"""The node's parameters: each one's default, description, group and range, and their checks.

``config/planner.yaml`` repeats the defaults (a test keeps the two equal). The node declares
them with these descriptors (ranges, read-only outside the runtime group) and validates every
value, at start-up and on every change, with :func:`validate_parameter`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

from offroad_vla_planner import pixels
from offroad_vla_planner.poses import SPEED_HALF_WINDOW_S
from offroad_vla_planner.prompting import MODES

MAX_WAYPOINTS = 64


@dataclass(frozen=True)
class Spec:
    """One parameter: default, description, group, range.

    group: ``load`` (model settings, read when the model loads), ``wiring`` (topics and
    frames, read when the node is set up) or ``runtime`` (changeable while running). Plain
    mode makes load and wiring parameters ``read_only``; lifecycle mode lets them change while
    the node is unconfigured (the next ``configure`` reads them).
    """

    default: object
    description: str
    group: str
    low: Optional[float] = None
    high: Optional[float] = None
    constraints: str = ''


PARAMETERS: Dict[str, Spec] = {
    'model': Spec('Qwen/Qwen3-VL-2B-Instruct',
                  'base model: Hugging Face id or local folder', 'load'),
    'adapter': Spec('', 'LoRA adapter folder; empty = base model only', 'load'),
    'device': Spec('auto', 'torch device: auto, cpu, cuda, cuda:N or mps', 'load'),
    'dtype': Spec('auto', 'auto, float32, float16 or bfloat16', 'load'),
    'mode': Spec('', "reason (description, then trajectory) or trajectory_only; '' = as the "
                     'adapter was trained (its answer_format.json), else reason', 'load'),
    'num_waypoints': Spec(0, 'waypoints per trajectory; 0 = as the adapter was trained, else 8',
                          'load', 0, MAX_WAYPOINTS, '0 = from the adapter'),
    'decimals': Spec(-1, 'decimals of the trajectory text; -1 = as the adapter was trained, '
                         'else 2', 'load', -1, 6, '-1 = from the adapter'),
    'image_max_pixels': Spec(0, 'image budget in pixels; 0 = as the adapter was trained, else '
                                '65536', 'load', 0, pixels.MAX_IMAGE_PIXELS,
                             '0 = from the adapter, else >= 1024'),
    'max_new_tokens': Spec(0, 'generation budget; 0 = the planner picks one', 'load', 0, 16384),
    'image_topic': Spec('camera/image_raw', 'camera topic; with compressed:=true, '
                                            '<image_topic>/compressed is used', 'wiring'),
    'compressed': Spec(False, 'subscribe to sensor_msgs/CompressedImage (JPEG/PNG) instead of '
                              'Image', 'wiring'),
    'path_topic': Spec('planner/path', 'nav_msgs/Path output in output_frame (else frame_id); '
                                       'an empty Path means "no plan"', 'wiring'),
    'local_path_topic': Spec('planner/path_local', 'nav_msgs/Path in frame_id, published when '
                                                   'output_frame is set', 'wiring'),
    'reasoning_topic': Spec('planner/reasoning', 'std_msgs/String output: the description, or '
                                                 'why there is no path', 'wiring'),
    'marker_topic': Spec('planner/markers', 'visualization_msgs/MarkerArray: the path coloured '
                                            'by elevation and the description', 'wiring'),
    'diagnostics_topic': Spec('/diagnostics', 'diagnostic_msgs/DiagnosticArray output (absolute,'
                                              ' as the aggregator expects)', 'wiring'),
    'diagnostics_period_s': Spec(1.0, 'seconds between diagnostics reports', 'wiring',
                                 0.05, 60.0),
    'output_frame': Spec('', "fixed frame (e.g. odom) the Path is transformed into at the "
                             "image stamp; '' = publish in frame_id", 'wiring'),
    'odom_topic': Spec('odom', 'nav_msgs/Odometry of frame_id (in output_frame when set): '
                               'the vehicle pose that places the Path in output_frame and, for '
                               'a planner trained with the speed in its prompt (ego_speed), '
                               'the speed, from its positions (never its twist); subscribed '
                               'only for these', 'wiring'),
    'debug_image': Spec(False, 'publish the camera frame with the planned path drawn on it',
                        'wiring'),
    'debug_image_topic': Spec('planner/debug_image', 'sensor_msgs/Image output of the debug '
                                                     'view', 'wiring'),
    'camera_info_topic': Spec('camera/camera_info', 'sensor_msgs/CameraInfo with the '
                                                    'intrinsics for the debug view', 'wiring'),
    'frame_id': Spec('base_link', 'the vehicle frame the model plans in (REP-103)', 'runtime'),
    'min_period_s': Spec(0.0, 'least time between plan starts, seconds', 'runtime', 0.0, 3600.0),
    'max_plan_age_s': Spec(0.0, 'drop a plan whose image is older than this at publication '
                                '(node clock; use_sim_time for replayed bags); 0 = off',
                           'runtime', 0.0, 3600.0),
    'max_frame_age_s': Spec(1.0, 'diagnostics WARN when input images are older than this on '
                                 'arrival; 0 = off', 'runtime', 0.0, 3600.0),
    'no_plan_error_s': Spec(10.0, 'diagnostics ERROR when no valid plan was published for this '
                                  'long while images arrive; 0 = off', 'runtime', 0.0, 3600.0),
    'min_plan_rate_hz': Spec(0.0, 'diagnostics WARN when plans complete at a lower rate; '
                                  '0 = off', 'runtime', 0.0, 1000.0),
    'max_error_ratio': Spec(0.5, 'diagnostics WARN when more of the recent inputs failed '
                                 '(rejected, undecodable, planner error, invalid, no pose, '
                                 'no speed, too old)', 'runtime', 0.0, 1.0),
    'odom_timeout_s': Spec(0.2, 'how long to wait for odometry at or after the image stamp '
                                '(the pose for output_frame) and, for an ego_speed planner, '
                                f'{SPEED_HALF_WINDOW_S:g} s after it (the speed, before '
                                'planning; none in time: the frame is not planned)',
                           'runtime', 0.0, 10.0),
    'camera_xyz': Spec([0.0, 0.0, 1.5], 'camera position in frame_id, metres (debug view)',
                       'runtime'),
    'camera_rpy': Spec([0.0, 0.0, 0.0], 'camera roll, pitch, yaw in frame_id, radians (debug '
                                        'view)', 'runtime'),
}

# Defaults; config/planner.yaml repeats them (a test keeps the two equal).
PARAMETER_DEFAULTS: Dict[str, object] = {n: s.default for n, s in PARAMETERS.items()}
PARAMETER_DESCRIPTIONS: Dict[str, str] = {n: s.description for n, s in PARAMETERS.items()}
# Parameters the node applies while running; the others are read at start-up / configure.
RUNTIME_PARAMETERS = frozenset(n for n, s in PARAMETERS.items() if s.group == 'runtime')
TOPIC_PARAMETERS = ('image_topic', 'path_topic', 'local_path_topic', 'reasoning_topic',
                    'marker_topic', 'diagnostics_topic', 'odom_topic', 'debug_image_topic',
                    'camera_info_topic')
# Float parameters: integers given for them (-p min_period_s:=1, [0, 0, 2] in YAML) are taken.
FLOAT_PARAMETERS = frozenset(n for n, s in PARAMETERS.items()
                             if isinstance(s.default, float) or isinstance(s.default, list))

DEVICES = ('auto', 'cpu', 'cuda', 'mps')
DTYPES = ('auto', 'float32', 'float16', 'bfloat16')


def validate_parameter(name: str, value) -> Optional[str]:
    """Why ``value`` is not acceptable for parameter ``name``, or None when it is."""
    if name == 'mode' and value not in ('',) + MODES:
        return f"mode must be one of {MODES} or '' (from the adapter), got {value!r}"
    if name == 'device' and not (value in DEVICES or _is_cuda_index(value)):
        return f'device must be one of {DEVICES} or cuda:N, got {value!r}'
    if name == 'dtype' and value not in DTYPES:
        return f'dtype must be one of {DTYPES}, got {value!r}'
    if name == 'image_max_pixels' and value != 0 and value < 32 * 32:
        return f'image_max_pixels must be 0 (from the adapter) or >= 1024, got {value}'
    spec = PARAMETERS.get(name)
    if spec is not None and spec.low is not None and isinstance(value, (int, float)) \
            and not isinstance(value, bool):
        if not (math.isfinite(value) and spec.low <= value <= spec.high):
            extra = f' ({spec.constraints})' if spec.constraints else ''
            return f'{name} must be in {_num(spec.low)}..{_num(spec.high)}{extra}, got {value}'
    if name in ('model', 'frame_id') + TOPIC_PARAMETERS and not value:
        return f'{name} must not be empty'
    if name in ('camera_xyz', 'camera_rpy'):
        values = list(value)
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            return f'{name} must be 3 finite numbers, got {values}'
    return None


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f'{x:g}'


def _is_cuda_index(value: str) -> bool:
    return value.startswith('cuda:') and value[5:].isdigit()


def descriptor(name: str, spec: Spec, read_only: bool) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(description=spec.description, read_only=read_only,
                                     additional_constraints=spec.constraints)
    if spec.low is not None and isinstance(spec.default, bool) is False:
        if isinstance(spec.default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(spec.low),
                                                     to_value=int(spec.high), step=1)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    return descriptor


def as_float_parameter(param: Parameter) -> Parameter:
    """An INTEGER (array) parameter of a float (array) parameter, as DOUBLE (array)."""
    if param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def type_problem(name: str, param: Parameter) -> Optional[str]:
    expected = Parameter.Type.from_parameter_value(PARAMETERS[name].default)
    if param.type_ in (expected, Parameter.Type.NOT_SET):
        return None
    return (f'{name} must be of type {expected.name.lower()}, got {param.type_.name.lower()} '
            f'{param.value!r}')
