"""Scene-level bootstrap: intervals around the run's own statistics, narrower with more
scenes, resampling scenes (not frames), paired draws that cancel exactly for a run against
itself, and the statistics of a real evaluate run reproduced from its rows."""
import json
import math

import numpy as np
import pytest

from offroad_vla_training.evaluation import evaluate
from offroad_vla_training.evaluation import intervals


def _rows(num_scenes, frames_per_scene=6, seed=0, offset=0.0, parse_fail_every=0):
    """Rows as evaluate writes them: each scene has its own level of error (frames of one
    drive are alike), with per-frame noise on top."""
    rng = np.random.default_rng(seed)
    levels = 1.0 + offset + rng.normal(0, 0.5, num_scenes)
    rows = []
    for s, level in enumerate(levels):
        for f in range(frames_per_scene):
            i = len(rows)
            key = f'testing_seq{s:03d}_{f:013d}'
            if parse_fail_every and i % parse_fail_every == 0:
                rows.append({'key': key, 'split': 'testing', 'sequence': f'seq{s:03d}',
                             'pred': None, 'parsed': False, 'failure': True})
                continue
            e = abs(level + rng.normal(0, 0.05))
            rows.append({'key': key, 'split': 'testing', 'sequence': f'seq{s:03d}',
                         'pred': [[0, 0, 0]], 'parsed': True,
                         'l2_window': {'1s': 0.5 * e, '2s': e, '3s': 1.5 * e},
                         'final_l2': 2 * e, 'failure': bool(2 * e > 2.0),
                         's_trav': min(1.0, 0.5 + 0.1 * e), 's_z': 0.2 * e})
    return rows


def test_point_estimates_match_the_metrics_of_a_real_run(synthetic_root, tmp_path):
    from offroad_vla_training.data.orad3d import OradDataset

    frames = list(OradDataset(synthetic_root).iter_frames('testing'))
    frames = evaluate.select_frames(frames, 9)
    rng = np.random.default_rng(1)
    predictions = {f.key: evaluate.Prediction(f.waypoints + rng.normal(0, 1.0, 3))
                   for i, f in enumerate(frames) if i != 3}
    result = evaluate.evaluate_frames(frames, predictions, tmp_path, num_plots=0,
                                      progress=False)
    rows = intervals.read_rows(tmp_path)
    m = result['metrics']
    got = intervals.run_intervals(rows, resamples=200)
    assert got['num_frames'] == len(frames)
    assert got['num_scenes'] == len({f.sequence for f in frames}) == 2
    assert got['l2_avg']['value'] == pytest.approx(m['l2']['window']['avg'])
    assert got['failure_rate']['value'] == pytest.approx(m['failure_rate'])
    assert got['s_trav']['value'] == pytest.approx(m['s_trav']['mean'])
    assert got['s_z']['value'] == pytest.approx(m['s_z']['mean'])
    assert intervals.point_estimates(rows)['l2_avg'] == pytest.approx(got['l2_avg']['value'])


def test_intervals_contain_the_estimate_and_shrink_with_more_scenes():
    few = intervals.run_intervals(_rows(6), resamples=1000)
    many = intervals.run_intervals(_rows(60), resamples=1000)
    for result in (few, many):
        for name in intervals.METRICS:
            e = result[name]
            assert e['low'] <= e['value'] <= e['high'], name
            assert e['num_draws'] == 1000

    # Ten times the scenes: about sqrt(10) narrower (averaged over a few test splits).
    def width(num_scenes, name):
        widths = []
        for seed in range(5):
            e = intervals.run_intervals(_rows(num_scenes, seed=seed), resamples=500)[name]
            widths.append(e['high'] - e['low'])
        return np.mean(widths)

    for name in ('l2_avg', 's_trav', 's_z'):
        assert width(60, name) < 0.5 * width(6, name), name
    # Deterministic with its seed; another seed draws other scenes.
    assert intervals.run_intervals(_rows(6), resamples=1000) == few
    assert intervals.run_intervals(_rows(6), resamples=1000, seed=1) != few


def test_scenes_not_frames_are_resampled():
    # Six scenes of 40 near-identical frames: frame resampling would give a tiny interval;
    # the scene bootstrap is as wide as for the six scene means alone.
    rows = _rows(6, frames_per_scene=40)
    one_per_scene = _rows(6, frames_per_scene=1)
    wide = intervals.run_intervals(rows, resamples=2000)['l2_avg']
    alone = intervals.run_intervals(one_per_scene, resamples=2000)['l2_avg']
    assert wide['high'] - wide['low'] == pytest.approx(alone['high'] - alone['low'], rel=0.2)
    # Had each frame been its own scene, the interval would pretend to far more evidence.
    as_frames = [dict(r, sequence=r['key']) for r in rows]
    narrow = intervals.run_intervals(as_frames, resamples=2000)['l2_avg']
    assert narrow['high'] - narrow['low'] < 0.3 * (wide['high'] - wide['low'])
    counts = intervals.scene_counts(6, resamples=50, seed=3)
    assert counts.shape == (50, 6) and np.all(counts.sum(axis=1) == 6)
    assert intervals.run_intervals(rows)['resamples'] == intervals.DEFAULT_RESAMPLES == 2000


def test_parse_failures_count_as_failures_and_leave_l2_out():
    rows = _rows(5, parse_fail_every=4)
    got = intervals.run_intervals(rows, resamples=100)
    fails = sum(bool(r['failure']) for r in rows)
    assert got['failure_rate']['value'] == pytest.approx(fails / len(rows))
    parsed = [r for r in rows if r['pred'] is not None]
    want = np.mean([np.mean([r['l2_window'][h] for r in parsed]) for h in ('1s', '2s', '3s')])
    assert got['l2_avg']['value'] == pytest.approx(want)


def test_paired_difference_of_a_run_with_itself_is_exactly_zero():
    rows = _rows(8, parse_fail_every=5)
    diff = intervals.paired_intervals(rows, json.loads(json.dumps(rows)), resamples=500)
    for name in intervals.METRICS:
        assert diff[name]['value'] == 0.0 and diff[name]['low'] == 0.0
        assert diff[name]['high'] == 0.0
        assert intervals.verdict(diff[name], name) == 'not separated'
    assert diff['num_frames'] == len(rows) and diff['num_only_a'] == diff['num_only_b'] == 0


def test_paired_interval_separates_a_consistently_better_run():
    base = _rows(8)
    better = json.loads(json.dumps(base))
    for r in better:  # every frame 0.3 m better: the scenes' own spread cancels in pairs
        scale = dict(zip(('1s', '2s', '3s'), (0.5, 1.0, 1.5)))
        r['l2_window'] = {h: v - 0.3 * scale[h] for h, v in r['l2_window'].items()}
    diff = intervals.paired_intervals(better, base, resamples=500)
    assert diff['l2_avg']['value'] == pytest.approx(-0.3)
    assert diff['l2_avg']['high'] < 0 and intervals.verdict(diff['l2_avg'], 'l2_avg') == 'better'
    assert intervals.verdict(diff['s_trav'], 's_trav') == 'not separated'
    # Unpaired, the same runs overlap: the scene spread dominates.
    a = intervals.run_intervals(better, resamples=500)['l2_avg']
    b = intervals.run_intervals(base, resamples=500)['l2_avg']
    assert a['high'] > b['low']
    assert diff['l2_avg']['a'] == pytest.approx(a['value'])
    assert diff['l2_avg']['b'] == pytest.approx(b['value'])
    # Only shared frames are paired.
    diff = intervals.paired_intervals(better[:-6], base, resamples=50)
    assert diff['num_frames'] == len(base) - 6 and diff['num_only_b'] == 6
    with pytest.raises(ValueError, match='share no frame'):
        intervals.paired_intervals(better[:1], base[1:], resamples=10)


def test_undefined_statistics_and_formatting():
    rows = [dict(r, s_trav=None) for r in _rows(3)]
    got = intervals.run_intervals(rows, resamples=50)
    assert math.isnan(got['s_trav']['value']) and got['s_trav']['num_draws'] == 0
    assert intervals.format_interval(got['s_trav']) == 'n/a'
    text = intervals.format_interval(got['failure_rate'], 1, 100.0)
    assert text.count('[') == 1 and text.endswith(']')
    with pytest.raises(ValueError):
        intervals.run_intervals([])
