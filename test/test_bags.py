"""rosbag2 / MCAP drives -> Frame records: geometry against closed-form motion, every pose source
and storage (stored, zstd and lz4 chunks, sqlite3, bare MCAP), skips, image extraction, topic
selection, truncated and corrupt bags, and a pose memory that does not grow with the drive."""
import os
import shutil
import struct
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import (analytic_future, base_image, image_for,  # noqa: E402
                        write_arc_bag)

from offroad_vla_planner.trajectory import ros_to_model  # noqa: E402
from offroad_vla_training.data.bag_poses import PoseTrack, interpolate_poses  # noqa: E402
from offroad_vla_training.data.bags import (BagReadError, iter_bag_frames,  # noqa: E402
                                            ms_timestamp, open_bag, read_bag_frames,
                                            select_topics)
from offroad_vla_training.data.frames import SkipReport  # noqa: E402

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


def test_two_images_in_one_millisecond_keep_the_first(tmp_path):
    bag = tmp_path / 'dup'
    stamps = write_arc_bag(bag, duration=6.0, stamp_shift={10: -0.0999})
    assert stamps[9] < stamps[10] and ms_timestamp(stamps[9]) == ms_timestamp(stamps[10])
    frames, report = _frames(bag, tmp_path / 'img')
    assert report.counts['duplicate timestamp'] == 1
    assert [f.extra['stamp_ns'] for f in frames][8:11] == [stamps[8], stamps[9], stamps[11]]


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


def test_interpolation_is_linear_in_position_and_uniform_in_rotation():
    from scipy.spatial.transform import Rotation

    stamps = np.array([0, 1_000_000_000, 2_000_000_000])
    quats = Rotation.from_euler('z', [[0.0], [1.0], [3.0]]).as_quat()
    p, q = interpolate_poses(stamps, [[0, 0, 0], [2, 4, 6], [2, 4, 8]], quats,
                             [250_000_000, 1_500_000_000])
    np.testing.assert_allclose(p, [[0.5, 1.0, 1.5], [2.0, 4.0, 7.0]])
    np.testing.assert_allclose(Rotation.from_quat(q).as_euler('xyz')[:, 2], [0.25, 2.0])


def test_pose_track_checks_and_forgets_what_no_image_needs():
    track = PoseTrack()
    for i in range(100):
        assert track.append(i * 20_000_000, (i * 0.1, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    assert not track.append(5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))  # backwards
    assert not track.append(10**10, (np.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    assert not track.append(10**10, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert (track.out_of_order, track.invalid) == (1, 2)
    times = np.array([[1_010_000_000, 1_510_000_000]])
    before, _, problems = track.sample(times, 100_000_000)
    assert problems == [None]
    track.forget_before(1_010_000_000)
    assert len(track.arrays()[0]) == 100 - 50  # from the pose at 1.00 s on
    after, _, _ = track.sample(times, 100_000_000)
    np.testing.assert_array_equal(after, before)
    np.testing.assert_allclose(after[0, :, 0], [5.05, 7.55])
    _, _, (problem,) = track.sample([[1_500_000_000, 2_500_000_000]], 100_000_000)
    assert problem.category == 'not enough future'


def test_long_drive_holds_a_few_seconds_of_poses(tmp_path, monkeypatch):
    """The converter forgets poses as images are decided: the pose arrays never hold more
    than the horizon and a batch of images of odometry, however long the drive."""
    bag = tmp_path / 'long'
    write_arc_bag(bag, duration=30.0, width=16, height=12)
    held = []
    original = PoseTrack.sample

    def spy(self, times, max_gap):
        held.append(len(self.arrays()[0]))
        return original(self, times, max_gap)

    monkeypatch.setattr(PoseTrack, 'sample', spy)
    frames, report = _frames(bag, tmp_path / 'img')
    assert len(frames) == 260 and report.counts == {'not enough future': 40}
    # 4 s of horizon and a batch of 16 images (1.6 s) at 50 Hz, and the poses read since.
    assert max(held) < 50 * (4 + 1.6 + 1) < 1501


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
    from offroad_vla_training.data.orad3d import OradDataset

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


def _rewrite(src: Path, dst: Path, compression: str, chunk_size: int = 200_000,
             order=None) -> None:
    """The messages of ``src`` (an MCAP file) written again by the mcap library, with chunk
    ``compression`` and checksums; ``order`` permutes the messages before writing."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, 'rb') as stream:
        records = list(make_reader(stream).iter_messages(log_time_order=False))
    if order is not None:
        records = [records[i] for i in order]
    kind = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
            '': CompressionType.NONE}[compression]
    with open(dst, 'wb') as out:
        writer = Writer(out, chunk_size=chunk_size, compression=kind, enable_crcs=True)
        writer.start(profile='ros2', library='test')
        schemas, channels = {}, {}
        for schema, channel, message in records:
            if schema.name not in schemas:
                schemas[schema.name] = writer.register_schema(schema.name, schema.encoding,
                                                              schema.data)
            if channel.topic not in channels:
                channels[channel.topic] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.name])
            writer.add_message(channels[channel.topic], message.log_time, message.data,
                               message.publish_time, message.sequence)
        writer.finish()


@pytest.fixture(scope='module')
def chunked(tmp_path_factory):
    """A drive whose 256x144 frames span many MCAP chunks."""
    bag = tmp_path_factory.mktemp('chunked') / 'drive'
    write_arc_bag(bag, duration=6.0, width=256, height=144)
    return bag


def _same_frames(got, reference):
    assert [f.timestamp for f in got] == [f.timestamp for f in reference] and reference
    for a, b in zip(got, reference):
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


@pytest.mark.parametrize('layout', ['zstd', 'lz4', 'overlapping'])
def test_compressed_and_overlapping_chunks_give_the_same_frames(chunked, tmp_path, layout):
    """Chunks compressed by the mcap library's writer, with checksums; or chunks overlapping
    in time (the last message moved to the front), which rosbags merges in log order."""
    bag = tmp_path / layout
    shutil.copytree(chunked, bag)
    file = next(bag.glob('*.mcap'))
    if layout == 'overlapping':
        with open_bag(chunked) as source:
            count = sum(1 for _ in source.messages())
        _rewrite(next(chunked.glob('*.mcap')), file, '', chunk_size=50_000,
                 order=[count - 1] + list(range(count - 1)))
    else:
        _rewrite(next(chunked.glob('*.mcap')), file, layout)
    _same_frames(list(iter_bag_frames(bag, tmp_path / 'b')),
                 list(iter_bag_frames(chunked, tmp_path / 'a')))


def test_a_corrupt_chunk_inside_an_indexed_file_keeps_the_part_before_it(chunked, tmp_path):
    """The index and footer are intact, a chunk late in the file is not: the frames before
    it come through and the error names the file."""
    from mcap.reader import make_reader

    broken = tmp_path / 'broken'
    shutil.copytree(chunked, broken)
    file = next(broken.glob('*.mcap'))
    data = bytearray(file.read_bytes())
    with open(file, 'rb') as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    start = sorted(c.chunk_start_offset for c in chunks)[int(len(chunks) * 0.85)]
    # Inside the chunk (after opcode, length, start and end time, size, crc, compression and
    # records length), the first record's length: far past the end of the chunk.
    (name_length,) = struct.unpack_from('<I', data, start + 9 + 28)
    at = start + 9 + 28 + 4 + name_length + 8
    data[at + 1:at + 9] = struct.pack('<Q', 1 << 40)
    file.write_bytes(bytes(data))
    reference = list(iter_bag_frames(chunked, tmp_path / 'ref'))
    got = read_bag_frames(broken, tmp_path / 'out')
    assert isinstance(got.error, BagReadError) and str(broken) in str(got.error)
    assert 0 < len(got.frames) < len(reference)
    _same_frames(got.frames, reference[:len(got.frames)])
