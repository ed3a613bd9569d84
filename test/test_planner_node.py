"""The planner node as real processes over loopback-only DDS (DESIGN.md sections 2 and 8).

camera process (test/helpers/camera.py) -> node process -> recorder process
(test/helpers/recorder.py). The node runs with the scripted planner double
(test/helpers/scripted_node.py spins the real PlannerNode exactly as ``planner_node`` does)
where a test needs controlled timing or outcomes, and as the real console entry point where
model loading is the subject. All children get ``ros_env`` (same random domain, localhost
discovery, shared-memory transport).
"""
import math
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
from helpers.scripted_planner import fixed_waypoints, start_time
from offroad_vla_planner.trajectory import model_to_ros

HELPERS = Path(__file__).resolve().parent / 'helpers'
PY = sys.executable
GOOD_KINDS = ('good', 'good2', 'good3')


@pytest.fixture
def procs(tmp_path, ros_env):
    with Processes(tmp_path, ros_env) as group:
        yield group


def _node_cmd(*ros_params, delay=0.0):
    cmd = [PY, str(HELPERS / 'scripted_node.py'), '--delay', str(delay), '--ros-args']
    for param in ros_params:
        cmd += ['-p', param]
    return cmd


def _records(path, topic):
    return [r for r in read_jsonl(path) if r['topic'] == topic]


def _last_diag(path):
    diags = _records(path, 'diagnostics')
    return diags[-1]['values'] if diags else {}


def _start_pipeline(procs, tmp_path, node_cmd, recorder_args=()):
    """Node and recorder in parallel; returns once the recorder sees the node's Path topic."""
    rec = tmp_path / 'rec.jsonl'
    procs.start('node', node_cmd)
    procs.start('recorder', [PY, str(HELPERS / 'recorder.py'), '--out', str(rec),
                             *recorder_args])
    procs.wait_until(lambda: _records(rec, 'ready'), 30, 'the recorder to discover the node')
    return rec


def _run_camera(procs, tmp_path, rec, *args, timeout=60):
    """Run the camera to the end; it starts publishing only once the node's diagnostics show
    its publisher matched (discovery is not symmetric: the camera may see the node's
    subscription before the node accepts the camera's samples)."""
    sent, gate = tmp_path / 'sent.jsonl', tmp_path / 'camera.go'
    cam = procs.start('camera', [PY, str(HELPERS / 'camera.py'), '--log', str(sent),
                                 '--start-file', str(gate), *args])
    procs.wait_until(lambda: _last_diag(rec).get('input_publishers') == '1', 30,
                     'the node to match the camera')
    gate.touch()
    code = cam.wait(timeout)
    assert code == 0, procs.output('camera')
    return read_jsonl(sent)


def _assert_stops(procs, sig, limit=2.0):
    assert procs.procs['node'].poll() is None, 'node died early:\n' + procs.output('node')
    code, seconds = procs.stop('node', sig)
    assert code == 0, f'exit code {code} after {sig.name}:\n{procs.output("node")}'
    assert seconds < limit, f'{sig.name} took {seconds:.2f} s'


# ---------------------------------------------------------------------------- in-process

def test_declared_defaults_match_the_parameters_file(repo_root):
    from offroad_vla_planner.planner_node import PARAMETER_DEFAULTS, PARAMETER_DESCRIPTIONS

    config = yaml.safe_load((repo_root / 'config' / 'planner.yaml').read_text())
    assert config['planner_node']['ros__parameters'] == PARAMETER_DEFAULTS
    assert set(PARAMETER_DESCRIPTIONS) == set(PARAMETER_DEFAULTS)
    assert PARAMETER_DEFAULTS['model'] == 'Qwen/Qwen3-VL-2B-Instruct'
    assert PARAMETER_DEFAULTS['frame_id'] == 'base_link'
    assert PARAMETER_DEFAULTS['image_topic'] == '/camera/image_raw'


def test_parameters_are_validated_and_reload_ones_say_so():
    import rclpy
    from rclpy.parameter import Parameter

    from helpers.scripted_planner import ScriptedPlanner
    from offroad_vla_planner.planner_node import PlannerNode

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(ValueError, match=r"invalid parameter: mode must be one of .*'fly'"):
            PlannerNode(planner=ScriptedPlanner(), context=context,
                        parameter_overrides=[Parameter('mode', value='fly')])
        node = PlannerNode(planner=ScriptedPlanner(), context=context)
        try:
            def set_one(name, value):
                return node.set_parameters([Parameter(name, value=value)])[0]

            result = set_one('model', '/other/model')
            assert not result.successful
            assert 'model is only read at start-up' in result.reason
            assert 'reload needed' in result.reason
            assert node.get_parameter('model').value == 'Qwen/Qwen3-VL-2B-Instruct'
            result = set_one('min_period_s', -1.0)
            assert not result.successful and 'min_period_s must be a finite number >= 0' in \
                result.reason
            result = set_one('frame_id', '')
            assert not result.successful and 'frame_id must not be empty' in result.reason
            result = set_one('camera_xyz', [1.0, 2.0])
            assert not result.successful and 'camera_xyz must be 3 finite numbers' in \
                result.reason
            assert set_one('frame_id', 'vehicle').successful
            assert node.get_parameter('frame_id').value == 'vehicle'
            assert set_one('min_period_s', 0.5).successful
            # A type change is refused by rclpy itself (parameters are statically typed).
            assert not set_one('num_waypoints', 'eight').successful
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_latest_slot_keeps_only_the_newest_item():
    from offroad_vla_planner.planner_node import LatestSlot

    slot = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.take(0.0) == 3 and slot.dropped == 2
    t0 = time.monotonic()
    assert slot.take(0.05) is None and time.monotonic() - t0 >= 0.04
    slot.close()
    t0 = time.monotonic()
    assert slot.take(5.0) is None and time.monotonic() - t0 < 1.0


# ---------------------------------------------------------------------------- processes

RAW_SEQUENCE = ['good', 'bad_encoding', 'good2', 'bad_step', 'raise', 'short_data', 'good3',
                'invalid', 'long_data', 'wrong_count', 'empty']


def _wait_settled(rec, sent, timeout=6.0):
    """Diagnostics once every sent frame is accounted for and handled (or at ``timeout``)."""
    def settled(d):
        received = int(d.get('frames_received', -1))
        return (received + int(d.get('frames_dropped_transport', 0)) == len(sent)
                and int(d.get('frames_planned', 0)) + int(d.get('inputs_rejected', 0))
                == received)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not settled(_last_diag(rec)):
        time.sleep(0.1)
    diag = _last_diag(rec)
    assert diag, 'no diagnostics received'
    return diag


def _lost_before_node(diag, sent):
    """How many frames never reached the node's callback.

    Depth-1 best-effort (sensor) QoS lets DDS overwrite a frame the executor has not taken
    yet when the machine is overloaded; the node counts those from the publisher's sequence
    numbers. The exact per-kind checks then allow for that many (normally none).
    """
    received = int(diag['frames_received'])
    transport = int(diag['frames_dropped_transport'])
    assert diag['frames_dropped_waiting'] == '0', diag  # the planner double is instant
    # Only a lost last frame leaves no gap behind.
    assert len(sent) - 1 <= received + transport <= len(sent), diag
    lost = len(sent) - received
    assert lost <= 3, f'{lost} of {len(sent)} frames never reached the node: {diag}'
    assert int(diag['frames_planned']) + int(diag['inputs_rejected']) == received, diag
    return lost


def _about(value, expected, lost):
    """``value`` (a diagnostics string) equals ``expected`` less at most ``lost`` frames."""
    return expected - lost <= int(value) <= expected


def _check_paths(paths, sent, frame_id, lost=0):
    """Every good frame that reached the node has exactly one Path, with its stamp, 8 REP-103
    poses, z kept."""
    good_stamps = np.array(sorted(s['stamp'] for s in sent if s['kind'] in GOOD_KINDS))
    got_stamps = sorted(p['stamp'] for p in paths)
    assert len(good_stamps) - lost <= len(got_stamps) <= len(good_stamps)
    assert len(set(got_stamps)) == len(got_stamps)
    for stamp in got_stamps:
        assert np.min(np.abs(good_stamps - stamp)) < 2e-6, stamp
    expected = model_to_ros(fixed_waypoints(8))
    for path in paths:
        assert path['frame_id'] == frame_id and path['pose_frames'] == [frame_id]
        assert len(path['pose_stamps']) == 1
        assert math.isclose(path['pose_stamps'][0], path['stamp'], abs_tol=1e-9)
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
    paths = _records(rec, 'path')
    assert len(paths) == int(diag['paths_published'])
    _check_paths(paths, sent, 'base_link', lost)

    texts = [r['data'] for r in _records(rec, 'reasoning')]
    invalid = [t for t in texts if t.startswith('[no valid trajectory: ')]
    assert len(texts) == int(diag['paths_published']) + int(diag['invalid_trajectories'])
    assert len(invalid) == int(diag['invalid_trajectories'])
    assert _about(sum('no <trajectory>' in t for t in invalid), kinds.count('invalid'), lost)
    assert _about(sum('has 3 waypoints, expected 8' in t for t in invalid),
                  kinds.count('wrong_count'), lost)
    assert all(t.startswith('scripted plan start=') for t in texts if t not in invalid)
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
    paths = _records(rec, 'path')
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
    procs.wait_until(lambda: read_jsonl(sent), 20, 'the first frame')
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
                     5, 'diagnostics after the last frame')
    paths, texts = _records(rec, 'path'), _records(rec, 'reasoning')
    # All plans are valid, so Path i and String i come from the same plan.
    assert len(paths) == len(texts)
    assert len(paths) >= 0.6 * duration / delay
    ages = [start_time(t['data']) - p['stamp'] for p, t in zip(paths, texts)]
    assert min(ages) >= 0.0
    # Freshness: the planned frame was never older than one planning period when planning
    # started (a queue would make ages grow towards the whole run).
    assert max(ages) < delay, f'max age {max(ages):.3f} s, median {statistics.median(ages):.3f}'
    assert statistics.median(ages) < 0.1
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
    # Every frame the camera sent was planned or counted as dropped; only frames lost at the
    # very start or end cannot show up as a gap in the sequence numbers.
    assert len(frames) - 3 <= received + transport <= len(frames)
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
    procs.start('model', [PY, '-m', 'offroad_vla_planner.planner_node', '--ros-args',
                          '-p', f'model:={missing}'])
    procs.start('param', _node_cmd('num_waypoints:=0'))
    procs.start('topic', _node_cmd('path_topic:=bad topic'))
    for name, expected in (('model', f"cannot load model '{missing}'"),
                           ('param', 'invalid parameter: num_waypoints must be in 1..64, got 0'),
                           ('topic', 'Invalid topic name')):
        code = procs.procs[name].wait(60)
        out = procs.output(name)
        assert code == 1, out
        assert expected in out
        assert 'Traceback' not in out
        assert sum(expected in line for line in out.splitlines()) == 1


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
            PY, '-m', 'offroad_vla_planner.planner_node', '--ros-args',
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
        procs.wait_until(lambda: _records(recs[name], 'path'), 90, f'a Path from the {name} node')
    expected = model_to_ros(reference.waypoints)
    for name in recs:
        sent = {s['stamp'] for s in read_jsonl(tmp_path / f'sent_{name}.jsonl')}
        path = _records(recs[name], 'path')[0]
        assert path['frame_id'] == 'base_link'
        assert any(abs(path['stamp'] - s) < 2e-6 for s in sent)
        poses = np.asarray(path['poses'])
        assert poses.shape == (8, 7)
        np.testing.assert_allclose(poses[:, :3], expected, atol=1e-9)  # z included
        texts = _records(recs[name], 'reasoning')
        assert texts and texts[0]['data'] == ' '.join(reference.description.split())
    for name in recs:
        code, seconds = procs.stop(f'node_{name}', signal.SIGTERM)
        assert code == 0 and seconds < 2.0, (code, seconds, procs.output(f'node_{name}'))


def test_launch_file_uses_the_installed_parameters_file(repo_root):
    """ROS 2 launch is not installable as wheels here, so check the file's structure."""
    import ast

    source = (repo_root / 'launch' / 'planner.launch.py').read_text()
    tree = ast.parse(source)
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert {'planner_node', 'planner.yaml', 'config', 'offroad_vla_planner'} <= strings
    from offroad_vla_planner.planner_node import PARAMETER_DEFAULTS

    overridable = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                       and n.targets[0].id == 'OVERRIDABLE')
    assert {e.value for e in overridable.elts} <= set(PARAMETER_DEFAULTS)


def test_min_period_limits_plan_starts_and_the_rest_is_dropped():
    """In-process, no DDS peers: frames are handed to the camera callback directly."""
    import rclpy
    from rclpy.parameter import Parameter

    from helpers.scripted_planner import ScriptedPlanner
    from offroad_vla_planner.messages import rgb_to_image
    from offroad_vla_planner.planner_node import PlannerNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = PlannerNode(planner=ScriptedPlanner(), context=context,
                       parameter_overrides=[Parameter('min_period_s', value=0.2)])
    try:
        node.start()
        msg = rgb_to_image(np.full((8, 8, 3), 40, np.uint8))
        t0 = time.monotonic()
        sent = 0
        while time.monotonic() - t0 < 1.0:
            sent += 1
            node._on_image(msg, {'publication_sequence_number': sent})
            time.sleep(0.01)
        time.sleep(0.05)
        values = node.diagnostic_values()
        # Plan starts at t = 0, 0.2, ..., 1.0 at most; every other frame was dropped.
        assert 4 <= values['frames_planned'] <= 6, values
        assert values['frames_received'] == sent
        assert values['frames_dropped_waiting'] >= sent - values['frames_planned'] - 1
        assert values['frames_dropped_transport'] == 0
        assert values['paths_published'] == values['frames_planned']
        assert node.stop()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.slow
def test_node_plans_with_the_adapter_contract_and_no_settings(procs, tmp_path,
                                                              tiny_byte_model_dir):
    """A trained adapter and nothing else: the node takes the waypoint count, decimals, mode
    and image budget from the adapter's answer_format.json and plans exactly what VlaPlanner
    plans from the same contract."""
    from helpers.camera import frame
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_training.sft import run_sft
    from offroad_vla_training.train_config import SftConfig, parse_config
    from training_records import NUM_WAYPOINTS, write_records

    records = write_records(tmp_path / 'records')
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
        PY, '-m', 'offroad_vla_planner.planner_node', '--ros-args',
        '-p', f'model:={tiny_byte_model_dir}', '-p', f'adapter:={adapter}',
        '-p', 'device:=cpu'])
    reference = VlaPlanner(str(tiny_byte_model_dir), adapter=str(adapter),
                           device='cpu').plan(frame(96, 64, 40))
    assert reference.valid and reference.waypoints.shape == (NUM_WAYPOINTS, 3)
    procs.wait_until(lambda: _last_diag(rec).get('model'), 90, 'the node to load the model')
    _run_camera(procs, tmp_path, rec, '--width', '96', '--height', '64', '--rate', '2',
                '--count', '3', timeout=120)
    procs.wait_until(lambda: _records(rec, 'path'), 90, 'a Path from the node')
    poses = np.asarray(_records(rec, 'path')[0]['poses'])
    assert poses.shape == (NUM_WAYPOINTS, 7)  # not the default 8: the contract's count
    np.testing.assert_allclose(poses[:, :3], model_to_ros(reference.waypoints), atol=1e-9)
    log = procs.output('node')
    assert f'{NUM_WAYPOINTS} waypoints' in log and '2048 pixels' in log, log
    _assert_stops(procs, signal.SIGTERM, limit=10.0)
