"""Offline, deterministic, action-aligned language refinement (DESIGN.md section 6).

The raw ORAD-3D captions describe weather and surface; the planner needs language that says
how the vehicle moves. This module rewrites each frame's description from the ground truth it
will be trained on, in two stages (the paper's refinement section):

Stage 1, joint inspection (:func:`motion_features`, :func:`obstacles_near_path`): from the
ground-truth XY path, its elevation profile and the occupancy near the path it reads the
turning direction, its strength and where it starts, the obstacles to keep clear of and on
which side, and whether the ground goes uphill, downhill or stays level and where that
changes. Only words come out, never numbers.

Stage 2, scene-based normalisation (:class:`MotionPool`): what counts as a "sharp" turn or a
"steep" climb is relative. The pool holds the motion of every frame of the dataset; for a
frame it retrieves the ``k`` most similar drives from *other* sequences (similar travel
distance, i.e. speed, and similar motion in the other axis) and words the strength by the
frame's percentile among them. Absolute limits keep the words honest at the extremes, and a
pool-less refiner falls back to fixed thresholds.

Phrasing varies between several templates per slot, chosen by a hash of the frame key, so the
descriptions are not a fixed code; the choice is deterministic. An optional backend that asks
an OpenAI-compatible chat endpoint lives in :mod:`offroad_vla_training.refine_llm`.
"""
from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from offroad_vla_training.frames import Frame
from offroad_vla_training.metrics import (EMPTY_LABEL, GRID_ORIGIN, GRID_RESOLUTION,
                                          NON_TRAVERSABLE_LABELS, bev_nontraversable,
                                          load_occupancy)

TURNS = ('left', 'right', 'straight', 'still')
SLOPES = ('up', 'down', 'flat')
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

    def __post_init__(self):
        for name in ('straight_ratio', 'flat_grade', 'flat_dz', 'segment_grade', 'segment_dz',
                     'rough_std', 'min_length', 'corridor', 'on_path'):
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


def _slope_class(dz: float, length: float, grade: float, min_dz: float) -> str:
    if length <= 0:
        return 'flat'
    if dz > min_dz and dz / length > grade:
        return 'up'
    if dz < -min_dz and dz / length < -grade:
        return 'down'
    return 'flat'


@dataclass(frozen=True)
class Obstacle:
    """A group of non-traversable occupancy cells near the path.

    ``side`` is ``left``, ``right`` or ``on`` (the path runs through it); ``distance`` (m) from
    the path; ``along`` the fraction of the path where it is closest.
    """

    label: int
    side: str
    distance: float
    along: float


def obstacles_near_path(waypoints, occupancy: np.ndarray, config: RefineConfig = RefineConfig(),
                        origin: Sequence[float] = GRID_ORIGIN,
                        resolution: float = GRID_RESOLUTION,
                        labels: Sequence[int] = NON_TRAVERSABLE_LABELS) -> List[Obstacle]:
    """Stage 1 obstacles: non-traversable BEV cells within ``config.corridor`` of the path.

    One entry per (label, side), the closest first. Cells beyond the end of the path are
    ignored (the path does not reach them).
    """
    p = _with_origin(waypoints)
    s = _arc_length(p)
    if s[-1] < 1e-6:
        return []
    samples = np.arange(0.0, s[-1] + 1e-9, 0.25)
    path = np.stack([np.interp(samples, s, p[:, 0]), np.interp(samples, s, p[:, 1])], axis=1)
    # Only the columns the corridor can reach are looked at (a memory-mapped grid is then read
    # only there); the mask comes from the metrics' fast lowest-voxel lookup.
    lo_ix = int(np.floor((path[:, 0].min() - config.corridor - origin[0]) / resolution)) - 1
    hi_ix = int(np.ceil((path[:, 0].max() + config.corridor - origin[0]) / resolution)) + 1
    lo_iy = int(np.floor((path[:, 1].min() - config.corridor - origin[1]) / resolution)) - 1
    hi_iy = int(np.ceil((path[:, 1].max() + config.corridor - origin[1]) / resolution)) + 1
    nx, ny = occupancy.shape[:2]
    lo_ix, lo_iy = max(lo_ix, 0), max(lo_iy, 0)
    hi_ix, hi_iy = min(hi_ix, nx), min(hi_iy, ny)
    if lo_ix >= hi_ix or lo_iy >= hi_iy:
        return []
    crop = np.ascontiguousarray(occupancy[lo_ix:hi_ix, lo_iy:hi_iy])
    bad = bev_nontraversable(crop, non_traversable_labels=labels)
    if not bad.any():
        return []
    ix, iy = np.nonzero(bad)
    ix, iy = ix + lo_ix, iy + lo_iy
    occupancy = crop
    cells = np.stack([origin[0] + (ix + 0.5) * resolution, origin[1] + (iy + 0.5) * resolution],
                     axis=1)
    lo = path.min(axis=0) - config.corridor - resolution
    hi = path.max(axis=0) + config.corridor + resolution
    keep = np.all((cells >= lo) & (cells <= hi), axis=1)
    if not keep.any():
        return []
    cells, ix, iy = cells[keep], ix[keep], iy[keep]
    columns = occupancy[ix - lo_ix, iy - lo_iy, :]
    cell_labels = columns[np.arange(len(ix)), (columns != EMPTY_LABEL).argmax(axis=1)]
    dist, nearest = cKDTree(path).query(cells)
    tangent = np.gradient(path, axis=0) if len(path) > 1 else np.array([[0.0, 1.0]])
    t = tangent[nearest]
    v = cells - path[nearest]
    along_t = (t * v).sum(axis=1) / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)
    past_end = (nearest == len(path) - 1) & (along_t > resolution)
    cross = t[:, 0] * v[:, 1] - t[:, 1] * v[:, 0]  # > 0: left of the direction of travel
    near = (dist <= config.corridor) & ~past_end
    groups: Dict[Tuple[int, str], Obstacle] = {}
    for c in np.flatnonzero(near):
        side = 'on' if dist[c] < config.on_path else ('left' if cross[c] > 0 else 'right')
        key = (int(cell_labels[c]), side)
        found = Obstacle(key[0], side, float(dist[c]), float(samples[nearest[c]] / s[-1]))
        if key not in groups or found.distance < groups[key].distance:
            groups[key] = found
    return sorted(groups.values(), key=lambda o: (o.distance, o.label, o.side))


# ---------------------------------------------------------------------------------------------
# Stage 2: strength relative to similar drives elsewhere


class MotionPool:
    """Motion of every frame of a dataset, for scene-relative strength words.

    ``add`` frames (sequence + waypoints), then query :meth:`turn_percentile` and
    :meth:`slope_percentile`. Neighbours come from other sequences only (falling back to
    all sequences when other ones are too few, e.g. a single bag).
    """

    def __init__(self, config: RefineConfig = RefineConfig()):
        self.config = config
        self._rows: List[Tuple[str, float, float, float, str, str]] = []
        self._frozen: Optional[dict] = None
        # key -> (waypoint bytes, Motion): the second pass reuses the first pass's features.
        self._motions: Dict[str, Tuple[bytes, Motion]] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, sequence: str, waypoints, key: Optional[str] = None) -> Motion:
        motion = motion_features(waypoints, self.config)
        self.add_motion(sequence, motion)
        if key is not None:
            self._motions[key] = (np.asarray(waypoints, dtype=np.float64).tobytes(), motion)
        return motion

    def motion(self, key: str, waypoints) -> Motion:
        """The features of ``waypoints``, from the cache when ``key`` was added with them."""
        cached = self._motions.get(key)
        if cached is not None and cached[0] == np.asarray(waypoints, dtype=np.float64).tobytes():
            return cached[1]
        return motion_features(waypoints, self.config)

    def add_motion(self, sequence: str, motion: Motion) -> None:
        self._rows.append((sequence, motion.length, motion.turn_deg, abs(motion.grade),
                           motion.turn, motion.slope))
        self._frozen = None

    @classmethod
    def from_frames(cls, frames: Iterable[Frame], config: RefineConfig = RefineConfig()
                    ) -> 'MotionPool':
        pool = cls(config)
        for frame in frames:
            pool.add(frame.sequence, frame.waypoints, frame.key)
        return pool

    def _arrays(self) -> dict:
        if self._frozen is None:
            seq = np.array([r[0] for r in self._rows], dtype=object)
            length = np.array([r[1] for r in self._rows], dtype=np.float64)
            turn_deg = np.array([r[2] for r in self._rows], dtype=np.float64)
            grade = np.array([r[3] for r in self._rows], dtype=np.float64)
            turning = np.array([r[4] in ('left', 'right') for r in self._rows], dtype=bool)
            sloped = np.array([r[5] != 'flat' for r in self._rows], dtype=bool)
            log_len = np.log(np.maximum(length, 0.5))
            self._frozen = {
                # Retrieval spaces: similar speed and similar motion in the other axis.
                'turn': (seq[turning], turn_deg[turning],
                         np.stack([log_len[turning], grade[turning] / 0.03], axis=1)),
                'slope': (seq[sloped], grade[sloped],
                          np.stack([log_len[sloped], turn_deg[sloped] / 30.0], axis=1)),
            }
        return self._frozen

    def _percentile(self, kind: str, value: float, query: np.ndarray, sequence: str
                    ) -> Optional[float]:
        seqs, values, space = self._arrays()[kind]
        k = self.config.neighbours
        other = seqs != sequence
        if other.sum() >= max(4, k // 2):
            seqs_ok = other
        elif len(values) >= 4:
            seqs_ok = np.ones(len(values), dtype=bool)
        else:
            return None
        candidates = np.flatnonzero(seqs_ok)
        d = space[candidates] - query[None, :]
        dist = np.einsum('nk,nk->n', d, d)
        if len(candidates) > k:
            # Sorted by distance, ties by index: the same neighbours on every run.
            order = np.lexsort((candidates, dist))[:k]
            candidates = candidates[order]
        ref = values[candidates]
        return float((np.sum(ref < value) + 0.5 * np.sum(ref == value)) / len(ref))

    def turn_percentile(self, motion: Motion, sequence: str) -> Optional[float]:
        """Percentile of the turn among retrieved turning drives of other sequences."""
        if motion.turn not in ('left', 'right') or not self._rows:
            return None
        query = np.array([math.log(max(motion.length, 0.5)), abs(motion.grade) / 0.03])
        return self._percentile('turn', motion.turn_deg, query, sequence)

    def slope_percentile(self, motion: Motion, sequence: str) -> Optional[float]:
        """Percentile of |grade| among retrieved sloped drives of other sequences."""
        if not self._rows:
            return None
        query = np.array([math.log(max(motion.length, 0.5)), motion.turn_deg / 30.0])
        return self._percentile('slope', abs(motion.grade), query, sequence)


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


# ---------------------------------------------------------------------------------------------
# Wording


def _pick(key: str, slot: str, options: Sequence[str]) -> str:
    digest = hashlib.blake2b(f'{key}|{slot}'.encode(), digest_size=8).digest()
    return options[int.from_bytes(digest, 'big') % len(options)]


_TURN_ADJ = {'gentle': ('gentle', 'slight', 'mild', 'soft'),
             'moderate': ('moderate', 'clear', 'steady', 'noticeable'),
             'sharp': ('sharp', 'tight', 'hard', 'strong')}
_TURN_ADV = {'gentle': ('gently', 'slightly', 'softly'),
             'moderate': ('steadily', 'clearly', 'moderately'),
             'sharp': ('sharply', 'hard', 'tightly')}
_TURN_MAIN = (
    'the vehicle takes a {adj} {dir} turn',
    'the path curves {adv} to the {dir}',
    'the track bends {adv} to the {dir}',
    'the vehicle follows a {adj} {dir} bend',
    'the line swings {adv} {dir}',
    'the route makes a {adj} {dir} curve',
)
_TURN_LATE = (
    'the path runs straight at first, then curves {adv} to the {dir}',
    'the vehicle keeps straight for a while before a {adj} {dir} turn',
    'after a straight start the track bends {adv} to the {dir}',
)
_TURN_COUNTER = (
    ', then eases back the other way',
    ' before swinging back the other way',
    ', then straightens out again',
)
_STRAIGHT = (
    'the vehicle keeps a straight line',
    'the path runs straight ahead',
    'the track stays straight',
    'the vehicle drives straight on',
)
_STILL = ('the vehicle barely moves', 'the vehicle creeps forward and nearly stops')

_SLOPE_ADV = {'gentle': ('gently', 'slightly', 'mildly'),
              'steady': ('steadily', 'noticeably', 'clearly'),
              'steep': ('steeply', 'sharply', 'strongly')}
_SLOPE_ADJ = {'gentle': ('gentle', 'slight', 'mild'),
              'steady': ('steady', 'noticeable', 'clear'),
              'steep': ('steep', 'strong', 'hard')}
_SLOPE_WHOLE = {
    'up': ('the ground climbs {adv} the whole way', 'it is a {adj} uphill run',
           'the terrain rises {adv} ahead', 'the path goes {adv} uphill'),
    'down': ('the ground descends {adv} the whole way', 'it is a {adj} downhill run',
             'the terrain drops {adv} ahead', 'the path goes {adv} downhill'),
    'flat': ('the ground stays level', 'the terrain is flat', 'the path stays level',
             'the ground is level all along'),
}
_PHASE = {'up': ('climbs', 'goes uphill', 'rises'),
          'down': ('descends', 'goes downhill', 'drops'),
          'flat': ('stays level', 'runs flat')}
_PHASE_LATER_FLAT = ('levels out', 'flattens out', 'becomes level')
_PHASE_LEAD = ('the ground', 'the terrain', 'the path')
_ROUGH = (', over bumpy, uneven ground', ', on a rough and uneven surface',
          ', with a bumpy surface')

_OBSTACLE_NAMES = {2: ('a parked vehicle', 'a stopped car'), 3: ('people', 'pedestrians'),
                   4: ('standing water', 'a patch of water'), 5: ('a bank of snow', 'deep snow'),
                   7: ('rocks', 'a group of rocks')}
_OBSTACLE_SIDE = (
    'keep clear of {what} on the {side}',
    'stay away from {what} on the {side}',
    'give {what} on the {side} some room',
    'mind {what} on the {side}',
)
_OBSTACLE_ON = ('the line goes through {what}, so take it slowly',
                'there is {what} right on the line, to be crossed with care')
_CLEAR = ('nothing blocks the way', 'no obstacle stands in the way', 'the way ahead is clear')

# Surface and light words taken over from the raw caption (never direction or slope words);
# the surface named first in the caption wins, as captions name the road before the background.
_SURFACES = (('snow', 'a snowy track'), ('mud', 'a muddy track'), ('gravel', 'a gravel road'),
             ('sand', 'a sandy track'), ('concrete', 'a concrete road'),
             ('asphalt', 'a paved road'), ('paved', 'a paved road'),
             ('unpaved', 'an unpaved road'),
             ('stony', 'a stony track'), ('earthen', 'an earthen path'), ('dirt', 'a dirt track'),
             ('grass', 'a grassy track'))
_LIGHT = ((r'night', 'at night'), (r'dusk', 'at dusk'), (r'fog', 'in fog'),
          (r'haz[ey]', 'in hazy light'), (r'overcast', 'under an overcast sky'),
          (r'cloud', 'under a cloudy sky'), (r'sunny|sunshine', 'in sunshine'),
          (r'sky is clear|clear sky', 'under a clear sky'), (r'raining|rainy', 'in the rain'))
_SCENE = ('the vehicle drives on {surface}{light}', 'the scene is {surface}{light}',
          'the vehicle is on {surface}{light}')


_SURFACE_RE = re.compile(r'\b(' + '|'.join(word for word, _ in _SURFACES) + ')')
_SURFACE_PHRASE = dict(_SURFACES)
_LIGHT_RES = tuple((re.compile(rf'\b(?:{word})'), phrase) for word, phrase in _LIGHT)


def _scene_sentence(caption: str, key: str) -> Optional[str]:
    text = caption.lower()
    match = _SURFACE_RE.search(text)  # leftmost: captions name the road before the background
    surface = _SURFACE_PHRASE[match.group(1)] if match else None
    light = next((phrase for pattern, phrase in _LIGHT_RES if pattern.search(text)), None)
    if surface is None and light is None:
        return None
    surface = surface or 'an off-road track'
    light = ' ' + light if light else ''
    return _pick(key, 'scene', _SCENE).format(surface=surface, light=light)


def _turn_sentence(motion: Motion, strength: Optional[str], key: str) -> str:
    if motion.turn == 'still':
        return _pick(key, 'still', _STILL)
    if motion.turn == 'straight':
        return _pick(key, 'straight', _STRAIGHT)
    words = {'dir': motion.turn, 'adj': _pick(key, 'tadj', _TURN_ADJ[strength]),
             'adv': _pick(key, 'tadv', _TURN_ADV[strength])}
    late = motion.onset > 0.4
    text = _pick(key, 'turn', _TURN_LATE if late else _TURN_MAIN).format(**words)
    if motion.counter:
        text += _pick(key, 'counter', _TURN_COUNTER)
    return text


def _slope_sentence(motion: Motion, strength: str, key: str, config: RefineConfig) -> str:
    words = {'adv': _pick(key, 'sadv', _SLOPE_ADV[strength]),
             'adj': _pick(key, 'sadj', _SLOPE_ADJ[strength])}
    if len(motion.phases) > 1:
        parts = [_pick(key, f'phase{i}', _PHASE_LATER_FLAT if i and c == 'flat' else _PHASE[c])
                 for i, c in enumerate(motion.phases)]
        lead = _pick(key, 'lead', _PHASE_LEAD)
        if len(parts) == 2:
            text = f'{lead} {parts[0]} at first, then {parts[1]}'
        else:
            text = f'{lead} {parts[0]} at first, then {parts[1]} and finally {parts[2]}'
    else:
        text = _pick(key, 'slope', _SLOPE_WHOLE[motion.slope]).format(**words)
    if motion.roughness > config.rough_std:
        text += _pick(key, 'rough', _ROUGH)
    return text


def _obstacle_sentence(obstacles: Optional[List[Obstacle]], key: str) -> Optional[str]:
    if obstacles is None:
        return None
    if not obstacles:
        return _pick(key, 'clear', _CLEAR)
    parts = []
    for i, obstacle in enumerate(obstacles[:2]):
        names = _OBSTACLE_NAMES.get(obstacle.label, ('an obstacle',))
        what = _pick(key, f'what{i}', names)
        if obstacle.side == 'on':
            parts.append(_pick(key, f'on{i}', _OBSTACLE_ON).format(what=what))
        else:
            parts.append(_pick(key, f'side{i}', _OBSTACLE_SIDE).format(what=what,
                                                                       side=obstacle.side))
    return '; '.join(parts)


def _sentence(text: str) -> str:
    text = text.strip()
    return text[0].upper() + text[1:] + ('' if text.endswith('.') else '.')


@dataclass
class Refinement:
    """The refined text and the facts it was written from (for metadata and debugging)."""

    text: str
    motion: Motion
    turn_strength: Optional[str]
    slope_strength: str
    turn_percentile: Optional[float]
    slope_percentile: Optional[float]
    obstacles: Optional[List[Obstacle]] = None

    def summary(self) -> Dict[str, object]:
        """Small JSON-able facts: direction, strengths, slope phases, obstacles."""
        out = {'turn': self.motion.turn, 'turn_strength': self.turn_strength,
               'slope': self.motion.slope, 'slope_strength': self.slope_strength,
               'slope_phases': list(self.motion.phases)}
        if self.obstacles is not None:
            out['obstacles'] = [{'label': o.label, 'side': o.side} for o in self.obstacles[:2]]
        return out


_NPY_HEADER = re.compile(r"\{'descr': '\|u1', 'fortran_order': False, "
                         r"'shape': \((\d+), (\d+), (\d+)\), \}")


def _open_occupancy(path) -> np.ndarray:
    """A dense grid. The common case, a C-order uint8 3-D ``.npy``, is read with one read and
    a regular expression on its header (``np.load`` spends more time parsing the header than
    reading 160 kB); everything else goes through ``metrics.load_occupancy``.
    """
    if str(path).endswith('.npy'):
        with open(path, 'rb') as handle:
            data = handle.read()
        if data[:6] == b'\x93NUMPY' and data[6] == 1:
            size = int.from_bytes(data[8:10], 'little')
            match = _NPY_HEADER.match(data[10:10 + size].decode('latin1'))
            if match:
                shape = tuple(int(v) for v in match.groups())
                if 10 + size + int(np.prod(shape)) == len(data):
                    return np.frombuffer(data, dtype=np.uint8, offset=10 + size).reshape(shape)
    return load_occupancy(path)


class OfflineRefiner:
    """The default refiner: deterministic, no network, no model.

    Args:
        config: thresholds; pool: Stage 2 statistics (None: absolute strength bands);
        use_occupancy: read ``frame.occupancy_path`` for obstacles (Stage 1);
        use_caption: carry surface and light words over from the raw caption.
    """

    name = 'offline'

    def __init__(self, config: RefineConfig = RefineConfig(), pool: Optional[MotionPool] = None,
                 use_occupancy: bool = True, use_caption: bool = True):
        self.config = config
        self.pool = pool
        self.use_occupancy = use_occupancy
        self.use_caption = use_caption
        self.occupancy_errors = 0

    def fit(self, frames: Iterable[Frame]) -> 'OfflineRefiner':
        """Build the Stage 2 pool from frames (only their waypoints are used)."""
        self.pool = MotionPool.from_frames(frames, self.config)
        return self

    def describe_waypoints(self, waypoints, key: str, sequence: str = '', caption: str = '',
                           occupancy: Optional[np.ndarray] = None) -> Refinement:
        """Refine from raw ingredients (what :meth:`describe` does for a frame)."""
        motion = (self.pool.motion(key, waypoints) if self.pool is not None
                  else motion_features(waypoints, self.config))
        tp = self.pool.turn_percentile(motion, sequence) if self.pool is not None else None
        sp = self.pool.slope_percentile(motion, sequence) if self.pool is not None else None
        t_strength = (turn_strength(motion, tp, self.config)
                      if motion.turn in ('left', 'right') else None)
        s_strength = slope_strength(motion, sp, self.config)
        obstacles = (obstacles_near_path(waypoints, occupancy, self.config)
                     if occupancy is not None else None)
        sentences = []
        scene = _scene_sentence(caption, key) if self.use_caption and caption else None
        if scene:
            sentences.append(scene)
        sentences.append(_turn_sentence(motion, t_strength, key))
        slope = _slope_sentence(motion, s_strength, key, self.config)
        obstacle = _obstacle_sentence(obstacles, key)
        tail = [slope] + ([obstacle] if obstacle else [])
        if obstacle and _pick(key, 'order', (0, 1)):
            tail.reverse()
        sentences.extend(tail)
        text = ' '.join(_sentence(s) for s in sentences)
        return Refinement(text, motion, t_strength, s_strength, tp, sp, obstacles)

    def describe(self, frame: Frame) -> Refinement:
        occupancy = None
        if self.use_occupancy and frame.occupancy_path is not None:
            try:
                occupancy = _open_occupancy(frame.occupancy_path)
            except (OSError, ValueError):
                self.occupancy_errors += 1  # no obstacle sentence rather than a lost frame
        return self.describe_waypoints(frame.waypoints, frame.key, frame.sequence,
                                       frame.caption, occupancy)

    def refine(self, frame: Frame) -> str:
        return self.describe(frame).text
