"""Ego-motion streams of a bag: pose time series and the /tf tree, sampled with coverage checks.

Positions are interpolated linearly between the bracketing poses, rotations by slerp (scipy's
``Slerp``: constant angular rate on the shortest arc). A window of sample times is refused,
with a ``NoCoverage`` naming why, when it starts before the first pose, ends after the last
one, or spans a gap between poses longer than ``max_gap``.

The converter reads a bag once, in order, and only ever samples at or after the oldest image
it still waits for, so it calls ``forget_before`` as it goes: the tracks hold a few seconds of
poses, whatever the length of the drive.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# Pose frames tried, in order, as the fixed frame when ego motion comes from /tf.
WORLD_FRAMES = ('odom', 'map', 'world')

Problems = List[Optional['NoCoverage']]


class NoCoverage(Exception):
    """The pose stream does not cover the requested times; ``category`` is the skip reason."""

    def __init__(self, category: str, detail: str):
        super().__init__(f'{category}: {detail}')
        self.category = category


class PoseTrack:
    """A time series of poses: int ns stamps, positions and xyzw quaternions.

    Stamps must increase strictly; an older or equal stamp is dropped and counted in
    ``out_of_order`` (a stream running backwards cannot be interpolated), a non-finite
    position or a zero quaternion in ``invalid``.
    """

    def __init__(self):
        self._t = np.zeros(0, dtype=np.int64)
        self._pq = np.zeros((0, 7))  # x, y, z, qx, qy, qz, qw
        # Appends come one message at a time (50-100 Hz) and samples in batches of frames:
        # new poses wait in lists and join the arrays when sampled.
        self._new_t: List[int] = []
        self._new_pq: List[Tuple[float, ...]] = []
        self.latest: Optional[int] = None  # newest stamp kept
        self.out_of_order = 0
        self.invalid = 0

    def append(self, stamp_ns: int, position: Sequence[float], quat_xyzw: Sequence[float]
               ) -> bool:
        """Add one pose; False (and counted) when it is invalid or out of order."""
        row = tuple(float(v) for v in position) + tuple(float(v) for v in quat_xyzw)
        if not (all(math.isfinite(v) for v in row) and any(row[3:])):
            self.invalid += 1
            return False
        stamp_ns = int(stamp_ns)
        if self.latest is not None and stamp_ns <= self.latest:
            self.out_of_order += 1
            return False
        self.latest = stamp_ns
        self._new_t.append(stamp_ns)
        self._new_pq.append(row)
        return True

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """The poses held: stamps (n,) and rows (n, 7)."""
        if self._new_t:
            self._t = np.concatenate([self._t, np.asarray(self._new_t, dtype=np.int64)])
            self._pq = np.concatenate([self._pq, np.asarray(self._new_pq).reshape(-1, 7)])
            self._new_t, self._new_pq = [], []
        return self._t, self._pq

    def forget_before(self, stamp_ns: int) -> None:
        """Drop the poses no sample at or after ``stamp_ns`` needs (all but the last one at
        or before it)."""
        t, _ = self.arrays()
        first = int(np.searchsorted(t, stamp_ns, side='right')) - 1
        if first > 0:
            self._t, self._pq = self._t[first:], self._pq[first:]

    def sample(self, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, np.ndarray, Problems]:
        """Poses at F windows of K sorted times: positions (F, K, 3), quaternions (F, K, 4)
        and, per window, None or the ``NoCoverage`` saying why it cannot be sampled (its rows
        are then meaningless)."""
        times = np.atleast_2d(np.asarray(times_ns, dtype=np.int64))
        f, k = times.shape
        t, pq = self.arrays()
        if len(t) < 2:
            problem = NoCoverage('no pose', f'{len(t)} poses in the stream so far')
            return np.zeros((f, k, 3)), np.tile([0.0, 0, 0, 1], (f, k, 1)), [problem] * f
        problems: Problems = [None] * f
        # Poses bracketing each window, and the gaps longer than max_gap between them.
        first = np.searchsorted(t, times[:, 0], side='right') - 1
        last = np.searchsorted(t, times[:, -1], side='left')
        long_gaps = np.concatenate([[0], np.cumsum(np.diff(t) > max_gap_ns)])
        first_in = np.clip(first, 0, len(t) - 1)
        last_in = np.clip(last, 0, len(t) - 1)
        gap_hit = long_gaps[last_in] > long_gaps[first_in]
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
        p, q = interpolate_poses(t, pq[:, :3], pq[:, 3:], np.clip(times.reshape(-1), t[0], t[-1]))
        return p.reshape(f, k, 3), q.reshape(f, k, 4), problems


def interpolate_poses(stamps, positions, quats_xyzw, times) -> Tuple[np.ndarray, np.ndarray]:
    """Poses at ``times`` inside ``[stamps[0], stamps[-1]]`` (stamps strictly increasing, at
    least two): positions (K, 3) linear between the bracketing poses, unit xyzw quaternions
    (K, 4) by slerp."""
    stamps = np.asarray(stamps, dtype=np.int64)
    times = np.asarray(times, dtype=np.int64)
    idx = np.clip(np.searchsorted(stamps, times, side='right') - 1, 0, len(stamps) - 2)
    frac = (times - stamps[idx]) / (stamps[idx + 1] - stamps[idx])
    pos = np.asarray(positions, dtype=np.float64)
    p = pos[idx] + frac[:, None] * (pos[idx + 1] - pos[idx])
    # Only the poses the times fall between: the slerp costs O(poses it is built on).
    lo, hi = int(idx.min()), int(idx.max()) + 2
    key_times = (stamps[lo:hi] - stamps[lo]) / 1e9
    slerp = Slerp(key_times, Rotation.from_quat(np.asarray(quats_xyzw)[lo:hi]))
    return p, slerp((times - stamps[lo]) / 1e9).as_quat()


class TfBuffer:
    """Transforms from ``/tf`` (a time series per edge) and ``/tf_static`` (constant edges).

    Each child frame has one parent (a tree); a transform that would give a child a second
    parent is ignored and counted in ``conflicts``.
    """

    def __init__(self):
        self.parent: Dict[str, str] = {}
        self.dynamic: Dict[str, PoseTrack] = {}
        self.static: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}  # child -> (p, q)
        self.conflicts = 0

    def add(self, parent: str, child: str, stamp_ns: int, position, quat,
            static: bool = False) -> None:
        parent, child = parent.lstrip('/'), child.lstrip('/')
        if self.parent.setdefault(child, parent) != parent:
            self.conflicts += 1
            return
        if static:
            self.static[child] = (np.asarray(position, dtype=np.float64),
                                  np.asarray(quat, dtype=np.float64))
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
        """The newest time the whole chain covers (None: an edge has no transform yet)."""
        stamps = [self.dynamic[f].latest for f, _ in chain if f in self.dynamic]
        if any(s is None for s in stamps):
            return None
        return min(stamps) if stamps else np.iinfo(np.int64).max

    def forget_before(self, stamp_ns: int) -> None:
        for track in self.dynamic.values():
            track.forget_before(stamp_ns)

    def sample(self, chain, times_ns, max_gap_ns: int) -> Tuple[np.ndarray, np.ndarray, Problems]:
        """The chain's transform at F windows of K times: positions (F, K, 3), quaternions
        (F, K, 4) and per-window problems (see ``PoseTrack.sample``)."""
        times = np.atleast_2d(np.asarray(times_ns, dtype=np.int64))
        f, k = times.shape
        p = np.zeros((f * k, 3))
        r = Rotation.identity(f * k)
        problems: Problems = [None] * f
        for frame, forward in chain:
            if frame in self.static:
                ep = np.tile(self.static[frame][0], (f * k, 1))
                er = Rotation.from_quat(np.tile(self.static[frame][1], (f * k, 1)))
            else:
                ep, eq, edge_problems = self.dynamic[frame].sample(times, max_gap_ns)
                ep, er = ep.reshape(-1, 3), Rotation.from_quat(eq.reshape(-1, 4))
                problems = [a or b for a, b in zip(problems, edge_problems)]
            if not forward:
                er = er.inv()
                ep = -er.apply(ep)
            p = p + r.apply(ep)
            r = r * er
        return p.reshape(f, k, 3), r.as_quat().reshape(f, k, 4), problems

    def world_frame(self, base: str, preferred: Optional[str] = None) -> Optional[str]:
        ups = self._ancestors(base)
        if preferred:
            return preferred if preferred in ups else None
        for name in WORLD_FRAMES:
            if name in ups:
                return name
        return ups[-1] if len(ups) > 1 else None
