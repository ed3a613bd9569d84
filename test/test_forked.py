"""Work split across forked processes (``synthetic.generate_world(workers=...)``): same results as
one process, in order, whatever a child does."""
import logging
import multiprocessing
import os

import pytest

from offroad_vla_training.data import forked

needs_fork = pytest.mark.skipif(not forked.can_fork(), reason='needs Linux and 2 CPUs')


def _squares(part, first):
    return [(x * x, os.getpid(), first) for x in part]


@needs_fork
def test_parts_come_back_in_order_from_other_processes():
    items = list(range(1000))
    results = forked.map_parts(_squares, items, parts=3, min_part=100)
    assert len(results) == 3
    flat = [row for part in results for row in part]
    assert [value for value, _, _ in flat] == [x * x for x in items]
    pids = [{pid for _, pid, _ in part} for part in results]
    assert pids[0] == {os.getpid()} and all(len(p) == 1 for p in pids)
    assert len(set.union(*pids)) == 3  # each part in its own process
    assert [{first for _, _, first in part} for part in results] == [{True}, {False}, {False}]
    for process in multiprocessing.active_children():
        process.join(5)  # the children exit by themselves once their part is sent
    assert not multiprocessing.active_children()


@needs_fork
@pytest.mark.parametrize('room', ['small', 'none'])
def test_results_too_big_for_the_shared_memory_come_through_the_pipe(room, monkeypatch):
    if room == 'small':
        monkeypatch.setattr(forked, '_SHARED_BYTES', 64)
    else:
        monkeypatch.setattr(forked, '_shared_memory', lambda: None)
    items = [str(x) * 50 for x in range(800)]
    results = forked.map_parts(lambda part, first: ''.join(part), items, parts=2, min_part=100)
    assert ''.join(results) == ''.join(items) and len(results) == 2


def test_small_inputs_stay_in_this_process():
    results = forked.map_parts(_squares, list(range(10)), parts=4, min_part=100)
    assert results == [[(x * x, os.getpid(), True) for x in range(10)]]


@needs_fork
@pytest.mark.parametrize('how', ['raise', 'crash', 'unpicklable'])
def test_a_failing_child_has_its_part_computed_here(how, caplog):
    parent = os.getpid()

    def fn(part, first):
        if os.getpid() != parent:
            if how == 'raise':
                raise RuntimeError('disk on fire')
            if how == 'crash':
                os._exit(3)
            return [lambda: None]  # cannot be pickled back
        return [x + 1 for x in part]

    with caplog.at_level(logging.WARNING, logger='offroad_vla_training.data.forked'):
        results = forked.map_parts(fn, list(range(600)), parts=2, min_part=100)
    assert [x for part in results for x in part] == list(range(1, 601))
    assert 'part 1 of 2 failed in its process' in caplog.text
    if how == 'raise':
        assert 'RuntimeError: disk on fire' in caplog.text
    if how == 'crash':
        assert 'exit code' in caplog.text


@needs_fork
def test_an_error_here_stops_the_children():
    parent = os.getpid()

    def fn(part, first):
        if os.getpid() == parent:
            raise KeyError('stop')
        import time

        time.sleep(30)  # a child still computing when the parent gives up
        return part

    with pytest.raises(KeyError):
        forked.map_parts(fn, list(range(600)), parts=2, min_part=100)
    assert not [p for p in multiprocessing.active_children() if p.is_alive()]
