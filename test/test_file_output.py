"""Atomic file writes and the image writer process (``file_output``), and the bag conversion
with the writer process on: the same files, byte for byte, as writing them inline."""
import mmap
import multiprocessing
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import write_arc_bag  # noqa: E402

from offroad_vla_training import bags, file_output  # noqa: E402
from offroad_vla_training.file_output import RangeWriter  # noqa: E402

# What RangeWriter.start looks at: the CPUs this process may run on.
ONE_CPU = len(os.sched_getaffinity(0)) < 2 if hasattr(os, 'sched_getaffinity') else True


@pytest.mark.parametrize('anonymous', [True, False])
def test_atomic_writes_with_and_without_unnamed_files(tmp_path, monkeypatch, anonymous):
    """Both ways of writing a file atomically (an O_TMPFILE file linked under its name, or a
    temp file renamed): new folders, replacing a file, several buffers, a forked child (whose
    /proc/self/fd is not its parent's), and nothing else left in the folder."""
    if anonymous and not file_output._ANONYMOUS_FILES[0]:
        pytest.skip('this system has no O_TMPFILE')
    monkeypatch.setattr(file_output, '_ANONYMOUS_FILES', [anonymous])
    folder = tmp_path / 'a' / 'b'
    file_output.write_atomic(folder / 'x.bin', b'first version, longer')
    file_output.write_atomic(folder / 'x.bin', b'new', memoryview(b'-parts'),
                             np.arange(3, dtype=np.uint8))
    assert (folder / 'x.bin').read_bytes() == b'new-parts\x00\x01\x02'
    assert file_output._ANONYMOUS_FILES == [anonymous]  # still the same way: nothing fell back

    def child():
        file_output.write_atomic(folder / f'child_{os.getpid()}.bin', b'from the child')
        assert file_output._ANONYMOUS_FILES == [anonymous]  # else exit code 1

    process = multiprocessing.get_context('fork').Process(target=child)
    process.start()
    process.join(30)
    assert process.exitcode == 0
    file_output.write_atomic(folder / 'y.bin', b'parent again')
    names = sorted(p.name for p in folder.iterdir())
    assert names == [f'child_{process.pid}.bin', 'x.bin', 'y.bin']
    assert (folder / f'child_{process.pid}.bin').read_bytes() == b'from the child'
    assert (folder / 'y.bin').read_bytes() == b'parent again'


def _mapped(tmp_path, size=200_000):
    data = np.random.default_rng(2).integers(0, 256, size, dtype=np.uint8).tobytes()
    source = tmp_path / 'source.bin'
    source.write_bytes(data)
    with open(source, 'rb') as stream:
        return data, mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)


def test_range_writer_writes_ranges_in_order_and_reports_each_failure(tmp_path):
    data, buf = _mapped(tmp_path)
    writer = RangeWriter([buf])
    view = memoryview(buf)
    assert writer.locate(view[1000:2000]) == (0, 1000)
    assert writer.locate(memoryview(bytearray(10))) is None
    blocked = tmp_path / 'a_file'
    blocked.write_bytes(b'')
    tickets = []
    for batch in range(3):
        jobs = [(0, 5000 * batch + 100 * k, 3000 + k, str(tmp_path / 'out' / f'{batch}_{k}'))
                for k in range(20)]
        if batch == 1:
            jobs[7] = (0, 0, 10, str(blocked / 'cannot_be_here'))
        tickets.append((writer.submit(jobs), jobs))
    for ticket, jobs in tickets:
        results = ticket.result()
        assert ticket.done() and len(results) == len(jobs)
        for (_, offset, length, target), result in zip(jobs, results):
            if target.startswith(str(blocked)):
                assert result and 'NotADirectoryError' in result
            else:
                assert result is None
                assert Path(target).read_bytes() == data[offset:offset + length]
    writer.close()
    assert sorted(os.listdir(tmp_path / 'out'))[:2] == ['0_0', '0_1']
    assert len(os.listdir(tmp_path / 'out')) == 59  # nothing else, no temporary files


def test_a_waiting_caller_writes_the_newest_jobs_and_each_job_is_written_once(tmp_path,
                                                                              monkeypatch):
    """The child is made slow: while waiting for the oldest batch, this process writes jobs
    from the newest end of the queue, the child skips those, and every file is written once,
    by one of the two (each logs what it wrote)."""
    data, buf = _mapped(tmp_path)
    parent, real = os.getpid(), file_output.write_atomic
    logs = tmp_path / 'logs'
    logs.mkdir()

    def logged(target, *buffers):
        if os.getpid() != parent:
            import time

            time.sleep(0.002)
        real(target, *buffers)
        with open(logs / str(os.getpid()), 'a') as log:
            log.write(f'{target}\n')

    monkeypatch.setattr(file_output, 'write_atomic', logged)
    writer = RangeWriter([buf])
    batches = [[(0, 3000 * b + 7 * k, 2000 + k, str(tmp_path / 'out' / f'{b}_{k:02d}'))
                for k in range(16)] for b in range(4)]
    tickets = [writer.submit(jobs) for jobs in batches]
    for ticket, jobs in zip(tickets, batches):
        assert ticket.result() == [None] * len(jobs)
        for _, offset, length, target in jobs:
            assert Path(target).read_bytes() == data[offset:offset + length]
    writer.close()
    assert writer.written_here > 0
    mine = (logs / str(parent)).read_text().split()
    theirs = [line for log in logs.iterdir() if log.name != str(parent)
              for line in log.read_text().split()]
    assert len(mine) == writer.written_here and not set(mine) & set(theirs)
    assert sorted(mine + theirs) == sorted(job[3] for jobs in batches for job in jobs)
    assert max(mine) == batches[-1][-1][3]  # taken from the newest end
    assert len(os.listdir(tmp_path / 'out')) == 64


def test_range_writer_finishes_the_work_of_a_killed_child_itself(tmp_path):
    data, buf = _mapped(tmp_path)
    writer = RangeWriter([buf])
    first = writer.submit([(0, 0, 100, str(tmp_path / 'first'))])
    assert first.result() == [None]
    os.kill(writer._process.pid, signal.SIGKILL)  # the child this test started
    writer._process.join(10)
    jobs = [(0, 10 * k, 500, str(tmp_path / f'after_{k}')) for k in range(5)]
    ticket = writer.submit(jobs)
    assert ticket.result() == [None] * 5
    for _, offset, length, target in jobs:
        assert Path(target).read_bytes() == data[offset:offset + length]
    writer.close()


def test_conversion_with_the_writer_process_writes_the_same_files(tmp_path, monkeypatch):
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=12.0, width=96, height=64, image_kind='jpeg')
    started = []
    original = RangeWriter.start.__func__

    def start(cls, maps):
        writer = original(cls, maps)
        started.append(writer)
        return writer

    monkeypatch.setattr(bags.RangeWriter, 'start', classmethod(start))
    monkeypatch.setattr(bags, 'WRITER_AFTER', 10)
    monkeypatch.setattr(bags, 'DECIDE_BATCH', 8)
    fast = []
    for frame in bags.iter_bag_frames(bag, tmp_path / 'process', workers=2):
        assert frame.image_path.is_file()  # a frame comes once its file is complete
        fast.append(frame)
    if ONE_CPU:
        pytest.skip('one CPU: no writer process')
    assert len(started) == 1 and started[0] is not None
    inline = list(bags.iter_bag_frames(bag, tmp_path / 'inline', workers=0))
    assert len(started) == 1  # workers=0: no process
    assert len(fast) == len(inline) > 50
    for a, b in zip(fast, inline):
        assert a.timestamp == b.timestamp and a.image_path.name == b.image_path.name
        assert a.image_path.read_bytes() == b.image_path.read_bytes()
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
    folder = fast[0].image_path.parent
    assert sorted(os.listdir(folder)) == sorted(f.image_path.name for f in fast)


def test_a_conversion_stopped_early_stops_its_writer_process(tmp_path, monkeypatch):
    if ONE_CPU:
        pytest.skip('one CPU: no writer process')
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=40.0, width=32, height=24, image_kind='jpeg')
    started = []
    original = RangeWriter.start.__func__
    monkeypatch.setattr(bags.RangeWriter, 'start',
                        classmethod(lambda cls, maps: started.append(original(cls, maps))
                                    or started[-1]))
    monkeypatch.setattr(bags, 'WRITER_AFTER', 10)
    monkeypatch.setattr(bags, 'DECIDE_BATCH', 8)
    frames = bags.iter_bag_frames(bag, tmp_path / 'out', workers=1)
    got = [next(frames) for _ in range(150)]
    frames.close()  # the consumer stops: batches in flight are dropped, the child stopped
    assert len(started) == 1 and started[0] is not None
    process = started[0]._process
    process.join(10)
    assert not process.is_alive()
    folder = got[0].image_path.parent
    names = os.listdir(folder)
    assert all(f.image_path.is_file() for f in got)
    assert not [n for n in names if not n.endswith('.jpg')]  # no temporary files


def test_streamed_and_text_outputs_are_atomic_and_get_the_usual_permissions(tmp_path):
    """``open_atomic`` and ``write_text_atomic`` (records, metrics, plots, reports): the file
    appears whole or not at all, an error keeps the older file, and new files get 0666 less
    the umask like any other file (``tempfile.mkstemp`` made them 0600)."""
    from offroad_vla_training import records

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
