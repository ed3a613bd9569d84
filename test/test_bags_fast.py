"""The bag conversion's fast paths against the slow ones, on real MCAP files written here.

Fast: images, poses and CameraInfo read straight from the CDR bytes, PNGs encoded in worker
threads, stored PNGs written without OpenCV. Slow: every message deserialized in full by
rosbags, images encoded in the calling thread. Both must give the same frames: same stamps,
same waypoints, the same pixels after decoding (the same bytes for JPEG).
"""
import io
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import base_image, image_for, write_arc_bag  # noqa: E402

from offroad_vla_training import bags  # noqa: E402
from offroad_vla_training.bag_writer import BagWriter, Messages  # noqa: E402
from offroad_vla_training.frames import SkipReport  # noqa: E402

START_NS = 1_700_000_000_000_000_000


def _slow_paths(monkeypatch):
    """Make every CDR fast path decline, so each message is deserialized by rosbags, and read
    the bag through rosbags' own message iteration instead of the chunk index."""
    for name in ('image_from_cdr', 'compressed_payload', 'pose_from_cdr',
                 'camera_info_from_cdr'):
        monkeypatch.setattr(bags, name, lambda *args: None)

    def no_bulk_poses(datas, msgtype):
        n = len(datas)
        return np.zeros(n, dtype=np.int64), np.zeros((n, 7)), np.zeros(n, dtype=bool)

    monkeypatch.setattr(bags, 'poses_from_cdr', no_bulk_poses)
    monkeypatch.setattr(bags._RosbagsSource, 'use_index', False)


def _count_decodes(monkeypatch) -> dict:
    """Count full deserializations per message type."""
    decoded: dict = {}
    full = bags._RosbagsSource.decode

    def counting(self, msg):
        decoded[msg.msgtype] = decoded.get(msg.msgtype, 0) + 1
        return full(self, msg)

    monkeypatch.setattr(bags._RosbagsSource, 'decode', counting)
    return decoded


def _convert(path, out, **kw):
    report = SkipReport()
    frames = []
    for frame in bags.iter_bag_frames(path, out, report=report, **kw):
        assert frame.image_path.is_file()  # a frame comes once its file is complete
        frames.append(frame)
    return frames, report


def _pixels(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _header_stamps(path: Path, topic: str):
    """Image header stamps as rosbags deserializes them (the reference for the fast path)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        stamps = []
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
    return stamps


def _write_padded_bag(path: Path, encoding: str, n: int = 60, width: int = 33,
                      height: int = 17, pad: int = 5, bad=()):
    """Odometry at 50 Hz and images whose rows carry ``pad`` bytes of padding (step > width *
    channels); the images with an index in ``bad`` have an unsupported encoding."""
    msgs = Messages()
    T = msgs.T
    channels = {'rgb8': 3, 'bgr8': 3, 'mono8': 1, 'bgra8': 4}[encoding]
    rng = np.random.default_rng(3)
    expected = []
    with BagWriter(path) as bag:
        for i in range(5 * n + 1):
            ns = START_NS + i * 20_000_000
            bag.write('/odom', 'nav_msgs/msg/Odometry', ns,
                      msgs.odometry(ns, (0.1 * i, 0.002 * i * i, 0.01 * i),
                                    (0.0, 0.0, np.sin(0.001 * i), np.cos(0.001 * i))))
            if i % 5 == 0 and i // 5 < n:
                step = width * channels + pad
                rows = rng.integers(0, 256, (height, step), dtype=np.uint8)
                stamp = ns + 3_000_000
                img = T['sensor_msgs/msg/Image'](
                    header=msgs.header(stamp, 'cam'), height=height, width=width,
                    encoding='xyz9' if i // 5 in bad else encoding, is_bigendian=0,
                    step=step, data=rows.reshape(-1))
                bag.write('/cam/image', 'sensor_msgs/msg/Image', stamp, img)
                expected.append(rows[:, :width * channels].reshape(height, width, channels))
    return expected


@pytest.mark.parametrize('kind', ['raw', 'jpeg', 'pose', 'tf'])
def test_fast_and_slow_paths_give_the_same_frames(tmp_path, monkeypatch, kind):
    bag = tmp_path / 'drive'
    options = {'raw': {}, 'jpeg': {'image_kind': 'jpeg'}, 'pose': {'pose_kind': 'pose'},
               'tf': {'pose_kind': 'tf'}}[kind]
    stamps = write_arc_bag(bag, duration=6.0, width=40, height=24, **options)
    with monkeypatch.context() as patch:
        fast_decodes = _count_decodes(patch)
        fast, fast_report = _convert(bag, tmp_path / 'fast', workers=3)
    with monkeypatch.context() as patch:
        _slow_paths(patch)
        slow_decodes = _count_decodes(patch)
        slow, slow_report = _convert(bag, tmp_path / 'slow', workers=0)
    # Fast: only /tf messages are deserialized; slow: every message used, each kept image.
    assert set(fast_decodes) <= {'tf2_msgs/msg/TFMessage'}
    image_type = 'sensor_msgs/msg/' + ('CompressedImage' if kind == 'jpeg' else 'Image')
    assert slow_decodes[image_type] == len(slow)
    assert slow_decodes['sensor_msgs/msg/CameraInfo'] == 1
    pose_type = {'pose': 'geometry_msgs/msg/PoseStamped', 'tf': 'tf2_msgs/msg/TFMessage'}.get(
        kind, 'nav_msgs/msg/Odometry')
    assert slow_decodes[pose_type] >= 300  # 50 Hz for 6 s
    assert len(fast) == len(slow) == 20 and fast_report.counts == slow_report.counts
    topic = '/camera/image_raw/compressed' if kind == 'jpeg' else '/camera/image_raw'
    assert _header_stamps(bag, topic) == stamps
    assert [f.extra['stamp_ns'] for f in fast] == [f.extra['stamp_ns'] for f in slow]
    assert [f.extra['stamp_ns'] for f in fast] == stamps[:len(fast)]
    base = base_image(40, 24)
    for index, (a, b) in enumerate(zip(fast, slow)):
        assert a.timestamp == b.timestamp
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
        np.testing.assert_array_equal(a.calib.K, b.calib.K)
        np.testing.assert_array_equal(a.calib.RT, b.calib.RT)
        if kind == 'jpeg':
            assert a.image_path.read_bytes() == b.image_path.read_bytes()
        else:
            np.testing.assert_array_equal(_pixels(a.image_path), _pixels(b.image_path))
            np.testing.assert_array_equal(_pixels(a.image_path)[..., ::-1],
                                          image_for(index + 1, base))


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8', 'bgra8'])
def test_padded_rows_and_every_png_setting_decode_to_the_recorded_pixels(
        tmp_path, monkeypatch, encoding):
    bag = tmp_path / encoding
    expected = _write_padded_bag(bag, encoding)
    with monkeypatch.context() as patch:
        _slow_paths(patch)
        slow, _ = _convert(bag, tmp_path / 'slow', workers=0)
    assert len(slow) == 20  # 6 s of poses and a 4 s horizon: the images of the first 2 s
    reference = [_pixels(f.image_path) for f in slow]
    for index, frame in enumerate(slow):
        rgb = expected[index]
        if encoding == 'bgr8':
            rgb = rgb[..., ::-1]
        elif encoding == 'mono8':
            rgb = np.repeat(rgb, 3, axis=2)
        elif encoding == 'bgra8':
            rgb = rgb[..., 2::-1]
        np.testing.assert_array_equal(reference[index][..., ::-1], rgb)
    for png_level, workers in (('fast', 4), (0, 0), (0, 2), (3, 1)):
        out = tmp_path / f'{png_level}_{workers}'
        frames, _ = _convert(bag, out, png_level=png_level, workers=workers)
        assert [f.timestamp for f in frames] == [f.timestamp for f in slow]
        for frame, ref in zip(frames, reference):
            np.testing.assert_array_equal(_pixels(frame.image_path), ref)
            if png_level == 0:
                Image.open(frame.image_path).verify()  # chunk CRCs
                size = frame.image_path.stat().st_size
                assert size >= 17 * (1 + 3 * 33)  # stored: not compressed


@pytest.mark.parametrize('little_endian', [True, False])
def test_image_from_cdr_agrees_with_full_deserialization(little_endian):
    msgs = Messages()
    T = msgs.T
    rng = np.random.default_rng(5)
    for frame_id in ('', 'c', 'cam', 'camera', 'camera_optical_frame'):
        for encoding, channels in (('rgb8', 3), ('bgr8', 3), ('mono8', 1), ('mono16', 2),
                                   ('bgra8', 4), ('yuv422', 2)):
            for pad in (0, 1, 3):
                h, w = 5, 8
                step = w * channels + pad
                img = T['sensor_msgs/msg/Image'](
                    header=msgs.header(1_700_000_000_987_654_321, frame_id), height=h, width=w,
                    encoding=encoding, is_bigendian=int(not little_endian), step=step,
                    data=rng.integers(0, 256, h * step, dtype=np.uint8))
                data = msgs.store.serialize_cdr(img, 'sensor_msgs/msg/Image',
                                                little_endian=little_endian)
                ref = msgs.store.deserialize_cdr(data, 'sensor_msgs/msg/Image')
                got = bags.image_from_cdr(data)
                assert bags.header_stamp_ns(data) == 1_700_000_000_987_654_321
                assert (got.height, got.width, got.encoding, got.is_bigendian, got.step) == (
                    ref.height, ref.width, ref.encoding, ref.is_bigendian, ref.step)
                np.testing.assert_array_equal(got.data, ref.data)
                np.testing.assert_array_equal(bags.image_to_rgb(got), bags.image_to_rgb(ref))
                np.testing.assert_array_equal(bags.image_to_bgr(got), bags.image_to_bgr(ref))
                np.testing.assert_array_equal(bags._rgb_pixels(got), bags.image_to_rgb(ref))
                # A truncated message does not fit: the caller falls back to a full decode.
                assert bags.image_from_cdr(data[:len(data) - 1]) is None
    assert bags.image_from_cdr(b'\x00\x01\x00\x00') is None


def test_stored_png_is_a_valid_png_with_the_exact_pixels():
    rng = np.random.default_rng(7)
    # One pixel, odd sizes, and images spanning several 65535-byte stored blocks.
    for shape in ((1, 1), (3, 5), (48, 64), (360, 640), (2, 11000)):
        rgb = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
        for pixels in (rgb, np.ascontiguousarray(rgb[..., ::-1])[..., ::-1]):  # strided view
            data = b''.join(bytes(b) for b in bags.stored_png(pixels))
            Image.open(io.BytesIO(data)).verify()
            np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data))), rgb)
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(decoded[..., ::-1], rgb)
    with pytest.raises(ValueError, match='uint8'):
        bags.stored_png(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match='uint8'):
        bags.stored_png(np.zeros((4, 4, 3), np.uint16))


def test_write_png_levels_and_atomic_writes(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for level in ('fast', 0, 1, 9):
        path = bags.write_png(rgb, tmp_path / 'sub' / f'{level}.png', level)
        np.testing.assert_array_equal(_pixels(path)[..., ::-1], rgb)
    assert sorted(p.name for p in (tmp_path / 'sub').iterdir()) == [
        '0.png', '1.png', '9.png', 'fast.png']  # no temporary files left
    with pytest.raises(ValueError, match='png_level'):
        bags.write_png(rgb, tmp_path / 'x.png', 12)
    assert bags.existing_files(tmp_path / 'sub') == {
        p.name: p.stat().st_size for p in (tmp_path / 'sub').iterdir()}
    assert bags.existing_files(tmp_path / 'missing') == {}


def test_rosbags_source_decodes_with_the_bags_own_definitions(tmp_path):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=1.0, pose_kind='tf')
    with AnyReader([bag]) as reader:
        reference = {(c.topic, t): reader.deserialize(d, c.msgtype)
                     for c, t, d in reader.messages()}
    with bags.open_bag(bag) as source:
        assert type(source).__name__ == '_RosbagsSource'
        assert 'tf2_msgs/msg/TFMessage' in source.msgdefs
        decoded = 0
        for raw in source.messages():
            msg = source.decode(raw)
            ref = reference[(raw.topic, raw.log_ns)]
            assert type(msg).__name__ == type(ref).__name__
            if raw.msgtype == 'tf2_msgs/msg/TFMessage':
                got = [(t.child_frame_id, t.transform.translation.x) for t in msg.transforms]
                assert got == [(t.child_frame_id, t.transform.translation.x)
                               for t in ref.transforms]
            decoded += 1
        assert decoded == len(reference) and source.error is None


def test_bag_source_passes_png_settings(tmp_path):
    from offroad_vla_training.records import BagSource

    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=5.0)
    stored = BagSource(bag, tmp_path / 'stored', png_level=0, workers=0)
    fast = BagSource(bag, tmp_path / 'fast', png_level='fast')
    default = BagSource(bag, tmp_path / 'default')  # stored, in worker threads
    a, b, c = (list(s.iter_frames()) for s in (stored, fast, default))
    assert [f.timestamp for f in a] == [f.timestamp for f in b] and len(a) == 10
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(_pixels(x.image_path), _pixels(y.image_path))
        # Stored: signature, IHDR, IDAT (zlib header, one 5-byte block header, 48 scanlines
        # of 1 + 64 * 3 bytes, Adler-32), IEND.
        stored_size = 8 + 25 + (12 + 2 + 5 + 48 * (1 + 64 * 3) + 4) + 12
        assert x.image_path.stat().st_size == stored_size
        assert y.image_path.read_bytes() != x.image_path.read_bytes()  # filtered, deflated
        assert z.image_path.read_bytes() == x.image_path.read_bytes()


def test_png_level_words_and_the_builder_flags(tmp_path, capsys):
    from offroad_vla_training import bags, build_sft

    assert [bags.parse_png_level(w) for w in ('stored', '0', 'fast', 'FAST', '6')] == [
        0, 0, 'fast', 'fast', 6]
    for bad in ('10', 'best', '-1', ''):
        with pytest.raises(ValueError, match="'stored', 'fast' or 0..9"):
            bags.parse_png_level(bad)
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=5.0)
    images = {}
    for level in ('stored', 'fast'):
        out = tmp_path / level / 'sft.jsonl'
        assert build_sft.main(['--bag', str(bag), '--out', str(out), '--no-progress',
                               '--png-level', level, '--workers', '1']) == 0
        images[level] = sorted((tmp_path / level / 'sft.jsonl.images').rglob('*.png'))
        assert len(images[level]) == 10
    stored_size = 8 + 25 + (12 + 2 + 5 + 48 * (1 + 64 * 3) + 4) + 12  # as above
    for x, y in zip(images['stored'], images['fast']):
        np.testing.assert_array_equal(_pixels(x), _pixels(y))
        assert x.stat().st_size == stored_size and x.read_bytes() != y.read_bytes()
    capsys.readouterr()
    for argv, message in ((['--png-level', 'best'], 'PNG level must be'),
                          (['--workers', '-1'], '--workers must be >= 0')):
        with pytest.raises(SystemExit):
            build_sft.main(['--bag', str(bag), '--out', str(tmp_path / 'x.jsonl')] + argv)
        assert message in capsys.readouterr().err


@pytest.mark.parametrize('workers', [0, 2])
def test_a_bad_image_is_skipped_in_place_by_the_worker_threads(tmp_path, workers):
    bag = tmp_path / 'drive'
    _write_padded_bag(bag, 'rgb8', bad={3, 4, 11, 40})
    frames, report = _convert(bag, tmp_path / 'out', workers=workers)
    assert report.counts['bad image'] == 3  # image 40 lacks a future anyway
    kept = [i for i in range(20) if i not in (3, 4, 11)]
    assert [f.extra['stamp_ns'] for f in frames] == [
        START_NS + i * 100_000_000 + 3_000_000 for i in kept]
    assert all("'xyz9'" in reason for _, reason in report.examples if 'bad image' in reason)


def test_stored_png_checksums_do_not_depend_on_the_library(monkeypatch):
    import zlib

    assert bags._crc32 is not zlib.crc32  # isal, from the data extra
    rgb = np.random.default_rng(4).integers(0, 256, (300, 250, 3), dtype=np.uint8)  # 4 blocks
    fast = b''.join(bytes(b) for b in bags.stored_png(rgb))
    monkeypatch.setattr(bags, '_crc32', zlib.crc32)
    monkeypatch.setattr(bags, '_adler32', zlib.adler32)
    assert b''.join(bytes(b) for b in bags.stored_png(rgb)) == fast


@pytest.mark.parametrize('msgtype', ['nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped'])
def test_bulk_pose_reading_agrees_with_one_message_at_a_time(msgtype):
    """``poses_from_cdr`` (one numpy gather for messages sharing a layout) against
    ``pose_from_cdr`` per message, on a mix of layouts: frame ids of other lengths, a
    big-endian message, a truncated one; then ``PoseTrack.extend`` against ``append``."""
    msgs = Messages()
    store = msgs.store
    rng = np.random.default_rng(8)
    datas = []
    for i in range(40):
        stamp = START_NS + i * 20_000_000 + int(rng.integers(-30_000_000, 5_000_000))
        p = tuple(rng.normal(size=3) * 10)
        q = tuple(rng.normal(size=4))
        if i == 7:
            p = (float('nan'), 0.0, 0.0)
        if i == 9:
            q = (0.0, 0.0, 0.0, 0.0)
        frame_id = 'odom' if i % 11 else 'map_frame'
        if msgtype.endswith('Odometry'):
            msg = msgs.odometry(stamp, p, q, frame_id=frame_id,
                                child='base_link' if i % 13 else 'bl')
        else:
            msg = msgs.pose_stamped(stamp, p, q, frame_id=frame_id)
        data = store.serialize_cdr(msg, msgtype, little_endian=i != 17)
        datas.append(memoryview(data[:30]) if i == 23 else memoryview(data))
    stamps, rows, ok = bags.poses_from_cdr(datas, msgtype)
    assert ok.sum() == 39 and not ok[23]
    for i, data in enumerate(datas):
        one = bags.pose_from_cdr(data, msgtype)
        if one is None:
            assert not ok[i]
            continue
        assert stamps[i] == one[0]
        np.testing.assert_array_equal(rows[i], np.array(one[1] + one[2]))
    bulk, single = bags.PoseTrack(capacity=4), bags.PoseTrack(capacity=4)
    for start in range(0, 40, 9):  # several extends, growing the arrays
        part = [i for i in range(start, min(40, start + 9)) if ok[i]]
        bulk.extend(stamps[part], rows[part])
        for i in part:
            single.append(stamps[i], rows[i, :3], rows[i, 3:])
    assert (bulk.invalid, bulk.out_of_order) == (single.invalid, single.out_of_order)
    assert bulk.invalid == 2 and bulk.out_of_order > 0
    assert bulk.latest == single.latest
    np.testing.assert_array_equal(bulk.stamps, single.stamps)
    np.testing.assert_array_equal(bulk._pq[:bulk.n], single._pq[:single.n])


@pytest.mark.parametrize('with_isal', [True, False])
def test_fast_png_is_a_valid_png_with_the_exact_pixels(tmp_path, monkeypatch, with_isal):
    """``fast_png`` ('up' filter + isal deflate) and, without isal, OpenCV's 'fast' setting:
    every shape (one row, one column, odd sizes), strided views, decoded by PIL and OpenCV to
    the exact pixels, and smaller than stored for camera-like content."""
    if with_isal and bags._isal_compress is None:
        pytest.skip('python-isal is not installed')
    if not with_isal:
        monkeypatch.setattr(bags, '_isal_compress', None)
        assert bags.fast_png(np.zeros((2, 2, 3), np.uint8)) is None
    rng = np.random.default_rng(5)
    smooth = cv2.resize(rng.integers(0, 255, (12, 20, 3), dtype=np.uint8), (160, 96),
                        interpolation=cv2.INTER_CUBIC)
    wide = rng.integers(0, 256, (7, 90, 4), dtype=np.uint8)[..., :3]  # a strided view
    images = [smooth, wide, rng.integers(0, 256, (1, 17, 3), dtype=np.uint8),
              rng.integers(0, 256, (13, 1, 3), dtype=np.uint8), smooth[::-1, ::2]]
    for index, rgb in enumerate(images):
        path = bags.write_png(rgb, tmp_path / f'{index}.png', 'fast')
        np.testing.assert_array_equal(_pixels(path)[..., ::-1], rgb)
        np.testing.assert_array_equal(np.asarray(Image.open(path).convert('RGB')), rgb)
    stored = bags.write_png(smooth, tmp_path / 'stored.png', 0)
    assert (tmp_path / '0.png').stat().st_size < 0.8 * stored.stat().st_size
    if with_isal:
        with pytest.raises(ValueError, match='uint8'):
            bags.fast_png(np.zeros((4, 4, 3), np.uint16))
