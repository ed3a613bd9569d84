"""ORAD-3D reader: layout, ground truth from poses.txt and local_path, corrupt inputs."""
import json

import numpy as np
import pytest

from offroad_vla_training.data import orad3d
from offroad_vla_training.data.frames import SkipReport

from orad_mini import CALIB_TEXT, drive, pose_T, write_sequence


def gt_from_poses(ts, poses, i, n=8, dt=0.5):
    """Independent ground truth: loop over query times, interpolate the world position
    linearly between the bracketing poses, then inv(T_i) @ p."""
    T_i = pose_T(poses[i])
    t = ts / 1000.0
    out = []
    for k in range(1, n + 1):
        q = t[i] + k * dt
        j = int(np.searchsorted(t, q, side='right')) - 1
        if j >= len(t) - 1:
            if abs(t[-1] - q) > 1e-9:
                return None
            p = poses[-1, :3]
        else:
            w = (q - t[j]) / (t[j + 1] - t[j])
            p = (1 - w) * poses[j, :3] + w * poses[j + 1, :3]
        out.append((np.linalg.inv(T_i) @ np.append(p, 1.0))[:3])
    return np.array(out)


@pytest.fixture
def mini(tmp_path):
    root = tmp_path / 'ORAD-3D'
    ts, poses = drive(70, yaw_rate_deg=np.linspace(-10, 14, 70), pitch_deg=-3.0, jitter_ms=7,
                      seed=1)
    write_sequence(root, 'training', 'y0613_1509', ts, poses)
    ts2, poses2 = drive(50, yaw_rate_deg=0.0, pitch_deg=2.0, seed=2)
    write_sequence(root, 'training', 'x2021_0223_1310', ts2, poses2)
    write_sequence(root, 'testing', 'y0609_1937', ts2, poses2)
    return root, {'y0613_1509': (ts, poses), 'x2021_0223_1310': (ts2, poses2)}


def test_splits_sequences_and_unknown_names(mini):
    root, _ = mini
    ds = orad3d.OradDataset(root)
    assert ds.splits == ['training', 'testing']
    assert ds.sequences('training') == ['x2021_0223_1310', 'y0613_1509']
    with pytest.raises(ValueError, match="split 'validation' not found"):
        ds.sequences('validation')
    with pytest.raises(ValueError, match='target must be one of'):
        next(ds.iter_frames('training', target='hmi'))
    with pytest.raises(ValueError, match='not a folder'):
        orad3d.OradDataset(root / 'nope')


def test_poses_target_equals_independent_ground_truth(mini):
    root, drives = mini
    report = SkipReport()
    frames = list(orad3d.OradDataset(root).iter_frames('training', report=report))
    assert len(frames) == report.kept
    checked = 0
    for frame in frames:
        ts, poses = drives[frame.sequence]
        i = int(np.flatnonzero(ts == int(frame.timestamp))[0])
        expected = gt_from_poses(ts, poses, i)
        assert expected is not None
        np.testing.assert_allclose(frame.waypoints, expected, atol=1e-6)
        checked += 1
        assert frame.waypoints.shape == (8, 3) and frame.dt == 0.5 and frame.target == 'poses'
        assert frame.image_path.is_absolute() and frame.image_path.suffix == '.png'
        assert frame.caption == 'A dirt road under a grey sky.'
        np.testing.assert_allclose(frame.calib.K, [[500, 0, 320], [0, 500, 180], [0, 0, 1]])
        assert frame.calib.RT.shape == (4, 4) and frame.calib.lidar_T.tolist() == [0, 0, 1.8]
        assert frame.occupancy_path.name == f'{frame.timestamp}.npy'
        assert frame.key == f'training_{frame.sequence}_{frame.timestamp}'
    # Every frame without 4 s of future is skipped and counted; all others are kept.
    expected_kept = 0
    for ts, poses in drives.values():
        expected_kept += sum(gt_from_poses(ts, poses, i) is not None for i in range(len(ts)))
    assert checked == expected_kept
    assert report.counts['insufficient future'] == 70 + 50 - expected_kept
    # Driving forward at 4 m/s: 2 m ahead after 0.5 s, monotone forward progress.
    assert np.all(np.diff(frames[0].waypoints[:, 1]) > 1.5)


def test_local_path_target_is_index_spaced_trajectory_ins(mini):
    root, _ = mini
    report = SkipReport()
    frames = list(orad3d.OradDataset(root).iter_frames('training', target='local_path',
                                                       report=report))
    assert frames and report.counts['local_path: missing'] > 0  # frames near the end have none
    for frame in frames[:10]:
        data = json.loads(frame.extra['local_path'].read_text())
        ins = np.array(data['trajectory_ins'])
        idx = [round(k * (len(ins) - 1) / 7) for k in range(8)]
        np.testing.assert_allclose(frame.waypoints, ins[idx])
        assert frame.target == 'local_path'


def test_pose_helpers_match_explicit_matrices():
    rpy = np.array([[3.0, -4.0, 30.0], [0.0, 0.0, 90.0]])
    xyz = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    T = orad3d.pose_matrix(xyz, rpy)
    assert T.shape == (2, 4, 4)
    # 'xyz' extrinsic: R = Rz(yaw) Ry(pitch) Rx(roll).
    r, p, y = np.radians(rpy[0])
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(T[0, :3, :3], Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], xyz[0])
    # Yaw +90 deg turns forward (+y) into -x and the right side (+x) into +y.
    T_j = orad3d.pose_matrix([0.0, 0.0, 0.0], [0, 0, 0])
    ahead = orad3d.pose_matrix([1.0, 0.0, 0.0], [0, 0, 90])
    np.testing.assert_allclose(orad3d.relative_position(ahead, T_j), [0, 1, 0], atol=1e-12)
    right = orad3d.pose_matrix([0.0, -1.0, 0.0], [0, 0, 90])
    np.testing.assert_allclose(orad3d.relative_position(right, T_j), [1, 0, 0], atol=1e-12)


def test_read_calib_names_the_bad_line(tmp_path):
    path = tmp_path / 'c.txt'
    path.write_text(CALIB_TEXT)
    calib = orad3d.read_calib(path)
    assert calib.lidar_R.shape == (3, 3)
    path.write_text(CALIB_TEXT.replace('cam_K: 500 0 320', 'cam_K: 500 zero 320'))
    with pytest.raises(ValueError, match='calib line 1: cam_K has a non-numeric value'):
        orad3d.read_calib(path)
    path.write_text(CALIB_TEXT.replace(' 0 0 0 1\n', ' 0 0 0\n', 1))
    with pytest.raises(ValueError, match='cam_RT needs 16 values, got 15'):
        orad3d.read_calib(path)
    path.write_text('lidar_T: 0 0 1\n')
    with pytest.raises(ValueError, match='missing cam_K'):
        orad3d.read_calib(path)
    path.write_text(CALIB_TEXT + 'garbage line\n')
    with pytest.raises(ValueError, match='calib line 5: expected "key: values"'):
        orad3d.read_calib(path)


def test_png_check_is_structural(tmp_path):
    from orad_mini import png_bytes

    data = png_bytes(40, 20)
    good = tmp_path / 'a.png'
    good.write_bytes(data)
    assert orad3d.png_problem(good) is None
    cut = tmp_path / 'b.png'
    cut.write_bytes(data[:len(data) // 2])
    assert 'truncated' in orad3d.png_problem(cut)
    junk = tmp_path / 'c.png'
    junk.write_bytes(b'GIF89a' + bytes(100))
    assert 'not a PNG' in orad3d.png_problem(junk)


def test_corrupt_inputs_are_skipped_with_reasons(mini, capsys):
    root, drives = mini
    seq = root / 'training' / 'y0613_1509'
    ts, _ = drives['y0613_1509']
    victims = {'png': str(ts[3]), 'calib': str(ts[4]), 'pose': str(ts[45]),
               'lp': str(ts[2])}
    png = seq / 'image_data' / f"{victims['png']}.png"
    png.write_bytes(png.read_bytes()[:-40])
    calib = seq / 'calib' / f"{victims['calib']}.txt"
    calib.write_text(CALIB_TEXT.replace('cam_RT: 1 0 0', 'cam_RT: 1 O 0'))
    lines = (seq / 'poses.txt').read_text().splitlines()
    fields = lines[45].split(',')
    fields[4] = 'nan?'
    lines[45] = ','.join(fields)
    (seq / 'poses.txt').write_text('\n'.join(lines) + '\n')
    (seq / 'local_path' / f"{victims['lp']}.json").unlink()
    # An image whose poses window covers the broken line has an untrustworthy target.
    covered = {str(t) for t in ts if int(t) <= int(victims['pose']) <= int(t) + 4000}

    ds = orad3d.OradDataset(root)
    report = SkipReport()
    keys = {f.timestamp for f in ds.iter_frames('training', report=report,
                                                sequences=['y0613_1509'])}
    assert victims['png'] not in keys and victims['calib'] not in keys
    assert not keys & covered
    assert victims['lp'] in keys  # the poses target does not need local_path
    assert report.counts['image: truncated PNG'] == 1
    assert report.counts['calib: malformed'] == 1
    assert report.counts['poses: malformed line (dropped)'] == 1
    with_future = {t for t in covered if int(t) + 4000 <= int(ts[-1])}
    assert len(with_future) >= 5
    assert report.counts['poses: malformed line within the future window'] == len(with_future)
    reasons = dict(report.examples)
    assert 'roll is not numeric' in reasons['training_y0613_1509/poses.txt']
    assert 'cam_RT has a non-numeric value' in reasons[f"training_y0613_1509_{victims['calib']}"]
    assert len(keys) == 4  # frames 0..5 but the two corrupt ones; later ones cover the bad line

    lp_report = SkipReport()
    lp_keys = {f.timestamp for f in ds.iter_frames('training', target='local_path',
                                                   report=lp_report, sequences=['y0613_1509'])}
    # local_path targets do not depend on poses.txt.
    assert victims['lp'] not in lp_keys and str(ts[10]) in lp_keys and str(ts[10]) in covered
    assert lp_report.counts['local_path: missing'] >= 1
    summary = lp_report.summary()
    assert 'local_path: missing' in summary and 'image: truncated PNG' in summary


def test_unreadable_poses_file_skips_the_sequence_only(mini):
    root, _ = mini
    (root / 'training' / 'y0613_1509' / 'poses.txt').write_text('not,a,pose\n')
    report = SkipReport()
    frames = list(orad3d.OradDataset(root).iter_frames('training', report=report))
    assert {f.sequence for f in frames} == {'x2021_0223_1310'}
    assert report.counts['poses: unreadable'] == 70


def test_light_pass_reads_geometry_only(mini):
    root, _ = mini
    full = list(orad3d.OradDataset(root).iter_frames('training'))
    light = list(orad3d.OradDataset(root).iter_frames('training', light=True))
    assert [f.key for f in light] == [f.key for f in full]
    assert all(f.calib is None and f.caption == '' for f in light)
    np.testing.assert_allclose(light[3].waypoints, full[3].waypoints)


def test_target_batches_equal_the_light_frames(mini):
    root, _ = mini
    ds = orad3d.OradDataset(root)
    light = list(ds.iter_frames('training', light=True))
    batches = list(ds.iter_targets('training'))
    assert [name for name, _, _ in batches] == sorted({f.sequence for f in light})
    keys = [k for _, ks, _ in batches for k in ks]
    assert keys == [f.key for f in light]
    np.testing.assert_array_equal(np.concatenate([w for _, _, w in batches]),
                                  np.stack([f.waypoints for f in light]))


def test_poses_header_line_and_bad_lines(mini, tmp_path):
    root, _ = mini
    path = root / 'training' / 'y0613_1509' / 'poses.txt'
    clean = orad3d.read_poses(path)
    assert clean.problems == [] and len(clean.bad_ms) == 0 and len(clean) > 10
    # A header line is ignored: the same numbers.
    other = tmp_path / 'poses.txt'
    other.write_text('ts,x,y,z,roll,pitch,yaw\n' + path.read_text())
    headed = orad3d.read_poses(other)
    np.testing.assert_array_equal(headed.ts_ms, clean.ts_ms)
    np.testing.assert_array_equal(headed.xyz, clean.xyz)
    np.testing.assert_array_equal(headed.rpy_deg, clean.rpy_deg)
    # A bad line is dropped and named, its timestamp kept when readable.
    lines = path.read_text().splitlines()
    for bad, kept_ts in ((lines[3].replace(',', ',x', 1), True), (lines[3] + ',7', True),
                         (lines[2], True)):
        other.write_text('\n'.join(lines[:3] + [bad] + lines[4:]))
        poses = orad3d.read_poses(other)
        assert len(poses.problems) == 1 and poses.problems[0].startswith('line 4: ')
        assert len(poses) == len(clean) - 1 and len(poses.bad_ms) == int(kept_ts)


def test_each_frame_carries_its_own_calibration_file(mini):
    root, _ = mini
    for frame in orad3d.OradDataset(root).iter_frames('training'):
        calib = orad3d.read_calib(
            root / 'training' / frame.sequence / 'calib' / f'{frame.timestamp}.txt')
        np.testing.assert_array_equal(frame.calib.K, calib.K)
        np.testing.assert_array_equal(frame.calib.RT, calib.RT)
