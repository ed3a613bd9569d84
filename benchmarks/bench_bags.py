"""An hour of driving -> SFT records and ORPO pairs, extrapolated from a few minutes of it.

    .venv/bin/python benchmarks/bench_bags.py [--minutes 1 3] [--width 640 --height 480]
                                              [--kinds jpeg raw]

Writes drives of two lengths (camera at 10 Hz with CameraInfo, Odometry at 50 Hz; speed,
curvature and grade varying along the drive), once with ``CompressedImage`` JPEG frames and
once with raw ``Image`` bgr8 frames. For each drive, every run in a fresh process and a fresh
output folder (so every image is written):

- floor: ``rosbags.rosbag2.Reader.messages()`` over every message, nothing decoded: the cost of
  reading the bag at all, for context;
- ``build_sft --bag`` (the defaults: refined language, so a geometry pass and a records pass);
- ``build_orpo --bag`` (the defaults).

It prints wall seconds, the cost per frame of the short drive and the cost of each extra frame
of the long one (equal when the cost per frame is constant), the hour (36,000 frames)
extrapolated from them in wall seconds, against the targets (SFT: JPEG < 2 min, raw < 5 min;
ORPO < 2 min), and in CPU seconds of all the run's threads (what it costs on a machine shared
with other work: wall time there depends on the load), and each run's peak memory (VmHWM) at
both lengths, which must not grow with the drive.
Bags are read from a warm page cache (an hour of raw frames, ~33 GB, would come from disk).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offroad_vla_training.data.bag_writer import BagWriter, Messages  # noqa: E402

HOUR_FRAMES = 36_000
TARGETS_S = {('sft', 'jpeg'): 120, ('sft', 'raw'): 300, ('orpo', 'jpeg'): 120,
             ('orpo', 'raw'): None}


def camera_images(n: int, width: int, height: int, seed: int = 0):
    """Smooth, textured frames (JPEG costs like camera images, unlike pure noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8),
                      (width, height), interpolation=cv2.INTER_CUBIC)
    grain = rng.integers(0, 12, (height, width, 3), dtype=np.uint8)
    for i in range(n):
        yield np.roll(base, 3 * i, axis=1) + grain


def write_drive(path: Path, seconds: float, width: int, height: int, kind: str) -> None:
    """A drive whose speed, curvature and grade keep changing, so frames differ in motion as
    on a real drive (a constant arc gives every frame the same motion)."""
    import cv2

    msgs = Messages()
    n_img = int(seconds * 10)
    images = camera_images(n_img, width, height)
    K = [[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]]
    t0 = 1_700_000_000_000_000_000
    steps = int(seconds * 50) + 1
    t = np.arange(steps) / 50
    speed = 5.0 + 1.5 * np.sin(2 * np.pi * t / 17)
    kappa = 0.03 * np.sin(2 * np.pi * t / 23)
    grade = 0.05 * np.sin(2 * np.pi * t / 31)
    yaw = np.concatenate([[0.0], np.cumsum(kappa * speed / 50)[:-1]])
    ds = speed / 50
    xyz = np.stack([np.cumsum(ds * np.cos(yaw)), np.cumsum(ds * np.sin(yaw)),
                    np.cumsum(ds * grade)], axis=1) - [ds[0], 0.0, 0.0]
    with BagWriter(path) as bag:
        next_img = 0
        for i in range(steps):
            ns = t0 + i * 20_000_000
            q = (0.0, 0.0, np.sin(yaw[i] / 2), np.cos(yaw[i] / 2))
            bag.write('/odom', 'nav_msgs/msg/Odometry', ns, msgs.odometry(ns, tuple(xyz[i]), q))
            if i % 5 == 0 and next_img < n_img:
                bgr = next(images)
                stamp = ns + 1_000_000
                if kind == 'jpeg':
                    ok, jpg = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    bag.write('/camera/image_raw/compressed', 'sensor_msgs/msg/CompressedImage',
                              stamp, msgs.compressed_image(stamp, jpg.tobytes()))
                else:
                    bag.write('/camera/image_raw', 'sensor_msgs/msg/Image', stamp,
                              msgs.image(stamp, bgr, encoding='bgr8'))
                bag.write('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', stamp,
                          msgs.camera_info(stamp, K, width, height))
                next_img += 1


FLOOR = '''
from rosbags.rosbag2 import Reader
with Reader({bag!r}) as reader:
    n = sum(1 for _ in reader.messages())
'''
BUILD = '''
import contextlib, io
from offroad_vla_training import {module} as m
with contextlib.redirect_stderr(io.StringIO()):
    code = m.main({argv!r})
assert code == 0, code
'''


def run_child(code: str) -> tuple:
    """(wall s, CPU s of all its threads, peak RSS MB) of ``code`` in a fresh interpreter,
    imports not counted in the times (they are done before the clock starts)."""
    script = ('import time, offroad_vla_training.data.bags, offroad_vla_training.build_orpo\n'
              't, c = time.perf_counter(), time.process_time()\n' + code +
              '\nprint(time.perf_counter() - t, time.process_time() - c)\n'
              "print([l.split()[1] for l in open('/proc/self/status') "
              "if l.startswith('VmHWM')][0])\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, '-c', script], env=env, capture_output=True,
                         text=True, cwd=REPO)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    wall, cpu, rss = out.stdout.split()[-3:]
    return float(wall), float(cpu), int(rss) / 1024


def measure(bag: Path, work: Path) -> dict:
    found = {'floor': run_child(FLOOR.format(bag=str(bag)))}
    for module in ('sft', 'orpo'):
        out = Path(tempfile.mkdtemp(dir=work))
        argv = ['--bag', str(bag), '--out', str(out / f'{module}.jsonl'), '--no-progress']
        found[module] = run_child(BUILD.format(module=f'build_{module}', argv=argv))
        shutil.rmtree(out)
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--minutes', type=float, nargs=2, default=(1.0, 3.0),
                        metavar=('SHORT', 'LONG'))
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=480)
    parser.add_argument('--kinds', nargs='+', choices=('jpeg', 'raw'), default=['jpeg', 'raw'])
    parser.add_argument('--work', help='folder for the drives (default: a temp folder)')
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix='bench_bags_'))
    work.mkdir(parents=True, exist_ok=True)
    print(f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; drives of '
          f'{args.minutes[0]:g} and {args.minutes[1]:g} min, {args.width}x{args.height}, camera '
          f'10 Hz, odometry 50 Hz; an hour is {HOUR_FRAMES} frames')
    try:
        for kind in args.kinds:
            runs = {}
            for minutes in args.minutes:
                bag = work / f'{kind}_{minutes:g}min'
                if not bag.exists():
                    start = time.perf_counter()
                    write_drive(bag, 60 * minutes, args.width, args.height, kind)
                    print(f'  wrote {bag.name} in {time.perf_counter() - start:.0f} s')
                size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
                runs[minutes] = (int(600 * minutes), size, measure(bag, work))
            (n_a, size_a, a), (n_b, size_b, b) = runs[args.minutes[0]], runs[args.minutes[1]]
            label = 'CompressedImage JPEG' if kind == 'jpeg' else 'Image bgr8 (stored PNG)'
            print(f'{label}: {n_a} frames ({size_a:.0f} MiB) and {n_b} frames ({size_b:.0f} '
                  f'MiB); load average now {os.getloadavg()[0]:.1f}')
            print(f'  {"":6s} {"short s":>8s} {"long s":>8s} {"ms/frame":>9s} '
                  f'{"ms/extra":>9s} {"hour s":>7s} {"target":>11s} {"hour CPU s":>10s} '
                  f'{"peak MB":>15s}')
            for name in ('floor', 'sft', 'orpo'):
                (ta, ca, ma), (tb, cb, mb) = a[name], b[name]
                per = (tb - ta) / (n_b - n_a)
                hour = ta + per * (HOUR_FRAMES - n_a)
                hour_cpu = ca + (cb - ca) / (n_b - n_a) * (HOUR_FRAMES - n_a)
                target = TARGETS_S.get((name, kind))
                mark = ''
                if target is not None:
                    mark = f'< {target} ' + ('ok' if hour < target else 'MISS')
                print(f'  {name:6s} {ta:8.2f} {tb:8.2f} {1e3 * ta / n_a:9.2f} {1e3 * per:9.2f} '
                      f'{hour:7.0f} {mark:>11s} {hour_cpu:10.0f} {ma:7.0f} {mb:7.0f}')
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
