"""Planner node overhead against the DDS floor, measured side by side in one run.

    source scripts/ros_env.sh && .venv/bin/python benchmarks/bench_node.py [--trials 60]

(a) node: a 640x480 frame (rgb8 Image, then JPEG CompressedImage) is published to the real
    PlannerNode (test/helpers/scripted_node.py: a planner double that returns at once) and
    the time until its Path arrives back is taken, minus the planner's own time (from the
    node's diagnostics); this includes the callback's checks, the worker's decoding
    (offroad_vla_planner.pixels) and the reasoning and marker messages published with it;
(b) floor: the same message goes to a bare rclpy echo (same QoS, same transport) that answers
    with an empty Path carrying the image header.
Trials alternate between the cases so machine load hits all of them alike; the report gives
median and 90th percentile, the node/floor ratio and lost frames (best effort: a frame with
no answer within the timeout). Target: raw overhead < 2x the floor and < 5 ms.

``--shm-segment-mb N`` runs every process of the benchmark with a Fast DDS XML profile whose
shared-memory segment is N MB (the default segment is 512 KB: best-effort samples larger than
that are lost at random, rmw_fastrtps#739), to show what a larger segment changes.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HELPERS = REPO / 'test' / 'helpers'

SHM_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>{segment}</segment_size>
      <maxMessageSize>4194304</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="shm_only" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>shm_large</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def ros_environment(shm_segment_mb: int = 0) -> None:
    """DESIGN.md section 8, set in-process before rclpy is imported (children inherit it)."""
    sys.path.insert(0, str(REPO))
    from offroad_vla_training.common.processes import loopback_env

    loopback_env()
    os.environ['PYTHONUNBUFFERED'] = '1'
    if shm_segment_mb:
        # Shared memory only, as with FASTDDS_BUILTIN_TRANSPORTS=SHM, but a larger segment.
        os.environ.pop('FASTDDS_BUILTIN_TRANSPORTS', None)
        profile = Path(tempfile.mkdtemp(prefix='bench_node_')) / 'shm.xml'
        profile.write_text(SHM_PROFILE.format(segment=shm_segment_mb * 2 ** 20))
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)


def echo_main() -> int:
    """The floor: answer every Image / CompressedImage with an empty Path, nothing else."""
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import CompressedImage, Image

    from offroad_vla_planner.planner_node import sensor_qos

    rclpy.init()
    node = rclpy.create_node('bench_echo')
    pubs = {}
    for name, msg_type in (('raw', Image), ('jpeg', CompressedImage)):
        pubs[name] = node.create_publisher(PathMsg, f'/bench/echo_{name}/path', 10)

        def answer(msg, pub=pubs[name]):
            out = PathMsg()
            out.header = msg.header
            pub.publish(out)

        node.create_subscription(msg_type, f'/bench/echo_{name}/image', answer, sensor_qos())
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def test_frame():
    """A 640x480 camera-like frame: smooth gradients plus mild texture (JPEG ~50 KB)."""
    import numpy as np

    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 6, (480, 640, 1)).astype(np.float32)
    rgb = np.stack([xx / 640 * 200 + 30, yy / 480 * 180 + 40, (xx + yy) / 1120 * 150 + 60],
                   axis=2) + noise
    return rgb.clip(0, 255).astype(np.uint8)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--trials', type=int, default=60, help='per case')
    parser.add_argument('--timeout', type=float, default=0.25, help='s to wait for an answer')
    parser.add_argument('--shm-segment-mb', type=int, default=0)
    parser.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    opts = parser.parse_args()
    ros_environment(opts.shm_segment_mb)
    sys.path.insert(0, str(REPO))
    if opts.echo:
        return echo_main()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import CompressedImage, Image

    from offroad_vla_planner.messages import rgb_to_compressed, rgb_to_image

    rgb = test_frame()
    frames = {'raw': rgb_to_image(rgb), 'jpeg': rgb_to_compressed(rgb, fmt='jpeg', quality=90)}
    children = []
    for name in ('raw', 'jpeg'):
        children.append(subprocess.Popen([
            sys.executable, str(HELPERS / 'scripted_node.py'), '--ros-args',
            '-r', f'__node:=bench_node_{name}',
            '-p', f'compressed:={"true" if name == "jpeg" else "false"}',
            '-p', f'image_topic:=/bench/node_{name}/image',
            '-p', f'path_topic:=/bench/node_{name}/path',
            '-p', f'reasoning_topic:=/bench/node_{name}/reasoning',
            '-p', f'diagnostics_topic:=/bench/node_{name}/diagnostics']))
    children.append(subprocess.Popen([sys.executable, __file__, '--echo']
                                     + (['--shm-segment-mb', str(opts.shm_segment_mb)]
                                        if opts.shm_segment_mb else [])))
    rclpy.init()
    node = rclpy.create_node('bench_node_client')
    cases = [(kind, name) for name in ('raw', 'jpeg') for kind in ('node', 'echo')]
    pubs, answers, planner_ms = {}, {}, {}

    def on_path(msg, case):
        answers[case] = (msg.header.stamp.sec, msg.header.stamp.nanosec, time.perf_counter())

    def on_diag(msg, name):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            planner_ms[name] = float(values['latency_total_ms'])

    subs = []
    for kind, name in cases:
        topic = f'/bench/{kind}_{name}'
        if name == 'jpeg':
            topic_in = f'{topic}/image/compressed' if kind == 'node' else f'{topic}/image'
        else:
            topic_in = f'{topic}/image'
        pubs[(kind, name)] = node.create_publisher(Image if name == 'raw' else CompressedImage,
                                                   topic_in, 10)
        subs.append(node.create_subscription(
            PathMsg, f'{topic}/path', lambda m, c=(kind, name): on_path(m, c), 10))
        if kind == 'node':
            node.create_subscription(DiagnosticArray, f'{topic}/diagnostics',
                                     lambda m, n=name: on_diag(m, n), 10)
    try:
        deadline = time.monotonic() + 60
        while not all(p.get_subscription_count() and s.get_publisher_count()
                      for p, s in zip(pubs.values(), subs)):
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise SystemExit('bench_node: the node/echo processes never appeared')
        time.sleep(1.0)
        results = {case: [] for case in cases}
        lost = {case: 0 for case in cases}
        counter = 0
        for trial in range(opts.trials + 3):  # 3 warm-up rounds, not counted
            for case in cases:
                counter += 1
                msg = frames[case[1]]
                msg.header.stamp.sec, msg.header.stamp.nanosec = 1000, counter
                answers.pop(case, None)
                t0 = time.perf_counter()
                pubs[case].publish(msg)
                while time.perf_counter() - t0 < opts.timeout:
                    rclpy.spin_once(node, timeout_sec=0.005)
                    got = answers.get(case)
                    if got is not None and got[:2] == (1000, counter):
                        if trial >= 3:
                            results[case].append((got[2] - t0) * 1e3)
                        break
                else:
                    if trial >= 3:
                        lost[case] += 1
                time.sleep(0.01)
        t_end = time.monotonic() + 2.5  # one more diagnostics round
        while time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for child in children:
            child.terminate()
        for child in children:
            try:
                child.wait(5)
            except subprocess.TimeoutExpired:
                child.kill()

    transport = (f'SHM segment {opts.shm_segment_mb} MB (XML profile)' if opts.shm_segment_mb
                 else f"FASTDDS_BUILTIN_TRANSPORTS={os.environ['FASTDDS_BUILTIN_TRANSPORTS']}")
    print(f'bench_node: 640x480, {opts.trials} trials per case, {transport}')
    print(f'  raw Image {len(bytes(frames["raw"].data)) / 1e3:.0f} kB, '
          f'JPEG {len(bytes(frames["jpeg"].data)) / 1e3:.0f} kB')
    print(f'  {"case":<10} {"median ms":>10} {"p90 ms":>8} {"lost":>6}')

    def summary(values):
        if not values:
            return float('nan'), float('nan')
        ordered = sorted(values)
        return statistics.median(ordered), ordered[int(0.9 * (len(ordered) - 1))]

    for name in ('raw', 'jpeg'):
        plan = planner_ms.get(name, 0.0)
        node_med, node_p90 = summary([v - plan for v in results[('node', name)]])
        echo_med, echo_p90 = summary(results[('echo', name)])
        print(f'  {name + " node":<10} {node_med:>10.2f} {node_p90:>8.2f} '
              f'{lost[("node", name)]:>6}   (round trip minus planner {plan:.3f} ms)')
        print(f'  {name + " echo":<10} {echo_med:>10.2f} {echo_p90:>8.2f} '
              f'{lost[("echo", name)]:>6}')
        ratio = node_med / echo_med if echo_med else float('nan')
        verdict = ''
        if name == 'raw':
            ok = ratio < 2.0 and node_med < 5.0
            verdict = f'  target < 2x and < 5 ms: {"met" if ok else "NOT met"}'
        print(f'  {name}: node overhead / floor = {ratio:.2f}x{verdict}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
