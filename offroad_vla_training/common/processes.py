"""Child processes: the loopback-only DDS environment and a child with its output in a log.

DESIGN.md section 8: DDS traffic stays on this machine. Every process this package starts that
may use ROS gets ``loopback_env`` (discovery on localhost only, a random domain unless one is
set, shared-memory Fast DDS).
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
from pathlib import Path
from typing import List, Optional

SHM_TRANSPORT = 'SHM?max_msg_size=4MB&sockets_size=16MB'


def loopback_env(env: Optional[dict] = None) -> dict:
    """Loopback-only DDS settings filled into ``env`` (``os.environ`` when None); returns it.

    Discovery is always limited to localhost; domain, transport and RMW keep a value already
    set. Acting on ``os.environ``, call it before importing rclpy.
    """
    target = os.environ if env is None else env
    target['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if not target.get('ROS_DOMAIN_ID'):
        target['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 100))
    target.setdefault('FASTDDS_BUILTIN_TRANSPORTS', SHM_TRANSPORT)
    target.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return target


def log_tail(path: Path, chars: int = 3000) -> str:
    """The end of a log file ('' when it cannot be read)."""
    try:
        return Path(path).read_text(errors='replace')[-chars:]
    except OSError:
        return ''


class Child:
    """A child process with stdout and stderr in ``log``, stopped by PID (SIGINT, then
    SIGKILL, removing the shared-memory segments a killed Fast DDS process leaves behind)."""

    def __init__(self, name: str, cmd: List[str], log: Path, env: dict):
        self.name = name
        self.log = Path(log)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, 'w') as handle:
            self.proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env)

    def output(self, tail: int = 3000) -> str:
        return log_tail(self.log, tail)

    def poll(self) -> Optional[int]:
        return self.proc.poll()

    def stop(self, timeout: float = 15.0, first: int = signal.SIGINT) -> Optional[int]:
        if self.proc.poll() is None:
            self.proc.send_signal(first)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                segments = _shm_of(self.proc.pid)
                self.proc.kill()
                self.proc.wait(10)
                _remove_orphaned(segments)
        return self.proc.returncode


def _shm_of(pid: int) -> set:
    """/dev/shm files a process maps (Fast DDS segments), to clean up after a SIGKILL."""
    found = set()
    try:
        with open(f'/proc/{pid}/maps') as maps:
            for line in maps:
                idx = line.find('/dev/shm/')
                if idx >= 0:
                    found.add(line[idx:].strip().replace(' (deleted)', ''))
    except OSError:
        pass
    return found


def _remove_orphaned(paths: set) -> None:
    used = set()
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            used |= _shm_of(int(entry)) & paths
    for path in paths - used:
        try:
            os.unlink(path)
        except OSError:
            pass
