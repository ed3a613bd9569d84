"""Geometry-aware hard negatives for ORPO (the paper's preference section; DESIGN.md section 6).

For each frame the rejected trajectory is the one from the *same sequence* that maximises

    S(tau, tau+) = mean_i |z_i - z+_i| - lambda_geo * mean_i ||p_xy,i - p_xy,i+||

over candidate frames with non-empty text and at least two valid (finite) points, never the
frame itself: a path that looks right from above but goes the wrong way vertically. Means run
over the points valid in both trajectories. Ties go to the earliest candidate.

Cost: per sequence, all pairs: O(n^2 * N) for n frames of N waypoints, evaluated in numpy
chunks sized to ~2 MB of temporaries. ORAD-3D's training split (39,489 frames in 100
sequences, ~400 frames each, the longest a few thousand) is ~1.6e7 pairs, well under a minute
on one core (see ``benchmarks/bench_convert.py``); only a single sequence as long as the whole
split (1.6e9 pairs) would take tens of minutes. Memory: the waypoints of one sequence.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

DEFAULT_LAMBDA_GEO = 1.0  # the paper gives no value; assumed, keep it configurable
_CHUNK_BYTES = 2 * 2 ** 20  # temporaries that stay in cache run fastest


def score(tau, tau_plus, lambda_geo: float = DEFAULT_LAMBDA_GEO) -> float:
    """S(tau, tau+) for one pair of (N, 3) trajectories (NaN rows are ignored)."""
    a = np.asarray(tau, dtype=np.float64)
    b = np.asarray(tau_plus, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f'tau and tau_plus must be (N, 3) of the same N, got {a.shape} and '
                         f'{b.shape}')
    both = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if not both.any():
        return float('-inf')
    dz = np.abs(a[both, 2] - b[both, 2]).mean()
    dxy = np.sqrt((a[both, 0] - b[both, 0]) ** 2 + (a[both, 1] - b[both, 1]) ** 2).mean()
    return float(dz - lambda_geo * dxy)


def hard_negatives(waypoints, lambda_geo: float = DEFAULT_LAMBDA_GEO,
                   eligible: Optional[np.ndarray] = None,
                   chunk_bytes: int = _CHUNK_BYTES) -> Tuple[np.ndarray, np.ndarray]:
    """Index and score of the hard negative of every frame of one sequence.

    Args:
        waypoints: (n, N, 3) trajectories of the sequence's frames (NaN = invalid point).
        lambda_geo: weight of the XY deviation.
        eligible: (n,) frames that may serve as negatives (e.g. non-empty text); frames with
            fewer than two valid points never do.

    Returns:
        ``(index, score)``: index (n,) int, -1 where no candidate exists; score (n,) float,
        -inf there.

    Raises:
        ValueError: for a waypoints array that is not (n, N, 3), or a mis-sized ``eligible``.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise ValueError(f'waypoints must be (n, N, 3), got shape {w.shape}')
    n, points = w.shape[:2]
    valid = np.all(np.isfinite(w), axis=2)  # (n, N)
    ok = valid.sum(axis=1) >= 2
    if eligible is not None:
        eligible = np.asarray(eligible, dtype=bool)
        if eligible.shape != (n,):
            raise ValueError(f'eligible must have shape ({n},), got {eligible.shape}')
        ok &= eligible
    best = np.full(n, -1, dtype=np.int64)
    best_score = np.full(n, -np.inf)
    cand = np.flatnonzero(ok)
    if n == 0 or cand.size == 0:
        return best, best_score
    cw = np.where(valid[cand, :, None], w[cand], 0.0)  # zeros where invalid, masked below
    cv = valid[cand].astype(np.float64)
    if valid.all():  # the usual case: screened in float32, decided in float64
        return _hard_negatives_complete(w, cw, cand, lambda_geo, chunk_bytes)
    rows = max(1, int(chunk_bytes // (8 * 6 * max(cand.size, 1) * points)))
    czx, czy, czz = (np.ascontiguousarray(cw[None, :, :, a]) for a in range(3))
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        q = np.where(valid[start:stop, :, None], w[start:stop], 0.0)
        dz = np.abs(q[:, None, :, 2] - czz)
        dxy = _planar(q[:, None, :, 0] - czx, q[:, None, :, 1] - czy)
        both = valid[start:stop, None, :] * cv[None, :, :]  # (c, m, N)
        count = both.sum(axis=2)
        with np.errstate(invalid='ignore', divide='ignore'):
            s = ((dz * both).sum(axis=2) - lambda_geo * (dxy * both).sum(axis=2)) / count
        s[count == 0] = -np.inf
        # Never the frame itself.
        frames = np.arange(start, stop)
        pos = np.minimum(np.searchsorted(cand, frames), cand.size - 1)
        is_cand = cand[pos] == frames
        s[np.flatnonzero(is_cand), pos[is_cand]] = -np.inf
        arg = np.argmax(s, axis=1)  # first maximum: ties go to the earliest candidate
        val = s[np.arange(stop - start), arg]
        found = np.isfinite(val)
        best[start:stop] = np.where(found, cand[arg], -1)
        best_score[start:stop] = np.where(found, val, -np.inf)
    return best, best_score


def _planar(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    # sqrt(dx^2 + dy^2) rather than np.hypot (3x slower; no overflow risk at metres).
    return np.sqrt(dx * dx + dy * dy)


def _scores(q: np.ndarray, c: np.ndarray, lambda_geo: float) -> np.ndarray:
    """S of every pair of complete trajectories q (r, N, 3) and c (m, N, 3): (r, m)."""
    dz = np.abs(q[:, None, :, 2] - c[None, :, :, 2]).sum(axis=2)
    dxy = _planar(q[:, None, :, 0] - c[None, :, :, 0], q[:, None, :, 1] - c[None, :, :, 1])
    return (dz - lambda_geo * dxy.sum(axis=2)) / q.shape[1]


def _hard_negatives_complete(w: np.ndarray, cw: np.ndarray, cand: np.ndarray,
                             lambda_geo: float, chunk_bytes: int
                             ) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`hard_negatives` when every point is valid, with the same answer, faster.

    All pairs are scored in float32 (half the memory traffic of the O(n^2 N) pass). Every
    candidate within a bound of the float32 error of a row's best is then scored in float64
    with the very sums of the general path, and the best of those wins (first in candidate
    order on ties): nothing outside the bound can beat them.
    """
    n, points = w.shape[:2]
    scale = float(np.abs(w).max()) if w.size else 0.0
    # Rounding to float32 moves each coordinate by <= 6e-8 relative; a score sums 2N such
    # differences, so its error stays far below this.
    tol = 1e-5 * (1.0 + scale) * (1.0 + abs(lambda_geo))
    q32, c32 = w.astype(np.float32), cw.astype(np.float32)
    best = np.full(n, -1, dtype=np.int64)
    best_score = np.full(n, -np.inf)
    rows = max(1, int(chunk_bytes // (4 * 6 * max(cand.size, 1) * points)))
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        s = _scores(q32[start:stop], c32, np.float32(lambda_geo))
        frames = np.arange(start, stop)
        pos = np.minimum(np.searchsorted(cand, frames), cand.size - 1)
        is_cand = cand[pos] == frames
        s[np.flatnonzero(is_cand), pos[is_cand]] = -np.inf  # never the frame itself
        top = s.max(axis=1)
        r, c = np.nonzero((s >= (top - 2 * tol)[:, None]) & np.isfinite(s))
        if not r.size:
            continue
        exact = ((np.abs(w[start + r, :, 2] - cw[c, :, 2]).sum(axis=1)
                  - lambda_geo * _planar(w[start + r, :, 0] - cw[c, :, 0],
                                         w[start + r, :, 1] - cw[c, :, 1]).sum(axis=1))
                 / points)
        order = np.lexsort((c, -exact, r))  # per row: best exact score, then first candidate
        first = order[np.r_[True, r[order][1:] != r[order][:-1]]]
        best[start + r[first]] = cand[c[first]]
        best_score[start + r[first]] = exact[first]
    return best, best_score


def z_flip(waypoints, pivot: str = 'start') -> np.ndarray:
    """The synthetic negative: same XY, elevation mirrored, ``z' = 2 * z0 - z``.

    ``pivot='start'``: z0 is the first waypoint's z (as the authors' tooling); ``'origin'``:
    z0 = 0, the ego height.
    """
    w = np.array(waypoints, dtype=np.float64)
    if pivot not in ('start', 'origin'):
        raise ValueError(f"pivot must be 'start' or 'origin', got {pivot!r}")
    z0 = w[0, 2] if pivot == 'start' else 0.0
    w[:, 2] = 2.0 * z0 - w[:, 2]
    return w
