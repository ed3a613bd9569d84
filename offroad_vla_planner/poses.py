"""Where the vehicle was when the image was taken: pose sources for the planner node (numpy only).

The node plans in the vehicle frame (``base_link`` at the image time) and, with
``output_frame`` set, transforms the Path into a fixed frame such as ``odom``, so a controller
has something fixed to follow while the vehicle moves on. The transform comes from a
:class:`PoseSource`: ``transform_at(stamp_ns, timeout_s)`` returns the vehicle's pose in the
output frame at that stamp or raises :class:`PoseUnavailable` saying why. :class:`OdometryBuffer`
implements it from ``nav_msgs/Odometry`` samples (position interpolated linearly, orientation by
slerp, between the two samples around the stamp); a tf2 buffer (``lookup_transform(output_frame,
base_frame, stamp, timeout)``) can implement the same method once tf2 is available. The
buffer also gives the vehicle's speed at a stamp (``speed_at``), from the positions as
:func:`window_speeds` measures it in training, for a planner with the speed in its prompt.
"""
from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass
from typing import List, Protocol, Tuple

import numpy as np

# Samples kept, seconds behind the newest one.
DEFAULT_HORIZON_S = 10.0
# Largest gap between two samples still interpolated across.
DEFAULT_MAX_GAP_S = 1.0
# The vehicle's speed at an image: measured over its positions this long before and after the
# image stamp, by the training records (from poses) and the node (from odometry) alike.
SPEED_HALF_WINDOW_S = 0.1


def window_speeds(t_pose, xyz, t_query, half_window: float = SPEED_HALF_WINDOW_S) -> np.ndarray:
    """Speed (m/s) at each query time: the distance between the positions interpolated
    ``half_window`` before and after it over the time between them, the window kept within
    the samples (one-sided at either end); NaN outside the samples. Times in seconds, sorted
    sample times ``t_pose`` (M,), positions ``xyz`` (M, 3)."""
    t_pose = np.asarray(t_pose, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    lo = np.clip(t_query - half_window, t_pose[0], t_pose[-1])
    hi = np.clip(t_query + half_window, t_pose[0], t_pose[-1])

    def at(t):
        return np.stack([np.interp(t, t_pose, xyz[:, a]) for a in range(3)], -1)

    span = hi - lo
    speed = np.linalg.norm(at(hi) - at(lo), axis=-1) / np.where(span > 0, span, 1.0)
    inside = (t_query >= t_pose[0]) & (t_query <= t_pose[-1]) & (span > 0)
    return np.where(inside, speed, np.nan)


class PoseUnavailable(LookupError):
    """No pose for the requested stamp (the message says why)."""


@dataclass(frozen=True)
class RigidTransform:
    """Pose of the vehicle frame in the output frame: p_out = R @ p_vehicle + translation."""

    translation: np.ndarray   # (3,)
    quaternion: np.ndarray    # (4,) x, y, z, w, unit

    @property
    def rotation(self) -> np.ndarray:
        return quaternion_matrix(self.quaternion)

    def apply(self, points) -> np.ndarray:
        """(N, 3) points in the vehicle frame -> the output frame."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.rotation.T + self.translation

    def rotate(self, quaternions) -> np.ndarray:
        """(N, 4) orientations (x, y, z, w) in the vehicle frame -> the output frame."""
        q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        return quaternion_multiply(self.quaternion, q)


class PoseSource(Protocol):
    """Anything that knows the vehicle's pose in the output frame at a stamp."""

    def transform_at(self, stamp_ns: int, timeout_s: float = 0.0) -> RigidTransform:
        ...


def quaternion_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a * b of (4,) ``a`` and (N, 4) ``b``, both (x, y, z, w)."""
    ax, ay, az, aw = (float(v) for v in a)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=1)


def slerp(q0, q1, alpha: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (shortest arc)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly the same: linear, renormalised
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    s = math.sin(theta)
    return (math.sin((1 - alpha) * theta) * q0 + math.sin(alpha * theta) * q1) / s


class OdometryBuffer:
    """Recent vehicle poses from odometry; thread-safe (callback adds, worker looks up).

    Args:
        horizon_s: samples older than this behind the newest are dropped.
        max_gap_s: two samples further apart are not interpolated across.
    """

    def __init__(self, horizon_s: float = DEFAULT_HORIZON_S,
                 max_gap_s: float = DEFAULT_MAX_GAP_S) -> None:
        self.horizon_ns = int(horizon_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._cond = threading.Condition()
        self._stamps: List[int] = []
        self._poses: List[Tuple[np.ndarray, np.ndarray]] = []

    def __len__(self) -> int:
        with self._cond:
            return len(self._stamps)

    def add(self, stamp_ns: int, position, quaternion) -> None:
        """One sample: vehicle position (3,) and orientation (x, y, z, w) at ``stamp_ns``.

        Raises:
            ValueError: non-finite values or a quaternion that is not (near) unit length.
        """
        p = np.asarray(position, dtype=np.float64).reshape(3)
        q = np.asarray(quaternion, dtype=np.float64).reshape(4)
        norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and abs(norm - 1.0) < 1e-3):
            raise ValueError(f'odometry pose is not finite with a unit quaternion: position '
                             f'{p.tolist()}, orientation {q.tolist()}')
        stamp_ns = int(stamp_ns)
        with self._cond:
            i = bisect.bisect_left(self._stamps, stamp_ns)
            if i < len(self._stamps) and self._stamps[i] == stamp_ns:
                self._poses[i] = (p, q / norm)
            else:
                self._stamps.insert(i, stamp_ns)
                self._poses.insert(i, (p, q / norm))
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.horizon_ns)
            if cut:
                del self._stamps[:cut]
                del self._poses[:cut]
            self._cond.notify_all()

    def clear(self) -> None:
        with self._cond:
            self._stamps.clear()
            self._poses.clear()

    def _wait_for(self, stamp_ns: int, timeout_s: float) -> Tuple[int, int]:
        """Under the lock: wait up to ``timeout_s`` for a sample at or after ``stamp_ns``;
        returns the (newest, oldest) stamps held.

        Raises:
            PoseUnavailable: no odometry received at all.
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        while not self._stamps or self._stamps[-1] < stamp_ns:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._cond.wait(left)
        if not self._stamps:
            raise PoseUnavailable('no odometry received yet')
        return self._stamps[-1], self._stamps[0]

    @staticmethod
    def _check_not_older(stamp_ns: int, oldest: int) -> None:
        if stamp_ns < oldest:
            raise PoseUnavailable(f'image stamp is {(oldest - stamp_ns) / 1e9:.3f} s older '
                                  f'than the oldest odometry kept')

    def transform_at(self, stamp_ns: int, timeout_s: float = 0.0) -> RigidTransform:
        """The pose at ``stamp_ns``, waiting up to ``timeout_s`` for a sample at or after it.

        Raises:
            PoseUnavailable: no odometry yet, the stamp is older than the buffer, no sample
                after it arrived in time, or the samples around it are too far apart.
        """
        stamp_ns = int(stamp_ns)
        with self._cond:
            newest, oldest = self._wait_for(stamp_ns, timeout_s)
            if stamp_ns > newest:
                raise PoseUnavailable(
                    f'no odometry at or after the image stamp within {timeout_s:g} s (newest '
                    f'sample {(stamp_ns - newest) / 1e9:.3f} s older than the image)')
            self._check_not_older(stamp_ns, oldest)
            i = bisect.bisect_left(self._stamps, stamp_ns)
            if self._stamps[i] == stamp_ns:
                p, q = self._poses[i]
                return RigidTransform(p.copy(), q.copy())
            t0, t1 = self._stamps[i - 1], self._stamps[i]
            (p0, q0), (p1, q1) = self._poses[i - 1], self._poses[i]
        if t1 - t0 > self.max_gap_ns:
            raise PoseUnavailable(f'odometry gap of {(t1 - t0) / 1e9:.3f} s around the image '
                                  f'stamp')
        alpha = (stamp_ns - t0) / (t1 - t0)
        return RigidTransform(p0 + alpha * (p1 - p0), slerp(q0, q1, alpha))

    def speed_at(self, stamp_ns: int, timeout_s: float = 0.0) -> float:
        """The vehicle's speed (m/s) at ``stamp_ns``, measured as the training records measure
        it: :func:`window_speeds` over the buffered positions (the distance between the
        positions interpolated ``SPEED_HALF_WINDOW_S`` before and after the stamp over the time
        between them; the window starts at the oldest sample kept when that is later). Waits
        up to ``timeout_s`` for a sample at or after ``stamp + SPEED_HALF_WINDOW_S``.

        Raises:
            PoseUnavailable: no odometry yet, the stamp is older than the buffer, no sample
                ``SPEED_HALF_WINDOW_S`` after it arrived in time, or the two samples around
                either end of the window are further apart than ``max_gap_s``.
        """
        stamp_ns = int(stamp_ns)
        half_ns = int(round(SPEED_HALF_WINDOW_S * 1e9))
        end_ns = stamp_ns + half_ns
        with self._cond:
            newest, oldest = self._wait_for(end_ns, timeout_s)
            if newest < end_ns:
                raise PoseUnavailable(
                    f'no odometry {SPEED_HALF_WINDOW_S:g} s after the image stamp within '
                    f'{timeout_s:g} s (newest sample {(newest - stamp_ns) / 1e9:+.3f} s from '
                    f'the image)')
            self._check_not_older(stamp_ns, oldest)
            # The samples window_speeds interpolates between: from the one at or before the
            # window's start to the one at or after its end (the window's ends are inside).
            first = bisect.bisect_right(self._stamps, max(stamp_ns - half_ns, oldest)) - 1
            last = bisect.bisect_left(self._stamps, end_ns)
            stamps = np.array(self._stamps[first:last + 1], dtype=np.int64)
            xyz = np.array([p for p, _ in self._poses[first:last + 1]], dtype=np.float64)
        for at_ns, which in ((max(stamp_ns - half_ns, oldest), 'start'), (end_ns, 'end')):
            i = int(np.searchsorted(stamps, at_ns))
            if stamps[i] != at_ns and stamps[i] - stamps[i - 1] > self.max_gap_ns:
                raise PoseUnavailable(
                    f'odometry gap of {(stamps[i] - stamps[i - 1]) / 1e9:.3f} s around the '
                    f'{which} of the speed window ({(at_ns - stamp_ns) / 1e9:+.3f} s from the '
                    f'image stamp)')
        return float(window_speeds((stamps - stamp_ns) / 1e9, xyz, [0.0])[0])
