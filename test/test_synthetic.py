"""The synthetic world: ORAD-3D layout and formats (DESIGN.md section 4), read back here with
independent parsing; geometry consistency; visible bends; labelled obstacles; MCAP bags."""
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from offroad_vla_training.data.synthetic import generate_world, main

SPLITS = ('training', 'validation', 'testing')
FOLDERS = ('image_data', 'calib', 'local_path', 'scene_data', 'occupancy', 'gt_image')
LP_KEYS = {'trajectory_ins', 'trajectory_ins_past', 'trajectory_hmi', 'trajectory_hmi_past',
           'timestamp', 'curvature', 'utm_pose'}
NON_TRAVERSABLE = {2, 3, 4, 5, 7}
# Model frame (x right, y forward, z up) -> REP-103 (x forward, y left, z up).
A = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------ independent parsers

def parse_poses(path: Path):
    stamps, T = [], []
    for line in path.read_text().splitlines():
        fields = line.split(',')
        assert len(fields) == 7, line
        assert re.fullmatch(r'\d{13}', fields[0]), fields[0]
        vals = [float(v) for v in fields[1:]]
        M = np.eye(4)
        M[:3, :3] = Rotation.from_euler('xyz', vals[3:], degrees=True).as_matrix()
        M[:3, 3] = vals[:3]
        stamps.append(fields[0])
        T.append(M)
    return stamps, np.array(T)


def parse_calib(path: Path):
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(':')
        out[key.strip()] = np.array([float(v) for v in rest.split()])
    return out


def sequences(root: Path, split: str):
    return sorted(p for p in (root / split).iterdir() if p.is_dir())


def local(T, i, j):
    return (np.linalg.inv(T[i]) @ T[j])[:3, 3]


def future_at(T, stamps, i, seconds):
    """Position at time t_i + seconds (linear interpolation of poses) in frame i."""
    t = (np.array([int(s) for s in stamps]) - int(stamps[0])) / 1000.0
    pos = np.array([local(T, i, j) for j in range(len(T))])
    q = t[i] + seconds
    return np.array([np.interp(q, t, pos[:, k]) for k in range(3)])


# --------------------------------------------------------------------------- layout

def test_layout_and_formats(synthetic_root):
    names = []
    with_path = 0
    for split in SPLITS:
        seqs = sequences(synthetic_root, split)
        assert len(seqs) == 2
        for seq in seqs:
            names.append(seq.name)
            assert re.fullmatch(r'[xy]\d{4}_\d{4}', seq.name)
            for folder in FOLDERS:
                assert (seq / folder).is_dir(), folder
            stamps, T = parse_poses(seq / 'poses.txt')
            assert len(stamps) == 70
            np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)
            steps = np.diff([int(s) for s in stamps])
            assert steps.min() >= 90 and steps.max() <= 110       # ~10 Hz
            images = sorted(p.stem for p in (seq / 'image_data').glob('*.png'))
            assert images == stamps
            for folder, pattern in (('calib', '{}.txt'), ('scene_data', '{}.txt'),
                                    ('occupancy', '{}.npy'), ('gt_image', '{}_fillcolor.png')):
                have = {p.name for p in (seq / folder).iterdir()}
                assert have == {pattern.format(s) for s in stamps}, folder
            lp = {p.stem for p in (seq / 'local_path').glob('*.json')}
            assert lp <= set(stamps)
            with_path += bool(lp)

            ts = stamps[len(stamps) // 3]
            img = cv2.imread(str(seq / 'image_data' / f'{ts}.png'), cv2.IMREAD_UNCHANGED)
            assert img.shape == (144, 256, 3) and img.dtype == np.uint8
            assert img.std() > 10
            cal = parse_calib(seq / 'calib' / f'{ts}.txt')
            assert {k: v.size for k, v in cal.items()} == {'cam_K': 9, 'cam_RT': 16,
                                                           'lidar_R': 9, 'lidar_T': 3}
            K, RT = cal['cam_K'].reshape(3, 3), cal['cam_RT'].reshape(4, 4)
            assert K[0, 0] > 0 and K[2].tolist() == [0, 0, 1]
            np.testing.assert_allclose(RT[3], [0, 0, 0, 1])
            np.testing.assert_allclose(RT[:3, :3] @ RT[:3, :3].T, np.eye(3), atol=1e-6)
            occ = np.load(seq / 'occupancy' / f'{ts}.npy')
            assert occ.shape == (100, 100, 16) and occ.dtype == np.uint8
            assert set(np.unique(occ).tolist()) <= {0, 1, 2, 3, 4, 5, 6, 7, 255}
            assert (occ != 255).sum() > 5000            # the terrain surface is there
            gt = cv2.imread(str(seq / 'gt_image' / f'{ts}_fillcolor.png'), cv2.IMREAD_UNCHANGED)
            assert gt.shape == (144, 256) and set(np.unique(gt).tolist()) <= {0, 255}
            text = (seq / 'scene_data' / f'{ts}.txt').read_text()
            assert len(text.split()) > 15 and text.strip()[-1] == '.'
            for name in sorted(lp)[:3]:
                rec = json.loads((seq / 'local_path' / f'{name}.json').read_text())
                assert set(rec) == LP_KEYS
                assert rec['timestamp'] == int(name)
                for key in LP_KEYS - {'timestamp', 'curvature', 'utm_pose'}:
                    pts = np.array(rec[key], dtype=float)
                    assert pts.ndim == 2 and pts.shape[1] == 3, key
                assert len(rec['trajectory_ins']) >= 10 and len(rec['trajectory_ins_past']) >= 2
    assert len(set(names)) == len(names)
    # local_path needs 20 m of future: a slow 7 s drive (mud, bends) may have none.
    assert with_path >= 4


def test_camera_looks_forward_and_down(synthetic_root):
    seq = sequences(synthetic_root, 'training')[0]
    cal = parse_calib(next((seq / 'calib').iterdir()))
    K, RT = cal['cam_K'].reshape(3, 3), cal['cam_RT'].reshape(4, 4)

    def project(p):
        c = RT[:3, :3] @ p + RT[:3, 3]
        assert c[2] > 0
        return (K @ (c / c[2]))[:2]

    centre = -RT[:3, :3].T @ RT[:3, 3]
    assert 1.0 < centre[2] < 2.0                                    # ~1.5 m above ground
    u, v = project(np.array([0.0, 8.0, 0.0]))                       # road ahead: lower half
    assert abs(u - K[0, 2]) < 1 and v > K[1, 2] + 10
    u, v = project(np.array([3.0, 1000.0, centre[2]]))              # horizon above centre
    assert v < K[1, 2] and u > K[0, 2]                              # +x is right


def test_local_path_comes_from_poses(synthetic_root):
    checked = 0
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            kept, last = [0], T[0, :3, 3]
            for j in range(1, len(T)):
                if np.linalg.norm(T[j, :3, 3] - last) > 2.0:
                    kept.append(j)
                    last = T[j, :3, 3]
            for i, ts in enumerate(stamps):
                path = seq / 'local_path' / f'{ts}.json'
                fut = [j for j in kept if j > i]
                past = [j for j in kept if j <= i]
                assert path.exists() == (len(fut) >= 10 and len(past) >= 2), ts
                if not path.exists():
                    continue
                rec = json.loads(path.read_text())
                want = np.array([local(T, i, j) for j in fut])
                np.testing.assert_allclose(rec['trajectory_ins'], want, atol=1e-4)
                got_past = np.array(rec['trajectory_ins_past'])
                np.testing.assert_allclose(got_past, [local(T, i, j) for j in past][-len(
                    got_past):], atol=1e-4)
                shift = np.array(rec['trajectory_hmi']) - want
                assert np.ptp(shift, axis=0).max() < 1e-5 and abs(shift[0, 1]) < 1e-5
                checked += 1
    assert checked >= 30


def test_motion_statistics_like_real_data(synthetic_root, real_data_dir):
    spans, lat, zr = [], [], []
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            for i in range(0, 30, 5):
                pts = np.array([future_at(T, stamps, i, 0.5 * k) for k in range(1, 9)])
                step = np.linalg.norm(np.diff(np.vstack([[0, 0, 0], pts])[:, :2], axis=0),
                                      axis=1)
                assert step.min() > 1.0 and step.max() < 2.8       # 2-5.5 m/s
                spans.append(step.sum())
                lat.append(pts[-1, 0])
                zr.append(np.ptp(np.r_[0.0, pts[:, 2]]))
    assert 12.0 <= np.median(spans) <= 20.0
    assert 0.02 < np.median(zr) < 2.0 and max(zr) < 4.0
    real = [json.loads(line) for line in
            (real_data_dir / 'test_frames_claude_haiku_outputs.jsonl').open()]
    real_step = np.median([np.linalg.norm(np.diff(np.array(r['gt_points'])[:, :2], axis=0),
                                          axis=1).mean() for r in real])
    assert abs(np.median(spans) / 8 - real_step) < 0.5     # ~2 m per 0.5 s like the real
    assert np.percentile(np.abs(lat), 90) < 12.0


# ------------------------------------------------------------------------ the image

def _mask_centroid(mask, lo=0.5, hi=0.8):
    h = mask.shape[0]
    band = mask[int(lo * h):int(hi * h)] > 0
    ys, xs = np.nonzero(band)
    return xs.mean() - mask.shape[1] / 2 if xs.size else 0.0


def test_bends_are_visible_in_the_images(synthetic_root):
    agree = total = 0
    contrast = []
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            for i in range(0, 40, 3):
                ahead = future_at(T, stamps, i, 3.0)
                lateral = ahead[0] / max(ahead[1], 1.0)
                mask = cv2.imread(str(seq / 'gt_image' / f'{stamps[i]}_fillcolor.png'), 0)
                img = cv2.imread(str(seq / 'image_data' / f'{stamps[i]}.png')).astype(float)
                lower = slice(mask.shape[0] // 2, None)
                on, off = mask[lower] > 0, mask[lower] == 0
                contrast.append(np.abs(img[lower][on].mean(0) - img[lower][off].mean(0)).max())
                if abs(lateral) < 0.12:
                    continue
                total += 1
                agree += np.sign(_mask_centroid(mask, 0.45, 0.7)) == np.sign(lateral)
    assert total >= 15
    assert agree / total >= 0.9, (agree, total)
    assert np.median(contrast) > 25       # the track stands out from what is around it


def test_ground_truth_path_lies_on_the_rendered_track(synthetic_root):
    inside = total = 0
    for seq in sequences(synthetic_root, 'validation'):
        stamps, T = parse_poses(seq / 'poses.txt')
        for i in range(0, 50, 5):
            cal = parse_calib(seq / 'calib' / f'{stamps[i]}.txt')
            K, RT = cal['cam_K'].reshape(3, 3), cal['cam_RT'].reshape(4, 4)
            mask = cv2.imread(str(seq / 'gt_image' / f'{stamps[i]}_fillcolor.png'), 0)
            for j in range(i + 1, len(T)):
                p = local(T, i, j)
                if not 5.0 < p[1] < 14.0:
                    continue
                c = RT[:3, :3] @ p + RT[:3, 3]
                u, v = (K @ (c / c[2]))[:2]
                if 0 <= u < mask.shape[1] and 0 <= v < mask.shape[0]:
                    total += 1
                    inside += mask[int(v), int(u)] > 0
    assert total > 50 and inside / total > 0.95, (inside, total)


def test_slope_changes_are_visible(synthetic_root):
    # Uphill ahead lifts the far end of the track in the image; downhill drops it.
    zs, tops = [], []
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            for i in range(0, 40, 2):
                mask = cv2.imread(str(seq / 'gt_image' / f'{stamps[i]}_fillcolor.png'), 0)
                rows = np.nonzero((mask[:, 64:192] > 0).any(axis=1))[0]
                if rows.size:
                    ahead = future_at(T, stamps, i, 4.0)
                    zs.append(ahead[2] / max(ahead[1], 1.0))
                    tops.append(rows.min())
    corr = np.corrcoef(zs, tops)[0, 1]
    assert corr < -0.5, corr


def test_obstacles_on_the_way_are_visible(synthetic_root):
    seen = 0
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            world = json.loads((seq / 'synthetic_world.json').read_text())
            for ob in (o for o in world['obstacles'] if o['on_track'] and o['kind'] == 'rock'):
                for i in range(len(T)):
                    inv = np.linalg.inv(T[i])
                    p = inv[:3, :3] @ np.array(ob['centre']) + inv[:3, 3]
                    if not 6.0 < p[1] < 14.0:
                        continue
                    cal = parse_calib(seq / 'calib' / f'{stamps[i]}.txt')
                    K, RT = cal['cam_K'].reshape(3, 3), cal['cam_RT'].reshape(4, 4)
                    c = RT[:3, :3] @ (p + [0, 0, 0.5 * ob['height']]) + RT[:3, 3]
                    u, v = (K @ (c / c[2]))[:2].astype(int)
                    mask = cv2.imread(str(seq / 'gt_image' / f'{stamps[i]}_fillcolor.png'), 0)
                    img = cv2.imread(str(seq / 'image_data' / f'{stamps[i]}.png')).astype(float)
                    track = img[mask > 0].mean(axis=0)
                    assert mask[v, u] == 0                   # not drivable where the rock is
                    assert np.abs(img[v, u] - track).max() > 20  # and it looks different
                    seen += 1
    assert seen >= 5


def test_captions_are_generic(synthetic_root):
    agree = total = 0
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            style = json.loads((seq / 'synthetic_world.json').read_text())['style']
            for i, ts in enumerate(stamps[:40]):
                text = (seq / 'scene_data' / f'{ts}.txt').read_text().lower()
                assert any(w in text for w in ('weather', 'sky', 'fog', 'haz', 'snow', 'cold',
                                               'day', 'visibility', 'cloud'))
                if style['surface'] in ('dirt', 'gravel', 'mud'):
                    assert style['surface'] in text or 'earthen' in text or 'stony' in text
                said = ('left' in text) - ('right' in text)
                if said:
                    total += 1
                    agree += np.sign(future_at(T, stamps, i, 4.0)[0]) == -said
    assert total >= 10
    assert 0.2 <= agree / total <= 0.8, (agree, total)   # chance level, not a motion signal


# ------------------------------------------------------------------------ occupancy

def _column_labels(occ, x, y):
    i, j = int((x + 25.0) / 0.5), int((y - 5.7) / 0.5)
    if not (0 <= i < 100 and 0 <= j < 100):
        return None
    return set(occ[i, j][occ[i, j] != 255].tolist())


def test_occupancy_labels_obstacles_and_keeps_the_path_clear(synthetic_root):
    found = {}
    on_track = 0
    for split in SPLITS:
        for seq in sequences(synthetic_root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            world = json.loads((seq / 'synthetic_world.json').read_text())
            on_track += sum(o['on_track'] for o in world['obstacles'])
            for i in range(0, 70, 10):
                occ = np.load(seq / 'occupancy' / f'{stamps[i]}.npy')
                inv = np.linalg.inv(T[i])
                for ob in world['obstacles']:
                    p = inv[:3, :3] @ np.array(ob['centre']) + inv[:3, 3]
                    labels = _column_labels(occ, p[0], p[1])
                    if (labels is None or abs(p[0]) > 24 or not 6.5 < p[1] < 55
                            or not -2.5 < p[2] < 4.5):
                        continue
                    assert ob['label'] in labels, (seq.name, i, ob)
                    found[ob['kind']] = found.get(ob['kind'], 0) + 1
                # The drive's own future path runs over traversable columns only.
                for j in range(i + 1, len(T)):
                    p = local(T, i, j)
                    labels = _column_labels(occ, p[0], p[1])
                    if labels:
                        lowest = occ[int((p[0] + 25) / 0.5), int((p[1] - 5.7) / 0.5)]
                        first = lowest[lowest != 255][0]
                        assert first not in NON_TRAVERSABLE, (seq.name, i, j, first)
    assert on_track >= 2
    assert found.get('rock', 0) > 5 and found.get('water', 0) > 0


# ------------------------------------------------------------------------ determinism & CLI

def _digest(root: Path):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob('*'))
            if p.is_file()}


def test_deterministic_per_seed(tmp_path):
    kw = dict(scenes={'training': 1}, frames=12, width=64, height=48, splits=('training',))
    a = generate_world(tmp_path / 'a', seed=3, **kw)
    b = generate_world(tmp_path / 'b', seed=3, **kw)
    c = generate_world(tmp_path / 'c', seed=4, **kw)
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db and len(da) > 60
    assert da.keys() != dc.keys() or da != dc


def test_bad_arguments_name_the_field(tmp_path):
    with pytest.raises(ValueError, match='frames'):
        generate_world(tmp_path, frames=1)
    with pytest.raises(ValueError, match='bag_image'):
        generate_world(tmp_path, bag_image='png')
    with pytest.raises(ValueError, match='scenes'):
        generate_world(tmp_path, scenes=(1, 2))
    with pytest.raises(ValueError, match='image size'):
        generate_world(tmp_path, width=4)


def test_cli_writes_a_world(tmp_path, capsys):
    rc = main(['--out', str(tmp_path / 'w'), '--scenes', '1', '--frames', '8', '--seed', '1',
               '--width', '48', '--height', '32', '--splits', 'testing', '--bags',
               str(tmp_path / 'b'), '--bag-image', 'compressed'])
    assert rc == 0
    seq = sequences(tmp_path / 'w', 'testing')
    assert len(seq) == 1 and len(list((seq[0] / 'image_data').iterdir())) == 8
    assert 'testing/' in capsys.readouterr().err
    bag = tmp_path / 'b' / 'testing' / seq[0].name
    assert (bag / 'metadata.yaml').is_file() and (bag / f'{seq[0].name}.mcap').is_file()
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == '/camera/image_raw/compressed']
        assert conns and conns[0].msgtype == 'sensor_msgs/msg/CompressedImage'
        msgs = [reader.deserialize(raw, c.msgtype)
                for c, _, raw in reader.messages(connections=conns)]
    assert len(msgs) == 8 and msgs[0].format == 'jpeg'
    img = cv2.imdecode(np.frombuffer(msgs[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (32, 48, 3)
    with pytest.raises(SystemExit):
        main(['--out', str(tmp_path / 'x'), '--frames', '1'])


# ------------------------------------------------------------------------------ bags

def _bag_dir(synthetic_root, split, name):
    return synthetic_root.parent / 'bags' / split / name


def test_bag_matches_orad_drive_rosbags(synthetic_root):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    seq = sequences(synthetic_root, 'training')[1]
    stamps, T = parse_poses(seq / 'poses.txt')
    bag = _bag_dir(synthetic_root, 'training', seq.name)
    meta = (bag / 'metadata.yaml').read_text()
    assert 'storage_identifier: mcap' in meta and 'version: 9' in meta
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {'/camera/image_raw': 'sensor_msgs/msg/Image',
                         '/camera/camera_info': 'sensor_msgs/msg/CameraInfo',
                         '/odom': 'nav_msgs/msg/Odometry', '/tf': 'tf2_msgs/msg/TFMessage'}
        msgs = {}
        for conn, t_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            msgs.setdefault(conn.topic, []).append((t_ns, msg))
    images = msgs['/camera/image_raw']
    stamp_ns = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, m in images]
    assert stamp_ns == [int(s) * 10 ** 6 for s in stamps]
    assert all(t == s for (t, _), s in zip(images, stamp_ns))
    im0 = images[5][1]
    assert (im0.encoding, im0.height, im0.width, im0.header.frame_id) == ('rgb8', 144, 256,
                                                                          'camera')
    png = cv2.cvtColor(cv2.imread(str(seq / 'image_data' / f'{stamps[5]}.png')),
                       cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(np.asarray(im0.data).reshape(144, 256, 3), png)
    info = msgs['/camera/camera_info'][0][1]
    cal = parse_calib(seq / 'calib' / f'{stamps[0]}.txt')
    np.testing.assert_allclose(info.k, cal['cam_K'])

    odom = msgs['/odom']
    t_odom = np.array([m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, m in odom])
    dt = np.diff(t_odom)
    assert np.all(dt == 20_000_000)                                 # 50 Hz
    assert t_odom[0] <= stamp_ns[0] and t_odom[-1] >= stamp_ns[-1] - 20_000_000
    assert {(m.header.frame_id, m.child_frame_id) for _, m in odom} == {('odom', 'base_link')}
    tf = msgs['/tf']
    assert len(tf) == len(odom)
    assert tf[0][1].transforms[0].header.frame_id == 'odom'
    assert tf[0][1].transforms[0].child_frame_id == 'base_link'
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                    for _, m in odom])
    quat = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                      m.pose.pose.orientation.z, m.pose.pose.orientation.w] for _, m in odom])
    # Model-frame poses.txt, seen in REP-103: A T A^T.
    for k in range(0, len(stamps), 7):
        s = stamp_ns[k]
        want = A @ T[k, :3, 3]
        got = np.array([np.interp(s, t_odom, pos[:, c]) for c in range(3)])
        np.testing.assert_allclose(got, want, atol=0.01)
        near = int(np.argmin(np.abs(t_odom - s)))
        R_ros = Rotation.from_quat(quat[near]).as_matrix()
        R_want = A @ T[k, :3, :3] @ A.T
        ang = np.degrees(Rotation.from_matrix(R_ros.T @ R_want).magnitude())
        assert ang < 0.5
    # Moving forward is +x in REP-103 and the twist says so.
    assert pos[-1, 0] > 10 and odom[20][1].twist.twist.linear.x > 2.0


def test_bag_readable_with_mcap_ros2(synthetic_root):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    seq = sequences(synthetic_root, 'testing')[0]
    stamps, T = parse_poses(seq / 'poses.txt')
    path = _bag_dir(synthetic_root, 'testing', seq.name) / f'{seq.name}.mcap'
    counts = {}
    last_odom = None
    with path.open('rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/odom':
                last_odom = (message.log_time, decoded)
    assert counts['/camera/image_raw'] == 70 and counts['/camera/camera_info'] == 70
    assert counts['/odom'] == counts['/tf'] >= 5 * 69
    t_last, msg = last_odom
    t_end = int(stamps[-1]) * 10 ** 6
    assert t_end - 20_000_000 < t_last <= t_end
    want = A @ T[-1, :3, 3]
    got = np.array([msg.pose.pose.position.x, msg.pose.pose.position.y,
                    msg.pose.pose.position.z])
    assert np.linalg.norm(got - want) < 0.12       # within one 20 ms odometry step


# ------------------------------------------------------------------ the demo's world options

def test_pose_tail_gives_every_image_its_future(tmp_path):
    from offroad_vla_training.data.orad3d import OradDataset

    root = generate_world(tmp_path / 'w', scenes={'training': 2, 'testing': 1},
                          frames={'training': 6, 'testing': 3}, width=64, height=48,
                          splits=('training', 'testing'), pose_tail_s=8.6, frame_ms=200,
                          bags_dir=tmp_path / 'b', bag_splits=('testing',))
    for split, n in (('training', 6), ('testing', 3)):
        for seq in sequences(root, split):
            stamps, T = parse_poses(seq / 'poses.txt')
            images = sorted(p.stem for p in (seq / 'image_data').glob('*.png'))
            assert images == stamps[:n]                     # images first, poses run on
            assert (int(stamps[-1]) - int(stamps[n - 1])) / 1000.0 >= 8.0
            steps = np.diff([int(s) for s in stamps])
            assert steps.min() >= 190 and steps.max() <= 210   # 5 Hz
            # local_path only for image frames (once there are 2 m of past).
            lp = {p.stem for p in (seq / 'local_path').glob('*.json')}
            assert lp <= set(images) and (images[-1] in lp or n < 6)
            assert {p.stem for p in (seq / 'occupancy').iterdir()} == set(images)
    frames = list(OradDataset(root).iter_frames('training'))
    assert len(frames) == 2 * 6                              # every image has 4 s of future
    assert [p.name for p in (tmp_path / 'b').iterdir()] == ['testing']


def test_splits_are_balanced_between_left_and_right_turns(tmp_path):
    from offroad_vla_training.data.synthetic import (CLEAR_TURN_M, make_planned, plan_world,
                                                     turn_and_slope_counts)

    plans = plan_world({'testing': 12}, 3, seed=5, splits=('testing',), width=64, height=48,
                       pose_tail_s=8.6, frame_ms=200)
    assert any(p.mirror for p in plans) and not all(p.mirror for p in plans)
    lr = ud = clear = 0
    for plan in plans:
        drive = make_planned(plan, plan_only=True)
        d_lr, d_ud = turn_and_slope_counts(drive)
        lr, ud = lr + d_lr, ud + d_ud
        clear += int(np.sum(np.abs(drive.future_ends()[:, 0]) > CLEAR_TURN_M))
    assert clear >= 10 and abs(lr) <= 3 and abs(ud) <= 3
    # Mirroring turns the other way and keeps everything else.
    plan = plans[0]
    import dataclasses
    a = make_planned(dataclasses.replace(plan, mirror=False))
    b = make_planned(dataclasses.replace(plan, mirror=True))
    ea, eb = a.future_ends(), b.future_ends()
    np.testing.assert_allclose(eb[:, 0], -ea[:, 0], atol=0.15)
    np.testing.assert_allclose(eb[:, 1], ea[:, 1], atol=0.05)
    assert a.style == b.style and a.timestamps == b.timestamps


def test_speed_is_set_by_what_the_driver_sees():
    from offroad_vla_training.data.synthetic_drive import SPEED_RANGE, SURFACE_SPEED, speed_profile

    n = 2000
    flat = speed_profile(np.zeros(n), np.zeros(n), 'dirt', 0.0)
    np.testing.assert_allclose(flat, SURFACE_SPEED['dirt'])
    assert speed_profile(np.zeros(n), np.zeros(n), 'mud', 0.0)[0] < flat[0]
    assert speed_profile(np.zeros(n), np.zeros(n), 'dirt', 0.15)[0] < flat[0]
    # A bend 8 m ahead slows the vehicle before it reaches it; so does a steep grade.
    kappa = np.zeros(n)
    kappa[1080:1300] = 0.08
    v = speed_profile(kappa, np.zeros(n), 'dirt', 0.0)
    assert v[1000] < flat[0] - 1.0 and v[500] == pytest.approx(flat[0])
    grade = np.zeros(n)
    grade[1050:1400] = 0.1
    assert speed_profile(np.zeros(n), grade, 'dirt', 0.0)[1000] < flat[0] - 1.0
    worst = speed_profile(np.full(n, 0.1), np.full(n, 0.12), 'mud', 0.18)
    assert worst.min() >= SPEED_RANGE[0]


def test_parallel_writers_write_the_same_world(tmp_path):
    kw = dict(scenes={'training': 3}, frames=4, width=48, height=32, splits=('training',),
              pose_tail_s=5.0, frame_ms=200, seed=2)
    one = generate_world(tmp_path / 'one', workers=1, **kw)
    two = generate_world(tmp_path / 'two', workers=2, **kw)
    assert _digest(one) == _digest(two)
