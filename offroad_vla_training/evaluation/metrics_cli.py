"""Score real VLM trajectory answers on ORAD-3D with the metrics of DESIGN.md section 5.

Reads ``test_frames_claude_haiku_outputs.jsonl`` (797 real test frames with a commercial VLM's
answers and the ``trajectory_ins`` ground truth), parses each answer leniently, resamples the
ground-truth polyline by index to the answer's waypoint count (the paper's ``local_path``
target) and prints planar L2 under every convention, parse and failure rates (also the rate of
the paper's own regex) and S_z. The real data has no occupancy, so S_trav is not computed.

    python -m offroad_vla_training.metrics_cli
    python -m offroad_vla_training.metrics_cli --real-data test/data/orad3d_real \\
        --out metrics.json --gt-points 8
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from offroad_vla_planner.trajectory import parse_trajectory_lenient
from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.numbers import fixed
from offroad_vla_training.evaluation.metrics import (DEFAULT_FAILURE_THRESHOLD_M,
                                                     MetricsAccumulator, resample_by_index,
                                                     to_jsonable)

ANSWERS_FILE = 'test_frames_claude_haiku_outputs.jsonl'
# The copy in a source checkout's test data (test/data/orad3d_real/README.md says where it is
# from); an installed package has none, so --real-data is needed there.
DEFAULT_REAL_DATA = Path(__file__).resolve().parents[2] / 'test' / 'data' / 'orad3d_real'


def score_answers(path: Path, gt_points: int = 0, dt: float = 0.5,
                  failure_threshold: float = DEFAULT_FAILURE_THRESHOLD_M) -> Dict[str, object]:
    """Score every answer of a ``*_outputs.jsonl`` file; bad rows are skipped and counted.

    ``gt_points`` 0 resamples the ground truth to each answer's length; N > 0 resamples it to
    N points and compares the common prefix.
    """
    acc = MetricsAccumulator(dt=dt, failure_threshold=failure_threshold)
    skipped: Dict[str, int] = {}
    regex_valid = 0
    with_flag = 0
    for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            gt_line = np.asarray(row['gt_points'], dtype=np.float64)
            if gt_line.ndim != 2 or gt_line.shape[1] != 3 or len(gt_line) < 2:
                raise ValueError(f'gt_points has shape {gt_line.shape}')
            text = row.get('output_text') or ''
        except (ValueError, KeyError, TypeError) as exc:
            reason = type(exc).__name__
            skipped[reason] = skipped.get(reason, 0) + 1
            print(f'skipping line {number}: {exc}', file=sys.stderr)
            continue
        if 'valid' in row:
            with_flag += 1
            regex_valid += bool(row['valid'])
        pred = parse_trajectory_lenient(text)
        n = gt_points if gt_points > 0 else (len(pred) if pred is not None else 8)
        acc.add(pred, resample_by_index(gt_line, n), gt_profile=gt_line, key=row.get('key'))
    result = acc.result()
    result['source'] = str(path)
    result['parser'] = 'offroad_vla_planner.trajectory.parse_trajectory_lenient'
    result['gt_target'] = ('local_path resampled by index to the answer length' if
                           gt_points <= 0 else f'local_path resampled by index to {gt_points}')
    result['s_z_gt'] = 'the full local_path polyline'
    result['num_skipped_rows'] = sum(skipped.values())
    result['skipped_reasons'] = skipped
    result['num_regex_valid'] = regex_valid
    result['regex_parse_failure_rate'] = (1 - regex_valid / with_flag) if with_flag else math.nan
    return result


def format_table(result: Dict[str, object]) -> str:
    num = functools.partial(fixed, missing='-')
    lines: List[str] = [f"frames {result['num_frames']}  parsed {result['num_parsed']}  "
                        f"skipped rows {result.get('num_skipped_rows', 0)}",
                        f"{'L2 (m)':<12}{'1s':>8}{'2s':>8}{'3s':>8}{'avg':>8}   n(1s/2s/3s)"]
    for convention, entry in result['l2'].items():
        counts = '/'.join(str(entry['counts'][h]) for h in ('1s', '2s', '3s'))
        values = ''.join(f'{num(entry[h], 3):>8}' for h in ('1s', '2s', '3s', 'avg'))
        lines.append(f'{convention:<12}{values}   {counts}')
    threshold = result['parameters']['failure']['threshold_m']
    regex_rate = result.get('regex_parse_failure_rate', math.nan)
    lines.append(f"parse failure rate   {num(result['parse_failure_rate'], 2, 100.0)} %  "
                 f"(paper regex: {num(regex_rate, 2, 100.0)} %)")
    lines.append(f"failure rate         {num(result['failure_rate'], 2, 100.0)} %  "
                 f"(unparsed or final-waypoint L2 > {threshold:g} m)")
    s_z = result['s_z']
    lines.append(f"S_z (lower better)   {num(s_z['mean'], 3)}  "
                 f"(defined {s_z['num_defined']}, undefined {s_z['num_undefined']})")
    s_trav = result['s_trav']
    lines.append(f"S_trav               {num(s_trav['mean'], 3)}  "
                 f"(no occupancy for {s_trav['num_without_occupancy']} frames)")
    return '\n'.join(lines)


def write_json_atomic(path: Path, data: object) -> None:
    """Write strict JSON (NaN as null) through a temporary file in the same folder."""
    write_text_atomic(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + '\n')


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--real-data', type=Path, default=DEFAULT_REAL_DATA,
                        help=f'folder with {ANSWERS_FILE} (default: %(default)s)')
    parser.add_argument('--answers', default=ANSWERS_FILE,
                        help='answers file name inside --real-data (default: %(default)s)')
    parser.add_argument('--out', type=Path, help='write the full result as JSON here')
    parser.add_argument('--gt-points', type=int, default=0,
                        help='resample GT to this many points (0: the answer length)')
    parser.add_argument('--dt', type=float, default=0.5, help='seconds between waypoints')
    parser.add_argument('--failure-threshold', type=float, default=DEFAULT_FAILURE_THRESHOLD_M,
                        help='final-waypoint L2 (m) above which a frame fails')
    args = parser.parse_args(argv)
    path = args.real_data / args.answers
    if not path.is_file():
        print(f'error: answers file not found: {path}', file=sys.stderr)
        return 2
    if args.gt_points < 0 or not args.dt > 0:
        print('error: --gt-points must be >= 0 and --dt > 0', file=sys.stderr)
        return 2
    result = score_answers(path, gt_points=args.gt_points, dt=args.dt,
                           failure_threshold=args.failure_threshold)
    print(format_table(result))
    if args.out is not None:
        write_json_atomic(args.out, result)
        print(f'wrote {args.out}')
    return 0
