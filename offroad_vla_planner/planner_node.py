"""The onboard rclpy node: camera image in, 3D ``nav_msgs/Path`` and reasoning text out.

Run it as ``ros2 run offroad_vla_planner planner_node --ros-args -p model:=... -p adapter:=...``
(parameters: ``config/planner.yaml``). The node takes its planner as a constructor argument, so
tests and benchmarks run it with a test double; only when none is given does it load the VLM
(``offroad_vla_planner.policy.VlaPlanner``, imported lazily so a double needs no torch).

Scheduling (freshest frame): the camera callback converts and validates each message and keeps
only the newest frame in a one-slot buffer; one worker thread plans whenever it is idle, always
on the newest frame. Nothing queues up whatever the camera rate; frames replaced before the
worker took them, and frames that never reached the callback (gaps in the publisher's sequence
numbers: the depth-1 reader history was overwritten or the transport lost them), are counted as
dropped. A bad message or a planner failure is logged
(throttled), counted and skipped; an invalid trajectory is never published as a Path.
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import NameValidationException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header, String

from offroad_vla_planner import messages
from offroad_vla_planner.plan import Plan, Planner
from offroad_vla_planner.prompting import MODES
from offroad_vla_planner.trajectory import DEFAULT_NUM_WAYPOINTS, model_to_ros

NODE_NAME = 'planner_node'

# Defaults; config/planner.yaml repeats them (a test keeps the two equal).
PARAMETER_DEFAULTS: Dict[str, object] = {
    'model': 'Qwen/Qwen3-VL-2B-Instruct',
    'adapter': '',
    'device': 'auto',
    'dtype': 'auto',
    'mode': '',
    'num_waypoints': 0,
    'decimals': -1,
    'image_max_pixels': 0,
    'max_new_tokens': 0,
    'image_topic': '/camera/image_raw',
    'compressed': False,
    'path_topic': '/planner/path',
    'reasoning_topic': '/planner/reasoning',
    'diagnostics_topic': '/diagnostics',
    'frame_id': 'base_link',
    'min_period_s': 0.0,
    'debug_image': False,
    'debug_image_topic': '/planner/debug_image',
    'camera_info_topic': '/camera/camera_info',
    'camera_xyz': [0.0, 0.0, 1.5],
    'camera_rpy': [0.0, 0.0, 0.0],
}

PARAMETER_DESCRIPTIONS = {
    'model': 'base model: Hugging Face id or local folder (read at start-up)',
    'adapter': 'LoRA adapter folder; empty = base model only (read at start-up)',
    'device': "torch device: auto, cpu, cuda, cuda:N or mps (read at start-up)",
    'dtype': 'auto, float32, float16 or bfloat16 (read at start-up)',
    'mode': "reason (description, then trajectory) or trajectory_only; '' = as the adapter "
            'was trained (its answer_format.json), else reason (read at start-up)',
    'num_waypoints': 'waypoints per trajectory; 0 = as the adapter was trained, else 8 '
                     '(read at start-up)',
    'decimals': 'decimals of the trajectory text; -1 = as the adapter was trained, else 2 '
                '(read at start-up)',
    'image_max_pixels': 'image budget in pixels; 0 = as the adapter was trained, else 65536 '
                        '(read at start-up)',
    'max_new_tokens': 'generation budget; 0 = the planner picks one (read at start-up)',
    'image_topic': 'camera topic; with compressed:=true, <image_topic>/compressed is used',
    'compressed': 'subscribe to sensor_msgs/CompressedImage (JPEG/PNG) instead of Image',
    'path_topic': 'nav_msgs/Path output (REP-103, stamped with the source image)',
    'reasoning_topic': 'std_msgs/String output: the description, or why there is no path',
    'diagnostics_topic': 'diagnostic_msgs/DiagnosticArray output, about 1 Hz',
    'frame_id': 'frame of the published Path (changeable at run time)',
    'min_period_s': 'least time between plan starts, seconds (changeable at run time)',
    'debug_image': 'publish the camera frame with the planned path drawn on it',
    'debug_image_topic': 'sensor_msgs/Image output of the debug view',
    'camera_info_topic': 'sensor_msgs/CameraInfo with the intrinsics for the debug view',
    'camera_xyz': 'camera position in frame_id, metres (debug view; run-time changeable)',
    'camera_rpy': 'camera roll, pitch, yaw in frame_id, radians (debug view; run-time '
                  'changeable)',
}

# Parameters the node applies while running; all others are only read at start-up.
RUNTIME_PARAMETERS = frozenset({'frame_id', 'min_period_s', 'camera_xyz', 'camera_rpy'})

DEVICES = ('auto', 'cpu', 'cuda', 'mps')
DTYPES = ('auto', 'float32', 'float16', 'bfloat16')
MAX_WAYPOINTS = 64
DIAGNOSTICS_PERIOD_S = 1.0
STATS_WINDOW_S = 5.0
LOG_THROTTLE_S = 5.0
STOP_TIMEOUT_S = 0.8  # SIGINT/SIGTERM must end the process within 2 s


class PlannerLoadError(RuntimeError):
    """The planner (model or adapter) could not be loaded; the message names the model."""


def validate_parameter(name: str, value) -> Optional[str]:
    """Why ``value`` is not acceptable for parameter ``name``, or None when it is."""
    if name == 'mode' and value not in ('',) + MODES:
        return f"mode must be one of {MODES} or '' (from the adapter), got {value!r}"
    if name == 'device' and not (value in DEVICES or _is_cuda_index(value)):
        return f'device must be one of {DEVICES} or cuda:N, got {value!r}'
    if name == 'dtype' and value not in DTYPES:
        return f'dtype must be one of {DTYPES}, got {value!r}'
    if name == 'num_waypoints' and not 0 <= value <= MAX_WAYPOINTS:
        return f'num_waypoints must be in 0..{MAX_WAYPOINTS} (0 = from the adapter), got {value}'
    if name == 'image_max_pixels' and value != 0 and value < 32 * 32:
        return f'image_max_pixels must be 0 (from the adapter) or >= 1024, got {value}'
    if name == 'decimals' and not -1 <= value <= 6:
        return f'decimals must be in -1..6 (-1 = from the adapter), got {value}'
    if name == 'max_new_tokens' and value < 0:
        return f'max_new_tokens must be >= 0 (0 = planner default), got {value}'
    if name == 'min_period_s' and not (math.isfinite(value) and value >= 0.0):
        return f'min_period_s must be a finite number >= 0, got {value}'
    if name in ('model', 'frame_id', 'image_topic', 'path_topic', 'reasoning_topic',
                'diagnostics_topic', 'debug_image_topic', 'camera_info_topic') and not value:
        return f'{name} must not be empty'
    if name in ('camera_xyz', 'camera_rpy'):
        values = list(value)
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            return f'{name} must be 3 finite numbers, got {values}'
    return None


def _is_cuda_index(value: str) -> bool:
    return value.startswith('cuda:') and value[5:].isdigit()


def input_topic(image_topic: str, compressed: bool) -> str:
    """The subscribed topic: image_transport's ``<base>/compressed`` for compressed input."""
    if compressed and not image_topic.rstrip('/').endswith('/compressed'):
        return image_topic.rstrip('/') + '/compressed'
    return image_topic


def sensor_qos() -> QoSProfile:
    """Sensor-data QoS with depth 1: only the newest camera message is ever kept."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


@dataclass
class CameraFrame:
    """A validated camera frame waiting for the planner."""

    rgb: np.ndarray
    stamp: Time
    received: float  # time.monotonic() when the message arrived
    decode_s: float


class LatestSlot:
    """One-slot buffer: ``put`` replaces what the consumer has not taken yet (a drop)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item = None
        self._closed = False
        self.dropped = 0

    def put(self, item) -> bool:
        """Store ``item``; True when it replaced one that was never taken."""
        with self._cond:
            replaced = self._item is not None
            if replaced:
                self.dropped += 1
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float):
        """The newest item (removing it), or None after ``timeout`` s or once closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _Stats:
    """Counters and recent timings, shared by the callback, the worker and the timer."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self.planned = 0
        self.published = 0
        self.invalid = 0
        self.errors = 0
        self.last_rejection = ''
        self.last_error = ''
        self.last_invalid = ''
        self.last_received: Optional[float] = None
        # Frames that never reached the callback: gaps in the publisher's sequence numbers
        # (the depth-1 reader history was overwritten first, or the transport lost them).
        self.transport_dropped = 0
        self.last_sequence: Optional[int] = None
        # (done monotonic, decode, preprocess, generate, planner total, node latency) seconds
        self.recent: deque = deque(maxlen=256)
        self.reported = (0, 0, 0)  # rejected, errors, invalid at the last report

    def window(self, now: float) -> List[tuple]:
        return [r for r in self.recent if now - r[0] <= STATS_WINDOW_S]


class PlannerNode(Node):
    """Plans on the newest camera frame and publishes Path, reasoning String and diagnostics.

    Args:
        planner: anything with ``plan(rgb) -> Plan``; None loads ``VlaPlanner`` from the
            ``model``/``adapter``/``device``/``dtype``/``mode``/... parameters.
        node_name: the ROS node name.
        **node_kwargs: passed to ``rclpy.node.Node`` (``context``, ``parameter_overrides``,
            ``cli_args``, ...).

    Raises:
        ValueError: a parameter given at start-up is invalid (the message names it).
        rclpy.exceptions.NameValidationException: a topic parameter is not a valid name.
        PlannerLoadError: ``planner`` is None and the model cannot be loaded.
    """

    def __init__(self, planner: Optional[Planner] = None, node_name: str = NODE_NAME,
                 **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        for name, default in PARAMETER_DEFAULTS.items():
            self.declare_parameter(
                name, default, ParameterDescriptor(description=PARAMETER_DESCRIPTIONS[name]))
        params = {name: self.get_parameter(name).value for name in PARAMETER_DEFAULTS}
        for name, value in params.items():
            problem = validate_parameter(name, value)
            if problem is not None:
                raise ValueError(f'invalid parameter: {problem}')
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._params = params
        self._frame_id = str(params['frame_id'])
        self._min_period_s = float(params['min_period_s'])
        self._camera_xyz = list(params['camera_xyz'])
        self._camera_rpy = list(params['camera_rpy'])

        self._loaded_model = planner is None
        self._planner = planner if planner is not None else self._load_planner(params)
        # The loaded planner knows its waypoint count (from the adapter's contract).
        self._num_waypoints = int(getattr(self._planner, 'num_waypoints', 0)
                                  or params['num_waypoints'] or DEFAULT_NUM_WAYPOINTS)

        self._stats = _Stats()
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._worker: Optional[threading.Thread] = None
        self._started = time.monotonic()
        self._camera_info: Optional[CameraInfo] = None

        self._path_pub = self.create_publisher(Path, params['path_topic'], 10)
        self._text_pub = self.create_publisher(String, params['reasoning_topic'], 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, params['diagnostics_topic'], 10)
        self._debug_pub = None
        if params['debug_image']:
            self._debug_pub = self.create_publisher(Image, params['debug_image_topic'], 1)
            self.create_subscription(CameraInfo, params['camera_info_topic'],
                                     self._on_camera_info, sensor_qos())
        self._compressed = bool(params['compressed'])
        self._topic = input_topic(params['image_topic'], self._compressed)
        self._image_sub = self.create_subscription(
            CompressedImage if self._compressed else Image, self._topic, self._on_image,
            sensor_qos())
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.get_logger().info(
            f'planning on {self._topic} ({"CompressedImage" if self._compressed else "Image"})'
            f' -> {params["path_topic"]}, {params["reasoning_topic"]}; planner '
            f'{type(self._planner).__name__}')

    # ------------------------------------------------------------------ set-up

    def _load_planner(self, params: Dict[str, object]) -> Planner:
        model, adapter = str(params['model']), str(params['adapter'])
        what = f'model {model!r}' + (f' with adapter {adapter!r}' if adapter else '')
        self.get_logger().info(f'loading {what}')
        try:
            # Imported here: torch and transformers take seconds to import, and a node built
            # with a test double must not need them at all.
            from offroad_vla_planner.policy import VlaPlanner

            # Unset values ('', 0, -1) come from the adapter's train/serve contract.
            planner = VlaPlanner(
                model, adapter=adapter or None, device=params['device'], dtype=params['dtype'],
                num_waypoints=int(params['num_waypoints']) or None,
                mode=params['mode'] or None,
                decimals=None if int(params['decimals']) < 0 else int(params['decimals']),
                max_pixels=int(params['image_max_pixels']) or None,
                max_new_tokens=int(params['max_new_tokens']) or None)
            settings = planner.settings
            self.get_logger().info(
                f'contract {planner.contract_source}: mode {settings["mode"]}, '
                f'{settings["num_waypoints"]} waypoints at {settings["dt"]:g} s, '
                f'{settings["decimals"]} decimals, {settings["image_max_pixels"]} pixels')
            return planner
        except Exception as exc:  # noqa: BLE001 - any failure means "cannot load"
            reason = ' '.join(f'{type(exc).__name__}: {exc}'.split())
            if len(reason) > 1000:
                reason = reason[:1000] + '...'
            raise PlannerLoadError(f'cannot load {what}: {reason}') from exc

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        for param in parameters:
            if param.name not in PARAMETER_DEFAULTS:
                continue
            if param.name not in RUNTIME_PARAMETERS:
                return SetParametersResult(
                    successful=False,
                    reason=f'{param.name} is only read at start-up: restart the node (reload '
                           f'needed) to change it; run-time changeable: '
                           f'{sorted(RUNTIME_PARAMETERS)}')
            problem = validate_parameter(param.name, param.value)
            if problem is not None:
                return SetParametersResult(successful=False, reason=problem)
        for param in parameters:
            if param.name == 'frame_id':
                self._frame_id = str(param.value)
            elif param.name == 'min_period_s':
                self._min_period_s = float(param.value)
            elif param.name == 'camera_xyz':
                self._camera_xyz = list(param.value)
            elif param.name == 'camera_rpy':
                self._camera_rpy = list(param.value)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the planning worker (``run`` calls this before spinning)."""
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name='planner_worker',
                                            daemon=True)
            self._worker.start()

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> bool:
        """Stop the worker; False when it is still inside ``plan()`` after ``timeout`` s."""
        self._stop.set()
        self._slot.close()
        if self._worker is None:
            return True
        self._worker.join(timeout)
        return not self._worker.is_alive()

    # ------------------------------------------------------------------ input

    def _on_image(self, msg, info: dict) -> None:
        # Two parameters, so rclpy passes the message info (sequence numbers) along.
        t0 = time.monotonic()
        sequence = info.get('publication_sequence_number')
        # Sequence numbers are per publisher and the info does not say which one sent the
        # message, so gaps only mean lost frames while a single camera publishes.
        single = sequence is not None and self._image_sub.get_publisher_count() == 1
        with self._stats.lock:
            self._stats.received += 1
            self._stats.last_received = t0
            last = self._stats.last_sequence
            if single and last is not None and sequence > last + 1:
                self._stats.transport_dropped += sequence - last - 1
            self._stats.last_sequence = sequence if single else None
        try:
            if self._compressed:
                rgb = messages.compressed_to_rgb(msg)
            else:
                rgb = messages.image_to_rgb(msg)
        except messages.InvalidImageError as exc:
            with self._stats.lock:
                self._stats.rejected += 1
                self._stats.last_rejection = str(exc)
            self.get_logger().warning(f'skipping a message on {self._topic}: {exc}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
            return
        self._slot.put(CameraFrame(rgb, msg.header.stamp, t0, time.monotonic() - t0))

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._camera_info = msg

    # ------------------------------------------------------------------ worker

    def _work(self) -> None:
        last_start = -math.inf
        while not self._stop.is_set():
            wait = last_start + self._min_period_s - time.monotonic()
            if wait > 0:
                self._stop.wait(min(wait, 0.1))
                continue
            frame = self._slot.take(timeout=0.1)
            if frame is None or self._stop.is_set():
                continue
            last_start = time.monotonic()
            try:
                self._plan_frame(frame)
            except Exception as exc:  # noqa: BLE001 - the worker must survive anything
                if self._stop.is_set():
                    return  # publishers may already be gone during shutdown
                self._count_error(f'{type(exc).__name__} while publishing: {exc}')

    def _plan_frame(self, frame: CameraFrame) -> None:
        with self._stats.lock:
            self._stats.planned += 1  # handed to the planner, whatever comes back
        t_plan = time.monotonic()
        try:
            plan = self._planner.plan(frame.rgb)
        except Exception as exc:  # noqa: BLE001 - a planner failure must not stop the node
            self._count_error(f'planner raised {type(exc).__name__}: {exc}')
            return
        planner_s = time.monotonic() - t_plan
        if not isinstance(plan, Plan):
            self._count_error(f'planner returned {type(plan).__name__}, not a Plan')
            return
        problem = messages.check_plan(plan, self._num_waypoints)
        if problem is None:
            self._path_pub.publish(
                messages.waypoints_to_path(plan.waypoints, frame.stamp, self._frame_id))
        else:
            with self._stats.lock:
                self._stats.invalid += 1
                self._stats.last_invalid = problem
            self.get_logger().warning(f'no valid trajectory, Path not published: {problem}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
        self._text_pub.publish(messages.plan_text(plan, problem))
        done = time.monotonic()
        timings = plan.timings or {}
        with self._stats.lock:
            self._stats.published += problem is None
            self._stats.recent.append((
                done, frame.decode_s, float(timings.get('preprocess_s', math.nan)),
                float(timings.get('generate_s', math.nan)),
                float(timings.get('total_s', planner_s)), done - frame.received))
        if self._debug_pub is not None:
            self._publish_debug(frame, plan if problem is None else None)

    def _publish_debug(self, frame: CameraFrame, plan: Optional[Plan]) -> None:
        rgb = frame.rgb
        info = self._camera_info
        if plan is not None and info is not None:
            try:
                k = messages.camera_matrix(info, (rgb.shape[1], rgb.shape[0]))
                points = model_to_ros(plan.waypoints)
                uv, visible = messages.project_points(points, k, self._camera_xyz,
                                                      self._camera_rpy)
                rgb = messages.draw_path(rgb, uv, visible)
            except ValueError as exc:
                self.get_logger().warning(f'debug view not drawn: {exc}',
                                          throttle_duration_sec=LOG_THROTTLE_S)
        elif info is None:
            self.get_logger().warning('debug view: no CameraInfo received yet, path not drawn',
                                      throttle_duration_sec=LOG_THROTTLE_S)
        camera_frame = info.header.frame_id if info is not None else ''
        header = Header(stamp=frame.stamp, frame_id=camera_frame)
        self._debug_pub.publish(messages.rgb_to_image(rgb, header))

    def _count_error(self, text: str) -> None:
        with self._stats.lock:
            self._stats.errors += 1
            self._stats.last_error = text
        self.get_logger().error(text, throttle_duration_sec=LOG_THROTTLE_S)

    # ------------------------------------------------------------------ diagnostics

    def diagnostic_values(self) -> Dict[str, object]:
        """The numbers the diagnostics report (also handy in tests and benchmarks)."""
        now = time.monotonic()
        s = self._stats
        with s.lock:
            recent = s.window(now)
            values = {
                'frames_received': s.received,
                'frames_planned': s.planned,
                'frames_dropped': self._slot.dropped + s.transport_dropped,
                # replaced by a newer frame while the planner was busy
                'frames_dropped_waiting': self._slot.dropped,
                # never reached the node (reader history overwritten or lost in transport)
                'frames_dropped_transport': s.transport_dropped,
                'inputs_rejected': s.rejected,
                'planner_errors': s.errors,
                'invalid_trajectories': s.invalid,
                'paths_published': s.published,
            }
            last = (s.last_rejection, s.last_error, s.last_invalid)
        span = min(STATS_WINDOW_S, max(now - self._started, 1e-3))
        values['plan_rate_hz'] = len(recent) / span
        for i, key in enumerate(('decode', 'preprocess', 'generate', 'total', 'node'), 1):
            column = [r[i] for r in recent if not math.isnan(r[i])]
            values[f'latency_{key}_ms'] = 1e3 * float(np.mean(column)) if column else math.nan
        values['last_rejection'], values['last_error'], values['last_invalid'] = last
        values['input_topic'] = self._topic
        values['input_publishers'] = self._image_sub.get_publisher_count()
        values['planner'] = type(self._planner).__name__
        values['model'] = self._params['model'] if self._loaded_model else ''
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostic_values()
        s = self._stats
        with s.lock:
            counts = (s.rejected, s.errors, s.invalid)
            new = [c - r for c, r in zip(counts, s.reported)]
            s.reported = counts
            last_received = s.last_received
        level, message = DiagnosticStatus.OK, 'planning'
        if last_received is None or time.monotonic() - last_received > STATS_WINDOW_S:
            level, message = DiagnosticStatus.WARN, f'no images on {self._topic}'
        elif any(new):
            level = DiagnosticStatus.WARN
            message = (f'since last report: {new[0]} inputs rejected, {new[1]} planner errors, '
                       f'{new[2]} invalid trajectories')
        self._diag_pub.publish(messages.diagnostics(
            self.get_clock().now().to_msg(), f'{self.get_name()}: planner', level, message,
            values, hardware_id=self._topic))


def run(make_node: Callable[[], PlannerNode], args: Optional[Sequence[str]] = None) -> int:
    """Init rclpy, build the node with ``make_node``, spin until SIGINT/SIGTERM; exit code.

    ``main`` and the test/benchmark runners share this, so shutdown behaves the same: rclpy's
    signal handlers end the spin, the worker gets ``STOP_TIMEOUT_S`` to leave ``plan()``, then
    the node is destroyed and rclpy shut down. Returns 0 after a signal, 1 when the node
    could not be built (a bad parameter or an unloadable model: one message, no traceback).
    """
    rclpy.init(args=args)
    node: Optional[PlannerNode] = None
    clean = True
    try:
        try:
            node = make_node()
        except (PlannerLoadError, ValueError, NameValidationException) as exc:
            rclpy.logging.get_logger(NODE_NAME).fatal(str(exc))
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.start()
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    finally:
        if node is not None:
            clean = node.stop()
            if not clean:
                # Plain stderr: the signal already shut the context down, so /rosout is gone.
                print(f'[{NODE_NAME}] planner still busy after {STOP_TIMEOUT_S:g} s; exiting '
                      f'without waiting for it', file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
        if not clean:
            # The worker is inside native planner code: do not let interpreter teardown
            # race it. Everything ROS-side is already shut down.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)


def main(args: Optional[Sequence[str]] = None) -> int:
    """Console script ``planner_node`` (what ``ros2 run offroad_vla_planner planner_node`` runs).
    """
    return run(PlannerNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
