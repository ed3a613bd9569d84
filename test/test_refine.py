"""Language refinement: the text agrees with the geometry it describes; raw captions do not.

The reader below is deliberately independent of the refiner's templates: it looks for turn
phrases ("left turn", "curves ... to the right"), "straight", and slope words the way a person
skimming the text would, and it is checked on the real LLM-refined texts too.
"""
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from offroad_vla_training.data.frames import SkipReport
from offroad_vla_training.data.orad3d import OradDataset
from offroad_vla_training.language import motion as stage
from offroad_vla_training.language.motion import (MotionPool, RefineConfig, motion_features,
                                                  obstacles_near_path)
from offroad_vla_training.language.refine import OfflineRefiner

_TURN_RES = (
    re.compile(r'\b(left|right)(?:ward|-hand)?\s+(?:turn|curve|bend|arc|drift|trajectory)'),
    re.compile(r'\b(?:turn|curv|bend|veer|bear|swing|swerv|arc|drift|head)\w*\s+'
               r'(?:\w+\s+){0,3}?(left|right)\b'),
)
_UP = re.compile(r'\b(uphill|climb\w*|ascen\w*|ris(?:e|es|ing)|upward|upslope|incline)\b')
_DOWN = re.compile(r'\b(downhill|descen\w*|drop\w*|fall(?:s|ing)?|downward|downslope|dips?)\b')


def read_turn(text):
    text = text.lower()
    hits = [(m.start(), m.group(1)) for r in _TURN_RES for m in r.finditer(text)]
    if hits:
        return min(hits)[1]
    return 'straight' if re.search(r'\bstraight\b', text) else None


def read_slope(text):
    text = text.lower()
    return {name for name, r in (('up', _UP), ('down', _DOWN)) if r.search(text)}


def geometry_labels(waypoints):
    """(turn label or None, slope label or None) where the geometry is unambiguous."""
    p = np.vstack([np.zeros((1, 3)), np.asarray(waypoints, dtype=float)])
    length = float(np.sum(np.hypot(*np.diff(p[:, :2], axis=0).T)))
    if length < 5.0:
        return None, None
    x, z = p[:, 0], p[:, 2]
    extreme = x[np.argmax(np.abs(x))]
    turn = None
    if abs(extreme) / length > 0.08:
        turn = 'right' if extreme > 0 else 'left'
    elif np.max(np.abs(x)) / length < 0.02:
        turn = 'straight'
    slope = None
    rising = all(z[k] >= z[:k].max() - 0.05 for k in range(1, len(z)))
    falling = all(z[k] <= z[:k].min() + 0.05 for k in range(1, len(z)))
    if z[-1] > max(0.3, 0.03 * length) and rising:
        slope = 'up'
    elif z[-1] < -max(0.3, 0.03 * length) and falling:
        slope = 'down'
    elif np.max(np.abs(z)) < 0.05:
        slope = 'flat'
    return turn, slope


def slope_sign_agreement(items):
    """Where the path ends clearly higher or lower, the text must name that direction."""
    ok = n = 0
    for waypoints, text in items:
        p = np.asarray(waypoints, dtype=float)
        length = float(np.sum(np.hypot(*np.diff(np.vstack([[0, 0, 0], p])[:, :2], axis=0).T)))
        if abs(p[-1, 2]) > max(0.3, 0.015 * length):
            n += 1
            ok += ('up' if p[-1, 2] > 0 else 'down') in read_slope(text)
    return ok / max(n, 1), n


def agreement(items):
    """Fraction of decisive (turn, slope) labels the texts agree with, and the counts."""
    turn_ok = turn_n = slope_ok = slope_n = 0
    for waypoints, text in items:
        turn, slope = geometry_labels(waypoints)
        if turn is not None:
            turn_n += 1
            turn_ok += read_turn(text) == turn
        if slope is not None:
            slope_n += 1
            words = read_slope(text)
            slope_ok += (words == set()) if slope == 'flat' else (words == {slope})
    return turn_ok / max(turn_n, 1), turn_n, slope_ok / max(slope_n, 1), slope_n


@pytest.fixture(scope='module')
def synthetic_frames(synthetic_root):
    ds = OradDataset(synthetic_root)
    frames = []
    for split in ds.splits:
        frames += list(ds.iter_frames(split, report=SkipReport()))
    assert len(frames) > 100
    return frames


def test_refined_text_agrees_with_geometry_and_raw_does_not(synthetic_frames):
    refiner = OfflineRefiner().fit(synthetic_frames)
    refined = [(f.waypoints, refiner.refine(f)) for f in synthetic_frames]
    raw = [(f.waypoints, f.caption) for f in synthetic_frames]
    turn_acc, turn_n, slope_acc, slope_n = agreement(refined)
    n = len(synthetic_frames)
    assert turn_n >= 0.5 * n and slope_n >= 0.15 * n, (turn_n, slope_n, n)
    assert turn_acc >= 0.99 and slope_acc >= 0.99, (turn_acc, slope_acc)
    sign_acc, sign_n = slope_sign_agreement(refined)
    assert sign_n >= 0.15 * n and sign_acc >= 0.99, (sign_acc, sign_n)
    raw_turn, _, raw_slope, _ = agreement(raw)
    assert raw_turn < 0.7 and raw_slope < 0.7, (raw_turn, raw_slope)
    for _, text in refined:
        assert not re.search(r'\d', text), text  # no numbers
        assert '<trajectory>' not in text
    # Varied phrasing, not a fixed code: many distinct turn sentences for the same label.
    lefts = {part for w, t in refined for part in t.split('. ') if read_turn(part) == 'left'}
    assert len(lefts) >= 6
    # The frames are timed (poses targets): each gets a speed decision, all three occur.
    assert {d.speed for d in refiner.describe_many(synthetic_frames)} == set(stage.SPEEDS)
    # Deterministic.
    again = OfflineRefiner().fit(synthetic_frames)
    assert [again.refine(f) for f in synthetic_frames[:20]] == [t for _, t in refined[:20]]


def test_real_trajectories_and_reader_on_real_llm_text(real_data_dir):
    rows = [json.loads(line) for line in
            (real_data_dir / 'refine_samples.jsonl').read_text().splitlines() if line.strip()]
    assert len(rows) == 20
    pool = MotionPool()
    for row in rows:
        pool.add(row['seq'], row['gt_points'])
    refiner = OfflineRefiner(pool=pool)
    ours = [(row['gt_points'], refiner.describe_waypoints(
        row['gt_points'], f"{row['seq']}_{row['ts']}", row['seq'], row['original_text']).text)
        for row in rows]
    turn_acc, turn_n, slope_acc, slope_n = agreement(ours)
    sign_acc, sign_n = slope_sign_agreement(ours)
    assert turn_n >= 15 and slope_n >= 2 and sign_n >= 8
    assert turn_acc == 1.0 and slope_acc == 1.0 and sign_acc == 1.0
    # The reader understands real refined text (the paper's LLM output) on direction.
    llm_turn, llm_n, _, _ = agreement([(row['gt_points'], row['refined_text']) for row in rows])
    assert llm_n == turn_n and llm_turn >= 0.85
    raw_turn, _, _, _ = agreement([(row['gt_points'], row['original_text']) for row in rows])
    assert raw_turn < 0.5


def _arc(turn_deg, length=16.0, n=8, climb=0.0):
    """n points along a constant-curvature arc whose heading changes by turn_deg."""
    s = np.linspace(length / n, length, n)
    k = np.radians(turn_deg) / length
    if abs(k) < 1e-9:
        x, y = np.zeros(n), s
    else:
        x, y = (1 - np.cos(k * s)) / k, np.sin(k * s) / k
    return np.stack([x, y, climb * s], axis=1)


def test_stage2_strength_is_relative_to_other_sequences():
    probe = _arc(25.0)
    gentle_world, sharp_world = MotionPool(), MotionPool()
    for i in range(30):
        gentle_world.add(f'seq{i % 3}', _arc(8.0 + i * 0.4))
        sharp_world.add(f'seq{i % 3}', _arc(40.0 + i * 0.5))
    words = {}
    for name, pool in (('gentle', gentle_world), ('sharp', sharp_world)):
        d = OfflineRefiner(pool=pool).describe_waypoints(probe, 'k', 'probe_seq')
        words[name] = d.turn_strength
        assert d.motion.turn == 'right'
    assert words == {'gentle': 'sharp', 'sharp': 'gentle'}
    # The frame's own sequence does not define its scale: adding extreme turns to it changes
    # nothing while other sequences are available.
    for i in range(40):
        gentle_world.add('probe_seq', _arc(55.0))
    d = OfflineRefiner(pool=gentle_world).describe_waypoints(probe, 'k', 'probe_seq')
    assert d.turn_strength == 'sharp'
    # Without a pool: absolute bands; the mirror image turns the other way.
    d = OfflineRefiner().describe_waypoints(probe * [-1, 1, 1], 'k')
    assert d.motion.turn == 'left' and d.turn_strength == 'moderate'


def test_speed_sentence_follows_the_mean_speed_over_the_horizon():
    from offroad_vla_training.evaluation.directions import parse_slope, parse_turn
    from offroad_vla_training.language import wording

    def timed(speeds, dt=0.5):
        """Straight ahead, the vehicle at ``speeds[i]`` m/s during the i-th interval."""
        y = np.cumsum(np.asarray(speeds) * dt)
        return np.stack([np.zeros_like(y), y, np.zeros_like(y)], axis=1)

    refiner = OfflineRefiner()
    cases = {'slower': timed(np.linspace(4.0, 2.5, 8)), 'steady': timed([4.0] * 8),
             'faster': timed(np.linspace(4.0, 5.5, 8))}
    for want, path in cases.items():
        d = refiner.describe_waypoints(path, f'k_{want}', dt=0.5)
        assert d.speed == want and d.summary()['speed'] == want
        assert d.text.endswith(wording.sentence(wording.pace_sentence(want, f'k_{want}')))
    # Against the first interval's speed: slow at first, then steady, is speeding up.
    assert stage.speed_class(timed([3.0] + [4.0] * 7), 0.5) == 'faster'
    assert stage.speed_class(timed([5.0] + [4.0] * 7), 0.5) == 'slower'
    # Untimed paths (local_path targets, no dt) get no speed sentence.
    d = refiner.describe_waypoints(cases['slower'], 'k', dt=None)
    assert d.speed is None and 'speed' not in d.summary() and 'slow' not in d.text.lower()
    # Speed words are never read as a side or a slope.
    for options in wording._PACE.values():
        for text in options:
            assert parse_turn(text) is None and parse_slope(text) is None
            assert read_turn(text) is None and read_slope(text) == set()


def test_slope_phases_and_obstacle_sides():
    config = RefineConfig()
    p = _arc(0.0, length=20.0, n=10)
    p[:, 2] = np.where(p[:, 1] > 10.0, (p[:, 1] - 10.0) * 0.08, 0.0)  # level, then climbing
    m = motion_features(p, config)
    assert m.turn == 'straight' and m.slope == 'up' and m.phases[0] == 'flat' and \
        m.phases[-1] == 'up'
    text = OfflineRefiner().describe_waypoints(p, 'key').text
    assert read_slope(text) == {'up'} and re.search(r'\b(level|flat)\b', text.lower())
    grid = np.full((100, 100, 16), 255, dtype=np.uint8)
    grid[:, :, 5] = 0
    # Rock 2 m left of the path at y = 12 m; water 1.5 m right at y = 15 m; a rock far away.
    cell = lambda x, y: (int((x + 25.0) / 0.5), int((y - 5.7) / 0.5))  # noqa: E731
    ix, iy = cell(-2.0, 12.0)
    grid[ix, iy, 5:8] = 7
    ix, iy = cell(1.5, 15.0)
    grid[ix, iy, 5] = 4
    ix, iy = cell(15.0, 40.0)
    grid[ix, iy, 5] = 7
    found = {(o.label, o.side) for o in obstacles_near_path(p, grid, config)}
    assert found == {(7, 'left'), (4, 'right')}
    text = OfflineRefiner().describe_waypoints(p, 'key', occupancy=grid).text.lower()
    assert 'left' in text and 'right' in text and 'water' in text and 'rock' in text
    assert read_turn(text) == 'straight'  # obstacle sides are not read as turns


class _StubChat:
    """An OpenAI-compatible /chat/completions stub on 127.0.0.1 (http.server in a thread)."""

    def __init__(self, answers):
        import http.server
        import threading

        stub = self
        self.answers = list(answers)
        self.requests = []

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 (http.server API)
                body = json.loads(self.rfile.read(int(self.headers['Content-Length'])))
                stub.requests.append((self.path, dict(self.headers), body))
                answer = stub.answers.pop(0) if stub.answers else 'fine'
                if answer is None:
                    self.send_response(500)
                    self.end_headers()
                    return
                data = json.dumps({'choices': [{'message': {'role': 'assistant',
                                                            'content': answer}}]}).encode()
                self.send_response(200)
                self.send_header('Content-Type', 'application/json')
                self.send_header('Content-Length', str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(('127.0.0.1', 0), Handler)
        self.url = f'http://127.0.0.1:{self.server.server_address[1]}/v1'
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)


def test_llm_refiner_against_a_local_stub(synthetic_frames, tmp_path):
    import base64

    from offroad_vla_training.language.refine_llm import load_settings, make_refiner

    stub = _StubChat(['The track bends to the left over level ground; keep off the rocks.',
                      'Turn left in 12 m.',  # numbers: rejected, offline text used
                      None])  # HTTP 500: offline text used
    try:
        config = tmp_path / 'refine.yaml'
        config.write_text('backend: llm\nllm:\n  model: stub-vlm\n  timeout_s: 5\n')
        env = {'OFFROAD_REFINE_URL': stub.url, 'OFFROAD_REFINE_API_KEY': 'secret-token'}
        settings = load_settings(config, env=env)
        assert settings.llm.url == stub.url and settings.backend == 'llm'
        refiner = make_refiner(settings, env=env)
        frame = synthetic_frames[0]
        offline = refiner.offline.refine(frame)
        texts = [refiner.refine(frame) for _ in range(3)]
    finally:
        stub.close()
    assert texts[0].startswith('The track bends to the left')
    assert texts[1] == texts[2] == offline
    assert refiner.calls == 3 and refiner.fallbacks == 2
    path, headers, body = stub.requests[0]
    assert path == '/v1/chat/completions'
    assert headers['Authorization'] == 'Bearer secret-token'
    assert body['model'] == 'stub-vlm'
    content = body['messages'][0]['content']
    urls = [c['image_url']['url'] for c in content if c['type'] == 'image_url']
    assert len(urls) == 3  # camera image, XY plot, elevation plot
    for url in urls:
        assert url.startswith('data:image/png;base64,')
        assert base64.b64decode(url.split(',', 1)[1])[:8] == b'\x89PNG\r\n\x1a\n'
    assert base64.b64decode(urls[0].split(',', 1)[1]) == frame.image_path.read_bytes()
    assert any(offline in c.get('text', '') for c in content)  # the geometric draft


def test_refine_settings_validation(tmp_path):
    from offroad_vla_training.language.refine_llm import load_settings, make_refiner

    bad = tmp_path / 'bad.yaml'
    bad.write_text('backend: gemini\n')
    with pytest.raises(ValueError, match='backend must be one of'):
        load_settings(bad, env={})
    bad.write_text('offline:\n  straight_ratoi: 0.1\n')
    with pytest.raises(ValueError, match="unknown keys \\['straight_ratoi'\\]"):
        load_settings(bad, env={})
    settings = load_settings(None, env={})
    assert make_refiner(settings).name == 'offline'
    with pytest.raises(ValueError, match='needs a URL and a model'):
        make_refiner(settings, backend='llm', env={})
    shipped = load_settings(Path(__file__).parents[1] / 'config' / 'refine.yaml', env={})
    assert shipped.backend == 'offline' and shipped.offline == RefineConfig()


def test_occupancy_formats_reach_the_obstacle_sentence(tmp_path):
    from offroad_vla_training.data.frames import Frame

    p = _arc(0.0, length=20.0, n=8)
    grid = np.full((100, 100, 16), 255, dtype=np.uint8)
    grid[:, :, 5] = 0
    ix, iy = int((-2.0 + 25.0) / 0.5), int((12.0 - 5.7) / 0.5)
    grid[ix, iy, 5:7] = 7
    sparse = np.argwhere(grid != 255)
    sparse = np.column_stack([sparse, grid[tuple(sparse.T)]])
    paths = {'dense.npy': grid, 'sparse.npy': sparse}
    for name, array in paths.items():
        np.save(tmp_path / name, array)
    np.savez(tmp_path / 'dense.npz', occupancy=grid)
    (tmp_path / 'broken.npy').write_bytes(b'\x93NUMPY garbage')
    refiner = OfflineRefiner()
    texts = {}
    for name in ('dense.npy', 'sparse.npy', 'dense.npz', 'broken.npy'):
        frame = Frame('orad3d', 'training', 's', '1623731220000', tmp_path / 'x.png', p,
                      occupancy_path=tmp_path / name)
        texts[name] = refiner.refine(frame)
    assert texts['dense.npy'] == texts['sparse.npy'] == texts['dense.npz']
    assert 'rock' in texts['dense.npy'] and 'left' in texts['dense.npy']
    assert 'rock' not in texts['broken.npy'] and refiner.occupancy_errors == 1


def _random_paths(rng, n=400):
    paths = np.cumsum(rng.normal(size=(n, 8, 3)) * [1.0, 2.0, 0.3], axis=1)
    paths[::40] *= 0.01                      # barely moving
    paths[1::37, 3] = paths[1::37, 2]        # a zero-length step
    paths[2::53, 5, 0] = np.nan              # a non-finite point
    paths[3::29, :, 0] = 0.0                 # dead straight
    return paths


def _reference_percentile(rows, kind, motion, sequence, k=24):
    """The Stage 2 rule written out plainly: the k nearest pooled drives of other
    sequences (ties by pool order), then the share below the value (ties count half)."""
    if kind == 'turn':
        if motion.turn not in ('left', 'right'):
            return None
        rows = [r for r in rows if r[1].turn in ('left', 'right')]
        value, key = motion.turn_deg, lambda m: m.turn_deg
        query = lambda m: (np.log(max(m.length, 0.5)), abs(m.grade) / 0.03)  # noqa: E731
    else:
        rows = [r for r in rows if r[1].slope != 'flat']
        value, key = abs(motion.grade), lambda m: abs(m.grade)
        query = lambda m: (np.log(max(m.length, 0.5)), m.turn_deg / 30.0)  # noqa: E731
    other = [r for r in rows if r[0] != sequence]
    if len(other) < max(4, k // 2):
        if len(rows) < 4:
            return None
        other = rows
    q = np.array(query(motion))
    dist = [float(np.sum((np.array(query(r[1])) - q) ** 2)) for r in other]
    nearest = sorted(range(len(other)), key=lambda i: (dist[i], i))[:k]
    ref = [key(other[i][1]) for i in nearest]
    return (sum(v < value for v in ref) + 0.5 * sum(v == value for v in ref)) / len(ref)


def test_batched_stage2_percentiles_equal_the_plain_rule(synthetic_frames):
    rng = np.random.default_rng(3)
    pool = MotionPool()
    rows = []
    for i, chunk in enumerate(np.array_split(_random_paths(rng, 300), 6)):
        keys = [f's{i}_{j}' for j in range(len(chunk))]
        for key, motion in zip(keys, pool.add_many(f's{i}', chunk)):
            rows.append((f's{i}', motion, key))
    # Duplicated motions make exact distance ties: the pool order must break them.
    for j in range(5):
        rows.append(('s9', pool.add('s9', _random_paths(rng, 1)[0] * 0 + rows[0][1].length),
                     None))
    for sequence, motion, key in rows[::7] + rows[-5:]:
        expected = (_reference_percentile(rows, 'turn', motion, sequence),
                    _reference_percentile(rows, 'slope', motion, sequence))
        assert pool.percentiles(motion, sequence) == pytest.approx(expected, abs=1e-12)
    # A whole sequence at once (as describe_many does), also one the pool has never seen.
    for sequence in ('s2', 's9', 'unseen'):
        mine = [r for r in rows if r[0] == sequence] or rows[:30]
        got = pool.percentiles_many([r[1] for r in mine], sequence)
        assert len(got) == len(mine)
        for (_, motion, _), pair in zip(mine, got):
            assert pair == pytest.approx(
                (_reference_percentile(rows, 'turn', motion, sequence),
                 _reference_percentile(rows, 'slope', motion, sequence)), abs=1e-12)


def test_nearest_drives_with_ties_are_taken_in_pool_order():
    """The k nearest by squared distance, equal distances in pool order, the excluded
    drives (the query's own sequence) never: also where ties sit at the edge of what the
    k-d tree returns and where the own sequence fills the whole neighbourhood."""
    from offroad_vla_training.language.motion import MotionPool

    rng = np.random.default_rng(5)
    pool = MotionPool()
    # Coarse values: many drives at exactly the same place in the retrieval space.
    space = np.round(rng.normal(size=(3000, 2)), 1)
    pool._frozen = {'turn': (np.zeros(3000, dtype=np.int64), np.zeros(3000), space)}
    exclude = rng.random(3000) < 0.1
    queries = np.round(rng.normal(size=(300, 2)), 1)
    crowded = np.linalg.norm(space, axis=1) < 1.0
    near_queries = np.round(rng.normal(size=(100, 2)) * 0.3, 1)
    nothing = np.zeros(3000, dtype=bool)  # one sequence (a bag)
    for k in (1, 24):
        for ex, q in ((exclude, queries), (crowded, near_queries), (nothing, queries)):
            d2 = ((space[None, :, :] - q[:, None, :]) ** 2).sum(axis=2)
            d2[:, ex] = np.inf
            expected = np.argsort(d2, axis=1, kind='stable')[:, :k]
            np.testing.assert_array_equal(pool._nearest('turn', q, ex, k), expected)


def test_obstacles_read_from_the_file_equal_those_of_the_whole_grid(synthetic_frames,
                                                                    tmp_path):
    from offroad_vla_training.data.occupancy import load_occupancy

    frames = [f for f in synthetic_frames if f.occupancy_path is not None]
    found = 0
    for f in frames:
        grid = load_occupancy(f.occupancy_path)
        whole = obstacles_near_path(f.waypoints, grid)
        assert stage.obstacles_near_paths([f.waypoints], [f.occupancy_path]) == [whole]
        found += bool(whole)
        if found == 1 and whole:
            np.savez(tmp_path / 'grid.npz', occupancy=grid)  # the fallback reader
            assert stage.obstacles_near_paths([f.waypoints], [tmp_path / 'grid.npz']) == [whole]
            data = f.occupancy_path.read_bytes()
            (tmp_path / 'cut.npy').write_bytes(data[:len(data) // 2])
            assert stage.obstacles_near_paths([f.waypoints], [tmp_path / 'cut.npy']) == [None]
    assert found >= 5, found
    # All at once (as the builders do): the same answers, also with paths of different
    # lengths and an unreadable file among them.
    paths = [f.waypoints if i % 3 else f.waypoints[:5] for i, f in enumerate(frames)]
    files = [f.occupancy_path for f in frames]
    files[4] = tmp_path / 'cut.npy'
    expected = [obstacles_near_path(w, load_occupancy(path)) for w, path in zip(paths, files)
                if path != files[4]]
    got = stage.obstacles_near_paths(paths, files)
    assert got[4] is None and got[:4] + got[5:] == expected


def _reference_obstacles(waypoints, grid, corridor=3.0, on_path=0.75, res=0.5,
                         origin=(-25.0, 5.7)):
    """Stage 1 obstacles written out cell by cell in plain Python (no vectorisation)."""
    from offroad_vla_training.data.occupancy import bev_nontraversable

    pts = [(0.0, 0.0)] + [(float(x), float(y)) for x, y, _ in waypoints]
    segs = [(a, b) for a, b in zip(pts[:-1], pts[1:]) if math.dist(a, b) > 0]
    total = sum(math.dist(a, b) for a, b in segs)
    best = {}
    bad = bev_nontraversable(grid)
    for ix, iy in zip(*np.nonzero(bad)):
        c = (origin[0] + (ix + 0.5) * res, origin[1] + (iy + 0.5) * res)
        options = []
        done = 0.0
        for k, (a, b) in enumerate(segs):
            d = (b[0] - a[0], b[1] - a[1])
            length = math.hypot(*d)
            t_raw = ((c[0] - a[0]) * d[0] + (c[1] - a[1]) * d[1]) / length ** 2
            t = min(max(t_raw, 0.0), 1.0)
            q = (a[0] + t * d[0], a[1] + t * d[1])
            cross = d[0] * (c[1] - a[1]) - d[1] * (c[0] - a[0])
            options.append((math.dist(c, q), k, t_raw, cross, (done + t * length) / total))
            done += length
        dist, k, t_raw, cross, along = min(options, key=lambda o: (o[0], o[1]))
        if k == len(segs) - 1 and (t_raw - 1.0) * math.dist(*segs[-1]) > res:
            continue  # beyond the end of the path
        if dist > corridor:
            continue
        column = grid[ix, iy]
        label = int(column[np.flatnonzero(column != 255)[0]])
        side = 'on' if dist < on_path else ('left' if cross > 0 else 'right')
        if (label, side) not in best or dist < best[(label, side)][0]:
            best[(label, side)] = (dist, along)
    return sorted(((d, label, side, a) for (label, side), (d, a) in best.items()))


def test_obstacles_equal_a_cell_by_cell_reference(synthetic_frames):
    from offroad_vla_training.data.occupancy import load_occupancy

    frames = [f for f in synthetic_frames if f.occupancy_path is not None][::2]
    got = stage.obstacles_near_paths([f.waypoints for f in frames],
                                     [f.occupancy_path for f in frames])
    nonempty = 0
    for f, obstacles in zip(frames, got):
        expected = _reference_obstacles(f.waypoints, load_occupancy(f.occupancy_path))
        assert [(o.label, o.side) for o in obstacles] == [(e[1], e[2]) for e in expected]
        for o, e in zip(obstacles, expected):
            assert o.distance == pytest.approx(e[0], abs=1e-9)
            assert o.along == pytest.approx(e[3], abs=1e-9)
        nonempty += bool(obstacles)
    assert nonempty >= 3
