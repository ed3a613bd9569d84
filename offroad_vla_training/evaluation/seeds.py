"""The training-seed spread of the demo's trained arms (``--seeds N``): each arm's metrics in
every seed, their mean and range, and in how many seeds each of the paper's directions holds.

The report passes the evaluation folders of every seed; the scene-bootstrap intervals of the
first seed stay in the report's own sections.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from offroad_vla_training.evaluation.intervals import LOWER_IS_BETTER
from offroad_vla_training.evaluation.metrics import from_jsonable

# key, column header, digits, scale
METRICS = (('l2_avg', 'L2 avg (m)', 2, 1.0),
           ('failure_rate', 'Failure rate (%)', 1, 100.0),
           ('s_trav', 'S_trav', 3, 1.0),
           ('s_z', 'S_z', 3, 1.0))
# The paper's directions counted over seeds: (label, metric, better arm, other arm, paper).
DIRECTIONS = (
    ('Refined vs raw language (SFT) on L2 avg', 'l2_avg', 'SFT, refined language',
     'SFT, raw language', 'paper: 0.97 vs 1.01 m'),
    ('Terrain-aware ORPO vs SFT refined on S_z', 's_z', 'Terrain-aware ORPO',
     'SFT, refined language', 'paper: 0.322 vs 0.428'),
    ('Terrain-aware ORPO vs SFT refined on S_trav', 's_trav', 'Terrain-aware ORPO',
     'SFT, refined language', 'paper: 0.644 vs 0.621'),
    ('ORPO from SFT-refined vs SFT refined on S_z', 's_z', 'ORPO from SFT-refined adapter',
     'SFT, refined language', 'paper: 0.322 vs 0.428'),
    ('ORPO from SFT-refined vs SFT refined on S_trav', 's_trav',
     'ORPO from SFT-refined adapter', 'SFT, refined language', 'paper: 0.644 vs 0.621'),
)
_SPEC = {key: (header, digits, scale) for key, header, digits, scale in METRICS}


def point(metrics: dict, key: str) -> float:
    """One run's value of ``key`` (the conventions of the results table: L2 avg over the
    1/2/3 s windows, failure rate as a fraction, the mean S_trav and S_z)."""
    if key == 'l2_avg':
        value = metrics['l2']['window']['avg']
    elif key == 'failure_rate':
        value = metrics['failure_rate']
    else:
        value = metrics[key]['mean']
    return math.nan if value is None else float(value)


def _cell(values: Sequence[float], digits: int, scale: float) -> str:
    finite = [scale * v for v in values if math.isfinite(v)]
    if not finite:
        return 'n/a'
    mean = sum(finite) / len(finite)
    if len(finite) == 1:
        return f'{mean:.{digits}f}'
    return f'{mean:.{digits}f} ({min(finite):.{digits}f}-{max(finite):.{digits}f})'


def spread_table(per_seed: Dict[str, List[dict]]) -> List[str]:
    """Markdown rows: each arm's mean over its seeds and, in brackets, the lowest and highest
    seed."""
    lines = ['| Arm | Seeds | ' + ' | '.join(h for _, h, _, _ in METRICS) + ' |',
             '|---|---:|' + '---:|' * len(METRICS)]
    for name, runs in per_seed.items():
        cells = [_cell([point(m, key) for m in runs], digits, scale)
                 for key, _, digits, scale in METRICS]
        lines.append(f'| {name} | {len(runs)} | ' + ' | '.join(cells) + ' |')
    return lines


def direction_count(label: str, metric: str, winner: Sequence[Optional[dict]],
                    loser: Sequence[Optional[dict]], paper: str) -> str:
    """One sentence: in how many seeds ``winner`` (the paper's better method) beats ``loser``
    on ``metric``, with the difference of every seed (seed k of one arm against seed k of the
    other: both start from the same base and see the same records; None: a seed not found)."""
    header, digits, scale = _SPEC[metric]
    lower = LOWER_IS_BETTER[metric]
    diffs = []
    for a, b in zip(winner, loser):
        if a is None or b is None:
            continue
        va, vb = point(a, metric), point(b, metric)
        if math.isfinite(va) and math.isfinite(vb):
            diffs.append(scale * (va - vb))
    if not diffs:
        return f'- {label} ({paper}): not measured in any seed.'
    wins = sum(1 for d in diffs if (d < 0 if lower else d > 0))
    listed = ', '.join(f'{d:+.{digits}f}' for d in diffs)
    return (f'- {label} ({paper}): the paper\'s side in {wins} of {len(diffs)} seeds '
            f'(difference per seed {listed}; ' + ('lower' if lower else 'higher')
            + ' is better).')


def _metrics(folder: Path) -> Optional[dict]:
    try:
        return from_jsonable(json.loads((folder / 'metrics.json').read_text())['metrics'])
    except (OSError, ValueError, KeyError):
        return None


def seed_section(arms: Dict[str, List[Path]], floors: Optional[Dict[str, Path]] = None,
                 directions: Sequence[Tuple[str, str, str, str, str]] = DIRECTIONS
                 ) -> List[str]:
    """The report's seed section from the evaluation folders of every seed of each arm: the
    spread table, the image-blind floors beside it (one run each: they do not train), and the
    paper's directions counted over seeds. A seed without a readable ``metrics.json`` is left
    out (the Seeds column says how many were found)."""
    found = {name: [_metrics(folder) for folder in folders] for name, folders in arms.items()}
    per_seed = {name: [m for m in runs if m is not None] for name, runs in found.items()}
    per_seed = {name: runs for name, runs in per_seed.items() if runs}
    seeds = max((len(folders) for folders in arms.values()), default=0)
    lines = ['', f'## Over training seeds ({seeds} per arm)', '',
             'Each trained arm was trained and evaluated once per training seed (same base, '
             'records and steps); the first seed is the run the tables above show. Mean over '
             'seeds, lowest-highest seed in brackets.', '']
    rows = dict(per_seed)
    for name, folder in (floors or {}).items():
        metrics = _metrics(folder)
        if metrics is not None:
            rows[name] = [metrics]
    lines += spread_table(rows)
    lines.append('')
    for label, metric, winner, loser, paper in directions:
        if winner in per_seed and loser in per_seed:
            lines.append(direction_count(label, metric, found[winner], found[loser], paper))
    return lines
