"""Geometry-aware hard negatives for ORPO (the paper's preference section; DESIGN.md section 6).

For each frame the rejected trajectory is the one from the *same sequence* that maximises

    S(tau, tau+) = mean_i |z_i - z+_i| - lambda_geo * mean_i ||p_xy,i - p_xy,i+||

over candidate frames with non-empty text and at least two valid (finite) points, never the
frame itself: a path that looks right from above but goes the wrong way vertically. Means run
over the points valid in both trajectories. Ties go to the earliest candidate.

Cost: per sequence, all pairs: O(n^2 * N) for n frames of N waypoints, evaluated in numpy
chunks sized to ~2 MB of temporaries. ORAD-3D's training split (39,489 frames in 100
sequences, ~400 frames each, the longest a few thousand) is ~1.6e7 pairs, well under a minute
on one core (see ``benchmarks/bench_convert.py``). A bag is one sequence, though: an hour at
10 Hz is 36,000 frames, 1.3e9 pairs (~110 s here). From ``PRUNE_MIN`` complete candidates on,
most pairs are ruled out by bounds instead (``_hard_negatives_pruned``, the same answer;
measured on drive-like paths: 4x faster at 4,000 and 16,000 frames, 36,000 frames in 11 s on
one core), from ``PARALLEL_MIN`` frames in one process per CPU (up to 4). Memory: the
waypoints of one sequence, and ~150 MB of temporaries per process for a 36,000-frame one.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from offroad_vla_training.forked import cpus, map_parts

DEFAULT_LAMBDA_GEO = 1.0  # the paper gives no value; assumed, keep it configurable
_CHUNK_BYTES = 2 * 2 ** 20  # temporaries that stay in cache run fastest
# From this many candidates (all points valid, lambda_geo > 0) bounds prune the pairs: below
# it the all-pairs float32 screen is as fast (measured: 1.2x at 800, 2.2x at 2,000).
PRUNE_MIN = 2048
_PIVOTS = 8
SURVIVORS_MAX = 0.25  # of the pairs past the coarse bound, or the all-pairs search takes over
# From this many frames the pruned search runs in one process per CPU (offroad_vla_training.
# forked): forking costs a few ms against ~0.3 s for 4,000 frames.
PARALLEL_MIN = 4096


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
    if valid.all() and lambda_geo > 0 and cand.size >= max(PRUNE_MIN, 2):  # long bags
        return _hard_negatives_pruned(w, cand, lambda_geo, chunk_bytes)
    cw = np.where(valid[cand, :, None], w[cand], 0.0)  # zeros where invalid, masked below
    if valid.all():  # the usual case: screened in float32, decided in float64
        return _hard_negatives_complete(w, cw, cand, lambda_geo, chunk_bytes)
    cv = valid[cand].astype(np.float64)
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
        exact = _exact_scores(w, cw, start + r, c, lambda_geo)
        first = _best_of_each_row(r, c, exact)
        best[start + r[first]] = cand[c[first]]
        best_score[start + r[first]] = exact[first]
    return best, best_score


def _best_of_each_row(rows: np.ndarray, cols: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices into the pairs (rows, cols, scores): per row, its best score, the first
    column (candidate order) on ties."""
    order = np.lexsort((cols, -scores, rows))
    return order[np.r_[True, rows[order][1:] != rows[order][:-1]]]


def _exact_scores(w: np.ndarray, c: np.ndarray, qi: np.ndarray, ci: np.ndarray,
                  lambda_geo: float) -> np.ndarray:
    """S in float64 of the pairs (w[qi[k]], c[ci[k]]) of complete trajectories: the one
    formula both complete-path searches decide with (so they agree to the bit)."""
    return ((np.abs(w[qi, :, 2] - c[ci, :, 2]).sum(axis=1)
             - lambda_geo * _planar(w[qi, :, 0] - c[ci, :, 0],
                                    w[qi, :, 1] - c[ci, :, 1]).sum(axis=1))
            / w.shape[1])


def _hard_negatives_pruned(w: np.ndarray, cand: np.ndarray, lambda_geo: float,
                           chunk_bytes: int = _CHUNK_BYTES, pivots: int = _PIVOTS,
                           block: int = 64, seeds: int = 16) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`hard_negatives` for many complete candidates and ``lambda_geo > 0``, with the
    same answer, without scoring most pairs.

    S = A - lambda * B with A = mean_i |dz_i| and B = mean_i ||dxy_i||; both are metrics, so
    for pivot trajectories r: B(q, c) >= |B(q, r) - B(c, r)| and A(q, c) <= A(q, r) + A(c, r)
    (r = 0 included), which bounds S(q, c) from above using distances to 8 pivots only
    (farthest-first among the candidates). Each query first scores the candidates next to it
    in the order of their distance to the first pivot, which gives a score its best must
    reach; blocks of candidates whose bound stays below it even at their best are skipped
    whole, the others are bounded pair by pair, and only pairs whose bound reaches it are
    scored exactly (float64, ``_exact_scores``). The best of those wins, the first candidate
    on ties; pairs ruled out cannot beat it (the bounds hold with a margin far above
    rounding), so the answer is the all-pairs one.

    The bounds rule out all but a fraction of a per cent of the pairs of real and drive-like
    paths (their XY spread is large against their Z). Where they do not (paths like noise,
    Z as large as XY), more than a quarter of the pairs of the first blocks survive the coarse
    pass; the search then hands over to the all-pairs one instead of getting slower than it.
    """
    n = len(w)
    m = cand.size
    best = np.full(n, -1, dtype=np.int64)
    best_score = np.full(n, -np.inf)

    def b_to(r):  # B of every frame to trajectory r
        return _planar(w[:, :, 0] - r[:, 0], w[:, :, 1] - r[:, 1]).mean(axis=1)

    chosen = [int(cand[0])]
    nearest = b_to(w[chosen[0]])
    for _ in range(min(pivots, m) - 1):
        chosen.append(int(cand[np.argmax(nearest[cand])]))
        nearest = np.minimum(nearest, b_to(w[chosen[-1]]))
    bp = np.stack([b_to(w[r]) for r in chosen], axis=1)  # (n, P)
    ap = np.stack([np.abs(w[:, :, 2]).mean(axis=1)]
                  + [np.abs(w[:, :, 2] - w[r, :, 2]).mean(axis=1) for r in chosen], axis=1)
    scale = float(np.abs(w).max())
    tol = 1e-9 * (1.0 + scale) * (1.0 + lambda_geo)
    # Candidates in the order of their distance to the first pivot, in blocks with their
    # key range and largest A to 0.
    by_key = cand[np.argsort(bp[cand, 0], kind='stable')]
    key = bp[by_key, 0]
    blocks = -(-m // block)
    pad = blocks * block - m
    keys = np.concatenate([key, np.full(pad, key[-1])]).reshape(blocks, block)
    lo_key, hi_key = keys.min(axis=1), keys.max(axis=1)
    top_a = np.concatenate([ap[by_key, 0], np.full(pad, -np.inf)]).reshape(blocks, block)
    top_a = top_a.max(axis=1)
    # The candidates' pivot distances in key order, one row per pivot: the gathers below
    # then read memory in order (3x faster than gathering rows of ``bp`` at 36,000 frames).
    key_b = np.ascontiguousarray(bp[by_key].T)
    key_a = np.ascontiguousarray(ap[by_key].T)
    queries = np.argsort(bp[:, 0], kind='stable')
    rows = int(max(16, min(256, 2 ** 25 // (8 * m))))  # (rows x m) arrays of ~32 MB at most

    def search(starts, _first=True):
        """(queries, their best, its score) for the query blocks at ``starts``; None when
        the bounds do not bite."""
        seen = kept = 0
        found_q, found_c, found_s = [], [], []
        for start in starts:
            q = queries[start:start + rows]
            r_count = len(q)
            # A first bar to reach: the best exact score among the key neighbours.
            at = np.searchsorted(key, bp[q[[0, -1]], 0])
            near = by_key[max(0, at[0] - seeds // 2):min(m, at[1] + seeds // 2 + 1)]
            qq, cc = np.repeat(q, len(near)), np.tile(near, r_count)
            bar = np.where(qq == cc, -np.inf, _exact_scores(w, w, qq, cc, lambda_geo))
            bar = bar.reshape(r_count, len(near)).max(axis=1)
            # Blocks that some query may still need: lambda * (key gap) - (their best A)
            # within the query's own A to 0 minus its bar.
            slack = ap[q, 0] - bar + tol
            kq = bp[q, 0][:, None]
            gap = np.maximum(0.0, np.maximum(lo_key[None, :] - kq, kq - hi_key[None, :]))
            need = np.flatnonzero((lambda_geo * gap - top_a[None, :]
                                   <= slack[:, None]).any(axis=0))
            j = (need[:, None] * block + np.arange(block)[None, :]).reshape(-1)
            j = j[j < m]
            c = by_key[j]
            # A coarse pass over the block's pairs with two pivots, then all pivots on what
            # is left (most pairs fall at the first).
            lower_b = np.abs(bp[q, None, 0] - key_b[0, j][None, :])
            np.maximum(lower_b, np.abs(bp[q, None, 1] - key_b[1, j][None, :]), out=lower_b)
            upper_a = ap[q, None, 0] + key_a[0, j][None, :]
            np.minimum(upper_a, ap[q, None, 1] + key_a[1, j][None, :], out=upper_a)
            r, col = np.nonzero(upper_a - lambda_geo * lower_b >= (bar - tol)[:, None])
            seen += lower_b.size
            kept += r.size
            if kept > SURVIVORS_MAX * seen:  # the bounds do not bite on these paths
                return None
            jj = j[col]
            lower_b = np.max(np.abs(bp[q[r]] - key_b[:, jj].T), axis=1)
            upper_a = np.min(ap[q[r]] + key_a[:, jj].T, axis=1)
            fine = upper_a - lambda_geo * lower_b >= bar[r] - tol
            r, col = r[fine], col[fine]
            pair_q, pair_c = q[r], c[col]
            keep = pair_q != pair_c  # never the frame itself
            r, pair_q, pair_c = r[keep], pair_q[keep], pair_c[keep]
            if not r.size:
                continue
            exact = _exact_scores(w, w, pair_q, pair_c, lambda_geo)
            first_pair = _best_of_each_row(r, pair_c, exact)
            found_q.append(pair_q[first_pair])
            found_c.append(pair_c[first_pair])
            found_s.append(exact[first_pair])
        if not found_q:
            return (np.zeros(0, dtype=np.int64),) * 2 + (np.zeros(0),)
        return np.concatenate(found_q), np.concatenate(found_c), np.concatenate(found_s)

    # Query blocks are independent: a long sequence's are shared out between processes
    # (at most 4: each holds its own temporaries), interleaved (neighbouring blocks cost
    # alike), each part counting its own survivors.
    starts = list(range(0, n, rows))
    workers = min(cpus(), 4)
    if n >= PARALLEL_MIN and workers > 1:
        starts = [s for k in range(workers) for s in starts[k::workers]]
        parts = map_parts(search, starts, parts=workers,
                          min_part=max(1, len(starts) // (2 * workers)))
    else:
        parts = [search(starts)]
    if any(part is None for part in parts):
        return _hard_negatives_complete(w, w[cand], cand, lambda_geo, chunk_bytes)
    for pair_q, pair_c, exact in parts:
        best[pair_q] = pair_c
        best_score[pair_q] = exact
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
