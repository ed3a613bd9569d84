"""Markdown tables of evaluated runs: the paper's two (planar accuracy, terrain awareness), for
one run or several; the train/serve contract each run followed; answer length and decode time."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.jsonl import read_jsonl
from offroad_vla_training.common.numbers import fixed
from offroad_vla_training.data.frames import SkipReport


def results_markdown(runs: Sequence[tuple], run_info: Optional[dict] = None,
                     report: Optional[SkipReport] = None, convention: str = 'window') -> str:
    """The paper's two tables for one or more ``(name, metrics result)`` runs, with notes."""
    lines = ['# Evaluation results', '']
    if run_info:
        src = run_info.get('source', {})
        what = (f'bag `{src.get("bag")}`' if src.get('kind') == 'bag'
                else f'ORAD-3D `{src.get("root")}` split `{src.get("split")}`'
                if src.get('kind') == 'orad3d' else '')
        if what:
            lines += [f'Frames from {what}; model `{run_info.get("model")}`'
                      + (f', adapter `{run_info["adapter"]}`' if run_info.get('adapter') else '')
                      + (', in-context demos' if run_info.get('baseline') else '')
                      + ('; through planner_node over DDS' if run_info.get('through_node')
                         else '; in-process') + '.', '']
    lines += ['## Planar accuracy', '',
              '| Method | L2 1s (m) | L2 2s (m) | L2 3s (m) | L2 avg (m) | Failure rate (%) |',
              '|---|---:|---:|---:|---:|---:|']
    for name, m in runs:
        l2 = m['l2'][convention]
        lines.append(f'| {name} | {fixed(l2["1s"])} | {fixed(l2["2s"])} | {fixed(l2["3s"])} | '
                     f'{fixed(l2["avg"])} | {fixed(m["failure_rate"], 2, 100.0)} |')
    lines += ['', '## Terrain awareness', '',
              '| Method | S_trav (higher is better) | S_z (lower is better) |', '|---|---:|---:|']
    for name, m in runs:
        lines.append(f'| {name} | {fixed(m["s_trav"]["mean"], 3)} | '
                     f'{fixed(m["s_z"]["mean"], 3)} |')
    lines += ['', '## Conventions and counts', '']
    first = runs[0][1]['parameters'] if runs else {}
    if first:
        lines.append(f'- L2: XY distance per waypoint of the same time index (waypoint i at '
                     f'(i + 1) x {first["l2"]["dt"]:g} s); `{convention}` convention (mean over '
                     'waypoints with time in (T-1, T]); `cumulative` and `point` are in '
                     'metrics.json. avg = mean of 1/2/3 s.')
        lines.append(f'- Failure: no parseable trajectory, or final-waypoint XY L2 > '
                     f'{first["failure"]["threshold_m"]:g} m.')
        trav = first['s_trav']
        lines.append(f'- S_trav: alpha {trav["alpha"]:g}, K {trav["k"]}, D '
                     f'{trav["thresholds"]}, lambda {trav["lam"]:g}; non-traversable labels '
                     f'{trav["non_traversable_labels"]}. S_z: weights {first["s_z"]["weights"]}'
                     f', step {first["s_z"]["step"]:g} m, up to {first["s_z"]["max_dist"]:g} m.')
    for name, m in runs:
        lines.append(f'- {name}: {m["num_frames"]} frames, {m["num_parse_failures"]} without a '
                     f'valid trajectory, {m["num_failures"]} failures; S_trav defined for '
                     f'{m["s_trav"]["num_defined"]} ({m["s_trav"]["num_undefined"]} undefined, '
                     f'{m["s_trav"]["num_without_occupancy"]} without occupancy); S_z defined '
                     f'for {m["s_z"]["num_defined"]}.')
    if report is not None and report.skipped:
        reasons = ', '.join(f'{n} {r}' for r, n in report.counts.most_common())
        lines.append(f'- Frames skipped before evaluation: {report.skipped} ({reasons}).')
    return '\n'.join(lines) + '\n'


def compare_runs(run_dirs: Sequence[Union[str, Path]], out_dir=None) -> str:
    """One table over several runs' ``metrics.json``; written to ``out_dir/comparison.md``.

    Raises:
        ValueError: naming a run folder without a readable metrics.json.
    """
    from offroad_vla_training.evaluation.metrics import from_jsonable

    runs = []
    for run in run_dirs:
        path = Path(run) / 'metrics.json'
        try:
            content = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f'--compare {run}: cannot read {path}: {exc}') from None
        runs.append((content.get('name') or Path(run).name, from_jsonable(content['metrics'])))
    text = results_markdown(runs)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / 'comparison.md', text)
    return text


def decode_costs(folders: Dict[str, Path]) -> str:
    """Mean generated tokens and decode milliseconds per plan of each run (batched
    in-process evaluation on this CPU, so compare them with each other only)."""
    parts = []
    for name, folder in folders.items():
        try:
            rows = read_jsonl(folder / 'predictions.jsonl')
        except (OSError, ValueError):
            continue
        tokens = [r['num_generated_tokens'] for r in rows if r.get('num_generated_tokens')]
        decode = [r['timings']['decode_s'] for r in rows if (r.get('timings') or {}).get(
            'decode_s') is not None]
        if tokens and decode:
            parts.append(f'{name}: {np.mean(tokens):.0f} tokens and '
                         f'{1000 * np.mean(decode):.0f} ms of decoding per plan')
    return ('Answer length and decode time (description included): ' + '; '.join(parts)
            + '.') if parts else ''


def contract_section(contents: Dict[str, dict]) -> List[str]:
    """Which train/serve contract (answer_format.json) each evaluated run followed."""
    lines = ['', '### The train/serve contract each run followed', '',
             'Settings not given to `evaluate` come from the adapter\'s `answer_format.json` '
             '(gaps from the base model\'s); a given one that contradicted it would have been '
             'refused.', '',
             '| Run | Contract | Mode | Format | Waypoints | Decimals | Image pixels | Given |',
             '|---|---|---|---|---:|---:|---:|---|']
    for name, content in contents.items():
        info = (content.get('run') or {}).get('contract') or {}
        settings = info.get('settings') or {}
        source = str(info.get('source', 'not recorded'))
        if source not in ('none', 'not recorded'):
            source = ' + '.join(f'`{Path(part.strip(" ()+")).parent.name}`'
                                for part in source.split('(+'))
        given = ', '.join(f'{k}={v}' for k, v in (info.get('given') or {}).items()) or '-'
        lines.append(f'| {name} | {source} | {settings.get("mode", "?")} | '
                     f'{settings.get("trajectory_format", "text")} | '
                     f'{settings.get("num_waypoints", "?")} | {settings.get("decimals", "?")} | '
                     f'{settings.get("image_max_pixels", "?")} | {given} |')
    return lines
