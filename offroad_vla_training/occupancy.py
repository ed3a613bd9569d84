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

    Columns without any occupied voxel are traversable.

    Raises:
        ValueError: if ``occupancy`` is not a 3-D array.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 3:
        raise ValueError(f'occupancy must be a dense [x, y, z] grid, got shape {occ.shape}')
    lowest = (occ != empty_label).argmax(axis=2)  # 0 in an empty column
    label = np.take_along_axis(occ, lowest[..., None], axis=2)[..., 0]
    return np.isin(label, list(non_traversable_labels)) & (label != empty_label)


def clearance_map(nontraversable, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Clearance (m) of every cell of a BEV non-traversable mask: the Euclidean distance
    transform of the traversable mask times the resolution.

    0 on non-traversable cells; +inf everywhere when the grid has no non-traversable cell.
    """
    from scipy import ndimage

    nt = np.asarray(nontraversable, dtype=bool)
    if not nt.any():
        return np.full(nt.shape, np.inf)
    return ndimage.distance_transform_edt(~nt) * resolution
