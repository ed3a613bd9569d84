"""The image files of bag frames, on real MCAP files written here: raw images of every
encoding (padded rows too) decode to the recorded pixels under every PNG setting and thread
count, a bad image is skipped in place, the builders' PNG flags, a bag read once for all the
builders' passes, and message decoding by the bag's own definitions."""
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import write_arc_bag  # noqa: E402

from offroad_vla_training.data import bag_images  # noqa: E402
from offroad_vla_training.data import bags  # noqa: E402
from offroad_vla_training.data.bag_writer import BagWriter, Messages  # noqa: E402
from offroad_vla_training.data.frames import SkipReport  # noqa: E402

START_NS = 1_700_000_000_000_000_000


def _convert(path, out, **kw):
    report = SkipReport()
    frames = []
    for frame in bags.iter_bag_frames(path, out, report=report, **kw):
        assert frame.image_path.is_file()  # a frame comes once its file is complete
        frames.append(frame)
    return frames, report


def _pixels(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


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


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8', 'bgra8'])
def test_padded_rows_and_every_png_setting_decode_to_the_recorded_pixels(tmp_path, encoding):
    bag = tmp_path / encoding
    expected = _write_padded_bag(bag, encoding)
    for png_level, workers in (('fast', 4), (0, 0), (0, 2), (3, 1)):
        frames, _ = _convert(bag, tmp_path / f'{png_level}_{workers}', png_level=png_level,
                             workers=workers)
        assert len(frames) == 20  # 6 s of poses and a 4 s horizon: the images of the first 2 s
        for index, frame in enumerate(frames):
            rgb = expected[index]
            if encoding == 'bgr8':
                rgb = rgb[..., ::-1]
            elif encoding == 'mono8':
                rgb = np.repeat(rgb, 3, axis=2)
            elif encoding == 'bgra8':
                rgb = rgb[..., 2::-1]
            np.testing.assert_array_equal(_pixels(frame.image_path)[..., ::-1], rgb)
            if png_level == 0:
                Image.open(frame.image_path).verify()  # chunk CRCs
                assert frame.image_path.stat().st_size >= 17 * (1 + 3 * 33)  # not compressed


@pytest.mark.parametrize('workers', [0, 2])
def test_a_bad_image_is_skipped_in_place(tmp_path, workers):
    bag = tmp_path / 'drive'
    _write_padded_bag(bag, 'rgb8', bad={3, 4, 11, 40})
    frames, report = _convert(bag, tmp_path / 'out', workers=workers)
    assert report.counts['bad image'] == 3  # image 40 lacks a future anyway
    kept = [i for i in range(20) if i not in (3, 4, 11)]
    assert [f.extra['stamp_ns'] for f in frames] == [
        START_NS + i * 100_000_000 + 3_000_000 for i in kept]
    assert all("'xyz9'" in reason for _, reason in report.examples if 'bad image' in reason)
    assert sorted(p.name for p in (tmp_path / 'out' / 'drive').iterdir()) == sorted(
        f.image_path.name for f in frames)  # no file for a bad image, no temporary file


def test_write_png_levels_and_atomic_writes(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for level in ('fast', 0, 1, 9):
        path = bag_images.write_png(rgb, tmp_path / 'sub' / f'{level}.png', level)
        np.testing.assert_array_equal(_pixels(path)[..., ::-1], rgb)
    assert sorted(p.name for p in (tmp_path / 'sub').iterdir()) == [
        '0.png', '1.png', '9.png', 'fast.png']  # no temporary files left
    with pytest.raises(ValueError, match='png_level'):
        bag_images.write_png(rgb, tmp_path / 'x.png', 12)


def test_png_level_words_and_the_builder_flags(tmp_path, capsys):
    from offroad_vla_training.records import build_sft

    assert [bag_images.parse_png_level(w) for w in ('stored', '0', 'fast', 'FAST', '6')] == [
        0, 0, 'fast', 'fast', 6]
    for bad in ('10', 'best', '-1', ''):
        with pytest.raises(ValueError, match="'stored', 'fast' or 0..9"):
            bag_images.parse_png_level(bad)
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=5.0)
    images = {}
    for level, workers in (('stored', '1'), ('fast', '0')):
        out = tmp_path / level / 'sft.jsonl'
        assert build_sft.main(['--bag', str(bag), '--out', str(out), '--no-progress',
                               '--png-level', level, '--workers', workers]) == 0
        images[level] = sorted((tmp_path / level / 'sft.jsonl.images').rglob('*.png'))
        assert len(images[level]) == 10
    for x, y in zip(images['stored'], images['fast']):
        np.testing.assert_array_equal(_pixels(x), _pixels(y))
        assert x.stat().st_size >= 48 * (1 + 64 * 3) and x.read_bytes() != y.read_bytes()
    capsys.readouterr()
    for argv, message in ((['--png-level', 'best'], 'PNG level must be'),
                          (['--workers', '-1'], '--workers must be >= 0')):
        with pytest.raises(SystemExit):
            build_sft.main(['--bag', str(bag), '--out', str(tmp_path / 'x.jsonl')] + argv)
        assert message in capsys.readouterr().err


def test_a_bag_is_read_once_and_later_passes_replay_it(tmp_path):
    import shutil

    from offroad_vla_training.data.sources import BagSource

    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=5.0, image_kind='jpeg')
    source = BagSource(bag, tmp_path / 'images')
    first_report, again_report = SkipReport(), SkipReport()
    first = list(source.iter_frames(first_report, light=True))
    assert len(first) == 10 and all(f.image_path.is_file() for f in first)
    shutil.rmtree(bag)  # the next pass does not read the bag
    again = list(source.iter_frames(again_report))
    assert [(f.key, f.image_path) for f in again] == [(f.key, f.image_path) for f in first]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
        np.testing.assert_array_equal(a.calib.K, b.calib.K)
    assert again_report.as_dict() == first_report.as_dict()
    assert first_report.kept == 10 and first_report.counts == {'not enough future': 40}


def test_messages_are_decoded_with_the_bags_own_definitions(tmp_path):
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
