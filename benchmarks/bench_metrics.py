"""Benchmark: all metrics for the 12,164 frames of the ORAD-3D test split on one core (target:
under 10 s).

Per frame: planar L2 (three conventions), failure check, S_trav on a 100x100x16 occupancy grid
(BEV labels, clearances, Risk, r_bad) and S_z, through ``MetricsAccumulator.add`` exactly as an
evaluation uses it. Wall and CPU seconds are printed: on a shared machine CPU time is the fairer
measure.

Grids come from a pool of ``--pool`` random terrains (road/grass ground at varying height,
rocks, water pools, vegetation above ground) cycled over the frames; paths are random 8-point
trajectories of 10-40 m with GT nearby.

    python benchmarks/bench_metrics.py            # full 12,164 frames
    python benchmarks/bench_metrics.py --frames 2000
"""
from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np  # noqa: E402

from offroad_vla_training.data import occupancy as G  # noqa: E402
from offroad_vla_training.evaluation import metrics as M  # noqa: E402


def make_grid(rng: np.random.Generator) -> np.ndarray:
    nx, ny, nz = G.GRID_SHAPE
    occ = np.full(G.GRID_SHAPE, G.EMPTY_LABEL, dtype=np.uint8)
    xs, ys = np.meshgrid(np.arange(nx), np.arange(ny), indexing='ij')
    ground = (5 + 2 * np.sin(xs / 17.0 + rng.uniform(0, 6)) + ys * rng.uniform(-0.03, 0.03))
    ground = np.clip(ground.astype(int), 0, nz - 4)
    labels = np.where(rng.random((nx, ny)) < 0.3, 6, 0).astype(np.uint8)
    road = np.abs(xs - 50 - 10 * np.sin(ys / 30.0 + rng.uniform(0, 6))) < rng.uniform(6, 14)
    labels[road] = 1
    for _ in range(int(rng.integers(3, 15))):  # rocks and water pools
        cx, cy, r = rng.integers(0, nx), rng.integers(0, ny), rng.uniform(0.5, 6)
        blob = (xs - cx) ** 2 + (ys - cy) ** 2 < r * r
        labels[blob] = rng.choice([4, 7, 5, 2])
    occ[xs, ys, ground] = labels
    tall = rng.random((nx, ny)) < 0.2
    occ[xs[tall], ys[tall], ground[tall] + 1] = 6
    occ[rng.random((nx, ny)) < 0.03] = G.EMPTY_LABEL
    return occ


def make_path(rng: np.random.Generator, n: int = 8) -> np.ndarray:
    length = rng.uniform(10, 40)
    heading, curvature = rng.normal(0, 0.1), rng.normal(0, 0.03)
    pts, x, y, z = [], 0.0, 0.0, 0.0
    for _ in range(n):
        step = length / n
        x += step * math.sin(heading)
        y += step * math.cos(heading)
        z += rng.normal(0, 0.15)
        heading += curvature * step
        pts.append([x, y, z])
    return np.array(pts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--frames', type=int, default=12164)
    parser.add_argument('--pool', type=int, default=128, help='distinct occupancy grids')
    parser.add_argument('--no-pin', action='store_true', help='do not pin to one CPU core')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    if not args.no_pin and hasattr(os, 'sched_setaffinity'):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        print(f'pinned to CPU core {core}')

    rng = np.random.default_rng(args.seed)
    grids = [make_grid(rng) for _ in range(args.pool)]
    preds = [make_path(rng) for _ in range(args.frames)]
    gts = [p + np.concatenate([rng.normal(0, 0.5, (len(p), 2)), rng.normal(0, 0.1, (len(p), 1))],
                              axis=1) for p in preds]
    print(f'{args.frames} frames, {args.pool} distinct 100x100x16 grids, 8-point paths')

    acc = M.MetricsAccumulator()
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(args.frames):
        acc.add(preds[i], gts[i], occupancy=grids[i % args.pool])
    t_metrics, c_metrics = time.perf_counter() - start, time.process_time() - cpu
    result = acc.result()

    per = 1e3 / args.frames
    print(f"S_trav mean {result['s_trav']['mean']:.3f} (undefined "
          f"{result['s_trav']['num_undefined']}), S_z mean {result['s_z']['mean']:.3f}, "
          f"L2 avg {result['l2']['window']['avg']:.3f} m")
    print(f'metrics          {t_metrics:7.2f} s wall ({c_metrics:5.2f} s CPU)  '
          f'{t_metrics * per:6.3f} ms/frame  {args.frames / t_metrics:8.0f} frames/s')
    scale = 12164 / args.frames
    print(f'12,164 frames: {t_metrics * scale:.1f} s wall, {c_metrics * scale:.1f} s CPU '
          f'(target < 10 s)')


if __name__ == '__main__':
    main()
