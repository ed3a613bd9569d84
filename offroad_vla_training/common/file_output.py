"""Files written so that no reader ever sees half of one.

Every output of the project (images, records, metrics, plots, reports) is written into a temp
file in the target's folder and renamed over the target once complete: an interrupted run
leaves whole files or none, and an older file stays as it was until the new one is whole.
"""
from __future__ import annotations

import contextlib
import os
import threading


@contextlib.contextmanager
def open_atomic(path, mode: str = 'w', fsync: bool = False, encoding: str = 'utf-8'):
    """A file to stream into (``mode`` 'w' or 'wb') that appears under ``path`` only once the
    block completes: written as a temp file in the same folder (made if missing), then renamed
    over ``path`` (after an ``fsync`` when asked). On an error the temp file is removed and an
    older file at ``path`` stays as it was. The file gets the permissions of any new file (0666
    less the umask; ``tempfile.mkstemp`` would make it 0600, unreadable to other users).
    """
    if mode not in ('w', 'wb'):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    target = os.fspath(path)
    folder, name = os.path.split(target)
    # A name of this process and thread: writers of the same file never share a temp file.
    tmp = os.path.join(folder, f'.{name}.{os.getpid()}.{threading.get_ident()}.tmp')
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, 'O_BINARY', 0)
    try:
        fd = os.open(tmp, flags, 0o666)
    except FileNotFoundError:
        os.makedirs(folder, exist_ok=True)
        fd = os.open(tmp, flags, 0o666)
    try:
        with os.fdopen(fd, mode, **({'encoding': encoding} if mode == 'w' else {})) as handle:
            yield handle
            handle.flush()
            if fsync:
                os.fsync(fd)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_atomic(path, *buffers) -> None:
    """Write bytes (or any buffers, concatenated) atomically (``open_atomic``)."""
    with open_atomic(path, 'wb') as handle:
        for buffer in buffers:
            handle.write(buffer)


def write_text_atomic(path, text: str, encoding: str = 'utf-8') -> None:
    """Write text atomically (``open_atomic``)."""
    with open_atomic(path, 'w', encoding=encoding) as handle:
        handle.write(text)
