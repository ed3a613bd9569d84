"""Atomic file writes (``file_output``): whole files or none, the older file kept on an error,
the usual permissions, nothing left behind."""
import multiprocessing
import os

import numpy as np
import pytest

from offroad_vla_training.common import file_output


def test_atomic_writes_of_buffers(tmp_path):
    """New folders, replacing a file, several buffers (numpy arrays too), a forked child
    writing beside its parent, and nothing else left in the folder; a failing write keeps
    the older file."""
    folder = tmp_path / 'a' / 'b'
    file_output.write_atomic(folder / 'x.bin', b'first version, longer')
    file_output.write_atomic(folder / 'x.bin', b'new', memoryview(b'-parts'),
                             np.arange(3, dtype=np.uint8))
    assert (folder / 'x.bin').read_bytes() == b'new-parts\x00\x01\x02'

    def child():
        file_output.write_atomic(folder / f'child_{os.getpid()}.bin', b'from the child')

    process = multiprocessing.get_context('fork').Process(target=child)
    process.start()
    process.join(30)
    assert process.exitcode == 0
    with pytest.raises(TypeError):
        file_output.write_atomic(folder / 'x.bin', b'half', object())
    assert (folder / 'x.bin').read_bytes() == b'new-parts\x00\x01\x02'
    names = sorted(p.name for p in folder.iterdir())
    assert names == [f'child_{process.pid}.bin', 'x.bin']
    assert (folder / f'child_{process.pid}.bin').read_bytes() == b'from the child'


def test_streamed_and_text_outputs_are_atomic_and_get_the_usual_permissions(tmp_path):
    """``open_atomic`` and ``write_text_atomic`` (records, metrics, plots, reports): the file
    appears whole or not at all, an error keeps the older file, and new files get 0666 less
    the umask like any other file (``tempfile.mkstemp`` made them 0600)."""
    from offroad_vla_training.records import cli as records

    old_umask = os.umask(0o022)
    try:
        out = tmp_path / 'new' / 'records.jsonl'
        with file_output.open_atomic(out) as handle:
            handle.write('a\n')
            assert not out.exists()  # nothing under the name before the block ends
        assert out.read_text() == 'a\n'
        with pytest.raises(RuntimeError):
            with records.atomic_output(out) as handle:
                handle.write('half')
                raise RuntimeError('interrupted')
        assert out.read_text() == 'a\n'
        with file_output.open_atomic(tmp_path / 'plot.png', 'wb') as handle:
            handle.write(b'\x89PNG')
        file_output.write_text_atomic(tmp_path / 'm.json', '{"x": 1}\n')
        for path in (out, tmp_path / 'plot.png', tmp_path / 'm.json'):
            assert (path.stat().st_mode & 0o777) == 0o644, path
        assert sorted(p.name for p in out.parent.iterdir()) == ['records.jsonl']
        with pytest.raises(ValueError, match="mode must be 'w' or 'wb'"):
            with file_output.open_atomic(tmp_path / 'x', 'a'):
                pass
    finally:
        os.umask(old_umask)
