"""95 % bootstrap intervals over test scenes, for one run and for the difference of two.

Frames of one drive are near-copies of each other, so resampling frames would pretend to far
more evidence than a test split holds. Here the unit is the scene (``sequence`` of a
``predictions.jsonl`` row): each bootstrap draw picks as many scenes as there are, with
replacement, and every frame of a picked scene counts as often as its scene was picked. The
statistics are the run's own (``metrics.MetricsAccumulator`` aggregation, recomputed from the
per-frame fields ``evaluate`` writes):

- ``l2_avg``: mean over frames of ``l2_window`` at 1, 2 and 3 s (each horizon over the frames
  where it is defined), then the mean of the three;
- ``failure_rate``: frames with ``failure`` true over all frames (parse failures included);
- ``s_trav``, ``s_z``: means over the frames where they are defined.

A paired interval (:func:`paired_intervals`) uses the same draw of scenes for both runs, on
the frames they share, so a run against itself gives exactly 0. Intervals are percentile
intervals (2.5 %, 97.5 %) of the draws where the statistic is defined; the seed is fixed.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.common.jsonl import read_jsonl

METRICS = ('l2_avg', 'failure_rate', 's_trav', 's_z')
LOWER_IS_BETTER = {'l2_avg': True, 'failure_rate': True, 's_trav': False, 's_z': True}
HORIZONS = ('1s', '2s', '3s')
DEFAULT_RESAMPLES = 2000
DEFAULT_SEED = 0
DEFAULT_LEVEL = 0.95


def read_rows(run) -> List[dict]:
    """The rows of ``<run>/predictions.jsonl`` (``run`` may also be the file itself)."""
    path = Path(run)
    if path.is_dir():
        path = path / 'predictions.jsonl'
    return read_jsonl(path)


def _value(v) -> float:
    return math.nan if v is None else float(v)


def _columns(rows: Sequence[dict], convention: str = 'window') -> Dict[str, Tuple]:
    """Per metric: ``(values (F, H), defined (F, H))`` arrays, H components averaged after
    their ratio (3 horizons for L2, 1 otherwise)."""
    n = len(rows)
    l2 = np.full((n, len(HORIZONS)), math.nan)
    fail = np.zeros((n, 1))
    trav = np.full((n, 1), math.nan)
    s_z = np.full((n, 1), math.nan)
    for i, row in enumerate(rows):
        per = row.get(f'l2_{convention}') or {}
        l2[i] = [_value(per.get(h)) for h in HORIZONS]
        fail[i, 0] = 1.0 if row.get('failure', row.get('pred') is None) else 0.0
        trav[i, 0] = _value(row.get('s_trav'))
        s_z[i, 0] = _value(row.get('s_z'))
    out = {}
    for name, values in (('l2_avg', l2), ('failure_rate', fail), ('s_trav', trav),
                         ('s_z', s_z)):
        defined = np.isfinite(values)
        out[name] = (np.where(defined, values, 0.0), defined.astype(np.float64))
    return out


def _scene_index(rows: Sequence[dict]) -> Tuple[np.ndarray, List[str]]:
    scenes: Dict[str, int] = {}
    index = np.empty(len(rows), dtype=np.int64)
    for i, row in enumerate(rows):
        scene = f'{row.get("split", "")}/{row.get("sequence", "")}'
        index[i] = scenes.setdefault(scene, len(scenes))
    return index, list(scenes)


def _scene_sums(columns: Dict[str, Tuple], index: np.ndarray, num_scenes: int
                ) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """Per metric: per-scene sums of values and of defined counts, ``(S, H)`` each."""
    out = {}
    for name, (values, defined) in columns.items():
        num = np.zeros((num_scenes, values.shape[1]))
        den = np.zeros((num_scenes, values.shape[1]))
        np.add.at(num, index, values)
        np.add.at(den, index, defined)
        out[name] = (num, den)
    return out


def _statistic(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Mean over components of num/den (NaN where a component has no defined frame)."""
    with np.errstate(invalid='ignore', divide='ignore'):
        ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), math.nan)
    return ratio.mean(axis=-1)


def scene_counts(num_scenes: int, resamples: int = DEFAULT_RESAMPLES,
                 seed: int = DEFAULT_SEED) -> np.ndarray:
    """``(B, S)`` how often each scene is picked in each of ``B`` draws (fixed seed)."""
    if resamples < 1:
        raise ValueError(f'resamples must be >= 1, got {resamples}')
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, num_scenes, size=(resamples, num_scenes))
    counts = np.zeros((resamples, num_scenes))
    np.add.at(counts, (np.arange(resamples)[:, None], picks), 1.0)
    return counts


def _draws(sums, counts: np.ndarray) -> Dict[str, np.ndarray]:
    return {name: _statistic(np.einsum('bs,sh->bh', counts, num),
                             np.einsum('bs,sh->bh', counts, den))
            for name, (num, den) in sums.items()}


def _interval(point: float, draws: np.ndarray, level: float) -> dict:
    good = draws[np.isfinite(draws)]
    tail = 100.0 * (1.0 - level) / 2.0
    if not math.isfinite(point) or not good.size:
        lo = hi = math.nan
    else:
        lo, hi = (float(v) for v in np.percentile(good, [tail, 100.0 - tail]))
    return {'value': point, 'low': lo, 'high': hi, 'num_draws': int(good.size)}


def point_estimates(rows: Sequence[dict], convention: str = 'window') -> Dict[str, float]:
    """The four statistics on all frames (what ``metrics.json`` reports)."""
    index, scenes = _scene_index(rows)
    sums = _scene_sums(_columns(rows, convention), index, len(scenes))
    return {name: float(_statistic(num.sum(axis=0), den.sum(axis=0)))
            for name, (num, den) in sums.items()}


def run_intervals(rows: Sequence[dict], resamples: int = DEFAULT_RESAMPLES,
                  seed: int = DEFAULT_SEED, level: float = DEFAULT_LEVEL,
                  convention: str = 'window') -> dict:
    """Scene-bootstrap intervals of one run's statistics.

    Returns ``{metric: {value, low, high, num_draws}, 'num_frames', 'num_scenes',
    'resamples', 'seed', 'level'}``.
    """
    rows = list(rows)
    if not rows:
        raise ValueError('no frames to bootstrap')
    index, scenes = _scene_index(rows)
    sums = _scene_sums(_columns(rows, convention), index, len(scenes))
    points = {name: float(_statistic(num.sum(axis=0), den.sum(axis=0)))
              for name, (num, den) in sums.items()}
    draws = _draws(sums, scene_counts(len(scenes), resamples, seed))
    out = {name: _interval(points[name], draws[name], level) for name in METRICS}
    out.update(num_frames=len(rows), num_scenes=len(scenes), resamples=resamples, seed=seed,
               level=level)
    return out


def paired_intervals(rows_a: Sequence[dict], rows_b: Sequence[dict],
                     resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                     level: float = DEFAULT_LEVEL, convention: str = 'window') -> dict:
    """Intervals of ``a - b`` for each statistic, on the frames both runs scored (matched by
    ``key``), with one draw of scenes for both.

    Returns ``{metric: {value, low, high, num_draws}, 'num_frames', 'num_scenes',
    'num_only_a', 'num_only_b', ...}``.

    Raises:
        ValueError: when the runs share no frame.
    """
    by_key_b = {r['key']: r for r in rows_b}
    shared_a = [r for r in rows_a if r['key'] in by_key_b]
    if not shared_a:
        raise ValueError('the two runs share no frame')
    shared_b = [by_key_b[r['key']] for r in shared_a]
    index, scenes = _scene_index(shared_a)
    sums_a = _scene_sums(_columns(shared_a, convention), index, len(scenes))
    sums_b = _scene_sums(_columns(shared_b, convention), index, len(scenes))
    counts = scene_counts(len(scenes), resamples, seed)
    draws_a, draws_b = _draws(sums_a, counts), _draws(sums_b, counts)
    out = {}
    for name in METRICS:
        pa = float(_statistic(sums_a[name][0].sum(axis=0), sums_a[name][1].sum(axis=0)))
        pb = float(_statistic(sums_b[name][0].sum(axis=0), sums_b[name][1].sum(axis=0)))
        out[name] = _interval(pa - pb, draws_a[name] - draws_b[name], level)
        out[name].update(a=pa, b=pb)
    keys_a = {r['key'] for r in rows_a}
    out.update(num_frames=len(shared_a), num_scenes=len(scenes),
               num_only_a=len(keys_a) - len(shared_a),
               num_only_b=len(set(by_key_b) - keys_a), resamples=resamples, seed=seed,
               level=level)
    return out


def verdict(diff: dict, metric: str) -> str:
    """``better`` / ``worse`` when the whole interval of ``a - b`` lies on one side of 0
    (taking the metric's direction into account), ``not separated`` otherwise."""
    lo, hi = diff['low'], diff['high']
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 'undefined'
    lower = LOWER_IS_BETTER[metric]
    if hi < 0:
        return 'better' if lower else 'worse'
    if lo > 0:
        return 'worse' if lower else 'better'
    return 'not separated'


def format_interval(entry: Optional[dict], digits: int = 2, scale: float = 1.0) -> str:
    """``1.23 [1.01, 1.45]`` (``n/a`` for an undefined value)."""
    if not entry or not math.isfinite(entry.get('value', math.nan)):
        return 'n/a'
    text = f'{scale * entry["value"]:.{digits}f}'
    if math.isfinite(entry.get('low', math.nan)):
        text += f' [{scale * entry["low"]:.{digits}f}, {scale * entry["high"]:.{digits}f}]'
    return text
