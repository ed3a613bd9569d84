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

The bag is read once, in log order: images wait (as raw bytes) until the pose stream has passed
their horizon, so nothing is decoded or written for frames that are skipped. A truncated or
corrupt bag yields every frame of its readable part, then raises ``BagReadError`` naming the file
and what could be read.

Example::

    from offroad_vla_training.bags import iter_bag_frames
    for frame in iter_bag_frames('drive_2024_06_01', 'out/images'):
        print(frame.timestamp, frame.waypoints[-1])
"""
from __future__ import annotations

import collections
import logging
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_planner.trajectory import ros_to_model
from offroad_vla_training.frames import Calibration, Frame, SkipReport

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
# Camera mount used when no transform base_link -> camera is in the bag (assumed, configurable;
# the planner node's default camera_xyz).
DEFAULT_CAMERA_XYZ = (0.0, 0.0, 1.5)
PNG_COMPRESSION = 1  # fast; PNG stays lossless at any level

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

    def decode(self, msg: RawMessage):
        raise NotImplementedError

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
    """rosbag2 directories (MCAP or sqlite3 storage) and ``.db3`` files through rosbags."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader

        self.path = path
        self.error = None
        self._reader = AnyReader([path], default_typestore=_jazzy_typestore())
        self._reader.open()
        self.topics = {t: info.msgtype for t, info in self._reader.topics.items()
                       if info.msgtype}
        self.message_count = self._reader.message_count
        self.msgdefs = {}
        for conn in self._reader.connections:
            fmt = getattr(conn.msgdef.format, 'name', '').lower()
            if fmt in ('msg', 'idl') and conn.msgdef.data:
                self.msgdefs[conn.msgtype] = (fmt, conn.msgdef.data)
        self._typestore = self._reader.typestore

    def messages(self, topics=None):
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, log_ns, data in self._reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, log_ns, data)
        except Exception as exc:  # any storage failure: keep what was read
            self.error = f'{type(exc).__name__}: {exc}'

    def decode(self, msg):
        return self._typestore.deserialize_cdr(msg.data, msg.msgtype)

    def close(self):
        if self._reader is not None:
            self._reader.close()
            self._reader = None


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
    ``out_of_order`` (a pose stream running backwards cannot be interpolated).
    """

    def __init__(self, capacity: int = 1024):
        self._t = np.zeros(capacity, dtype=np.int64)
        self._p = np.zeros((capacity, 3))
        self._q = np.zeros((capacity, 4))
        self.n = 0
        self.out_of_order = 0
        self.invalid = 0

    def append(self, stamp_ns: int, position, quat_xyzw) -> bool:
        p = np.asarray(position, dtype=np.float64)
        q = np.asarray(quat_xyzw, dtype=np.float64)
        norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(p)) and np.isfinite(norm) and norm > 1e-9):
            self.invalid += 1
            return False
        if self.n and stamp_ns <= self._t[self.n - 1]:
            self.out_of_order += 1
            return False
        if self.n == len(self._t):
            grow = len(self._t)
            self._t = np.concatenate([self._t, np.zeros(grow, dtype=np.int64)])
            self._p = np.concatenate([self._p, np.zeros((grow, 3))])
            self._q = np.concatenate([self._q, np.zeros((grow, 4))])
        self._t[self.n] = stamp_ns
        self._p[self.n] = p
        self._q[self.n] = q / norm
        self.n += 1
        return True

    @property
    def latest(self) -> Optional[int]:
        return int(self._t[self.n - 1]) if self.n else None

    @property
    def stamps(self) -> np.ndarray:
        return self._t[:self.n]

    def sample(self, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, Rotation]:
        """Positions (K, 3) and rotations at ``times_ns`` (sorted), or raise NoCoverage."""
        times = np.asarray(times_ns, dtype=np.int64)
        t = self._t[:self.n]
        if self.n < 2:
            raise NoCoverage('no pose', f'{self.n} poses in the stream so far')
        if times[0] < t[0]:
            raise NoCoverage('no pose at image time',
                             f'image at {times[0] / 1e9:.3f} s precedes the first pose '
                             f'at {t[0] / 1e9:.3f} s')
        if times[-1] > t[-1]:
            raise NoCoverage('not enough future',
                             f'needs poses until {times[-1] / 1e9:.3f} s, stream ends at '
                             f'{t[-1] / 1e9:.3f} s')
        first = int(np.searchsorted(t, times[0], side='right')) - 1
        last = int(np.searchsorted(t, times[-1], side='left'))
        if last > first:
            gaps = np.diff(t[first:last + 1])
            worst = int(gaps.max())
            if worst > max_gap_ns:
                at = t[first + int(gaps.argmax())]
                raise NoCoverage('pose gap', f'{worst / 1e9:.3f} s without a pose after '
                                 f'{at / 1e9:.3f} s (max_gap {max_gap_ns / 1e9:g} s)')
        return interpolate_poses(t, self._p[:self.n], self._q[:self.n], times)


def interpolate_poses(stamps, positions, quats_xyzw, times) -> Tuple[np.ndarray, Rotation]:
    """Interpolate poses at ``times`` inside ``[stamps[0], stamps[-1]]``.

    Position: linear between the bracketing poses; rotation: slerp (constant angular rate on the
    shortest arc). ``stamps`` strictly increasing, at least two. Pure numpy/scipy.
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    times = np.asarray(times, dtype=np.int64)
    idx = np.clip(np.searchsorted(stamps, times, side='right') - 1, 0, len(stamps) - 2)
    span = (stamps[idx + 1] - stamps[idx]).astype(np.float64)
    frac = (times - stamps[idx]).astype(np.float64) / span
    pos = np.asarray(positions)
    p = pos[idx] + frac[:, None] * (pos[idx + 1] - pos[idx])
    quats = np.asarray(quats_xyzw)
    rot_a = Rotation.from_quat(quats[idx])
    rot_b = Rotation.from_quat(quats[idx + 1])
    delta = (rot_a.inv() * rot_b).as_rotvec()
    return p, rot_a * Rotation.from_rotvec(delta * frac[:, None])


def relative_waypoints(positions, rotations: Rotation) -> np.ndarray:
    """Future positions (rows 1..) in the body frame of the first pose, REP-103 axes."""
    p = np.asarray(positions, dtype=np.float64)
    return rotations[0].inv().apply(p[1:] - p[0])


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

    def sample(self, chain, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, Rotation]:
        times = np.asarray(times_ns, dtype=np.int64)
        p = np.zeros((len(times), 3))
        rot = Rotation.identity(len(times))
        for frame, forward in chain:
            if frame in self.static:
                ep = np.tile(self.static[frame].p, (len(times), 1))
                er = Rotation.from_quat(np.tile(self.static[frame].q, (len(times), 1)))
            else:
                ep, er = self.dynamic[frame].sample(times, max_gap_ns)
            if not forward:
                er = er.inv()
                ep = -er.apply(ep)
            p = p + rot.apply(ep)
            rot = rot * er
        return p, rot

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
    """``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB (copy).

    Raises:
        ValueError: for an unsupported ``encoding`` or a ``data`` size that does not match
            ``height``, ``step``.
    """
    import cv2

    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    enc = str(msg.encoding).lower()
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data,
                         dtype=np.uint8)
    if h <= 0 or w <= 0 or step <= 0 or data.size < h * step:
        raise ValueError(f'image data has {data.size} bytes, expected height*step = '
                         f'{h}*{step} (width {w}, encoding {enc!r})')
    rows = data[:h * step].reshape(h, step)
    channels = {'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4, 'mono8': 1, '8uc1': 1,
                '8uc3': 3, 'mono16': 2, '16uc1': 2, 'bayer_rggb8': 1, 'bayer_bggr8': 1,
                'bayer_gbrg8': 1, 'bayer_grbg8': 1, 'yuv422': 2, 'uyvy': 2, 'yuv422_yuy2': 2,
                'yuyv': 2}
    if enc not in channels:
        raise ValueError(f'unsupported image encoding {enc!r}')
    px = rows[:, :w * channels[enc]].reshape(h, w, channels[enc])
    if enc in ('rgb8', '8uc3'):
        return px.copy()
    if enc == 'bgr8':
        return px[..., ::-1].copy()
    if enc == 'rgba8':
        return px[..., :3].copy()
    if enc == 'bgra8':
        return px[..., 2::-1].copy()
    if enc in ('mono8', '8uc1'):
        return np.repeat(px, 3, axis=2)
    if enc in ('mono16', '16uc1'):
        big = bool(getattr(msg, 'is_bigendian', 0))
        mono = px.reshape(h, w * 2).copy().view('>u2' if big else '<u2')
        return np.repeat((mono >> 8).astype(np.uint8)[..., None], 3, axis=2)
    # cv_bridge's naming: ROS bayer_rggb8 is OpenCV's BayerBG, and so on.
    codes = {'bayer_rggb8': cv2.COLOR_BayerBG2RGB, 'bayer_bggr8': cv2.COLOR_BayerRG2RGB,
             'bayer_gbrg8': cv2.COLOR_BayerGR2RGB, 'bayer_grbg8': cv2.COLOR_BayerGB2RGB,
             'yuv422': cv2.COLOR_YUV2RGB_UYVY, 'uyvy': cv2.COLOR_YUV2RGB_UYVY,
             'yuv422_yuy2': cv2.COLOR_YUV2RGB_YUY2, 'yuyv': cv2.COLOR_YUV2RGB_YUY2}
    src = np.ascontiguousarray(px[..., 0] if channels[enc] == 1 else px)
    return cv2.cvtColor(src, codes[enc])


def compressed_kind(data: bytes) -> Optional[str]:
    """File extension for compressed image bytes (``.jpg``/``.png``) from their magic bytes."""
    head = bytes(data[:8])
    if head[:3] == b'\xff\xd8\xff':
        return '.jpg'
    if head == b'\x89PNG\r\n\x1a\n':
        return '.png'
    return None


def _write_atomic(path: Path, payload: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix='.' + path.name, suffix='.tmp')
    try:
        with os.fdopen(fd, 'wb') as out:
            out.write(payload)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def extract_image(msg, msgtype: str, out_stem: Path) -> Path:
    """Write an image message to ``out_stem`` + ``.png``/``.jpg`` once; return the file.

    CompressedImage bytes (JPEG or PNG) are written as they are (no decode, no re-encode); raw
    Images are converted to RGB and encoded as PNG. An existing file is reused.

    Raises:
        ValueError: for an unsupported encoding or compressed format.
    """
    if msgtype.endswith('CompressedImage'):
        data = msg.data
        payload = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
        ext = compressed_kind(payload)
        if ext is None:
            raise ValueError(f'unsupported compressed image format {str(msg.format)!r} '
                             '(neither JPEG nor PNG bytes)')
        path = out_stem.with_suffix(ext)
        if not (path.exists() and path.stat().st_size == len(payload)):
            _write_atomic(path, payload)
        return path
    import cv2

    path = out_stem.with_suffix('.png')
    if path.exists():
        return path
    rgb = image_to_rgb(msg)
    ok, buf = cv2.imencode('.png', np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise ValueError(f'PNG encoding failed for a {rgb.shape} image')
    _write_atomic(path, buf.tobytes())
    return path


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
                    progress: bool = False, info: Optional[dict] = None) -> Iterator[Frame]:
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
                            (camera_xyz, camera_rpy), strict, progress, info)
    finally:
        source.close()


def _convert(source: BagSource, image_dir: Path, image_topic, pose_topic, num_waypoints, dt,
             report: SkipReport, max_gap, split, sequence, base_frame, world_frame,
             camera_mount, strict, progress, info) -> Iterator[Frame]:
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

    def sample(times):
        if not use_tf:
            return track.sample(times, max_gap_ns)
        chain = vehicle_chain()
        if chain is None:
            raise NoCoverage('no pose', f'no /tf chain from {world_frame or "odom/map"} to '
                             f'{base_frame}')
        return tf.sample(chain, times, max_gap_ns)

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
            pose[:3, :3] = r[0].as_matrix()
            pose[:3, 3] = p[0]
            camera.source = 'tf'
        if pose is None:
            pose = default_camera_pose(*camera_mount)
            camera.source = (f'camera_xyz {list(camera_mount[0])}, camera_rpy '
                             f'{list(camera_mount[1])}')
        camera.calib = calibration_from(camera.K, pose)
        info['camera_pose_source'] = camera.source
        return camera.calib

    def decide(item: _Pending) -> Optional[Frame]:
        key = f'{split}_{sequence}_{item.timestamp}'
        try:
            positions, rotations = sample(item.stamp_ns + offsets)
        except NoCoverage as exc:
            report.skip(key, str(exc), exc.category)
            return None
        waypoints = ros_to_model(relative_waypoints(positions, rotations))
        try:
            msg = source.decode(item.raw)
            image_path = extract_image(msg, image_type, out_dir / item.timestamp)
        except Exception as exc:  # one bad image never stops the conversion
            report.skip(key, f'bad image: {type(exc).__name__}: {exc}', 'bad image')
            return None
        report.keep()
        return Frame(dataset='bag', split=split, sequence=sequence, timestamp=item.timestamp,
                     image_path=image_path, waypoints=waypoints, dt=dt,
                     calib=calibration(item.stamp_ns), target='poses',
                     extra={'stamp_ns': item.stamp_ns, 'bag': str(path),
                            'image_topic': image_topic, 'pose_topic': pose_topic})

    def ready(final: bool) -> Iterator[Frame]:
        latest = None if final else poses_latest()
        while pending:
            head = pending[0]
            if not final and len(pending) <= MAX_PENDING_IMAGES and (
                    latest is None or head.stamp_ns + horizon_ns > latest):
                break
            pending.popleft()
            frame = decide(head)
            if frame is not None:
                yield frame

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=source.message_count, desc=f'bag {sequence}', unit='msg')
    for raw in source.messages(wanted):
        counts[raw.topic] += 1
        last_log_ns = raw.log_ns
        if bar is not None:
            bar.update(1)
        try:
            if raw.topic == image_topic:
                stamp = header_stamp_ns(raw.data) or raw.log_ns
                ts = ms_timestamp(stamp)
                key = f'{split}_{sequence}_{ts}'
                if last_image_ns is not None and stamp <= last_image_ns:
                    report.skip(key, f'out-of-order image stamp: {stamp / 1e9:.3f} s after '
                                f'{last_image_ns / 1e9:.3f} s', 'out-of-order image stamp')
                    continue
                last_image_ns = stamp
                if ts in seen_ts:
                    report.skip(key, 'duplicate timestamp: two images in one millisecond',
                                'duplicate timestamp')
                    continue
                seen_ts.add(ts)
                pending.append(_Pending(stamp, ts, raw))
            elif raw.topic == info_topic:
                if camera.K is None:
                    msg = source.decode(raw)
                    camera.K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
                    camera.frame_id = str(msg.header.frame_id).lstrip('/')
            elif raw.topic in (TF_TOPIC, TF_STATIC_TOPIC):
                msg = source.decode(raw)
                for tr in msg.transforms:
                    tf.add(tr.header.frame_id, tr.child_frame_id, _stamp(tr.header, raw.log_ns),
                           _vec(tr.transform.translation), _quat(tr.transform.rotation),
                           static=raw.topic == TF_STATIC_TOPIC)
            if raw.topic == pose_topic and not use_tf:
                msg = source.decode(raw)
                pose = msg.pose.pose if pose_type != POSE_TYPES[0] else msg.pose
                track.append(_stamp(msg.header, raw.log_ns), _vec(pose.position),
                             _quat(pose.orientation))
        except Exception as exc:  # an undecodable message: count it, go on
            counts['undecodable'] += 1
            LOG.debug('undecodable message on %s: %s', raw.topic, exc)
            continue
        if raw.topic == pose_topic or raw.topic == image_topic:
            yield from ready(final=False)
    if bar is not None:
        bar.close()
    yield from ready(final=True)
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
