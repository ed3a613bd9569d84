"""SFT records: synthetic world -> reader -> records round trip, options, corrupt inputs."""
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from offroad_vla_planner.prompting import prompt_messages, speed_sentence
from offroad_vla_planner.trajectory import TRAJECTORY_MARKER, parse_trajectory, split_completion
from offroad_vla_training.records import build_sft

from orad_mini import CALIB_TEXT


def read_jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def poses_file(path):
    rows = np.loadtxt(path, delimiter=',', dtype=np.float64)
    ts = np.loadtxt(path, delimiter=',', usecols=0, dtype=np.int64)
    return ts, rows[:, 1:]


def matrix(row):
    """4x4 from x, y, z, roll, pitch, yaw (deg), extrinsic x-y-z: Rz @ Ry @ Rx."""
    r, p, y = np.radians(row[3:6])
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = row[:3]
    return T


def ground_truth(seq_dir, timestamp, n=8, dt=0.5):
    """Independent of the reader: explicit matrices, linear position interpolation in time."""
    ts, poses = poses_file(seq_dir / 'poses.txt')
    t = (ts - ts[0]) / 1000.0
    i = int(np.flatnonzero(ts == int(timestamp))[0])
    inv = np.linalg.inv(matrix(poses[i]))
    out = []
    for k in range(1, n + 1):
        q = t[i] + k * dt
        if q > t[-1] + 1e-9:
            return None
        world = [np.interp(q, t, poses[:, a]) for a in range(3)]
        out.append((inv @ np.append(world, 1.0))[:3])
    return np.array(out)


def run(argv):
    return build_sft.main([str(a) for a in argv] + ['--no-progress'])


@pytest.fixture(scope='module')
def refined_records(synthetic_root, tmp_path_factory):
    out = tmp_path_factory.mktemp('sft') / 'train.jsonl'
    report = out.with_suffix('.report.json')
    assert run(['--dataset', synthetic_root, '--split', 'training', '--out', out,
                '--report', report]) == 0
    return read_jsonl(out), json.loads(report.read_text())


def _sequence_with_local_paths(split_dir):
    """The sequence with the most local_path files (a slow drive may have none)."""
    return max(sorted(split_dir.iterdir()), key=lambda s: len(list((s / 'local_path').iterdir())))


def test_layout_matches_design_section_4(synthetic_root):
    seq = _sequence_with_local_paths(synthetic_root / 'training')
    stamps = sorted(p.stem for p in (seq / 'image_data').iterdir())
    assert stamps and all(re.fullmatch(r'\d{13}', s) for s in stamps)
    ts, poses = poses_file(seq / 'poses.txt')
    assert poses.shape[1] == 6 and np.allclose(poses[0], 0.0)  # first frame = origin
    assert 0.08 < np.median(np.diff(ts)) / 1000.0 < 0.12  # ~10 Hz
    with_path = sorted(p.stem for p in (seq / 'local_path').iterdir())
    assert set(with_path) < set(stamps)  # written only with >= 10 future and >= 2 past points
    s = with_path[0]
    keys = [line.split(':')[0] for line in (seq / 'calib' / f'{s}.txt').read_text().splitlines()]
    assert keys == ['cam_K', 'cam_RT', 'lidar_R', 'lidar_T']
    lp = json.loads((seq / 'local_path' / f'{s}.json').read_text())
    assert {'trajectory_ins', 'trajectory_ins_past', 'trajectory_hmi', 'trajectory_hmi_past',
            'timestamp', 'curvature', 'utm_pose'} <= set(lp)
    assert len(lp['trajectory_ins']) >= 10 and len(lp['trajectory_ins_past']) >= 2
    occ = np.load(seq / 'occupancy' / f'{s}.npy')
    assert occ.shape == (100, 100, 16) and occ.dtype == np.uint8 and (occ == 255).any()
    assert (seq / 'scene_data' / f'{s}.txt').read_text().strip()
    assert (seq / 'gt_image' / f'{s}_fillcolor.png').is_file()


def test_refined_round_trip_equals_independent_ground_truth(refined_records, synthetic_root):
    records, report = refined_records
    assert len(records) == report['skips']['kept'] > 20
    expected_prompt = prompt_messages('reason', 8, 0.5, 2)
    for record in records:
        assert set(record) == {'prompt', 'completion', 'images', 'meta'}
        assert record['prompt'] == expected_prompt
        assert [m['role'] for m in record['prompt']] == ['system', 'user']
        assert record['prompt'][1]['content'][0] == {'type': 'image'}
        (message,) = record['completion']
        assert message['role'] == 'assistant'
        text = message['content'][0]['text']
        description, body = split_completion(text)
        assert description and not re.search(r'\d', description)
        assert text == f'{description}\n{TRAJECTORY_MARKER}\n{body}'
        assert re.fullmatch(r'(\[-?\d+\.\d\d,-?\d+\.\d\d,-?\d+\.\d\d\],?){8}', body)
        meta = record['meta']
        assert meta['dataset'] == 'orad3d' and meta['split'] == 'training'
        assert meta['dt'] == 0.5 and meta['target'] == 'poses' and meta['language'] == 'refined'
        seq_dir = synthetic_root / 'training' / meta['sequence']
        gt = ground_truth(seq_dir, meta['timestamp'])
        np.testing.assert_allclose(meta['waypoints'], gt, atol=1e-6)
        np.testing.assert_allclose(parse_trajectory(text, 8), gt, atol=0.005 + 1e-9)
        (image,) = record['images']
        assert os.path.isabs(image) and image == str(seq_dir / 'image_data' /
                                                     f"{meta['timestamp']}.png")
        assert meta['refine']['turn'] in ('left', 'right', 'straight')
    # Every frame with 4 s of future is there, every other one is reported.
    total = sum(len(list((d / 'image_data').iterdir()))
                for d in (synthetic_root / 'training').iterdir())
    assert report['skips']['kept'] + report['skips']['by_reason']['insufficient future'] == total


def test_raw_trajectory_only_and_local_path_options(synthetic_root, tmp_path):
    out = tmp_path / 'raw.jsonl'
    assert run(['--dataset', synthetic_root, '--split', 'validation', '--language', 'raw',
                '--out', out]) == 0
    for record in read_jsonl(out):
        seq = synthetic_root / 'validation' / record['meta']['sequence']
        caption = (seq / 'scene_data' / f"{record['meta']['timestamp']}.txt").read_text()
        assert split_completion(record['completion'][0]['content'][0]['text'])[0] == \
            ' '.join(caption.split())
    out = tmp_path / 'tonly.jsonl'
    assert run(['--dataset', synthetic_root, '--split', 'testing', '--mode', 'trajectory_only',
                '--decimals', '1', '--num-waypoints', '6', '--dt', '0.25', '--limit', '5',
                '--out', out]) == 0
    records = read_jsonl(out)
    assert len(records) == 5
    for record in records:
        text = record['completion'][0]['content'][0]['text']
        assert text.startswith(TRAJECTORY_MARKER + '\n')
        assert record['prompt'] == prompt_messages('trajectory_only', 6, 0.25, 1)
        gt = ground_truth(synthetic_root / 'testing' / record['meta']['sequence'],
                          record['meta']['timestamp'], n=6, dt=0.25)
        np.testing.assert_allclose(parse_trajectory(text, 6), gt, atol=0.05 + 1e-9)
    out = tmp_path / 'lp.jsonl'
    assert run(['--dataset', synthetic_root, '--split', 'testing', '--target', 'local_path',
                '--out', out]) == 0
    for record in read_jsonl(out)[:10]:
        meta = record['meta']
        lp = json.loads((synthetic_root / 'testing' / meta['sequence'] / 'local_path' /
                         f"{meta['timestamp']}.json").read_text())
        ins = np.array(lp['trajectory_ins'])
        idx = [round(k * (len(ins) - 1) / 7) for k in range(8)]
        np.testing.assert_allclose(meta['waypoints'], ins[idx])
        assert meta['dt'] is None and meta['target'] == 'local_path'


def test_corrupt_inputs_produce_no_record(synthetic_root, tmp_path, capsys):
    root = tmp_path / 'ORAD-3D'
    src = _sequence_with_local_paths(synthetic_root / 'training')
    seq = root / 'training' / src.name
    shutil.copytree(src, seq)
    # Early frames that have a local_path and 4 s of future.
    stamps = sorted(p.stem for p in (seq / 'local_path').iterdir())
    png = seq / 'image_data' / f'{stamps[1]}.png'
    png.write_bytes(png.read_bytes()[:200])
    calib = seq / 'calib' / f'{stamps[2]}.txt'
    calib.write_text(calib.read_text().replace('cam_K:', 'cam_K 1 2', 1))
    (seq / 'local_path' / f'{stamps[3]}.json').unlink()
    lines = (seq / 'poses.txt').read_text().splitlines()
    lines[-1] = lines[-1].rsplit(',', 1)[0] + ',abc'
    (seq / 'poses.txt').write_text('\n'.join(lines) + '\n')
    out = tmp_path / 'sft.jsonl'
    assert run(['--dataset', root, '--split', 'training', '--out', out, '--report',
                tmp_path / 'r.json']) == 0
    stamps_out = {r['meta']['timestamp'] for r in read_jsonl(out)}
    assert stamps[1] not in stamps_out and stamps[2] not in stamps_out
    assert stamps[3] in stamps_out  # the default poses target does not need local_path
    err = capsys.readouterr().err
    assert 'image: truncated PNG' in err and 'calib: malformed' in err
    assert 'poses: malformed line (dropped)' in err and 'field yaw is not numeric' in err
    out_lp = tmp_path / 'sft_lp.jsonl'
    assert run(['--dataset', root, '--split', 'training', '--target', 'local_path',
                '--out', out_lp]) == 0
    assert stamps[3] not in {r['meta']['timestamp'] for r in read_jsonl(out_lp)}
    assert 'local_path: missing' in capsys.readouterr().err


def test_bad_arguments_and_atomic_output(synthetic_root, tmp_path, monkeypatch):
    with pytest.raises(SystemExit) as exc:
        run(['--dataset', synthetic_root, '--out', tmp_path / 'x.jsonl'])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        run(['--dataset', synthetic_root, '--split', 'nope', '--out', tmp_path / 'x.jsonl'])
    with pytest.raises(SystemExit):
        run(['--bag', tmp_path, '--target', 'local_path', '--out', tmp_path / 'x.jsonl'])
    out = tmp_path / 'keep.jsonl'
    out.write_text('old\n')
    calls = {'n': 0}
    real = build_sft.sft_record

    def failing(*args, **kwargs):
        calls['n'] += 1
        if calls['n'] > 3:
            raise RuntimeError('disk full')
        return real(*args, **kwargs)

    monkeypatch.setattr(build_sft, 'sft_record', failing)
    with pytest.raises(RuntimeError):
        run(['--dataset', synthetic_root, '--split', 'testing', '--out', out])
    assert out.read_text() == 'old\n'
    assert [p.name for p in tmp_path.iterdir()] == ['keep.jsonl']


def test_bag_source_builds_the_same_kind_of_records(synthetic_root, tmp_path):
    bags = sorted((synthetic_root.parent / 'bags' / 'training').iterdir())
    assert bags, 'synthetic world has no bags'
    out = tmp_path / 'bag.jsonl'
    assert run(['--bag', bags[0], '--out', out, '--limit', '10']) == 0
    records = read_jsonl(out)
    assert len(records) == 10
    for record in records:
        assert record['meta']['dataset'] == 'bag' and record['meta']['split'] == 'bag'
        assert Path(record['images'][0]).is_file()
        assert str(out) + '.images' in record['images'][0]
        assert len(parse_trajectory(record['completion'][0]['content'][0]['text'], 8)) == 8


def _window_speed(seq_dir, timestamp, half=0.1):
    """Independent of the reader: positions half a window either side of the image time
    (clipped to the poses), by linear interpolation, over the time between them."""
    ts, poses = poses_file(seq_dir / 'poses.txt')
    t = (ts - ts[0]) / 1000.0
    now = (int(timestamp) - ts[0]) / 1000.0
    lo, hi = max(now - half, t[0]), min(now + half, t[-1])
    at = [np.array([np.interp(q, t, poses[:, a]) for a in range(3)]) for q in (lo, hi)]
    return float(np.linalg.norm(at[1] - at[0]) / (hi - lo))


def test_ego_speed_records_say_the_speed_the_poses_give(synthetic_root, tmp_path):
    from offroad_vla_planner.answer_format import format_from_records

    out = tmp_path / 'speed.jsonl'
    assert run(['--dataset', synthetic_root, '--split', 'training', '--ego-speed',
                '--out', out]) == 0
    records = read_jsonl(out)
    plain = read_jsonl(tmp_path / 'plain.jsonl') if run([
        '--dataset', synthetic_root, '--split', 'training', '--out',
        tmp_path / 'plain.jsonl']) == 0 else None
    assert len(records) == len(plain) > 10
    speeds = []
    for record, other in zip(records, plain):
        meta = record['meta']
        seq_dir = synthetic_root / 'training' / meta['sequence']
        assert meta['speed'] == pytest.approx(_window_speed(seq_dir, meta['timestamp']),
                                              abs=1e-3)
        user = record['prompt'][-1]['content'][-1]['text']
        assert user.endswith('\n' + speed_sentence(meta['speed']))
        # Everything else is the record without the speed.
        assert user.split('\n')[0] == other['prompt'][-1]['content'][-1]['text']
        assert record['completion'] == other['completion'] and 'speed' not in other['meta']
        speeds.append(meta['speed'])
    # The synthetic driver slows for bends, grades and rough ground: the speed varies.
    assert 2.0 < min(speeds) < max(speeds) - 0.5 < 5.5
    contract = format_from_records(records)
    assert contract.ego_speed and contract.user_prompt == format_from_records(plain).user_prompt


def test_ego_speed_bag_records_match_the_recorded_twist(synthetic_root, tmp_path):
    """Bag frames get their speed from the pose topic's positions; the synthetic bag's
    odometry also carries the driver's true velocity, an independent check."""
    from rosbags.highlevel import AnyReader

    bag = sorted((synthetic_root.parent / 'bags' / 'training').iterdir())[0]
    out = tmp_path / 'bag.jsonl'
    report = tmp_path / 'bag.report.json'
    assert run(['--bag', bag, '--ego-speed', '--out', out, '--limit', '12',
                '--report', report]) == 0
    records = read_jsonl(out)
    assert len(records) == 12
    # The first image too: its window starts at the first pose, as the node measures it.
    assert 'no speed' not in json.dumps(json.loads(report.read_text())['skips'])
    twist = {}
    with AnyReader([bag]) as reader:
        odom = [c for c in reader.connections if c.topic == '/odom']
        for connection, stamp, raw in reader.messages(connections=odom):
            msg = reader.deserialize(raw, connection.msgtype)
            v = msg.twist.twist.linear
            twist[stamp] = float(np.linalg.norm([v.x, v.y, v.z]))
    stamps = np.array(sorted(twist))
    for record in records:
        stamp = int(record['meta']['stamp_ns']) if 'stamp_ns' in record['meta'] else None
        if stamp is None:
            stamp = int(record['meta']['timestamp']) * 1_000_000
        nearest = stamps[np.argmin(np.abs(stamps - stamp))]
        assert record['meta']['speed'] == pytest.approx(twist[nearest], rel=0.05, abs=0.05)


def test_calib_fixture_text_is_the_design_format():
    # The reader tests' hand-written calibration follows the same key order as the layout.
    assert [line.split(':')[0] for line in CALIB_TEXT.splitlines()] == \
        ['cam_K', 'cam_RT', 'lidar_R', 'lidar_T']


def test_record_lines_are_compact_json_of_plain_values(refined_records):
    from offroad_vla_training.records import format as records

    rows = refined_records[0][:20]
    lines = [records.dumps(r) for r in rows]
    assert [json.loads(line) for line in lines] == rows
    # No whitespace outside the strings (the separators are ',' and ':').
    outside = [re.sub(r'"(?:[^"\\]|\\.)*"', '""', line) for line in lines]
    assert all('\n' not in line and ' ' not in rest for line, rest in zip(lines, outside))
    # Values a caller might leave in numpy form are written as plain numbers; text is UTF-8.
    odd = {'x': np.float64(0.25), 'n': np.int64(3), 'a': np.arange(3), 'p': Path('/a/b'),
           't': 'naïve'}
    assert records.dumps(odd) == '{"x":0.25,"n":3,"a":[0,1,2],"p":"/a/b","t":"naïve"}'
