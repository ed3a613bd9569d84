"""Score evaluation runs next to the image-blind floors on the same frames (diagnostic).

    .venv/bin/python scripts/diagnostics/score_runs.py --records TRAIN_SFT.jsonl RUN [RUN ...]

For each run folder (``evaluate --out``) and for the two floors (mean training trajectory,
straight line at the mean training speed; made on the first run's frames under
``<first run>/../floors_<name>``): L2 avg, failure rate, parse failures, S_trav, and the
balanced accuracy of the trajectory's turn side (clear turns: final waypoint > 1.5 m to one
side) and slope sign (> 0.4 m up or down), plus the description's; and how the final
lateral offset follows the truth (correlation r and the regression gain of prediction on
truth; none for a floor that predicts one offset everywhere); and the final waypoint's error
split into its lateral and forward parts (rms, metres), to see which one makes the failures.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def summary(folder: Path) -> dict:
    from offroad_vla_training.evaluation.directions import direction_agreement
    from offroad_vla_training.evaluation.intervals import read_rows

    content = json.loads((folder / 'metrics.json').read_text())
    m = content['metrics']
    rows = read_rows(folder)
    agree = direction_agreement(rows)

    def get(*keys):
        v = m
        for k in keys:
            if not isinstance(v, dict) or k not in v:
                return None
            v = v[k]
        return v

    l2 = get('l2', 'window', 'avg') or get('l2_avg') or get('l2', 'avg')
    # How the final lateral offset follows the truth: correlation and regression gain.
    pairs = np.array([(r['gt'][-1][0], r['pred'][-1][0]) for r in rows
                      if r.get('pred') and r.get('gt')])
    varies = len(pairs) > 2 and pairs[:, 1].std() > 1e-9
    r_x = float(np.corrcoef(pairs.T)[0, 1]) if varies else None
    gain_x = float(np.polyfit(pairs[:, 0], pairs[:, 1], 1)[0]) if varies else None
    # The final waypoint's error, lateral (x) and forward (y): which one makes the failures.
    final = np.array([np.subtract(r['pred'][-1][:2], r['gt'][-1][:2]) for r in rows
                      if r.get('pred') and r.get('gt')])
    lat_rms, fwd_rms = (np.sqrt(np.mean(final ** 2, axis=0)) if len(final)
                        else (None, None))
    s_trav = m.get('s_trav')
    return {'name': content.get('name', folder.name), 'frames': m.get('num_frames'),
            'l2_avg': l2, 'failure_rate': m.get('failure_rate'),
            'parse_failures': m.get('parse_failure_rate', m.get('num_invalid')),
            's_trav': s_trav.get('mean') if isinstance(s_trav, dict) else s_trav,
            's_z': m.get('s_z'),
            'turn_traj': agree['turn']['trajectory']['balanced_accuracy'],
            'turn_text': agree['turn']['description']['balanced_accuracy'],
            'slope_traj': agree['slope']['trajectory']['balanced_accuracy'],
            'slope_text': agree['slope']['description']['balanced_accuracy'],
            'final_x_r': r_x, 'final_x_gain': gain_x,
            'final_lat_rms': None if lat_rms is None else float(lat_rms),
            'final_fwd_rms': None if fwd_rms is None else float(fwd_rms),
            'clear_turns': agree['turn']['trajectory']['num_frames'],
            'clear_slopes': agree['slope']['trajectory']['num_frames']}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--records', required=True)
    p.add_argument('--no-floors', action='store_true')
    p.add_argument('runs', nargs='+')
    args = p.parse_args(argv)
    from offroad_vla_training.evaluation import floors

    runs = [Path(r) for r in args.runs]
    folders = list(runs)
    if not args.no_floors:
        made = floors.make_floors(args.records, runs[0],
                                  runs[0].parent / f'floors_{runs[0].name}')
        folders += list(made.values())
    out = [summary(f) for f in folders]
    keys = ['l2_avg', 'failure_rate', 's_trav', 'turn_traj', 'turn_text', 'slope_traj',
            'slope_text', 'final_x_r', 'final_x_gain', 'final_lat_rms', 'final_fwd_rms']
    print(f'{"run":48s} ' + ' '.join(f'{k:>11s}' for k in keys))
    for s in out:
        vals = []
        for k in keys:
            v = s[k]
            vals.append(f'{v:11.3f}' if isinstance(v, (int, float)) and v is not None
                        else f'{str(v):>11s}')
        print(f'{s["name"][:48]:48s} ' + ' '.join(vals))
    print(json.dumps(out, indent=1, default=str), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
