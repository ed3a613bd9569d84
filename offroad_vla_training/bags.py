"""rosbag2 / MCAP drives -> ``Frame`` records (the user's own logs as training and test data).

A drive recorded with ``ros2 bag record`` (MCAP or sqlite3 storage, read through ``rosbags``) or a
bare ``.mcap`` file without ``metadata.yaml`` (read with the ``mcap`` library and its ROS 2
decoder) becomes one ``Frame`` per camera image: the image extracted once to a file, and the
vehicle's future positions at ``dt`` intervals in the frame of the vehicle at that image's stamp,
converted from REP-103 ``base_link`` (x forward, y left, z up) to the model frame (x right,
y forward, z up; DESIGN.md section 2).

Ego motion comes from ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or ``/tf`` (a chain
from ``odom``/``map`` to ``base_link``); poses are interpolated linearly in position and by slerp
in rotation. Images without enough future motion, with a gap in the pose stream or with
out-of-order stamps are skipped and counted in a ``SkipReport``.

The bag is read once, in log order, a block of messages at a time: an MCAP chunk, through the
file's chunk index (``mcap_chunks``), where the storage is indexed MCAP; else rosbags' or the
mcap library's message stream. Images wait (as views of their bytes) until the pose stream
has passed their horizon, so nothing is decoded or written for frames that are skipped.
Poses (a block's at once), CameraInfo and the kept images are read straight from their CDR
bytes (the layouts are documented at the readers; a full rosbags decode only where they do
not fit): JPEG bytes are written as recorded, raw images encoded to PNG in worker threads, in
order. A truncated or corrupt bag yields every
frame of its readable part, then raises ``BagReadError`` naming the file and what could be read.

Example::

    from offroad_vla_training.bags import iter_bag_frames
    for frame in iter_bag_frames('drive_2024_06_01', 'out/images'):
        print(frame.timestamp, frame.waypoints[-1])
"""
from __future__ import annotations

import collections
import logging
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_planner.trajectory import ros_to_model
from offroad_vla_training.file_output import RangeWriter
from offroad_vla_training.file_output import write_atomic as _write_atomic
from offroad_vla_training.frames import Calibration, Frame, SkipReport
from offroad_vla_training.mcap_chunks import (IndexedMcap, McapDataError, McapLayoutError,
                                              MessageBlock)

LOG = logging.getLogger(__name__)

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'
POSE_TYPES = ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PoseWithCovarianceStamped')
TF_TYPE = 'tf2_msgs/msg/TFMessage'
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'

# Largest spacing (s) of consecutive poses that is still interpolated across.
DEFAULT_MAX_GAP = 0.3
# Pose frames tried, in order, as the fixed frame when ego motion comes from /tf.
WORLD_FRAMES = ('odom', 'map', 'world')
# Images held back waiting for future poses before they are decided with what is known.
MAX_PENDING_IMAGES = 2000
# Images whose future is known are turned into frames this many at a time.
DECIDE_BATCH = 64
# JPEG frames written in the reading process before a writer process takes over.
WRITER_AFTER = 64
# Pose messages read together (``poses_from_cdr``): each call's numpy work costs about as
# much as reading 50 messages, and an MCAP chunk holds only a few dozen.
POSE_BATCH = 256
# Camera mount used when no transform base_link -> camera is in the bag (assumed, configurable;
# the planner node's default camera_xyz).
DEFAULT_CAMERA_XYZ = (0.0, 0.0, 1.5)
# Fast lossless PNG: the 'up' filter, then python-isal's deflate at level 1 (``fast_png``,
# 1.4 ms for a 640x360 camera-like frame); without isal, OpenCV's zlib level 1 Huffman-only
# after the same filter (6.5 ms; plain level 1 takes 18 ms for a few % fewer bytes).
# Level 0 (stored, our own writer) takes 0.5 ms but keeps every pixel byte.
FAST_PNG = 'fast'
STORED_PNG = 0
# Raw images are extracted as stored PNGs by default: a lossless, valid PNG written at memory
# speed (the conversion stays within a few times the cost of reading the bag), at the size of
# the raw pixels; 'fast' or a zlib level trades CPU (one zlib pass per frame) for ~25-35 %
# smaller files.
DEFAULT_PNG = STORED_PNG
PNG_LEVELS = ('stored', 'fast', '1', '2', '3', '4', '5', '6', '7', '8', '9')


def parse_png_level(text):
    """The PNG setting from a command line word: ``stored`` (= 0), ``fast`` or 0..9."""
    value = str(text).strip().lower()
    if value in ('stored', '0'):
        return STORED_PNG
    if value == FAST_PNG:
        return FAST_PNG
    if value.isdigit() and 1 <= int(value) <= 9:
        return int(value)
    raise ValueError(f"PNG level must be 'stored', 'fast' or 0..9, got {text!r}")


_MODEL_TO_ROS = np.array([[0.0, 1.0, 0.0, 0.0],
                          [-1.0, 0.0, 0.0, 0.0],
                          [0.0, 0.0, 1.0, 0.0],
                          [0.0, 0.0, 0.0, 1.0]])


class BagReadError(RuntimeError):
    """A bag that could not be read to its end (truncated, corrupt, unreadable).

    Attributes:
        path: the file that failed; reason: what the reader said; messages_read: messages read
            before the failure; last_stamp_ns: log time of the last readable message (or None);
            frames_kept: frames yielded from the readable part.
    """

    def __init__(self, path, reason: str, messages_read: int = 0,
                 last_stamp_ns: Optional[int] = None, frames_kept: int = 0,
                 topic_counts: Optional[Dict[str, int]] = None):
        self.path = Path(path)
        self.reason = reason
        self.messages_read = messages_read
        self.last_stamp_ns = last_stamp_ns
        self.frames_kept = frames_kept
        self.topic_counts = dict(topic_counts or {})
        if messages_read:
            span = f' up to log time {last_stamp_ns / 1e9:.3f} s' if last_stamp_ns else ''
            counts = ', '.join(f'{t}: {n}' for t, n in sorted(self.topic_counts.items()))
            readable = f'read {messages_read} messages{span}' + (f' ({counts})' if counts else '')
        else:
            readable = 'no message could be read'
        super().__init__(f'{self.path}: bag is truncated or corrupt ({reason}); {readable}; '
                         f'{frames_kept} frames from the readable part were kept')


# --------------------------------------------------------------------------------------------
# Reading: one interface over rosbags (directories, .db3) and the mcap library (bare .mcap)
# --------------------------------------------------------------------------------------------

@dataclass
class RawMessage:
    """One serialized message: topic, type name, log time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    log_ns: int
    data: bytes


class BagSource:
    """An opened bag: topic -> type map, raw message iteration in log order, and decoding.

    Use ``open_bag(path)``. ``messages`` stops at the first unreadable record and keeps the
    failure in ``error`` (a string) instead of raising, so callers keep what was read.
    """

    path: Path
    topics: Dict[str, str]
    message_count: Optional[int]
    error: Optional[str]
    msgdefs: Dict[str, Tuple[str, str]]  # msgtype -> (format 'msg'/'idl', text)

    def messages(self, topics: Optional[Sequence[str]] = None) -> Iterator[RawMessage]:
        raise NotImplementedError

    def blocks(self, topics: Optional[Sequence[str]] = None,
               size: int = 64) -> Iterator[MessageBlock]:
        """The same messages as ``messages``, ``size`` at a time (the converter reads these;
        sources that can do better hand out whole MCAP chunks)."""
        block = MessageBlock()
        for raw in self.messages(topics):
            block.topics.append(raw.topic)
            block.log_ns.append(raw.log_ns)
            block.data.append(raw.data)
            if len(block.topics) >= size:
                yield block
                block = MessageBlock()
        if block.topics:
            yield block

    def decode(self, msg: RawMessage):
        raise NotImplementedError

    def mapped_files(self) -> List[object]:
        """The memory maps that ``blocks`` hands out views of (for ``RangeWriter``)."""
        return []

    def close(self) -> None:
        pass

    def __enter__(self) -> 'BagSource':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _jazzy_typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class _RosbagsSource(BagSource):
    """rosbag2 directories (MCAP or sqlite3 storage) and ``.db3`` files through rosbags.

    Opened with ``rosbags.rosbag2.Reader`` rather than ``AnyReader``: the AnyReader parses every
    connection's message definition into a typestore when it opens (about two thirds of its
    opening time), which the conversion never needs when the CDR fast paths below read the
    messages. The typestore of a type is built on its first ``decode``, from the definition the
    bag carries (what the data was serialized with), else from the ROS 2 Jazzy store.
    """

    # Read MCAP storage through its chunk index (``mcap_chunks``) where the files allow it.
    use_index = True

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader

        self.path = path
        self.error = None
        self._indexed: List[IndexedMcap] = []
        self._reader = Reader(path)
        self._reader.open()
        self.topics = {t: info.msgtype for t, info in self._reader.topics.items()
                       if info.msgtype}
        self.message_count = self._reader.message_count
        self.msgdefs = {}
        for conn in self._reader.connections:
            fmt = getattr(conn.msgdef.format, 'name', '').lower()
            if fmt in ('msg', 'idl') and conn.msgdef.data:
                self.msgdefs.setdefault(conn.msgtype, (fmt, conn.msgdef.data))
        self._stores: Dict[str, object] = {}  # msgtype -> typestore that decodes it

    def messages(self, topics=None):
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, log_ns, data in self._reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, log_ns, data)
        except Exception as exc:  # any storage failure: keep what was read
            self.error = f'{type(exc).__name__}: {exc}'

    def _indexed_files(self) -> Optional[List[IndexedMcap]]:
        """The storage files as ``IndexedMcap`` when all of them are indexed MCAP files
        without rosbag2 compression, else None (rosbags reads them)."""
        if not self.use_index or self._reader.compression_mode:
            return None
        storages = getattr(self._reader.storage, 'storages', None) or []
        paths = [getattr(storage, 'path', None) for storage in storages]
        if not paths or any(p is None or Path(p).suffix != '.mcap' for p in paths):
            return None
        if not self._indexed:
            try:
                for p in paths:
                    self._indexed.append(IndexedMcap(p))
            except (McapLayoutError, OSError) as exc:
                LOG.debug('%s: read through rosbags (%s)', self.path, exc)
                self._close_indexed()
                return None
        return self._indexed

    def blocks(self, topics=None, size=64):
        files = self._indexed_files()
        if files is None:
            yield from super().blocks(topics, size)
            return
        for file in files:
            try:
                yield from file.blocks(topics)
            except (McapDataError, OSError) as exc:  # keep what was read
                self.error = f'{file.path.name}: {exc}'
                return

    def mapped_files(self):
        files = self._indexed_files()
        return [file.buffer for file in files] if files else []

    def _close_indexed(self) -> None:
        for file in self._indexed:
            file.close()
        self._indexed = []

    def decode(self, msg):
        store = self._stores.get(msg.msgtype)
        if store is None:
            store = self._stores[msg.msgtype] = _typestore_for(msg.msgtype,
                                                               self.msgdefs.get(msg.msgtype))
        return store.deserialize_cdr(msg.data, msg.msgtype)

    def close(self):
        self._close_indexed()
        if self._reader is not None:
            self._reader.close()
            self._reader = None


def _typestore_from_definition(msgtype: str, fmt: str, text: str):
    """A typestore with the types of one rosbag2 message definition (``msg`` or ``idl`` text,
    parsed the way rosbags' AnyReader parses them)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    types: dict = {}
    if fmt == 'msg':
        types.update(get_types_from_msg(text, msgtype))
    else:
        sep = '=' * 80 + '\n'
        if text.startswith(f'{sep}IDL: '):
            for part in text.split(sep)[1:]:
                types.update(get_types_from_idl(part.split('\n', 1)[1]))
        else:
            types.update(get_types_from_idl(text))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


def _typestore_for(msgtype: str, msgdef: Optional[Tuple[str, str]]):
    """A typestore holding ``msgtype`` as defined by the bag (``(format, text)`` as in
    ``BagSource.msgdefs``), else (no or unparsable definition) the Jazzy store."""
    if msgdef is not None:
        try:
            return _typestore_from_definition(msgtype, *msgdef)
        except Exception as exc:  # a broken definition: the standard type may still fit
            LOG.debug('message definition of %s unusable (%s); using ROS 2 Jazzy', msgtype, exc)
    return _jazzy_typestore()


class _McapStreamSource(BagSource):
    """MCAP files read record by record with the ``mcap`` library (no index or footer needed).

    Used for bare ``.mcap`` files and as the fallback for rosbag2 MCAP files whose summary is
    unreadable (a recorder killed mid-write). Messages are decoded with ``mcap_ros2`` when the
    file carries ``ros2msg`` schemas, else with the rosbags Jazzy typestore.
    """

    def __init__(self, files: Sequence[Path], path: Path,
                 known_topics: Optional[Dict[str, str]] = None):
        from mcap_ros2.decoder import DecoderFactory

        self.path = path
        self.files = list(files)
        self.error = None
        self._factory = DecoderFactory()
        self._schemas: Dict[str, object] = {}  # msgtype -> mcap Schema
        self._decoders: Dict[str, Callable] = {}
        self._typestore = None
        self.msgdefs = {}
        self.message_count = None
        self.topics = dict(known_topics) if known_topics else self._scan_topics()

    def _scan_topics(self) -> Dict[str, str]:
        from mcap.reader import make_reader

        topics: Dict[str, str] = {}
        for file in self.files:
            try:
                with open(file, 'rb') as stream:
                    summary = make_reader(stream).get_summary()
            except Exception:  # truncated: no summary; fall back to a record scan
                summary = None
            if summary is not None:
                for channel in summary.channels.values():
                    schema = summary.schemas.get(channel.schema_id)
                    if schema is not None:
                        topics[channel.topic] = schema.name
                        self._remember_schema(schema)
                if self.message_count is None:
                    self.message_count = 0
                if summary.statistics is not None:
                    self.message_count += summary.statistics.message_count
                continue
            self.message_count = None
            for schema, channel, _ in self._iter_file(file, None, scan=True):
                if schema is not None:
                    topics.setdefault(channel.topic, schema.name)
        return topics

    def _remember_schema(self, schema) -> None:
        if schema.name not in self._schemas:
            self._schemas[schema.name] = schema
            if schema.encoding == 'ros2msg':
                self.msgdefs[schema.name] = ('msg', schema.data.decode())
            elif schema.encoding == 'ros2idl':
                self.msgdefs[schema.name] = ('idl', schema.data.decode())

    def _iter_file(self, file: Path, topics, scan: bool = False):
        from mcap.reader import NonSeekingReader

        with open(file, 'rb') as stream:
            reader = NonSeekingReader(stream, validate_crcs=True)
            try:
                for schema, channel, message in reader.iter_messages(
                        topics=topics, log_time_order=False):
                    yield schema, channel, message
            except Exception as exc:
                if not scan:
                    raise
                LOG.debug('topic scan of %s stopped: %s', file, exc)

    def messages(self, topics=None):
        wanted = None if topics is None else list(topics)
        for file in self.files:
            try:
                for schema, channel, message in self._iter_file(file, wanted):
                    if schema is None:
                        continue
                    self._remember_schema(schema)
                    yield RawMessage(channel.topic, schema.name, message.log_time,
                                     message.data)
            except Exception as exc:
                found = f'{file.name}: {_describe_mcap_error(exc)}'
                self.error = f'{self.error}; {found}' if self.error else found
                return

    def decode(self, msg):
        decoder = self._decoders.get(msg.msgtype)
        if decoder is None:
            schema = self._schemas.get(msg.msgtype)
            if schema is not None and schema.encoding == 'ros2msg':
                decoder = self._factory.decoder_for('cdr', schema)
            if decoder is None:
                if self._typestore is None:
                    self._typestore = _jazzy_typestore()
                store = self._typestore
                decoder = (lambda data, t=msg.msgtype: store.deserialize_cdr(data, t))
            self._decoders[msg.msgtype] = decoder
        return decoder(msg.data)


def _describe_mcap_error(exc: Exception) -> str:
    name = type(exc).__name__
    if name == 'EndOfFile':
        return 'the file ends in the middle of a record (truncated recording)'
    if 'CRC' in name:
        return f'checksum mismatch ({exc})'
    return f'{name}: {exc}' if str(exc) else name


def _storage_files(bag_dir: Path) -> List[Path]:
    try:
        import yaml

        meta = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())
        names = meta['rosbag2_bagfile_information']['relative_file_paths']
        files = [bag_dir / Path(n).name for n in names]
        if all(f.exists() for f in files):
            return files
    except Exception:
        pass
    return sorted(bag_dir.glob('*.mcap'))


def open_bag(path) -> BagSource:
    """Open a rosbag2 directory, a ``.db3`` file or a (bare) ``.mcap`` file for reading.

    Raises:
        FileNotFoundError: when ``path`` does not exist.
        BagReadError: when nothing in it can be read (e.g. not a bag, or an empty file).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f'bag not found: {path}')
    if path.is_file() and path.suffix == '.mcap':
        source = _McapStreamSource([path], path)
        if not source.topics:
            raise BagReadError(path, 'no readable MCAP channel records')
        return source
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        files = sorted(path.glob('*.mcap'))
        if not files:
            raise BagReadError(path, 'a directory without metadata.yaml or .mcap files')
        return _McapStreamSource(files, path)
    try:
        return _RosbagsSource(path)
    except Exception as exc:
        reason = f'{type(exc).__name__}: {exc}'
    # A rosbag2 MCAP recording whose footer or index is missing is still readable in order.
    if path.is_dir():
        files = _storage_files(path)
        if files and all(f.suffix == '.mcap' for f in files):
            source = _McapStreamSource(files, path)
            if source.topics:
                # The index is unusable; say so even if the records all read back.
                source.error = f'index unreadable ({reason})'
                return source
    raise BagReadError(path, reason)


# --------------------------------------------------------------------------------------------
# Pose streams: interpolation (linear position, slerp rotation) with coverage checks
# --------------------------------------------------------------------------------------------

class NoCoverage(Exception):
    """The pose stream does not cover the requested times; ``category`` is the skip reason."""

    def __init__(self, category: str, detail: str):
        super().__init__(f'{category}: {detail}')
        self.category = category


class PoseTrack:
    """A growing time series of poses (ns stamps, positions, xyzw quaternions).

    Stamps must increase strictly; an older or equal stamp is dropped and counted in
    ``out_of_order`` (a pose stream running backwards cannot be interpolated). Appends are
    buffered as Python tuples and moved into growing numpy arrays when sampled (appending
    comes at 50-100 Hz, sampling in batches of frames).
    """

    def __init__(self, capacity: int = 1024):
        self._t = np.zeros(capacity, dtype=np.int64)
        self._pq = np.zeros((capacity, 7))  # x, y, z, qx, qy, qz, qw
        self._stored = 0
        self._rows: List[Tuple[float, ...]] = []
        self._stamps: List[int] = []
        self._last: Optional[int] = None
        self._gaps: Dict[int, Tuple[int, List[int]]] = {}  # max_gap -> (checked up to, idx)
        self.out_of_order = 0
        self.invalid = 0

    def append(self, stamp_ns: int, position, quat_xyzw) -> bool:
        px, py, pz = position
        qx, qy, qz, qw = quat_xyzw
        px, py, pz, qx, qy, qz, qw = (float(px), float(py), float(pz), float(qx), float(qy),
                                      float(qz), float(qw))
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not (math.isfinite(px + py + pz) and math.isfinite(norm) and norm > 1e-9):
            self.invalid += 1
            return False
        stamp_ns = int(stamp_ns)
        if self._last is not None and stamp_ns <= self._last:
            self.out_of_order += 1
            return False
        self._last = stamp_ns
        self._stamps.append(stamp_ns)
        self._rows.append((px, py, pz, qx / norm, qy / norm, qz / norm, qw / norm))
        return True

    @property
    def n(self) -> int:
        return self._stored + len(self._stamps)

    @property
    def latest(self) -> Optional[int]:
        return self._last

    def extend(self, stamps_ns, pq) -> int:
        """Append many poses at once: int64 stamps (n,) and rows (n, 7) of x, y, z, qx, qy,
        qz, qw. The same checks and counts as ``append`` one by one, vectorised (exactly the
        same arithmetic). Returns how many were kept."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        pq = np.asarray(pq, dtype=np.float64)
        if not len(stamps):
            return 0
        qx, qy, qz, qw = pq[:, 3], pq[:, 4], pq[:, 5], pq[:, 6]
        with np.errstate(invalid='ignore', over='ignore'):
            norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            valid = np.isfinite(pq[:, 0] + pq[:, 1] + pq[:, 2]) & np.isfinite(norm) & (
                norm > 1e-9)
        self.invalid += int(len(stamps) - valid.sum())
        floor = np.iinfo(np.int64).min
        running = np.maximum.accumulate(np.where(valid, stamps, floor))
        before = np.empty_like(running)
        before[0] = floor if self._last is None else self._last
        before[1:] = np.maximum(running[:-1], before[0])
        keep = valid & (stamps > before)
        self.out_of_order += int(valid.sum() - keep.sum())
        if not keep.any():
            return 0
        self._flush()
        kept = int(keep.sum())
        self._reserve(self._stored + kept)
        rows = pq[keep]
        rows[:, 3:] /= norm[keep, None]
        self._t[self._stored:self._stored + kept] = stamps[keep]
        self._pq[self._stored:self._stored + kept] = rows
        self._stored += kept
        self._last = int(stamps[keep][-1])
        return kept

    def _reserve(self, need: int) -> None:
        if need > len(self._t):
            size = max(need, 2 * len(self._t))
            t, pq = np.zeros(size, dtype=np.int64), np.zeros((size, 7))
            t[:self._stored], pq[:self._stored] = self._t[:self._stored], self._pq[:self._stored]
            self._t, self._pq = t, pq

    def _flush(self) -> None:
        if not self._stamps:
            return
        need = self._stored + len(self._stamps)
        self._reserve(need)
        self._t[self._stored:need] = self._stamps
        self._pq[self._stored:need] = self._rows
        self._stored = need
        self._stamps, self._rows = [], []

    @property
    def stamps(self) -> np.ndarray:
        self._flush()
        return self._t[:self._stored]

    def _bad_gaps(self, max_gap_ns: int) -> np.ndarray:
        """Indices i with stamps[i + 1] - stamps[i] > max_gap_ns (kept up to date)."""
        upto, found = self._gaps.get(max_gap_ns, (0, []))
        t = self._t[:self._stored]
        if len(t) - 1 > upto:
            found = found + (upto + np.flatnonzero(np.diff(t[upto:]) > max_gap_ns)).tolist()
            upto = len(t) - 1
            self._gaps[max_gap_ns] = (upto, found)
        return np.asarray(found, dtype=np.int64)

    def sample_batch(self, times_ns, max_gap_ns: int):
        """Sample F windows of K sorted times at once.

        Returns positions (F, K, 3), quaternions (F, K, 4) and, per window, None or the
        ``NoCoverage`` saying why it cannot be sampled (its rows are then meaningless).
        """
        self._flush()
        times = np.atleast_2d(np.asarray(times_ns, dtype=np.int64))
        f, k = times.shape
        t = self._t[:self._stored]
        problems: List[Optional[NoCoverage]] = [None] * f
        if len(t) < 2:
            problem = NoCoverage('no pose', f'{len(t)} poses in the stream so far')
            return np.zeros((f, k, 3)), np.tile([0.0, 0, 0, 1], (f, k, 1)), [problem] * f
        first = np.searchsorted(t, times[:, 0], side='right') - 1
        last = np.searchsorted(t, times[:, -1], side='left')
        bad = self._bad_gaps(max_gap_ns)
        gap_hit = np.searchsorted(bad, first, 'left') < np.searchsorted(bad, last, 'left')
        for i in np.flatnonzero((times[:, 0] < t[0]) | (times[:, -1] > t[-1]) | gap_hit):
            if times[i, 0] < t[0]:
                problems[i] = NoCoverage('no pose at image time',
                                         f'image at {times[i, 0] / 1e9:.3f} s precedes the '
                                         f'first pose at {t[0] / 1e9:.3f} s')
            elif times[i, -1] > t[-1]:
                problems[i] = NoCoverage('not enough future',
                                         f'needs poses until {times[i, -1] / 1e9:.3f} s, '
                                         f'stream ends at {t[-1] / 1e9:.3f} s')
            else:
                gaps = np.diff(t[first[i]:last[i] + 1])
                at = t[first[i] + int(gaps.argmax())]
                problems[i] = NoCoverage('pose gap', f'{gaps.max() / 1e9:.3f} s without a '
                                         f'pose after {at / 1e9:.3f} s (max_gap '
                                         f'{max_gap_ns / 1e9:g} s)')
        flat = np.clip(times.reshape(-1), t[0], t[-1])
        p, q = interpolate_poses(t, self._pq[:self._stored, :3], self._pq[:self._stored, 3:],
                                 flat)
        return p.reshape(f, k, 3), q.reshape(f, k, 4), problems

    def sample(self, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, np.ndarray]:
        """Positions (K, 3) and xyzw quaternions (K, 4) at ``times_ns`` (sorted), or raise
        NoCoverage."""
        p, q, problems = self.sample_batch([times_ns], max_gap_ns)
        if problems[0] is not None:
            raise problems[0]
        return p[0], q[0]


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product of (..., 4) xyzw quaternions (rotation a after b)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_conjugate(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_rotate(q, v) -> np.ndarray:
    """Rotate (..., 3) vectors by unit (..., 4) xyzw quaternions."""
    q, v = np.asarray(q, dtype=np.float64), np.asarray(v, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def slerp(qa, qb, frac) -> np.ndarray:
    """Spherical linear interpolation of unit xyzw quaternions, row by row (shortest arc)."""
    qa, qb = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
    frac = np.asarray(frac, dtype=np.float64)[..., None]
    dot = np.sum(qa * qb, axis=-1, keepdims=True)
    qb = np.where(dot < 0, -qb, qb)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    wa = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * theta) / safe)
    wb = np.where(small, frac, np.sin(frac * theta) / safe)
    q = wa * qa + wb * qb
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(stamps, positions, quats_xyzw, times) -> Tuple[np.ndarray, np.ndarray]:
    """Interpolate poses at ``times`` inside ``[stamps[0], stamps[-1]]``.

    Position: linear between the bracketing poses; rotation: slerp (constant angular rate on
    the shortest arc). ``stamps`` strictly increasing, at least two. Returns positions (K, 3)
    and unit xyzw quaternions (K, 4). Pure numpy.
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    times = np.asarray(times, dtype=np.int64)
    idx = np.clip(np.searchsorted(stamps, times, side='right') - 1, 0, len(stamps) - 2)
    span = (stamps[idx + 1] - stamps[idx]).astype(np.float64)
    frac = (times - stamps[idx]).astype(np.float64) / span
    pos = np.asarray(positions)
    p = pos[idx] + frac[:, None] * (pos[idx + 1] - pos[idx])
    quats = np.asarray(quats_xyzw)
    return p, slerp(quats[idx], quats[idx + 1], frac)


def relative_waypoints(positions, quats_xyzw) -> np.ndarray:
    """Future positions (rows 1..) in the body frame of the first pose, REP-103 axes."""
    p = np.asarray(positions, dtype=np.float64)
    q0 = np.asarray(quats_xyzw, dtype=np.float64)[0]
    return quat_rotate(np.broadcast_to(quat_conjugate(q0), (len(p) - 1, 4)), p[1:] - p[0])


class _Static:
    """A constant transform (from /tf_static, or a /tf edge with a single sample)."""

    def __init__(self, position, quat):
        self.p = np.asarray(position, dtype=np.float64)
        self.q = np.asarray(quat, dtype=np.float64)


class TfBuffer:
    """Transforms from ``/tf`` (time series per edge) and ``/tf_static`` (constant edges).

    Each child frame has one parent (a tree); a transform that would give a child a second
    parent is ignored and counted in ``conflicts``.
    """

    def __init__(self):
        self.parent: Dict[str, str] = {}
        self.dynamic: Dict[str, PoseTrack] = {}
        self.static: Dict[str, _Static] = {}
        self.conflicts = 0

    def add(self, parent: str, child: str, stamp_ns: int, position, quat,
            static: bool = False) -> None:
        parent, child = parent.lstrip('/'), child.lstrip('/')
        if self.parent.setdefault(child, parent) != parent:
            self.conflicts += 1
            return
        if static:
            self.static[child] = _Static(position, quat)
        else:
            self.dynamic.setdefault(child, PoseTrack()).append(stamp_ns, position, quat)

    def chain(self, target: str, source: str) -> Optional[List[Tuple[str, bool]]]:
        """Edges (child frame, forward?) taking points of ``source`` into ``target``."""
        up_source = self._ancestors(source)
        up_target = self._ancestors(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            return None
        down = up_target[:up_target.index(common)]  # target .. below common
        up = up_source[:up_source.index(common)]    # source .. below common
        # T_target_source = inv(T_common_target) * T_common_source
        return [(f, False) for f in down] + [(f, True) for f in reversed(up)]

    def _ancestors(self, frame: str) -> List[str]:
        frames = [frame]
        while frames[-1] in self.parent and len(frames) < 64:
            frames.append(self.parent[frames[-1]])
        return frames

    def latest(self, chain) -> Optional[int]:
        stamps = [self.dynamic[f].latest for f, _ in chain if f in self.dynamic]
        if any(s is None for s in stamps):
            return None
        return min(stamps) if stamps else np.iinfo(np.int64).max

    def sample_batch(self, chain, times_ns, max_gap_ns: int):
        """Compose the chain's transforms over F windows of K times: positions (F, K, 3),
        quaternions (F, K, 4), per-window problems (see ``PoseTrack.sample_batch``)."""
        times = np.atleast_2d(np.asarray(times_ns, dtype=np.int64))
        f, k = times.shape
        p = np.zeros((f, k, 3))
        q = np.tile([0.0, 0.0, 0.0, 1.0], (f, k, 1))
        problems: List[Optional[NoCoverage]] = [None] * f
        for frame, forward in chain:
            if frame in self.static:
                ep = np.broadcast_to(self.static[frame].p, (f, k, 3))
                eq = np.broadcast_to(self.static[frame].q / np.linalg.norm(self.static[frame].q),
                                     (f, k, 4))
            else:
                ep, eq, edge_problems = self.dynamic[frame].sample_batch(times, max_gap_ns)
                problems = [a or b for a, b in zip(problems, edge_problems)]
            if not forward:
                eq = quat_conjugate(eq)
                ep = -quat_rotate(eq, ep)
            p = p + quat_rotate(q, ep)
            q = quat_multiply(q, eq)
        return p, q, problems

    def sample(self, chain, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, np.ndarray]:
        """One window: positions (K, 3) and quaternions (K, 4), or raise NoCoverage."""
        p, q, problems = self.sample_batch(chain, [times_ns], max_gap_ns)
        if problems[0] is not None:
            raise problems[0]
        return p[0], q[0]

    def world_frame(self, base: str, preferred: Optional[str] = None) -> Optional[str]:
        ups = self._ancestors(base)
        if preferred:
            return preferred if preferred in ups else None
        for name in WORLD_FRAMES:
            if name in ups:
                return name
        return ups[-1] if len(ups) > 1 else None


# --------------------------------------------------------------------------------------------
# Message helpers (work on rosbags and mcap_ros2 objects alike)
# --------------------------------------------------------------------------------------------

def header_stamp_ns(data: bytes) -> Optional[int]:
    """The ``std_msgs/Header`` stamp of a CDR message that starts with a header, without decoding.

    Image, CompressedImage, CameraInfo, Odometry and PoseStamped all start with one: after the
    4-byte encapsulation header come ``int32 sec`` and ``uint32 nanosec``.
    """
    if len(data) < 12:
        return None
    order = '<' if data[1] & 1 else '>'
    sec, nsec = struct.unpack_from(order + 'iI', data, 4)
    return sec * 1_000_000_000 + nsec


def _skip_string(data, pos: int, order: str) -> int:
    """Offset after a CDR string starting at ``pos`` (uint32 length with the NUL, then bytes)."""
    pos += (-(pos - 4)) % 4
    (length,) = struct.unpack_from(order + 'I', data, pos)
    return pos + 4 + length


def _pose_offset(data, msgtype: str, order: str) -> int:
    """Where the 7 doubles of the pose start in a pose message's CDR bytes."""
    pos = _skip_string(data, 12, order)          # header.frame_id
    if msgtype == ODOMETRY_TYPE:
        pos = _skip_string(data, pos, order)     # child_frame_id
    return pos + (-(pos - 4)) % 8


def pose_from_cdr(data, msgtype: str) -> Optional[Tuple[int, Tuple, Tuple]]:
    """(stamp ns, position, xyzw quaternion) read straight from the CDR bytes of an Odometry,
    PoseStamped or PoseWithCovarianceStamped message, or None when the layout does not fit.

    Deserializing a whole Odometry (covariances, twist) costs ~10x more; odometry comes at
    50-100 Hz, so this is the conversion's hot path. Alignment is relative to the byte after
    the 4-byte encapsulation header, as CDR defines it.
    """
    try:
        order = '<' if data[1] & 1 else '>'
        sec, nsec = struct.unpack_from(order + 'iI', data, 4)
        values = struct.unpack_from(order + '7d', data, _pose_offset(data, msgtype, order))
    except (struct.error, IndexError, TypeError):
        return None
    return sec * 1_000_000_000 + nsec, values[:3], values[3:]


def poses_from_cdr(datas: Sequence, msgtype: str) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pose_from_cdr`` for many messages of one type: stamps (n,) int64, rows (n, 7) of
    x, y, z, qx, qy, qz, qw, and a mask of the messages read (the others need a full decode).

    Messages of one publisher share one layout (same length, same frame id strings), so the
    fields sit at the same offsets in all of them: those are read with one numpy gather. The
    layout is taken from the first message and checked on every row (length, byte order,
    string lengths); a message that differs goes through ``pose_from_cdr``.
    """
    n = len(datas)
    stamps, rows = np.zeros(n, dtype=np.int64), np.zeros((n, 7))
    ok = np.zeros(n, dtype=bool)
    if not n:
        return stamps, rows, ok
    first = bytes(datas[0])
    size = len(datas[0])
    try:
        little = bool(first[1] & 1)
        pos = _pose_offset(first, msgtype, '<')
    except (struct.error, IndexError):
        little, pos = False, size
    same = [i for i, d in enumerate(datas) if len(d) == size]
    if little and n > 1 and pos + 56 <= size and len(same) > 1:
        arr = np.frombuffer(b''.join([datas[i] for i in same]), dtype=np.uint8)
        arr = arr.reshape(len(same), size)
        head = np.frombuffer(first, dtype=np.uint8)
        # Every byte the layout was computed from must match: the encapsulation, and the
        # length fields of the strings before the pose (frame_id, child_frame_id).
        strings = [12]
        if msgtype == ODOMETRY_TYPE:
            after = _skip_string(first, 12, '<')
            strings.append(after + (-(after - 4)) % 4)
        fits = (arr[:, :2] == head[:2]).all(axis=1)
        for at in strings:
            fits &= (arr[:, at:at + 4] == head[at:at + 4]).all(axis=1)
        idx = np.asarray(same)[fits]
        arr = arr[fits]
        sec = np.ascontiguousarray(arr[:, 4:8]).view('<i4')[:, 0].astype(np.int64)
        nsec = np.ascontiguousarray(arr[:, 8:12]).view('<u4')[:, 0].astype(np.int64)
        stamps[idx] = sec * 1_000_000_000 + nsec
        rows[idx] = np.ascontiguousarray(arr[:, pos:pos + 56]).view('<f8')
        ok[idx] = True
    for i in np.flatnonzero(~ok):
        fast = pose_from_cdr(datas[i], msgtype)
        if fast is not None:
            stamps[i], rows[i, :3], rows[i, 3:] = fast[0], fast[1], fast[2]
            ok[i] = True
    return stamps, rows, ok


def camera_info_from_cdr(data) -> Optional[Tuple[str, np.ndarray]]:
    """(header.frame_id, K 3x3) straight from a CameraInfo's CDR bytes, or None."""
    try:
        order = '<' if data[1] & 1 else '>'
        (length,) = struct.unpack_from(order + 'I', data, 12)
        frame_id = bytes(data[16:16 + length]).rstrip(b'\0').decode()
        pos = 16 + length
        pos += (-(pos - 4)) % 4
        pos += 8                                      # height, width
        pos = _skip_string(data, pos, order)          # distortion_model
        pos += (-(pos - 4)) % 4
        (n_d,) = struct.unpack_from(order + 'I', data, pos)
        pos += 4
        pos += (-(pos - 4)) % 8
        pos += 8 * n_d                                # d
        k = struct.unpack_from(order + '9d', data, pos)
    except (struct.error, IndexError, TypeError, UnicodeDecodeError):
        return None
    return frame_id, np.asarray(k, dtype=np.float64).reshape(3, 3)


def compressed_payload(data) -> Optional[memoryview]:
    """The image bytes of a CompressedImage straight from its CDR, as a zero-copy view of
    ``data`` (None if the layout does not fit)."""
    try:
        order = '<' if data[1] & 1 else '>'
        pos = _skip_string(data, 12, order)          # header.frame_id
        pos = _skip_string(data, pos, order)         # format
        pos += (-(pos - 4)) % 4
        (length,) = struct.unpack_from(order + 'I', data, pos)
    except (struct.error, IndexError, TypeError):
        return None
    if pos + 4 + length > len(data):
        return None
    return memoryview(data)[pos + 4:pos + 4 + length]


@dataclass
class CdrImage:
    """The fields of a ``sensor_msgs/Image`` that image conversion reads (``image_to_bgr``,
    ``image_to_rgb``); ``data`` is a read-only uint8 view into the message's CDR bytes."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: np.ndarray


def image_from_cdr(data) -> Optional[CdrImage]:
    """A ``sensor_msgs/Image`` read straight from its CDR bytes without copying the pixels, or
    None when the layout does not fit (then decode the message in full).

    The layout relied on (XCDR1 plain, as rosbag2 and rclpy write it): 4 bytes encapsulation
    header (byte 1 bit 0: little endian), then, aligned relative to the byte after it,
    ``header.stamp`` (int32 sec, uint32 nanosec), ``header.frame_id`` (uint32 length with NUL,
    bytes), ``height``, ``width`` (uint32, 4-aligned), ``encoding`` (string), ``is_bigendian``
    (uint8), ``step`` (uint32, 4-aligned) and ``data`` (uint32 length, 4-aligned, then the
    bytes). rosbags' ``deserialize_cdr`` copies ``data`` into a new array (~0.2 ms for a
    640x360 rgb8 frame); this reads the ~40 header bytes and slices the rest.
    """
    try:
        order = '<' if data[1] & 1 else '>'
        pos = _skip_string(data, 12, order)          # header.frame_id
        pos += (-(pos - 4)) % 4
        height, width = struct.unpack_from(order + 'II', data, pos)
        start = pos + 12
        pos = _skip_string(data, pos + 8, order)     # encoding
        encoding = bytes(data[start:pos]).rstrip(b'\0').decode()
        is_bigendian = data[pos]
        pos += 1
        pos += (-(pos - 4)) % 4
        step, length = struct.unpack_from(order + 'II', data, pos)
        pos += 8
    except (struct.error, IndexError, TypeError, UnicodeDecodeError):
        return None
    if pos + length > len(data):
        return None
    pixels = np.frombuffer(data, dtype=np.uint8, count=length, offset=pos)
    return CdrImage(height, width, encoding, is_bigendian, step, pixels)


def _stamp(msg_header, log_ns: int) -> int:
    stamp = msg_header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns > 0 else int(log_ns)


def _vec(v) -> Tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _quat(q) -> Tuple[float, float, float, float]:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def ms_timestamp(stamp_ns: int) -> str:
    """A stamp in ns as the 13-digit millisecond string ORAD-3D names its frames with."""
    return f'{(int(stamp_ns) + 500_000) // 1_000_000:013d}'


def image_to_rgb(msg) -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB (copy), by the pixel conversion the planner
    node uses (``offroad_vla_planner.pixels.image_to_rgb``); trailing data bytes are allowed.

    Raises:
        ValueError: for an unsupported ``encoding`` or header fields that do not fit ``data``.
    """
    from offroad_vla_planner.pixels import image_to_rgb as convert

    return convert(msg, exact_size=False)


def compressed_kind(data: bytes) -> Optional[str]:
    """File extension for compressed image bytes (``.jpg``/``.png``) from their magic bytes."""
    head = bytes(data[:8])
    if head[:3] == b'\xff\xd8\xff':
        return '.jpg'
    if head == b'\x89PNG\r\n\x1a\n':
        return '.png'
    return None


def existing_files(folder) -> Dict[str, int]:
    """Name -> size of the files in ``folder`` ({} if it does not exist): one directory scan
    instead of a ``stat`` per frame when deciding which images are already extracted."""
    try:
        with os.scandir(folder) as entries:
            return {e.name: e.stat().st_size for e in entries if e.is_file()}
    except (FileNotFoundError, NotADirectoryError):
        return {}


def _png_params(png_level) -> List[int]:
    import cv2

    if png_level == FAST_PNG:
        return [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
                cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if not isinstance(png_level, int) or not 0 <= png_level <= 9:
        raise ValueError(f"png_level must be 'fast' or a zlib level 0..9, got {png_level!r}")
    if png_level == 0:  # stored: row filters would only cost time
        return [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER,
                cv2.IMWRITE_PNG_FILTER_NONE]
    return [cv2.IMWRITE_PNG_COMPRESSION, png_level]


def write_png(rgb: np.ndarray, path: Path, png_level=FAST_PNG) -> Path:
    """Encode an RGB array as PNG (lossless) and write it atomically."""
    if png_level == 0:
        _write_atomic(path, *stored_png(rgb))
        return path
    if png_level == FAST_PNG and _isal_compress is not None:
        _write_atomic(path, *fast_png(rgb))
        return path
    return _write_bgr_png(np.ascontiguousarray(rgb[..., ::-1]), path, png_level)


def _write_bgr_png(bgr: np.ndarray, path: Path, png_level) -> Path:
    import cv2

    ok, buf = cv2.imencode('.png', bgr, _png_params(png_level))
    if not ok:
        raise ValueError(f'PNG encoding failed for a {bgr.shape} image')
    _write_atomic(path, buf)
    return path


_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
_STORED_BLOCK = 65535  # the largest stored deflate block


# The stored PNG's checksums (CRC-32 per chunk, Adler-32 of the zlib stream) are most of its
# cost: python-isal's SIMD versions (the data extra) are 6-20x faster than zlib's, same values.
try:
    from isal.isal_zlib import adler32 as _adler32, crc32 as _crc32
except ImportError:
    _adler32, _crc32 = zlib.adler32, zlib.crc32


def _png_chunk(kind: bytes, pieces: Sequence) -> list:
    crc, size = _crc32(kind), 0
    for piece in pieces:
        crc = _crc32(piece, crc)
        size += len(piece)
    return [struct.pack('>I', size) + kind, *pieces, struct.pack('>I', crc)]


def stored_png(rgb: np.ndarray) -> list:
    """An (H, W, 3) uint8 RGB image (any strides) as the buffers of a PNG file whose pixels
    are not compressed (zlib level 0, filter none): what ``cv2.imencode`` writes at
    compression 0, without its per-pixel work (colour swap, zlib copies), so one copy of the
    pixels plus CRC-32 and Adler-32 over them (0.5 ms for 640x360 against 0.8 ms for OpenCV's
    colour swap and encode). Concatenated, the buffers are the file; the IDAT stored blocks
    are views of the one copy.

    Layout (PNG 1.2, RFC 1950/1951): signature, IHDR (8-bit truecolour), one IDAT holding the
    zlib stream (header 78 01; stored blocks of at most 65535 bytes, each ``BFINAL``, ``LEN``,
    ``NLEN`` little endian, then the bytes; Adler-32 of the scanlines, big endian), IEND.
    Scanlines are a filter byte 0 then the row's RGB bytes.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
        raise ValueError(f'stored_png needs an (H, W, 3) uint8 image, got {rgb.shape} '
                         f'{rgb.dtype}')
    h, w = rgb.shape[:2]
    lines = np.empty((h, 1 + 3 * w), np.uint8)
    lines[:, 0] = 0
    np.copyto(np.ndarray((h, w, 3), np.uint8, lines, 1, (lines.strides[0], 3, 1)), rgb)
    flat = memoryview(lines).cast('B')
    pieces: list = [b'\x78\x01']
    for start in range(0, len(flat), _STORED_BLOCK):
        size = min(_STORED_BLOCK, len(flat) - start)
        pieces.append(struct.pack('<BHH', start + size == len(flat), size, size ^ 0xFFFF))
        pieces.append(flat[start:start + size])
    pieces.append(struct.pack('>I', _adler32(flat)))
    return _png_file(w, h, pieces)


def _png_file(width: int, height: int, idat: Sequence) -> list:
    """The buffers of an 8-bit truecolour PNG file whose IDAT holds the zlib stream ``idat``
    (a sequence of buffers)."""
    header = struct.pack('>IIBBBBB', width, height, 8, 2, 0, 0, 0)
    return [_PNG_SIGNATURE, *_png_chunk(b'IHDR', [header]), *_png_chunk(b'IDAT', idat),
            *_png_chunk(b'IEND', [])]


try:
    from isal.isal_zlib import compress as _isal_compress
except ImportError:
    _isal_compress = None


def fast_png(rgb: np.ndarray) -> Optional[list]:
    """An (H, W, 3) uint8 RGB image as the buffers of a compressed PNG file: each scanline
    'up'-filtered (its difference to the line above, filter type 2), then deflated by
    python-isal at its level 1. None without python-isal (then OpenCV encodes 'fast').

    Written here because OpenCV's fastest setting (zlib level 1, Huffman only, up filter)
    takes 6.5 ms for a 640x360 frame; this takes 1.4 ms for a file of the same size
    (509 kB of 691 kB), and isal works without the GIL, so worker threads encode in parallel.
    """
    if _isal_compress is None:
        return None
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
        raise ValueError(f'fast_png needs an (H, W, 3) uint8 image, got {rgb.shape} '
                         f'{rgb.dtype}')
    h, w = rgb.shape[:2]
    rows = np.ascontiguousarray(rgb).reshape(h, 3 * w)
    lines = np.empty((h, 1 + 3 * w), np.uint8)
    lines[:, 0] = 2
    lines[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=lines[1:, 1:])  # uint8: modulo 256, as PNG wants
    return _png_file(w, h, [_isal_compress(memoryview(lines).cast('B'), 1)])


def _packed_view(msg) -> Optional[Tuple[np.ndarray, str]]:
    """(H, W, 3) view into an rgb8/bgr8/8UC3 Image's data (no copy) and its encoding; None
    for other encodings or a data buffer that does not fit the header."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if enc in ('rgb8', 'bgr8', '8uc3'):
        data = msg.data
        if not isinstance(data, np.ndarray):
            data = np.frombuffer(data, np.uint8)
        if h > 0 and w > 0 and step >= 3 * w and data.size >= h * step:
            return data[:h * step].reshape(h, step)[:, :3 * w].reshape(h, w, 3), enc
    return None


def _rgb_pixels(msg) -> np.ndarray:
    """(H, W, 3) RGB pixels of an Image message: a view into its data for rgb8/bgr8 (no copy),
    else ``image_to_rgb``."""
    view = _packed_view(msg)
    if view is None:
        return image_to_rgb(msg)
    px, enc = view
    return px[..., ::-1] if enc == 'bgr8' else px


def _encode_to(msg, path: Path, png_level) -> Path:
    """Convert, encode and write one raw Image message (runs in the worker threads)."""
    if png_level == 0:
        _write_atomic(path, *stored_png(_rgb_pixels(msg)))
        return path
    if png_level == FAST_PNG and _isal_compress is not None:
        _write_atomic(path, *fast_png(_rgb_pixels(msg)))
        return path
    return _write_bgr_png(image_to_bgr(msg), path, png_level)


def image_to_bgr(msg) -> np.ndarray:
    """``sensor_msgs/Image`` -> contiguous (H, W, 3) uint8 BGR with the fewest copies (what
    OpenCV encodes); other encodings go through ``image_to_rgb``."""
    import cv2

    view = _packed_view(msg)
    if view is None:
        return np.ascontiguousarray(image_to_rgb(msg)[..., ::-1])
    px, enc = view
    if enc == 'bgr8':
        return np.ascontiguousarray(px)
    return cv2.cvtColor(np.ascontiguousarray(px), cv2.COLOR_RGB2BGR)


def extract_image(msg, msgtype: str, out_stem: Path, png_level=DEFAULT_PNG) -> Path:
    """Write an image message to ``out_stem`` + ``.png``/``.jpg`` once; return the file.

    CompressedImage bytes (JPEG or PNG) are written as they are (no decode, no re-encode); raw
    Images are converted to RGB and encoded as PNG. An existing file is reused.

    Raises:
        ValueError: for an unsupported encoding or compressed format.
    """
    job = image_job(msg, msgtype, out_stem, png_level)
    return job() if callable(job) else job


class CopyJob:
    """Write compressed image bytes to ``path`` as they are; returns the path. A callable
    ``image_job``; ``target`` (the path as text) and ``payload`` let the writer process take
    it over instead."""

    __slots__ = ('path', 'target', 'payload')

    def __init__(self, path: Path, target: str, payload):
        self.path, self.target, self.payload = path, target, payload

    def __call__(self) -> Path:
        _write_atomic(self.target, self.payload)
        return self.path


def image_job(msg, msgtype: str, out_stem: Path, png_level=DEFAULT_PNG,
              payload=None, existing: Optional[Dict[str, int]] = None,
              folder: Optional[Path] = None):
    """The file for an image message: a Path when nothing (more) is to be done, else a
    callable that converts, encodes and writes it (or writes the compressed bytes as they
    are) and returns the Path (safe to run in a worker thread: OpenCV and the file calls
    release the GIL).

    ``msg`` is a decoded message or a ``CdrImage``; ``payload`` the bytes of a CompressedImage
    when already at hand (then ``msg`` may be None). ``existing`` (from ``existing_files`` of
    the output folder) replaces the per-file check on disk. An extracted image is reused:
    a PNG when it exists (it is written atomically), compressed bytes when the size matches.
    ``folder``, the folder ``out_stem`` lies in as a Path, makes the returned Path from it
    (joining a name costs half of parsing a whole path, and this runs once per frame).

    Raises:
        ValueError: for an unsupported compressed format (raw encodings fail in the job).
    """
    if msgtype.endswith('CompressedImage'):
        if payload is None:
            data = msg.data
            payload = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
        ext = compressed_kind(payload)
        if ext is None:
            fmt = getattr(msg, 'format', '?') if msg is not None else '?'
            raise ValueError(f'unsupported compressed image format {str(fmt)!r} '
                             '(neither JPEG nor PNG bytes)')
        # String operations, not pathlib: this runs once per frame (~3 us saved).
        target = os.fspath(out_stem) + ext
        path = folder / os.path.basename(target) if folder is not None else Path(target)
        if existing is not None:
            same = existing.get(os.path.basename(target)) == len(payload)
        else:
            try:
                same = path.stat().st_size == len(payload)
            except OSError:
                same = False
        if same:
            return path
        return CopyJob(path, target, payload)
    target = os.fspath(out_stem) + '.png'
    path = Path(target)
    if (os.path.basename(target) in existing) if existing is not None else path.exists():
        return path
    _png_params(png_level)  # a bad level fails here, not in a worker
    return lambda: _encode_to(msg, path, png_level)


def default_camera_pose(camera_xyz: Sequence[float] = DEFAULT_CAMERA_XYZ,
                        camera_rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Pose (4x4, in base_link) of the optical frame of a camera mounted at ``camera_xyz`` (m)
    with body orientation ``camera_rpy`` (rad, R = Rz(yaw) Ry(pitch) Rx(roll); the planner
    node's ``camera_xyz``/``camera_rpy`` convention: zero looks straight ahead)."""
    if len(camera_xyz) != 3 or len(camera_rpy) != 3:
        raise ValueError(f'camera_xyz and camera_rpy need 3 values each, got '
                         f'{list(camera_xyz)} and {list(camera_rpy)}')
    roll, pitch, yaw = (float(v) for v in camera_rpy)
    body = Rotation.from_euler('ZYX', [yaw, pitch, roll]).as_matrix()
    pose = np.eye(4)
    # Optical axes in the camera body: z forward (= x), x right (= -y), y down (= -z).
    pose[:3, :3] = body @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose[:3, 3] = np.asarray(camera_xyz, dtype=np.float64)
    return pose


def calibration_from(K, camera_pose_in_base) -> Calibration:
    """Calibration mapping model-frame points to pixels, from CameraInfo K and the camera pose.

    ``camera_pose_in_base`` is the optical frame's pose in REP-103 base_link (4x4), so
    ``RT = inv(pose) @ model_to_ros``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    RT = np.linalg.inv(np.asarray(camera_pose_in_base, dtype=np.float64)) @ _MODEL_TO_ROS
    return Calibration(K=K, RT=RT)


# --------------------------------------------------------------------------------------------
# Topic selection
# --------------------------------------------------------------------------------------------

def _only(candidates: List[str], what: str, path: Path, option: str) -> str:
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise ValueError(f'{path}: no {what} topic found')
    raise ValueError(f'{path}: several {what} topics {sorted(candidates)}; choose one with '
                     f'{option}')


def select_topics(topics: Dict[str, str], path, image_topic: Optional[str] = None,
                  pose_topic: Optional[str] = None) -> Tuple[str, str]:
    """Pick the camera and ego-motion topics of a bag (given ones are checked).

    Ego motion, first kind present wins: Odometry, then PoseStamped, then ``/tf``; within the
    winning kind the topic must be unique.

    Raises:
        ValueError: naming the topics found when a choice is missing or ambiguous, or when a
            given topic is absent or of an unusable type.
    """
    path = Path(path)
    if image_topic is None:
        image_topic = _only([t for t, m in topics.items() if m in IMAGE_TYPES], 'camera image',
                            path, '--image-topic')
    elif topics.get(image_topic) not in IMAGE_TYPES:
        raise ValueError(f'{path}: image_topic {image_topic!r} is '
                         f'{topics.get(image_topic, "not in the bag")}; image topics there: '
                         f'{sorted(t for t, m in topics.items() if m in IMAGE_TYPES)}')
    usable = (ODOMETRY_TYPE, TF_TYPE) + POSE_TYPES
    if pose_topic is None:
        for kinds in ((ODOMETRY_TYPE,), POSE_TYPES):
            found = [t for t, m in topics.items() if m in kinds]
            if found:
                pose_topic = _only(found, 'ego-motion', path, '--pose-topic')
                break
        else:
            if topics.get(TF_TOPIC) != TF_TYPE:
                raise ValueError(f'{path}: no ego-motion topic (Odometry, PoseStamped or /tf) '
                                 f'among {sorted(topics)}')
            pose_topic = TF_TOPIC
    elif topics.get(pose_topic) not in usable:
        raise ValueError(f'{path}: pose_topic {pose_topic!r} is '
                         f'{topics.get(pose_topic, "not in the bag")}; expected one of '
                         f'{", ".join(usable)}')
    return image_topic, pose_topic


def _camera_info_topic(topics: Dict[str, str], image_topic: str) -> Optional[str]:
    infos = [t for t, m in topics.items() if m == CAMERA_INFO_TYPE]
    ns = image_topic.rstrip('/').rsplit('/', 1)[0]
    if ns.endswith('/image_raw'):  # /camera/image_raw/compressed
        ns = ns.rsplit('/', 1)[0]
    same = [t for t in infos if t == ns + '/camera_info']
    if same:
        return same[0]
    return infos[0] if len(infos) == 1 else None


# --------------------------------------------------------------------------------------------
# Bag -> frames
# --------------------------------------------------------------------------------------------

@dataclass
class _Pending:
    stamp_ns: int
    timestamp: str
    raw: RawMessage


@dataclass
class _Camera:
    K: Optional[np.ndarray] = None
    frame_id: str = ''
    calib: Optional[Calibration] = None
    source: str = ''


@dataclass
class BagFrames:
    """What ``read_bag_frames`` returns: frames, the skip report and a read error, if any."""

    frames: List[Frame]
    report: SkipReport
    error: Optional[BagReadError] = None
    info: Dict[str, object] = field(default_factory=dict)


def iter_bag_frames(bag_path, image_dir, image_topic: Optional[str] = None,
                    pose_topic: Optional[str] = None, num_waypoints: int = 8, dt: float = 0.5,
                    report: Optional[SkipReport] = None, *, max_gap: float = DEFAULT_MAX_GAP,
                    split: str = 'bag', sequence: Optional[str] = None,
                    base_frame: str = 'base_link', world_frame: Optional[str] = None,
                    camera_xyz: Sequence[float] = DEFAULT_CAMERA_XYZ,
                    camera_rpy: Sequence[float] = (0.0, 0.0, 0.0), strict: bool = True,
                    progress: bool = False, info: Optional[dict] = None,
                    png_level=DEFAULT_PNG, workers: Optional[int] = None) -> Iterator[Frame]:
    """Yield one ``Frame`` per usable camera image of a bag, in stamp order.

    Args:
        bag_path: rosbag2 directory, ``.db3`` or ``.mcap`` file (bare files need no metadata).
        image_dir: images go to ``image_dir/<sequence>/<13-digit ms>.png`` (raw Image) or
            ``.jpg``/``.png`` (CompressedImage bytes as recorded); existing files are reused.
        image_topic, pose_topic: found automatically when unambiguous (see ``select_topics``);
            ``pose_topic='/tf'`` uses the transform chain ``world_frame`` -> ``base_frame``.
        num_waypoints, dt: the future sampled at ``t + dt, ..., t + num_waypoints * dt``.
        report: skips are counted here (reasons: ``not enough future``, ``pose gap``,
            ``out-of-order image stamp``, ``duplicate timestamp``, ``bad image``, ...).
        max_gap: largest pose spacing (s) interpolated across inside an image's horizon.
        split, sequence: the frames' identity (sequence defaults to the bag's name).
        world_frame: fixed frame for ``/tf`` (default: first of odom, map, world above base).
        camera_xyz, camera_rpy: camera mount in ``base_frame`` (see ``default_camera_pose``),
            used for the calibration when the bag has CameraInfo but no transform from
            ``base_frame`` to the camera frame.
        strict: raise ``BagReadError`` after the readable part when the bag is truncated or
            corrupt; else log it and count it in ``report`` under ``bag read error``.
        progress: show a tqdm bar over messages.
        info: filled with what was read (topics, counts, error) for reports.
        png_level: PNG settings for raw images: 0 (default, ``DEFAULT_PNG``) stores the
            pixels uncompressed (about 3x faster to write than ``'fast'``, files the size of
            the raw pixels); ``'fast'`` (``fast_png``: isal deflate level 1) or a zlib level
            1..9 compress.
        workers: threads encoding PNGs while the bag is read (default: up to 4 by CPU
            count; 0 encodes in the calling thread). For JPEG bytes in stored MCAP chunks,
            any value above 0 lets a child process write them once ``WRITER_AFTER`` frames
            are done (``file_output.RangeWriter``; not on one CPU or in a daemonic process).
            A frame is yielded once its file exists.

    Raises:
        ValueError: bad arguments or topics (named, with what the bag offers).
        BagReadError: see ``strict``.
    """
    if not isinstance(num_waypoints, int) or num_waypoints < 1:
        raise ValueError(f'num_waypoints must be a positive integer, got {num_waypoints!r}')
    if not dt > 0:
        raise ValueError(f'dt must be > 0 s, got {dt!r}')
    if not max_gap > 0:
        raise ValueError(f'max_gap must be > 0 s, got {max_gap!r}')
    bag_path = Path(bag_path)
    report = report if report is not None else SkipReport()
    info = info if info is not None else {}
    source = open_bag(bag_path)
    try:
        yield from _convert(source, Path(image_dir), image_topic, pose_topic, num_waypoints, dt,
                            report, max_gap, split, sequence, base_frame, world_frame,
                            (camera_xyz, camera_rpy), strict, progress, info,
                            (png_level, workers))
    finally:
        source.close()


def _run_image_jobs(jobs: List[Callable[[], Path]]) -> List[object]:
    """Run image jobs in order (in a worker thread): each one's Path, or the exception it
    raised (one bad image never stops the others)."""
    results: List[object] = []
    for job in jobs:
        try:
            results.append(job())
        except Exception as exc:
            results.append(exc)
    return results


def default_workers() -> int:
    """PNG encoding threads when not given: min(4, the CPUs this process may use)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(4, cpus))


def _convert(source: BagSource, image_dir: Path, image_topic, pose_topic, num_waypoints, dt,
             report: SkipReport, max_gap, split, sequence, base_frame, world_frame,
             camera_mount, strict, progress, info, encoding) -> Iterator[Frame]:
    path = source.path
    image_topic, pose_topic = select_topics(source.topics, path, image_topic, pose_topic)
    image_type = source.topics[image_topic]
    pose_type = source.topics[pose_topic]
    info_topic = _camera_info_topic(source.topics, image_topic)
    sequence = sequence or (path.stem if path.is_file() else path.name)
    out_dir = image_dir / sequence
    horizon_ns = int(round(num_waypoints * dt * 1e9))
    offsets = np.round(np.arange(num_waypoints + 1) * dt * 1e9).astype(np.int64)
    max_gap_ns = int(round(max_gap * 1e9))
    use_tf = pose_type == TF_TYPE
    tf = TfBuffer()
    track = PoseTrack()
    camera = _Camera()
    wanted = [image_topic, pose_topic]
    for extra in (info_topic, TF_TOPIC if TF_TOPIC in source.topics else None,
                  TF_STATIC_TOPIC if TF_STATIC_TOPIC in source.topics else None):
        if extra and extra not in wanted:
            wanted.append(extra)
    info.update(bag=str(path), image_topic=image_topic, image_type=image_type,
                pose_topic=pose_topic, pose_type=pose_type, camera_info_topic=info_topic,
                sequence=sequence, split=split)
    pending: collections.deque = collections.deque()
    last_image_ns = None
    seen_ts = set()
    counts: collections.Counter = collections.Counter()
    last_log_ns = None
    kept_before = report.kept
    chain_cache: Dict[str, object] = {}

    def poses_latest() -> Optional[int]:
        if not use_tf:
            return track.latest
        chain = vehicle_chain()
        return None if chain is None else tf.latest(chain)

    def vehicle_chain():
        if 'chain' not in chain_cache:
            world = tf.world_frame(base_frame, world_frame)
            chain = tf.chain(world, base_frame) if world else None
            if not chain:
                return None
            chain_cache['chain'] = chain
            info['world_frame'] = world
        return chain_cache['chain']

    def sample_batch(times):
        if not use_tf:
            return track.sample_batch(times, max_gap_ns)
        chain = vehicle_chain()
        if chain is None:
            problem = NoCoverage('no pose', f'no /tf chain from {world_frame or "odom/map"} '
                                 f'to {base_frame}')
            return None, None, [problem] * len(times)
        return tf.sample_batch(chain, times, max_gap_ns)

    def calibration(stamp_ns: int) -> Optional[Calibration]:
        if camera.K is None:
            return None
        if camera.calib is not None:
            return camera.calib
        pose = None
        chain = tf.chain(base_frame, camera.frame_id) if camera.frame_id else None
        if chain and all(f in tf.static for f, _ in chain):
            p, r = tf.sample(chain, [stamp_ns], max_gap_ns)
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat(r[0]).as_matrix()
            pose[:3, 3] = p[0]
            camera.source = 'tf'
        if pose is None:
            pose = default_camera_pose(*camera_mount)
            camera.source = (f'camera_xyz {list(camera_mount[0])}, camera_rpy '
                             f'{list(camera_mount[1])}')
        camera.calib = calibration_from(camera.K, pose)
        info['camera_pose_source'] = camera.source
        return camera.calib

    png_level, workers = encoding
    if workers is None:
        workers = default_workers()
    pool = None
    compressed = image_type.endswith('CompressedImage')
    # JPEG bytes lying in a mapped (stored) MCAP chunk are written by a child process beside
    # the reading (``RangeWriter``); other JPEG bytes inline: a worker thread needs the GIL
    # back after each file call, which it gets only at the reading thread's switch interval
    # (measured 20 % slower than inline).
    # Started once WRITER_AFTER frames are written (starting it costs ~3 ms: a drive of a few
    # seconds is done sooner without).
    writers = {'writer': None, 'wanted': compressed and workers > 0, 'written': 0}
    if workers > 0 and not compressed:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix='png')
    # (key, frame, ticket/future or None, index of the frame's result in it), in stamp order.
    inflight: collections.deque = collections.deque()
    existing = existing_files(out_dir)
    out_folder = os.fspath(out_dir)

    def decide(items: List[_Pending]) -> None:
        """Waypoints for a batch of images at once; kept ones go into ``inflight``."""
        stamps = np.array([item.stamp_ns for item in items], dtype=np.int64)
        positions, quats, problems = sample_batch(stamps[:, None] + offsets[None, :])
        if positions is not None:
            q0 = np.broadcast_to(quat_conjugate(quats[:, :1]), (len(items), num_waypoints, 4))
            rel = ros_to_model(quat_rotate(q0, positions[:, 1:] - positions[:, :1]))
        kept = []
        writer = writers['writer']
        if writer is None and writers['wanted'] and writers['written'] >= WRITER_AFTER:
            writer = writers['writer'] = RangeWriter.start(source.mapped_files())
            writers['wanted'] = False
        for i, item in enumerate(items):
            key = f'{split}_{sequence}_{item.timestamp}'
            if problems[i] is not None:
                report.skip(key, str(problems[i]), problems[i].category)
                continue
            stem = os.path.join(out_folder, item.timestamp)
            try:
                # Only the kept frames' images are touched, straight from their CDR bytes
                # (JPEG bytes sliced, raw pixels viewed); a full decode only if that fails.
                if compressed:
                    payload, msg = compressed_payload(item.raw.data), None
                else:
                    payload, msg = None, image_from_cdr(item.raw.data)
                if payload is None and msg is None:
                    msg = source.decode(item.raw)
                job = image_job(msg, image_type, stem, png_level, payload, existing, out_dir)
                # Where the writer process can take the bytes: (map index, offset).
                at = writer.locate(job.payload) if callable(job) and writer else None
                if callable(job) and pool is None and at is None:
                    job = job()
            except Exception as exc:  # one bad image never stops the conversion
                report.skip(key, f'bad image: {type(exc).__name__}: {exc}', 'bad image')
                continue
            image_path = (job if isinstance(job, Path) else
                          job.path if isinstance(job, CopyJob) else Path(stem))
            frame = Frame(dataset='bag', split=split, sequence=sequence,
                          timestamp=item.timestamp, image_path=image_path,
                          waypoints=rel[i], dt=dt, calib=calibration(item.stamp_ns),
                          target='poses',
                          extra={'stamp_ns': item.stamp_ns, 'bag': str(path),
                                 'image_topic': image_topic, 'pose_topic': pose_topic})
            kept.append((key, frame, job if callable(job) else None, at))
        jobs = [entry for entry in kept if entry[2] is not None]
        writers['written'] += len(kept)
        tasks = {}
        if writer is not None and jobs:
            ticket = writer.submit([at + (len(job.payload), job.target)
                                    for _, _, job, at in jobs])
            tasks = {key: (ticket, index) for index, (key, _, _, _) in enumerate(jobs)}
        elif jobs:
            # Encodes go to the threads in ``workers`` runs of consecutive frames: one task per
            # run, not per frame.
            runs = max(1, min(workers, len(jobs)))
            size = -(-len(jobs) // runs)
            for start in range(0, len(jobs), size):
                run = jobs[start:start + size]
                future = pool.submit(_run_image_jobs, [job for _, _, job, _ in run])
                for index, (key, _, _, _) in enumerate(run):
                    tasks[key] = (future, index)
        for key, frame, _, _ in kept:
            task, index = tasks.get(key, (None, 0))
            inflight.append((key, frame, task, index))

    def drain(limit: int) -> Iterator[Frame]:
        """Yield finished frames in order, waiting while more than ``limit`` are in flight."""
        while inflight and (len(inflight) > limit or inflight[0][2] is None
                            or inflight[0][2].done()):
            key, frame, task, index = inflight.popleft()
            if task is not None:
                result = task.result()[index]  # a Path, None (written), or what went wrong
                if isinstance(result, (Exception, str)):
                    name = type(result).__name__ + ': ' if isinstance(result, Exception) else ''
                    report.skip(key, f'bad image: {name}{result}', 'bad image')
                    continue
                if result is not None:
                    frame.image_path = result
            report.keep()
            yield frame

    decidable: List[_Pending] = []

    def ready(final: bool) -> Iterator[Frame]:
        latest = None if final else poses_latest()
        while pending:
            head = pending[0]
            if not final and len(pending) <= MAX_PENDING_IMAGES and (
                    latest is None or head.stamp_ns + horizon_ns > latest):
                break
            decidable.append(pending.popleft())
        # Frames are decided in batches: the numpy work per batch costs about one frame's.
        if decidable and (final or len(decidable) >= DECIDE_BATCH):
            decide(decidable)
            decidable.clear()
        yield from drain(0 if final else 2 * DECIDE_BATCH + 2 * workers)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=source.message_count, desc=f'bag {sequence}', unit='msg')

    def add_poses(datas: List, logs: List[int]) -> None:
        """A block's pose messages, read together (see ``poses_from_cdr``)."""
        stamps, rows, ok = poses_from_cdr(datas, pose_type)
        for i in np.flatnonzero(~ok):
            try:
                msg = source.decode(RawMessage(pose_topic, pose_type, logs[i], datas[i]))
                pose = msg.pose.pose if pose_type != POSE_TYPES[0] else msg.pose
                stamps[i] = _stamp(msg.header, logs[i])
                rows[i] = _vec(pose.position) + _quat(pose.orientation)
                ok[i] = True
            except Exception as exc:  # an undecodable message: count it, go on
                counts['undecodable'] += 1
                LOG.debug('undecodable message on %s: %s', pose_topic, exc)
        stamps = np.where(stamps > 0, stamps, np.asarray(logs, dtype=np.int64))
        track.extend(stamps[ok], rows[ok])

    pose_datas: List = []
    pose_logs: List[int] = []
    try:
        for block in source.blocks(wanted):
            counts.update(block.topics)
            last_log_ns = block.log_ns[-1]
            if bar is not None:
                bar.update(len(block))
            for topic, log_ns, data in zip(block.topics, block.log_ns, block.data):
                if topic == pose_topic and not use_tf:
                    pose_datas.append(data)
                    pose_logs.append(log_ns)
                    continue
                try:
                    if topic == image_topic:
                        stamp = header_stamp_ns(data) or log_ns
                        ts = ms_timestamp(stamp)
                        if last_image_ns is not None and stamp <= last_image_ns:
                            report.skip(f'{split}_{sequence}_{ts}',
                                        f'out-of-order image stamp: {stamp / 1e9:.3f} s after '
                                        f'{last_image_ns / 1e9:.3f} s', 'out-of-order image stamp')
                            continue
                        last_image_ns = stamp
                        if ts in seen_ts:
                            report.skip(f'{split}_{sequence}_{ts}',
                                        'duplicate timestamp: two images in one millisecond',
                                        'duplicate timestamp')
                            continue
                        seen_ts.add(ts)
                        pending.append(_Pending(stamp, ts,
                                                RawMessage(topic, image_type, log_ns, data)))
                    elif topic == info_topic:
                        if camera.K is None:
                            fast = camera_info_from_cdr(data)
                            if fast is None:
                                msg = source.decode(RawMessage(topic, CAMERA_INFO_TYPE, log_ns,
                                                               data))
                                fast = (str(msg.header.frame_id),
                                        np.asarray(msg.k, dtype=np.float64).reshape(3, 3))
                            camera.frame_id, camera.K = fast[0].lstrip('/'), fast[1]
                    elif topic in (TF_TOPIC, TF_STATIC_TOPIC):
                        msg = source.decode(RawMessage(topic, TF_TYPE, log_ns, data))
                        for tr in msg.transforms:
                            tf.add(tr.header.frame_id, tr.child_frame_id,
                                   _stamp(tr.header, log_ns), _vec(tr.transform.translation),
                                   _quat(tr.transform.rotation),
                                   static=topic == TF_STATIC_TOPIC)
                except Exception as exc:  # an undecodable message: count it, go on
                    counts['undecodable'] += 1
                    LOG.debug('undecodable message on %s: %s', topic, exc)
            if len(pose_datas) >= POSE_BATCH or (pose_datas
                                                 and len(pending) > MAX_PENDING_IMAGES):
                add_poses(pose_datas, pose_logs)
                pose_datas, pose_logs = [], []
            # Cheap test first: most blocks make no image decidable.
            head = pending[0] if pending else None
            if head is not None and (len(pending) > MAX_PENDING_IMAGES or (
                    (latest := poses_latest()) is not None
                    and head.stamp_ns + horizon_ns <= latest)):
                yield from ready(final=False)
        if pose_datas:
            add_poses(pose_datas, pose_logs)
        if bar is not None:
            bar.close()
        yield from ready(final=True)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if writers['writer'] is not None:
            writers['writer'].close()
    info.update(messages=dict(counts), pose_out_of_order=track.out_of_order,
                pose_invalid=track.invalid, tf_conflicts=tf.conflicts,
                frames=report.kept - kept_before)
    if source.error:
        error = BagReadError(path, source.error, sum(v for k, v in counts.items()
                                                     if k != 'undecodable'),
                             last_log_ns, report.kept - kept_before,
                             {k: v for k, v in counts.items() if k != 'undecodable'})
        info['error'] = str(error)
        if strict:
            raise error
        LOG.error('%s', error)
        report.skip(str(path), str(error), 'bag read error')


def read_bag_frames(bag_path, image_dir, **kwargs) -> BagFrames:
    """All frames of a bag as a list, keeping the readable part of a truncated bag.

    Same arguments as ``iter_bag_frames``; a ``BagReadError`` is returned in ``error`` instead
    of raised.
    """
    report = kwargs.pop('report', None) or SkipReport()
    info: dict = kwargs.pop('info', None) or {}
    kwargs['strict'] = True
    frames: List[Frame] = []
    error = None
    try:
        for frame in iter_bag_frames(bag_path, image_dir, report=report, info=info, **kwargs):
            frames.append(frame)
    except BagReadError as exc:
        error = exc
    return BagFrames(frames=frames, report=report, error=error, info=info)


def bag_topics(bag_path) -> Dict[str, str]:
    """Topic -> message type of a bag (for listing, and for choosing topics by hand)."""
    with open_bag(bag_path) as source:
        return dict(source.topics)
