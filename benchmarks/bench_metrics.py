"""Benchmark: all metrics for the 12,164 frames of the ORAD-3D test split on one core.

Per frame: planar L2 (three conventions), failure check, S_trav on a 100x100x16 occupancy grid
(BEV labels, clearances, Risk, r_bad) and S_z, through ``MetricsAccumulator.add`` exactly as an
evaluation uses it. Measured side by side, interleaved in rounds so load from other processes
hits both alike:

- ``metrics``: the whole per-frame metric cost;
- ``bare EDT``: one ``scipy.ndimage.distance_transform_edt`` of the same frame's BEV
  traversable mask (the obvious way to get clearances), masks precomputed;
- ``straightforward``: lowest-voxel BEV with argmax, whole-grid EDT, then the same sampling
  (timed on ``--straightforward-frames`` frames and extrapolated, as printed).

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
from scipy import ndimage  # noqa: E402

from offroad_vla_training import metrics as M  # noqa: E402


def make_grid(rng: np.random.Generator) -> np.ndarray:
    nx, ny, nz = M.GRID_SHAPE
    occ = np.full(M.GRID_SHAPE, M.EMPTY_LABEL, dtype=np.uint8)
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
    occ[rng.random((nx, ny)) < 0.03] = M.EMPTY_LABEL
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


def straightforward(pred, gt, occ) -> tuple:
    """The obvious implementation: argmax BEV, whole-grid EDT, then sampling."""
    occupied = occ != M.EMPTY_LABEL
    lowest = occupied.argmax(axis=2)
    label = np.take_along_axis(occ, lowest[..., None], axis=2)[..., 0]
    nt = np.isin(label, M.NON_TRAVERSABLE_LABELS) & occupied.any(axis=2)
    clear_map = (ndimage.distance_transform_edt(~nt) * M.GRID_RESOLUTION if nt.any()
                 else np.full(nt.shape, np.inf))
    samples, _ = M.densify(pred, step=0.25)
    ij = np.floor((samples[:, :2] - M.GRID_ORIGIN[:2]) / M.GRID_RESOLUTION).astype(int)
    inside = (ij >= 0).all(axis=1) & (ij[:, 0] < nt.shape[0]) & (ij[:, 1] < nt.shape[1])
    clear = np.full(len(samples), np.inf)
    clear[inside] = clear_map[ij[inside, 0], ij[inside, 1]]
    if not inside.any():
        s_trav = math.nan
    else:
        risk = np.exp(-3.0 * np.sort(clear[inside])[:20]).mean()
        pair = inside[:-1] & inside[1:]
        seg = np.linalg.norm(np.diff(samples[:, :2], axis=0), axis=1)[pair]
        r_bad = []
        for d in (0.0, 0.5, 1.0):
            bad = (clear < d) | (clear == 0)
            seg_bad = (bad[:-1] | bad[1:])[pair]
            r_bad.append(seg[seg_bad].sum() / seg.sum() if seg.sum() > 0 else 0.0)
        s_trav = min(max(1 - risk, 0), 1) * max(0.0, 1 - np.mean(r_bad))
    l2 = {c: M.planar_l2(pred, gt, convention=c) for c in M.L2_CONVENTIONS}
    s_z = M.elevation_consistency(pred, gt)
    return s_trav, s_z, l2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--frames', type=int, default=12164)
    parser.add_argument('--pool', type=int, default=128, help='distinct occupancy grids')
    parser.add_argument('--rounds', type=int, default=4, help='interleaved timing rounds')
    parser.add_argument('--straightforward-frames', type=int, default=2000)
    parser.add_argument('--no-pin', action='store_true', help='do not pin to one CPU core')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    if not args.no_pin and hasattr(os, 'sched_setaffinity'):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        print(f'pinned to CPU core {core}')

    rng = np.random.default_rng(args.seed)
    grids = [make_grid(rng) for _ in range(args.pool)]
    masks = [M.bev_nontraversable(g) for g in grids]
    traversable = [~m for m in masks]
    preds = [make_path(rng) for _ in range(args.frames)]
    gts = [p + np.concatenate([rng.normal(0, 0.5, (len(p), 2)), rng.normal(0, 0.1, (len(p), 1))],
                              axis=1) for p in preds]
    print(f'{args.frames} frames, {args.pool} distinct 100x100x16 grids, 8-point paths')

    acc = M.MetricsAccumulator()
    # Wall and CPU seconds: on a shared machine CPU time is the fairer measure of our cost.
    t_metrics = t_edt = c_metrics = c_edt = 0.0
    bounds = np.linspace(0, args.frames, args.rounds + 1).astype(int)
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        start, cpu = time.perf_counter(), time.process_time()
        for i in range(lo, hi):
            acc.add(preds[i], gts[i], occupancy=grids[i % args.pool])
        t_metrics += time.perf_counter() - start
        c_metrics += time.process_time() - cpu
        start, cpu = time.perf_counter(), time.process_time()
        for i in range(lo, hi):
            ndimage.distance_transform_edt(traversable[i % args.pool])
        t_edt += time.perf_counter() - start
        c_edt += time.process_time() - cpu
    result = acc.result()

    n_sf = min(args.straightforward_frames, args.frames)
    start = time.perf_counter()
    reference = [straightforward(preds[i], gts[i], grids[i % args.pool])[0] for i in range(n_sf)]
    t_sf = (time.perf_counter() - start) * args.frames / max(n_sf, 1)
    worst = 0.0  # untimed agreement check
    for i, s_trav in enumerate(reference):
        fast = M.traversability_compliance(preds[i], grids[i % args.pool])
        if not (math.isnan(s_trav) and math.isnan(fast)):
            worst = max(worst, abs(s_trav - fast))

    per = 1e3 / args.frames
    print(f"S_trav mean {result['s_trav']['mean']:.3f} (undefined "
          f"{result['s_trav']['num_undefined']}), S_z mean {result['s_z']['mean']:.3f}, "
          f"L2 avg {result['l2']['window']['avg']:.3f} m")
    print(f'metrics          {t_metrics:7.2f} s wall ({c_metrics:5.2f} s CPU)  '
          f'{t_metrics * per:6.3f} ms/frame  {args.frames / t_metrics:8.0f} frames/s')
    print(f'bare EDT         {t_edt:7.2f} s wall ({c_edt:5.2f} s CPU)  '
          f'{t_edt * per:6.3f} ms/frame')
    print(f'straightforward  {t_sf:7.2f} s wall                {t_sf * per:6.3f} ms/frame  '
          f'(timed on {n_sf} frames, scaled to {args.frames})')
    print(f'ratio metrics / bare EDT        {t_metrics / t_edt:5.2f} wall, '
          f'{c_metrics / c_edt:5.2f} CPU  (target < 1.5)')
    print(f'ratio straightforward / metrics {t_sf / t_metrics:5.2f} wall')
    print(f'max |S_trav fast - straightforward| on {n_sf} frames: {worst:.2e}')


if __name__ == '__main__':
    main()
