"""Read an ORAD-3D root (DESIGN.md section 4) into ``Frame`` objects.

Layout: ``ROOT/{training,validation,testing}/<sequence>/`` with per-frame files keyed by a
13-digit millisecond timestamp (``image_data/<ts>.png``, ``calib/<ts>.txt``,
``local_path/<ts>.json``, ``scene_data/<ts>.txt``, ``occupancy/<ts>.npy|npz``) and one
``poses.txt`` per sequence (``ts,x,y,z,roll,pitch,yaw``, degrees, scipy Euler ``'xyz'``).

Ground truth, in the vehicle frame of the image (x right, y forward, z up):

- ``target='poses'`` (default): ``num_waypoints`` positions at ``t + dt, ..., t + N*dt``,
  positions interpolated linearly in time between pose samples, then expressed in the frame of
  the image pose: ``(inv(T_i) @ [p, 1])[:3]``. Frames without ``N*dt`` of future are skipped.
- ``target='local_path'``: the paper's target, ``num_waypoints`` points of ``trajectory_ins``
  evenly spaced by index (first and last included, indices rounded).

Bad inputs never raise out of :meth:`OradDataset.iter_frames`: the frame is skipped with a
reason in the :class:`~offroad_vla_training.data.frames.SkipReport` and the iteration goes on.
Nothing is decoded that a record does not need: PNGs are checked structurally (signature,
IHDR, trailing IEND chunk) from ~45 bytes, never decompressed.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from offroad_vla_planner.poses import window_speeds
from offroad_vla_training.data.frames import Calibration, Frame, SkipReport

SPLITS = ('training', 'validation', 'testing')
TARGETS = ('poses', 'local_path')
DATASET = 'orad3d'

_TS_RE = re.compile(r'^\d{13}$')
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
_PNG_IEND = b'\x00\x00\x00\x00IEND\xaeB`\x82'
_CALIB_SIZES = {'cam_K': 9, 'cam_RT': 16, 'lidar_R': 9, 'lidar_T': 3}
_POSE_FIELDS = ('ts', 'x', 'y', 'z', 'roll', 'pitch', 'yaw')
_OCC_SUFFIXES = ('.npy', '.npz')  # read by occupancy.load_occupancy (dense or (N, 4))


# ---------------------------------------------------------------------------------------------
# Single files


def png_problem(path) -> Optional[str]:
    """Why ``path`` is not a structurally complete PNG, or None if it looks complete.

    Reads the signature and IHDR header (33 bytes) and the last 12 bytes (the IEND chunk) only;
    a truncated download or an interrupted write loses the IEND chunk.
    """
    try:
        with open(path, 'rb') as handle:
            head = handle.read(33)
            if len(head) < 33 or not head.startswith(_PNG_SIGNATURE):
                return 'not a PNG (bad signature or shorter than a header)'
            if head[12:16] != b'IHDR':
                return 'PNG without an IHDR chunk first'
            handle.seek(-12, os.SEEK_END)
            if handle.read(12) != _PNG_IEND:
                return 'truncated PNG (no IEND chunk at the end)'
    except OSError as exc:
        return f'unreadable ({exc.strerror})'
    return None


def read_calib(path) -> Calibration:
    """Parse ``calib/<ts>.txt`` (``cam_K: 9 values``, ``cam_RT: 16``, ``lidar_R: 9``,
    ``lidar_T: 3``; spaces or commas between values).

    Raises:
        ValueError: naming the line and key that is malformed (no ``key:``, non-numeric or
            non-finite value, wrong count) or the required key (cam_K, cam_RT) that is missing.
    """
    with open(path, 'r', encoding='utf-8', errors='replace') as handle:
        return parse_calib(handle.read())


def parse_calib(text: str) -> Calibration:
    """Parse the text of a calibration file (see :func:`read_calib`)."""
    values: Dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(':')
        key = key.strip()
        if not sep or not key:
            raise ValueError(f'calib line {number}: expected "key: values", got {line[:40]!r}')
        if key not in _CALIB_SIZES:
            continue  # other keys are allowed and unused
        fields = rest.replace(',', ' ').split()
        try:
            array = np.asarray(fields, dtype=np.float64)
        except ValueError:
            raise ValueError(f'calib line {number}: {key} has a non-numeric value in '
                             f'{rest.strip()[:60]!r}') from None
        if array.size != _CALIB_SIZES[key]:
            raise ValueError(f'calib line {number}: {key} needs {_CALIB_SIZES[key]} values, '
                             f'got {array.size}')
        if not np.all(np.isfinite(array)):
            raise ValueError(f'calib line {number}: {key} has non-finite values')
        values[key] = array
    for key in ('cam_K', 'cam_RT'):
        if key not in values:
            raise ValueError(f'calib: missing {key}')
    for array in values.values():
        array.flags.writeable = False  # one parsed calibration may serve many frames
    return Calibration(K=values['cam_K'].reshape(3, 3), RT=values['cam_RT'].reshape(4, 4),
                       lidar_R=values['lidar_R'].reshape(3, 3) if 'lidar_R' in values else None,
                       lidar_T=values['lidar_T'] if 'lidar_T' in values else None)


@dataclass
class Poses:
    """The parsed ``poses.txt`` of one sequence.

    Attributes:
        ts_ms: (M,) int64 timestamps, strictly increasing.
        xyz: (M, 3) positions; rpy_deg: (M, 3) roll, pitch, yaw in degrees.
        bad_ms: timestamps (ms, estimated from neighbours when unreadable) of dropped lines.
        problems: one message per dropped line (line number, field, value).
    """

    ts_ms: np.ndarray
    xyz: np.ndarray
    rpy_deg: np.ndarray
    bad_ms: np.ndarray
    problems: List[str]

    def __len__(self) -> int:
        return len(self.ts_ms)


def read_poses(path) -> Poses:
    """Parse ``poses.txt``: ``ts,x,y,z,roll,pitch,yaw`` per line (commas or whitespace).

    Malformed lines (wrong field count, non-numeric or non-finite field, timestamp not
    increasing) are dropped and listed in ``problems``; a line that has only a readable
    timestamp keeps it in ``bad_ms`` so the frames whose window covers it can be skipped.
    A first line that is a header (``ts,x,...``) is ignored.

    Raises:
        ValueError: when no valid pose line remains.
    """
    with open(path, 'r', encoding='utf-8', errors='replace') as handle:
        lines = handle.read().splitlines()
    rows: List[List[float]] = []
    stamps: List[int] = []
    bad: List[Tuple[int, Optional[int]]] = []  # (index among good rows, ts or None)
    problems: List[str] = []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        fields = [f for f in re.split(r'[,\s]+', text) if f]
        if number == 1 and fields and fields[0].lower() in ('ts', 'timestamp', '#ts', '#'):
            continue
        ts_value: Optional[int] = None
        if fields and fields[0].isdigit():
            ts_value = int(fields[0])
        problem = None
        if len(fields) != len(_POSE_FIELDS):
            problem = f'{len(fields)} fields, expected {len(_POSE_FIELDS)}'
        else:
            values = []
            for name, field in zip(_POSE_FIELDS[1:], fields[1:]):
                try:
                    value = float(field)
                except ValueError:
                    problem = f'field {name} is not numeric: {field[:20]!r}'
                    break
                if not np.isfinite(value):
                    problem = f'field {name} is not finite: {field[:20]!r}'
                    break
                values.append(value)
            if problem is None and ts_value is None:
                problem = f'field ts is not an integer: {fields[0][:20]!r}'
            if problem is None and stamps and ts_value <= stamps[-1]:
                problem = f'timestamp {ts_value} does not increase'
        if problem is not None:
            problems.append(f'line {number}: {problem}')
            bad.append((len(stamps), ts_value))
            continue
        stamps.append(ts_value)
        rows.append(values)
    if not stamps:
        raise ValueError(f'poses.txt has no valid line ({len(problems)} malformed)')
    ts_ms = np.asarray(stamps, dtype=np.int64)
    bad_ms = []
    for index, ts_value in bad:
        if ts_value is None:
            # Unknown time: somewhere between the good neighbours; take the middle.
            lo = ts_ms[index - 1] if index > 0 else ts_ms[0]
            hi = ts_ms[index] if index < len(ts_ms) else ts_ms[-1]
            ts_value = int((int(lo) + int(hi)) // 2)
        bad_ms.append(ts_value)
    array = np.asarray(rows, dtype=np.float64)
    return Poses(ts_ms=ts_ms, xyz=array[:, :3], rpy_deg=array[:, 3:],
                 bad_ms=np.asarray(bad_ms, dtype=np.int64), problems=problems)


def rotation_from_rpy(rpy_deg) -> Rotation:
    """Rotation(s) from roll, pitch, yaw in degrees (scipy Euler order ``'xyz'``)."""
    return Rotation.from_euler('xyz', np.asarray(rpy_deg, dtype=np.float64), degrees=True)


def pose_matrix(xyz, rpy_deg) -> np.ndarray:
    """4x4 vehicle-to-world transform(s) ``T`` from position and roll/pitch/yaw (degrees).

    Accepts one pose ((3,), (3,)) -> (4, 4) or M poses ((M, 3), (M, 3)) -> (M, 4, 4).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    rot = rotation_from_rpy(rpy_deg).as_matrix()
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = xyz
    out[..., 3, 3] = 1.0
    return out


def relative_position(T_i: np.ndarray, T_j: np.ndarray) -> np.ndarray:
    """Position of pose ``j`` seen from pose ``i``: ``(inv(T_i) @ T_j)[:3, 3]``."""
    return (np.linalg.inv(T_i) @ T_j)[..., :3, 3]


def read_local_path(path) -> Dict[str, np.ndarray]:
    """Parse ``local_path/<ts>.json``; returns ``trajectory_ins`` (and ``_past`` if present)
    as (M, 3) float arrays.

    Raises:
        ValueError: for invalid JSON or a ``trajectory_ins`` that is missing or not a list of
            finite [x, y, z] points.
    """
    try:
        with open(path, 'r', encoding='utf-8') as handle:
            data = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f'local_path: invalid JSON ({exc})') from None
    if not isinstance(data, dict):
        raise ValueError(f'local_path: expected an object, got {type(data).__name__}')
    out = {}
    for key in ('trajectory_ins', 'trajectory_ins_past'):
        if key not in data:
            if key == 'trajectory_ins':
                raise ValueError('local_path: no trajectory_ins')
            continue
        try:
            points = np.asarray(data[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f'local_path: {key} is not a numeric point list') from None
        if points.ndim != 2 or points.shape[1] < 3 or points.shape[0] == 0:
            raise ValueError(f'local_path: {key} must be a non-empty list of [x,y,z], '
                             f'got shape {points.shape}')
        points = points[:, :3]
        if not np.all(np.isfinite(points)):
            raise ValueError(f'local_path: {key} has non-finite values')
        out[key] = points
    return out


def local_path_target(trajectory_ins, num_waypoints: int = 8) -> np.ndarray:
    """The paper's target: ``num_waypoints`` points evenly spaced by index, first and last kept.

    Raises:
        ValueError: if the polyline has fewer points than ``num_waypoints``.
    """
    points = np.asarray(trajectory_ins, dtype=np.float64)
    if len(points) < num_waypoints:
        raise ValueError(f'local_path: trajectory_ins has {len(points)} points, '
                         f'fewer than num_waypoints={num_waypoints}')
    if num_waypoints == 1:
        return points[:1].copy()
    index = np.rint(np.linspace(0, len(points) - 1, num_waypoints)).astype(int)
    return points[index].copy()


# ---------------------------------------------------------------------------------------------
# Time-sampled targets from poses.txt


def poses_targets(poses: Poses, frame_ms: Sequence[int], num_waypoints: int = 8,
                  dt: float = 0.5, max_gap: float = 1.0
                  ) -> Tuple[np.ndarray, np.ndarray, List[Optional[str]]]:
    """Future (and past) positions of each frame, in the frame of the image, from poses.

    Args:
        poses: the sequence's poses; frame_ms: image timestamps (ms).
        num_waypoints, dt: sample at ``t + k*dt`` for ``k = 1..num_waypoints``.
        max_gap: longest interval (s) between pose samples that may be interpolated over.

    Returns:
        ``(future, past, reasons)``: future (F, N, 3); past (F, N, 3) at ``t - N*dt ... t - dt``
        (NaN where before the first pose); reasons[i] is None for a usable frame, else why not.
    """
    frame_ms = np.asarray(frame_ms, dtype=np.int64)
    F, N = len(frame_ms), int(num_waypoints)
    base = poses.ts_ms[0]
    t_pose = (poses.ts_ms - base) / 1000.0
    t_frame = (frame_ms - base) / 1000.0
    reasons: List[Optional[str]] = [None] * F
    if len(t_pose) < 2:
        return (np.full((F, N, 3), np.nan), np.full((F, N, 3), np.nan),
                ['poses: fewer than 2 valid poses'] * F)

    # Pose at image time: rotation by slerp, position linearly (exact at pose stamps).
    inside = (t_frame >= t_pose[0]) & (t_frame <= t_pose[-1])
    t_clip = np.clip(t_frame, t_pose[0], t_pose[-1])
    rotations = rotation_from_rpy(poses.rpy_deg)
    R_frame = Slerp(t_pose, rotations)(t_clip).as_matrix()  # (F, 3, 3)
    p_frame = np.stack([np.interp(t_clip, t_pose, poses.xyz[:, a]) for a in range(3)], -1)

    steps = dt * np.arange(1, N + 1)
    t_future = t_frame[:, None] + steps[None, :]
    t_past = t_frame[:, None] - steps[::-1][None, :]

    def sample(times: np.ndarray) -> np.ndarray:
        flat = np.clip(times.ravel(), t_pose[0], t_pose[-1])
        world = np.stack([np.interp(flat, t_pose, poses.xyz[:, a]) for a in range(3)], -1)
        world = world.reshape(times.shape + (3,)) - p_frame[:, None, :]
        # Row-vector form of R^T (p - p_i): world @ R.
        return np.einsum('fnj,fjk->fnk', world, R_frame)

    def largest_gap(times: np.ndarray) -> np.ndarray:
        # Interval length of the pose bracket around each query time (and the frame itself).
        idx = np.clip(np.searchsorted(t_pose, times, side='right'), 1, len(t_pose) - 1)
        return (t_pose[idx] - t_pose[idx - 1]).reshape(times.shape).max(axis=-1)

    future = sample(t_future)
    past = sample(t_past)
    past[t_past < t_pose[0] - 1e-9] = np.nan
    window = np.concatenate([t_frame[:, None], t_future], axis=1)
    gaps = largest_gap(np.clip(window, t_pose[0], t_pose[-1]))
    bad_t = (poses.bad_ms - base) / 1000.0
    for i in range(F):
        if not inside[i]:
            reasons[i] = 'poses: no pose at the image time'
        elif t_future[i, -1] > t_pose[-1] + 1e-9:
            reasons[i] = (f'insufficient future (needs {N * dt:g} s, poses end '
                          f'{t_pose[-1] - t_frame[i]:.2f} s after the image)')
        elif gaps[i] > max_gap + 1e-9:
            reasons[i] = f'poses: gap in the future window ({gaps[i]:.2f} s)'
        elif bad_t.size and np.any((bad_t >= t_frame[i] - 1e-9)
                                   & (bad_t <= t_future[i, -1] + 1e-9)):
            reasons[i] = 'poses: malformed line within the future window'
    return future, past, reasons


# ---------------------------------------------------------------------------------------------
# The dataset


def _skip(report: SkipReport, key: str, reason: str, category: Optional[str] = None) -> None:
    # Counted under the reason without its parenthesised detail, so the summary groups them.
    report.skip(key, reason, category=category or reason.split(' (')[0])


def _list_dir(path: Path) -> Dict[str, str]:
    """stem -> path of the files of a folder ({} when it does not exist).

    Strings, not Path objects: a sequence has thousands of files and most are never opened.
    """
    try:
        with os.scandir(path) as entries:
            return {entry.name.split('.', 1)[0]: entry.path for entry in entries
                    if entry.is_file()}
    except (FileNotFoundError, NotADirectoryError):
        return {}


def _good_stamps(images: Dict[str, str]) -> List[str]:
    """Sorted stems of ``image_data`` that are 13-digit timestamps of PNG files."""
    return [ts for ts in sorted(images)
            if _TS_RE.match(ts) and images[ts].lower().endswith('.png')]


class OradDataset:
    """An ORAD-3D root folder.

    Example::

        ds = OradDataset('/data/ORAD-3D')
        report = SkipReport()
        for frame in ds.iter_frames('training', report=report):
            ...
        print(report.summary())
    """

    def __init__(self, root):
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise ValueError(f'dataset root {str(root)!r} is not a folder')

    @property
    def splits(self) -> List[str]:
        """The official splits present under the root, in the official order."""
        return [s for s in SPLITS if (self.root / s).is_dir()]

    def sequences(self, split: str) -> List[str]:
        """Sorted sequence folder names of ``split``.

        Raises:
            ValueError: naming the split and the ones present when it is not there.
        """
        folder = self.root / split
        if not folder.is_dir():
            raise ValueError(f'split {split!r} not found under {self.root}; present: '
                             f'{self.splits}')
        return sorted(p.name for p in folder.iterdir() if p.is_dir())

    def iter_frames(self, split: str, target: str = 'poses', num_waypoints: int = 8,
                    dt: float = 0.5, report: Optional[SkipReport] = None,
                    sequences: Optional[Sequence[str]] = None, load_caption: bool = True,
                    light: bool = False, max_gap: float = 1.0) -> Iterator[Frame]:
        """Yield the usable frames of ``split``, sequence by sequence, in timestamp order.

        Args:
            target: ``poses`` (time-sampled) or ``local_path`` (the paper's).
            report: receives one skip per unusable frame (and ``keep()`` per yielded frame).
            sequences: restrict to these sequence names.
            load_caption: read ``scene_data/<ts>.txt`` into ``Frame.caption``.
            light: geometry only (no image check, calibration or caption), for a cheap first
                pass such as fitting the refiner's motion statistics.
            max_gap: see :func:`poses_targets`.

        Raises:
            ValueError: for an unknown split or target, or num_waypoints < 1 / dt <= 0.
        """
        if target not in TARGETS:
            raise ValueError(f'target must be one of {TARGETS}, got {target!r}')
        if num_waypoints < 1:
            raise ValueError(f'num_waypoints must be >= 1, got {num_waypoints}')
        if not dt > 0:
            raise ValueError(f'dt must be > 0, got {dt}')
        report = report if report is not None else SkipReport()
        names = self.sequences(split)
        if sequences is not None:
            wanted = set(sequences)
            missing = wanted.difference(names)
            if missing:
                raise ValueError(f'sequences not in split {split!r}: {sorted(missing)}')
            names = [n for n in names if n in wanted]
        for name in names:
            yield from self._iter_sequence(split, name, target, num_waypoints, dt, report,
                                           load_caption and not light, light, max_gap)

    def iter_targets(self, split: str, num_waypoints: int = 8, dt: float = 0.5,
                     sequences: Optional[Sequence[str]] = None, max_gap: float = 1.0
                     ) -> Iterator[Tuple[str, List[str], np.ndarray]]:
        """``(sequence, frame keys, waypoints (F, N, 3))`` per sequence: the time-sampled
        ground truth of every frame that has one, as :meth:`iter_frames` with
        ``light=True`` yields it, without building frames (a geometry-only first pass such
        as fitting the refiner's statistics reads nothing but the listing and poses.txt).
        Skips are not reported here; the full pass reports them."""
        names = self.sequences(split)
        if sequences is not None:
            names = [n for n in names if n in set(sequences)]
        for name in names:
            folder = self.root / split / name
            good = _good_stamps(_list_dir(folder / 'image_data'))
            if not good:
                continue
            try:
                poses = read_poses(folder / 'poses.txt')
            except (OSError, ValueError):
                continue
            future, _, reasons = poses_targets(poses, [int(t) for t in good], num_waypoints,
                                               dt, max_gap)
            keep = [i for i, reason in enumerate(reasons) if reason is None]
            if keep:
                yield name, [f'{split}_{name}_{good[i]}' for i in keep], future[keep]

    def _iter_sequence(self, split, name, target, num_waypoints, dt, report, load_caption,
                       light, max_gap) -> Iterator[Frame]:
        folder = self.root / split / name
        images = _list_dir(folder / 'image_data')
        stamps = sorted(images)
        good = _good_stamps(images)
        if len(good) < len(stamps):
            for ts in sorted(set(stamps).difference(good)):
                _skip(report, f'{split}_{name}_{ts}', f'image: unexpected file name '
                      f'({os.path.basename(images[ts])!r})')
        if not good:
            if not stamps:
                report.skip(f'{split}_{name}', 'sequence: no images in image_data',
                            category='sequence: no images')
            return
        calibs = {} if light else _list_dir(folder / 'calib')
        captions = _list_dir(folder / 'scene_data') if load_caption else {}
        paths = _list_dir(folder / 'local_path')
        occupancy = {stem: path for stem, path in _list_dir(folder / 'occupancy').items()
                     if path.endswith(_OCC_SUFFIXES)}

        future = past = reasons = speeds = None
        if target == 'poses':
            try:
                poses = read_poses(folder / 'poses.txt')
            except (OSError, ValueError) as exc:
                reason = (f'poses: {exc.strerror}' if isinstance(exc, OSError)
                          else f'poses: {exc}')
                for ts in good:
                    report.skip(f'{split}_{name}_{ts}', reason, category='poses: unreadable')
                return
            for problem in poses.problems:
                report.skip(f'{split}_{name}/poses.txt', f'poses: {problem}',
                            category='poses: malformed line (dropped)')
            future, past, reasons = poses_targets(poses, [int(t) for t in good],
                                                  num_waypoints, dt, max_gap)
            past_ok = np.all(np.isfinite(past), axis=2)
            if len(poses.ts_ms) >= 2:
                t0 = poses.ts_ms[0]
                speeds = window_speeds((poses.ts_ms - t0) / 1000.0, poses.xyz,
                                       (np.array([int(t) for t in good]) - t0) / 1000.0)

        for index, ts in enumerate(good):
            key = f'{split}_{name}_{ts}'
            extra: Dict[str, object] = {}
            if target == 'poses':
                if reasons[index] is not None:
                    _skip(report, key, reasons[index])
                    continue
                waypoints = future[index]
                frame_past = past[index][past_ok[index]]
            if ts in paths:
                extra['local_path'] = Path(paths[ts])
            if target == 'local_path':
                if ts not in paths:
                    _skip(report, key, 'local_path: missing')
                    continue
                try:
                    lp = read_local_path(paths[ts])
                    waypoints = local_path_target(lp['trajectory_ins'], num_waypoints)
                except OSError as exc:
                    _skip(report, key, f'local_path: unreadable ({exc.strerror})')
                    continue
                except ValueError as exc:
                    _skip(report, key, str(exc), 'local_path: invalid')
                    continue
                frame_past = lp.get('trajectory_ins_past')
            calib = None
            caption = ''
            if not light:
                problem = png_problem(images[ts])
                if problem is not None:
                    _skip(report, key, f'image: {problem}')
                    continue
                if ts not in calibs:
                    _skip(report, key, 'calib: missing')
                    continue
                try:
                    calib = read_calib(calibs[ts])
                except OSError as exc:
                    _skip(report, key, f'calib: unreadable ({exc.strerror})')
                    continue
                except ValueError as exc:
                    _skip(report, key, str(exc), 'calib: malformed')
                    continue
                if load_caption and ts in captions:
                    try:
                        with open(captions[ts], 'r', encoding='utf-8',
                                  errors='replace') as handle:
                            caption = handle.read().strip()
                    except OSError as exc:
                        _skip(report, key, f'caption: unreadable ({exc.strerror})')
                        continue
            report.keep()
            yield Frame(dataset=DATASET, split=split, sequence=name, timestamp=ts,
                        image_path=Path(images[ts]),
                        waypoints=np.asarray(waypoints, dtype=np.float64),
                        dt=float(dt), caption=caption, calib=calib,
                        occupancy_path=Path(occupancy[ts]) if ts in occupancy else None,
                        past=frame_past, target=target,
                        speed=(None if speeds is None or not np.isfinite(speeds[index])
                               else round(float(speeds[index]), 3)),
                        extra=extra)
