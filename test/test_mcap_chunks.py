"""The chunk-index MCAP reader (``mcap_chunks``) against rosbags and the ``mcap`` library.

Files are written here: by rosbags (what our bag writer and ``ros2 bag record`` produce: stored
chunks) and rewritten by the ``mcap`` library's writer with zstd or lz4 chunks and checksums.
The reader must give the same messages, in the same order, with the same bytes; refuse the
layouts it cannot read in order (so the caller falls back to rosbags); and name the chunk
when a file contradicts its own index.
"""
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import write_arc_bag  # noqa: E402

from offroad_vla_training import bags  # noqa: E402
from offroad_vla_training.frames import SkipReport  # noqa: E402
from offroad_vla_training.mcap_chunks import (IndexedMcap, McapDataError,  # noqa: E402
                                              McapLayoutError)


def _rosbags_messages(bag: Path, topics=None):
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        return [(c.topic, t, bytes(d)) for c, t, d in reader.messages(connections=conns)]


def _ours(file: Path, topics=None):
    with IndexedMcap(file) as mcap:
        return [(t, n, bytes(d)) for block in mcap.blocks(topics)
                for t, n, d in zip(block.topics, block.log_ns, block.data)]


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
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp('mcap_chunks')
    bag = root / 'drive'
    # 256x144 frames: the recording spans many chunks.
    write_arc_bag(bag, duration=6.0, width=256, height=144)
    return bag


def test_same_messages_order_and_bytes_as_rosbags(drive):
    file = next(drive.glob('*.mcap'))
    with IndexedMcap(file) as mcap:
        assert len(mcap.chunks) > 5
        assert {c.compression for c in mcap.chunks} == {''}
    assert _ours(file) == _rosbags_messages(drive)
    subset = ['/odom', '/camera/camera_info']
    got = _ours(file, subset)
    assert got == _rosbags_messages(drive, subset)
    assert {t for t, _, _ in got} == set(subset)


@pytest.mark.parametrize('compression', ['zstd', 'lz4'])
def test_compressed_chunks_with_checksums_give_the_same_frames(drive, tmp_path, compression):
    packed = tmp_path / 'packed'
    shutil.copytree(drive, packed)
    file = next(packed.glob('*.mcap'))
    _rewrite(next(drive.glob('*.mcap')), file, compression)
    with IndexedMcap(file) as mcap:
        assert {c.compression for c in mcap.chunks} == {compression}
        assert len(mcap.chunks) > 1
    assert _ours(file) == _rosbags_messages(drive)
    with bags.open_bag(packed) as source:
        assert source._indexed_files() is not None  # the conversion reads through the index
    ref = list(bags.iter_bag_frames(drive, tmp_path / 'a'))
    got = list(bags.iter_bag_frames(packed, tmp_path / 'b'))
    assert len(got) == len(ref) > 0
    for a, b in zip(got, ref):
        assert a.timestamp == b.timestamp
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


def test_messages_out_of_order_inside_a_chunk_come_sorted_like_rosbags(drive, tmp_path):
    file = next(drive.glob('*.mcap'))
    reference = _ours(file)
    # One big chunk holding the messages in a shuffled order.
    order = np.random.default_rng(4).permutation(len(reference))
    shuffled = tmp_path / 'shuffled.mcap'
    _rewrite(file, shuffled, '', chunk_size=1 << 30, order=order)
    with IndexedMcap(shuffled) as mcap:
        assert len(mcap.chunks) == 1
    got = _ours(shuffled)
    assert [n for _, n, _ in got] == sorted(n for _, n, _ in reference)
    # Equal log times keep their order in the file (as rosbags' stable sort does).
    by_time = {}
    for topic, n, data in got:
        by_time.setdefault(n, []).append((topic, data))
    written = [reference[i] for i in order]
    for n, items in by_time.items():
        assert items == [(t, d) for t, m, d in written if m == n]


def test_layouts_it_cannot_read_in_order_are_refused(drive, tmp_path):
    file = next(drive.glob('*.mcap'))
    count = len(_ours(file))
    # Chunks overlapping in time: the last message moved to the front, small chunks.
    overlap = tmp_path / 'overlap.mcap'
    _rewrite(file, overlap, '', chunk_size=50_000, order=[count - 1] + list(range(count - 1)))
    with pytest.raises(McapLayoutError, match='overlap'):
        IndexedMcap(overlap)
    # No summary: the footer's summary offset is 0.
    data = bytearray(file.read_bytes())
    footer = len(data) - 8 - 29
    bare = tmp_path / 'bare.mcap'
    bare.write_bytes(bytes(data[:footer + 9]) + struct.pack('<QQI', 0, 0, 0) + data[-8:])
    with pytest.raises(McapLayoutError, match='summary'):
        IndexedMcap(bare)
    short = tmp_path / 'short.mcap'
    short.write_bytes(bytes(data[:100]))
    with pytest.raises(McapLayoutError):
        IndexedMcap(short)
    # A bag whose chunks overlap still converts, read through rosbags (which merges them).
    merged = tmp_path / 'merged'
    shutil.copytree(drive, merged)
    shutil.copyfile(overlap, next(merged.glob('*.mcap')))
    with bags.open_bag(merged) as source:
        assert source._indexed_files() is None
    ref = list(bags.iter_bag_frames(drive, tmp_path / 'a'))
    got = list(bags.iter_bag_frames(merged, tmp_path / 'b'))
    assert [f.timestamp for f in got] == [f.timestamp for f in ref] and ref
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


def _chunk_payload_offset(file: Path, index: int) -> int:
    """Byte offset of the records of the ``index``-th chunk (stored chunks)."""
    with IndexedMcap(file) as mcap:
        chunk = mcap.chunks[index]
        buf = mcap._map
        (n,) = struct.unpack_from('<I', buf, chunk.offset + 9 + 28)
        return chunk.offset + 9 + 28 + 4 + n + 8


def test_a_corrupt_chunk_is_named_and_the_part_before_it_kept(drive, tmp_path):
    broken = tmp_path / 'broken'
    shutil.copytree(drive, broken)
    file = next(broken.glob('*.mcap'))
    data = bytearray(file.read_bytes())
    with IndexedMcap(file) as mcap:
        n_chunks = len(mcap.chunks)
    at = _chunk_payload_offset(file, int(n_chunks * 0.85))  # past the 4 s horizon
    data[at + 1:at + 9] = struct.pack('<Q', 1 << 40)  # the first record's length: huge
    file.write_bytes(bytes(data))
    with IndexedMcap(file) as mcap:
        with pytest.raises(McapDataError, match='runs past its chunk'):
            list(mcap.blocks())
    reference = list(bags.iter_bag_frames(drive, tmp_path / 'ref'))
    got = bags.read_bag_frames(broken, tmp_path / 'out')
    assert isinstance(got.error, bags.BagReadError)
    message = str(got.error)
    assert str(broken) in message and file.name in message and 'chunk at byte' in message
    assert 0 < len(got.frames) < len(reference)
    for a, b in zip(got.frames, reference):
        assert a.timestamp == b.timestamp
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
    report = SkipReport()
    frames = list(bags.iter_bag_frames(broken, tmp_path / 'out2', report=report, strict=False))
    assert len(frames) == len(got.frames) and report.counts['bag read error'] == 1


def test_a_checksum_mismatch_is_caught(drive, tmp_path):
    file = tmp_path / 'crc.mcap'
    _rewrite(next(drive.glob('*.mcap')), file, '', chunk_size=100_000)
    data = bytearray(file.read_bytes())
    at = _chunk_payload_offset(file, 1)
    data[at + 40] ^= 0xFF  # inside the first message's data: lengths stay valid
    file.write_bytes(bytes(data))
    with IndexedMcap(file) as mcap:
        blocks = mcap.blocks()
        next(blocks)  # the first chunk is intact
        with pytest.raises(McapDataError, match='checksum'):
            next(blocks)


def test_chunks_without_a_wanted_channel_are_not_opened(drive, monkeypatch):
    file = next(drive.glob('*.mcap'))
    odometry = len(_rosbags_messages(drive, ['/odom']))
    opened = []
    with IndexedMcap(file) as mcap:
        original = mcap._records
        monkeypatch.setattr(mcap, '_records', lambda c: opened.append(c) or original(c))
        assert list(mcap.blocks(['/no/such/topic'])) == []
        assert opened == []
        assert sum(len(b) for b in mcap.blocks(['/odom'])) == odometry > 0
        assert len(opened) == len(mcap.chunks)
