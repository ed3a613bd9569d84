"""How the hard-negative defaults were chosen: distances of the chosen negatives to the truth.

For a grid of (lambda_geo, min_dz) at the default exclusion window, on the synthetic world's
training split (the demo's: 8 drives x 200 frames, seed 0; or ``--world ROOT``) and on the
real ORAD-3D frames in ``test/data/orad3d_real`` (``local_path`` target, 8 points by index),
prints the median and p90 of the negatives' mean |dz| and mean XY distance to the ground
truth, the share of frames whose negative is "deceptive" (retrieved, within 1 m in XY and at
least 0.2 m apart in mean |dz|), and how often
the z-flip fallback is used or the frame is dropped. The figures are in the docstring of
``offroad_vla_training.records.preference``.

Usage: python benchmarks/hard_negative_defaults.py [--world ROOT] [--scenes 8 --frames 200]
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offroad_vla_training.data.orad3d import OradDataset, local_path_target  # noqa: E402
from offroad_vla_training.records import preference  # noqa: E402

REAL = REPO / 'test' / 'data' / 'orad3d_real' / 'test_frames_claude_haiku_outputs.jsonl'
EXCLUDE = preference.DEFAULT_EXCLUDE_S
# (lambda_geo, min_dz, exclude_s): the search before exclusion and minimum, lambda_geo at
# min_dz 0.1, min_dz at lambda_geo 0.5.
SETTINGS = ([(1.0, 0.0, 0.0)] + [(lam, 0.1, EXCLUDE) for lam in (0.25, 0.5, 1.0, 2.0)]
            + [(0.5, m, EXCLUDE) for m in (0.0, 0.05, 0.15, 0.2)])
DECEPTIVE_DXY, DECEPTIVE_DZ = 1.0, 0.2  # m: "similar XY, clearly different elevation"


def synthetic_sequences(root: Path):
    for _, keys, waypoints in OradDataset(root).iter_targets('training'):
        yield preference.frame_times([k.rsplit('_', 1)[1] for k in keys]), waypoints


def real_sequences():
    rows = [json.loads(line) for line in REAL.read_text().splitlines() if line.strip()]
    by_sequence = collections.defaultdict(list)
    for row in rows:
        by_sequence[row['sequence']].append(row)
    for seq_rows in by_sequence.values():
        seq_rows.sort(key=lambda r: int(r['timestamp']))
        yield (preference.frame_times([r['timestamp'] for r in seq_rows]),
               np.stack([local_path_target(r['gt_points'], 8) for r in seq_rows]))


def measure(sequences, lam, min_dz, exclude_s):
    kinds, dz, dxy = [], [], []
    for times, waypoints in sequences:
        found = preference.negatives(waypoints, times, lambda_geo=lam, min_dz=min_dz,
                                     exclude_s=exclude_s)
        kinds.extend(found.kind)
        dz.extend(found.dz)
        dxy.extend(found.dxy)
    kinds, dz, dxy = np.array(kinds), np.array(dz), np.array(dxy)
    has = kinds != ''
    q = (lambda v: np.percentile(v[has], [50, 90]) if has.any() else [np.nan] * 2)
    return {'frames': len(kinds), 'dz': q(dz), 'dxy': q(dxy),
            'flip': np.mean(kinds == 'z_flip'), 'drop': np.mean(~has),
            'deceptive': np.mean((kinds == 'hard') & (dxy < DECEPTIVE_DXY)
                                 & (dz >= DECEPTIVE_DZ))}


def noise(sequences, exclude_s):
    """Mean |dz| between adjacent frames (median, p90), between frames within the exclusion
    window of each other (median), and of each frame's own z-flip (p10, median, p90)."""
    adjacent, near, flips = [], [], []
    for times, w in sequences:
        for i in range(len(w)):
            close = np.flatnonzero(np.abs(times - times[i]) < exclude_s)
            near.extend(preference.distances(w[j], w[i])[0] for j in close if j != i)
            if i + 1 < len(w):
                adjacent.append(preference.distances(w[i + 1], w[i])[0])
            flips.append(preference.distances(preference.z_flip(w[i]), w[i])[0])
    return (np.percentile(adjacent, [50, 90]), np.median(near),
            np.percentile(flips, [10, 50, 90]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--world', type=Path, help='an existing synthetic ORAD-3D root')
    parser.add_argument('--scenes', type=int, default=8)
    parser.add_argument('--frames', type=int, default=200)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.world
        if root is None:
            from offroad_vla_training.data.synthetic import generate_world

            root = generate_world(Path(tmp) / 'ORAD-3D', scenes={'training': args.scenes},
                                  frames=args.frames, seed=0, width=64, height=48,
                                  splits=['training'])
        data = {'synthetic': list(synthetic_sequences(root)), 'real': list(real_sequences())}
    for name, sequences in data.items():
        adjacent, near, flips = noise(sequences, EXCLUDE)
        print(f'{name}: {sum(len(t) for t, _ in sequences)} frames in {len(sequences)} '
              f'sequences; mean |dz| of adjacent frames: median {adjacent[0]:.3f}, p90 '
              f'{adjacent[1]:.3f} m; within {EXCLUDE:g} s: median {near:.3f} m; of the z-flip: '
              f'p10 {flips[0]:.3f}, median {flips[1]:.3f}, p90 {flips[2]:.3f} m')
        print('  lambda min_dz excl | dz med p90 | dxy med p90 | deceptive  flip  drop')
        for lam, min_dz, excl in SETTINGS:
            r = measure(sequences, lam, min_dz, excl)
            print(f'  {lam:6.2f} {min_dz:6.2f} {excl:4.1f} | {r["dz"][0]:.3f} {r["dz"][1]:.3f} '
                  f'| {r["dxy"][0]:.2f} {r["dxy"][1]:.2f} | {r["deceptive"]:8.1%} '
                  f'{r["flip"]:5.1%} {r["drop"]:5.1%}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
