"""Geometry-aware hard negatives for ORPO (the paper's preference section; DESIGN.md section 6).

The rejected trajectory of a frame is a trajectory of the *same scene* that looks right from
above but goes the wrong way vertically. Among the candidates it maximises

    S(tau, tau+) = mean_i |z_i - z+_i| - lambda_geo * mean_i ||p_xy,i - p_xy,i+||

(means over the points valid in both; ties go to the earliest candidate). A candidate is a
frame of the frame's own scene window (below) with non-empty text and at least two valid
points that

- lies at least ``exclude_s`` seconds away from the frame (its own future is a near-copy of the
  answer: at 10 Hz, without this, more than half the negatives of the demo world were the
  adjacent frame, 1.4 cm apart in z), and
- differs from the ground truth by at least ``min_dz`` in mean |dz| (a negative the model cannot
  tell from the answer only teaches it that the answer is wrong).

When no candidate qualifies, the negative is the z-flip of the frame's own trajectory
(``z' = 2 z0 - z``, same XY), provided its mean |dz| reaches ``min_dz``; otherwise the frame
has no negative and is skipped.

Scenes: an ORAD-3D sequence is one drive of about a minute, the scene of the paper. A bag is
one sequence however long it is, so every sequence is cut by timestamp into windows of equal
length, as many as fit ``SCENE_WINDOW_S`` (each is 1 to 2 times that long; a sequence shorter
than two windows stays whole). A frame's candidates come from its own window only.

How the defaults were chosen (figures from ``benchmarks/hard_negative_defaults.py``). Wanted:
for as many frames as possible a *retrieved* negative that is deceptive, i.e. close in XY and
clearly different in elevation; counted as "dec." below: mean XY distance (dxy) under 1 m and
mean |dz| (dz) at least 0.2 m. Data: the demo world's training split (``synthetic.
generate_world``, 8 drives x 200 frames at 10 Hz, seed 0: 1,279 frames with a target) and the
797 real ORAD-3D frames of ``test/data/orad3d_real`` (4 sequences of 11-43 s, ``local_path``
target resampled to 8 points by index; a test split, read only to size these two constants of
the data construction, never to score a model). Columns: median/p90 over the frames with a
negative; "flip" and "drop": share of frames that used the z-flip or got no negative. The
exclusion is 2 s except on the first row (today's search before this change).

===========================  =================================  ===========================
setting                      demo world: dz, dxy (m), dec.,     real ORAD-3D: dz, dxy (m),
                             flip, drop                         dec. (flip, drop 0 on all)
===========================  =================================  ===========================
lambda 1, no excl., min 0    .014/.85  .10/.43  35 %  0  0      .023/.12  0.21/0.40  3 %
lambda 0.25, min 0.1         .290/1.02 .56/1.25 55 %  0  0.9 %  .261/.85  2.87/5.15  0
**lambda 0.5, min 0.1**      .273/.96  .48/1.16 55 %  0  0.9 %  .232/.67  2.67/5.12  0
lambda 1, min 0.1            .239/.89  .41/1.11 51 %  0  0.9 %  .209/.60  2.61/5.12  0
lambda 2, min 0.1            .197/.78  .36/1.07 46 %  0  0.9 %  .203/.57  2.59/5.12  0
lambda 0.5, min 0            .253/.95  .42/.80  54 %  0  0      .221/.67  2.13/3.62  0
lambda 0.5, min 0.05         .261/.95  .43/.87  55 %  0  0      .222/.67  2.29/3.82  0
lambda 0.5, min 0.15         .311/.98  .51/1.18 57 %  0  15 %   .246/.67  3.01/6.99  0
lambda 0.5, min 0.2          .389/1.01 .52/1.08 62 %  1 %  28 % .264/.67  3.10/7.78  0
===========================  =================================  ===========================

- ``min_dz`` 0.1 m: above what separates near-copies of the answer (dz of adjacent frames:
  median/p90 .008/.072 m synthetic, .022/.088 m real; of frames within 2 s of each other:
  median .068 / .081 m), one output step at the demo's 1 decimal, and the largest value that
  keeps the demo split's drops under 1 % (0.12: 6.8 %); at 0.15 the two flattest drives lose
  66 % and 48 % of their pairs (their z-flips are flatter than that too).
- ``lambda_geo`` 0.5: the most deceptive negatives on the demo split (55.2 %; 51.0 % at 1,
  45.7 % at 2, 55.0 % at 0.25 with a larger dxy). On the real paths and on a world of 40
  drives of 8 s (1,584 frames: dec. 26-27 %, flip 11 %, drop 5.5 % at every lambda), lambda
  hardly moves dxy (real median 2.67 m at 0.5, 2.61 m at 1) while a larger one lowers dz.
- The real paths are long (19-137 m, median 40 m: ``local_path`` keeps a point every 2 m or
  more of travel), so no real frame has a candidate 2 s or more away within 1 m in XY (the
  nearest lies 2.0 m away, median): there the retrieved negatives differ in XY as well as in
  z, whatever lambda is.

Cost: per window all pairs, O(m^2 N) for m frames of N waypoints, in numpy chunks of about
``chunk_bytes`` of temporaries; windows keep it linear in the length of a bag (an hour at
10 Hz is 60 windows of 600 frames).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

SCENE_WINDOW_S = 60.0  # the length of a scene: long sequences are cut into windows of this
DEFAULT_EXCLUDE_S = 2.0  # candidates this close in time to the frame are near-copies of it
DEFAULT_MIN_DZ = 0.1  # m of mean |dz|: measured, see the module docstring
DEFAULT_LAMBDA_GEO = 0.5  # the paper gives no value: measured, see the module docstring
FLIP_PIVOTS = ('start', 'origin')
_CHUNK_BYTES = 8 * 2 ** 20


@dataclass
class Negatives:
    """Per frame of a sequence: its negative and how far it lies from the ground truth.

    ``kind`` is ``'hard'`` (the candidate ``index``), ``'z_flip'`` (the frame's own trajectory
    mirrored in z; ``index`` is the frame itself) or ``''`` (none: ``index`` -1, scores and
    distances NaN). ``waypoints`` (n, N, 3) are the rejected trajectories (NaN where none).
    """

    kind: np.ndarray
    index: np.ndarray
    score: np.ndarray
    dz: np.ndarray
    dxy: np.ndarray
    waypoints: np.ndarray


def frame_times(stamps: Sequence[str]) -> np.ndarray:
    """Seconds of ``Frame.timestamp`` values (integer milliseconds, 13 digits in ORAD-3D).

    Raises:
        ValueError: for a stamp that is not an integer.
    """
    ms = []
    for stamp in stamps:
        try:
            ms.append(int(stamp))
        except (TypeError, ValueError):
            raise ValueError(f'frame timestamp {stamp!r} is not integer milliseconds') from None
    return np.array(ms, dtype=np.float64) / 1000.0


def scene_windows(times_s, window_s: float = SCENE_WINDOW_S) -> np.ndarray:
    """The scene window of every frame of one sequence: (n,) ints from 0.

    The sequence's time span is cut into ``max(1, floor(span / window_s))`` windows of equal
    length, so each is between one and two ``window_s`` long.
    """
    t = np.asarray(times_s, dtype=np.float64)
    _check_settings(window_s=window_s)
    if t.size == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(t)):
        raise ValueError('frame times must be finite')
    span = float(t.max() - t.min())
    count = max(1, int(span // window_s))
    if count == 1:
        return np.zeros(t.size, dtype=np.int64)
    return np.minimum(((t - t.min()) // (span / count)).astype(np.int64), count - 1)


def distances(tau, tau_plus):
    """(mean |dz|, mean XY distance) of two (N, 3) trajectories over the points valid in
    both; NaN when none is."""
    a = np.asarray(tau, dtype=np.float64)
    b = np.asarray(tau_plus, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f'tau and tau_plus must be (N, 3) of the same N, got {a.shape} and '
                         f'{b.shape}')
    both = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if not both.any():
        return float('nan'), float('nan')
    d = a[both] - b[both]
    return float(np.abs(d[:, 2]).mean()), float(np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2).mean())


def score(tau, tau_plus, lambda_geo: float = DEFAULT_LAMBDA_GEO) -> float:
    """S(tau, tau+) for one pair of (N, 3) trajectories (NaN rows are ignored; -inf when no
    point is valid in both)."""
    dz, dxy = distances(tau, tau_plus)
    return float('-inf') if np.isnan(dz) else dz - lambda_geo * dxy


def hard_negatives(waypoints, times_s, lambda_geo: float = DEFAULT_LAMBDA_GEO,
                   min_dz: float = DEFAULT_MIN_DZ, exclude_s: float = DEFAULT_EXCLUDE_S,
                   eligible: Optional[np.ndarray] = None, window_s: float = SCENE_WINDOW_S,
                   chunk_bytes: int = _CHUNK_BYTES) -> Negatives:
    """The retrieved hard negative of every frame of one sequence (no fallback).

    Args:
        waypoints: (n, N, 3) trajectories of the sequence's frames (NaN = invalid point).
        times_s: (n,) frame times in seconds (:func:`frame_times`).
        lambda_geo: weight of the XY deviation in S.
        min_dz: smallest mean |dz| of a candidate to the ground truth.
        exclude_s: candidates closer in time than this to the frame are excluded (the frame
            itself always is).
        eligible: (n,) frames that may serve as negatives (e.g. non-empty text); frames with
            fewer than two valid points never do.
        window_s: scene window length (:func:`scene_windows`).

    Returns:
        :class:`Negatives` of kind ``'hard'`` or ``''`` (no candidate qualifies).

    Raises:
        ValueError: for a waypoints array that is not (n, N, 3), mis-sized ``times_s`` or
            ``eligible``, or a negative or non-finite setting.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise ValueError(f'waypoints must be (n, N, 3), got shape {w.shape}')
    n, points = w.shape[:2]
    t = np.asarray(times_s, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f'times_s must have shape ({n},), got {t.shape}')
    _check_settings(lambda_geo=lambda_geo, min_dz=min_dz, exclude_s=exclude_s, window_s=window_s)
    valid = np.all(np.isfinite(w), axis=2)  # (n, N)
    ok = valid.sum(axis=1) >= 2
    if eligible is not None:
        eligible = np.asarray(eligible, dtype=bool)
        if eligible.shape != (n,):
            raise ValueError(f'eligible must have shape ({n},), got {eligible.shape}')
        ok &= eligible
    found = Negatives(kind=np.full(n, '', dtype=object), index=np.full(n, -1, dtype=np.int64),
                      score=np.full(n, np.nan), dz=np.full(n, np.nan), dxy=np.full(n, np.nan),
                      waypoints=np.full_like(w, np.nan))
    if n == 0:
        return found
    zeroed = np.where(valid[:, :, None], w, 0.0)  # invalid points masked out below
    windows = scene_windows(t, window_s)
    for window in np.unique(windows):
        members = np.flatnonzero(windows == window)
        cand = members[ok[members]]
        if cand.size == 0:
            continue
        c, cv = zeroed[cand], valid[cand].astype(np.float64)
        rows = max(1, int(chunk_bytes // (8 * 4 * cand.size * points)))
        for start in range(0, members.size, rows):
            q = members[start:start + rows]
            diff = zeroed[q, None] - c[None]  # (r, m, N, 3)
            both = valid[q, None, :] * cv[None]  # (r, m, N)
            count = both.sum(axis=2)
            with np.errstate(invalid='ignore', divide='ignore'):
                dz = (np.abs(diff[..., 2]) * both).sum(axis=2) / count
                dxy = (np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2) * both).sum(axis=2) / count
            s = dz - lambda_geo * dxy
            allowed = ((count > 0) & (dz >= min_dz)
                       & (np.abs(t[q, None] - t[None, cand]) >= exclude_s)
                       & (q[:, None] != cand[None, :]))
            s = np.where(allowed, s, -np.inf)
            arg = np.argmax(s, axis=1)  # the first maximum: ties go to the earliest
            rows_q = np.arange(q.size)
            hit = np.isfinite(s[rows_q, arg])
            frames, chosen = q[hit], cand[arg[hit]]
            found.kind[frames] = 'hard'
            found.index[frames] = chosen
            found.score[frames] = s[rows_q, arg][hit]
            found.dz[frames] = dz[rows_q, arg][hit]
            found.dxy[frames] = dxy[rows_q, arg][hit]
            found.waypoints[frames] = w[chosen]
    return found


def negatives(waypoints, times_s, lambda_geo: float = DEFAULT_LAMBDA_GEO,
              min_dz: float = DEFAULT_MIN_DZ, exclude_s: float = DEFAULT_EXCLUDE_S,
              eligible: Optional[np.ndarray] = None, window_s: float = SCENE_WINDOW_S,
              pivot: str = 'start') -> Negatives:
    """:func:`hard_negatives`, with the z-flip (``pivot``) of the frame's own trajectory
    where no candidate qualifies and the flip's mean |dz| reaches ``min_dz``."""
    if pivot not in FLIP_PIVOTS:
        raise ValueError(f"pivot must be 'start' or 'origin', got {pivot!r}")
    found = hard_negatives(waypoints, times_s, lambda_geo=lambda_geo, min_dz=min_dz,
                           exclude_s=exclude_s, eligible=eligible, window_s=window_s)
    w = np.asarray(waypoints, dtype=np.float64)
    for i in np.flatnonzero(found.index < 0):
        flipped = z_flip(w[i], pivot)
        dz, _ = distances(flipped, w[i])
        if dz >= min_dz:  # False for NaN
            found.kind[i], found.index[i], found.waypoints[i] = 'z_flip', i, flipped
            found.score[i], found.dz[i], found.dxy[i] = dz, dz, 0.0
    return found


def _check_settings(**settings: float) -> None:
    """ValueError naming the first setting that is not a finite number >= 0 (> 0 for
    ``window_s``)."""
    for name, value in settings.items():
        positive = name == 'window_s'
        if not (np.isfinite(value) and (value > 0 if positive else value >= 0)):
            raise ValueError(f'{name} must be a finite number {">" if positive else ">="} 0, '
                             f'got {value!r}')


def z_flip(waypoints, pivot: str = 'start') -> np.ndarray:
    """The synthetic negative: same XY, elevation mirrored, ``z' = 2 * z0 - z``.

    ``pivot='start'``: z0 is the first waypoint's z (as the authors' tooling); ``'origin'``:
    z0 = 0, the ego height.
    """
    w = np.array(waypoints, dtype=np.float64)
    if pivot not in FLIP_PIVOTS:
        raise ValueError(f"pivot must be 'start' or 'origin', got {pivot!r}")
    z0 = w[0, 2] if pivot == 'start' else 0.0
    w[:, 2] = 2.0 * z0 - w[:, 2]
    return w
