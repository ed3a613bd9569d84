"""The planner node under a long stream of hostile camera messages: counts and memory.

    source scripts/ros_env.sh && .venv/bin/python benchmarks/bench_fuzz.py [--count 10000]

Two real PlannerNode processes (test/helpers/scripted_node.py, a planner double that answers
at once), one on raw ``Image``, one on ``CompressedImage``, get ``--count`` messages each from
the fuzzer (test/helpers/fuzz.py): every other one a good frame, the others truncated and
oversized JPEG/PNG headers, decompression bombs, wrong step/encoding/size, huge claimed
dimensions, random bytes, zero stamps. Reported: per stream and kind the messages sent and
counted by the node, good frames planned, and each node's RSS after the first 1,000 messages
(warm) and at the end, with the growth (target: flat, under 5 %).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HELPERS = REPO / 'test' / 'helpers'
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(HELPERS))
sys.path.insert(0, str(REPO))

from bench_node import ros_environment  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--count', type=int, default=10000, help='messages per stream')
    parser.add_argument('--rate', type=float, default=200.0, help='messages/s per stream')
    parser.add_argument('--warmup', type=int, default=1000,
                        help='messages per stream before the "before" RSS is taken')
    opts = parser.parse_args()
    ros_environment()
    import psutil
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from fuzz import COMPRESSED_KINDS, RAW_KINDS

    work = Path(tempfile.mkdtemp(prefix='bench_fuzz_'))
    children = {}
    for stream, compressed in (('raw', False), ('compressed', True)):
        children[stream] = subprocess.Popen([
            sys.executable, str(HELPERS / 'scripted_node.py'), '--ros-args',
            '-r', f'__node:=fuzz_{stream}', '-p', f'compressed:={str(compressed).lower()}',
            '-p', f'image_topic:=/bench_fuzz/{stream}/image',
            '-p', f'path_topic:=/bench_fuzz/{stream}/path',
            '-p', f'reasoning_topic:=/bench_fuzz/{stream}/reasoning',
            '-p', f'marker_topic:=/bench_fuzz/{stream}/markers',
            '-p', f'diagnostics_topic:=/bench_fuzz/{stream}/diagnostics',
            '-p', 'diagnostics_period_s:=0.5'],
            stdout=open(work / f'node_{stream}.log', 'w'), stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node('bench_fuzz_client')
    diags = {}

    def on_diag(msg, stream):
        for status in msg.status:
            diags[stream] = {kv.key: kv.value for kv in status.values}

    for stream in children:
        node.create_subscription(DiagnosticArray, f'/bench_fuzz/{stream}/diagnostics',
                                 lambda m, s=stream: on_diag(m, s), 10)

    def spin_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)

    sent_log, progress, gate = work / 'sent.jsonl', work / 'progress', work / 'go'
    fuzz = None
    rss = {}
    try:
        deadline = time.monotonic() + 90
        while not all(diags.get(s, {}).get('state') == 'active' for s in children):
            spin_for(0.2)
            if time.monotonic() > deadline:
                raise SystemExit('bench_fuzz: the nodes never came up')
        procs = {s: psutil.Process(p.pid) for s, p in children.items()}
        fuzz = subprocess.Popen([
            sys.executable, str(HELPERS / 'fuzz.py'),
            '--raw-topic', '/bench_fuzz/raw/image',
            '--compressed-topic', '/bench_fuzz/compressed/image/compressed',
            '--count', str(opts.count), '--rate', str(opts.rate), '--log', str(sent_log),
            '--progress-file', str(progress), '--start-file', str(gate)],
            stdout=open(work / 'fuzz.log', 'w'), stderr=subprocess.STDOUT)
        while not all(diags.get(s, {}).get('input_publishers') == '1' for s in children):
            spin_for(0.2)
            if time.monotonic() > deadline:
                raise SystemExit('bench_fuzz: the fuzzer never matched the nodes')
        rss = {s: {'start': p.memory_info().rss} for s, p in procs.items()}
        gate.touch()
        t0 = time.monotonic()
        samples = {s: [] for s in children}
        while fuzz.poll() is None:
            spin_for(0.5)
            done = int(progress.read_text() or 0) if progress.exists() else 0
            for s, p in procs.items():
                mb = p.memory_info().rss
                samples[s].append(mb)
                if done >= opts.warmup and 'before' not in rss[s]:
                    rss[s]['before'] = mb
        wall = time.monotonic() - t0
        spin_for(2.0)  # the last diagnostics
        for s, p in procs.items():
            rss[s]['after'] = p.memory_info().rss
            rss[s]['peak'] = max(samples[s])
            rss[s]['alive'] = children[s].poll() is None
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for child in list(children.values()) + ([fuzz] if fuzz else []):
            if child.poll() is None:
                child.terminate()
        for child in list(children.values()) + ([fuzz] if fuzz else []):
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()

    sent = [json.loads(line) for line in sent_log.read_text().splitlines()]
    print(f'bench_fuzz: {opts.count} messages per stream ({2 * opts.count} in all) at '
          f'{opts.rate:g}/s per stream, {wall:.1f} s; 64x48 frames; planner double')
    worst_growth = -math.inf
    for stream, kinds in (('raw', RAW_KINDS), ('compressed', COMPRESSED_KINDS)):
        d = diags[stream]
        mine = [m for m in sent if m['stream'] == stream]
        print(f'  {stream}: sent {len(mine)}, received {d["frames_received"]}, lost in '
              f'transport {d["frames_dropped_transport"]}, waited behind another '
              f'{d["frames_dropped_waiting"]}, node alive: {rss[stream]["alive"]}')
        expected = {}
        for m in mine:
            expected[m['expect']] = expected.get(m['expect'], 0) + 1
        print(f'    {"kind":<12} {"sent":>7} {"counted":>8}')
        for kind in sorted(set(kinds.values())):
            print(f'    {kind:<12} {expected.get(kind, 0):>7} {d["rejected_" + kind]:>8}')
        print(f'    {"good":<12} {expected.get("planned", 0):>7} {d["paths_published"]:>8}'
              f'   (planned and published)')
        print(f'    rejected by an unexpected exception: {d["rejected_exception"]}')
        r = rss[stream]
        growth = 100.0 * (r['after'] - r['before']) / r['before']
        worst_growth = max(worst_growth, growth)
        print(f'    RSS: start {r["start"] / 2**20:.1f} MB, after {opts.warmup} messages '
              f'{r["before"] / 2**20:.1f} MB, end {r["after"] / 2**20:.1f} MB '
              f'(growth {growth:+.2f} %), peak {r["peak"] / 2**20:.1f} MB, median '
              f'{statistics.median(samples[stream]) / 2**20:.1f} MB')
    print(f'  worst RSS growth {worst_growth:+.2f} %: target < 5 %: '
          f'{"met" if worst_growth < 5.0 else "NOT met"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
