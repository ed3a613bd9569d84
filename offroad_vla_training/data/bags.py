"""rosbag2 / MCAP drives -> ``Frame`` records (the user's own logs as training and test data).

The bag is opened by ``bag_reader`` (rosbags, or the ``mcap`` library for bare and unindexed
MCAP files) and its messages decoded by rosbags. Each camera image becomes one ``Frame``: the
image written once to a file (``bag_images``), and the vehicle's future positions at ``dt``
intervals in the frame of the vehicle at that image's stamp, converted from REP-103
``base_link`` (x forward, y left, z up) to the model frame (x right, y forward, z up; DESIGN.md
section 2). Ego motion comes from ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
``/tf`` (a chain from ``odom``/``map`` to ``base_link``; ``bag_poses``). Images without enough
future motion, with a gap in the pose stream, with out-of-order stamps or with unusable pixels
are skipped and counted in a ``SkipReport``.

The bag is read once, in log order (streaming: an image waits only until the pose stream has
passed its horizon, and poses are forgotten once no waiting image needs them, so memory does not
grow with the drive). A truncated or corrupt bag yields every frame of its readable part, then
raises ``BagReadError`` naming the file and what could be read.

Example::

    from offroad_vla_training.data.bags import iter_bag_frames
    for frame in iter_bag_frames('drive_2024_06_01', 'out/images'):
        print(frame.timestamp, frame.waypoints[-1])
"""
from __future__ import annotations

import collections
import logging
import os
import struct
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_planner.poses import SPEED_HALF_WINDOW_S
from offroad_vla_planner.trajectory import ros_to_model
from offroad_vla_training.common.progress import progress_bar
from offroad_vla_training.data.bag_images import (DEFAULT_CAMERA_XYZ, DEFAULT_PNG,
                                                  calibration_from, default_camera_pose,
                                                  image_file, png_params, write_image)
from offroad_vla_training.data.bag_poses import NoCoverage, PoseTrack, TfBuffer
from offroad_vla_training.data.bag_reader import BagReadError, BagSource, RawMessage, open_bag
from offroad_vla_training.data.frames import Calibration, Frame, SkipReport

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
SPEED_HALF_WINDOW_NS = int(round(SPEED_HALF_WINDOW_S * 1e9))
# Images held back waiting for future poses before they are decided with what is known.
MAX_PENDING_IMAGES = 2000
# Images whose future is known are sampled this many at a time: the interpolation's fixed
# cost per call is about that of sampling one frame.
DECIDE_BATCH = 16


def header_stamp_ns(data: bytes) -> Optional[int]:
    """The ``std_msgs/Header`` stamp of a CDR message that starts with a header (Image,
    CompressedImage, CameraInfo, Odometry, PoseStamped), without decoding it: after the 4-byte
    encapsulation header come ``int32 sec`` and ``uint32 nanosec``. ``replay`` filters the
    images it publishes by it, as they pass, without decoding each frame."""
    if len(data) < 12:
        return None
    order = '<' if data[1] & 1 else '>'
    sec, nsec = struct.unpack_from(order + 'iI', data, 4)
    return sec * 1_000_000_000 + nsec


def ms_timestamp(stamp_ns: int) -> str:
    """A stamp in ns as the 13-digit millisecond string ORAD-3D names its frames with."""
    return f'{(int(stamp_ns) + 500_000) // 1_000_000:013d}'


def _stamp(header, log_ns: int) -> int:
    """A header's stamp in ns, or the log time when the publisher left it at zero."""
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns > 0 else int(log_ns)


def _xyz(v) -> Tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _xyzw(q) -> Tuple[float, float, float, float]:
    return (q.x, q.y, q.z, q.w)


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
            ``out-of-order image stamp``, ``duplicate timestamp``, ``bad image``, ...) and
            ``keep()`` per yielded frame.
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
        png_level: PNG setting of raw images (``bag_images.parse_png_level``): 0 (stored,
            the default), ``'fast'`` or a zlib level 1..9.
        workers: threads encoding PNGs while the bag is read (default: 2; 0 encodes in the
            calling thread). OpenCV encodes without the GIL, so they run beside the reading.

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
    png_params(png_level)  # a bad setting fails here, not at the first image
    report = report if report is not None else SkipReport()
    info = info if info is not None else {}
    source = open_bag(bag_path)
    try:
        converter = _Converter(source, Path(image_dir), image_topic, pose_topic, num_waypoints,
                               dt, max_gap, split, sequence, base_frame, world_frame,
                               (camera_xyz, camera_rpy), report, info)
        yield from converter.run(progress, png_level, 2 if workers is None else workers)
    finally:
        source.close()
    if source.error:
        error = BagReadError(source.path, source.error, converter.messages_read,
                             converter.last_log_ns, converter.kept, converter.topic_counts)
        info['error'] = str(error)
        if strict:
            raise error
        LOG.error('%s', error)
        report.skip(str(source.path), str(error), 'bag read error')


@dataclass
class _Pending:
    """An image waiting for the poses of its horizon."""

    stamp_ns: int
    timestamp: str
    msg: object


class _Converter:
    """The state of one bag's conversion: the pose stream, the camera, the waiting images."""

    def __init__(self, source: BagSource, image_dir: Path, image_topic, pose_topic,
                 num_waypoints: int, dt: float, max_gap: float, split: str, sequence, base_frame,
                 world_frame, camera_mount, report: SkipReport, info: dict):
        path = source.path
        self.source, self.report, self.info = source, report, info
        self.image_topic, self.pose_topic = select_topics(source.topics, path, image_topic,
                                                          pose_topic)
        self.image_type = source.topics[self.image_topic]
        self.pose_type = source.topics[self.pose_topic]
        self.compressed = self.image_type.endswith('CompressedImage')
        self.info_topic = _camera_info_topic(source.topics, self.image_topic)
        self.split = split
        self.sequence = sequence or (path.stem if path.is_file() else path.name)
        self.out_dir = os.fspath(image_dir / self.sequence)
        self.dt = dt
        self.offsets = np.round(np.arange(num_waypoints + 1) * dt * 1e9).astype(np.int64)
        self.max_gap_ns = int(round(max_gap * 1e9))
        self.base_frame, self.world_frame = base_frame, world_frame
        self.camera_mount = camera_mount
        self.use_tf = self.pose_type == TF_TYPE
        self.tf = TfBuffer()
        self.track = PoseTrack()
        self.chain = None  # the /tf chain world -> base, once it exists
        self.K: Optional[np.ndarray] = None
        self.camera_frame = ''
        self.calib: Optional[Calibration] = None
        self.pending: collections.deque = collections.deque()
        self.last_image_ns: Optional[int] = None
        self.last_ts = ''  # stamps increase, so a repeated ms timestamp repeats the last one
        self.topic_counts: collections.Counter = collections.Counter()
        self.undecodable = 0
        self.last_log_ns: Optional[int] = None
        self.kept = 0
        info.update(bag=str(path), image_topic=self.image_topic, image_type=self.image_type,
                    pose_topic=self.pose_topic, pose_type=self.pose_type,
                    camera_info_topic=self.info_topic, sequence=self.sequence, split=split)

    @property
    def messages_read(self) -> int:
        return sum(self.topic_counts.values())

    def wanted_topics(self) -> List[str]:
        wanted = [self.image_topic, self.pose_topic]
        for extra in (self.info_topic, TF_TOPIC, TF_STATIC_TOPIC):
            if extra and extra in self.source.topics and extra not in wanted:
                wanted.append(extra)
        return wanted

    def run(self, progress: bool, png_level, workers: int) -> Iterator[Frame]:
        """Read the bag, yielding each kept frame once its image file exists."""
        bar = progress_bar(self.source.message_count, progress, f'bag {self.sequence}', unit='msg')
        pool = None
        if workers > 0 and not self.compressed:
            from concurrent.futures import ThreadPoolExecutor

            pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix='png')
        # (key, frame, None | the write's exception | its future), in stamp order.
        inflight: collections.deque = collections.deque()

        def write(frame: Frame, msg) -> Optional[Exception]:
            try:
                write_image(msg, self.compressed, frame.image_path, png_level)
            except Exception as exc:  # one bad image never stops the conversion
                return exc
            return None

        def take(decided) -> None:
            for key, frame, msg in decided:
                if frame is None:
                    continue
                if pool is None:
                    outcome = write(frame, msg)
                else:
                    outcome = pool.submit(write, frame, msg)
                inflight.append((key, frame, outcome))

        def hand_on(limit: int) -> Iterator[Frame]:
            """The finished frames in order, waiting while more than ``limit`` are written."""
            while inflight and (len(inflight) > limit or not isinstance(inflight[0][2], Future)
                                or inflight[0][2].done()):
                key, frame, outcome = inflight.popleft()
                error = outcome.result() if isinstance(outcome, Future) else outcome
                if error is not None:
                    self.report.skip(key, f'bad image: {type(error).__name__}: {error}',
                                     'bad image')
                    continue
                self.report.keep()
                self.kept += 1
                yield frame

        try:
            for raw in self.source.messages(self.wanted_topics()):
                self.topic_counts[raw.topic] += 1
                self.last_log_ns = raw.log_ns
                if bar is not None:
                    bar.update()
                try:
                    self.read(raw)
                except Exception as exc:  # an undecodable message: count it, go on
                    self.undecodable += 1
                    LOG.debug('undecodable message on %s: %s', raw.topic, exc)
                if self.batch_ready():
                    take(self.decide(final=False))
                    yield from hand_on(DECIDE_BATCH + 2 * workers)
            take(self.decide(final=True))
            yield from hand_on(0)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            if bar is not None:
                bar.close()
        messages = dict(self.topic_counts)
        if self.undecodable:
            messages['undecodable'] = self.undecodable
        self.info.update(messages=messages, pose_out_of_order=self.track.out_of_order,
                         pose_invalid=self.track.invalid, tf_conflicts=self.tf.conflicts,
                         frames=self.kept)

    def read(self, raw: RawMessage) -> None:
        """Take in one message."""
        topic = raw.topic
        if topic == self.pose_topic and not self.use_tf:
            msg = self.source.decode(raw)
            pose = msg.pose.pose if self.pose_type != POSE_TYPES[0] else msg.pose
            self.track.append(_stamp(msg.header, raw.log_ns), _xyz(pose.position),
                              _xyzw(pose.orientation))
        elif topic == self.image_topic:
            msg = self.source.decode(raw)
            stamp = _stamp(msg.header, raw.log_ns)
            ts = ms_timestamp(stamp)
            key = f'{self.split}_{self.sequence}_{ts}'
            if self.last_image_ns is not None and stamp <= self.last_image_ns:
                self.report.skip(key, f'out-of-order image stamp: {stamp / 1e9:.3f} s after '
                                 f'{self.last_image_ns / 1e9:.3f} s', 'out-of-order image stamp')
                return
            self.last_image_ns = stamp
            if ts == self.last_ts:
                self.report.skip(key, 'duplicate timestamp: two images in one millisecond',
                                 'duplicate timestamp')
                return
            self.last_ts = ts
            self.pending.append(_Pending(stamp, ts, msg))
        elif topic == self.info_topic:
            if self.K is None:  # the first CameraInfo is the camera's
                msg = self.source.decode(raw)
                self.camera_frame = str(msg.header.frame_id).lstrip('/')
                self.K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        elif topic in (TF_TOPIC, TF_STATIC_TOPIC):
            for tr in self.source.decode(raw).transforms:
                self.tf.add(tr.header.frame_id, tr.child_frame_id, _stamp(tr.header, raw.log_ns),
                            _xyz(tr.transform.translation), _xyzw(tr.transform.rotation),
                            static=topic == TF_STATIC_TOPIC)

    def poses_latest(self) -> Optional[int]:
        """The newest stamp the ego-motion stream covers so far."""
        if not self.use_tf:
            return self.track.latest
        if self.chain is None:
            world = self.tf.world_frame(self.base_frame, self.world_frame)
            self.chain = self.tf.chain(world, self.base_frame) if world else None
            if not self.chain:
                self.chain = None
                return None
            self.info['world_frame'] = world
        return self.tf.latest(self.chain)

    def batch_ready(self) -> bool:
        """Whether a batch of waiting images can be decided (a cheap test, once a message)."""
        if len(self.pending) > MAX_PENDING_IMAGES:
            return True
        if len(self.pending) < DECIDE_BATCH:
            return False
        latest = self.poses_latest()
        return latest is not None and self.pending[DECIDE_BATCH - 1].stamp_ns + int(
            self.offsets[-1]) <= latest

    def decide(self, final: bool) -> List[Tuple[str, Optional[Frame], object]]:
        """The waiting images whose future is known, or all at the end, or the oldest beyond
        ``MAX_PENDING_IMAGES`` with what is known: ``(key, frame, message)``, frame None when
        skipped. Then the poses no waiting image needs any more are forgotten."""
        latest = self.poses_latest()
        horizon = int(self.offsets[-1])
        ready = []
        while self.pending and (final or len(self.pending) > MAX_PENDING_IMAGES or (
                latest is not None and self.pending[0].stamp_ns + horizon <= latest)):
            ready.append(self.pending.popleft())
        if not ready:
            return []
        waypoints, problems = self.futures(ready)
        speeds = self.speeds(ready)
        out = [self.frame(item, rel, problem, speed)
               for item, rel, problem, speed in zip(ready, waypoints, problems, speeds)]
        # The speed of the next image needs the poses shortly before it.
        oldest = (self.pending[0].stamp_ns if self.pending else ready[-1].stamp_ns
                  ) - SPEED_HALF_WINDOW_NS
        self.track.forget_before(oldest)
        self.tf.forget_before(oldest)
        return out

    def speeds(self, items: List[_Pending]) -> List[Optional[float]]:
        """Each image's speed (m/s) from its poses ``SPEED_HALF_WINDOW_NS`` before and after
        it, the window starting no earlier than the first pose (``poses.window_speeds``, as
        the node measures it); None where the poses are not there."""
        if self.use_tf and self.chain is None:
            return [None] * len(items)
        tracks = ([self.track] if not self.use_tf else
                  [self.tf.dynamic[f] for f, _ in self.chain if f in self.tf.dynamic])
        firsts = [int(t[0]) for t in (track.arrays()[0] for track in tracks) if len(t)]
        stamps = np.array([item.stamp_ns for item in items], dtype=np.int64)
        # Poses a pending image needs are never forgotten (``decide``), so only the first
        # images of the log can have a window that starts before the first pose.
        start = stamps - SPEED_HALF_WINDOW_NS
        if firsts:
            start = np.maximum(start, max(firsts))
        times = np.stack([np.minimum(start, stamps), stamps + SPEED_HALF_WINDOW_NS], axis=1)
        if not self.use_tf:
            positions, _, problems = self.track.sample(times, self.max_gap_ns)
        else:
            positions, _, problems = self.tf.sample(self.chain, times, self.max_gap_ns)
        speed = np.linalg.norm(positions[:, 1] - positions[:, 0], axis=1) / (
            (times[:, 1] - times[:, 0]) / 1e9)
        return [None if problem is not None else round(float(v), 3)
                for v, problem in zip(speed, problems)]

    def futures(self, items: List[_Pending]) -> Tuple[np.ndarray, list]:
        """Model-frame waypoints (F, N, 3) of images and per image None or its problem."""
        times = np.array([item.stamp_ns for item in items], dtype=np.int64)[:, None] + self.offsets
        if not self.use_tf:
            positions, quats, problems = self.track.sample(times, self.max_gap_ns)
        elif self.chain is None:
            problem = NoCoverage('no pose', f'no /tf chain from {self.world_frame or "odom/map"} '
                                 f'to {self.base_frame}')
            return np.zeros((len(items), len(self.offsets) - 1, 3)), [problem] * len(items)
        else:
            positions, quats, problems = self.tf.sample(self.chain, times, self.max_gap_ns)
        # Each future position in the body frame of the image's pose: R0^T (p_k - p_0).
        inverse = Rotation.from_quat(quats[:, 0]).inv().as_matrix()
        rel = np.einsum('fij,fkj->fki', inverse, positions[:, 1:] - positions[:, :1])
        return ros_to_model(rel), problems

    def frame(self, item: _Pending, waypoints: np.ndarray, problem,
              speed: Optional[float] = None) -> Tuple[str, Optional[Frame], object]:
        """``(key, frame or None when skipped, image message)`` of a decided image."""
        key = f'{self.split}_{self.sequence}_{item.timestamp}'
        if problem is not None:
            self.report.skip(key, str(problem), problem.category)
            return key, None, None
        try:
            path = image_file(item.msg, self.compressed,
                              os.path.join(self.out_dir, item.timestamp))
        except ValueError as exc:
            self.report.skip(key, f'bad image: {type(exc).__name__}: {exc}', 'bad image')
            return key, None, None
        frame = Frame(dataset='bag', split=self.split, sequence=self.sequence,
                      timestamp=item.timestamp, image_path=path, waypoints=waypoints, dt=self.dt,
                      calib=self.calibration(item.stamp_ns), target='poses', speed=speed,
                      extra={'stamp_ns': item.stamp_ns, 'bag': str(self.source.path),
                             'image_topic': self.image_topic, 'pose_topic': self.pose_topic})
        return key, frame, item.msg

    def calibration(self, stamp_ns: int) -> Optional[Calibration]:
        """From the first CameraInfo and the camera's pose: a static /tf chain from the base
        to the camera frame, else the configured mount (found once)."""
        if self.K is None or self.calib is not None:
            return self.calib
        chain = self.tf.chain(self.base_frame, self.camera_frame) if self.camera_frame else None
        if chain and all(f in self.tf.static for f, _ in chain):
            p, q, _ = self.tf.sample(chain, [[stamp_ns]], self.max_gap_ns)
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat(q[0, 0]).as_matrix()
            pose[:3, 3] = p[0, 0]
            source = 'tf'
        else:
            pose = default_camera_pose(*self.camera_mount)
            source = (f'camera_xyz {list(self.camera_mount[0])}, camera_rpy '
                      f'{list(self.camera_mount[1])}')
        self.calib = calibration_from(self.K, pose)
        self.info['camera_pose_source'] = source
        return self.calib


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
