"""Stage 1 of the language refinement, occupancy part: the obstacles near a ground-truth path.

For each frame: the non-traversable BEV cells (the lowest occupied voxel of the column is a
car, people, water, snow or rock; ``occupancy``'s definition) within a corridor around the
polyline through the ego origin and the waypoints, grouped by (label, side of the path), the
closest first, with exact point-to-segment distances. Only the grid columns the corridor can
reach are read. Many frames are searched in one set of array operations, because on grids
this small the per-call overhead of numpy costs more than the work.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.data.occupancy import (EMPTY_LABEL, GRID_ORIGIN, GRID_RESOLUTION,
                                                 NON_TRAVERSABLE_LABELS, bev_nontraversable,
                                                 load_occupancy)

DEFAULT_CORRIDOR = 3.0  # m: obstacles this close to the path are mentioned
DEFAULT_ON_PATH = 0.75  # m: closer than this the path runs through them


def _polyline(waypoints) -> np.ndarray:
    """(M, 2) XY of the ego origin followed by the finite waypoints."""
    points = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    return np.vstack([np.zeros((1, 2)), points[:, :2]])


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


def obstacles_near_path(waypoints, occupancy: np.ndarray, corridor: float = DEFAULT_CORRIDOR,
                        on_path: float = DEFAULT_ON_PATH, origin: Sequence[float] = GRID_ORIGIN,
                        resolution: float = GRID_RESOLUTION,
                        labels: Sequence[int] = NON_TRAVERSABLE_LABELS) -> List[Obstacle]:
    """Stage 1 obstacles: non-traversable BEV cells within ``corridor`` (m) of the path.

    Distances are exact, from each cell centre to the polyline through the ego origin and
    the waypoints. One entry per (label, side), the closest first. Cells beyond the end of
    the path (projecting past its last point by more than a cell) are ignored: the path does
    not reach them.
    """
    finder = _ObstacleFinder(corridor, on_path, origin, resolution, labels)
    finder.add_grid(0, finder.geometry([waypoints])[0], np.asarray(occupancy))
    return finder.run(1)[0] or []


def obstacles_near_paths(waypoints: Sequence, paths: Sequence,
                         corridor: float = DEFAULT_CORRIDOR, on_path: float = DEFAULT_ON_PATH,
                         origin: Sequence[float] = GRID_ORIGIN,
                         resolution: float = GRID_RESOLUTION,
                         labels: Sequence[int] = NON_TRAVERSABLE_LABELS
                         ) -> List[Optional[List[Obstacle]]]:
    """:func:`obstacles_near_path` of many frames, each from its occupancy file.

    Files are read with ``occupancy.load_occupancy``, which maps a dense ``.npy`` grid (how
    ORAD-3D and our world store it) instead of reading it, so only the x-rows the corridor
    reaches are read from disk. The geometry of all frames is then done in one set of array
    operations (per-frame numpy calls on grids this small cost more in overhead than in
    work). An entry is None where the file could not be read or is not an occupancy grid.
    """
    finder = _ObstacleFinder(corridor, on_path, origin, resolution, labels)
    failed = set()
    for i, (geometry, path) in enumerate(zip(finder.geometry(waypoints), paths)):
        try:
            finder.add_grid(i, geometry, load_occupancy(path))
        except (OSError, ValueError):
            failed.add(i)
    found = finder.run(len(paths))
    return [None if i in failed else (found[i] or []) for i in range(len(paths))]


class _ObstacleFinder:
    """Collects the corridor columns of many frames, then finds their obstacles at once."""

    def __init__(self, corridor: float, on_path: float, origin, resolution: float, labels):
        self.corridor, self.on_path = float(corridor), float(on_path)
        self.resolution, self.labels = float(resolution), labels
        self.origin = np.asarray(origin, dtype=np.float64)[:2]
        self.frames: List[int] = []
        self.polylines: List[np.ndarray] = []
        self.boxes: List[Tuple[int, int, int]] = []  # lo_ix, lo_iy, width
        self.columns: List[np.ndarray] = []  # (cells, nz) voxel columns, row-major in the box

    def geometry(self, waypoints: Sequence) -> List[Tuple[np.ndarray, Optional[Tuple]]]:
        """``(polyline, box)`` per path: the XY polyline and the grid index ranges
        ``(lo_ix, hi_ix, lo_iy, hi_iy)`` its corridor spans before clipping to a grid (None
        for a path shorter than a micrometre). Paths of one length are done as one array."""
        shapes = {np.shape(w) for w in waypoints}
        if len(shapes) == 1:
            w = np.asarray(waypoints, dtype=np.float64)
            if w.ndim == 3 and w.shape[2] == 3 and np.all(np.isfinite(w)):
                p = np.concatenate([np.zeros((len(w), 1, 2)), w[:, :, :2]], axis=1)
                return self._geometry(p)
        return [self._geometry(_polyline(w)[None])[0] for w in waypoints]

    def _geometry(self, p: np.ndarray) -> List[Tuple[np.ndarray, Optional[Tuple]]]:
        seg = p[:, 1:] - p[:, :-1]
        moving = np.hypot(seg[..., 0], seg[..., 1]).sum(axis=1) >= 1e-6
        lo = np.floor((p.min(axis=1) - self.corridor - self.origin) / self.resolution) - 1
        hi = np.ceil((p.max(axis=1) + self.corridor - self.origin) / self.resolution) + 1
        boxes = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1).astype(int).tolist()
        return [(p[i], tuple(boxes[i]) if moving[i] else None) for i in range(len(p))]

    @staticmethod
    def _clip(box: Optional[Tuple], shape) -> Optional[Tuple[int, int, int, int]]:
        if box is None:
            return None
        lo_ix, hi_ix, lo_iy, hi_iy = box
        lo_ix, lo_iy = max(lo_ix, 0), max(lo_iy, 0)
        hi_ix, hi_iy = min(hi_ix, shape[0]), min(hi_iy, shape[1])
        if lo_ix >= hi_ix or lo_iy >= hi_iy:
            return None
        return lo_ix, hi_ix, lo_iy, hi_iy

    def _add(self, frame: int, polyline: np.ndarray, lo_ix: int, lo_iy: int,
             crop: np.ndarray) -> None:
        self.frames.append(frame)
        self.polylines.append(polyline)
        self.boxes.append((lo_ix, lo_iy, crop.shape[1]))
        self.columns.append(crop.reshape(-1, crop.shape[2]))

    def add_grid(self, frame: int, geometry, grid: np.ndarray) -> None:
        if grid.ndim != 3:
            raise ValueError(f'occupancy must be a dense [x, y, z] grid, got shape {grid.shape}')
        polyline, box = geometry
        box = self._clip(box, grid.shape)
        if box is not None:
            lo_ix, hi_ix, lo_iy, hi_iy = box
            crop = np.ascontiguousarray(grid[lo_ix:hi_ix, lo_iy:hi_iy])
            self._add(frame, polyline, lo_ix, lo_iy, crop)

    def run(self, count: int) -> List[Optional[List[Obstacle]]]:
        """Obstacles per frame index (None: nothing near, including frames never added)."""
        out: List[Optional[List[Obstacle]]] = [None] * count
        if not self.columns:
            return out
        by_depth: Dict[int, List[int]] = {}
        for j, columns in enumerate(self.columns):
            by_depth.setdefault(columns.shape[1], []).append(j)
        for group in by_depth.values():
            self._run(group, out)
        return out

    def _run(self, group: List[int], out: List[Optional[List[Obstacle]]]) -> None:
        columns = np.concatenate([self.columns[j] for j in group])
        counts = np.array([len(self.columns[j]) for j in group])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        bad = bev_nontraversable(columns[:, None, :], non_traversable_labels=self.labels)[:, 0]
        cell = np.flatnonzero(bad)
        if not cell.size:
            return
        block = np.searchsorted(starts, cell, side='right') - 1  # index into group
        boxes = np.array([self.boxes[j] for j in group])
        local = cell - starts[block]
        width = boxes[block, 2]
        ix = boxes[block, 0] + local // width
        iy = boxes[block, 1] + local % width
        xy = self.origin + (np.stack([ix, iy], axis=1) + 0.5) * self.resolution
        # Polylines padded to one length by repeating their last point (zero-length steps).
        n = max(len(self.polylines[j]) for j in group)
        poly = np.stack([np.vstack([self.polylines[j]]
                                   + [self.polylines[j][-1:]] * (n - len(self.polylines[j])))
                         for j in group])
        seg = poly[:, 1:] - poly[:, :-1]
        seg_len = np.hypot(seg[..., 0], seg[..., 1])
        s = np.concatenate([np.zeros((len(group), 1)), np.cumsum(seg_len, axis=1)], axis=1)
        last = seg_len.shape[1] - 1 - np.argmax((seg_len > 0)[:, ::-1], axis=1)
        # Point-to-segment distances, every cell against every segment of its own path.
        P, D, L = poly[block, :-1], seg[block], seg_len[block]
        v = xy[:, None, :] - P
        with np.errstate(divide='ignore', invalid='ignore'):
            t_raw = np.where(L > 0, (v * D).sum(axis=2) / L ** 2, 0.0)
        t = np.clip(t_raw, 0.0, 1.0)
        # Zero-length steps (and the padding) are covered by their neighbours' end points.
        dist2 = np.where(L > 0, ((v - t[..., None] * D) ** 2).sum(axis=2), np.inf)
        nearest = np.argmin(dist2, axis=1)
        rows = np.arange(len(cell))
        dist = np.sqrt(dist2[rows, nearest])
        lastb = last[block]
        past_end = (nearest == lastb) & (
            (t_raw[rows, nearest] - 1.0) * L[rows, lastb] > self.resolution)
        near = np.flatnonzero((dist <= self.corridor) & ~past_end)
        if not near.size:
            return
        b, k = block[near], nearest[near]
        along = (s[b, k] + t[near, k] * L[near, k]) / s[b, -1]
        d, vv = D[near, k], v[near, k]
        cross = d[:, 0] * vv[:, 1] - d[:, 1] * vv[:, 0]  # > 0: left of the direction of travel
        side = np.where(dist[near] < self.on_path, 0, np.where(cross > 0, 1, 2))
        col = columns[cell[near]]
        label = col[np.arange(len(near)), (col != EMPTY_LABEL).argmax(axis=1)].astype(np.int64)
        # The closest cell of each (frame, label, side); equal distances: the first cell in
        # grid order.
        group_key = (b * 256 + label) * 3 + side
        order = np.lexsort((near, dist[near], group_key))
        _, first = np.unique(group_key[order], return_index=True)
        names = ('on', 'left', 'right')
        found: Dict[int, List[Obstacle]] = {}
        for i in order[first]:
            found.setdefault(int(b[i]), []).append(
                Obstacle(int(label[i]), names[side[i]], float(dist[near[i]]), float(along[i])))
        for j, obstacles in found.items():
            out[self.frames[group[j]]] = sorted(obstacles,
                                                key=lambda o: (o.distance, o.label, o.side))
