"""How fast the planner node exits on SIGTERM / SIGINT, in every state (target: under 2 s).

    source scripts/ros_env.sh && .venv/bin/python benchmarks/bench_shutdown.py [--repeats 5]

Each case starts a fresh node process, waits for the state (from its diagnostics), sends the
signal and times it until the process has exited (exit code 0 expected):

- ``idle``: scripted planner, nothing to plan;
- ``mid-plan``: scripted planner that takes 5 s per plan, signalled inside ``plan()``;
- ``loading``: a 60 s "model load" in the background (plain mode);
- ``configuring``: the lifecycle node inside a 60 s ``configure``;
- ``tiny-loaded``: the real entry point (``python -m offroad_vla_planner.node_entry``) with
  the real VlaPlanner on the tiny Qwen3-VL, loaded, torch imported;
- ``tiny-loading``: the same, signalled 1.5 s after start (imports / model load running);
- ``tiny-planning``: the same, while it plans a camera stream (SIGTERM at a random point).

The figures are wall-clock seconds from the signal to the exit, median and maximum over the
repeats, on whatever load the machine has.
"""
from __future__ import annotations

import argparse
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HELPERS = REPO / 'test' / 'helpers'
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(REPO))

from bench_node import ros_environment  # noqa: E402


class Diagnostics:
    """The latest diagnostics values per topic, from an in-process subscriber."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node('bench_shutdown_client')
        self.type = DiagnosticArray
        self.values = {}
        self.subs = {}

    def watch(self, topic):
        if topic not in self.subs:
            def on_diag(msg, topic=topic):
                for status in msg.status:
                    self.values[topic] = {kv.key: kv.value for kv in status.values}
            self.subs[topic] = self.node.create_subscription(self.type, topic, on_diag, 10)
        self.values.pop(topic, None)

    def wait(self, topic, predicate, timeout, proc):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.rclpy.spin_once(self.node, timeout_sec=0.05)
            values = self.values.get(topic)
            if values is not None and predicate(values):
                return values
            if proc.poll() is not None:
                raise RuntimeError(f'node exited early with {proc.returncode}')
        raise RuntimeError(f'timed out waiting on {topic}')

    def configure(self, node_name):
        from lifecycle_msgs.srv import ChangeState

        client = self.node.create_client(ChangeState, f'{node_name}/change_state')
        deadline = time.monotonic() + 60
        while not client.service_is_ready():
            self.rclpy.spin_once(self.node, timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError('no lifecycle service')
        request = ChangeState.Request()
        request.transition.label = 'configure'
        return client.call_async(request)

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def _stop(proc, sig):
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        code = proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        code = 'killed after 30 s'
    return time.monotonic() - t0, code


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--no-model', action='store_true', help='skip the tiny-model cases')
    opts = parser.parse_args()
    ros_environment()
    work = Path(tempfile.mkdtemp(prefix='bench_shutdown_'))
    tiny = None
    if not opts.no_model:
        from offroad_vla_training.training.tiny_model import build_tiny_model

        tiny = build_tiny_model(work / 'tiny', seed=0)
    diag = Diagnostics()
    results = {}
    logs = work / 'logs'
    logs.mkdir()
    counter = [0]

    def start(args, topic, name):
        counter[0] += 1
        diag.watch(topic)
        log = open(logs / f'{counter[0]:03d}_{name}.log', 'w')
        return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)

    def scripted(*extra, node='bench_sd', topic='/bench_sd/diagnostics'):
        return [sys.executable, str(HELPERS / 'scripted_node.py'), *extra, '--ros-args',
                '-r', f'__node:={node}', '-p', f'diagnostics_topic:={topic}',
                '-p', 'diagnostics_period_s:=0.1', '-p', 'image_topic:=/bench_sd/image']

    def camera(rate):
        return subprocess.Popen([sys.executable, str(HELPERS / 'camera.py'), '--topic',
                                 '/bench_sd/image', '--rate', str(rate), '--duration', '600',
                                 '--log', str(work / 'camera.jsonl')],
                                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)

    def real(topic):
        return [sys.executable, '-m', 'offroad_vla_planner.node_entry', '--ros-args',
                '-r', '__node:=bench_sd', '-p', f'model:={tiny}', '-p', 'device:=cpu',
                '-p', f'diagnostics_topic:={topic}', '-p', 'diagnostics_period_s:=0.1',
                '-p', 'image_topic:=/bench_sd/image']

    cases = ['idle', 'idle-sigint', 'mid-plan', 'loading', 'configuring']
    if tiny is not None:
        cases += ['tiny-loaded', 'tiny-loading', 'tiny-planning']
    try:
        for case in cases:
            times, codes = [], []
            for _ in range(opts.repeats):
                cam = None
                topic = f'/bench_sd/diagnostics_{counter[0] + 1}'  # fresh: no stale reports
                sig = signal.SIGINT if case == 'idle-sigint' else signal.SIGTERM
                if case in ('idle', 'idle-sigint'):
                    proc = start(scripted(topic=topic), topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'active', 60, proc)
                elif case == 'mid-plan':
                    proc = start(scripted('--delay', '5', topic=topic), topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'active', 60, proc)
                    cam = camera(2)
                    diag.wait(topic, lambda v: int(v['frames_planned']) >= 1, 60, proc)
                    time.sleep(0.5)  # well inside the 5 s plan
                elif case == 'loading':
                    proc = start(scripted('--load-delay', '60', topic=topic), topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'loading', 60, proc)
                elif case == 'configuring':
                    proc = start(scripted('--lifecycle', '--load-delay', '60', topic=topic),
                                 topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'unconfigured', 60, proc)
                    diag.configure('/bench_sd')
                    diag.wait(topic, lambda v: v['state'] == 'loading', 60, proc)
                elif case == 'tiny-loaded':
                    proc = start(real(topic), topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'active', 120, proc)
                elif case == 'tiny-loading':
                    proc = start(real(topic), topic, case)
                    time.sleep(1.5)
                elif case == 'tiny-planning':
                    proc = start(real(topic), topic, case)
                    diag.wait(topic, lambda v: v['state'] == 'active', 120, proc)
                    cam = camera(5)
                    diag.wait(topic, lambda v: int(v['frames_planned']) >= 2, 120, proc)
                seconds, code = _stop(proc, sig)
                times.append(seconds)
                codes.append(code)
                if cam is not None:
                    cam.terminate()
                    cam.wait(10)
            results[case] = (times, codes)
            print(f'  {case:<14} median {statistics.median(times):.3f} s, max '
                  f'{max(times):.3f} s, exit codes {sorted(set(map(str, codes)))}', flush=True)
    finally:
        diag.close()
    print(f'bench_shutdown: seconds from the signal to the exit, {opts.repeats} runs per case '
          f'(SIGTERM unless named)')
    print(f'  {"case":<14} {"median s":>9} {"max s":>7} {"exit codes":>12}')
    worst = 0.0
    for case, (times, codes) in results.items():
        worst = max(worst, max(times))
        print(f'  {case:<14} {statistics.median(times):>9.3f} {max(times):>7.3f} '
              f'{",".join(sorted(set(map(str, codes)))):>12}')
    ok = worst < 2.0 and all(set(c) == {0} for _, c in results.values())
    print(f'  worst {worst:.3f} s; target every exit 0 within 2 s: {"met" if ok else "NOT met"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
