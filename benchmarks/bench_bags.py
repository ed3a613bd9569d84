"""Bag -> training records speed against the floor of only iterating the bag with rosbags.

    .venv/bin/python benchmarks/bench_bags.py [--seconds 20] [--width 640 --height 360]

Writes two drives (camera at 10 Hz, Odometry at 50 Hz, CameraInfo): one with
``CompressedImage`` JPEG, one with raw ``Image`` rgb8. For each, side by side in one run:

- floor: ``rosbags.highlevel.AnyReader.messages()`` over every message (no decoding);
- ours: ``bags.iter_bag_frames`` into a fresh image folder (poses decoded and interpolated,
  8 waypoints per frame, every kept image written: JPEG bytes as they are, raw images as one
  PNG encode each).

Prints frames/s and the ratio ours/floor in wall time and in CPU time (targets: < 2 for
CompressedImage, < 4 for raw), for raw images with the default fast PNG settings and with
stored (level 0) PNG. Best of ``--repeat`` runs each. On a loaded machine wall times are noisy;
CPU time (all threads of the process) is the steadier figure. PNG encoding runs in worker
threads, so on a machine with free cores the wall ratio for raw images is lower than the CPU
ratio.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from offroad_vla_training.bag_writer import BagWriter, Messages  # noqa: E402
from offroad_vla_training.bags import iter_bag_frames  # noqa: E402
from offroad_vla_training.frames import SkipReport  # noqa: E402


def camera_images(n: int, width: int, height: int, seed: int = 0):
    """Smooth, textured frames (PNG and JPEG cost like camera images, unlike pure noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8),
                      (width, height), interpolation=cv2.INTER_CUBIC)
    grain = rng.integers(0, 12, (height, width, 3), dtype=np.uint8)
    for i in range(n):
        yield np.roll(base, 3 * i, axis=1) + grain


def write_drive(path: Path, seconds: float, width: int, height: int, compressed: bool) -> int:
    import cv2

    msgs = Messages()
    n_img = int(seconds * 10)
    images = camera_images(n_img, width, height)
    K = [[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]]
    t0 = 1_700_000_000_000_000_000
    speed, kappa = 5.0, 0.02
    with BagWriter(path) as bag:
        next_img = 0
        for i in range(int(seconds * 50) + 1):
            ns = t0 + i * 20_000_000
            s = speed * i / 50
            yaw = kappa * s
            q = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
            p = (np.sin(yaw) / kappa, (1 - np.cos(yaw)) / kappa, 0.02 * s)
            bag.write('/odom', 'nav_msgs/msg/Odometry', ns, msgs.odometry(ns, p, q))
            if i % 5 == 0 and next_img < n_img:
                rgb = next(images)
                stamp = ns + 1_000_000
                if compressed:
                    ok, jpg = cv2.imencode('.jpg', rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
                    bag.write('/camera/image_raw/compressed', 'sensor_msgs/msg/CompressedImage',
                              stamp, msgs.compressed_image(stamp, jpg.tobytes()))
                else:
                    bag.write('/camera/image_raw', 'sensor_msgs/msg/Image', stamp,
                              msgs.image(stamp, rgb))
                bag.write('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', stamp,
                          msgs.camera_info(stamp, K, width, height))
                next_img += 1
    return n_img


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def floor(path: Path) -> tuple:
    """(wall s, CPU s) of iterating every message of the bag with rosbags."""
    from rosbags.highlevel import AnyReader

    def run():
        with AnyReader([path]) as reader:
            return sum(1 for _ in reader.messages())

    wall, cpu, _ = _timed(run)
    return wall, cpu


def ours(path: Path, work: Path, png_level) -> tuple:
    """(wall s, CPU s, frames) of bag -> frames with images written to a fresh folder."""
    out = Path(tempfile.mkdtemp(dir=work))
    report = SkipReport()
    wall, cpu, frames = _timed(lambda: sum(1 for _ in iter_bag_frames(
        path, out, report=report, png_level=png_level)))
    shutil.rmtree(out)
    return wall, cpu, frames


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=360)
    parser.add_argument('--repeat', type=int, default=2)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='bench_bags_'))
    cases = (('CompressedImage', True, 'fast', 2.0), ('Image rgb8, fast PNG', False, 'fast', 4.0),
             ('Image rgb8, stored PNG', False, 0, 4.0))
    try:
        print(f'{args.seconds:g} s drives, {args.width}x{args.height}, camera 10 Hz, odometry '
              f'50 Hz; best of {args.repeat}')
        for label, compressed, png_level, target in cases:
            bag = work / ('jpeg' if compressed else 'raw')
            if not bag.exists():
                images = write_drive(bag, args.seconds, args.width, args.height, compressed)
            size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
            base = [floor(bag) for _ in range(args.repeat)]
            runs = [ours(bag, work, png_level) for _ in range(args.repeat)]
            base_wall, base_cpu = min(b[0] for b in base), min(b[1] for b in base)
            wall, cpu, frames = min(r[0] for r in runs), min(r[1] for r in runs), runs[0][2]
            print(f'{label:23s} {images} images, {size:.0f} MiB: floor {base_wall:.3f} s wall '
                  f'/ {base_cpu:.3f} s CPU; bag -> records {wall:.3f} s wall / {cpu:.3f} s CPU '
                  f'({frames} frames, {frames / wall:.0f} frames/s); ratio wall '
                  f'{wall / base_wall:.2f}, CPU {cpu / base_cpu:.2f} (target < {target:g})')
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
