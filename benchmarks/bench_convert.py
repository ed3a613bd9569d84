"""ORAD-3D conversion speed and memory: build_sft / build_orpo beside reading each frame's files.

(Bags, the conversion of a user's own drives, have their own benchmark: ``bench_bags.py``.)

Generates a synthetic training split (2 sequences x 200 frames at 640x360 by default), then,
in one run on the same files with a warm page cache:

- ``read``: open and read every input file of every frame (image, calib, caption, local_path,
  occupancy; poses.txt once per sequence) -- the floor any converter pays;
- ``build_sft`` (refined language, the default; raw language), ``build_orpo`` (refined);

and prints frames/s and each builder's cost per frame beside ``read``'s. Peak memory (VmHWM of a
child process, minus the same child that only imports) is measured for three world sizes to
show it does not grow with the frame count. Finally the negative mining cost for a
40,000-frame split, and for one long sequence (a bag, an hour at 10 Hz), and the Stage 2
percentile lookup among 40,000 pooled drives, on synthetic trajectories.

Usage: python benchmarks/bench_convert.py [--frames 200] [--scenes 2] [--width 640 --height 360]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offroad_vla_training.data.synthetic import generate_world  # noqa: E402
from offroad_vla_training.language.motion import MotionPool  # noqa: E402
from offroad_vla_training.records import build_orpo  # noqa: E402
from offroad_vla_training.records import build_sft  # noqa: E402
from offroad_vla_training.records import preference  # noqa: E402


def read_inputs(root: Path, split: str) -> int:
    """Read every byte of every input file a record needs; returns the number of frames."""
    frames = 0
    for seq in sorted((root / split).iterdir()):
        (seq / 'poses.txt').read_bytes()
        for image in sorted((seq / 'image_data').iterdir()):
            ts = image.stem
            image.read_bytes()
            for path in (seq / 'calib' / f'{ts}.txt', seq / 'scene_data' / f'{ts}.txt',
                         seq / 'local_path' / f'{ts}.json', seq / 'occupancy' / f'{ts}.npy'):
                if path.exists():
                    path.read_bytes()
            frames += 1
    return frames


def timed(fn, repeat: int = 3) -> float:
    best = float('inf')
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def peak_rss_mb(argv, only_import: bool = False) -> float:
    """Peak RSS (MB) of a child running a builder's main(argv)."""
    module = 'build_orpo' if 'orpo' in argv[0] else 'build_sft'
    # VmHWM (peak resident set of this process image; ru_maxrss would also count the
    # interpreter the venv's .pth bootstrapper re-executes from).
    # The import-only child imports every module a run imports (the readers import scipy
    # lazily), so the difference is what the run holds, not code.
    code = (
        f'from offroad_vla_training import {module} as m\n'
        'import offroad_vla_training.data.orad3d, offroad_vla_training.language.refine_llm\n'
        + ('' if only_import else f'm.main({argv[1:]!r})\n')
        + "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0])\n")
    env = dict(os.environ, OMP_NUM_THREADS='1', PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                         check=True, cwd=REPO)
    return int(out.stdout.strip().splitlines()[-1]) / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=200)
    parser.add_argument('--scenes', type=int, default=2)
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=360)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix='bench_convert_') as tmp:
        tmp = Path(tmp)
        root = tmp / 'ORAD-3D'
        start = time.perf_counter()
        generate_world(root, scenes={'training': args.scenes}, frames=args.frames, seed=0,
                       width=args.width, height=args.height, splits=('training',))
        print(f'generated {args.scenes} x {args.frames} frames at {args.width}x{args.height} '
              f'in {time.perf_counter() - start:.1f} s')
        n = read_inputs(root, 'training')  # warms the page cache for everyone below
        common = ['--dataset', str(root), '--split', 'training', '--no-progress']
        out = tmp / 'out.jsonl'
        t_read = timed(lambda: read_inputs(root, 'training'))
        runs = {
            'build_sft refined': lambda: build_sft.main(common + ['--out', str(out)]),
            'build_sft raw': lambda: build_sft.main(common + ['--out', str(out),
                                                              '--language', 'raw']),
            'build_orpo refined': lambda: build_orpo.main(common + ['--out', str(out)]),
        }
        devnull = open(os.devnull, 'w')
        stderr, sys.stderr = sys.stderr, devnull
        try:
            times = {name: timed(fn) for name, fn in runs.items()}
        finally:
            sys.stderr = stderr
            devnull.close()
        print(f'\n{n} frames (every frame is read; frames without 4 s of future are skipped)')
        print(f'{"":22s} {"frames/s":>10s} {"ms/frame":>9s} {"ratio to read":>14s}')
        print(f'{"read input files":22s} {n / t_read:10.0f} {1e3 * t_read / n:9.3f} '
              f'{1.0:14.2f}')
        for name, t in times.items():
            print(f'{name:22s} {n / t:10.0f} {1e3 * t / n:9.3f} {t / t_read:14.2f}')

        # Peak memory vs frame count: the same builders on worlds of 4x and 16x the frames (more
        # sequences of the same length; small images, which records never decode anyway).
        # build_orpo holds one sequence's metadata, so its peak follows the longest sequence;
        # the refiner's pool holds five numbers per frame.
        print('\npeak RSS above an import-only child (MB):')
        print(f'{"":22s}' + ''.join(f'{f"{k * 100} frames":>14s}' for k in (2, 8, 32)))
        sizes = {}
        for scenes in (2, 8, 32):
            world = tmp / f'mem{scenes}' / 'ORAD-3D'
            generate_world(world, scenes={'training': scenes}, frames=100, seed=1, width=160,
                           height=90, splits=('training',))
            sizes[scenes] = world
        for name in ('build_sft', 'build_orpo'):
            base = peak_rss_mb([name], only_import=True)
            row = []
            for frames, world in sizes.items():
                argv = [name, '--dataset', str(world), '--split', 'training', '--no-progress',
                        '--out', str(tmp / f'{name}{frames}.jsonl')]
                row.append(peak_rss_mb(argv) - base)
            print(f'{name:22s}' + ''.join(f'{v:14.1f}' for v in row))

    # Negative mining at the scale of ORAD-3D training (39,489 frames, 100 sequences) and for
    # a bag, one long sequence cut into scene windows (preference.SCENE_WINDOW_S): the one
    # search, whose cost per frame must not grow with the drive's length.
    rng = np.random.default_rng(0)

    def drive(frames: int) -> tuple:
        t = np.arange(1, 9)[None, :] * 0.5
        s = rng.uniform(2, 8, (frames, 1)) * t
        paths = np.stack([0.5 * rng.normal(0, 0.05, (frames, 1)) * s ** 2, s,
                          rng.normal(0, 0.05, (frames, 1)) * s], axis=2)
        return paths, np.arange(frames) * 0.1  # 10 Hz

    seq, times = drive(400)
    t_400 = timed(lambda: preference.negatives(seq, times), repeat=3)
    print(f'\nnegative mining: 400-frame sequence {1e3 * t_400:.1f} ms; a 40,000-frame split as '
          f'100 x 400 frames: ~{100 * t_400:.1f} s')
    print(f'{"bag frames":>10s} {"s":>7s} {"us/frame":>9s}')
    for frames in (6000, 36000):
        paths, times = drive(frames)
        t = timed(lambda: preference.negatives(paths, times), repeat=1)
        print(f'{frames:10d} {t:7.2f} {1e6 * t / frames:9.0f}')

    # Stage 2 at the same scale: percentiles among 40,000 pooled drives in 100 sequences for
    # one 400-frame sequence (the k-d tree is built on the first query).
    pool = MotionPool()
    paths = np.cumsum(rng.normal(size=(40_000, 8, 3)) * [0.5, 2.0, 0.2], axis=1)
    for i, chunk in enumerate(np.array_split(paths, 100)):
        pool.add_many(f's{i}', chunk)
    motions = pool.add_many('probe', paths[:400])
    pool.percentiles_many(motions[:10], 'probe')
    t_pool = timed(lambda: pool.percentiles_many(motions, 'probe'), repeat=3)
    print(f'\nStage 2 percentiles, 40,400 pooled drives: {1e6 * t_pool / 400:.0f} us per frame; '
          f'a 40,000-frame split: ~{100 * t_pool:.1f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
