"""The ORAD-3D occupancy grid (DESIGN.md section 4): reading it, and what the planner can drive on.

A grid is a dense label array indexed ``[x, y, z]`` (``GRID_SHAPE`` voxels of ``GRID_RESOLUTION``
m from ``GRID_ORIGIN`` in the vehicle frame, ``EMPTY_LABEL`` for empty voxels); files hold it
dense or as ``(N, 4)`` voxel index + label rows. Seen from above (BEV), a column is
non-traversable when its lowest occupied voxel is a car, people, water, snow or rock; a cell's
clearance is its distance to the nearest non-traversable cell. The language refinement reads
obstacles from it, the metrics score paths on it.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

GRID_SHAPE = (100, 100, 16)
GRID_ORIGIN = (-25.0, 5.7, -3.0)
GRID_RESOLUTION = 0.5
EMPTY_LABEL = 255
LABEL_NAMES = ('road', 'safe-road', 'car', 'people', 'water', 'snow', 'grass-on-road', 'rock')
# car, people, water, snow, rock
NON_TRAVERSABLE_LABELS = (2, 3, 4, 5, 7)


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
        # Mapped, not read: a caller that needs a few rows of the grid reads only those.
        array = np.load(path, mmap_mode='r', allow_pickle=False)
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


def bev_nontraversable(occupancy, empty_label: int = EMPTY_LABEL,
                       non_traversable_labels: Sequence[int] = NON_TRAVERSABLE_LABELS
                       ) -> np.ndarray:
    """BEV mask [x, y]: True where the lowest occupied voxel of the column is non-traversable.

    Columns without any occupied voxel are traversable. Each column becomes two bit masks over
    its voxels (occupied; non-traversable label), one integer per column: the lowest set bit of
    the first is the lowest occupied voxel, and the column is non-traversable when that bit is
    set in the second too. Whole-grid array operations, no per-column loop: this runs once per
    evaluated frame.

    Raises:
        ValueError: if ``occupancy`` is not a 3-D array or more than 64 voxels high.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 3:
        raise ValueError(f'occupancy must be a dense [x, y, z] grid, got shape {occ.shape}')
    if occ.shape[2] > 64:
        raise ValueError(f'occupancy grids up to 64 voxels high are supported, got {occ.shape}')
    bad = np.zeros(occ.shape, dtype=bool)
    for label in non_traversable_labels:
        bad |= occ == label
    occupied = _column_bits(occ != empty_label)
    lowest = occupied & (~occupied + np.array(1, dtype=occupied.dtype))
    return (_column_bits(bad) & lowest) != 0


def _column_bits(mask: np.ndarray) -> np.ndarray:
    """(nx, ny) unsigned integers whose bit z is ``mask[x, y, z]`` (at most 64 voxels high)."""
    nx, ny, nz = mask.shape
    width = next(w for w in (8, 16, 32, 64) if w >= nz)
    if width != nz:
        padded = np.zeros((nx, ny, width), dtype=bool)
        padded[..., :nz] = mask
        mask = padded
    bits = np.packbits(np.ascontiguousarray(mask).reshape(-1), bitorder='little')
    return bits.view(f'<u{width // 8}').reshape(nx, ny)


def clearance_at(nontraversable, ix, iy, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Clearance (m) at the cells (ix, iy) of a BEV non-traversable mask: the Euclidean
    distance from the cell to the nearest non-traversable cell, times the resolution (0 on
    one; +inf when the mask has none).

    The distance transform in its separable form, evaluated at the asked cells only (a path
    samples about a hundred of the grid's cells): along y, the distance dy(x') from each
    asked row to the nearest non-traversable cell of every column x'; then the minimum over
    columns of (x - x')^2 + dy(x')^2. Exact: integer squared distances, one square root.

    Raises:
        IndexError: if an asked cell is outside the mask.
    """
    nt = np.asarray(nontraversable, dtype=bool)
    ix = np.asarray(ix, dtype=np.int64).reshape(-1)
    iy = np.asarray(iy, dtype=np.int64).reshape(-1)
    nx, ny = nt.shape
    if ix.size and (ix.min() < 0 or ix.max() >= nx or iy.min() < 0 or iy.max() >= ny):
        raise IndexError(f'asked cells must lie in the {nt.shape} grid')
    if not nt.any():
        return np.full(ix.shape, np.inf)
    # Consecutive samples of a path often share a cell: each run of one cell once.
    code = ix * ny + iy
    starts = np.empty(code.size, dtype=bool)
    starts[:1] = True
    np.not_equal(code[1:], code[:-1], out=starts[1:])
    cx, cy = ix[starts], iy[starts]
    rows = np.arange(ny)
    far = 2 * (nx + ny)  # farther than any cell: columns without a non-traversable cell
    before = np.maximum.accumulate(np.where(nt, rows, -far), axis=1)[:, cy]
    after = np.minimum.accumulate(np.where(nt, rows, ny + far)[:, ::-1], axis=1)[:, ::-1][:, cy]
    dy = np.minimum(cy - before, after - cy)  # (nx, cells)
    d2 = ((np.arange(nx)[:, None] - cx) ** 2 + dy ** 2).min(axis=0)
    return (np.sqrt(d2.astype(np.float64)) * resolution)[np.cumsum(starts) - 1]
