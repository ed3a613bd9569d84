"""Pure work on a list split across forked processes that inherit the list.

``map_parts(fn, items)`` returns ``[fn(part, first) for part in parts]`` for contiguous parts of
``items``, the parts after the first computed by forked children. A child sees ``items`` and
everything ``fn`` needs (a fitted refiner, its trees) as they are in the parent, so nothing is
pickled going in; only each part's result comes back through a pipe.

The record builders use it for the frames a bag source holds after its first pass: turning a
frame into its record is a pure function of the frame, and it was the single largest cost of
``build_sft --bag`` left once the images are written beside the reading.

Why not ``multiprocessing.Pool``: its workers get their inputs pickled (a frame costs about as
much to pickle as to turn into a record), and a Pool's daemonic workers may not fork again.
"""
from __future__ import annotations

import logging
import mmap
import multiprocessing
import os
import pickle
import sys
from typing import Callable, List, Sequence, TypeVar

LOG = logging.getLogger(__name__)

T = TypeVar('T')
R = TypeVar('R')


def cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def can_fork() -> bool:
    """Whether a forked helper process can run beside this one: Linux (fork is missing on
    Windows and unsafe on macOS), two CPUs or more, and not a daemonic process (a Pool or
    DataLoader worker, which may not start children)."""
    return (sys.platform.startswith('linux') and cpus() >= 2
            and not multiprocessing.current_process().daemon)


# A child's result comes back pickled through memory shared with the parent (a pipe moves a
# few MB of records text in 64 kB steps: measured 4.5 ms against 1.4 ms for 1.5 MB); a result
# bigger than this goes through the pipe. The mapping only takes memory where it is written.
_SHARED_BYTES = 1 << 30


def _child(conn, fn, part, shared) -> None:
    try:
        data = pickle.dumps((True, fn(part, False)), protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException as exc:  # the parent redoes the part and raises it there
        data = pickle.dumps((False, f'{type(exc).__name__}: {exc}'))
    try:
        if shared is not None and len(data) <= len(shared):
            shared[:len(data)] = data
            conn.send_bytes(b'S' + len(data).to_bytes(8, 'little'))
        else:
            conn.send_bytes(b'P' + data)
    finally:
        conn.close()


def _receive(receive, shared):
    """``(ok, value)`` from a child: the pickle's length in ``shared`` ('S'), or the pickle
    itself ('P')."""
    message = receive.recv_bytes()
    if message[:1] == b'S' and shared is not None:
        return pickle.loads(shared[:int.from_bytes(message[1:9], 'little')])
    if message[:1] == b'P':
        return pickle.loads(message[1:])
    raise pickle.UnpicklingError(f'unexpected message from the child: {message[:16]!r}')


def _shared_memory():
    try:
        return mmap.mmap(-1, _SHARED_BYTES, flags=mmap.MAP_SHARED | getattr(
            mmap, 'MAP_ANONYMOUS', getattr(mmap, 'MAP_ANON', 0)) | getattr(
            mmap, 'MAP_NORESERVE', 0))
    except (OSError, ValueError, OverflowError):
        return None


def map_parts(fn: Callable[[Sequence[T], bool], R], items: Sequence[T],
              parts: int = 0, min_part: int = 256) -> List[R]:
    """``fn(part, first)`` for ``parts`` contiguous parts of ``items`` (0: one per CPU), in
    order; ``first`` is True only for the part this process computes itself (the place for a
    progress bar). Parts are at least ``min_part`` items; with one part, or where
    ``can_fork()`` is False, this is ``[fn(items, True)]``.

    ``fn`` must be a pure function of its part: a child's side effects stay in the child. A
    part whose child fails (an exception, a crash, a result that cannot be pickled) is
    computed again here, so the result and any exception are what one process would give.
    """
    n = len(items)
    parts = min(parts or cpus(), n // max(1, min_part))
    if parts < 2 or not can_fork():
        return [fn(items, True)]
    bounds = [n * k // parts for k in range(parts + 1)]
    context = multiprocessing.get_context('fork')
    children = []
    answered = set()
    try:
        for k in range(1, parts):
            receive, send = context.Pipe(duplex=False)
            part = items[bounds[k]:bounds[k + 1]]
            shared = _shared_memory()
            process = context.Process(target=_child, args=(send, fn, part, shared),
                                      name=f'part-{k}', daemon=True)
            process.start()
            send.close()
            children.append((process, receive, part, shared))
        results = [fn(items[:bounds[1]], True)]
        for k, (process, receive, part, shared) in enumerate(children, start=1):
            try:
                ok, value = _receive(receive, shared)
            except (EOFError, OSError, pickle.UnpicklingError):
                ok, value = False, f'the child process ended (exit code {process.exitcode})'
            answered.add(k)
            if not ok:
                LOG.warning('part %d of %d failed in its process (%s); computing it here',
                            k, parts, value)
                value = fn(part, False)
            results.append(value)
        return results
    finally:
        for k, (process, receive, _, shared) in enumerate(children, start=1):
            receive.close()
            if shared is not None:
                shared.close()
            if k in answered:
                # The child is exiting by itself (tearing down its copy of the address space
                # takes a few ms, not waited for: multiprocessing reaps it later).
                process.join(0)
            else:
                # The caller gave up (an exception, Ctrl-C): a child still computing is
                # stopped.
                process.terminate()
                process.join(5)
