"""Speed of the synthetic world generator (issue target: 2 drives x 200 frames at 640x360 in
under a minute on this machine).

    .venv/bin/python benchmarks/bench_synthetic.py [--frames 200] [--width 640 --height 360]

Prints wall and CPU seconds and frames per second for the ORAD-3D files alone and with the
MCAP bags too (raw images), and their ratio, measured in the same run.
"""
import argparse
import shutil
import tempfile
import time
from pathlib import Path

from offroad_vla_training.data.synthetic import generate_world


def run(out: Path, frames: int, width: int, height: int, bags: bool) -> tuple:
    wall, cpu = time.perf_counter(), time.process_time()
    generate_world(out / 'ORAD-3D', scenes={'training': 2}, frames=frames, seed=0,
                   width=width, height=height, splits=('training',),
                   bags_dir=(out / 'bags') if bags else None)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=200)
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=360)
    args = parser.parse_args()
    n = 2 * args.frames
    tmp = Path(tempfile.mkdtemp(prefix='bench_synthetic_'))
    try:
        plain = run(tmp / 'plain', args.frames, args.width, args.height, bags=False)
        bags = run(tmp / 'bags', args.frames, args.width, args.height, bags=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f'2 drives x {args.frames} frames at {args.width}x{args.height}')
    for name, (wall, cpu) in (('ORAD-3D files', plain), ('ORAD-3D + MCAP bags', bags)):
        print(f'  {name:20s} wall {wall:6.1f} s  cpu {cpu:6.1f} s  {n / wall:6.1f} frames/s')
    print(f'  bags / files wall ratio: {bags[0] / plain[0]:.2f}')
    print(f'  target: under 60 s wall -> {"met" if plain[0] < 60 else "MISSED"}')


if __name__ == '__main__':
    main()
