"""ORPO hard negatives: the maximiser of S(tau) (brute force) among the frames of the same scene
window that lie outside the exclusion window and differ by at least the minimum mean |dz|;
the z-flip fallback; build_orpo's records, report and flags."""
import json
from pathlib import Path

import numpy as np
import pytest

from offroad_vla_planner.prompting import prompt_messages
from offroad_vla_planner.trajectory import parse_trajectory, split_completion
from offroad_vla_training.data.orad3d import local_path_target
from offroad_vla_training.records import build_orpo
from offroad_vla_training.records.preference import (DEFAULT_EXCLUDE_S, DEFAULT_LAMBDA_GEO,
                                                     DEFAULT_MIN_DZ, SCENE_WINDOW_S, distances,
                                                     frame_times, hard_negatives, negatives,
                                                     scene_windows, score, z_flip)

REAL = Path(__file__).resolve().parent / 'data' / 'orad3d_real'


def brute_force(trajs, times, lam, min_dz, exclude_s, eligible, windows=None):
    """(index, score) per frame, pair by pair in plain Python."""
    windows = np.zeros(len(trajs), int) if windows is None else windows
    best = []
    for i, a in enumerate(trajs):
        top, arg = -np.inf, -1
        for j, b in enumerate(trajs):
            if (j == i or not eligible[j] or windows[j] != windows[i]
                    or abs(times[j] - times[i]) < exclude_s
                    or np.sum(np.all(np.isfinite(b), axis=1)) < 2):
                continue
            both = np.flatnonzero(np.all(np.isfinite(a), axis=1)
                                  & np.all(np.isfinite(b), axis=1))
            if not both.size:
                continue
            dz = sum(abs(b[k, 2] - a[k, 2]) for k in both) / both.size
            dxy = sum(np.linalg.norm(b[k, :2] - a[k, :2]) for k in both) / both.size
            if dz >= min_dz and dz - lam * dxy > top:
                top, arg = dz - lam * dxy, j
        best.append((arg, top))
    return best


def drive(frames, hz=10.0, seed=0):
    """Trajectories of consecutive frames of a nearly straight drive over rolling hills."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / hz
    horizon = np.arange(1, 9) * 0.5
    s = 4.0 * (t[:, None] + horizon[None, :])  # arc length at 4 m/s

    def ground(u):
        return 0.8 * np.sin(u / 9.0) + 0.3 * np.sin(u / 3.1)

    z = ground(s) - ground(4.0 * t)[:, None]
    x = 0.02 * np.sin(t / 3.0)[:, None] * (4.0 * horizon[None, :]) ** 1.5
    w = np.stack([x, 4.0 * horizon[None, :].repeat(frames, 0), z], axis=2)
    return w + rng.normal(0, 0.005, w.shape), t


@pytest.mark.parametrize('lam, min_dz, exclude_s', [(0.0, 0.0, 0.0), (0.3, 0.1, 0.0),
                                                    (2.0, 0.3, 0.25), (0.5, 0.1, 2.0)])
def test_the_search_equals_brute_force(lam, min_dz, exclude_s):
    rng = np.random.default_rng(7)
    trajs = rng.normal(size=(37, 8, 3)) * [1.0, 3.0, 0.4] + [0, 8, 0]
    trajs[5, 2:] = np.nan  # only two valid points: still a candidate
    trajs[9, 1:] = np.nan  # one valid point: never a candidate
    times = np.sort(rng.uniform(0, 4, 37))
    eligible = np.ones(37, dtype=bool)
    eligible[[3, 11]] = False  # e.g. empty text
    found = hard_negatives(trajs, times, lam, min_dz=min_dz, exclude_s=exclude_s,
                           eligible=eligible, chunk_bytes=20_000)
    for i, (arg, top) in enumerate(brute_force(trajs, times, lam, min_dz, exclude_s,
                                               eligible)):
        assert found.index[i] == arg
        if arg < 0:
            assert found.kind[i] == '' and np.isnan(found.score[i])
            continue
        assert found.kind[i] == 'hard' and arg not in (3, 9, 11, i)
        assert found.score[i] == pytest.approx(top, abs=1e-12)
        assert found.score[i] == pytest.approx(score(trajs[arg], trajs[i], lam), abs=1e-12)
        assert (found.dz[i], found.dxy[i]) == pytest.approx(distances(trajs[arg], trajs[i]))
        np.testing.assert_array_equal(found.waypoints[i], trajs[arg])
    if exclude_s == 0.0 and min_dz == 0.0:
        assert (found.index[[i for i in range(37) if i != 9]] >= 0).all()


def test_the_default_negative_is_outside_the_exclusion_window_and_differs_in_z():
    """Three bursts of consecutive frames (10 Hz) of one drive: within a burst the futures are
    near-copies (as neighbouring frames are), bursts 3 s apart climb at other grades and have
    drifted by 3 m in XY. The search without exclusion and minimum takes the neighbour;
    the default one a frame at least the exclusion away, at least the minimum apart in z."""
    times = np.array([0.0, 0.1, 0.2, 3.0, 3.1, 6.0, 6.1])
    grade = np.array([0.010, 0.012, 0.014, 0.050, 0.052, -0.030, -0.028])
    s = 2.0 * np.arange(1, 9)
    w = np.stack([np.broadcast_to(times[:, None], (7, 8)),
                  np.broadcast_to(s, (7, 8)), grade[:, None] * s], axis=2)
    loose = hard_negatives(w, times, DEFAULT_LAMBDA_GEO, min_dz=0.0, exclude_s=0.0)
    assert (np.abs(times[loose.index] - times) <= 0.2).all()  # today's answer: a neighbour
    assert (loose.dz < 0.03).all()
    found = negatives(w, times)
    assert (found.kind == 'hard').all()
    assert (np.abs(times[found.index] - times) >= DEFAULT_EXCLUDE_S).all()
    assert (found.dz >= DEFAULT_MIN_DZ).all()
    expected = brute_force(w, times, DEFAULT_LAMBDA_GEO, DEFAULT_MIN_DZ, DEFAULT_EXCLUDE_S,
                           np.ones(7, bool))
    assert found.index.tolist() == [e[0] for e in expected]
    for i in range(7):
        assert found.dz[i] == pytest.approx(distances(w[found.index[i]], w[i])[0])


def _real_sequences():
    rows = [json.loads(line) for line in
            (REAL / 'test_frames_claude_haiku_outputs.jsonl').read_text().splitlines()
            if line.strip()]
    by_sequence = {}
    for row in sorted(rows, key=lambda r: (r['sequence'], int(r['timestamp']))):
        by_sequence.setdefault(row['sequence'], []).append(row)
    return [(frame_times([r['timestamp'] for r in seq]),
             np.stack([local_path_target(r['gt_points'], 8) for r in seq]))
            for seq in by_sequence.values()]


def test_real_orad3d_negatives_keep_the_window_and_the_minimum():
    sequences = _real_sequences()
    assert len(sequences) == 4 and sum(len(t) for t, _ in sequences) == 797
    near_dt, near_dz = [], []
    for times, w in sequences:
        found = negatives(w, times)
        assert (found.kind == 'hard').all()  # real scenes always hold a candidate
        assert (np.abs(times[found.index] - times) >= DEFAULT_EXCLUDE_S).all()
        assert (found.dz >= DEFAULT_MIN_DZ).all()
        loose = hard_negatives(w, times, min_dz=0.0, exclude_s=0.0)
        near_dt.extend(np.abs(times[loose.index] - times))
        near_dz.extend(loose.dz)
    # Without exclusion and minimum the negative is mostly a neighbour, a few cm away in z.
    assert np.median(near_dt) < 0.5 and np.median(near_dz) < 0.05


def test_long_sequences_are_cut_into_scene_windows():
    assert scene_windows(np.linspace(0, 59, 10)).tolist() == [0] * 10
    assert scene_windows([]).tolist() == []
    windows = scene_windows(np.linspace(0, 150, 151))  # 2 windows: [0, 75) and [75, 150]
    assert windows[:75].tolist() == [0] * 75 and windows[75:].tolist() == [1] * 76
    windows = scene_windows(np.arange(36001) / 10.0)  # an hour: 60 windows of 60 s
    assert windows.max() == 59 and (np.bincount(windows) >= 599).all()
    assert (np.diff(windows) >= 0).all()
    assert SCENE_WINDOW_S == 60.0
    with pytest.raises(ValueError, match='window_s must be a finite number > 0'):
        scene_windows([0.0, 1.0], 0.0)

    # The best candidate by S lies in the other window: it is never taken.
    w, t = drive(1300)  # 130 s: windows [0, 65) and [65, 130)
    w[-1, :, 2] += 5.0  # a huge z gap at the end of the sequence
    found = hard_negatives(w, t)
    first = scene_windows(t) == 0
    assert (found.index[first] < first.sum()).all() and (found.index[first] >= 0).all()
    assert found.index[~first].max() == 1299
    merged = hard_negatives(w, t, window_s=1000.0)
    assert (merged.index[first] == 1299).mean() > 0.9
    ids = scene_windows(t)
    expected = brute_force(w[::13], t[::13], DEFAULT_LAMBDA_GEO, DEFAULT_MIN_DZ,
                           DEFAULT_EXCLUDE_S, np.ones(100, bool), ids[::13])
    sub = hard_negatives(w[::13], t[::13])
    assert sub.index.tolist() == [e[0] for e in expected]


def test_fallback_to_the_z_flip_and_no_negative():
    w, t = drive(25)  # 2.5 s: few frames have a candidate 2 s away
    found = negatives(w, t, pivot='start')
    flips = np.flatnonzero(found.kind == 'z_flip')
    assert flips.size and (found.kind == 'hard').any()
    for i in flips:
        assert found.index[i] == i and found.dxy[i] == 0.0
        np.testing.assert_allclose(found.waypoints[i], z_flip(w[i]))
        assert found.dz[i] == found.score[i] == pytest.approx(
            np.mean(np.abs(z_flip(w[i])[:, 2] - w[i, :, 2])))
        assert found.dz[i] >= DEFAULT_MIN_DZ
    # No candidate at all and a flat trajectory: no negative.
    flat = np.zeros((2, 8, 3))
    flat[:, :, 1] = np.arange(1, 9)
    none = negatives(flat, [0.0, 10.0])
    assert none.kind.tolist() == ['', ''] and none.index.tolist() == [-1, -1]
    assert np.isnan(none.waypoints).all()
    # The fallback honours the pivot.
    climb = flat.copy()
    climb[:, :, 2] = 0.5 + 0.1 * np.arange(8)
    assert negatives(climb, [0.0, 1.0], pivot='origin').dz[0] == pytest.approx(2 * 0.85)
    assert negatives(climb, [0.0, 1.0], pivot='start').dz[0] == pytest.approx(2 * 0.35)
    with pytest.raises(ValueError, match='pivot'):
        negatives(climb, [0.0, 1.0], pivot='top')


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match=r'\(n, N, 3\)'):
        hard_negatives(np.zeros((4, 8)), np.zeros(4))
    with pytest.raises(ValueError, match='times_s must have shape'):
        hard_negatives(np.zeros((4, 8, 3)), np.zeros(3))
    with pytest.raises(ValueError, match='eligible must have shape'):
        hard_negatives(np.zeros((4, 8, 3)), np.zeros(4), eligible=[True])
    for name in ('lambda_geo', 'min_dz', 'exclude_s'):
        with pytest.raises(ValueError, match=f'{name} must be a finite number >= 0'):
            hard_negatives(np.zeros((4, 8, 3)), np.zeros(4), **{name: -1.0})
    with pytest.raises(ValueError, match='min_dz must be a finite'):
        hard_negatives(np.zeros((4, 8, 3)), np.zeros(4), min_dz=float('nan'))
    assert frame_times(['1623733081524', '1623733081673']) == pytest.approx(
        [1623733081.524, 1623733081.673])
    with pytest.raises(ValueError, match="'12a' is not integer milliseconds"):
        frame_times(['1', '12a'])
    empty = hard_negatives(np.zeros((0, 8, 3)), np.zeros(0))
    assert empty.index.size == 0


def test_z_flip_mirrors_elevation_only():
    w = np.array([[0.1, 2.0, 0.2], [0.3, 4.0, 0.5], [0.4, 6.0, 1.0]])
    flipped = z_flip(w)
    np.testing.assert_allclose(flipped[:, :2], w[:, :2])
    np.testing.assert_allclose(flipped[:, 2], [0.2, -0.1, -0.6])
    np.testing.assert_allclose(z_flip(w, 'origin')[:, 2], -w[:, 2])


def test_lambda_geo_trades_xy_against_z():
    # Candidate A: same XY, different z. Candidate B: same z, XY far off but bigger z gap.
    base = np.stack([np.zeros(8), np.arange(1, 9) * 2.0, np.zeros(8)], axis=1)
    a = base.copy()
    a[:, 2] = 0.5
    b = base.copy()
    b[:, 0] += 3.0
    b[:, 2] = 1.0
    trajs = np.stack([base, a, b])
    times = [0.0, 5.0, 10.0]
    assert hard_negatives(trajs, times, 0.0).index[0] == 2  # z only: the larger gap
    assert hard_negatives(trajs, times, 1.0).index[0] == 1  # XY matters: the deceptive one
    # Within the exclusion window or under the minimum, a candidate is not one.
    assert hard_negatives(trajs, times, 1.0, exclude_s=6.0).index[0] == 2
    assert hard_negatives(trajs, times, 1.0, min_dz=0.6).index[0] == 2


# --------------------------------------------------------------------------- build_orpo


@pytest.fixture(scope='module')
def world(tmp_path_factory):
    """Two drives of 13 s (10 s of frames with a 4 s future), small images."""
    from offroad_vla_training.data.synthetic import generate_world

    return generate_world(tmp_path_factory.mktemp('orpo_world') / 'ORAD-3D',
                          scenes={'training': 2}, frames=130, seed=0, width=64, height=48,
                          splits=['training'])


def read_jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def test_build_orpo_defaults_on_the_synthetic_world(world, tmp_path, capsys):
    out, report = tmp_path / 'orpo.jsonl', tmp_path / 'orpo.report.json'
    assert build_orpo.main(['--dataset', str(world), '--split', 'training', '--out', str(out),
                            '--report', str(report), '--z-flip', '--no-progress']) == 0
    records = read_jsonl(out)
    hard = [r for r in records if r['meta']['negative']['kind'] == 'hard']
    flips = [r for r in records if r['meta']['negative']['kind'] == 'z_flip']
    assert len(hard) > 100 and flips
    by_seq = {}
    for r in records:
        if not (r['meta']['negative']['kind'] == 'z_flip'
                and not r['meta']['negative']['fallback']):
            by_seq.setdefault(r['meta']['sequence'], []).append(r)
    assert len(by_seq) == 2
    prompt = prompt_messages('reason', 8, 0.5, 2)
    dz_seen, dxy_seen = [], []
    for seq, rows in by_seq.items():
        gts = {r['meta']['timestamp']: np.array(r['meta']['waypoints']) for r in rows}
        stamps = sorted(gts)
        trajs = np.stack([gts[s] for s in stamps])
        times = frame_times(stamps)
        expected = brute_force(trajs, times, DEFAULT_LAMBDA_GEO, DEFAULT_MIN_DZ,
                               DEFAULT_EXCLUDE_S, np.ones(len(stamps), dtype=bool))
        for r in rows:
            meta, neg = r['meta'], r['meta']['negative']
            i = stamps.index(meta['timestamp'])
            gt = gts[meta['timestamp']]
            dz, dxy = distances(neg['waypoints'], gt)
            assert (neg['dz'], neg['dxy']) == pytest.approx((dz, dxy), abs=1e-12)
            assert dz >= DEFAULT_MIN_DZ
            dz_seen.append(dz)
            dxy_seen.append(dxy)
            assert neg['sequence'] == seq  # same scene
            if neg['kind'] == 'hard':
                assert not neg['fallback']
                # Never within the exclusion window around the frame.
                assert abs(int(neg['timestamp']) - int(meta['timestamp'])) >= 2000
                assert neg['timestamp'] == stamps[expected[i][0]]
                assert neg['score'] == pytest.approx(expected[i][1], abs=1e-9)
                np.testing.assert_allclose(neg['waypoints'], gts[neg['timestamp']])
                assert neg['lambda_geo'] == DEFAULT_LAMBDA_GEO
                assert neg['min_dz'] == DEFAULT_MIN_DZ
                assert neg['exclude_s'] == DEFAULT_EXCLUDE_S
            else:  # no candidate qualified: the z-flip of the frame's own trajectory
                assert neg['fallback'] and expected[i][0] == -1
                assert neg['timestamp'] == meta['timestamp'] and neg['dxy'] == 0.0
                np.testing.assert_allclose(neg['waypoints'], z_flip(gt))
            assert set(r) == {'prompt', 'chosen', 'rejected', 'images', 'meta'}
            assert r['prompt'] == prompt
            chosen, rejected = (r[k][0]['content'][0]['text'] for k in ('chosen', 'rejected'))
            assert r['chosen'][0]['role'] == r['rejected'][0]['role'] == 'assistant'
            assert split_completion(chosen)[0] == split_completion(rejected)[0] != ''
            np.testing.assert_allclose(parse_trajectory(chosen, 8), gt, atol=0.005 + 1e-9)
            np.testing.assert_allclose(parse_trajectory(rejected, 8), neg['waypoints'],
                                       atol=0.005 + 1e-9)
    extra = [r for r in flips if not r['meta']['negative']['fallback']]
    assert extra
    for r in extra:  # the optional second pair: the z-flip of a frame with a hard negative
        gt = np.array(r['meta']['waypoints'])
        rejected = parse_trajectory(r['rejected'][0]['content'][0]['text'], 8)
        np.testing.assert_allclose(rejected[:, :2], gt[:, :2], atol=0.005 + 1e-9)
        np.testing.assert_allclose(rejected[:, 2], 2 * gt[0, 2] - gt[:, 2], atol=0.005 + 1e-9)
        assert r['meta']['negative']['dz'] >= DEFAULT_MIN_DZ
    # The report and stderr give the distribution of the pairs' distances.
    summary = json.loads(report.read_text())
    # Every frame got a negative, so the brute force above saw every candidate.
    assert 'no negative' not in summary['skips']['by_reason']
    neg = summary['negatives']
    assert neg['pairs'] == len(dz_seen) == neg['hard'] + neg['fallback_z_flip']
    assert neg['hard'] == len(hard)
    assert neg['dz']['min'] == pytest.approx(min(dz_seen))
    assert neg['dz']['median'] == pytest.approx(np.median(dz_seen))
    assert neg['dz']['p90'] == pytest.approx(np.percentile(dz_seen, 90))
    assert neg['dxy']['max'] == pytest.approx(max(dxy_seen))
    assert summary['min_dz'] == DEFAULT_MIN_DZ and summary['exclude_s'] == DEFAULT_EXCLUDE_S
    err = capsys.readouterr().err
    assert f'negatives: {neg["pairs"]} ({neg["hard"]} retrieved' in err
    assert f'median {np.median(dz_seen):.3f}' in err and 'mean XY distance' in err


def test_build_orpo_falls_back_and_reports_frames_without_negative(world, tmp_path, capsys):
    """An exclusion longer than the drives leaves no candidate: every pair is a z-flip of a
    ground truth with enough relief; the flat ones are skipped with the reason."""
    out, report = tmp_path / 'orpo.jsonl', tmp_path / 'orpo.report.json'
    assert build_orpo.main(['--dataset', str(world), '--split', 'training', '--out', str(out),
                            '--report', str(report), '--exclude-s', '100', '--min-dz', '0.3',
                            '--no-progress']) == 0
    records = read_jsonl(out)
    assert records and all(r['meta']['negative']['kind'] == 'z_flip'
                           and r['meta']['negative']['fallback'] for r in records)
    assert all(r['meta']['negative']['dz'] >= 0.3 for r in records)
    summary = json.loads(report.read_text())
    assert summary['negatives']['fallback_z_flip'] == len(records)
    assert summary['negatives']['hard'] == 0
    dropped = summary['skips']['by_reason'].get('no negative', 0)
    assert dropped > 0
    reasons = [e['reason'] for e in summary['skips']['examples']
               if e['reason'].startswith('no negative')]
    assert reasons and '100 s or more away' in reasons[0] and '0.3 m' in reasons[0]
    assert f'{len(records)} z-flip fallbacks' in capsys.readouterr().err


@pytest.mark.parametrize('flag, value, message', [
    ('--min-dz', '-0.1', '--min-dz must be a finite number >= 0, got -0.1'),
    ('--min-dz', 'nan', '--min-dz must be a finite number >= 0, got nan'),
    ('--exclude-s', '-2', '--exclude-s must be a finite number >= 0, got -2.0'),
    ('--exclude-s', 'inf', '--exclude-s must be a finite number >= 0, got inf'),
    ('--lambda-geo', '-1', '--lambda-geo must be a finite number >= 0, got -1.0'),
    ('--window-s', '0', '--window-s must be a finite number > 0, got 0.0'),
    ('--min-dz', 'abc', "argument --min-dz: invalid float value: 'abc'"),
])
def test_build_orpo_rejects_bad_values(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit) as exc:
        build_orpo.main(['--dataset', str(tmp_path), '--split', 'training',
                         '--out', str(tmp_path / 'o.jsonl'), flag, value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
