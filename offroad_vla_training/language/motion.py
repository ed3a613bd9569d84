"""The two geometric stages of the refinement: what the ground truth does, in words' terms.

Stage 1 (:func:`motion_features`, :func:`obstacles_near_path`) reads the turn, the slope and the
obstacles near the path from the ground truth; stage 2 (:class:`MotionPool`) grades a turn's or
a slope's strength against similar drives of other sequences (see :mod:`.refine`).
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.trajectory import speed_ratio
from offroad_vla_training.data.frames import Frame
from offroad_vla_training.data.occupancy import (GRID_ORIGIN, GRID_RESOLUTION,
                                                 NON_TRAVERSABLE_LABELS)
from offroad_vla_training.language import refine_obstacles
from offroad_vla_training.language.refine_obstacles import Obstacle

TURNS = ('left', 'right', 'straight', 'still')
SLOPES = ('up', 'down', 'flat')
SPEEDS = ('slower', 'steady', 'faster')
TURN_STRENGTHS = ('gentle', 'moderate', 'sharp')
SLOPE_STRENGTHS = ('gentle', 'steady', 'steep')


@dataclass(frozen=True)
class RefineConfig:
    """Thresholds of the offline refiner (fractions are of the XY path length).

    Attributes:
        straight_ratio: largest |lateral offset| / length still called straight.
        flat_grade, flat_dz: the path is level overall unless both |dz| / length and |dz| (m)
            exceed these.
        segment_grade, segment_dz: same for each third of the path (where the slope changes).
        rough_std: detrended z standard deviation (m) above which the ground is "uneven".
        min_length: below this XY length (m) the vehicle barely moves.
        corridor: obstacles within this distance (m) of the path are mentioned;
            on_path: closer than this the path runs through them.
        neighbours: drives retrieved from other sequences for Stage 2.
        turn_bands, slope_bands: percentiles splitting gentle / moderate|steady / sharp|steep.
        turn_limits_deg: below the first a turn is always gentle, above the second sharp.
        slope_limits: the same for |grade|.
        turn_fallback_deg, slope_fallback: absolute bands used without a pool.
        speed_change: the mean speed over the horizon differs from the speed over the first
            interval by more than this fraction of it: the vehicle slows down or speeds up.
    """

    straight_ratio: float = 0.04
    flat_grade: float = 0.012
    flat_dz: float = 0.15
    segment_grade: float = 0.02
    segment_dz: float = 0.1
    rough_std: float = 0.08
    min_length: float = 1.0
    corridor: float = 3.0
    on_path: float = 0.75
    neighbours: int = 24
    turn_bands: Tuple[float, float] = (0.4, 0.8)
    slope_bands: Tuple[float, float] = (0.4, 0.8)
    turn_limits_deg: Tuple[float, float] = (8.0, 60.0)
    slope_limits: Tuple[float, float] = (0.02, 0.12)
    turn_fallback_deg: Tuple[float, float] = (15.0, 35.0)
    slope_fallback: Tuple[float, float] = (0.03, 0.07)
    speed_change: float = 0.05

    def __post_init__(self):
        for name in ('straight_ratio', 'flat_grade', 'flat_dz', 'segment_grade', 'segment_dz',
                     'rough_std', 'min_length', 'corridor', 'on_path', 'speed_change'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ValueError(f'RefineConfig.{name} must be a finite number >= 0, '
                                 f'got {value!r}')
        if not (isinstance(self.neighbours, int) and self.neighbours >= 1):
            raise ValueError(f'RefineConfig.neighbours must be an int >= 1, got '
                             f'{self.neighbours!r}')
        for name in ('turn_bands', 'slope_bands', 'turn_limits_deg', 'slope_limits',
                     'turn_fallback_deg', 'slope_fallback'):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f'RefineConfig.{name} must be (low, high) with '
                                 f'0 <= low <= high, got {(lo, hi)!r}')


# ---------------------------------------------------------------------------------------------
# Stage 1: geometry


@dataclass(frozen=True)
class Motion:
    """What the ground truth does, in numbers (never written into the text).

    ``lateral`` is the signed extreme sideways offset (+ right), ``turn_deg`` the largest
    heading deviation from straight ahead, ``onset`` the fraction of the path before the
    heading has reached a fifth of that, ``counter`` whether it swings notably the other way
    too; ``grade = dz / length``; ``phases`` the slope class of each third of the path.
    """

    length: float
    lateral: float
    lateral_ratio: float
    turn: str
    turn_deg: float
    onset: float
    counter: bool
    dz: float
    grade: float
    slope: str
    phases: Tuple[str, ...]
    roughness: float


def _with_origin(waypoints) -> np.ndarray:
    points = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    return np.vstack([np.zeros((1, 3)), points])


def _arc_length(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])


def motion_features(waypoints, config: RefineConfig = RefineConfig()) -> Motion:
    """Stage 1 geometry of a path given in the vehicle frame (the ego origin is prepended)."""
    p = _with_origin(waypoints)
    s = _arc_length(p)
    length = float(s[-1])
    x, z = p[:, 0], p[:, 2]
    if length < max(config.min_length, 1e-6):
        return Motion(length, 0.0, 0.0, 'still', 0.0, 0.0, False, float(z[-1]), 0.0, 'flat',
                      ('flat',), 0.0)
    extreme = int(np.argmax(np.abs(x)))
    lateral = float(x[extreme])
    ratio = lateral / length
    if abs(ratio) < config.straight_ratio:
        turn = 'straight'
    else:
        turn = 'right' if ratio > 0 else 'left'
    seg = np.diff(p[:, :2], axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    moving = seg_len > 0.05
    heading = np.degrees(np.arctan2(seg[moving, 0], seg[moving, 1]))  # + = to the right
    turn_deg = float(np.max(np.abs(heading))) if heading.size else 0.0
    onset = 0.0
    counter = False
    if turn in ('left', 'right') and heading.size:
        sign = 1.0 if turn == 'right' else -1.0
        ends = s[1:][moving] / length
        reached = np.flatnonzero(sign * heading >= 0.2 * turn_deg)
        onset = float(ends[reached[0]] - seg_len[moving][reached[0]] / length) if reached.size \
            else 0.0
        opposite = -sign * x
        counter = bool(opposite.max() > max(0.5 * abs(lateral), config.straight_ratio * length))
    dz = float(z[-1])
    grade = dz / length
    slope = _slope_class(dz, length, config.flat_grade, config.flat_dz)
    thirds = np.interp(np.linspace(0.0, length, 4), s, z)
    phases = [_slope_class(float(b - a), length / 3.0, config.segment_grade, config.segment_dz)
              for a, b in zip(thirds[:-1], thirds[1:])]
    merged = tuple(c for i, c in enumerate(phases) if i == 0 or c != phases[i - 1])
    trend = np.interp(s, [0.0, length], [0.0, dz])
    roughness = float(np.std(z - trend))
    return Motion(length, lateral, float(ratio), turn, turn_deg, max(onset, 0.0), counter, dz,
                  float(grade), slope, merged, roughness)


def speed_class(waypoints, dt: Optional[float], config: RefineConfig = RefineConfig()
                ) -> Optional[str]:
    """Whether the vehicle slows down, keeps its speed or speeds up over the horizon (one of
    ``SPEEDS``): its mean speed (path length over the horizon's time) against its speed over
    the first interval. None for paths that are not timed (``dt`` None: ``local_path`` targets
    are spaced by distance) or barely moving.

    The driver's speed decision belongs to the action the language describes: a trajectory's
    forward extent at the horizon is its mean speed, and the speed at the image time alone
    misses it by metres where the driver slows for a bend or a grade. The first interval, not
    the odometry speed, so the words are the same with or without the speed in the prompt.
    """
    p = _with_origin(waypoints)
    if dt is None or dt <= 0 or float(_arc_length(p)[-1]) < config.min_length:
        return None
    ratio = speed_ratio(p[1:])
    if ratio is None:
        return None
    if ratio < 1.0 - config.speed_change:
        return 'slower'
    return 'faster' if ratio > 1.0 + config.speed_change else 'steady'


def _slope_class(dz: float, length: float, grade: float, min_dz: float) -> str:
    if length <= 0:
        return 'flat'
    if dz > min_dz and dz / length > grade:
        return 'up'
    if dz < -min_dz and dz / length < -grade:
        return 'down'
    return 'flat'


def obstacles_near_path(waypoints, occupancy: np.ndarray, config: RefineConfig = RefineConfig(),
                        origin: Sequence[float] = GRID_ORIGIN,
                        resolution: float = GRID_RESOLUTION,
                        labels: Sequence[int] = NON_TRAVERSABLE_LABELS) -> List[Obstacle]:
    """Stage 1 obstacles within ``config.corridor`` of the path (see
    :func:`offroad_vla_training.refine_obstacles.obstacles_near_path`)."""
    return refine_obstacles.obstacles_near_path(waypoints, occupancy, config.corridor,
                                                config.on_path, origin, resolution, labels)


def obstacles_near_paths(waypoints: Sequence, paths: Sequence,
                         config: RefineConfig = RefineConfig(),
                         origin: Sequence[float] = GRID_ORIGIN,
                         resolution: float = GRID_RESOLUTION,
                         labels: Sequence[int] = NON_TRAVERSABLE_LABELS
                         ) -> List[Optional[List[Obstacle]]]:
    """:func:`obstacles_near_path` of many frames, each from its occupancy file (None where
    the file is unreadable; see ``refine_obstacles.obstacles_near_paths``)."""
    return refine_obstacles.obstacles_near_paths(waypoints, paths, config.corridor,
                                                 config.on_path, origin, resolution, labels)


# ---------------------------------------------------------------------------------------------
# Stage 2: strength relative to similar drives elsewhere


class MotionPool:
    """Motion of every frame of a dataset, for scene-relative strength words.

    ``add`` frames (sequence + waypoints; :meth:`add_many` for a sequence at once), then query
    :meth:`percentiles` (:meth:`percentiles_many` for many frames of one sequence). Neighbours
    come from other sequences only (falling back to all sequences when other ones are too
    few, e.g. a single bag). Per frame the pool holds five numbers, so a 40,000-frame split
    costs about 2 MB.
    """

    def __init__(self, config: RefineConfig = RefineConfig()):
        self.config = config
        self._sequence_ids: Dict[str, int] = {}
        self._sequence = array('l')
        self._length, self._turn_deg, self._grade = array('d'), array('d'), array('d')
        self._turning, self._sloped = array('b'), array('b')
        self._frozen: Optional[dict] = None

    def __len__(self) -> int:
        return len(self._sequence)

    def add(self, sequence: str, waypoints) -> Motion:
        """Add one frame of ``sequence``."""
        motion = motion_features(waypoints, self.config)
        self.add_motion(sequence, motion)
        return motion

    def add_many(self, sequence: str, waypoints) -> List[Motion]:
        """Add F frames of one sequence ((F, N, 3) waypoints)."""
        return [self.add(sequence, w) for w in waypoints]

    def add_motion(self, sequence: str, motion: Motion) -> None:
        self._sequence.append(self._sequence_ids.setdefault(sequence, len(self._sequence_ids)))
        self._length.append(motion.length)
        self._turn_deg.append(motion.turn_deg)
        self._grade.append(abs(motion.grade))
        self._turning.append(motion.turn in ('left', 'right'))
        self._sloped.append(motion.slope != 'flat')
        self._frozen = None

    @classmethod
    def from_frames(cls, frames: Iterable[Frame], config: RefineConfig = RefineConfig()
                    ) -> 'MotionPool':
        """A pool of frames, added a run of consecutive same-sequence frames at a time."""
        from offroad_vla_training.data.sources import targets_of_frames

        pool = cls(config)
        for sequence, _, waypoints in targets_of_frames(frames):
            pool.add_many(sequence, waypoints)
        return pool

    def _arrays(self) -> dict:
        if self._frozen is None:
            seq = np.array(self._sequence, dtype=np.int64)
            length, turn_deg, grade = (np.array(a, dtype=np.float64) for a in
                                       (self._length, self._turn_deg, self._grade))
            turning = np.array(self._turning, dtype=bool)
            sloped = np.array(self._sloped, dtype=bool)
            log_len = np.log(np.maximum(length, 0.5))
            self._frozen = {
                # Retrieval spaces: similar speed and similar motion in the other axis.
                'turn': (seq[turning], turn_deg[turning],
                         np.stack([log_len[turning], grade[turning] / 0.03], axis=1)),
                'slope': (seq[sloped], grade[sloped],
                          np.stack([log_len[sloped], turn_deg[sloped] / 30.0], axis=1)),
            }
        return self._frozen

    @staticmethod
    def _queries(motions: Sequence[Motion]) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
        length = np.array([m.length for m in motions], dtype=np.float64)
        turn_deg = np.array([m.turn_deg for m in motions], dtype=np.float64)
        grade = np.abs(np.array([m.grade for m in motions], dtype=np.float64))
        log_len = np.log(np.maximum(length, 0.5))
        return {'turn': (turn_deg, np.stack([log_len, grade / 0.03], axis=1)),
                'slope': (grade, np.stack([log_len, turn_deg / 30.0], axis=1))}

    def _percentiles(self, kind: str, values: np.ndarray, queries: np.ndarray, sequence: str
                     ) -> Optional[np.ndarray]:
        """Percentile of each value among the ``k`` nearest pooled drives (by the query's
        squared distance in the retrieval space; ties by pool order) of other sequences."""
        seqs, ref_values, space = self._arrays()[kind]
        k = self.config.neighbours
        own = seqs == self._sequence_ids.get(sequence, -1)
        if len(ref_values) - own.sum() >= max(4, k // 2):
            exclude = own
        elif len(ref_values) >= 4:
            exclude = np.zeros(len(ref_values), dtype=bool)
        else:
            return None
        n = len(ref_values) - int(exclude.sum())
        if n <= k:
            ref = np.broadcast_to(ref_values[~exclude], (len(values), n))
        else:
            ref = ref_values[self._nearest(kind, queries, exclude, k)]
        v = values[:, None]
        return (np.sum(ref < v, axis=1) + 0.5 * np.sum(ref == v, axis=1)) / ref.shape[1]

    def _nearest(self, kind: str, queries: np.ndarray, exclude: np.ndarray, k: int
                 ) -> np.ndarray:
        """(F, k) pool indices of the k nearest non-excluded drives of each query, by squared
        distance in the retrieval space, equal distances in pool order.

        From a k-d tree of the pool: it returns the nearest few; their squared distances are
        recomputed exactly and ranked by (distance, pool index). The answer is final once the
        k-th is clearly nearer than the farthest drive returned (so no drive left out can tie
        with it); a query that falls short (its own sequence's drives are dropped, or a tie at
        the edge) asks again for four times as many, up to the whole pool.
        """
        from scipy.spatial import cKDTree

        arrays = self._arrays()
        space = arrays[kind][2]
        tree = arrays.get(f'{kind}_tree')
        if tree is None:
            tree = arrays[f'{kind}_tree'] = cKDTree(space)
        total = len(space)
        out = np.empty((len(queries), k), dtype=np.int64)
        pending, ask = np.arange(len(queries)), (2 * k if exclude.any() else k + 1)
        while pending.size:
            ask = min(total, ask)
            q = queries[pending]
            found = tree.query(q, k=ask)[1].reshape(len(pending), ask)
            d = space[found] - q[:, None, :]
            d2 = np.where(exclude[found], np.inf, np.einsum('fnk,fnk->fn', d, d))
            order = np.lexsort((found, d2), axis=-1)[:, :k]
            kth = np.take_along_axis(d2, order[:, -1:], axis=1)[:, 0]
            far = space[found[:, -1]] - q
            done = (kth < np.einsum('fk,fk->f', far, far) * (1.0 - 1e-9)) | (ask == total)
            out[pending[done]] = np.take_along_axis(found, order, axis=1)[done]
            pending, ask = pending[~done], 4 * ask
        return out

    def percentiles(self, motion: Motion, sequence: str
                    ) -> Tuple[Optional[float], Optional[float]]:
        """``(turn percentile, slope percentile)`` of a frame's motion (None where there is
        nothing to compare with; the turn one only for left/right turns)."""
        return self.percentiles_many([motion], sequence)[0]

    def percentiles_many(self, motions: Sequence[Motion], sequence: str
                         ) -> List[Tuple[Optional[float], Optional[float]]]:
        """:meth:`percentiles` of many frames of one sequence, in one set of array
        operations."""
        if not len(self) or not motions:
            return [(None, None)] * len(motions)
        queries = self._queries(motions)
        turning = np.array([m.turn in ('left', 'right') for m in motions], dtype=bool)
        turn = np.full(len(motions), np.nan)
        if turning.any():
            values, q = queries['turn']
            found = self._percentiles('turn', values[turning], q[turning], sequence)
            if found is not None:
                turn[turning] = found
        values, q = queries['slope']
        slope = self._percentiles('slope', values, q, sequence)
        return [(None if np.isnan(t) else float(t),
                 None if slope is None else float(slope[i])) for i, t in enumerate(turn)]


def _band(value: float, bands: Tuple[float, float], words: Tuple[str, str, str]) -> str:
    return words[0] if value < bands[0] else (words[1] if value < bands[1] else words[2])


def turn_strength(motion: Motion, percentile: Optional[float],
                  config: RefineConfig = RefineConfig()) -> str:
    """gentle / moderate / sharp: relative when a percentile is known, absolute at extremes."""
    lo, hi = config.turn_limits_deg
    if motion.turn_deg < lo:
        return 'gentle'
    if motion.turn_deg > hi:
        return 'sharp'
    if percentile is None:
        return _band(motion.turn_deg, config.turn_fallback_deg, TURN_STRENGTHS)
    return _band(percentile, config.turn_bands, TURN_STRENGTHS)


def slope_strength(motion: Motion, percentile: Optional[float],
                   config: RefineConfig = RefineConfig()) -> str:
    """gentle / steady / steep for the dominant slope."""
    grade = abs(motion.grade)
    lo, hi = config.slope_limits
    if grade < lo:
        return 'gentle'
    if grade > hi:
        return 'steep'
    if percentile is None:
        return _band(grade, config.slope_fallback, SLOPE_STRENGTHS)
    return _band(percentile, config.slope_bands, SLOPE_STRENGTHS)
