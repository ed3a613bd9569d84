"""Planar and terrain-aware trajectory metrics (numpy/scipy only), as DESIGN.md section 5.

All trajectories are in the model frame (x right, y forward, z up, metres), waypoint ``i``
at time ``(i + 1) * dt``. Occupancy grids, their BEV and clearances: ``occupancy``.

- ``planar_l2``: XY L2 at 1/2/3 s under the ``window``, ``cumulative`` or ``point`` convention.
- ``traversability_compliance`` (S_trav, higher is better) from the lowest-voxel BEV labels,
  the clearance of path samples to non-traversable cells, the K lowest clearances (Risk) and
  the length fraction of bad segments (r_bad).
- ``elevation_consistency`` (S_z, lower is better) on z profiles sampled by XY arc length.
- ``MetricsAccumulator``: the dataset-level summary with counts and every parameter used.

Clearances are exact Euclidean distances to the nearest non-traversable cell, evaluated at the
path's sample cells only (``occupancy.clearance_at``).
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.data.occupancy import (EMPTY_LABEL, GRID_ORIGIN, GRID_RESOLUTION,
                                                 NON_TRAVERSABLE_LABELS, bev_nontraversable,
                                                 clearance_at)
# Read through metrics by evaluate (and test_floors) until they import it from occupancy.

HORIZONS_S = (1, 2, 3)
L2_CONVENTIONS = ('window', 'cumulative', 'point')
DEFAULT_FAILURE_THRESHOLD_M = 2.0


TRAV_DEFAULTS = dict(origin=GRID_ORIGIN, resolution=GRID_RESOLUTION, alpha=3.0, k=20,
                     thresholds=(0.0, 0.5, 1.0), lam=1.0, empty_label=EMPTY_LABEL,
                     sample_step=0.25, non_traversable_labels=NON_TRAVERSABLE_LABELS)
ELEV_DEFAULTS = dict(step=0.5, max_dist=20.0, center=False, weights=(5.0, 1.0, 10.0))

# Added before flooring sample counts so that an arc length that is a multiple of the step up
# to rounding (e.g. 2.0 / 0.25) keeps its end sample.
_STEP_EPS = 1e-9


# ----------------------------------------------------------------------------- planar L2

@lru_cache(maxsize=256)
def _l2_weights(n: int, dt: float, conventions: Tuple[str, ...]) -> np.ndarray:
    """Rows of averaging weights, one per (convention, horizon): ``W @ errors`` gives L2.

    A horizon the compared waypoints do not reach (last time < T), or with no waypoint under
    the convention, gets a NaN row.
    """
    times = (np.arange(n) + 1) * dt
    eps = 1e-9 * max(dt, 1.0)
    rows = []
    for convention in conventions:
        for horizon in HORIZONS_S:
            if convention == 'window':
                mask = (times > horizon - 1 + eps) & (times <= horizon + eps)
            elif convention == 'cumulative':
                mask = times <= horizon + eps
            else:
                mask = np.abs(times - horizon) <= eps
            if n * dt < horizon - eps or not mask.any():
                # Not reached: a short answer is not scored on a horizon it never predicted.
                rows.append(np.full(n, np.nan))
            else:
                rows.append(mask / mask.sum())
    weights = np.array(rows).reshape(len(conventions) * len(HORIZONS_S), n)
    weights.setflags(write=False)
    return weights


def _check_convention(convention: str) -> None:
    if convention not in L2_CONVENTIONS:
        raise ValueError(f'convention must be one of {L2_CONVENTIONS}, got {convention!r}')


def _xy_array(points, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] not in (2, 3):
        raise ValueError(f'{name} must have shape (N, 2) or (N, 3), got {array.shape}')
    return array


def pointwise_l2(pred, gt) -> np.ndarray:
    """XY distances of waypoints with the same index, over the common prefix of both."""
    p = _xy_array(pred, 'pred')
    g = _xy_array(gt, 'gt')
    n = min(len(p), len(g))
    return np.hypot(p[:n, 0] - g[:n, 0], p[:n, 1] - g[:n, 1])


def _l2_values(errors: np.ndarray, dt: float,
               conventions: Tuple[str, ...]) -> Dict[str, Dict[str, float]]:
    values = (_l2_weights(len(errors), dt, conventions) @ errors).tolist()
    out = {}
    for i, convention in enumerate(conventions):
        one, two, three = values[3 * i:3 * i + 3]
        # NaN when any horizon is undefined
        out[convention] = {'1s': one, '2s': two, '3s': three, 'avg': (one + two + three) / 3}
    return out


def planar_l2(pred, gt, dt: float = 0.5, convention: str = 'window') -> Dict[str, float]:
    """XY L2 (m) at 1, 2 and 3 s and their mean ``avg``.

    Waypoint ``i`` is at time ``(i + 1) * dt``; only the common prefix of ``pred`` and ``gt``
    is compared. ``window``: mean over waypoints with time in (T-1, T]; ``cumulative``: mean
    over time <= T; ``point``: the waypoint at exactly T. A horizon the compared waypoints do
    not reach (last time < T) or without waypoints is NaN, and so is ``avg`` then.

    Raises:
        ValueError: for an unknown convention, a non-positive dt or a badly shaped array.
    """
    _check_convention(convention)
    if not dt > 0:
        raise ValueError(f'dt must be > 0, got {dt}')
    errors = pointwise_l2(pred, gt)
    if len(errors) == 0:
        return {'1s': math.nan, '2s': math.nan, '3s': math.nan, 'avg': math.nan}
    return _l2_values(errors, float(dt), (convention,))[convention]


# ----------------------------------------------------------------------------- geometry

def _arc_profile(points: np.ndarray, prepend_origin: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Polyline vertices and cumulative XY arc length, with zero-length steps collapsed.

    Where consecutive vertices share XY, only the later one is kept: the profile at that arc
    length is defined by the later vertex (e.g. a first waypoint right above the origin).
    """
    if prepend_origin:
        poly = np.empty((len(points) + 1, 3))
        poly[0] = 0.0
        poly[1:] = points
    else:
        poly = points
    delta = poly[1:] - poly[:-1]
    seg = np.hypot(delta[:, 0], delta[:, 1])
    cum = np.empty(len(poly))
    cum[0] = 0.0
    np.cumsum(seg, out=cum[1:])
    if not seg.all():
        keep = np.empty(len(poly), dtype=bool)
        np.greater(seg, 0.0, out=keep[:-1])
        keep[-1] = True
        poly, cum = poly[keep], cum[keep]
    return poly, cum


def _as_points3(points, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        raise ValueError(f'{name} must have shape (N, 3) with N >= 1, got {array.shape}')
    if not np.isfinite(array).all():
        raise ValueError(f'{name} contains non-finite values')
    return array


def densify(points, step: float = 0.25, max_length: Optional[float] = None,
            prepend_origin: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Sample a polyline at XY arc lengths ``s_k = step * k``, k = 0..floor(L / step).

    ``L`` is the XY length (capped at ``max_length`` if given); the ego origin (0, 0, 0) is
    prepended unless ``prepend_origin`` is False. The end point is not added unless it lies on
    the step grid. Positions (x, y, z) are interpolated linearly.

    Returns:
        (samples (K, 3), s (K,)).
    """
    if not step > 0:
        raise ValueError(f'step must be > 0, got {step}')
    poly, cum = _arc_profile(_as_points3(points, 'points'), prepend_origin)
    length = cum[-1] if max_length is None else min(cum[-1], float(max_length))
    s = np.arange(int(math.floor(length / step + _STEP_EPS)) + 1) * step
    samples = np.empty((len(s), 3))
    for axis in range(3):
        samples[:, axis] = np.interp(s, cum, poly[:, axis])
    return samples, s


# ----------------------------------------------------------------------------- S_trav

def _trav_core(poly: np.ndarray, cum: np.ndarray, nt: np.ndarray, origin, resolution: float,
               alpha: float, k: int, thresholds: Tuple[float, ...], lam: float,
               step: float) -> Dict[str, object]:
    """S_trav terms from a collapsed polyline (``_arc_profile``) on a BEV mask."""
    count = int(cum[-1] / step + _STEP_EPS) + 1
    s = np.arange(count, dtype=np.float64)
    s *= step
    xy = np.empty((2, count))
    xy[0] = np.interp(s, cum, poly[:, 0])
    xy[1] = np.interp(s, cum, poly[:, 1])
    delta = xy[:, 1:] - xy[:, :-1]
    sample_len = np.hypot(delta[0], delta[1])
    cell = xy - np.array(origin[:2], dtype=np.float64)[:, None]
    cell /= resolution
    np.floor(cell, out=cell)
    cells = cell.astype(np.int32)
    # Negative cells wrap to huge unsigned values, so one comparison checks both bounds.
    unsigned = cells.view(np.uint32)
    inside = unsigned[0] < nt.shape[0]
    inside &= unsigned[1] < nt.shape[1]
    ins = cells[:, inside]
    n_inside = ins.shape[1]
    if n_inside == 0:
        nan = math.nan
        return dict(s_trav=nan, risk=nan, s_base=nan, r_bad=[nan] * len(thresholds),
                    penalty=nan, num_samples=0, length=0.0, min_clearance=nan)
    inner = clearance_at(nt, ins[0], ins[1], resolution)
    lowest = inner if n_inside <= k else np.partition(inner, k - 1)[:k]
    risk = float(np.exp(-alpha * lowest).mean())
    s_base = min(max(1.0 - risk, 0.0), 1.0)
    clear = np.full(count, np.inf)
    clear[inside] = inner
    pair = inside[:-1] & inside[1:]
    seg_len = sample_len[pair]
    # The smaller end clearance decides whether a segment is bad.
    seg_min = np.minimum(clear[:-1], clear[1:])[pair]
    total = float(seg_len.sum())
    if thresholds and total > 0:
        # Clearances are 0 on non-traversable cells and >= resolution elsewhere, so
        # "c < d or on a non-traversable cell" is "c < max(d, resolution / 2)".
        limits = np.maximum(np.array(thresholds), 0.5 * resolution)[:, None]
        r_bad = ((seg_min < limits) @ seg_len / total).tolist()
    else:
        r_bad = [0.0] * len(thresholds)
    penalty = max(0.0, 1.0 - lam * (sum(r_bad) / len(r_bad))) if r_bad else 1.0
    return dict(s_trav=s_base * penalty, risk=risk, s_base=s_base, r_bad=r_bad,
                penalty=penalty, num_samples=n_inside, length=total,
                min_clearance=float(inner.min()))


def _check_trav_params(resolution: float, k: int, step: float) -> None:
    if k < 1:
        raise ValueError(f'k must be >= 1, got {k}')
    if not resolution > 0:
        raise ValueError(f'resolution must be > 0, got {resolution}')
    if not step > 0:
        raise ValueError(f'sample_step must be > 0, got {step}')


def traversability_terms(waypoints, nontraversable, origin=GRID_ORIGIN,
                         resolution: float = GRID_RESOLUTION, alpha: float = 3.0, k: int = 20,
                         thresholds: Sequence[float] = (0.0, 0.5, 1.0), lam: float = 1.0,
                         sample_step: float = 0.25) -> Dict[str, object]:
    """Every term of S_trav for one path on a BEV non-traversable mask [x, y].

    The path (ego origin prepended) is sampled every ``sample_step`` m of XY arc length; each
    sample reads the cell ``floor((p - origin) / resolution)`` and samples outside the grid
    are ignored. Risk is the mean of exp(-alpha * c) over the ``k`` lowest clearances c;
    S_base = clip(1 - Risk, 0, 1). A segment joins two consecutive samples that are both in
    the grid; it is bad for a threshold d when either end has clearance < d or lies on a
    non-traversable cell; r_bad(d) is the XY length of bad segments over the in-grid length
    (0 when that length is 0). P = max(0, 1 - lam * mean_d r_bad(d)), S_trav = S_base * P.

    Returns a dict with ``s_trav`` (NaN when no sample lies in the grid), ``risk``,
    ``s_base``, ``r_bad`` (one per threshold), ``penalty``, ``num_samples`` (in-grid),
    ``length`` (in-grid XY length, m) and ``min_clearance`` (m).

    Raises:
        ValueError: for k < 1, a non-positive resolution or step, or bad shapes.
    """
    _check_trav_params(resolution, k, sample_step)
    nt = np.asarray(nontraversable, dtype=bool)
    if nt.ndim != 2:
        raise ValueError(f'nontraversable must be a 2-D [x, y] mask, got shape {nt.shape}')
    poly, cum = _arc_profile(_as_points3(waypoints, 'waypoints'), prepend_origin=True)
    return _trav_core(poly, cum, nt, origin, float(resolution), float(alpha), int(k),
                      tuple(float(d) for d in thresholds), float(lam), float(sample_step))


def traversability_compliance(waypoints, occupancy, origin=GRID_ORIGIN,
                              resolution: float = GRID_RESOLUTION, alpha: float = 3.0,
                              k: int = 20, thresholds: Sequence[float] = (0.0, 0.5, 1.0),
                              lam: float = 1.0, empty_label: int = EMPTY_LABEL) -> float:
    """S_trav in [0, 1] (higher is better) of a predicted path on a dense occupancy [x, y, z].

    NaN when no densified sample of the path lies in the grid. See ``traversability_terms``.
    """
    nt = bev_nontraversable(occupancy, empty_label=empty_label)
    return traversability_terms(waypoints, nt, origin=origin, resolution=resolution,
                                alpha=alpha, k=k, thresholds=thresholds, lam=lam)['s_trav']


# ----------------------------------------------------------------------------- S_z

def elevation_terms(z_pred, z_gt, step: float = 0.5, center: bool = False,
                    weights: Sequence[float] = (5.0, 1.0, 10.0)) -> Dict[str, float]:
    """MSE_z, RMSE_z, MSE_dz and S_z of two z profiles sampled at the same arc lengths.

    dz/ds comes from ``numpy.gradient`` with spacing ``step``. All NaN below 2 samples.
    """
    zp = np.asarray(z_pred, dtype=np.float64)
    zg = np.asarray(z_gt, dtype=np.float64)
    if zp.shape != zg.shape or zp.ndim != 1:
        raise ValueError(f'z profiles must be 1-D of equal length, got {zp.shape} and '
                         f'{zg.shape}')
    return _elevation_from_diff(zp - zg, float(step), bool(center), tuple(weights))


def _elevation_from_diff(diff: np.ndarray, step: float, center: bool,
                         weights: Tuple[float, ...]) -> Dict[str, float]:
    n = len(diff)
    if n < 2:
        nan = math.nan
        return dict(mse_z=nan, rmse_z=nan, mse_dz=nan, s_z=nan, num_samples=n)
    if center:
        # Centring both profiles is centring their difference.
        diff = diff - diff.mean()
    mse_z = float(diff @ diff) / n
    # numpy.gradient is linear, so the slope error is the gradient of the height error:
    # central differences inside, one-sided at the ends (numpy.gradient, written out because
    # its generality costs more than the arithmetic, once per frame).
    slope = np.concatenate(([diff[1] - diff[0]], (diff[2:] - diff[:-2]) / 2.0,
                            [diff[-1] - diff[-2]]))
    mse_dz = float(slope @ slope) / (n * step * step)
    rmse_z = math.sqrt(mse_z)
    w1, w2, w3 = weights
    return dict(mse_z=mse_z, rmse_z=rmse_z, mse_dz=mse_dz,
                s_z=w1 * mse_z + w2 * rmse_z + w3 * mse_dz, num_samples=n)


def _z_profiles(poly_p: np.ndarray, cum_p: np.ndarray, poly_g: np.ndarray, cum_g: np.ndarray,
                step: float, max_dist: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    length = min(cum_p[-1], cum_g[-1], max_dist)
    s = np.arange(int(length / step + _STEP_EPS) + 1, dtype=np.float64)
    s *= step
    return s, np.interp(s, cum_p, poly_p[:, 2]), np.interp(s, cum_g, poly_g[:, 2])


def elevation_profiles(pred, gt, step: float = 0.5, max_dist: float = 20.0
                       ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z of both paths (ego origin prepended) at s_k = step*k, k = 0..floor(min(L)/step).

    Returns (s, z_pred, z_gt).
    """
    if not step > 0:
        raise ValueError(f'step must be > 0, got {step}')
    poly_p, cum_p = _arc_profile(_as_points3(pred, 'pred'), prepend_origin=True)
    poly_g, cum_g = _arc_profile(_as_points3(gt, 'gt'), prepend_origin=True)
    return _z_profiles(poly_p, cum_p, poly_g, cum_g, float(step), float(max_dist))


def elevation_consistency(pred, gt, step: float = 0.5, max_dist: float = 20.0,
                          center: bool = False,
                          weights: Sequence[float] = (5.0, 1.0, 10.0)) -> float:
    """S_z = w1*MSE_z + w2*RMSE_z + w3*MSE_dz (lower is better); NaN below 2 samples.

    Both paths get the ego origin (0, 0, 0) prepended and are sampled by XY arc length at
    s_k = step * k up to min(L_pred, L_gt, max_dist); z is interpolated linearly, optionally
    mean-centred, and dz/ds is taken as ``numpy.gradient`` over the samples.
    """
    _, zp, zg = elevation_profiles(pred, gt, step=step, max_dist=max_dist)
    return _elevation_from_diff(zp - zg, float(step), bool(center), tuple(weights))['s_z']


# ----------------------------------------------------------------------------- GT targets

def resample_by_index(points, n: int) -> np.ndarray:
    """``n`` points of a polyline evenly spaced by index, first and last included.

    The paper's ``local_path`` target: indices ``round(i * (M - 1) / (n - 1))`` (half to
    even). A polyline with at most ``n`` points is returned unchanged.

    Raises:
        ValueError: for n < 1 or an empty or badly shaped polyline.
    """
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or len(array) == 0:
        raise ValueError(f'points must have shape (M, D) with M >= 1, got {array.shape}')
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n}')
    if len(array) <= n:
        return array.copy()
    if n == 1:
        return array[:1].copy()
    index = np.rint(np.arange(n) * (len(array) - 1) / (n - 1)).astype(np.int64)
    return array[index]


# ----------------------------------------------------------------------------- dataset

def _mean(values: List[float]) -> float:
    return float(np.mean(values)) if values else math.nan


class MetricsAccumulator:
    """Dataset-level metrics over many frames.

    ``add(pred, gt, occupancy=None, ...)`` per frame (``pred`` None = no parseable
    trajectory), then ``result()``. L2 per horizon is the mean over frames where that horizon
    is defined; ``avg`` is the mean of the three horizon means. ``failure_rate`` counts frames
    that failed to parse or whose final waypoint (of the common prefix) is farther than
    ``failure_threshold`` m from the ground truth. S_trav and S_z are means over the frames
    where they are defined, with the undefined ones counted.
    """

    def __init__(self, dt: float = 0.5, conventions: Iterable[str] = L2_CONVENTIONS,
                 failure_threshold: float = DEFAULT_FAILURE_THRESHOLD_M,
                 origin=GRID_ORIGIN, resolution: float = GRID_RESOLUTION, alpha: float = 3.0,
                 k: int = 20, thresholds: Sequence[float] = (0.0, 0.5, 1.0),
                 lam: float = 1.0, empty_label: int = EMPTY_LABEL,
                 elev_step: float = 0.5, elev_max_dist: float = 20.0,
                 elev_center: bool = False,
                 elev_weights: Sequence[float] = (5.0, 1.0, 10.0),
                 keep_frames: bool = False):
        self.conventions = tuple(conventions)
        for convention in self.conventions:
            _check_convention(convention)
        if not dt > 0:
            raise ValueError(f'dt must be > 0, got {dt}')
        self.dt = float(dt)
        self.failure_threshold = float(failure_threshold)
        self.trav = dict(origin=tuple(float(v) for v in origin), resolution=float(resolution),
                         alpha=float(alpha), k=int(k),
                         thresholds=tuple(float(d) for d in thresholds), lam=float(lam))
        _check_trav_params(self.trav['resolution'], self.trav['k'], TRAV_DEFAULTS['sample_step'])
        self._trav_args = (self.trav['resolution'], self.trav['alpha'], self.trav['k'],
                           self.trav['thresholds'], self.trav['lam'], TRAV_DEFAULTS['sample_step'])
        self.empty_label = int(empty_label)
        self.elev = dict(step=float(elev_step), max_dist=float(elev_max_dist),
                         center=bool(elev_center),
                         weights=tuple(float(w) for w in elev_weights))
        self.keep_frames = keep_frames
        self.frames: List[Dict[str, object]] = []
        self.num_frames = 0
        self.num_parse_failures = 0
        self.num_distance_failures = 0
        self._l2 = {c: {h: [] for h in ('1s', '2s', '3s')} for c in self.conventions}
        self._final: List[float] = []
        self._s_trav: List[float] = []
        self.num_s_trav_undefined = 0
        self.num_without_occupancy = 0
        self._s_z: List[float] = []
        self.num_s_z_undefined = 0

    def add(self, pred, gt, occupancy=None, nontraversable=None, gt_profile=None,
            key: Optional[str] = None) -> Dict[str, object]:
        """Score one frame; returns its per-frame metrics.

        Args:
            pred: (N, 3) predicted waypoints, or None when the answer had no trajectory.
            gt: (M, 3) ground-truth waypoints of the same time indices.
            occupancy: dense occupancy [x, y, z] of the frame (or give ``nontraversable``,
                a precomputed BEV mask); without either S_trav is not computed.
            gt_profile: the ground-truth polyline for S_z (default ``gt``), e.g. the full
                ``local_path`` when ``gt`` is its resampled target.
        """
        self.num_frames += 1
        frame: Dict[str, object] = {'key': key, 'parsed': pred is not None}
        if pred is None:
            self.num_parse_failures += 1
            frame['failure'] = True
            if self.keep_frames:
                self.frames.append(frame)
            return frame
        pred = _as_points3(pred, 'pred')
        gt = _as_points3(gt, 'gt')
        n = min(len(pred), len(gt))
        errors = np.hypot(pred[:n, 0] - gt[:n, 0], pred[:n, 1] - gt[:n, 1])
        for convention, values in _l2_values(errors, self.dt, self.conventions).items():
            frame[f'l2_{convention}'] = values
            store = self._l2[convention]
            for horizon in ('1s', '2s', '3s'):
                value = values[horizon]
                if value == value:  # not NaN
                    store[horizon].append(value)
        final = float(errors[-1])
        self._final.append(final)
        failed = final > self.failure_threshold
        self.num_distance_failures += failed
        frame['final_l2'] = final
        frame['failure'] = bool(failed)

        # The predicted polyline serves both S_trav and S_z.
        poly_p, cum_p = _arc_profile(pred, prepend_origin=True)
        if nontraversable is None and occupancy is not None:
            nontraversable = bev_nontraversable(occupancy, empty_label=self.empty_label)
        if nontraversable is None:
            self.num_without_occupancy += 1
            frame['s_trav'] = None
        else:
            nt = np.asarray(nontraversable, dtype=bool)
            if nt.ndim != 2:
                raise ValueError(f'nontraversable must be a 2-D [x, y] mask, got {nt.shape}')
            s_trav = _trav_core(poly_p, cum_p, nt, self.trav['origin'], *self._trav_args)
            s_trav = s_trav['s_trav']
            frame['s_trav'] = s_trav
            if s_trav == s_trav:
                self._s_trav.append(s_trav)
            else:
                self.num_s_trav_undefined += 1

        profile = gt if gt_profile is None else _as_points3(gt_profile, 'gt_profile')
        poly_g, cum_g = _arc_profile(profile, prepend_origin=True)
        _, zp, zg = _z_profiles(poly_p, cum_p, poly_g, cum_g, self.elev['step'],
                                self.elev['max_dist'])
        s_z = _elevation_from_diff(zp - zg, self.elev['step'], self.elev['center'],
                                   self.elev['weights'])['s_z']
        frame['s_z'] = s_z
        if s_z == s_z:
            self._s_z.append(s_z)
        else:
            self.num_s_z_undefined += 1
        if self.keep_frames:
            self.frames.append(frame)
        return frame

    def result(self) -> Dict[str, object]:
        """The summary: rates, L2 per convention, S_trav, S_z, counts and parameters."""
        n = self.num_frames
        parsed = n - self.num_parse_failures
        l2 = {}
        for convention, store in self._l2.items():
            entry = {h: _mean(v) for h, v in store.items()}
            entry['avg'] = sum(entry[h] for h in ('1s', '2s', '3s')) / 3.0
            entry['counts'] = {h: len(v) for h, v in store.items()}
            l2[convention] = entry
        failures = self.num_parse_failures + self.num_distance_failures
        return {
            'num_frames': n,
            'num_parsed': parsed,
            'num_parse_failures': self.num_parse_failures,
            'parse_failure_rate': self.num_parse_failures / n if n else math.nan,
            'num_failures': failures,
            'failure_rate': failures / n if n else math.nan,
            'final_l2_mean': _mean(self._final),
            'l2': l2,
            's_trav': {'mean': _mean(self._s_trav), 'num_defined': len(self._s_trav),
                       'num_undefined': self.num_s_trav_undefined,
                       'num_without_occupancy': self.num_without_occupancy},
            's_z': {'mean': _mean(self._s_z), 'num_defined': len(self._s_z),
                    'num_undefined': self.num_s_z_undefined},
            'parameters': {
                'l2': {'dt': self.dt, 'conventions': list(self.conventions),
                       'default_convention': 'window', 'horizons_s': list(HORIZONS_S),
                       'waypoint_time': '(i + 1) * dt', 'compared': 'common prefix, XY'},
                'failure': {'threshold_m': self.failure_threshold,
                            'rule': 'no parseable trajectory, or final-waypoint XY L2 > '
                                    'threshold'},
                's_trav': {**{k: (list(v) if isinstance(v, tuple) else v)
                              for k, v in self.trav.items()},
                           'empty_label': self.empty_label,
                           'non_traversable_labels': list(NON_TRAVERSABLE_LABELS),
                           'sample_step': TRAV_DEFAULTS['sample_step']},
                's_z': {k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in self.elev.items()},
            },
        }


def aggregate(frames: Iterable[Tuple], **params) -> Dict[str, object]:
    """``MetricsAccumulator(**params)`` over ``(pred, gt[, occupancy])`` tuples; its result."""
    acc = MetricsAccumulator(**params)
    for item in frames:
        acc.add(*item)
    return acc.result()


def to_jsonable(value):
    """Replace NaN/inf by None and tuples/arrays by lists, recursively, for strict JSON."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def from_jsonable(value):
    """metrics.json back to numbers: None (a NaN or inf written as null) becomes NaN."""
    if isinstance(value, dict):
        return {k: from_jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [from_jsonable(v) for v in value]
    return math.nan if value is None else value
