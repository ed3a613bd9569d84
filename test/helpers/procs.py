"""Start, watch and clean up the processes of one test (by PID only).

``Processes`` starts commands with their output in files, waits for lines in files, sends
signals and, at the end, stops whatever is still running: SIGTERM, then SIGKILL. A SIGKILLed
Fast DDS participant leaves its shared-memory segments in /dev/shm (DESIGN.md section 8); the
segments a process had open are noted before it is killed and removed afterwards unless some
other live process still uses them.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Set

SHM = '/dev/shm/'


def shm_files_of(pid: int) -> Set[str]:
    """Files under /dev/shm a process has mapped or open (empty when it cannot be read)."""
    found: Set[str] = set()
    try:
        with open(f'/proc/{pid}/maps') as maps:
            for line in maps:
                idx = line.find(SHM)
                if idx >= 0:
                    found.add(line[idx:].strip().replace(' (deleted)', ''))
    except OSError:
        pass
    try:
        for fd in os.listdir(f'/proc/{pid}/fd'):
            try:
                target = os.readlink(f'/proc/{pid}/fd/{fd}')
            except OSError:
                continue
            if target.startswith(SHM):
                found.add(target.replace(' (deleted)', ''))
    except OSError:
        pass
    return found


def _used_by_live_processes(paths: Set[str]) -> Set[str]:
    used: Set[str] = set()
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            used |= shm_files_of(int(entry)) & paths
    return used


def remove_orphaned_shm(paths: Set[str]) -> List[str]:
    """Remove those of ``paths`` no live process uses; returns what was removed.

    Only participant segments (``fastrtps_<id>`` and their ``_el`` lock files) are touched;
    the port segments (``fastrtps_port<N>``) are shared by every participant of a domain.
    """
    paths = {p for p in paths
             if os.path.basename(p).startswith('fastrtps_')
             and not os.path.basename(p).startswith('fastrtps_port')}
    removed = []
    for path in sorted(paths - _used_by_live_processes(paths)):
        try:
            os.unlink(path)
            removed.append(path)
        except FileNotFoundError:
            pass
        except OSError:
            pass
    return removed


def read_jsonl(path: Path) -> List[dict]:
    """Complete JSON lines written so far (a half-written last line is ignored)."""
    if not Path(path).exists():
        return []
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return records


class Processes:
    """The processes of one test; use as a context manager so they never outlive it."""

    def __init__(self, workdir: Path, env: Dict[str, str]) -> None:
        self.workdir = Path(workdir)
        self.env = env
        self.procs: Dict[str, subprocess.Popen] = {}
        self.logs: Dict[str, Path] = {}

    def start(self, name: str, cmd: List[str], env: Optional[Dict[str, str]] = None,
              cwd: Optional[str] = None) -> subprocess.Popen:
        log = self.workdir / f'{name}.log'
        handle = open(log, 'w')
        proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT,
                                env=env or self.env, cwd=cwd)
        handle.close()
        self.procs[name] = proc
        self.logs[name] = log
        return proc

    def output(self, name: str) -> str:
        return self.logs[name].read_text(errors='replace')

    def wait_until(self, predicate: Callable[[], bool], timeout: float, what: str,
                   poll: float = 0.05) -> None:
        """Poll ``predicate``; fail early if a process dies with a non-zero code."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            for name, proc in self.procs.items():
                if proc.poll() is not None and proc.returncode != 0:
                    raise AssertionError(f'{name} exited with {proc.returncode} while waiting '
                                         f'for {what}:\n{self.output(name)[-3000:]}')
            time.sleep(poll)
        logs = '\n'.join(f'--- {n}:\n{self.output(n)[-2000:]}' for n in self.procs)
        raise AssertionError(f'timed out after {timeout} s waiting for {what}\n{logs}')

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 5.0) -> tuple:
        """Send ``sig`` and wait; returns (exit code, seconds it took)."""
        proc = self.procs[name]
        t0 = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            code = proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._kill(proc)
            code = proc.returncode
        return code, time.monotonic() - t0

    def _kill(self, proc: subprocess.Popen) -> None:
        segments = shm_files_of(proc.pid)
        proc.kill()
        proc.wait(10)
        remove_orphaned_shm(segments)

    def close(self) -> None:
        # Segments of every process still running, in case one dies without cleaning up.
        segments: Set[str] = set()
        for proc in self.procs.values():
            if proc.poll() is None:
                segments |= shm_files_of(proc.pid)
                proc.terminate()
        deadline = time.monotonic() + 3.0
        for proc in self.procs.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._kill(proc)
        remove_orphaned_shm(segments)

    def __enter__(self) -> 'Processes':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
