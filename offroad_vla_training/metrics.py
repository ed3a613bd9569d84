"""Planar and terrain-aware trajectory metrics (numpy/scipy only), as DESIGN.md section 5.

All trajectories are in the model frame (x right, y forward, z up, metres), waypoint ``i``
at time ``(i + 1) * dt``. Occupancy grids are dense label arrays indexed ``[x, y, z]`` with
``empty_label`` marking empty voxels; ``load_occupancy`` / ``occupancy_from_array`` also read
the sparse ``(N, 4)`` voxel-index + label form.

- ``planar_l2``: XY L2 at 1/2/3 s under the ``window``, ``cumulative`` or ``point`` convention.
- ``traversability_compliance`` (S_trav, higher is better) from the lowest-voxel BEV labels,
  the clearance of path samples to non-traversable cells, the K lowest clearances (Risk) and
  the length fraction of bad segments (r_bad).
- ``elevation_consistency`` (S_z, lower is better) on z profiles sampled by XY arc length.
- ``MetricsAccumulator``: the dataset-level summary with counts and every parameter used.

Clearances are exact (the Euclidean distance transform read at the sample cells) but are
computed only where the path samples lie: a 1-D nearest-obstacle pass along y for every column,
then, per sampled cell, the minimum over columns of ``dx^2 + dy^2``. This is the separable
form of the exact EDT evaluated at the query cells only, so it equals
``scipy.ndimage.distance_transform_edt`` there without transforming the whole grid.
"""
from __future__ import annotations

import math
import os
from functools import lru_cache
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

HORIZONS_S = (1, 2, 3)
L2_CONVENTIONS = ('window', 'cumulative', 'point')
DEFAULT_FAILURE_THRESHOLD_M = 2.0

# ORAD-3D occupancy grid (DESIGN.md section 4).
GRID_SHAPE = (100, 100, 16)
GRID_ORIGIN = (-25.0, 5.7, -3.0)
GRID_RESOLUTION = 0.5
EMPTY_LABEL = 255
LABEL_NAMES = ('road', 'safe-road', 'car', 'people', 'water', 'snow', 'grass-on-road', 'rock')
# car, people, water, snow, rock
NON_TRAVERSABLE_LABELS = (2, 3, 4, 5, 7)

TRAV_DEFAULTS = dict(origin=GRID_ORIGIN, resolution=GRID_RESOLUTION, alpha=3.0, k=20,
                     thresholds=(0.0, 0.5, 1.0), lam=1.0, empty_label=EMPTY_LABEL,
                     sample_step=0.25, non_traversable_labels=NON_TRAVERSABLE_LABELS)
ELEV_DEFAULTS = dict(step=0.5, max_dist=20.0, center=False, weights=(5.0, 1.0, 10.0))

# Added before flooring sample counts so that an arc length that is a multiple of the step up
# to rounding (e.g. 2.0 / 0.25) keeps its end sample.
_STEP_EPS = 1e-9


# ----------------------------------------------------------------------------- planar L2

@lru_cache(maxsize=256)
def _horizon_masks(n: int, dt: float, convention: str) -> Tuple[np.ndarray, ...]:
    times = (np.arange(n) + 1) * dt
    eps = 1e-9 * max(dt, 1.0)
    masks = []
    for horizon in HORIZONS_S:
        if convention == 'window':
            mask = (times > horizon - 1 + eps) & (times <= horizon + eps)
        elif convention == 'cumulative':
            mask = times <= horizon + eps
        else:
            mask = np.abs(times - horizon) <= eps
        mask.setflags(write=False)
        masks.append(mask)
    return tuple(masks)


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


def _l2_from_errors(errors: np.ndarray, dt: float, convention: str) -> Dict[str, float]:
    out = {}
    total = 0.0
    for horizon, mask in zip(HORIZONS_S, _horizon_masks(len(errors), float(dt), convention)):
        value = float(errors[mask].mean()) if mask.any() else math.nan
        out[f'{horizon}s'] = value
        total += value
    out['avg'] = total / len(HORIZONS_S)  # NaN when any horizon is undefined
    return out


def planar_l2(pred, gt, dt: float = 0.5, convention: str = 'window') -> Dict[str, float]:
    """XY L2 (m) at 1, 2 and 3 s and their mean ``avg``.

    Waypoint ``i`` is at time ``(i + 1) * dt``; only the common prefix of ``pred`` and ``gt``
    is compared. ``window``: mean over waypoints with time in (T-1, T]; ``cumulative``: mean
    over time <= T; ``point``: the waypoint at exactly T. A horizon without waypoints is NaN,
    and so is ``avg`` then.

    Raises:
        ValueError: for an unknown convention, a non-positive dt or a badly shaped array.
    """
    _check_convention(convention)
    if not dt > 0:
        raise ValueError(f'dt must be > 0, got {dt}')
    return _l2_from_errors(pointwise_l2(pred, gt), dt, convention)


def final_l2(pred, gt) -> float:
    """XY L2 of the last waypoint of the common prefix (NaN when either is empty)."""
    errors = pointwise_l2(pred, gt)
    return float(errors[-1]) if len(errors) else math.nan


# ----------------------------------------------------------------------------- geometry

def _arc_profile(points: np.ndarray, prepend_origin: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Polyline vertices and cumulative XY arc length, with zero-length steps collapsed.

    Where consecutive vertices share XY, only the later one is kept: the profile at that arc
    length is defined by the later vertex (e.g. a first waypoint right above the origin).
    """
    if prepend_origin:
        poly = np.empty((len(points) + 1, 3))
        poly[0] = 0.0
        poly[1:] = points[:, :3]
    else:
        poly = points[:, :3]
    seg = np.hypot(np.diff(poly[:, 0]), np.diff(poly[:, 1]))
    cum = np.empty(len(poly))
    cum[0] = 0.0
    np.cumsum(seg, out=cum[1:])
    if not np.all(seg > 0):
        keep = np.empty(len(poly), dtype=bool)
        keep[:-1] = seg > 0
        keep[-1] = True
        poly, cum = poly[keep], cum[keep]
    return poly, cum


def _as_points3(points, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        raise ValueError(f'{name} must have shape (N, 3) with N >= 1, got {array.shape}')
    if not np.all(np.isfinite(array)):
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


# ----------------------------------------------------------------------------- occupancy

def occupancy_from_array(array, shape: Sequence[int] = GRID_SHAPE,
                         empty_label: int = EMPTY_LABEL) -> np.ndarray:
    """A dense label grid [x, y, z] from a dense array or an (N, 4) ``ix, iy, iz, label`` list.

    The result is uint8 when every label fits (the ORAD-3D case), else int64.

    Raises:
        ValueError: for another shape, non-integer or negative labels, or voxel indices
            outside ``shape``.
    """
    arr = np.asarray(array)
    if arr.ndim == 3:
        dense = arr
    elif arr.ndim == 2 and arr.shape[1] == 4:
        if arr.dtype.kind == 'f':
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ValueError('occupancy (N, 4) entries must be integers')
        elif arr.dtype.kind not in 'iub':
            raise ValueError(f'occupancy (N, 4) must be numeric, got dtype {arr.dtype}')
        idx = arr[:, :3].astype(np.int64)
        labels = arr[:, 3].astype(np.int64)
        shape = tuple(int(v) for v in shape)
        if len(shape) != 3:
            raise ValueError(f'shape must have 3 entries, got {shape}')
        bad = np.any((idx < 0) | (idx >= np.asarray(shape)), axis=1)
        if np.any(bad):
            first = idx[np.argmax(bad)].tolist()
            raise ValueError(f'occupancy voxel index {first} is outside the grid {shape} '
                             f'({int(bad.sum())} such rows)')
        fits = labels.size == 0 or (labels.min() >= 0 and labels.max() <= 255)
        dtype = np.uint8 if fits and 0 <= empty_label <= 255 else np.int64
        dense = np.full(shape, empty_label, dtype=dtype)
        dense[idx[:, 0], idx[:, 1], idx[:, 2]] = labels
    else:
        raise ValueError('occupancy must be a dense [x, y, z] grid or an (N, 4) array of voxel '
                         f'index + label, got shape {arr.shape}')
    if dense.dtype.kind not in 'iu':
        if dense.dtype.kind == 'f' and np.all(np.isfinite(dense)) and \
                np.all(dense == np.round(dense)):
            dense = dense.astype(np.int64)
        else:
            raise ValueError(f'occupancy labels must be integers, got dtype {dense.dtype}')
    if dense.dtype != np.uint8 and dense.size and dense.min() >= 0 and dense.max() <= 255 \
            and 0 <= empty_label <= 255:
        dense = dense.astype(np.uint8)
    return dense


_NPZ_KEYS = ('occupancy', 'occ', 'semantics', 'labels', 'voxels', 'arr_0')


def load_occupancy(path, shape: Sequence[int] = GRID_SHAPE,
                   empty_label: int = EMPTY_LABEL) -> np.ndarray:
    """Read an occupancy file (``.npy`` or ``.npz``; dense or (N, 4)) into a dense grid.

    For ``.npz`` the first of the keys ``occupancy, occ, semantics, labels, voxels, arr_0``
    that exists is used, else the only array in the file.

    Raises:
        ValueError: for an unknown suffix, an ambiguous ``.npz`` or bad content.
    """
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix == '.npy':
        array = np.load(path, allow_pickle=False)
    elif suffix == '.npz':
        with np.load(path, allow_pickle=False) as data:
            key = next((k for k in _NPZ_KEYS if k in data.files), None)
            if key is None:
                if len(data.files) != 1:
                    raise ValueError(f'{path}: cannot tell which array is the occupancy among '
                                     f'{data.files}')
                key = data.files[0]
            array = data[key]
    else:
        raise ValueError(f'{path}: occupancy must be .npy or .npz, got suffix {suffix!r}')
    try:
        return occupancy_from_array(array, shape=shape, empty_label=empty_label)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from None


def _label_runs(labels: Sequence[int]) -> Tuple[Tuple[int, int], ...]:
    """Sorted labels as inclusive runs of consecutive values: (2, 3, 4, 5, 7) -> (2, 5), (7, 7)."""
    runs: List[List[int]] = []
    for value in sorted(set(int(v) for v in labels)):
        if runs and value == runs[-1][1] + 1:
            runs[-1][1] = value
        else:
            runs.append([value, value])
    return tuple((lo, hi) for lo, hi in runs)


def _bev_reference(occupancy: np.ndarray, empty_label: int,
                   labels: Sequence[int]) -> np.ndarray:
    occupied = occupancy != empty_label
    lowest = occupied.argmax(axis=2)
    label = np.take_along_axis(occupancy, lowest[..., None], axis=2)[..., 0]
    return np.isin(label, list(labels)) & occupied.any(axis=2)


def bev_nontraversable(occupancy, empty_label: int = EMPTY_LABEL,
                       non_traversable_labels: Sequence[int] = NON_TRAVERSABLE_LABELS
                       ) -> np.ndarray:
    """BEV mask [x, y]: True where the lowest occupied voxel of the column is non-traversable.

    Columns without any occupied voxel are traversable.

    Raises:
        ValueError: if ``occupancy`` is not a 3-D array.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 3:
        raise ValueError(f'occupancy must be a dense [x, y, z] grid, got shape {occ.shape}')
    nx, ny, nz = occ.shape
    runs = _label_runs(non_traversable_labels)
    if (occ.dtype != np.uint8 or nz != 16 or not 0 <= empty_label <= 255 or not runs
            or runs[0][0] < 0 or runs[-1][1] > 255):
        return _bev_reference(occ, empty_label, [v for lo, hi in runs
                                                 for v in range(lo, hi + 1)])
    # Fast path for uint8 grids 16 voxels high: one uint16 bit mask per column for "occupied"
    # and one for "non-traversable label"; the column is non-traversable when the lowest
    # occupied bit is also set in the label mask.
    flat = np.ascontiguousarray(occ).reshape(-1)
    bad = None
    for lo, hi in runs:
        # uint8 wrap-around turns lo <= v <= hi into one comparison.
        hit = (flat - np.uint8(lo)) <= np.uint8(hi - lo)
        bad = hit if bad is None else np.logical_or(bad, hit, out=bad)
    occupied = np.packbits(flat != empty_label, bitorder='little').view('<u2')
    bad_bits = np.packbits(bad, bitorder='little').view('<u2')
    lowest = occupied & (~occupied + np.uint16(1))
    return (bad_bits & lowest).astype(bool).reshape(nx, ny)


# ----------------------------------------------------------------------------- clearance

def clearance_map(nontraversable, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Full clearance map (m): the EDT of the traversable mask times the resolution.

    0 on non-traversable cells; +inf everywhere when the grid has no non-traversable cell.
    (The whole-grid transform; ``clearance_at`` gives the same values at chosen cells only.)
    """
    from scipy import ndimage

    nt = np.asarray(nontraversable, dtype=bool)
    if not nt.any():
        return np.full(nt.shape, np.inf)
    return ndimage.distance_transform_edt(~nt) * resolution


def _column_distance(nt: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """For each column x and each query row, |dy| to the nearest non-traversable cell in x.

    Columns without one get a distance larger than any real one in the grid.
    """
    nx, ny = nt.shape
    big = np.int32(2 * (nx + ny) + 4)
    index = np.arange(ny, dtype=np.int32)
    prev = np.where(nt, index, -big)
    np.maximum.accumulate(prev, axis=1, out=prev)
    nxt = np.where(nt[:, ::-1], index[::-1], ny + big)
    np.minimum.accumulate(nxt, axis=1, out=nxt)
    return np.minimum(rows - prev[:, rows], nxt[:, ny - 1 - rows] - rows)


def clearance_at(nontraversable, ix, iy, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Exact clearance (m) at the cells (ix, iy) of a BEV non-traversable mask.

    Equals ``clearance_map(nontraversable, resolution)[ix, iy]`` (+inf when there is no
    non-traversable cell at all) but only evaluates the queried cells: the separable form of
    the Euclidean distance transform, min over columns x' of (x - x')^2 + dy(x', y)^2.

    Raises:
        IndexError: if a queried cell is outside the mask.
    """
    nt = np.asarray(nontraversable, dtype=bool)
    ix = np.asarray(ix, dtype=np.int32).reshape(-1)
    iy = np.asarray(iy, dtype=np.int32).reshape(-1)
    if ix.size == 0:
        return np.empty(0)
    nx, ny = nt.shape
    if ix.min() < 0 or ix.max() >= nx or iy.min() < 0 or iy.max() >= ny:
        raise IndexError(f'queried cells must lie in the {nt.shape} grid')
    return _clearance_cells(nt, ix, iy, resolution)


def _clearance_cells(nt: np.ndarray, ix: np.ndarray, iy: np.ndarray,
                     resolution: float) -> np.ndarray:
    if not nt.any():
        return np.full(ix.shape, np.inf)
    nx, ny = nt.shape
    # Consecutive path samples often share a cell: evaluate each run of equal cells once.
    starts = np.empty(ix.size, dtype=bool)
    starts[0] = True
    np.not_equal(ix[1:], ix[:-1], out=starts[1:])
    starts[1:] |= iy[1:] != iy[:-1]
    uix, uiy = ix[starts], iy[starts]
    dy = _column_distance(nt, uiy)
    dx = _column_index(nx)[:, None] - uix
    dx *= dx
    dy *= dy
    dx += dy
    clear = np.sqrt(dx.min(axis=0).astype(np.float64))
    clear *= resolution
    return clear[np.cumsum(starts) - 1]


@lru_cache(maxsize=8)
def _column_index(n: int) -> np.ndarray:
    index = np.arange(n, dtype=np.int32)
    index.setflags(write=False)
    return index


# ----------------------------------------------------------------------------- S_trav

def _trav_samples(waypoints, origin, resolution: float, shape: Tuple[int, int], step: float):
    """Path samples every ``step`` m of XY arc length: positions, cells, in-grid flags."""
    poly, cum = _arc_profile(_as_points3(waypoints, 'waypoints'), prepend_origin=True)
    s = np.arange(int(math.floor(cum[-1] / step + _STEP_EPS)) + 1) * step
    x = np.interp(s, cum, poly[:, 0])
    y = np.interp(s, cum, poly[:, 1])
    ix = np.floor((x - origin[0]) / resolution).astype(np.int32)
    iy = np.floor((y - origin[1]) / resolution).astype(np.int32)
    # Negative cells wrap to huge unsigned values, so one comparison checks both bounds.
    inside = ix.view(np.uint32) < shape[0]
    inside &= iy.view(np.uint32) < shape[1]
    return x, y, ix, iy, inside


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
    if k < 1:
        raise ValueError(f'k must be >= 1, got {k}')
    if not resolution > 0:
        raise ValueError(f'resolution must be > 0, got {resolution}')
    if not sample_step > 0:
        raise ValueError(f'sample_step must be > 0, got {sample_step}')
    nt = np.asarray(nontraversable, dtype=bool)
    if nt.ndim != 2:
        raise ValueError(f'nontraversable must be a 2-D [x, y] mask, got shape {nt.shape}')
    x, y, ix, iy, inside = _trav_samples(waypoints, origin, resolution, nt.shape, sample_step)
    thresholds = tuple(float(d) for d in thresholds)
    inner = _clearance_cells(nt, ix[inside], iy[inside], resolution) if inside.any() else None
    if inner is None:
        nan = math.nan
        return dict(s_trav=nan, risk=nan, s_base=nan, r_bad=[nan] * len(thresholds),
                    penalty=nan, num_samples=0, length=0.0, min_clearance=nan)
    n_inside = len(inner)
    lowest = inner if n_inside <= k else np.partition(inner, k - 1)[:k]
    risk = float(np.exp(-alpha * lowest).mean())
    s_base = min(max(1.0 - risk, 0.0), 1.0)
    clear = np.full(len(x), np.inf)
    clear[inside] = inner
    pair = inside[:-1] & inside[1:]
    seg_len = np.hypot(np.diff(x), np.diff(y))[pair]
    # The smaller end clearance decides whether a segment is bad.
    seg_min = np.minimum(clear[:-1], clear[1:])[pair]
    total = float(seg_len.sum())
    r_bad = []
    for d in thresholds:
        # Clearance is exactly 0 on non-traversable cells and only there.
        bad = seg_min < d if d > 0 else seg_min == 0.0
        r_bad.append(float(seg_len[bad].sum()) / total if total > 0 else 0.0)
    penalty = max(0.0, 1.0 - lam * (sum(r_bad) / len(r_bad))) if r_bad else 1.0
    return dict(s_trav=s_base * penalty, risk=risk, s_base=s_base, r_bad=r_bad,
                penalty=penalty, num_samples=n_inside, length=total,
                min_clearance=float(inner.min()))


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
    if len(zp) < 2:
        nan = math.nan
        return dict(mse_z=nan, rmse_z=nan, mse_dz=nan, s_z=nan, num_samples=len(zp))
    if center:
        zp = zp - zp.mean()
        zg = zg - zg.mean()
    diff = zp - zg
    mse_z = float(np.dot(diff, diff)) / len(diff)
    # numpy.gradient is linear, so the slope error is the gradient of the height error;
    # written out (central differences inside, one-sided at the ends, as numpy.gradient with
    # edge_order=1) because it is called once per frame.
    slope_diff = np.empty_like(diff)
    slope_diff[1:-1] = (diff[2:] - diff[:-2]) / (2.0 * step)
    slope_diff[0] = (diff[1] - diff[0]) / step
    slope_diff[-1] = (diff[-1] - diff[-2]) / step
    mse_dz = float(np.dot(slope_diff, slope_diff)) / len(diff)
    rmse_z = math.sqrt(mse_z)
    w1, w2, w3 = weights
    return dict(mse_z=mse_z, rmse_z=rmse_z, mse_dz=mse_dz,
                s_z=w1 * mse_z + w2 * rmse_z + w3 * mse_dz, num_samples=len(diff))


def elevation_profiles(pred, gt, step: float = 0.5, max_dist: float = 20.0
                       ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z of both paths (ego origin prepended) at s_k = step*k, k = 0..floor(min(L)/step)."""
    if not step > 0:
        raise ValueError(f'step must be > 0, got {step}')
    poly_p, cum_p = _arc_profile(_as_points3(pred, 'pred'), prepend_origin=True)
    poly_g, cum_g = _arc_profile(_as_points3(gt, 'gt'), prepend_origin=True)
    length = min(cum_p[-1], cum_g[-1], float(max_dist))
    s = np.arange(int(math.floor(length / step + _STEP_EPS)) + 1) * step
    return s, np.interp(s, cum_p, poly_p[:, 2]), np.interp(s, cum_g, poly_g[:, 2])


def elevation_consistency(pred, gt, step: float = 0.5, max_dist: float = 20.0,
                          center: bool = False,
                          weights: Sequence[float] = (5.0, 1.0, 10.0)) -> float:
    """S_z = w1*MSE_z + w2*RMSE_z + w3*MSE_dz (lower is better); NaN below 2 samples."""
    _, zp, zg = elevation_profiles(pred, gt, step=step, max_dist=max_dist)
    return elevation_terms(zp, zg, step=step, center=center, weights=weights)['s_z']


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
        errors = pointwise_l2(pred, gt)
        for convention in self.conventions:
            values = _l2_from_errors(errors, self.dt, convention)
            frame[f'l2_{convention}'] = values
            store = self._l2[convention]
            for horizon in ('1s', '2s', '3s'):
                if not math.isnan(values[horizon]):
                    store[horizon].append(values[horizon])
        final = float(errors[-1])
        self._final.append(final)
        failed = final > self.failure_threshold
        self.num_distance_failures += failed
        frame['final_l2'] = final
        frame['failure'] = bool(failed)

        if nontraversable is None and occupancy is not None:
            nontraversable = bev_nontraversable(occupancy, empty_label=self.empty_label)
        if nontraversable is None:
            self.num_without_occupancy += 1
            frame['s_trav'] = None
        else:
            s_trav = traversability_terms(pred, nontraversable, **self.trav)['s_trav']
            frame['s_trav'] = s_trav
            if math.isnan(s_trav):
                self.num_s_trav_undefined += 1
            else:
                self._s_trav.append(s_trav)

        profile = gt if gt_profile is None else _as_points3(gt_profile, 'gt_profile')
        _, zp, zg = elevation_profiles(pred, profile, step=self.elev['step'],
                                       max_dist=self.elev['max_dist'])
        s_z = elevation_terms(zp, zg, step=self.elev['step'], center=self.elev['center'],
                              weights=self.elev['weights'])['s_z']
        frame['s_z'] = s_z
        if math.isnan(s_z):
            self.num_s_z_undefined += 1
        else:
            self._s_z.append(s_z)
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
