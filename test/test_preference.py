"""ORPO hard negatives: the maximiser of S(tau) (brute force), same sequence, never self."""
import json
from pathlib import Path

import numpy as np
import pytest

from offroad_vla_planner.prompting import prompt_messages
from offroad_vla_planner.trajectory import parse_trajectory, split_completion
from offroad_vla_training import build_orpo
from offroad_vla_training.preference import hard_negatives, score, z_flip


def brute_force(trajs, lam, eligible):
    best = []
    for i, a in enumerate(trajs):
        top, arg = -np.inf, -1
        for j, b in enumerate(trajs):
            if j == i or not eligible[j] or np.sum(np.all(np.isfinite(b), axis=1)) < 2:
                continue
            both = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
            s = sum(abs(b[k, 2] - a[k, 2]) for k in np.flatnonzero(both)) / both.sum() - \
                lam * sum(np.linalg.norm(b[k, :2] - a[k, :2])
                          for k in np.flatnonzero(both)) / both.sum()
            if s > top:
                top, arg = s, j
        best.append((arg, top))
    return best


@pytest.mark.parametrize('lam', [0.0, 0.3, 2.0])
def test_vectorised_equals_brute_force(lam):
    rng = np.random.default_rng(7)
    trajs = rng.normal(size=(37, 8, 3)) * [1.0, 3.0, 0.4] + [0, 8, 0]
    trajs[5, 2:] = np.nan  # only two valid points: still a candidate
    trajs[9, 1:] = np.nan  # one valid point: never a candidate
    eligible = np.ones(37, dtype=bool)
    eligible[[3, 11]] = False  # e.g. empty text
    index, scores = hard_negatives(trajs, lam, eligible=eligible, chunk_bytes=20_000)
    for i, (arg, top) in enumerate(brute_force(trajs, lam, eligible)):
        assert index[i] == arg and index[i] != i
        assert index[i] not in (3, 9, 11)
        assert scores[i] == pytest.approx(top, abs=1e-12)
        assert scores[i] == pytest.approx(score(trajs[index[i]], trajs[i], lam), abs=1e-12)


def test_no_candidate_and_bad_shapes():
    index, scores = hard_negatives(np.zeros((1, 8, 3)))
    assert index.tolist() == [-1] and scores[0] == -np.inf
    with pytest.raises(ValueError, match=r'\(n, N, 3\)'):
        hard_negatives(np.zeros((4, 8)))
    with pytest.raises(ValueError, match='eligible must have shape'):
        hard_negatives(np.zeros((4, 8, 3)), eligible=[True])


def test_z_flip_mirrors_elevation_only():
    w = np.array([[0.1, 2.0, 0.2], [0.3, 4.0, 0.5], [0.4, 6.0, 1.0]])
    flipped = z_flip(w)
    np.testing.assert_allclose(flipped[:, :2], w[:, :2])
    np.testing.assert_allclose(flipped[:, 2], [0.2, -0.1, -0.6])
    np.testing.assert_allclose(z_flip(w, 'origin')[:, 2], -w[:, 2])


def read_jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def test_build_orpo_pairs_on_the_synthetic_world(synthetic_root, tmp_path):
    out = tmp_path / 'orpo.jsonl'
    lam = 0.5
    assert build_orpo.main(['--dataset', str(synthetic_root), '--split', 'training',
                            '--out', str(out), '--lambda-geo', str(lam), '--z-flip',
                            '--no-progress']) == 0
    records = read_jsonl(out)
    hard = [r for r in records if r['meta']['negative']['kind'] == 'hard']
    flips = [r for r in records if r['meta']['negative']['kind'] == 'z_flip']
    assert len(hard) > 20 and flips
    by_seq = {}
    for r in hard:
        by_seq.setdefault(r['meta']['sequence'], []).append(r)
    assert len(by_seq) >= 2
    prompt = prompt_messages('reason', 8, 0.5, 2)
    for seq, rows in by_seq.items():
        gts = {r['meta']['timestamp']: np.array(r['meta']['waypoints']) for r in rows}
        stamps = sorted(gts)
        trajs = np.stack([gts[t] for t in stamps])
        expected = brute_force(trajs, lam, np.ones(len(stamps), dtype=bool))
        for r in rows:
            meta, neg = r['meta'], r['meta']['negative']
            i = stamps.index(meta['timestamp'])
            assert neg['sequence'] == seq  # same sequence
            assert neg['timestamp'] != meta['timestamp']  # never itself
            assert neg['timestamp'] == stamps[expected[i][0]]
            assert neg['score'] == pytest.approx(expected[i][1], abs=1e-9)
            np.testing.assert_allclose(neg['waypoints'], gts[neg['timestamp']])
            assert set(r) == {'prompt', 'chosen', 'rejected', 'images', 'meta'}
            assert r['prompt'] == prompt
            chosen, rejected = (r[k][0]['content'][0]['text'] for k in ('chosen', 'rejected'))
            assert r['chosen'][0]['role'] == r['rejected'][0]['role'] == 'assistant'
            assert split_completion(chosen)[0] == split_completion(rejected)[0] != ''
            np.testing.assert_allclose(parse_trajectory(chosen, 8), gts[meta['timestamp']],
                                       atol=0.005 + 1e-9)
            np.testing.assert_allclose(parse_trajectory(rejected, 8), neg['waypoints'],
                                       atol=0.005 + 1e-9)
    for r in flips:
        gt = np.array(r['meta']['waypoints'])
        rejected = parse_trajectory(r['rejected'][0]['content'][0]['text'], 8)
        np.testing.assert_allclose(rejected[:, :2], gt[:, :2], atol=0.005 + 1e-9)
        np.testing.assert_allclose(rejected[:, 2], 2 * gt[0, 2] - gt[:, 2], atol=0.005 + 1e-9)


def test_lambda_geo_trades_xy_against_z():
    # Candidate A: same XY, different z. Candidate B: same z, XY far off but bigger z gap.
    base = np.stack([np.zeros(8), np.arange(1, 9) * 2.0, np.zeros(8)], axis=1)
    a = base.copy()
    a[:, 2] = 0.5
    b = base.copy()
    b[:, 0] += 3.0
    b[:, 2] = 1.0
    trajs = np.stack([base, a, b])
    assert hard_negatives(trajs, 0.0)[0][0] == 2  # z only: the larger gap
    assert hard_negatives(trajs, 1.0)[0][0] == 1  # XY matters: the deceptive one


def test_complete_trajectories_take_the_float32_screen_with_the_same_answer():
    rng = np.random.default_rng(3)
    for scale, decimals in ((1.0, None), (30.0, 0), (0.01, 3)):
        trajs = rng.normal(size=(150, 8, 3)) * scale
        if decimals is not None:
            trajs = np.round(trajs, decimals)  # exact ties between candidates
        trajs[40:60] = trajs[0]  # duplicated drives
        fast = hard_negatives(trajs, 0.7)  # every point valid: the screened path
        # One frame without valid points sends the very same frames through the general path.
        padded = np.concatenate([trajs, np.full((1, 8, 3), np.nan)])
        general = hard_negatives(padded, 0.7)
        np.testing.assert_array_equal(fast[0], general[0][:-1])
        np.testing.assert_array_equal(fast[1], general[1][:-1])


def _real_orad_paths():
    """The ground-truth paths of the real ORAD-3D test frames (first 8 points)."""
    path = (Path(__file__).resolve().parent / 'data' / 'orad3d_real'
            / 'test_frames_claude_haiku_outputs.jsonl')
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return np.array([r['gt_points'][:8] for r in rows if len(r['gt_points']) >= 8])


@pytest.mark.parametrize('lam, split', [(0.05, False), (1.0, False), (4.0, False),
                                        (1.0, True)])
def test_pruned_search_gives_the_all_pairs_answer(monkeypatch, lam, split):
    """Long sequences (a bag is one) go through the bound-pruned search: the same indices and
    the same score bits as the all-pairs float32-screened search, on real ORAD-3D paths, on
    drives with exact ties and duplicates, and with frames that may not be negatives; also
    with the query blocks shared out between processes (``split``)."""
    from offroad_vla_training import forked, preference

    if split and not forked.can_fork():
        pytest.skip('needs Linux and 2 CPUs')
    split_calls = []
    if split:
        monkeypatch.setattr(preference, 'PARALLEL_MIN', 10)
        monkeypatch.setattr(preference, 'map_parts', lambda *a, **k: split_calls.append(
            k['parts']) or forked.map_parts(*a, **k))

    rng = np.random.default_rng(11)
    real = _real_orad_paths()
    assert len(real) > 700
    t = np.arange(1, 9)[None, :] * 0.5
    speed, curve, grade = (rng.uniform(1, 9, (600, 1)), rng.normal(0, 0.05, (600, 1)),
                           rng.normal(0, 0.08, (600, 1)))
    s = speed * t
    drives = np.stack([0.5 * curve * s ** 2, s, grade * s], axis=2)
    tied = np.round(drives, 0)  # many exact ties between candidates
    tied[100:130] = tied[5]  # duplicated drives
    monkeypatch.setattr(preference, 'PRUNE_MIN', 10)
    pruned_calls, handed_over = [], []
    original = preference._hard_negatives_pruned
    monkeypatch.setattr(preference, '_hard_negatives_pruned',
                        lambda *a, **k: pruned_calls.append(1) or original(*a, **k))
    complete = preference._hard_negatives_complete
    monkeypatch.setattr(preference, '_hard_negatives_complete',
                        lambda *a, **k: handed_over.append(1) or complete(*a, **k))
    for trajs in (real, drives, tied, np.concatenate([real, drives])):
        eligible = rng.random(len(trajs)) > 0.2
        for mask in (None, eligible):
            got = hard_negatives(trajs, lam, eligible=mask)
            assert not handed_over  # the bounds did the work
            cand = np.flatnonzero(np.ones(len(trajs), bool) if mask is None else mask)
            want = complete(trajs, trajs[cand], cand, lam, preference._CHUNK_BYTES)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
            assert (got[0] != np.arange(len(trajs))).all()
            if mask is not None:
                assert mask[got[0]].all()
    assert len(pruned_calls) == 8
    assert split_calls == ([min(forked.cpus(), 4)] * 8 if split else [])
    # lambda_geo 0 (z only) has no XY bound to prune with: the all-pairs search answers.
    hard_negatives(drives, 0.0)
    assert len(pruned_calls) == 8 and handed_over == [1]


def test_pruned_search_hands_over_where_the_bounds_do_not_bite(monkeypatch):
    """Paths like noise (Z as large as XY): the coarse bound keeps most pairs, so the search
    goes back to all pairs (same answer) rather than getting slower than it."""
    from offroad_vla_training import preference

    monkeypatch.setattr(preference, 'PRUNE_MIN', 10)
    complete = []
    original = preference._hard_negatives_complete
    monkeypatch.setattr(preference, '_hard_negatives_complete',
                        lambda *a, **k: complete.append(1) or original(*a, **k))
    noise = np.random.default_rng(4).normal(size=(700, 8, 3))
    got = hard_negatives(noise, 1.0)
    assert complete == [1]  # handed over
    want = original(noise, noise, np.arange(700), 1.0, preference._CHUNK_BYTES)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
