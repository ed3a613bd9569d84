"""The planner node as real processes over loopback-only DDS (DESIGN.md sections 2 and 8).

camera process (test/helpers/camera.py, or the fuzzer test/helpers/fuzz.py) -> node process ->
recorder process (test/helpers/recorder.py). The node runs with the scripted planner double
(test/helpers/scripted_node.py spins the real PlannerNode exactly as ``planner_node`` does)
where a test needs controlled timing or outcomes, and as the real console entry point where
model loading is the subject. All children get ``ros_env`` (same random domain, localhost
discovery, shared-memory transport). Exit times get a generous bound here (a loaded 2-core
machine); benchmarks/bench_shutdown.py measures them.
"""
import signal
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import yaml

from helpers.procs import Processes, read_jsonl
from helpers.scripted_planner import ScriptedPlanner, fixed_waypoints, start_time
from offroad_vla_planner.trajectory import model_to_ros

HELPERS = Path(__file__).resolve().parent / 'helpers'
PY = sys.executable
GOOD_KINDS = ('good', 'good2', 'good3')
DT = 0.5  # the scripted planner's waypoint spacing (the default)
EXIT_LIMIT_S = 10.0  # generous: a loaded 2-core machine; bench_shutdown.py measures the 2 s
T_ODOM_NS = 1_700_000_000_000_000_000  # odometry stamps of the in-process tests


class SpeedRecordingPlanner(ScriptedPlanner):
    """A planner trained with the speed in its prompt (``ego_speed``): ``plan`` must get
    ``speed`` (a call without it raises TypeError); it keeps every speed and writes it into
    the description (``speed=<repr>``), so a test can read it from the node's outputs."""

    ego_speed = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.speeds = []

    def plan(self, image_rgb, speed):
        self.speeds.append(speed)
        plan = super().plan(image_rgb)
        plan.description += f' speed={speed!r}'
        return plan


def _speed_of(text):
    return float(text.rsplit('speed=', 1)[1].split()[0])


@pytest.fixture
def procs(tmp_path, ros_env, request):
    with Processes(tmp_path, ros_env) as group:
        yield group
    report = getattr(request.node, 'report_call', None)
    if report is not None and report.failed:
        # What the processes printed (CI keeps only the test output).
        for name, proc in group.procs.items():
            print(f'--- {name} (exit {proc.returncode}):\n{group.output(name)[-3000:]}')


def _node_cmd(*ros_params, delay=0.0, extra=()):
    cmd = [PY, str(HELPERS / 'scripted_node.py'), '--delay', str(delay), *extra, '--ros-args']
    for param in ros_params:
        cmd += ['-p', param]
    return cmd


def _records(path, topic):
    return [r for r in read_jsonl(path) if r['topic'] == topic]


def _diags(path, name=None):
    return [r for r in _records(path, 'diagnostics') if name is None or r['name'] == name]


def _last_diag(path, name=None):
    diags = _diags(path, name)
    return diags[-1]['values'] if diags else {}


def _valid(paths):
    return [p for p in paths if p['poses']]


def _start_pipeline(procs, tmp_path, node_cmd, recorder_args=()):
    """Node and recorder in parallel; returns once the recorder sees the node's Path topic."""
    rec = tmp_path / 'rec.jsonl'
    procs.start('node', node_cmd)
    procs.start('recorder', [PY, str(HELPERS / 'recorder.py'), '--out', str(rec),
                             *recorder_args])
    procs.wait_until(lambda: _records(rec, 'ready'), 60, 'the recorder to discover the node')
    return rec


def _run_camera(procs, tmp_path, rec, *args, timeout=60, name='camera'):
    """Run the camera to the end; it starts publishing only once the node's diagnostics show
    its publisher matched (discovery is not symmetric: the camera may see the node's
    subscription before the node accepts the camera's samples)."""
    sent, gate = tmp_path / f'{name}_sent.jsonl', tmp_path / f'{name}.go'
    cam = procs.start(name, [PY, str(HELPERS / 'camera.py'), '--log', str(sent),
                             '--start-file', str(gate), *args])
    procs.wait_until(lambda: _last_diag(rec).get('input_publishers') == '1', 60,
                     'the node to match the camera')
    gate.touch()
    code = cam.wait(timeout)
    assert code == 0, procs.output(name)
    return read_jsonl(sent)


def _assert_stops(procs, sig, name='node', limit=EXIT_LIMIT_S):
    assert procs.procs[name].poll() is None, 'node died early:\n' + procs.output(name)
    code, seconds = procs.stop(name, sig, timeout=limit + 5)
    assert code == 0, f'exit code {code} after {sig.name}:\n{procs.output(name)}'
    assert seconds < limit, f'{sig.name} took {seconds:.2f} s'
    return seconds


# ---------------------------------------------------------------------------- in-process

def test_declared_defaults_match_the_parameters_file(repo_root):
    from offroad_vla_planner.node_parameters import PARAMETER_DEFAULTS, PARAMETER_DESCRIPTIONS

    config = yaml.safe_load((repo_root / 'config' / 'planner.yaml').read_text())
    # '/**': the file applies whatever the node's name and namespace.
    assert list(config) == ['/**']
    assert config['/**']['ros__parameters'] == PARAMETER_DEFAULTS
    assert set(PARAMETER_DESCRIPTIONS) == set(PARAMETER_DEFAULTS)
    assert PARAMETER_DEFAULTS['model'] == 'Qwen/Qwen3-VL-2B-Instruct'
    assert PARAMETER_DEFAULTS['frame_id'] == 'base_link'
    # Relative topics follow the node's namespace; /diagnostics stays absolute.
    topics = {k: v for k, v in PARAMETER_DEFAULTS.items() if k.endswith('_topic')}
    assert topics.pop('diagnostics_topic') == '/diagnostics'
    assert topics and not any(v.startswith('/') for v in topics.values()), topics


def _context():
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    return context


def test_parameters_have_ranges_read_only_flags_and_take_ints_for_floats():
    import rclpy
    from rclpy.parameter import Parameter

    from helpers.scripted_planner import ScriptedPlanner
    from offroad_vla_planner.node_lifecycle import LifecyclePlannerNode
    from offroad_vla_planner.planner_node import PlannerNode

    context = _context()
    try:
        with pytest.raises(ValueError, match=r"invalid parameter: mode must be one of .*'fly'"):
            PlannerNode(planner=ScriptedPlanner(), context=context,
                        parameter_overrides=[Parameter('mode', value='fly')])
        # One clear message for a value out of range or of the wrong type.
        with pytest.raises(ValueError, match=r'^invalid parameter: num_waypoints must be in '
                                             r'0\.\.64 \(0 = from the adapter\), got 100$'):
            PlannerNode(planner=ScriptedPlanner(), context=context, node_name='p1',
                        parameter_overrides=[Parameter('num_waypoints', value=100)])
        with pytest.raises(ValueError, match='compressed must be of type bool, got integer 3'):
            PlannerNode(planner=ScriptedPlanner(), context=context, node_name='p2',
                        parameter_overrides=[Parameter('compressed', value=3)])
        # Integers where floats are meant: -p min_period_s:=1, camera_xyz: [0, 0, 2].
        node = PlannerNode(planner=ScriptedPlanner(), context=context, cli_args=[
            '--ros-args', '-p', 'min_period_s:=1', '-p', 'camera_xyz:=[0, 0, 2]'])
        try:
            assert node.get_parameter('min_period_s').value == 1.0
            assert node.get_parameter('min_period_s').type_ == Parameter.Type.DOUBLE
            assert node.get_parameter('camera_xyz').value == [0.0, 0.0, 2.0]

            def set_one(name, value):
                return node.set_parameters([Parameter(name, value=value)])[0]

            # Start-up parameters are read_only (rclpy refuses them itself).
            result = set_one('model', '/other/model')
            assert not result.successful and 'read-only' in result.reason
            assert node.get_parameter('model').value == 'Qwen/Qwen3-VL-2B-Instruct'
            describe = {d.name: d for d in node.describe_parameters(list(node._params))}
            assert describe['model'].read_only and not describe['frame_id'].read_only
            # Ranges leave room for the adapter-contract defaults ("unset").
            (ints,) = describe['num_waypoints'].integer_range
            assert (ints.from_value, ints.to_value) == (0, 64)
            (ints,) = describe['decimals'].integer_range
            assert (ints.from_value, ints.to_value) == (-1, 6)
            assert describe['image_max_pixels'].integer_range[0].from_value == 0
            (floats,) = describe['min_period_s'].floating_point_range
            assert (floats.from_value, floats.to_value) == (0.0, 3600.0)
            # Run-time parameters: validated, ints taken for floats, applied after the set.
            result = set_one('min_period_s', -1.0)
            assert not result.successful and 'out of range' in result.reason.lower()
            assert not set_one('frame_id', '').successful
            assert not set_one('camera_xyz', [1.0, 2.0]).successful
            assert set_one('frame_id', 'vehicle').successful
            assert node._params['frame_id'] == 'vehicle'
            assert set_one('min_period_s', 2).successful
            assert node._params['min_period_s'] == 2.0
            assert set_one('camera_rpy', [0, 1, 0]).successful
            assert node._params['camera_rpy'] == [0.0, 1.0, 0.0]
        finally:
            node.destroy_node()
        # Lifecycle mode: load and wiring parameters change while unconfigured (the next
        # configure reads them) and are refused once configured.
        managed = LifecyclePlannerNode(planner=ScriptedPlanner(), node_name='managed',
                                       context=context)
        try:
            assert not managed.describe_parameter('model').read_only
            ok = managed.set_parameters([Parameter('num_waypoints', value=8)])[0]
            assert ok.successful, ok.reason
            managed.trigger_configure()
            assert managed._state_machine.current_state[1] == 'inactive'
            refused = managed.set_parameters([Parameter('num_waypoints', value=6)])[0]
            assert not refused.successful and 'cleanup first' in refused.reason
            managed.trigger_cleanup()
            assert managed.set_parameters([Parameter('num_waypoints', value=6)])[0].successful
        finally:
            managed.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_latest_slot_keeps_only_the_newest_item():
    from offroad_vla_planner.node_state import LatestSlot

    slot = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.take(0.0) == 3 and slot.dropped == 2
    t0 = time.monotonic()
    assert slot.take(0.05) is None and time.monotonic() - t0 >= 0.04
    slot.close()
    t0 = time.monotonic()
    assert slot.take(5.0) is None and time.monotonic() - t0 < 1.0


def test_worker_starts_with_the_node_whatever_spins_it():
    """No start() call, no run(): a node spun by any executor (rclpy.spin) plans."""
    import rclpy

    from helpers.scripted_planner import ScriptedPlanner
    from offroad_vla_planner.messages import rgb_to_image
    from offroad_vla_planner.planner_node import PlannerNode

    context = _context()
    node = PlannerNode(planner=ScriptedPlanner(), context=context)
    try:
        msg = rgb_to_image(np.full((8, 8, 3), 40, np.uint8))
        msg.header.stamp.sec = 1700000000
        node._on_image(msg, {'publication_sequence_number': 1})
        deadline = time.monotonic() + 5.0
        while node.diagnostic_values()['paths_published'] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        values = node.diagnostic_values()
        assert values['paths_published'] == 1 and values['state'] == 'active', values
        # A zero stamp is refused and counted (no Path could be placed in time).
        msg.header.stamp.sec = 0
        node._on_image(msg, {'publication_sequence_number': 2})
        assert node.diagnostic_values()['rejected_zero_stamp'] == 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_min_period_limits_plan_starts_and_the_rest_is_dropped():
    """In-process, no DDS peers: frames are handed to the camera callback directly."""
    import rclpy
    from rclpy.parameter import Parameter

    from helpers.scripted_planner import ScriptedPlanner
    from offroad_vla_planner.messages import rgb_to_image
    from offroad_vla_planner.planner_node import PlannerNode

    context = _context()
    node = PlannerNode(planner=ScriptedPlanner(), context=context,
                       parameter_overrides=[Parameter('min_period_s', value=0.2)])
    try:
        msg = rgb_to_image(np.full((8, 8, 3), 40, np.uint8))
        msg.header.stamp.sec = 1700000000
        t0 = time.monotonic()
        sent = 0
        while time.monotonic() - t0 < 1.0:
            sent += 1
            node._on_image(msg, {'publication_sequence_number': sent})
            time.sleep(0.01)
        time.sleep(0.05)
        values = node.diagnostic_values()
        # Plan starts at t = 0, 0.2, ..., 1.0 at most; every other frame was dropped.
        assert 3 <= values['frames_planned'] <= 6, values  # 3: a stall of the loop above
        assert values['frames_received'] == sent
        assert values['frames_dropped_waiting'] >= sent - values['frames_planned'] - 1
        assert values['frames_dropped_transport'] == 0
        assert values['paths_published'] == values['frames_planned']
        assert node.stop()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _drive_samples(count=60, seed=0):
    """Stamps (ns, jittered ~50 Hz) and positions of an accelerating, curving drive."""
    rng = np.random.default_rng(seed)
    ns = T_ODOM_NS + np.cumsum(rng.integers(12_000_000, 28_000_000, count))
    t = (ns - T_ODOM_NS) / 1e9
    return ns, np.stack([3.0 * t + 0.8 * t ** 2, np.sin(2.0 * t), 0.1 * t], axis=1)


def test_odometry_speed_at_is_window_speeds_of_the_buffered_samples():
    """Pure (no ROS): the node's speed is the training records' (poses.window_speeds) on the
    same samples, waits for odometry after the window and says why it has none."""
    import threading

    from offroad_vla_planner.poses import (SPEED_HALF_WINDOW_S, OdometryBuffer,
                                           PoseUnavailable, window_speeds)

    ns, xyz = _drive_samples()
    buffer = OdometryBuffer(max_gap_s=0.1)
    with pytest.raises(PoseUnavailable, match='^no odometry received yet$'):
        buffer.speed_at(int(ns[10]))
    for stamp, p in zip(ns, xyz):
        buffer.add(int(stamp), p, (0.0, 0.0, 0.0, 1.0))
    t = (ns - T_ODOM_NS) / 1e9
    half = int(SPEED_HALF_WINDOW_S * 1e9)
    # At samples, between them, at the very first (one-sided window, as window_speeds clips)
    # and with the window's end exactly on the newest sample.
    queries = [int(ns[0]), int(ns[0]) + 30_000_000, int(ns[20]), int(ns[20]) + 7_654_321,
               int(ns[40]) - 1, int(ns[-1]) - half]
    for query in queries:
        expected = window_speeds(t, xyz, [(query - T_ODOM_NS) / 1e9])[0]
        assert buffer.speed_at(query) == pytest.approx(expected, rel=1e-12, abs=1e-12), query
    # Not yet: no sample 0.1 s after the stamp (after waiting timeout_s for one).
    t0 = time.monotonic()
    with pytest.raises(PoseUnavailable, match=r'^no odometry 0\.1 s after the image stamp '
                                              r'within 0\.05 s \(newest sample \+0\.050 s'):
        buffer.speed_at(int(ns[-1]) - 50_000_000, timeout_s=0.05)
    assert time.monotonic() - t0 >= 0.045
    with pytest.raises(PoseUnavailable, match='older than the oldest odometry kept'):
        buffer.speed_at(int(ns[0]) - 1)
    # ... and the sample that arrives while it waits is used.
    later = int(ns[-1]) + 20_000_000
    adder = threading.Timer(0.05, buffer.add, (later, xyz[-1] + (0.06, 0.0, 0.0),
                                               (0.0, 0.0, 0.0, 1.0)))
    adder.start()
    stamp = int(ns[-1]) - 90_000_000
    speed = buffer.speed_at(stamp, timeout_s=5.0)
    adder.join()
    expected = window_speeds(np.append(t, (later - T_ODOM_NS) / 1e9),
                             np.vstack([xyz, xyz[-1] + (0.06, 0.0, 0.0)]),
                             [(stamp - T_ODOM_NS) / 1e9])[0]
    assert speed == pytest.approx(expected, rel=1e-12)
    # A gap wider than max_gap_s around either end of the window.
    gappy = OdometryBuffer(max_gap_s=0.1)
    for k in (0, 1, 2, 3, 10, 11, 12, 19, 20):  # samples every 20 ms, two 140 ms gaps
        gappy.add(T_ODOM_NS + k * 20_000_000, (0.06 * k, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    assert gappy.speed_at(T_ODOM_NS + 11 * 20_000_000 - 100_000_000) == pytest.approx(3.0)
    with pytest.raises(PoseUnavailable, match=r'gap of 0\.140 s around the end of the speed '
                                              r'window \(\+0\.100 s'):
        gappy.speed_at(T_ODOM_NS + 2 * 20_000_000)
    with pytest.raises(PoseUnavailable, match=r'gap of 0\.140 s around the start'):
        gappy.speed_at(T_ODOM_NS + 12 * 20_000_000 + 5_000_000)


def _odometry(stamp_ns, x, frame_id='odom', child='base_link'):
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = frame_id, child
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.pose.pose.position.x = float(x)
    msg.pose.pose.orientation.w = 1.0
    return msg


def test_only_an_ego_speed_planner_gets_a_speed_and_needs_odometry():
    """In-process: a planner without ego_speed is called plan(rgb) (ScriptedPlanner takes no
    speed) with no odometry subscribed; an ego_speed one gets the speed of the odometry on
    odom_topic, in any fixed frame while output_frame is unset (the child must be frame_id)."""
    import rclpy

    from offroad_vla_planner.messages import rgb_to_image
    from offroad_vla_planner.planner_node import PlannerNode

    context = _context()
    plain = PlannerNode(planner=ScriptedPlanner(), context=context, node_name='plain')
    speedy = SpeedRecordingPlanner()
    node = PlannerNode(planner=speedy, context=context, node_name='speedy')
    try:
        msg = rgb_to_image(np.full((8, 8, 3), 40, np.uint8))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(T_ODOM_NS + 500_000_000,
                                                                1_000_000_000)
        assert plain._io.odom is None and plain._pose_source is None
        plain._on_image(msg, {'publication_sequence_number': 1})
        assert node._io.odom is not None and node._io.odom.topic_name == '/odom'
        for k in range(50):  # 3 m/s along x in 'map', 20 ms apart
            node._on_odometry(_odometry(T_ODOM_NS + k * 20_000_000, 0.06 * k, frame_id='map'))
        node._on_odometry(_odometry(T_ODOM_NS + 990_000_000, 99.0, child='camera'))
        node._on_image(msg, {'publication_sequence_number': 1})
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (
                plain.diagnostic_values()['paths_published'] and speedy.speeds):
            time.sleep(0.01)
        values = plain.diagnostic_values()
        assert values['paths_published'] == 1 and values['planner_errors'] == 0, values
        assert values['odometry_publishers'] == 0 and values['frames_without_speed'] == 0
        assert speedy.speeds == [3.0]
        values = node.diagnostic_values()
        assert values['odometry_rejected'] == 1 and values['frames_planned'] == 1, values
    finally:
        plain.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_launch_file_has_namespace_remappings_sim_time_and_the_parameters_file(repo_root):
    """ROS 2 launch is not installable as wheels here, so check the file's structure."""
    import ast

    source = (repo_root / 'launch' / 'planner.launch.py').read_text()
    tree = ast.parse(source)
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert {'planner_node', 'planner_lifecycle_node', 'planner.yaml', 'config',
            'offroad_vla_planner'} <= strings
    # Launch arguments: the parameters file, namespace, remappings, use_sim_time, lifecycle.
    declared = {n.args[0].value for n in ast.walk(tree) if isinstance(n, ast.Call)
                and getattr(n.func, 'id', '') == 'DeclareLaunchArgument'
                and n.args and isinstance(n.args[0], ast.Constant)}
    assert {'params_file', 'namespace', 'remappings', 'use_sim_time', 'lifecycle'} <= declared
    node_calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
                  and getattr(n.func, 'id', '') in ('Node', 'LifecycleNode')]
    assert node_calls
    for call in node_calls:
        keywords = {k.arg for k in call.keywords}
        assert {'namespace', 'remappings', 'parameters', 'executable', 'name'} <= keywords
    from offroad_vla_planner.node_parameters import PARAMETER_DEFAULTS

    overridable = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                       and n.targets[0].id == 'OVERRIDABLE')
    assert {e.value for e in overridable.elts} <= set(PARAMETER_DEFAULTS)
    # The remappings argument's parser, run on its own.
    module = ast.Module(body=[n for n in tree.body if isinstance(n, ast.FunctionDef)
                              and n.name == 'parse_remappings'], type_ignores=[])
    scope = {}
    exec(compile(module, 'planner.launch.py', 'exec'), scope)
    assert scope['parse_remappings']('camera/image_raw:=/front/image;odom:=/robot/odom ') == [
        ('camera/image_raw', '/front/image'), ('odom', '/robot/odom')]
    assert scope['parse_remappings']('') == []
    with pytest.raises(ValueError, match='from:=to'):
        scope['parse_remappings']('camera/image_raw')


# ---------------------------------------------------------------------------- processes

RAW_SEQUENCE = ['good', 'bad_encoding', 'good2', 'bad_step', 'raise', 'short_data', 'good3',
                'invalid', 'long_data', 'wrong_count', 'empty', 'zero_stamp']


def _wait_settled(rec, sent, timeout=10.0):
    """Diagnostics once every sent frame is accounted for and handled (or at ``timeout``)."""
    def settled(d):
        received = int(d.get('frames_received', -1))
        return (received + int(d.get('frames_dropped_transport', 0)) == len(sent)
                and int(d.get('frames_planned', 0)) + int(d.get('inputs_rejected', 0))
                + int(d.get('frames_dropped_waiting', 0)) == received)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not settled(_last_diag(rec)):
        time.sleep(0.1)
    diag = _last_diag(rec)
    assert diag, 'no diagnostics received'
    return diag


def _lost_before_node(diag, sent):
    """How many frames never reached the planner.

    Depth-1 best-effort (sensor) QoS lets DDS overwrite a frame the executor has not taken
    yet when the machine is overloaded; the node counts those from the publisher's sequence
    numbers. The planner double is instant, but a stalled machine can still hold one plan
    past the next frame, which then replaces the waiting one (``frames_dropped_waiting``).
    The exact per-kind checks then allow for that many (normally none).
    """
    received = int(diag['frames_received'])
    transport = int(diag['frames_dropped_transport'])
    waiting = int(diag['frames_dropped_waiting'])
    # Only a lost last frame leaves no gap behind.
    assert len(sent) - 1 <= received + transport <= len(sent), diag
    lost = len(sent) - received + waiting
    assert lost <= 3, f'{lost} of {len(sent)} frames never reached the planner: {diag}'
    assert (int(diag['frames_planned']) + int(diag['inputs_rejected']) + waiting
            == received), diag
    return lost


def _about(value, expected, lost):
    """``value`` (a diagnostics string) equals ``expected`` less at most ``lost`` frames."""
    return expected - lost <= int(value) <= expected


def _check_paths(paths, sent, frame_id, lost=0):
    """Every good frame that reached the node has exactly one Path, with its stamp, 8 REP-103
    poses each stamped with its own time, z kept."""
    good_stamps = np.array(sorted(s['stamp'] for s in sent if s['kind'] in GOOD_KINDS))
    got_stamps = sorted(p['stamp'] for p in paths)
    assert len(good_stamps) - lost <= len(got_stamps) <= len(good_stamps)
    assert len(set(got_stamps)) == len(got_stamps)
    for stamp in got_stamps:
        assert np.min(np.abs(good_stamps - stamp)) < 2e-6, stamp
    expected = model_to_ros(fixed_waypoints(8))
    for path in paths:
        assert path['frame_id'] == frame_id and path['pose_frames'] == [frame_id]
        np.testing.assert_allclose(path['pose_stamps'],
                                   path['stamp'] + DT * np.arange(1, 9), atol=2e-9)
        poses = np.asarray(path['poses'])
        assert poses.shape == (8, 7)
        np.testing.assert_allclose(poses[:, :3], expected, atol=1e-9)
        assert np.all(np.diff(poses[:, 2]) > 0)  # the climb is carried through
        np.testing.assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-9)


@pytest.mark.ros
@pytest.mark.slow
def test_raw_images_good_and_malformed(procs, tmp_path):
    rec = _start_pipeline(procs, tmp_path, _node_cmd('image_topic:=/test/cam'))
    sent = _run_camera(procs, tmp_path, rec, '--topic', '/test/cam', '--rate', '12',
                       '--count', str(3 * len(RAW_SEQUENCE)),
                       '--sequence', ','.join(RAW_SEQUENCE))
    kinds = [s['kind'] for s in sent]
    n_bad = sum(k not in GOOD_KINDS + ('raise', 'invalid', 'wrong_count') for k in kinds)
    diag = _wait_settled(rec, sent)
    lost = _lost_before_node(diag, sent)
    assert _about(diag['inputs_rejected'], n_bad, lost), diag
    assert _about(diag['rejected_zero_stamp'], kinds.count('zero_stamp'), lost), diag
    assert _about(diag['rejected_encoding'], kinds.count('bad_encoding'), lost), diag
    assert _about(diag['frames_planned'], len(sent) - n_bad, lost), diag
    assert _about(diag['planner_errors'], kinds.count('raise'), lost), diag
    n_invalid = kinds.count('invalid') + kinds.count('wrong_count')
    assert _about(diag['invalid_trajectories'], n_invalid, lost), diag
    assert _about(diag['paths_published'], sum(k in GOOD_KINDS for k in kinds), lost), diag
    assert int(diag['frames_planned']) == sum(int(diag[k]) for k in (
        'planner_errors', 'invalid_trajectories', 'paths_published'))
    assert diag['input_topic'] == '/test/cam'
    for key in ('latency_total_ms', 'latency_node_ms', 'latency_decode_ms', 'plan_rate_hz'):
        assert float(diag[key]) >= 0.0
    all_paths = _records(rec, 'path')
    paths = _valid(all_paths)
    assert len(paths) == int(diag['paths_published'])
    _check_paths(paths, sent, 'base_link', lost)
    # "No plan": an empty Path with the image's stamp for every planned frame without one.
    empty = [p for p in all_paths if not p['poses']]
    assert len(empty) == int(diag['planner_errors']) + int(diag['invalid_trajectories'])
    stamps = {s['stamp'] for s in sent}
    assert all(min(abs(p['stamp'] - s) for s in stamps) < 2e-6 for p in empty)

    texts = [r['data'] for r in _records(rec, 'reasoning')]
    invalid = [t for t in texts if t.startswith('[no valid trajectory: ')]
    assert len(texts) == int(diag['frames_planned'])
    assert len(invalid) == int(diag['invalid_trajectories']) + int(diag['planner_errors'])
    assert _about(sum('no <trajectory>' in t for t in invalid), kinds.count('invalid'), lost)
    assert _about(sum('has 3 waypoints, expected 8' in t for t in invalid),
                  kinds.count('wrong_count'), lost)
    assert _about(sum('planner error: RuntimeError' in t for t in invalid),
                  kinds.count('raise'), lost)
    assert all(t.startswith('scripted plan start=') for t in texts if t not in invalid)
    # Markers: the path line strip (coloured by elevation) and the description, stamped.
    markers = _records(rec, 'markers')
    assert len(markers) == len(texts)
    drawn = [m for m in markers if m['markers'][0]['action'] == 0]
    assert len(drawn) == len(paths)
    for m in drawn:
        line, label = m['markers']
        assert line['ns'] == 'planner_path' and line['type'] == 4  # LINE_STRIP
        assert len(line['points']) == 9 and len(line['colors']) == 9  # vehicle + waypoints
        reds = [c[0] for c in line['colors']]
        assert reds[0] == 0.0 and reds == sorted(reds)  # climbing: greener to redder
        assert label['type'] == 9 and label['text'].startswith('scripted plan start=')
        assert line['stamp'] in [p['stamp'] for p in paths]
    log = procs.output('node')
    assert 'unsupported encoding' in log and 'planner raised RuntimeError' in log
    _assert_stops(procs, signal.SIGTERM)


COMPRESSED_SEQUENCE = ['good', 'not_image', 'good2', 'truncated_jpeg', 'good3', 'corrupt_jpeg',
                       'invalid', 'empty']


@pytest.mark.ros
@pytest.mark.slow
def test_compressed_images_with_debug_view(procs, tmp_path):
    rec = _start_pipeline(
        procs, tmp_path,
        _node_cmd('compressed:=true', 'frame_id:=vehicle', 'debug_image:=true',
                  'camera_info_topic:=/camera/camera_info'),
        recorder_args=('--debug-topic', '/planner/debug_image'))
    sent = _run_camera(procs, tmp_path, rec, '--compressed',
                       '--topic', '/camera/image_raw/compressed',
                       '--camera-info', '/camera/camera_info', '--rate', '12',
                       '--count', str(2 * len(COMPRESSED_SEQUENCE)),
                       '--sequence', ','.join(COMPRESSED_SEQUENCE))
    kinds = [s['kind'] for s in sent]
    n_planned = sum(k in GOOD_KINDS + ('invalid',) for k in kinds)
    diag = _wait_settled(rec, sent)
    lost = _lost_before_node(diag, sent)
    assert _about(diag['frames_planned'], n_planned, lost), diag
    assert _about(diag['inputs_rejected'], len(sent) - n_planned, lost), diag
    assert diag['input_topic'] == '/camera/image_raw/compressed'
    paths = _valid(_records(rec, 'path'))
    _check_paths(paths, sent, 'vehicle', lost)
    debug = _records(rec, 'debug')
    # One debug frame per plan; valid plans get the path drawn (the frames are flat grey).
    assert len(debug) == int(diag['frames_planned'])
    drawn = [d for d in debug if d['changed_pixels'] > 0]
    assert len(drawn) == len(paths)
    assert all((d['width'], d['height'], d['encoding']) == (64, 48, 'rgb8') for d in debug)
    log = procs.output('node')
    assert 'neither JPEG nor PNG' in log or 'truncated' in log or 'could not decode' in log
    _assert_stops(procs, signal.SIGINT)


@pytest.mark.ros
@pytest.mark.slow
def test_fast_camera_slow_planner_plans_freshest_frame_with_flat_memory(procs, tmp_path):
    """30 Hz camera, 0.25 s planner, 30 s of 320x240 frames (the issue asks for a minute;
    30 s keeps the suite in budget and still shows a leak: one leaked frame per camera
    message would add ~7 MB/s). 320x240 stays below Fast DDS's default 512 KB shared-memory
    segment, beyond which best-effort samples are lost at random (rmw_fastrtps#739)."""
    delay, duration = 0.25, 30.0
    rec = _start_pipeline(procs, tmp_path, _node_cmd(delay=delay))
    node = psutil.Process(procs.procs['node'].pid)
    sent = tmp_path / 'sent.jsonl'
    cam = procs.start('camera', [PY, str(HELPERS / 'camera.py'), '--log', str(sent),
                                 '--rate', '30', '--duration', str(duration),
                                 '--width', '320', '--height', '240'])
    procs.wait_until(lambda: read_jsonl(sent), 30, 'the first frame')
    t_first = time.monotonic()
    rss = []  # (seconds since the first frame, MB)
    while cam.poll() is None:
        rss.append((time.monotonic() - t_first, node.memory_info().rss / 2 ** 20))
        time.sleep(0.5)
    assert cam.returncode == 0, procs.output('camera')
    frames = read_jsonl(sent)
    t_camera_done = time.time()
    # A diagnostics report taken after the last frame and the last plan in flight.
    procs.wait_until(lambda: any(r['t'] > t_camera_done + 2 * delay + 0.1
                                 for r in _records(rec, 'diagnostics')),
                     10, 'diagnostics after the last frame')
    paths, texts = _records(rec, 'path'), _records(rec, 'reasoning')
    # All plans are valid, so Path i and String i come from the same plan.
    assert len(paths) == len(texts) == len(_valid(paths))
    assert len(paths) >= 0.6 * duration / delay
    ages = [start_time(t['data']) - p['stamp'] for p, t in zip(paths, texts)]
    assert min(ages) >= 0.0
    # Freshness: the planned frame was hardly ever older than about one planning period when
    # planning started (a queue would make ages grow towards the whole run: a queue of ten
    # frames ages them by 2.5 s). The margins are transport and scheduling jitter on a loaded
    # 2-core machine: one run measured a 0.32 s age, and CI stalls processes for ~0.35 s.
    summary = (f'ages: max {max(ages):.3f} s, 90th percentile '
               f'{np.percentile(ages, 90):.3f}, median {statistics.median(ages):.3f}')
    assert max(ages) < 4 * delay, summary
    assert np.percentile(ages, 90) < 2 * delay, summary
    assert statistics.median(ages) < 0.1, summary
    stamps = [p['stamp'] for p in paths]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)

    diags = [d['values'] for d in _records(rec, 'diagnostics')]
    dropped = [int(d['frames_dropped']) for d in diags]
    assert dropped == sorted(dropped) and dropped[-1] > dropped[len(dropped) // 3] > 0
    final = diags[-1]
    received, planned = int(final['frames_received']), int(final['frames_planned'])
    waiting = int(final['frames_dropped_waiting'])
    transport = int(final['frames_dropped_transport'])
    assert waiting + transport == dropped[-1]
    # Every frame the camera sent was planned or counted as dropped. Frames lost at the very
    # end leave no gap behind, and at the start the node counts no gaps until its graph shows
    # one camera publishing (sequence numbers are per publisher): CI once missed 5 of 900
    # there, so about 1 % may go uncounted.
    assert len(frames) - 10 <= received + transport <= len(frames)
    assert received == planned + waiting + int(final['inputs_rejected'])
    assert received >= 0.7 * len(frames)
    assert planned == len(paths)

    early = [mb for t, mb in rss if 5.0 <= t <= 10.0]
    late = [mb for t, mb in rss if t >= duration - 5.0]
    assert early and late
    growth = statistics.median(late) - statistics.median(early)
    assert growth < 15.0, f'RSS grew {growth:.1f} MB: {rss}'
    _assert_stops(procs, signal.SIGTERM)


@pytest.mark.ros
@pytest.mark.slow
def test_start_up_failures_exit_non_zero_with_one_message(procs, tmp_path):
    missing = str(tmp_path / 'no_such_model')
    procs.start('model', [PY, '-m', 'offroad_vla_planner.node_entry', '--ros-args',
                          '-p', f'model:={missing}'])
    procs.start('range', _node_cmd('num_waypoints:=100'))
    procs.start('type', _node_cmd('compressed:=3'))
    procs.start('topic', _node_cmd('path_topic:=bad topic'))
    for name, expected in (
            ('model', f"cannot load model '{missing}'"),
            ('range', 'invalid parameter: num_waypoints must be in 0..64 (0 = from the '
                      'adapter), got 100'),
            ('type', 'invalid parameter: compressed must be of type bool, got integer 3'),
            ('topic', "invalid parameter path_topic ('bad topic'): Invalid topic name")):
        code = procs.procs[name].wait(90)
        out = procs.output(name)
        assert code == 1, out
        assert expected in out
        assert 'Traceback' not in out
        assert sum(expected in line for line in out.splitlines()) == 1


# ---------------------------------------------------------------------------- hostile input

def _fuzz_expectations(sent, stream):
    counts = {}
    for s in sent:
        if s['stream'] == stream:
            counts[s['expect']] = counts.get(s['expect'], 0) + 1
    return counts


@pytest.mark.ros
@pytest.mark.slow
def test_fuzzed_hostile_messages_are_counted_by_kind_and_good_frames_planned(procs, tmp_path):
    """A few hundred malformed or hostile messages of every kind (test/helpers/fuzz.py)
    interleaved with good frames, into a raw-Image node and a CompressedImage node."""
    from helpers.fuzz import COMPRESSED_KINDS, RAW_KINDS

    count = 300  # per stream: 150 good, 150 hostile (every kind many times)
    TRAILING = 10  # best-effort messages at the end of a stream may be lost without a trace
    recs = {}
    for stream, compressed in (('raw', False), ('compressed', True)):
        procs.start(f'node_{stream}', _node_cmd(
            f'image_topic:=/fuzz/{stream}/image', f'compressed:={str(compressed).lower()}',
            f'path_topic:=/fuzz/{stream}/path', f'reasoning_topic:=/fuzz/{stream}/reasoning',
            f'marker_topic:=/fuzz/{stream}/markers',
            f'diagnostics_topic:=/fuzz/{stream}/diagnostics', 'diagnostics_period_s:=0.5'))
        recs[stream] = tmp_path / f'rec_{stream}.jsonl'
        procs.start(f'recorder_{stream}', [
            PY, str(HELPERS / 'recorder.py'), '--out', str(recs[stream]),
            '--path-topic', f'/fuzz/{stream}/path',
            '--reasoning-topic', f'/fuzz/{stream}/reasoning',
            '--marker-topic', f'/fuzz/{stream}/markers',
            '--diagnostics-topic', f'/fuzz/{stream}/diagnostics'])
    for stream in recs:
        procs.wait_until(lambda: _last_diag(recs[stream]).get('state') == 'active', 60,
                         f'the {stream} node')
    sent_log, gate = tmp_path / 'fuzz.jsonl', tmp_path / 'fuzz.go'
    fuzz = procs.start('fuzz', [
        PY, str(HELPERS / 'fuzz.py'), '--raw-topic', '/fuzz/raw/image',
        '--compressed-topic', '/fuzz/compressed/image/compressed', '--count', str(count),
        '--rate', '40', '--log', str(sent_log), '--start-file', str(gate)])
    for stream in recs:
        procs.wait_until(lambda: _last_diag(recs[stream]).get('input_publishers') == '1', 60,
                         f'the {stream} node to match the fuzzer')
    gate.touch()
    assert fuzz.wait(120) == 0, procs.output('fuzz')
    sent = read_jsonl(sent_log)
    assert len(sent) == 2 * count
    for stream, kinds in (('raw', RAW_KINDS), ('compressed', COMPRESSED_KINDS)):
        stream_sent = [s for s in sent if s['stream'] == stream]
        expect = _fuzz_expectations(sent, stream)
        assert set(expect) == {'planned'} | set(kinds.values()), expect

        # Settled: what arrived is all accounted for and nothing more has come for a second.
        # Trailing frames lost in transport leave no sequence gap, so up to TRAILING may be
        # missing (the bound asserted below); a stricter wait would only time out on such a
        # loss (seen: 6 of 300 under load).
        last_seen = {'received': None, 'since': time.monotonic()}

        def settled(d, n=len(stream_sent)):
            received = int(d.get('frames_received', -1))
            if received != last_seen['received']:
                last_seen.update(received=received, since=time.monotonic())
            return (received + int(d.get('frames_dropped_transport', 0)) >= n - TRAILING
                    and time.monotonic() - last_seen['since'] >= 1.0
                    and int(d.get('frames_planned', 0)) + int(d.get('inputs_rejected', 0))
                    + int(d.get('frames_dropped_waiting', 0)) == received)
        try:
            procs.wait_until(lambda: settled(_last_diag(recs[stream])), 20,
                             f'the {stream} node to account for every message')
        except AssertionError as exc:
            raise AssertionError(f'{exc}\nlast diagnostics: {_last_diag(recs[stream])}') from None
        diag = _last_diag(recs[stream])
        assert procs.procs[f'node_{stream}'].poll() is None, procs.output(f'node_{stream}')
        lost = len(stream_sent) - int(diag['frames_received'])
        waiting = int(diag['frames_dropped_waiting'])
        # Best-effort transport may lose a few messages on a loaded machine; the node must
        # account for each (a gap in the sequence numbers) but trailing ones, which leave none.
        transport = int(diag['frames_dropped_transport'])
        assert 0 <= lost - transport <= TRAILING and lost <= len(stream_sent) // 10, diag
        assert waiting <= 5, diag
        # Each kind counted exactly (less what never arrived or waited behind another).
        slack = lost + waiting
        for kind, n in expect.items():
            if kind == 'planned':
                continue
            got = int(diag[f'rejected_{kind}'])
            assert n - slack <= got <= n, (stream, kind, n, got, diag)
        assert sum(int(diag[f'rejected_{k}']) for k in set(kinds.values())) == int(
            diag['inputs_rejected']), diag
        assert diag['rejected_exception'] == '0', diag['last_rejection']
        # Every good frame that arrived while the worker was idle was planned.
        good = [s for s in stream_sent if s['expect'] == 'planned']
        paths = _valid(_records(recs[stream], 'path'))
        assert len(good) - slack <= len(paths) <= len(good), (len(good), len(paths), diag)
        good_stamps = np.array([s['stamp'] for s in good])
        assert all(np.min(np.abs(good_stamps - p['stamp'])) < 2e-6 for p in paths)
        assert int(diag['paths_published']) == len(paths) == int(diag['frames_planned'])
        # Logged, but throttled: not one line per bad message.
        log = procs.output(f'node_{stream}')
        assert 0 < log.count('skipping a message') <= 10, log[-3000:]
        assert 'Traceback' not in log
    # Undecodable frames that passed the cheap checks get the documented "no plan".
    empty = [p for p in _records(recs['compressed'], 'path') if not p['poses']]
    assert len(empty) == int(_last_diag(recs['compressed'])['rejected_decode'])
    for stream in recs:
        _assert_stops(procs, signal.SIGTERM, name=f'node_{stream}')


# ---------------------------------------------------------------------------- health

@pytest.mark.ros
@pytest.mark.slow
def test_diagnostics_go_ok_error_ok_as_the_planner_stalls_and_recovers(procs, tmp_path):
    rec = _start_pipeline(procs, tmp_path, _node_cmd(
        'no_plan_error_s:=1.0', 'diagnostics_period_s:=0.2', extra=('--stall', '3.0')))
    sequence = ['good'] * 25 + ['stall'] + ['good'] * 45
    _run_camera(procs, tmp_path, rec, '--rate', '10', '--count', str(len(sequence)),
                '--sequence', ','.join(sequence), timeout=60)
    time.sleep(0.5)
    diags = [d for d in _records(rec, 'diagnostics') if d['values']['state'] == 'active']
    assert {d['name'] for d in diags} == {'planner_node: planner'}
    levels = [d['level'] for d in diags]
    first_ok = levels.index(0)
    first_error = levels.index(2, first_ok)
    assert 0 in levels[first_error:], levels  # recovered
    error = diags[first_error]
    assert error['message'].startswith('no valid plan for '), error
    assert 'while images arrive' in error['message']
    assert float(error['values']['since_valid_plan_s']) > 1.0
    recovered = diags[levels.index(0, first_error)]
    assert recovered['message'] == 'planning'
    assert all(d['values']['input_topic'] == '/camera/image_raw' for d in diags)
    _assert_stops(procs, signal.SIGTERM)


# ---------------------------------------------------------------------------- odom frame

@pytest.mark.ros
@pytest.mark.slow
def test_odom_frame_path_matches_the_scripted_drive(procs, tmp_path):
    """Odometry of a scripted drive (a climbing left circle with pitch and roll); the Path in
    odom must be the base_link waypoints moved by the vehicle's pose at the image stamp."""
    from helpers.odom import drive_pose, rotation

    t0 = time.time()
    procs.start('odom', [PY, str(HELPERS / 'odom.py'), '--topic', '/odom', '--rate', '50',
                         '--t0', str(t0), '--duration', '120'])
    # odom_timeout_s 1 s: the odometry publisher stalls for up to ~0.35 s at times while the
    # other processes join (measured from its own publish times), longer than the 0.2 s default.
    rec = _start_pipeline(procs, tmp_path, _node_cmd('output_frame:=odom', 'odom_topic:=/odom',
                                                     'odom_timeout_s:=1.0'),
                          recorder_args=('--local-path-topic', '/planner/path_local'))
    sent = _run_camera(procs, tmp_path, rec, '--rate', '5', '--count', '20')
    procs.wait_until(lambda: len(_records(rec, 'path')) >= len(sent) - 2, 20, 'the Paths')
    time.sleep(0.5)
    paths = _records(rec, 'path')
    local = {p['stamp']: p for p in _records(rec, 'path_local')}
    diag = _last_diag(rec)
    assert len(_valid(paths)) == len(paths) >= len(sent) - 2, (
        diag.get('last_invalid'), diag.get('frames_without_pose'), len(paths))
    base = model_to_ros(fixed_waypoints(8))
    worst = 0.0
    for path in paths:
        assert path['frame_id'] == 'odom'
        np.testing.assert_allclose(path['pose_stamps'],
                                   path['stamp'] + DT * np.arange(1, 9), atol=2e-9)
        position, q = drive_pose(path['stamp'] - t0)
        r = rotation(q)
        expected = base @ r.T + position
        got = np.asarray(path['poses'])[:, :3]
        worst = max(worst, float(np.abs(got - expected).max()))
        np.testing.assert_allclose(got, expected, atol=0.01)  # within 1 cm
        # Orientations turned with the vehicle: each pose's x axis along its odom segment
        # (the first from the vehicle's position: the analytic one differs from the node's
        # interpolated one by millimetres, which tilts that short segment by up to ~1e-2).
        steps = np.diff(np.vstack([position, got]), axis=0)
        for k, (pose, step) in enumerate(zip(path['poses'], steps)):
            x, y, z, w = pose[3:]
            axis = rotation((x, y, z, w))[:, 0]
            np.testing.assert_allclose(axis, step / np.linalg.norm(step),
                                       atol=2e-2 if k == 0 else 1e-3)
        # The base_link Path of the same image stays available.
        np.testing.assert_allclose(np.asarray(local[path['stamp']]['poses'])[:, :3], base,
                                   atol=1e-9)
        assert local[path['stamp']]['frame_id'] == 'base_link'
    assert worst < 0.01
    markers = _records(rec, 'markers')[-1]['markers']
    assert markers[0]['frame_id'] == 'odom' and markers[0]['action'] == 0
    _assert_stops(procs, signal.SIGTERM)
    # Without odometry there is no pose: the documented "no plan" with the reason.
    procs.stop('odom')
    procs.start('node2', _node_cmd('output_frame:=odom', 'odom_topic:=/no_odom',
                                   'path_topic:=/n2/path', 'reasoning_topic:=/n2/reasoning',
                                   'diagnostics_topic:=/n2/diagnostics',
                                   'image_topic:=/n2/image'))
    rec2 = tmp_path / 'rec2.jsonl'
    procs.start('recorder2', [PY, str(HELPERS / 'recorder.py'), '--out', str(rec2),
                              '--path-topic', '/n2/path', '--reasoning-topic', '/n2/reasoning',
                              '--diagnostics-topic', '/n2/diagnostics'])
    procs.wait_until(lambda: _records(rec2, 'ready'), 60, 'the second node')
    _run_camera(procs, tmp_path, rec2, '--topic', '/n2/image', '--rate', '5', '--count', '3',
                name='camera2')
    procs.wait_until(lambda: len(_records(rec2, 'reasoning')) >= 2, 20, 'the answers')
    assert all(not p['poses'] and p['frame_id'] == 'odom' for p in _records(rec2, 'path'))
    assert all('no vehicle pose in odom: no odometry received yet' in r['data']
               for r in _records(rec2, 'reasoning'))
    _assert_stops(procs, signal.SIGTERM, name='node2')


@pytest.mark.ros
@pytest.mark.slow
def test_ego_speed_planner_plans_with_the_odometry_speed_and_not_without_it(procs, tmp_path):
    """A node whose planner needs the speed (ego_speed), no output_frame: without odometry
    every frame is answered "no plan", counted and not planned; once a vehicle drives 3 m/s
    along x, every frame is planned with window_speeds of those odometry samples."""
    from offroad_vla_planner.poses import window_speeds

    # odom_timeout_s 1 s: the odometry publisher stalls up to ~0.35 s on a loaded machine.
    rec = _start_pipeline(procs, tmp_path, [PY, __file__, 'speed-node', '--ros-args',
                                            '-p', 'odom_timeout_s:=1.0'])
    sent = _run_camera(procs, tmp_path, rec, '--rate', '1.5', '--count', '3')

    def settled():
        d = _last_diag(rec)
        return (int(d.get('frames_without_speed', 0)) >= len(sent) - 1
                and d['frames_without_speed'] == d['frames_received'])
    procs.wait_until(settled, 20, 'the frames without speed')
    diag = _last_diag(rec)
    assert diag['frames_planned'] == '0' and diag['planner_errors'] == '0', diag
    no_speed = int(diag['frames_without_speed'])
    assert 'no vehicle speed from odometry on /odom: no odometry received yet' in \
        diag['last_invalid']
    procs.wait_until(lambda: len(_records(rec, 'reasoning')) >= no_speed, 10, 'the answers')
    assert all(not p['poses'] and p['frame_id'] == 'base_link' for p in _records(rec, 'path'))
    assert all(r['data'].startswith('[no valid trajectory: no vehicle speed from odometry on '
                                    '/odom: no odometry received yet]')
               for r in _records(rec, 'reasoning'))
    # Odometry arrives: the node plans again, each frame with the speed at its stamp.
    odom_log = tmp_path / 'odom.jsonl'
    procs.start('odom', [PY, str(HELPERS / 'odom.py'), '--line-speed', '3.0',
                         '--duration', '120', '--log', str(odom_log)])
    procs.wait_until(lambda: _last_diag(rec).get('odometry_publishers') == '1'
                     and len(read_jsonl(odom_log)) >= 25
                     and _last_diag(rec).get('input_publishers') == '0', 60,
                     'the node to match the odometry (and lose the first camera)')
    sent = _run_camera(procs, tmp_path, rec, '--rate', '5', '--count', '5', name='camera2')
    procs.wait_until(lambda: len(_valid(_records(rec, 'path'))) >= len(sent) - 1, 20,
                     'the Paths')
    time.sleep(0.3)
    samples = read_jsonl(odom_log)
    ns0 = samples[0]['ns']  # times relative to it: seconds since 1970 lose 0.2 us in a float
    t_odom = np.array([s['ns'] - ns0 for s in samples], dtype=np.float64) / 1e9
    x_odom = np.array([[s['x'], 0.0, 0.0] for s in samples])
    texts = [m for r in _records(rec, 'markers') for m in r['markers'] if 'speed=' in m['text']]
    assert len(texts) == len(_valid(_records(rec, 'path'))) >= len(sent) - 1
    for marker in texts:
        speed = _speed_of(marker['text'])
        expected = window_speeds(t_odom, x_odom, [marker['stamp'] - ns0 / 1e9])[0]
        assert abs(speed - expected) < 1e-6 and abs(speed - 3.0) < 1e-6, (speed, expected)
    diag = _last_diag(rec)
    assert int(diag['frames_without_speed']) == no_speed, diag
    assert diag['planner_errors'] == '0', diag
    log = procs.output('node')
    assert 'vehicle speed (in the prompt) from odometry positions on /odom' in log, log
    _assert_stops(procs, signal.SIGTERM)


@pytest.mark.ros
@pytest.mark.slow
def test_replayed_bag_with_old_stamps_plans_under_sim_time_and_max_plan_age(procs, tmp_path):
    """A 2023 bag replayed with --clock: the use_sim_time node finds its plans fresh
    (max_plan_age_s on); the same node on the wall clock drops every plan as too old and
    publishes the documented "no plan" instead."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bag_drives import write_arc_bag
    from offroad_vla_training.data.bags import open_bag

    bag = tmp_path / 'drive'
    stamps = write_arc_bag(bag, duration=2.0)
    for name, sim in (('sim', 'true'), ('wall', 'false')):
        procs.start(name, _node_cmd('image_topic:=/camera/image_raw', f'use_sim_time:={sim}',
                                    'max_plan_age_s:=1.0', f'path_topic:=/{name}/path',
                                    f'reasoning_topic:=/{name}/reasoning',
                                    f'diagnostics_topic:=/{name}/diagnostics'))
    record = tmp_path / 'recording'
    player = procs.start('replay', [
        PY, '-m', 'offroad_vla_training.replay', str(bag), '--topics', '/camera/image_raw',
        '--clock', '--rate', '1', '--record', str(record), '--record-topics',
        '/sim/path:nav_msgs/msg/Path', '/wall/path:nav_msgs/msg/Path',
        '/sim/reasoning:std_msgs/msg/String', '/wall/reasoning:std_msgs/msg/String',
        '--wait-for', '/camera/image_raw',
        '/sim/path', '/wall/path', '--wait-timeout', '60', '--delay', '1.0',
        '--linger', '1.5'])
    assert player.wait(120) == 0, procs.output('replay')
    paths = {'sim': [], 'wall': []}
    texts = {'sim': [], 'wall': []}
    with open_bag(record) as source:
        for raw in source.messages():
            msg = source.decode(raw)
            name = raw.topic.split('/')[1]
            if raw.topic.endswith('/path'):
                paths[name].append(msg)
            else:
                texts[name].append(msg.data)
    image_ns = set(stamps)
    for name in paths:
        assert len(paths[name]) >= len(stamps) - 3, (name, len(paths[name]))
        assert all(p.header.stamp.sec * 10 ** 9 + p.header.stamp.nanosec in image_ns
                   for p in paths[name])
    too_old = 'old at publication (max_plan_age_s 1)'
    # (the scripted planner answers "invalid" to the odd bag frame whose corner is grey 128)
    scripted_invalid = sum('scripted: no <trajectory>' in t for t in texts['sim'])
    assert not any(too_old in t for t in texts['sim'])
    assert sum(len(p.poses) == 8 for p in paths['sim']) == len(paths['sim']) - scripted_invalid
    assert all(len(p.poses) == 0 for p in paths['wall'])
    assert sum(too_old in t for t in texts['wall']) >= len(stamps) - 3 - scripted_invalid
    for name in paths:
        _assert_stops(procs, signal.SIGTERM, name=name)


# ---------------------------------------------------------------------------- lifecycle

class _LifecycleClient:
    """The standard lifecycle and parameter services of one node, called from the test."""

    def __init__(self, node_name):
        import rclpy
        from lifecycle_msgs.srv import ChangeState, GetState
        from rcl_interfaces.srv import GetParameters, SetParameters
        from rclpy.executors import SingleThreadedExecutor

        self.context = _context()
        self.node = rclpy.create_node('lifecycle_test_client', context=self.context)
        self.change = self.node.create_client(ChangeState, f'{node_name}/change_state')
        self.get = self.node.create_client(GetState, f'{node_name}/get_state')
        self.get_params = self.node.create_client(GetParameters, f'{node_name}/get_parameters')
        self.set_params = self.node.create_client(SetParameters, f'{node_name}/set_parameters')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def wait_for_services(self, timeout=60.0):
        deadline = time.monotonic() + timeout
        for client in (self.change, self.get, self.get_params, self.set_params):
            while not client.service_is_ready():
                assert time.monotonic() < deadline, f'no service {client.srv_name}'
                self.executor.spin_once(timeout_sec=0.1)

    def result(self, future, timeout=60.0):
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), 'service call timed out'
        return future.result()

    def transition(self, label):
        from lifecycle_msgs.srv import ChangeState

        request = ChangeState.Request()
        request.transition.label = label
        return self.change.call_async(request)

    def state(self):
        from lifecycle_msgs.srv import GetState

        return self.result(self.get.call_async(GetState.Request())).current_state.label

    def set_parameter(self, name, value):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                    .to_parameter_msg()])
        return self.result(self.set_params.call_async(request)).results[0]

    def close(self):
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.mark.ros
@pytest.mark.slow
def test_lifecycle_transitions_through_the_standard_services(procs, tmp_path):
    from rcl_interfaces.srv import GetParameters

    rec = tmp_path / 'rec.jsonl'
    procs.start('node', [PY, str(HELPERS / 'scripted_node.py'), '--lifecycle',
                         '--load-delay', '2.0', '--ros-args', '-p', 'diagnostics_period_s:=0.2'])
    procs.start('recorder', [PY, str(HELPERS / 'recorder.py'), '--out', str(rec)])
    client = _LifecycleClient('/planner_node')
    try:
        client.wait_for_services()
        # (no Path publisher before configure: the diagnostics say so)
        procs.wait_until(lambda: _last_diag(rec).get('state') == 'unconfigured', 60,
                         'unconfigured diagnostics')
        assert client.state() == 'unconfigured'
        assert _last_diag(rec).get('state') == 'unconfigured'
        # Load/wiring parameters change while unconfigured; configure reads them.
        assert client.set_parameter('num_waypoints', 8).successful
        configure = client.transition('configure')
        # The 2 s "model load" runs while the other services answer.
        t0 = time.monotonic()
        answer = client.result(client.get_params.call_async(
            GetParameters.Request(names=['model', 'num_waypoints'])), timeout=10)
        assert not configure.done(), 'parameters answered only after the load'
        assert answer.values[1].integer_value == 8 and time.monotonic() - t0 < 1.5
        # Any report, not the last: on a stalled machine the load may end before a poll.
        procs.wait_until(lambda: any(d['values'].get('state') == 'loading'
                                     for d in _diags(rec)), 10, 'loading')
        assert client.result(configure).success
        assert client.state() == 'inactive'
        assert not client.set_parameter('num_waypoints', 6).successful  # configured now
        procs.wait_until(lambda: _records(rec, 'ready'), 30, 'the Path publisher')
        sent = tmp_path / 'sent.jsonl'
        procs.start('camera', [PY, str(HELPERS / 'camera.py'), '--log', str(sent),
                               '--rate', '10', '--duration', '90'])
        procs.wait_until(lambda: int(_last_diag(rec).get('frames_inactive', 0)) >= 5, 30,
                         'frames while inactive')
        assert not _records(rec, 'path')  # inactive: nothing planned
        assert client.result(client.transition('activate')).success
        procs.wait_until(lambda: len(_records(rec, 'path')) >= 5, 30, 'Paths once active')
        assert client.result(client.transition('deactivate')).success
        time.sleep(1.0)  # a Path sent just before may still be on its way to the recorder
        n = len(_records(rec, 'path'))
        time.sleep(1.0)
        assert len(_records(rec, 'path')) == n  # deactivated: planning stopped
        assert client.result(client.transition('cleanup')).success
        assert client.state() == 'unconfigured'
        procs.wait_until(lambda: _last_diag(rec).get('state') == 'unconfigured', 10,
                         'unconfigured diagnostics')
        assert _last_diag(rec)['planner'] == ''  # the planner was freed
        # Re-configure (parameters are not read_only in lifecycle mode) and plan again.
        assert client.set_parameter('frame_id', 'vehicle').successful
        assert client.result(client.transition('configure')).success
        assert client.result(client.transition('activate')).success
        procs.wait_until(lambda: any(p['frame_id'] == 'vehicle'
                                     for p in _records(rec, 'path')), 30, 'Paths again')
        assert client.state() == 'active'
    finally:
        client.close()
    _assert_stops(procs, signal.SIGTERM)


@pytest.mark.ros
@pytest.mark.slow
def test_lifecycle_cycles_under_a_fast_camera_keep_the_node_alive(procs, tmp_path):
    """configure/activate/deactivate/cleanup again and again while frames arrive at 200 Hz:
    cleanup destroys the subscription while the executor may hold it as ready (rclpy's
    InvalidHandle race); the node must keep answering and plan again after every cycle."""
    rec = tmp_path / 'rec.jsonl'
    procs.start('node', [PY, str(HELPERS / 'scripted_node.py'), '--lifecycle',
                         '--ros-args', '-p', 'diagnostics_period_s:=0.2'])
    procs.start('recorder', [PY, str(HELPERS / 'recorder.py'), '--out', str(rec)])
    client = _LifecycleClient('/planner_node')
    try:
        client.wait_for_services()
        procs.start('camera', [PY, str(HELPERS / 'camera.py'), '--log', str(tmp_path / 's'),
                               '--rate', '200', '--duration', '120', '--wait-subscribers', '0'])
        for cycle in range(12):
            assert client.result(client.transition('configure')).success, cycle
            assert client.result(client.transition('activate')).success, cycle
            n = len(_records(rec, 'path'))
            procs.wait_until(lambda: len(_records(rec, 'path')) > n, 30, f'a Path, cycle {cycle}')
            assert client.result(client.transition('deactivate')).success, cycle
            assert client.result(client.transition('cleanup')).success, cycle
            assert client.state() == 'unconfigured', cycle
        assert procs.procs['node'].poll() is None
    finally:
        client.close()
    _assert_stops(procs, signal.SIGTERM)


@pytest.mark.ros
@pytest.mark.slow
def test_sigterm_during_a_slow_model_load_exits_zero(procs, tmp_path):
    """A 60 s "model load": plain mode loads in the background (diagnostics say loading),
    lifecycle mode inside configure; SIGTERM ends both at once with exit code 0."""
    for name in ('plain', 'lifecycle'):
        procs.start(name, [PY, str(HELPERS / 'scripted_node.py'), '--load-delay', '60']
                    + (['--lifecycle'] if name == 'lifecycle' else [])
                    + ['--ros-args', '-r', f'__node:={name}', '-p', 'diagnostics_period_s:=0.2',
                       '-p', f'diagnostics_topic:=/{name}/diagnostics'])
        procs.start(f'recorder_{name}', [
            PY, str(HELPERS / 'recorder.py'), '--out', str(tmp_path / f'{name}.jsonl'),
            '--diagnostics-topic', f'/{name}/diagnostics'])
    client = _LifecycleClient('/lifecycle')
    try:
        client.wait_for_services()
        configure = client.transition('configure')
        for name in ('plain', 'lifecycle'):
            procs.wait_until(lambda: _last_diag(tmp_path / f'{name}.jsonl').get('state')
                             == 'loading', 60, f'the {name} node to be loading')
        diag = _diags(tmp_path / 'plain.jsonl')[-1]
        assert diag['level'] == 1 and diag['message'].startswith('loading the planner')
        assert not configure.done()
    finally:
        client.close()
    for name in ('plain', 'lifecycle'):
        _assert_stops(procs, signal.SIGTERM, name=name)
        assert 'Traceback' not in procs.output(name)


# ---------------------------------------------------------------------------- namespaces

@pytest.mark.ros
@pytest.mark.slow
def test_two_namespaced_nodes_with_the_parameters_file_stay_apart(procs, tmp_path, repo_root):
    """--params-file config/planner.yaml and a /** override file (ints for floats) under
    -r __ns:=/robot1 and /robot2: each node plans only its own camera on its own topics."""
    override = tmp_path / 'robots.yaml'
    override.write_text('/**:\n  ros__parameters:\n    frame_id: chassis\n'
                        '    min_period_s: 0\n    camera_xyz: [0, 0, 2]\n')
    levels = {'robot1': 'good', 'robot2': 'good2'}
    for robot in levels:
        procs.start(f'node_{robot}', [
            PY, str(HELPERS / 'scripted_node.py'), '--ros-args', '-r', f'__ns:=/{robot}',
            '--params-file', str(repo_root / 'config' / 'planner.yaml'),
            '--params-file', str(override)])
        procs.start(f'recorder_{robot}', [
            PY, str(HELPERS / 'recorder.py'), '--out', str(tmp_path / f'{robot}.jsonl'),
            '--path-topic', f'/{robot}/planner/path',
            '--reasoning-topic', f'/{robot}/planner/reasoning',
            '--marker-topic', f'/{robot}/planner/markers'])
    for robot in levels:
        rec = tmp_path / f'{robot}.jsonl'
        procs.wait_until(lambda: _records(rec, 'ready'), 60, f'{robot} ready')
        procs.wait_until(lambda: _last_diag(rec, f'{robot}/planner_node: planner'), 30,
                         f'{robot} diagnostics on /diagnostics')
    gate = tmp_path / 'cameras.go'
    for robot, kind in levels.items():
        procs.start(f'camera_{robot}', [
            PY, str(HELPERS / 'camera.py'), '--log', str(tmp_path / f'{robot}_sent.jsonl'),
            '--topic', f'/{robot}/camera/image_raw', '--rate', '5', '--count', '10',
            '--sequence', kind, '--start-file', str(gate)])
    for robot in levels:
        name = f'{robot}/planner_node: planner'
        procs.wait_until(lambda: _last_diag(tmp_path / f'{robot}.jsonl', name).get(
            'input_publishers') == '1', 60, f'{robot} to match its camera')
    gate.touch()
    for robot in levels:
        assert procs.procs[f'camera_{robot}'].wait(60) == 0
    for robot, kind in levels.items():
        rec = tmp_path / f'{robot}.jsonl'
        procs.wait_until(lambda: len(_records(rec, 'path')) >= 8, 20, f'{robot} Paths')
        marker = {'good': 40, 'good2': 70}[kind]
        texts = [r['data'] for r in _records(rec, 'reasoning')]
        assert texts and all(f'marker={marker} ' in t for t in texts), texts
        assert all(p['frame_id'] == 'chassis' for p in _records(rec, 'path'))
        diag = _last_diag(rec, f'{robot}/planner_node: planner')
        assert diag['input_topic'] == f'/{robot}/camera/image_raw'
        sent = {s['stamp'] for s in read_jsonl(tmp_path / f'{robot}_sent.jsonl')}
        assert all(min(abs(p['stamp'] - s) for s in sent) < 2e-6
                   for p in _records(rec, 'path'))
    for robot in levels:
        _assert_stops(procs, signal.SIGTERM, name=f'node_{robot}')


# ---------------------------------------------------------------------------- real model

@pytest.mark.ros
@pytest.mark.slow
def test_tiny_model_plans_from_image_and_compressed_image(procs, tmp_path, tiny_model_dir):
    """The real console entry point with the real VlaPlanner on the tiny Qwen3-VL: one node
    on raw Images, one on (lossless) PNG CompressedImages; both must publish exactly what the
    planner returns for that frame, converted to REP-103."""
    from offroad_vla_planner.policy import VlaPlanner
    from helpers.camera import frame

    recs = {}
    for name, compressed in (('raw', False), ('png', True)):
        procs.start(f'node_{name}', [
            PY, '-m', 'offroad_vla_planner.node_entry', '--ros-args',
            '-r', f'__node:=planner_{name}', '-p', f'model:={tiny_model_dir}',
            '-p', 'device:=cpu', '-p', f'compressed:={str(compressed).lower()}',
            '-p', f'image_topic:=/{name}/image', '-p', f'path_topic:=/{name}/path',
            '-p', f'reasoning_topic:=/{name}/reasoning',
            '-p', f'diagnostics_topic:=/{name}/diagnostics'])
        recs[name] = tmp_path / f'rec_{name}.jsonl'
        procs.start(f'recorder_{name}', [
            PY, str(HELPERS / 'recorder.py'), '--out', str(recs[name]),
            '--path-topic', f'/{name}/path', '--reasoning-topic', f'/{name}/reasoning',
            '--diagnostics-topic', f'/{name}/diagnostics'])
    # The reference answer, computed here while the nodes load the same model.
    reference = VlaPlanner(tiny_model_dir, device='cpu').plan(frame(64, 48, 40))
    assert reference.valid
    for name, compressed in (('raw', False), ('png', True)):
        extra = ['--compressed', '--format', 'png'] if compressed else []
        procs.start(f'camera_{name}', [
            PY, str(HELPERS / 'camera.py'), '--log', str(tmp_path / f'sent_{name}.jsonl'),
            '--topic', f'/{name}/image' + ('/compressed' if compressed else ''),
            '--rate', '2', '--duration', '120', *extra])
    for name in recs:
        procs.wait_until(lambda: _valid(_records(recs[name], 'path')), 120,
                         f'a Path from the {name} node')
    expected = model_to_ros(reference.waypoints)
    for name in recs:
        sent = {s['stamp'] for s in read_jsonl(tmp_path / f'sent_{name}.jsonl')}
        path = _valid(_records(recs[name], 'path'))[0]
        assert path['frame_id'] == 'base_link'
        assert any(abs(path['stamp'] - s) < 2e-6 for s in sent)
        poses = np.asarray(path['poses'])
        assert poses.shape == (8, 7)
        np.testing.assert_allclose(poses[:, :3], expected, atol=1e-9)  # z included
        texts = _records(recs[name], 'reasoning')
        assert texts and texts[0]['data'] == ' '.join(reference.description.split())
    # The model's phases reach the diagnostics once a plan is in the statistics window.
    phases = ('latency_vision_ms', 'latency_prefill_ms', 'latency_token_decode_ms')
    procs.wait_until(lambda: all(float(_last_diag(recs['raw']).get(k, 'nan')) > 0
                                 for k in phases), 60, 'model phase timings in diagnostics')
    diag = _last_diag(recs['raw'])
    assert float(diag['latency_token_decode_ms']) < float(diag['latency_total_ms'])
    for name in recs:
        _assert_stops(procs, signal.SIGTERM, name=f'node_{name}')


@pytest.mark.slow
@pytest.mark.parametrize('trajectory_format', ['text', 'compact'])
def test_node_plans_with_the_adapter_contract_and_no_settings(procs, tmp_path,
                                                              tiny_byte_model_dir,
                                                              trajectory_format):
    """A trained adapter and nothing else: the node takes the waypoint count, decimals, mode,
    image budget and trajectory format (the compact one with its tokens) from the adapter's
    answer_format.json and plans exactly what VlaPlanner plans from the same contract."""
    from helpers.camera import frame
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_training.training.config import SftConfig, parse_config
    from offroad_vla_training.training.sft import run_sft
    from training_records import NUM_WAYPOINTS, compact_bins, write_records

    records = write_records(tmp_path / 'records', bins=compact_bins(16)
                            if trajectory_format == 'compact' else None)
    adapter = tmp_path / 'adapter'
    cfg = parse_config(SftConfig, [
        '--model_name_or_path', str(tiny_byte_model_dir), '--train_file', str(records['sft']),
        '--output_dir', str(adapter), '--max_steps', '1', '--per_device_train_batch_size', '2',
        '--lora_r', '4', '--lora_alpha', '8', '--image_max_pixels', '2048',
        '--gradient_checkpointing', 'false', '--device', 'cpu', '--bf16', 'false',
        '--dataloader_num_workers', '0', '--save_steps', '1000'])
    cfg.check_ready()
    run_sft(cfg)
    rec = _start_pipeline(procs, tmp_path, [
        PY, '-m', 'offroad_vla_planner.node_entry', '--ros-args',
        '-p', f'model:={tiny_byte_model_dir}', '-p', f'adapter:={adapter}',
        '-p', 'device:=cpu'])
    reference = VlaPlanner(str(tiny_byte_model_dir), adapter=str(adapter),
                           device='cpu').plan(frame(96, 64, 40))
    assert reference.valid and reference.waypoints.shape == (NUM_WAYPOINTS, 3)
    assert ('<trajectory>\n<x' in reference.raw_text) == (trajectory_format == 'compact')
    procs.wait_until(lambda: _last_diag(rec).get('model'), 90, 'the node to load the model')
    _run_camera(procs, tmp_path, rec, '--width', '96', '--height', '64', '--rate', '2',
                '--count', '3', timeout=120)
    procs.wait_until(lambda: _records(rec, 'path'), 90, 'a Path from the node')
    poses = np.asarray(_records(rec, 'path')[0]['poses'])
    assert poses.shape == (NUM_WAYPOINTS, 7)  # not the default 8: the contract's count
    np.testing.assert_allclose(poses[:, :3], model_to_ros(reference.waypoints), atol=1e-9)
    log = procs.output('node')
    assert f'{NUM_WAYPOINTS} waypoints' in log and '2048 pixels' in log, log
    assert f'{trajectory_format} trajectory format' in log, log
    _assert_stops(procs, signal.SIGTERM, limit=10.0)


# ---------------------------------------------------------------------------- child processes

def _speed_node_main(argv):
    """``speed-node --ros-args ...``: the real PlannerNode with a SpeedRecordingPlanner, spun
    as ``planner_node`` is (test/helpers/scripted_node.py does the same for ScriptedPlanner)."""
    from offroad_vla_planner.node_run import run_and_exit
    from offroad_vla_planner.planner_node import PlannerNode

    planner = SpeedRecordingPlanner()
    return run_and_exit(lambda: PlannerNode(planner=planner), args=argv)


if __name__ == '__main__':
    # The test's own child process: python test/test_planner_node.py speed-node
    sys.exit({'speed-node': _speed_node_main}[sys.argv[1]](sys.argv))
