"""Files written so that no reader sees half of one, and a process that writes them in bulk.

``write_atomic`` is how the converters write every image: an interrupted run leaves whole files
or none. ``RangeWriter`` writes byte ranges of memory-mapped files (JPEG frames inside an MCAP
chunk) to files from a forked child process, so the kernel's copy into the page cache (about
as long as rosbags takes to read the frame) runs beside the reading instead of after it.

Why a process, not a thread: a thread needs the GIL back after each of the four calls a file
takes (open, write, link, close), and a reading thread that never waits hands it over only at
the interpreter's switch interval (5 ms), so a writer thread made the conversion slower.
"""
from __future__ import annotations

import collections
import contextlib
import multiprocessing
import os
import sys
import threading
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.forked import can_fork

# Linux can create a file with no name (O_TMPFILE) and give it its name once complete
# (linkat through /proc/self/fd): as atomic as a temp file and a rename, and cheaper (no
# second directory entry to create and rename; on ext4 here 37 against 55 us for a 110 kB
# file written alone, 4-7 us a frame inside the JPEG conversion). Switched off for good at
# the first folder or system that refuses it.
_ANONYMOUS_FILES = [sys.platform.startswith('linux') and hasattr(os, 'O_TMPFILE')]
_PROC_FDS: Dict[int, int] = {}  # pid -> descriptor of its /proc/self/fd
_PROC_FDS_LOCK = threading.Lock()


def _proc_fd_dir() -> int:
    """A descriptor of this process's /proc/self/fd, opened once per process (a forked child
    must not use its parent's: 'self' is resolved when the folder is opened)."""
    pid = os.getpid()
    with _PROC_FDS_LOCK:
        fd = _PROC_FDS.get(pid)
        if fd is None:
            for old in _PROC_FDS.values():  # inherited across a fork
                os.close(old)
            _PROC_FDS.clear()
            fd = _PROC_FDS[pid] = os.open('/proc/self/fd', os.O_RDONLY | os.O_DIRECTORY)
        return fd


def write_atomic(path: Path, *buffers) -> None:
    """Write bytes (or any buffers, concatenated) so that readers never see half a file: into
    an unnamed file linked under its name when complete (Linux), else via a temp file in the
    same folder and a rename. Unbuffered OS calls (no copy into a Python file buffer; several
    buffers go out in one ``writev``)."""
    target = os.fspath(path)
    views = [memoryview(b).cast('B') for b in buffers]
    if _ANONYMOUS_FILES[0] and _write_anonymous(target, views):
        return
    with _temp_beside(target) as fd:
        _write_all(fd, views)


def write_text_atomic(path, text: str, encoding: str = 'utf-8') -> None:
    """``write_atomic`` for text."""
    write_atomic(path, text.encode(encoding))


@contextlib.contextmanager
def open_atomic(path, mode: str = 'w', fsync: bool = False, encoding: str = 'utf-8'):
    """A file to stream into (``mode`` 'w' or 'wb') that appears under ``path`` only once the
    block completes: written as a temp file in the same folder, then renamed over ``path``
    (after an ``fsync`` when asked). On an error the temp file is removed and an older file
    at ``path`` stays as it was. The file gets the permissions of any new file (0666 less the
    umask; ``tempfile.mkstemp`` would make it 0600, unreadable to other users).
    """
    if mode not in ('w', 'wb'):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    with _temp_beside(os.fspath(path)) as fd:
        handle = os.fdopen(fd, mode, closefd=False,
                           **({'encoding': encoding} if mode == 'w' else {}))
        with handle:
            yield handle
            handle.flush()
            if fsync:
                os.fsync(fd)


@contextlib.contextmanager
def _temp_beside(target: str):
    """A descriptor of a new temp file in ``target``'s folder (made if missing; a name of
    this process and thread, mode 0666 less the umask), renamed over ``target`` when the
    block completes, removed if it fails."""
    folder, name = os.path.split(target)
    tmp = os.path.join(folder, f'.{name}.{os.getpid()}.{threading.get_ident()}.tmp')
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, 'O_BINARY', 0)
    try:
        fd = os.open(tmp, flags, 0o666)
    except FileNotFoundError:
        os.makedirs(folder, exist_ok=True)
        fd = os.open(tmp, flags, 0o666)
    try:
        try:
            yield fd
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _write_anonymous(target: str, views: List[memoryview]) -> bool:
    """``write_atomic`` with O_TMPFILE; False (nothing written) where that is unsupported."""
    folder = os.path.dirname(target) or '.'
    try:
        fd = os.open(folder, os.O_TMPFILE | os.O_WRONLY, 0o666)
    except FileNotFoundError:
        os.makedirs(folder, exist_ok=True)
        return _write_anonymous(target, views)
    except OSError:  # EOPNOTSUPP, EISDIR (old kernels), ...: this file system cannot
        _ANONYMOUS_FILES[0] = False
        return False
    try:
        _write_all(fd, views)
        try:
            # linkat(AT_SYMLINK_FOLLOW) of /proc/self/fd/N: os.link follows only with a dir fd.
            procs = _proc_fd_dir()
            try:
                os.link(str(fd), target, src_dir_fd=procs)
            except FileExistsError:  # replace an older file atomically: a temp, a rename
                tmp = f'{target}.{os.getpid()}.{threading.get_ident()}.tmp'
                os.link(str(fd), tmp, src_dir_fd=procs)
                os.replace(tmp, target)
        except OSError:  # no /proc, or linking refused: use named temp files from now on
            _ANONYMOUS_FILES[0] = False
            return False
    finally:
        os.close(fd)
    return True


def _write_all(fd: int, views: List[memoryview]) -> None:
    writev = getattr(os, 'writev', None)
    views = [v for v in views if len(v)]
    while views:
        if writev is None or len(views) == 1:
            done = os.write(fd, views[0])
        else:
            done = writev(fd, views[:512])  # under every system's IOV_MAX
        while views and done >= len(views[0]):
            done -= len(views.pop(0))
        if done:
            views[0] = views[0][done:]


# Each job's claim, shared by the child and the parent: a ring of flags indexed by the job's
# number (more slots than jobs are ever in flight). The child claims jobs from the oldest,
# the parent (while it would otherwise wait) from the newest; the lock makes every job
# written exactly once.
_FREE, _CHILD, _PARENT = 0, 1, 2
_SLOTS = 1 << 16
_STOLEN = '\x00stolen'  # a job the parent claimed: its result is the parent's


def _writer_main(conn, maps, claims, lock) -> None:
    """The child: for each ``(first job number, jobs)`` batch, write each ``(map index,
    offset, length, path)`` job it can claim; reply with one None, error text or ``_STOLEN``
    per job. Ends at None, at EOF or at Ctrl-C."""
    views = [memoryview(m) for m in maps]
    parent = os.getppid()
    try:
        while True:
            try:
                batch = conn.recv()
            except EOFError:
                return
            if batch is None:
                return
            first, jobs = batch
            results = []
            for number, (index, offset, length, target) in enumerate(jobs, first):
                slot = number % _SLOTS
                while not lock.acquire(timeout=1.0):
                    if os.getppid() != parent:
                        return  # the parent died holding the lock (killed): nobody waits
                try:
                    mine = claims[slot] == _FREE
                    if mine:
                        claims[slot] = _CHILD
                finally:
                    lock.release()
                if not mine:
                    results.append(_STOLEN)
                    continue
                try:
                    write_atomic(target, views[index][offset:offset + length])
                    results.append(None)
                except Exception as exc:  # reported per file; the others go on
                    results.append(f'{type(exc).__name__}: {exc}')
            conn.send(results)
    except KeyboardInterrupt:
        return


class Ticket:
    """One submitted batch: ``done()`` without waiting, ``result()`` waits (writing some of
    the batches still queued meanwhile); one None or error text per job, in order."""

    def __init__(self, writer: 'RangeWriter', jobs: List[Tuple[int, int, int, str]],
                 first: int = 0):
        self._writer, self.jobs, self.first = writer, jobs, first
        self._results: Optional[List[Optional[str]]] = None

    def done(self) -> bool:
        if self._results is None:
            self._writer._collect(block=False)
        return self._results is not None

    def result(self) -> List[Optional[str]]:
        while self._results is None:
            self._writer._wait()
        return self._results


class RangeWriter:
    """Writes byte ranges of memory-mapped files to files, in a forked child process.

    The child inherits the maps (no bytes cross the pipe, only offsets and names) and writes
    with ``write_atomic``. Batches finish in submission order. A caller waiting for a batch
    writes the newest queued jobs itself meanwhile (the child skips them), so neither
    process waits while there is writing left: the two keep balanced whichever is faster,
    and the queue's tail is shared at the end. If the child dies, the batches it still had
    are written here, and so is everything after.

    Use ``RangeWriter.start(maps)``: None where a child cannot help or is not safe to fork
    (one CPU, not Linux, a daemonic process).
    """

    def __init__(self, maps: Sequence):
        self._maps = list(maps)
        self._bases = [np.frombuffer(m, dtype=np.uint8).ctypes.data for m in self._maps]
        context = multiprocessing.get_context('fork')
        self._claims = context.RawArray('b', _SLOTS)
        self._lock = context.Lock()
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_writer_main,
                                        args=(child, self._maps, self._claims, self._lock),
                                        name='image-writer', daemon=True)
        self._process.start()
        child.close()
        self._pending: collections.deque = collections.deque()
        self._broken = False
        self._submitted = 0  # jobs numbered so far
        self._steal = -1  # the next job number to try to write here (downwards)
        self._stolen: Dict[int, Optional[str]] = {}  # job number -> result, written here
        self.written_here = 0

    @classmethod
    def start(cls, maps: Sequence) -> Optional['RangeWriter']:
        if not maps or not can_fork():
            return None
        try:
            return cls(maps)
        except (OSError, AssertionError):
            return None

    def locate(self, view) -> Optional[Tuple[int, int]]:
        """``(map index, offset)`` of a memoryview into one of the maps, else None."""
        owner = getattr(view, 'obj', None)
        for index, m in enumerate(self._maps):
            if owner is m:
                start = np.frombuffer(view, dtype=np.uint8).ctypes.data - self._bases[index]
                return index, int(start)
        return None

    def submit(self, jobs: List[Tuple[int, int, int, str]]) -> Ticket:
        first = self._submitted
        ticket = Ticket(self, jobs, first)
        if not self._broken:
            in_flight = first + len(jobs) - (self._pending[0].first if self._pending else first)
            if in_flight > _SLOTS:
                raise ValueError(f'more than {_SLOTS} jobs in flight')
            for number in range(first, first + len(jobs)):
                self._claims[number % _SLOTS] = _FREE
            self._submitted += len(jobs)
            self._steal = self._submitted - 1
            try:
                self._conn.send((first, jobs))
                self._pending.append(ticket)
                return ticket
            except (OSError, ValueError):
                self._give_up()
        ticket._results = self._write_here(jobs)
        return ticket

    def _wait(self) -> None:
        """Take the next reply; until it comes, write the newest job still free here."""
        while self._pending and not self._conn.poll():
            if not self._write_one():
                break
        self._collect(block=True)

    def _write_one(self) -> bool:
        """Claim and write the newest free job; False when the child has them all."""
        oldest = self._pending[0].first
        while self._steal >= oldest:
            number = self._steal
            self._steal -= 1
            slot = number % _SLOTS
            # The child could die holding the lock (killed): never wait for it for long.
            if not self._lock.acquire(timeout=1.0):
                self._steal = -1
                return False
            try:
                state = self._claims[slot]
                if state == _FREE:
                    self._claims[slot] = _PARENT
            finally:
                self._lock.release()
            if state == _PARENT:
                continue  # claimed in an earlier wait
            if state == _CHILD:
                self._steal = -1  # the child has reached the newest free job: none left
                return False
            ticket = next(t for t in reversed(self._pending) if t.first <= number)
            self._stolen[number] = self._write_here([ticket.jobs[number - ticket.first]])[0]
            self.written_here += 1
            return True
        return False

    def _collect(self, block: bool) -> None:
        """Take the next reply if there is one (waiting for it if ``block``)."""
        if not self._pending:
            return
        try:
            if not block and not self._conn.poll():
                return
            results = self._conn.recv()
        except (EOFError, OSError):
            self._give_up()
            return
        ticket = self._pending.popleft()
        ticket._results = [self._stolen.pop(number) if result == _STOLEN else result
                           for number, result in enumerate(results, ticket.first)]

    def _give_up(self) -> None:
        """The child is gone: write what it had not finished here (the jobs written here
        already keep their results)."""
        self._broken = True
        while self._pending:
            ticket = self._pending.popleft()
            ticket._results = [
                self._stolen.pop(number) if number in self._stolen
                else self._write_here([job])[0]
                for number, job in enumerate(ticket.jobs, ticket.first)]

    def _write_here(self, jobs) -> List[Optional[str]]:
        results = []
        for index, offset, length, target in jobs:
            try:
                write_atomic(target, memoryview(self._maps[index])[offset:offset + length])
                results.append(None)
            except Exception as exc:
                results.append(f'{type(exc).__name__}: {exc}')
        return results

    def close(self) -> None:
        """Stop the child. Batches not answered yet are dropped, not finished: the caller
        stopped waiting for them (an exception, Ctrl-C, a consumer that stopped early)."""
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        if self._pending:
            self._pending.clear()
            self._process.terminate()  # mid-batch: unnamed files vanish with the process
            self._process.join(5)
        else:
            # Every file is written once the last reply is in; the child exits by itself
            # (tearing down its copy of the address space takes a few ms, not waited for
            # here; multiprocessing reaps it later).
            self._process.join(0)
        self._conn.close()
