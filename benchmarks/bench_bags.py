"""Bag -> training frames speed against the floor of only iterating the bag with rosbags.

    .venv/bin/python benchmarks/bench_bags.py [--seconds 20] [--long 60 120]
                                              [--width 640 --height 360] [--repeat 5]
                                              [--workers N]

Writes drives (camera at 10 Hz, Odometry at 50 Hz, CameraInfo; speed, curvature and grade
varying along the drive) with ``CompressedImage`` JPEG and with raw ``Image`` rgb8. For each,
side by side in one run:

- floor: ``rosbags.highlevel.AnyReader.messages()`` over every message (no decoding);
- ours: ``records.BagSource.iter_frames`` (what ``build_sft --bag`` reads frames from, i.e.
  ``bags.iter_bag_frames``) into a fresh image folder: poses read and interpolated,
  8 waypoints per frame, every kept image written (JPEG bytes as they are, raw images as one
  PNG encode each);
- the whole ``build_sft --bag`` (frames, refined text from geometry, JSON records written).

Prints frames/s and the ratio ours/floor in wall time and in CPU time for a short drive
(``--seconds``) and two long ones (``--long``), for raw images with the default stored
(level 0) PNG and with ``--png-level fast``; then the cost of each extra frame: the longest
drive minus the other long one. That is the steady state of a long bag, free of fixed costs
(opening the bag, starting the JPEG writer process after its first 64 frames and the record
processes from 512 frames, flushing the output), which the short drive shows instead. The
targets (< 2 for CompressedImage, < 4 for raw) are wall-clock ratios. Floor and ours
alternate, best of ``--repeat`` each, every one in a fresh forked process. JPEG writing runs
in a child process and PNG encoding in worker threads, so the CPU ratio (this process only
for the child's work, all threads for PNG) differs from the wall ratio; on a loaded machine
wall times are noisy.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from offroad_vla_training.bag_writer import BagWriter, Messages  # noqa: E402
from offroad_vla_training.bags import default_workers  # noqa: E402
from offroad_vla_training.frames import SkipReport  # noqa: E402
from offroad_vla_training.records import BagSource  # noqa: E402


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
    # A drive whose speed, curvature and grade keep changing (so frames differ in motion, as
    # on a real drive: a constant arc gives every frame the same motion, and the refiner's
    # neighbour search then spends its time on exact ties).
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
            p = tuple(xyz[i])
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


def ours(path: Path, work: Path, png_level, workers) -> tuple:
    """(wall s, CPU s, frames) of bag -> frames with images written to a fresh folder.

    Through ``records.BagSource``, the frame source ``build_sft --bag`` reads (record text and
    language refinement, which do not depend on where frames come from, are not included).
    """
    out = Path(tempfile.mkdtemp(dir=work))
    report = SkipReport()
    source = BagSource(path, out, png_level=png_level, workers=workers)
    wall, cpu, frames = _timed(lambda: sum(1 for _ in source.iter_frames(report=report)))
    shutil.rmtree(out)
    return wall, cpu, frames


def records(path: Path, work: Path, png_level, workers) -> tuple:
    """(wall s, CPU s) of the whole ``build_sft --bag`` into a fresh folder."""
    from offroad_vla_training import build_sft

    out = Path(tempfile.mkdtemp(dir=work))
    argv = ['--bag', str(path), '--out', str(out / 'sft.jsonl'), '--no-progress',
            '--png-level', 'stored' if png_level == 0 else str(png_level)]
    if workers is not None:
        argv += ['--workers', str(workers)]
    devnull = open(os.devnull, 'w')
    stderr, sys.stderr = sys.stderr, devnull
    try:
        wall, cpu, code = _timed(lambda: build_sft.main(argv))
    finally:
        sys.stderr = stderr
        devnull.close()
    shutil.rmtree(out)
    if code != 0:
        raise RuntimeError(f'build_sft --bag {path} failed ({code})')
    return wall, cpu


def _preload() -> None:
    """Import here what the measured code imports, so no child pays for imports."""
    import multiprocessing.connection  # noqa: F401  (the JPEG writer and record processes)
    import multiprocessing.popen_fork  # noqa: F401
    import multiprocessing.sharedctypes  # noqa: F401
    import multiprocessing.synchronize  # noqa: F401

    import rosbags.highlevel  # noqa: F401
    import rosbags.rosbag2  # noqa: F401

    from offroad_vla_training import build_sft, mcap_chunks, orad3d, refine_llm  # noqa: F401


def isolated(fn, *args):
    """``fn(*args)`` in a child forked from this (clean) process: every measurement starts
    from the same heap. In one long-lived process the floor of a raw bag varied 2x from run
    to run (0.05-0.10 s for 20 s, CPU-bound: glibc's heap state decides whether each 700 kB
    message read page-faults fresh memory)."""
    context = multiprocessing.get_context('fork')
    receive, send = context.Pipe(duplex=False)

    def child():
        try:
            send.send((True, fn(*args)))
        except BaseException as exc:  # reported in the parent
            send.send((False, repr(exc)))

    # Not a Pool: its workers are daemonic and may not start the JPEG writer process.
    process = context.Process(target=child)
    process.start()
    ok, value = receive.recv()
    process.join()
    if not ok:
        raise RuntimeError(f'{fn.__name__} failed: {value}')
    return value


def measure(bag: Path, work: Path, png_level, workers, repeat: int) -> dict:
    """Best-of-``repeat`` wall and CPU seconds of the floor, bag -> frames and the records."""
    base, runs, full = [], [], []
    for _ in range(repeat):
        base.append(isolated(floor, bag))
        runs.append(isolated(ours, bag, work, png_level, workers))
        full.append(isolated(records, bag, work, png_level, workers))
    return {'floor': (min(b[0] for b in base), min(b[1] for b in base)),
            'frames': (min(r[0] for r in runs), min(r[1] for r in runs)),
            'records': (min(r[0] for r in full), min(r[1] for r in full)),
            'count': runs[0][2]}


def write_bag(path: Path, seconds: float, width: int, height: int, compressed: bool) -> None:
    if path.exists():
        return
    # Written in a child process: writing leaves this process's malloc heap in a state where
    # every 700 kB message read afterwards page-faults its memory anew (measured: the floor of
    # a raw bag 0.09 s right after writing it in the same process, 0.05 s otherwise).
    with multiprocessing.get_context('fork').Pool(1) as pool:
        pool.apply(write_drive, (path, seconds, width, height, compressed))
    # Flush it to disk now: write-back of a just-written bag of several 100 MB otherwise runs
    # during the first measurements and slows the floor (measured up to 2x on raw bags).
    os.sync()


def _line(label: str, m: dict, target: float) -> str:
    (fw, fc), (ow, oc), (rw, rc) = m['floor'], m['frames'], m['records']
    return (f'  {label}: floor {fw:.3f} s; bag -> frames {ow:.3f} s ({m["count"] / ow:.0f} '
            f'frames/s), ratio wall {ow / fw:.2f} (target < {target:g}), CPU {oc / fc:.2f}; '
            f'build_sft --bag {rw:.3f} s, ratio wall {rw / fw:.2f}, CPU {rc / fc:.2f}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='the short drive')
    parser.add_argument('--long', type=float, nargs=2, default=(60.0, 120.0),
                        metavar=('A', 'B'), help='two long drives: B minus A gives the cost '
                        'per extra frame (0 0: none)')
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=360)
    parser.add_argument('--repeat', type=int, default=5)
    parser.add_argument('--workers', type=int, default=None,
                        help='PNG encoding threads (default: the converter\'s, min(4, CPUs)); '
                        '0 also writes JPEG frames without the writer process')
    args = parser.parse_args()
    workers = default_workers() if args.workers is None else args.workers
    _preload()
    work = Path(tempfile.mkdtemp(prefix='bench_bags_'))
    cases = (('CompressedImage', True, 0, 2.0), ('Image rgb8, stored PNG', False, 0, 4.0),
             ('Image rgb8, fast PNG', False, 'fast', 4.0))
    drives = [args.seconds] + [d for d in args.long if d > 0]
    try:
        print(f'drives of {", ".join(f"{d:g}" for d in drives)} s, {args.width}x{args.height}, '
              f'camera 10 Hz, odometry 50 Hz; {os.cpu_count()} CPUs, {workers} PNG worker '
              f'threads; best of {args.repeat} (floor and ours alternate). The targets are '
              f'wall-clock ratios; CPU time counts this process and its threads.')
        for label, compressed, png_level, target in cases:
            kind = 'jpeg' if compressed else 'raw'
            print(label)
            found = {}
            for seconds in drives:
                bag = work / f'{kind}_{seconds:g}'
                write_bag(bag, seconds, args.width, args.height, compressed)
                size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
                found[seconds] = m = measure(bag, work, png_level, workers, args.repeat)
                print(_line(f'{seconds:g} s ({size:.0f} MiB, {m["count"]} frames)', m, target))
            if len(drives) == 3:
                a, b = found[drives[1]], found[drives[2]]
                extra = b['count'] - a['count']
                per = {k: 1e6 * (b[k][0] - a[k][0]) / extra
                       for k in ('floor', 'frames', 'records')}
                print(f'  per extra frame ({drives[1]:g} -> {drives[2]:g} s, wall): floor '
                      f'{per["floor"]:.0f} us, bag -> frames {per["frames"]:.0f} us (ratio '
                      f'{per["frames"] / per["floor"]:.2f}), build_sft --bag '
                      f'{per["records"]:.0f} us (ratio {per["records"] / per["floor"]:.2f}; '
                      f'target < {target:g})')
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
