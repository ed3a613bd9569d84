"""rosbag2 / MCAP drives -> Frame records: geometry against closed-form motion, every pose source
and storage, skips, image extraction, topic selection, truncated and corrupt bags."""
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import (analytic_future, base_image, image_for,  # noqa: E402
                        write_arc_bag)

from offroad_vla_planner.trajectory import ros_to_model  # noqa: E402
from offroad_vla_training.bags import (BagReadError, interpolate_poses,  # noqa: E402
                                       iter_bag_frames, ms_timestamp, quat_rotate,
                                       read_bag_frames, select_topics, slerp)
from offroad_vla_training.frames import SkipReport  # noqa: E402

START_NS = 1_700_000_000_000_000_000


def _t0(frame) -> float:
    return (frame.extra['stamp_ns'] - START_NS) / 1e9


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """The same arc drive recorded several ways."""
    root = tmp_path_factory.mktemp('bags')
    made = {}
    for name, kw in {'odom': {}, 'pose': {'pose_kind': 'pose'}, 'tf': {'pose_kind': 'tf'},
                     'jpeg': {'image_kind': 'jpeg'}, 'sqlite': {'storage': 'sqlite3'}}.items():
        write_arc_bag(root / name, **kw)
        made[name] = root / name
    bare = root / 'bare' / 'drive.mcap'
    bare.parent.mkdir()
    shutil.copy(next(made['jpeg'].glob('*.mcap')), bare)
    made['bare'] = bare
    return made


def _frames(path, out, **kw):
    report = SkipReport()
    frames = list(iter_bag_frames(path, out, report=report, **kw))
    return frames, report


def test_arc_on_slope_matches_analytic_future(bags, tmp_path):
    frames, report = _frames(bags['odom'], tmp_path)
    # 8 s of images at 10 Hz, a 4 s horizon: the first 40 images have a full future.
    assert report.kept == len(frames) == 40
    assert report.counts == {'not enough future': 40}
    worst = 0.0
    for frame in frames:
        expected = ros_to_model(analytic_future(_t0(frame)))
        assert frame.waypoints.shape == (8, 3)
        worst = max(worst, float(np.abs(frame.waypoints - expected).max()))
    assert worst < 0.01
    # A left turn (REP-103 +y) is negative x in the model frame; the vehicle moves forward (+y).
    final = frames[0].waypoints[-1]
    assert final[0] < -5.0 and final[1] > 15.0
    assert frames[0].timestamp == ms_timestamp(frames[0].extra['stamp_ns'])
    assert len(frames[0].timestamp) == 13 and frames[0].timestamp.isdigit()
    assert frames[0].dataset == 'bag' and frames[0].sequence == 'odom'


def test_pose_stamped_tf_sqlite_and_bare_mcap_give_the_same_waypoints(bags, tmp_path):
    reference, _ = _frames(bags['odom'], tmp_path / 'ref')
    for name in ('pose', 'tf', 'sqlite', 'jpeg', 'bare'):
        frames, report = _frames(bags[name], tmp_path / name)
        assert [f.timestamp for f in frames] == [f.timestamp for f in reference], name
        for ours, ref in zip(frames, reference):
            np.testing.assert_allclose(ours.waypoints, ref.waypoints, atol=1e-6, err_msg=name)


def test_raw_images_are_lossless_png_and_jpeg_bytes_are_kept(bags, tmp_path):
    frames, _ = _frames(bags['odom'], tmp_path)
    base = base_image(64, 48)
    for index in (0, 17):
        path = frames[index].image_path
        assert path == tmp_path / 'odom' / f'{frames[index].timestamp}.png'
        rgb = cv2.imread(str(path))[..., ::-1]
        np.testing.assert_array_equal(rgb, image_for(index + 1, base))
    mtime = frames[0].image_path.stat().st_mtime_ns
    again, _ = _frames(bags['odom'], tmp_path)  # extracted once: the file is reused
    assert again[0].image_path.stat().st_mtime_ns == mtime

    jpeg, _ = _frames(bags['bare'], tmp_path)
    data = jpeg[3].image_path.read_bytes()
    assert jpeg[3].image_path.suffix == '.jpg' and data[:3] == b'\xff\xd8\xff'
    ok, expected = cv2.imencode('.jpg', image_for(4, base)[..., ::-1])
    assert data == expected.tobytes()  # written as recorded, not re-encoded


def test_calibration_from_camera_info_and_tf_projects_waypoints(bags, tmp_path):
    frames, _ = _frames(bags['odom'], tmp_path)
    calib = frames[0].calib
    assert calib is not None
    np.testing.assert_allclose(calib.K[0], [200.0, 0.0, 128.0])
    # The camera sits 1.2 m above base_link, 0.5 m ahead: a ground point 10 m straight ahead
    # (model y=10, z=-1.2 below the camera) is on the centre column, below the principal point.
    pix, front = calib.project([[0.0, 10.5, 0.0]])
    assert front[0]
    np.testing.assert_allclose(pix[0], [128.0, 72.0 + 200.0 * 1.2 / 10.0], atol=1e-6)
    pix, _ = calib.project([[1.0, 10.5, 1.2]])  # a point to the right is right of centre
    assert pix[0, 0] > 128.0 and abs(pix[0, 1] - 72.0) < 1e-6


def test_pose_gap_and_out_of_order_stamps_are_skipped_and_counted(tmp_path):
    bag = tmp_path / 'gappy'
    write_arc_bag(bag, skip_pose=lambda t: 5.0 < t < 5.5, stamp_shift={10: -0.35})
    frames, report = _frames(bag, tmp_path / 'img', max_gap=0.2)
    assert report.counts['out-of-order image stamp'] == 1
    gap_skips = report.counts['pose gap']
    # Horizons touching (5.0, 5.5) are those of images in (1.0, 5.5) s; those after 4.0 s lack
    # a future anyway, and the one at 1.013 s came out of order: 1.113 ... 3.913 s remain.
    assert gap_skips == 29
    assert all(_t0(f) + 4.0 <= 5.0 or _t0(f) >= 5.5 for f in frames)
    for frame in frames:
        np.testing.assert_allclose(frame.waypoints, ros_to_model(analytic_future(_t0(frame))),
                                   atol=0.01)
    # A larger max_gap interpolates across the hole instead.
    _, lenient = _frames(bag, tmp_path / 'img', max_gap=1.0)
    assert lenient.counts.get('pose gap', 0) == 0


def test_topic_selection(bags):
    topics = {'/cam/a': 'sensor_msgs/msg/Image', '/cam/b': 'sensor_msgs/msg/CompressedImage',
              '/odom': 'nav_msgs/msg/Odometry', '/tf': 'tf2_msgs/msg/TFMessage'}
    with pytest.raises(ValueError, match=r"/cam/a.*/cam/b.*--image-topic"):
        select_topics(topics, 'x')
    assert select_topics(topics, 'x', image_topic='/cam/b') == ('/cam/b', '/odom')
    assert select_topics(topics, 'x', '/cam/a', '/tf') == ('/cam/a', '/tf')
    with pytest.raises(ValueError, match='pose_topic'):
        select_topics(topics, 'x', '/cam/a', '/gps')
    with pytest.raises(ValueError, match='no ego-motion'):
        select_topics({'/cam/a': 'sensor_msgs/msg/Image'}, 'x')
    with pytest.raises(ValueError, match='image_topic'):
        list(iter_bag_frames(bags['odom'], '/nonexistent', image_topic='/nope'))


def test_slerp_interpolation_is_exact_on_uniform_rotation():
    from scipy.spatial.transform import Rotation

    stamps = np.array([0, 1_000_000_000])
    quats = Rotation.from_euler('z', [[0.0], [1.0]]).as_quat()
    p, q = interpolate_poses(stamps, [[0, 0, 0], [2, 4, 6]], quats, [250_000_000])
    np.testing.assert_allclose(p[0], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(Rotation.from_quat(q[0]).as_euler('xyz')[2], 0.25)
    # Against scipy on random rotations, including the sign-flipped (long-way) quaternion.
    rng = np.random.default_rng(1)
    a, b = Rotation.random(20, random_state=rng), Rotation.random(20, random_state=rng)
    qb = b.as_quat() * np.where(rng.random(20) < 0.5, -1, 1)[:, None]
    frac = rng.random(20)
    got = slerp(a.as_quat(), qb, frac)
    want = a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * frac[:, None])
    np.testing.assert_allclose((Rotation.from_quat(got).inv() * want).magnitude(), 0,
                               atol=1e-9)
    v = rng.normal(size=(20, 3))
    np.testing.assert_allclose(quat_rotate(a.as_quat(), v), a.apply(v), atol=1e-12)


@pytest.mark.parametrize('damage', ['truncate', 'garbage'])
def test_truncated_or_corrupt_bag_names_the_file_and_keeps_the_readable_part(tmp_path, damage):
    full = tmp_path / 'full'
    # Large images so the recording spans several MCAP chunks.
    write_arc_bag(full, duration=10.0, width=256, height=144)
    reference, _ = _frames(full, tmp_path / 'ref')
    broken = tmp_path / 'broken'
    shutil.copytree(full, broken)
    mcap = next(broken.glob('*.mcap'))
    data = mcap.read_bytes()
    keep = data[:int(len(data) * 0.75)]
    if damage == 'garbage':
        keep += os.urandom(5000)
    mcap.write_bytes(keep)
    got = read_bag_frames(broken, tmp_path / 'out')
    assert isinstance(got.error, BagReadError)
    message = str(got.error)
    assert str(broken) in message and 'read ' in message and '/odom' in message
    assert got.error.frames_kept == len(got.frames) > 0
    assert len(got.frames) < len(reference)
    for ours, ref in zip(got.frames, reference):
        assert ours.timestamp == ref.timestamp
        np.testing.assert_allclose(ours.waypoints, ref.waypoints, atol=1e-9)
    with pytest.raises(BagReadError, match='broken'):
        list(iter_bag_frames(broken, tmp_path / 'out2'))
    # Not strict: the failure is logged and counted, and the frames come through.
    report = SkipReport()
    frames = list(iter_bag_frames(broken, tmp_path / 'out3', report=report, strict=False))
    assert len(frames) == len(got.frames) and report.counts['bag read error'] == 1


def test_unreadable_file_is_a_clear_error(tmp_path):
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not an mcap file at all')
    with pytest.raises(BagReadError, match='junk.mcap'):
        list(iter_bag_frames(junk, tmp_path))
    with pytest.raises(FileNotFoundError, match='missing'):
        list(iter_bag_frames(tmp_path / 'missing', tmp_path))
    with pytest.raises(ValueError, match='dt'):
        list(iter_bag_frames(junk, tmp_path, dt=0))


def test_synthetic_drive_as_orad3d_and_as_mcap_gives_the_same_trajectories(
        synthetic_root, tmp_path):
    from offroad_vla_training.orad3d import OradDataset

    dataset = OradDataset(synthetic_root)
    compared = 0
    for split in ('training', 'testing'):
        orad = {f.key: f for f in dataset.iter_frames(split, target='poses')}
        for sequence in dataset.sequences(split):
            bag = synthetic_root.parent / 'bags' / split / sequence
            frames, report = _frames(bag, tmp_path, split=split)
            assert report.kept > 0 and set(report.counts) <= {'not enough future'}
            for frame in frames:
                assert frame.key in orad, frame.key  # image stamps are the ORAD timestamps
                np.testing.assert_allclose(frame.waypoints, orad[frame.key].waypoints,
                                           atol=0.01, err_msg=frame.key)
                compared += 1
            # Every ORAD-3D frame with a full future is in the bag as well, except possibly the
            # last one: odometry runs on its own 50 Hz grid and may stop a few ms before the
            # final image, which ORAD-3D's per-image poses reach exactly.
            missing = {k for k in orad if f'_{sequence}_' in k} - {f.key for f in frames}
            assert len(missing) <= 1, missing
    assert compared >= 4 * 25


@pytest.mark.parametrize('little_endian', [True, False])
def test_cdr_fast_paths_agree_with_full_deserialization(little_endian):
    from offroad_vla_training.bag_writer import Messages
    from offroad_vla_training.bags import (camera_info_from_cdr, compressed_payload,
                                           pose_from_cdr)

    msgs = Messages()
    store = msgs.store
    for frame_id in ('', 'o', 'odom', 'odom_frame', 'a' * 13):
        for child in ('', 'base_link', 'bl'):
            odom = msgs.odometry(1_700_000_000_123_456_789, (1.5, -2.25, 3.0),
                                 (0.1, 0.2, 0.3, 0.9), frame_id=frame_id, child=child)
            data = store.serialize_cdr(odom, 'nav_msgs/msg/Odometry', little_endian=little_endian)
            stamp, p, q = pose_from_cdr(data, 'nav_msgs/msg/Odometry')
            assert stamp == 1_700_000_000_123_456_789
            assert p == (1.5, -2.25, 3.0) and q == (0.1, 0.2, 0.3, 0.9)
        ps = msgs.pose_stamped(5, (4.0, 5.0, 6.0), (0.0, 0.0, 1.0, 0.0), frame_id=frame_id)
        data = store.serialize_cdr(ps, 'geometry_msgs/msg/PoseStamped',
                                   little_endian=little_endian)
        assert pose_from_cdr(data, 'geometry_msgs/msg/PoseStamped') == (
            5, (4.0, 5.0, 6.0), (0.0, 0.0, 1.0, 0.0))
        for fmt in ('jpeg', 'rgb8; jpeg compressed bgr8'):
            payload = bytes(range(7)) + b'\xff\xd8\xff'
            img = msgs.compressed_image(9, payload, fmt=fmt, frame_id=frame_id)
            data = store.serialize_cdr(img, 'sensor_msgs/msg/CompressedImage',
                                       little_endian=little_endian)
            assert compressed_payload(data) == payload
        for width in (64, 1280):
            K = np.array([[700.5, 0, width / 2], [0, 701.25, 360.0], [0, 0, 1]])
            info = msgs.camera_info(3, K, width, 720, frame_id=frame_id or 'c')
            data = store.serialize_cdr(info, 'sensor_msgs/msg/CameraInfo',
                                       little_endian=little_endian)
            got_frame, got_k = camera_info_from_cdr(data)
            assert got_frame == (frame_id or 'c')
            np.testing.assert_array_equal(got_k, K)
    assert pose_from_cdr(b'\x00\x01\x00\x00\x01', 'nav_msgs/msg/Odometry') is None
    assert compressed_payload(b'\x00\x01\x00\x00' + b'\x00' * 8 + b'\xff\xff\xff\x7f') is None
