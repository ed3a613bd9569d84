"""The demo's child processes: module invocations run two at a time, each with its log."""
from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

from offroad_vla_training.common.processes import Child, log_tail, loopback_env


class StageFailed(RuntimeError):
    """A stage did not finish; the message names it and says why."""


def say(message: str) -> None:
    print(f'[demo {time.strftime("%H:%M:%S")}] {message}', flush=True)


# --------------------------------------------------------------------------------------------
# Child processes
# --------------------------------------------------------------------------------------------

@dataclass
class Job:
    name: str
    argv: List[str]
    log: Path
    threads: int = 1
    after: Tuple[str, ...] = ()  # jobs that must have finished before this one starts


def child_env(threads: int) -> dict:
    env = loopback_env(dict(os.environ))
    env.update({'OMP_NUM_THREADS': str(threads), 'MKL_NUM_THREADS': str(threads),
                'TOKENIZERS_PARALLELISM': 'false', 'HF_HUB_OFFLINE': '1',
                'TRANSFORMERS_OFFLINE': '1', 'PYTHONUNBUFFERED': '1'})
    return env


def run_jobs(jobs: Sequence[Job], parallel: int = 2) -> Dict[str, float]:
    """Run module invocations as child processes, ``parallel`` at a time; raise on failure.

    A free slot takes the first pending job whose ``after`` jobs have finished. Returns each
    job's wall time. Progress: one line when a job starts and when it ends, and every 30 s the
    last line of each running job's log.
    """
    names = {job.name for job in jobs}
    for job in jobs:
        if not set(job.after) <= names:
            raise ValueError(f'{job.name} waits for jobs that are not given: '
                             f'{sorted(set(job.after) - names)}')
    pending = list(jobs)
    running: Dict[str, tuple] = {}
    seconds: Dict[str, float] = {}
    last_note = time.monotonic()
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = next((j for j in pending if all(a in seconds for a in j.after)), None)
                if job is None and not running:
                    raise StageFailed('jobs wait for each other: '
                                      + ', '.join(f'{j.name} after {list(j.after)}'
                                                  for j in pending))
                if job is None:
                    break
                pending.remove(job)
                child = Child(job.name, [sys.executable, *job.argv], job.log,
                              child_env(job.threads))
                running[job.name] = (child, time.monotonic(), job)
                say(f'  started {job.name} (log: {job.log})')
            time.sleep(0.5)
            for name in list(running):
                child, t0, job = running[name]
                code = child.poll()
                if code is None:
                    continue
                del running[name]
                seconds[name] = time.monotonic() - t0
                if code != 0:
                    raise StageFailed(f'{name} exited with code {code}; end of {job.log}:\n'
                                      + (log_tail(job.log) or '(no log)'))
                say(f'  finished {name} in {seconds[name]:.0f} s')
            if running and time.monotonic() - last_note > 30:
                last_note = time.monotonic()
                for name, (_, t0, job) in running.items():
                    say(f'  {name} ({time.monotonic() - t0:.0f} s): {_last_line(job.log)}')
    finally:
        # Failure, Ctrl-C or SIGTERM: no child outlives the demo.
        for child, _, _ in running.values():
            child.proc.terminate()
        for child, _, _ in running.values():
            child.stop(timeout=20, first=signal.SIGTERM)
    return seconds


def _last_line(path: Path) -> str:
    text = log_tail(path, 2000).replace('\r', '\n').strip().splitlines()
    return text[-1][:160] if text else ''


def module(name: str, *args: object) -> List[str]:
    return ['-m', name, *[str(a) for a in args]]
