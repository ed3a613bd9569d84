"""The onboard rclpy node: camera image in, 3D ``nav_msgs/Path``, reasoning and markers out.

Run it as ``ros2 run offroad_vla_planner planner_node --ros-args -p adapter:=...`` (parameters:
``config/planner.yaml``), or as a managed (lifecycle) node with ``planner_lifecycle_node`` /
``planner_node --lifecycle``. The node takes its planner (or a factory for one) as a
constructor argument, so tests and benchmarks run it with a test double; only when none is
given does it load the VLM (``offroad_vla_planner.policy.VlaPlanner``, imported lazily so a
double needs no torch). The node is assembled from parts: this module (parameters, loading,
scheduling), ``node_odometry`` (pose and speed from odometry), ``node_output`` (what it
publishes), ``node_diagnostics`` (its health), ``node_lifecycle`` (the managed node) and
``node_run`` (the process).

Start-up: the node comes up at once (parameters, diagnostics, signal handling); the model loads
in the background (plain mode; diagnostics say "loading", a failed load exits 1 with one
message) or in ``configure`` (lifecycle mode, while the other services keep answering). The
planning publishers and the camera subscription exist once a planner is loaded.

Scheduling (freshest frame): the camera callback only runs cheap checks (message structure,
JPEG/PNG dimensions from the header, zero stamps) and keeps the newest frame that passed in a
one-slot buffer; a message that fails is counted by kind and never displaces the frame waiting
there. One worker thread, started with the node whatever spins it, takes the newest frame
whenever it is idle, decodes it (``offroad_vla_planner.pixels``: the conversion the bag reader
uses; the planner applies the training resize rule) and plans. Frames replaced before the worker
took them, and frames that never reached the callback (gaps in the publisher's sequence
numbers), are counted as dropped. Every per-message failure is caught, counted and logged
(throttled); the node keeps serving.

Output: the Path in ``frame_id`` (REP-103 ``base_link`` at the image time) or, with
``output_frame`` (e.g. ``odom``), transformed there with the vehicle's pose at the image stamp
from the ``odom_topic`` odometry (``poses.OdometryBuffer``), the base_link Path then going to
``local_path_topic``. Pose i is stamped with the image stamp + (i + 1) * dt. When no valid plan
can be made (planner error, invalid trajectory, no pose, no speed, plan older than
``max_plan_age_s``, undecodable frame) an empty Path stamped with the image goes out on the
path topic (the documented "no plan") and the reason on the reasoning and marker topics.

Vehicle speed: a planner trained with the speed in its prompt (``ego_speed`` True, from its
adapter's contract) is called ``plan(rgb, speed=v)``, any other ``plan(rgb)``. The node then
subscribes to ``odom_topic`` whatever ``output_frame`` is and measures ``v`` from the odometry
positions exactly as the training records do (``poses.window_speeds``: the distance between
the positions ``poses.SPEED_HALF_WINDOW_S`` before and after the image stamp over the time
between them, rounded as the records round it; never the Odometry twist, which
many publishers leave zero). It waits up to ``odom_timeout_s`` for odometry that far after
the image stamp, so planning starts at least that long after the image was taken. Without a
speed (no odometry, too old, a gap) the frame is not planned: it is counted
(``frames_without_speed``), logged (throttled) and answered with the "no plan" outputs.

Health: ``/diagnostics`` in the diagnostic_updater layout, ERROR when no valid plan was published
for ``no_plan_error_s`` while images arrive, WARN on a plan rate below ``min_plan_rate_hz``,
stale input (``max_frame_age_s``), an error ratio above ``max_error_ratio``, no images, loading.
"""
from __future__ import annotations

import gc
import math
import sys
import threading
import time
from typing import Callable, Dict, List, Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidTopicNameException, NameValidationException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from offroad_vla_planner import messages, pixels
from offroad_vla_planner.node_parameters import (FLOAT_PARAMETERS, PARAMETERS, RUNTIME_PARAMETERS,
                                                 TOPIC_PARAMETERS, as_float_parameter, descriptor,
                                                 type_problem, validate_parameter)
from offroad_vla_planner.node_diagnostics import NodeDiagnostics
from offroad_vla_planner.node_odometry import NodeOdometry
from offroad_vla_planner.node_output import NodeIo, NodeOutputs
from offroad_vla_planner.node_run import NODE_NAME, STOP_TIMEOUT_S, PlannerLoadError
from offroad_vla_planner.node_state import LOG_THROTTLE_S, CameraFrame, LatestSlot, NodeStats
from offroad_vla_planner.plan import Plan, Planner
from offroad_vla_planner.poses import OdometryBuffer, PoseUnavailable
from offroad_vla_planner.trajectory import DEFAULT_DT, DEFAULT_NUM_WAYPOINTS


def input_topic(image_topic: str, compressed: bool) -> str:
    """The subscribed topic: image_transport's ``<base>/compressed`` for compressed input."""
    if compressed and not image_topic.rstrip('/').endswith('/compressed'):
        return image_topic.rstrip('/') + '/compressed'
    return image_topic


def sensor_qos(depth: int = 1) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile); depth 1: only the newest message is kept."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


class PlannerNode(NodeDiagnostics, NodeOdometry, NodeOutputs, Node):
    """Plans on the newest camera frame and publishes Path, reasoning, markers, diagnostics.

    Args:
        planner: anything with ``plan(rgb) -> Plan``, used as it is; one with ``ego_speed``
            True is called ``plan(rgb, speed=v)`` with the speed from odometry (m/s).
        node_name: the ROS node name.
        planner_factory: called with the parameter values to build the planner when
            ``planner`` is None (default: ``VlaPlanner`` from ``model``/``adapter``/...).
        managed: lifecycle mode (see ``LifecyclePlannerNode``): nothing loads or plans
            before ``configure`` / ``activate``.
        **node_kwargs: passed to ``rclpy.node.Node`` (``context``, ``parameter_overrides``,
            ``cli_args``, ...).

    In plain mode the planner loads in a background thread at once; ``fatal`` is set (and
    logged once) when that fails.

    Raises:
        ValueError: a parameter given at start-up is invalid (the message names it).
    """

    def __init__(self, planner: Optional[Planner] = None, node_name: str = NODE_NAME, *,
                 planner_factory: Optional[Callable[[Dict[str, object]], Planner]] = None,
                 managed: bool = False, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self.managed = bool(managed)
        self.fatal: Optional[str] = None
        self._given_planner = planner
        self._factory = planner_factory
        self._planner: Optional[Planner] = None
        self._phase = 'unconfigured'
        self._phase_since = time.monotonic()
        self._active_since: Optional[float] = None
        self._load_result = None
        self._stats = NodeStats()
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._io_lock = threading.Lock()
        self._io: Optional[NodeIo] = None
        self._camera_info: Optional[CameraInfo] = None
        self._pose_source: Optional[OdometryBuffer] = None
        self._ego_speed = False  # the planner needs the vehicle's speed (from odometry)
        self._odom_topic = ''
        self._num_waypoints = DEFAULT_NUM_WAYPOINTS
        self._dt: Optional[float] = DEFAULT_DT
        self._topic = ''

        self._declare_parameters()
        self._params = self._read_parameters()
        self._check_combination(self._params)
        self._output_frame = str(self._params['output_frame'])
        self._compressed = bool(self._params['compressed'])
        # Diagnostics exist in every state (they say "loading", "inactive", ...); their timer
        # runs on the steady clock so reports keep coming under use_sim_time.
        self._diag_topic = self._resolve_topic('diagnostics_topic',
                                               self._params['diagnostics_topic'])
        self._diag_pub = self.create_publisher(DiagnosticArray, self._diag_topic, 10)
        self._diag_timer = self.create_timer(float(self._params['diagnostics_period_s']),
                                             self._publish_diagnostics,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._loaded_guard = self.create_guard_condition(self._on_load_done)
        self._worker = threading.Thread(target=self._work, name='planner_worker', daemon=True)
        self._worker.start()
        if not self.managed:
            self._resolve_all_topics(self._params)
            if planner is not None:
                self._planner_ready(planner)
                self._set_phase('active')
            else:
                self._set_phase('loading')
                threading.Thread(target=self._load_in_background, name='planner_loader',
                                 daemon=True).start()

    # ------------------------------------------------------------------ parameters

    def _declare_parameters(self) -> None:
        # Integers for float parameters are accepted at start (-p min_period_s:=1, a YAML
        # list of ints) and at run time (the pre-set callback).
        for name in FLOAT_PARAMETERS:
            override = self._parameter_overrides.get(name)
            if override is not None:
                self._parameter_overrides[name] = as_float_parameter(override)
        for name, param in self._parameter_overrides.items():
            if name in PARAMETERS:
                problem = type_problem(name, param) or validate_parameter(name, param.value)
                if problem is not None:
                    raise ValueError(f'invalid parameter: {problem}')
        self.add_pre_set_parameters_callback(self._before_set_parameters)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        for name, spec in PARAMETERS.items():
            read_only = spec.group != 'runtime' and not self.managed
            try:
                self.declare_parameter(name, spec.default, descriptor(name, spec, read_only))
            except Exception as exc:  # noqa: BLE001 - anything left: one clear message
                raise ValueError(f'invalid parameter {name}: {exc}') from exc

    def _read_parameters(self) -> Dict[str, object]:
        params = {name: self.get_parameter(name).value for name in PARAMETERS}
        params['camera_xyz'] = [float(v) for v in params['camera_xyz']]
        params['camera_rpy'] = [float(v) for v in params['camera_rpy']]
        return params

    @staticmethod
    def _check_combination(params: Dict[str, object]) -> None:
        if params['output_frame'] and params['output_frame'] == params['frame_id']:
            raise ValueError(f"invalid parameter: output_frame must differ from frame_id "
                             f"({params['frame_id']!r}); leave it '' to publish in frame_id")

    def _resolve_topic(self, name: str, value: str) -> str:
        try:
            validate_topic_name(value)
            return self.resolve_topic_name(value)
        except (InvalidTopicNameException, NameValidationException, RuntimeError) as exc:
            reason = str(exc).strip().splitlines()[0].rstrip(':')
            raise ValueError(f'invalid parameter {name} ({value!r}): {reason}') from exc

    def _resolve_all_topics(self, params: Dict[str, object]) -> Dict[str, str]:
        topics = {name: self._resolve_topic(name, str(params[name])) for name in TOPIC_PARAMETERS}
        topics['input'] = self._resolve_topic(
            'image_topic', input_topic(str(params['image_topic']), bool(params['compressed'])))
        return topics

    def _before_set_parameters(self, parameters: List[Parameter]) -> List[Parameter]:
        return [as_float_parameter(p) if p.name in FLOAT_PARAMETERS else p for p in parameters]

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        for param in parameters:
            if param.name not in PARAMETERS:
                continue
            if param.name not in RUNTIME_PARAMETERS and self._phase not in ('unconfigured',):
                # Plain mode never gets here after start-up (read_only); lifecycle mode
                # reads these at configure.
                return SetParametersResult(
                    successful=False,
                    reason=f'{param.name} is read when the node is configured: change it in '
                           f'the unconfigured state (cleanup first); run-time changeable: '
                           f'{sorted(RUNTIME_PARAMETERS)}')
            problem = validate_parameter(param.name, param.value)
            if problem is not None:
                return SetParametersResult(successful=False, reason=problem)
            if param.name == 'frame_id' and param.value == self.get_parameter_or(
                    'output_frame', Parameter('output_frame', value='')).value:
                return SetParametersResult(successful=False,
                                           reason='frame_id must differ from output_frame')
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters) -> None:
        # Side effects of accepted changes (also runs once per parameter when declared).
        params = getattr(self, '_params', None)
        if params is None:
            return
        for param in parameters:
            if param.name in RUNTIME_PARAMETERS:
                value = param.value
                if param.name in ('camera_xyz', 'camera_rpy'):
                    value = [float(v) for v in value]
                params[param.name] = value

    # ------------------------------------------------------------------ loading

    def _load_planner(self, params: Dict[str, object]) -> Planner:
        model, adapter = str(params['model']), str(params['adapter'])
        what = f'model {model!r}' + (f' with adapter {adapter!r}' if adapter else '')
        self.get_logger().info(f'loading {what}')
        try:
            if self._factory is not None:
                return self._factory(dict(params))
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
                f'{settings["decimals"]} decimals, {settings["image_max_pixels"]} pixels, '
                f'{settings["trajectory_format"]} trajectory format')
            return planner
        except Exception as exc:  # noqa: BLE001 - any failure means "cannot load"
            reason = ' '.join(f'{type(exc).__name__}: {exc}'.split())
            if len(reason) > 1000:
                reason = reason[:1000] + '...'
            raise PlannerLoadError(f'cannot load {what}: {reason}') from exc

    def _load_in_background(self) -> None:
        try:
            self._load_result = self._load_planner(self._params)
        except PlannerLoadError as exc:
            self._load_result = exc
        if not self._stop.is_set():
            self._loaded_guard.trigger()  # _on_load_done runs in the executor

    def _on_load_done(self) -> None:
        result, self._load_result = self._load_result, None
        if result is None or self._phase != 'loading':
            return
        if isinstance(result, PlannerLoadError):
            self.fatal = str(result)
            self._set_phase('failed')
            self.get_logger().fatal(self.fatal)
            return
        try:
            self._planner_ready(result)
        except ValueError as exc:
            self.fatal = str(exc)
            self._set_phase('failed')
            self.get_logger().fatal(self.fatal)
            return
        self._set_phase('active')

    def _planner_ready(self, planner: Planner) -> None:
        """Adopt ``planner`` and make the planning publishers and subscriptions."""
        self._planner = planner
        # The loaded planner knows its waypoint count and spacing (from the contract).
        self._num_waypoints = int(getattr(planner, 'num_waypoints', 0)
                                  or self._params['num_waypoints'] or DEFAULT_NUM_WAYPOINTS)
        target = getattr(planner, 'target', 'poses') or 'poses'
        self._dt = float(getattr(planner, 'dt', None) or DEFAULT_DT) if target == 'poses' \
            else None
        # A planner trained with the speed in its prompt says so (VlaPlanner: its contract);
        # test doubles and other planners without the attribute are called plan(rgb).
        self._ego_speed = bool(getattr(planner, 'ego_speed', False))
        self._configure_io(self._params)
        self.get_logger().info(
            f'planning on {self._topic} ({"CompressedImage" if self._compressed else "Image"})'
            f' -> {self._io.path.topic_name}, {self._io.text.topic_name}, '
            f'{self._io.markers.topic_name}; planner {type(planner).__name__}'
            + (f'; Path in {self._output_frame} from odometry on {self._odom_topic}'
               if self._output_frame else '')
            + (f'; vehicle speed (in the prompt) from odometry positions on {self._odom_topic}'
               if self._ego_speed else ''))

    def _configure_io(self, params: Dict[str, object]) -> None:
        topics = self._resolve_all_topics(params)
        io = NodeIo()
        self._output_frame = str(params['output_frame'])
        self._compressed = bool(params['compressed'])
        self._topic = topics['input']
        io.path = self.create_publisher(Path, topics['path_topic'], 10)
        io.text = self.create_publisher(String, topics['reasoning_topic'], 10)
        io.markers = self.create_publisher(MarkerArray, topics['marker_topic'], 10)
        if self._output_frame:
            io.local_path = self.create_publisher(Path, topics['local_path_topic'], 10)
        if self._output_frame or self._ego_speed:
            # The pose for output_frame and/or the speed of an ego_speed planner.
            self._pose_source = OdometryBuffer()
            self._odom_topic = topics['odom_topic']
            io.odom = self.create_subscription(Odometry, self._odom_topic, self._on_odometry,
                                               sensor_qos(depth=50))
        if params['debug_image']:
            io.debug = self.create_publisher(Image, topics['debug_image_topic'], 1)
            io.camera_info = self.create_subscription(
                CameraInfo, topics['camera_info_topic'], self._on_camera_info, sensor_qos())
        io.image = self.create_subscription(
            CompressedImage if self._compressed else Image, self._topic, self._on_image,
            sensor_qos())
        with self._io_lock:
            self._io = io

    def _teardown_io(self) -> None:
        with self._io_lock:
            io, self._io = self._io, None
        if io is None:
            return
        for sub in (io.image, io.odom, io.camera_info):
            if sub is not None:
                self.destroy_subscription(sub)
        for pub in (io.path, io.local_path, io.text, io.markers, io.debug):
            if pub is not None:
                self.destroy_publisher(pub)
        self._pose_source = None
        self._odom_topic = ''
        self._camera_info = None

    def _release_planner(self) -> None:
        planner, self._planner = self._planner, None
        if planner is not None and planner is not self._given_planner:
            del planner
            gc.collect()
            torch = sys.modules.get('torch')
            if torch is not None and torch.cuda.is_available():
                torch.cuda.empty_cache()

    def _set_phase(self, phase: str) -> None:
        self._phase = phase
        self._phase_since = time.monotonic()
        if phase == 'active':
            self._active_since = self._phase_since
            with self._stats.lock:
                self._stats.last_valid_plan = None
        else:
            self._slot.clear()

    @property
    def phase(self) -> str:
        """unconfigured, loading, inactive, active or failed."""
        return self._phase

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Kept for callers of the old API: the worker starts with the node."""

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> bool:
        """Stop the worker; False when it is still inside ``plan()`` after ``timeout`` s."""
        self._stop.set()
        self._slot.close()
        self._worker.join(timeout)
        return not self._worker.is_alive()

    def destroy_node(self):
        self.stop(0.0)
        return super().destroy_node()

    # ------------------------------------------------------------------ input

    def _reject(self, kind: str, text: str) -> None:
        with self._stats.lock:
            self._stats.rejected[kind] += 1
            self._stats.last_rejection = text
        self.get_logger().warning(f'skipping a message on {self._topic}: {text}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _on_image(self, msg, info: dict) -> None:
        # Two parameters, so rclpy passes the message info (sequence numbers) along.
        t0 = time.monotonic()
        try:
            sequence = info.get('publication_sequence_number')
            io = self._io
            # Sequence numbers are per publisher and the info does not say which one sent the
            # message, so gaps only mean lost frames while a single camera publishes.
            single = (sequence is not None and io is not None
                      and io.image.get_publisher_count() == 1)
            with self._stats.lock:
                s = self._stats
                s.received += 1
                s.last_received = t0
                last = s.last_sequence
                if single and last is not None and sequence > last + 1:
                    s.transport_dropped += sequence - last - 1
                s.last_sequence = sequence if single else None
                if self._phase != 'active':
                    s.inactive += 1
                    return
            stamp = msg.header.stamp
            if stamp.sec == 0 and stamp.nanosec == 0:
                self._reject('zero_stamp', 'image header stamp is zero (the driver sets no '
                                           'time): no plan can be placed in time')
                return
            check = (messages.check_compressed_image(msg) if self._compressed
                     else messages.check_image(msg))
            now_ns = self.get_clock().now().nanoseconds
            if now_ns > 0:
                with self._stats.lock:
                    self._stats.last_frame_age_s = (now_ns - messages.stamp_ns(stamp)) / 1e9
            self._slot.put(CameraFrame(msg, check, stamp, t0, time.monotonic() - t0))
        except pixels.InvalidImageError as exc:
            self._reject(exc.kind, str(exc))
        except Exception as exc:  # noqa: BLE001 - no message may take the node down
            self._reject('exception', f'{type(exc).__name__} while checking: {exc}')

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._camera_info = msg

    # ------------------------------------------------------------------ worker

    def _work(self) -> None:
        last_start = -math.inf
        while not self._stop.is_set():
            wait = last_start + float(self._params['min_period_s']) - time.monotonic()
            if wait > 0:
                self._stop.wait(min(wait, 0.1))
                continue
            frame = self._slot.take(timeout=0.1)
            if frame is None or self._stop.is_set() or self._phase != 'active':
                continue
            last_start = time.monotonic()
            try:
                self._plan_frame(frame)
            except Exception as exc:  # noqa: BLE001 - the worker must survive anything
                if self._stop.is_set():
                    return  # publishers may already be gone during shutdown
                self._count_error(f'{type(exc).__name__} while publishing: {exc}')

    def _decode(self, frame: CameraFrame) -> np.ndarray:
        if isinstance(frame.check, pixels.RawLayout):
            return pixels.raw_to_rgb(frame.check, frame.msg.data)
        data, header = frame.check
        return pixels.decode_compressed(data, frame.msg.format, header)

    def _plan_frame(self, frame: CameraFrame) -> None:
        t0 = time.monotonic()
        try:
            rgb = self._decode(frame)
        except pixels.InvalidImageError as exc:
            self._reject(exc.kind, str(exc))
            self._publish_no_plan(frame, None, f'undecodable image: {exc}')
            return
        decode_s = frame.check_s + time.monotonic() - t0
        planner = self._planner
        speed = {}  # plan()'s keyword: only for a planner that takes it
        if self._ego_speed:
            try:
                speed['speed'] = self._speed_at(frame)
            except PoseUnavailable as exc:
                problem = f'no vehicle speed from odometry on {self._odom_topic}: {exc}'
                with self._stats.lock:
                    self._stats.no_speed += 1
                    self._stats.last_invalid = problem
                self.get_logger().warning(f'frame not planned, empty Path published: {problem}',
                                          throttle_duration_sec=LOG_THROTTLE_S)
                self._publish_no_plan(frame, None, problem)
                return
        with self._stats.lock:
            self._stats.planned += 1  # handed to the planner, whatever comes back
        t_plan = time.monotonic()
        try:
            plan = planner.plan(rgb, **speed)
        except Exception as exc:  # noqa: BLE001 - a planner failure must not stop the node
            self._count_error(f'planner raised {type(exc).__name__}: {exc}')
            self._publish_no_plan(frame, None, f'planner error: {type(exc).__name__}: {exc}')
            return
        planner_s = time.monotonic() - t_plan
        if not isinstance(plan, Plan):
            self._count_error(f'planner returned {type(plan).__name__}, not a Plan')
            self._publish_no_plan(frame, None, f'planner returned {type(plan).__name__}')
            return
        problem = messages.check_plan(plan, self._num_waypoints)
        counter = 'invalid'
        transform = None
        if problem is None and self._output_frame:
            try:
                transform = self._pose_source.transform_at(
                    messages.stamp_ns(frame.stamp), float(self._params['odom_timeout_s']))
            except PoseUnavailable as exc:
                problem, counter = f'no vehicle pose in {self._output_frame}: {exc}', 'no_pose'
        max_age = float(self._params['max_plan_age_s'])
        if problem is None and max_age > 0:
            age = (self.get_clock().now().nanoseconds - messages.stamp_ns(frame.stamp)) / 1e9
            if age > max_age:
                problem = (f'plan is {age:.3f} s old at publication (max_plan_age_s '
                           f'{max_age:g})')
                counter = 'too_old'
        if problem is None:
            self._publish_plan(frame, plan, transform)
        else:
            with self._stats.lock:
                setattr(self._stats, counter, getattr(self._stats, counter) + 1)
                self._stats.last_invalid = problem
            self.get_logger().warning(f'no valid plan, empty Path published: {problem}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
            self._publish_no_plan(frame, plan, problem)
        done = time.monotonic()
        timings = plan.timings or {}
        with self._stats.lock:
            self._stats.recent.append((
                done, decode_s, float(timings.get('preprocess_s', math.nan)),
                float(timings.get('generate_s', math.nan)),
                float(timings.get('total_s', planner_s)), done - frame.received,
                float(timings.get('vision_s', math.nan)),
                float(timings.get('prefill_s', math.nan)),
                float(timings.get('decode_s', math.nan))))
        if self._params['debug_image']:
            self._publish_debug(frame, rgb, plan if problem is None else None)

    def _count_error(self, text: str) -> None:
        with self._stats.lock:
            self._stats.errors += 1
            self._stats.last_error = text
        self.get_logger().error(text, throttle_duration_sec=LOG_THROTTLE_S)
