"""Image-blind floors: built from training ground truth only, scored on exactly the frames of an
earlier run by the same metrics code (occupancy included), written as a run folder."""
import json

import numpy as np
import pytest

from offroad_vla_training.evaluation import evaluate
from offroad_vla_training.evaluation import floors
from offroad_vla_training.data.occupancy import load_occupancy
from offroad_vla_training.evaluation.metrics import MetricsAccumulator


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope='module')
def world(synthetic_root, tmp_path_factory):
    """Training records of the synthetic world and a scored run on its testing frames."""
    from offroad_vla_training.data.orad3d import OradDataset
    from offroad_vla_training.records.format import sft_record

    tmp = tmp_path_factory.mktemp('floors')
    dataset = OradDataset(synthetic_root)
    train = list(dataset.iter_frames('training'))
    records = tmp / 'sft_train.jsonl'
    records.write_text(''.join(json.dumps(sft_record(f, 'a track')) + '\n' for f in train))
    frames = evaluate.select_frames(list(dataset.iter_frames('testing')), 7)
    # The run answers all but one frame (a parse failure must not change the floor's frames).
    predictions = {f.key: evaluate.Prediction(f.waypoints + [0.5, 0.0, 0.0])
                   for f in frames[1:]}
    like = tmp / 'run'
    evaluate.evaluate_frames(frames, predictions, like, name='run', num_plots=0,
                             progress=False,
                             run_info={'source': {'kind': 'orad3d', 'root': str(synthetic_root),
                                                  'split': 'testing', 'target': 'poses'},
                                       'num_waypoints': 8, 'dt': 0.5})
    return {'records': records, 'like': like, 'frames': frames,
            'train': np.stack([f.waypoints for f in train]), 'tmp': tmp}


@pytest.mark.parametrize('kind', floors.KINDS)
def test_floor_scores_the_same_frames_with_the_evaluate_metrics(world, kind):
    out = world['tmp'] / f'floor_{kind}'
    result = floors.run_floor(world['records'], world['like'], out, kind)
    train = world['train']
    per_frame = None
    if kind == 'mean':
        expected = train.mean(axis=0)
    elif kind == 'speed':
        # Straight ahead at each frame's own speed (from its poses), 0.5 s per waypoint.
        assert all(f.speed is not None for f in world['frames'])
        assert result['run']['num_frames_without_speed'] == 0
        per_frame = [np.column_stack([np.zeros(8), f.speed * 0.5 * np.arange(1, 9),
                                      np.zeros(8)]) for f in world['frames']]
        assert len({round(f.speed, 3) for f in world['frames']}) > 1
    else:
        steps = np.diff(np.concatenate([np.zeros((len(train), 1, 3)), train], 1)[..., :2], axis=1)
        length = np.linalg.norm(steps, axis=-1).sum(axis=1).mean()
        expected = np.zeros((8, 3))
        expected[:, 1] = length * np.arange(1, 9) / 8
        assert result['run']['mean_training_speed_mps'] == pytest.approx(length / 4.0)
        assert np.all(np.diff(expected[:, 1]) > 0) and not expected[:, [0, 2]].any()
    if per_frame is None:
        assert np.allclose(result['run']['trajectory'], expected)
        per_frame = [expected] * len(world['frames'])

    # Same frames, same order, same ground truth as the run it is like; every frame answered.
    rows = _lines(out / 'predictions.jsonl')
    like_rows = _lines(world['like'] / 'predictions.jsonl')
    assert [r['key'] for r in rows] == [r['key'] for r in like_rows]
    assert [r['gt'] for r in rows] == [r['gt'] for r in like_rows]
    assert all(np.allclose(r['pred'], want) for r, want in zip(rows, per_frame))

    # The metrics are the accumulator's, with each frame's occupancy (S_trav defined).
    acc = MetricsAccumulator(dt=0.5)
    for frame, want in zip(world['frames'], per_frame):
        acc.add(want, frame.waypoints, occupancy=load_occupancy(frame.occupancy_path))
    want = acc.result()
    got = json.loads((out / 'metrics.json').read_text())
    m = got['metrics']
    assert m['num_frames'] == len(world['frames']) and m['num_parse_failures'] == 0
    assert m['l2']['window']['avg'] == pytest.approx(want['l2']['window']['avg'])
    assert m['failure_rate'] == pytest.approx(want['failure_rate'])
    assert m['s_trav']['num_defined'] == len(world['frames'])
    assert m['s_trav']['mean'] == pytest.approx(want['s_trav']['mean'])
    assert m['s_z']['mean'] == pytest.approx(want['s_z']['mean'])
    assert got['run']['image_blind'] and got['run']['floor'] == kind
    assert got['run']['num_frames_without_occupancy_source'] == 0
    assert got['name'] == floors.NAMES[kind]
    assert (out / 'results.md').is_file() and (out / 'summary.png').is_file()


def test_make_floors_reuses_current_folders_and_redoes_stale_ones(world, tmp_path):
    made = floors.make_floors(world['records'], world['like'], tmp_path)
    assert set(made) == {'mean', 'straight', 'speed'}
    assert made['mean'] == floors.floor_dir(tmp_path, 'mean')
    assert floors.floor_is_current(made['mean'], world['records'], world['like'])
    stamp = (made['mean'] / 'metrics.json').stat().st_mtime_ns
    floors.make_floors(world['records'], world['like'], tmp_path, kinds=('mean',))
    assert (made['mean'] / 'metrics.json').stat().st_mtime_ns == stamp
    # Other frames: the floor no longer matches its run.
    other = tmp_path / 'other'
    other.mkdir()
    (other / 'predictions.jsonl').write_text(
        (world['like'] / 'predictions.jsonl').read_text().split('\n', 1)[1])
    assert not floors.floor_is_current(made['mean'], world['records'], other)


def test_floor_command_line_and_errors(world, tmp_path, capsys):
    out = tmp_path / 'cli'
    assert floors.main(['--records', str(world['records']), '--like', str(world['like']),
                        '--out', str(out), '--kind', 'straight']) == 0
    assert 'L2 avg' in capsys.readouterr().out
    assert len(_lines(out / 'predictions.jsonl')) == len(world['frames'])
    assert floors.main(['--records', str(world['records']), '--like', str(tmp_path / 'none'),
                        '--out', str(out), '--kind', 'mean']) == 2
    assert 'cannot read predictions.jsonl' in capsys.readouterr().err
    short = tmp_path / 'short.jsonl'
    short.write_text(json.dumps({'meta': {'waypoints': [[0, 1, 0]] * 4, 'dt': 0.5}}) + '\n')
    with pytest.raises(ValueError, match='4 waypoints per frame'):
        floors.run_floor(short, world['like'], out, 'mean')


def test_bag_run_frames_are_rebuilt_from_rows_without_occupancy(world, tmp_path):
    rows = _lines(world['like'] / 'predictions.jsonl')
    frames, missing = floors.frames_like(rows, {'source': {'kind': 'bag'}, 'dt': 0.5})
    assert missing == len(rows)
    assert [f.key for f in frames] == [r['key'] for r in rows]
    assert all(f.occupancy_path is None for f in frames)


# --------------------------------------------------------------------------------------------
# The demo report: floors, intervals, paired differences, directions, missing runs

EVAL_RUNS = {'Base model (no adapter)': (None, False),
             'SFT, raw language': ('sft_raw', False),
             'SFT, refined language': ('sft_refined', False),
             'Terrain-aware ORPO': ('orpo', False)}
ADAPTERS = {'sft_raw': ('sft', 'sft_raw_train.jsonl'),
            'sft_refined': ('sft', 'sft_refined_train.jsonl'),
            'orpo': ('orpo', 'orpo_train.jsonl')}


def _side(frame):
    return 'left' if frame.waypoints[-1, 0] < 0 else 'right'


def _report_layout(world, tmp_path):
    """A demo layout holding the world's training SFT records (what the floors read)."""
    import shutil

    from offroad_vla_training.demo import run as demo

    layout = demo.Layout(tmp_path / 'demo')
    layout.records.mkdir(parents=True)
    shutil.copy(world['records'], layout.records / 'sft_refined_train.jsonl')
    return layout


def test_report_has_floors_intervals_paired_differences_and_directions(world, tmp_path):
    from offroad_vla_training.demo import run as demo
    from offroad_vla_training.evaluation.report import write_report

    layout = _report_layout(world, tmp_path)
    frames = world['frames']
    run_info = json.loads((world['like'] / 'metrics.json').read_text())['run']
    rng = np.random.default_rng(0)
    answers = {
        # refined: close to the truth, and says the side; raw: farther off, says nothing
        'SFT, refined language': {f.key: evaluate.Prediction(
            f.waypoints + rng.normal(0, 0.05, (8, 3)),
            description=f'The path curves to the {_side(f)}.') for f in frames},
        'SFT, raw language': {f.key: evaluate.Prediction(f.waypoints + [0.6, 0.6, 0.0])
                              for f in frames},
        'Base model (no adapter)': {},  # no trajectory at all
    }
    contract = {'source': '/m/models/sft_refined/answer_format.json', 'given': {},
                'settings': {'mode': 'reason', 'num_waypoints': 8, 'decimals': 1,
                             'image_max_pixels': 12288}}
    for name, predictions in answers.items():
        evaluate.evaluate_frames(frames, predictions, demo.eval_dir(layout, name), name=name,
                                 run_info={**run_info, 'contract': contract}, num_plots=0,
                                 progress=False)
    # An extra floor folder the demo may provide (a model, not image-blind).
    evaluate.evaluate_frames(frames, {}, layout.evals / 'floor_untrained',
                             name='Untrained model', num_plots=0, progress=False)

    text = write_report(layout, demo.SCALES['tiny'], EVAL_RUNS, ADAPTERS).read_text()
    # The report made the floors itself, on the arms' frames.
    for kind in floors.KINDS:
        assert floors.floor_is_current(floors.floor_dir(layout.evals, kind),
                                       layout.records / 'sft_refined_train.jsonl',
                                       demo.eval_dir(layout, 'SFT, raw language'))
        row = next(line for line in text.splitlines()
                   if line.startswith(f'| {floors.NAMES[kind]} | image-blind floor |'))
        assert row.count('[') >= 3 and f'| {len(frames)} / 2 |' in row
    assert '| Untrained model | model floor (no adapter) |' in text
    assert '| Base model (no adapter) | model floor (no adapter) | n/a |' in text
    # A missing run is named, and so are the comparisons it would have made.
    assert '| Terrain-aware ORPO | trained arm | missing |' in text
    assert 'Terrain-aware ORPO: not measured (no predictions.jsonl' in text
    assert 'ORPO vs SFT: not measured (no ORPO run)' in text
    # The contract each run followed (evaluate records it in metrics.json).
    assert '| SFT, raw language | `sft_refined` | reason | text | 8 | 1 | 12288 | - |' in text

    # Paired differences: the refined arm is far below every floor on L2.
    pairs = [line for line in text.splitlines()
             if line.startswith('| SFT, refined language | Floor:')]
    assert len(pairs) == len(floors.KINDS)
    for line in pairs:
        l2_cell = line.split(' | ')[2]
        value, low, high = (float(v) for v in l2_cell.replace('[', '').replace(']', '')
                            .replace(',', '').split())
        assert low <= value <= high < 0
    assert 'SFT, refined language: beats every image-blind floor' in text
    # The refined arm is better than raw on every frame: the paper's direction reproduces.
    line = next(s for s in text.splitlines() if s.startswith('- Refined vs raw language'))
    assert 'reproduces: the interval lies entirely' in line and 'paper: 0.97 vs 1.01 m' in line

    # Directions: the refined arm's descriptions name the side; the raw arm says nothing.
    def cells(name):
        row = next(s for s in text.splitlines() if s.startswith(f'| {name} | ')
                   and '(left ' in s)
        return [c.strip() for c in row.strip('|').split('|')][1:]

    turn_m = [f.waypoints[-1, 0] for f in frames if abs(f.waypoints[-1, 0]) > 1.5]
    left = sum(x < 0 for x in turn_m)
    refined, raw_cells = cells('SFT, refined language'), cells('SFT, raw language')
    assert refined[1] == (f'100.0 % (left {left}/{left}, right {len(turn_m) - left}/'
                          f'{len(turn_m) - left})')
    assert raw_cells[1].startswith('0.0 % (left 0/') and refined[0].startswith('100.0 %')
    assert cells(floors.NAMES['straight'])[0].startswith('0.0 %')  # x = 0: no side
    # The earlier report content is still there.
    assert '## Results on the held-out testing drives (in-process)' in text
    assert '| SFT, refined language |' in text


def test_report_counts_the_paper_directions_over_training_seeds(world, tmp_path):
    import dataclasses

    from offroad_vla_training.demo import run as demo
    from offroad_vla_training.evaluation.report import write_report

    layout = _report_layout(world, tmp_path)
    frames = world['frames']
    run_info = json.loads((world['like'] / 'metrics.json').read_text())['run']
    rng = np.random.default_rng(0)
    l2 = {}
    for k in range(3):
        # refined: near the truth in every seed; raw: farther off in seeds 0 and 1 only.
        offsets = {'SFT, refined language': 0.1 * (k + 1),
                   'SFT, raw language': (0.6, 0.5, 0.05)[k]}
        for name, offset in offsets.items():
            if name == 'SFT, raw language' and k == 1:
                continue  # a seed whose evaluation is missing
            predictions = {f.key: evaluate.Prediction(
                f.waypoints + [offset, 0.0, 0.0] + rng.normal(0, 0.01, (8, 3)))
                for f in frames}
            content = evaluate.evaluate_frames(frames, predictions,
                                               demo.eval_dir(layout, name, k), name=name,
                                               run_info=run_info, num_plots=0,
                                               progress=False)
            l2[name, k] = content['metrics']['l2']['window']['avg']
    scale = dataclasses.replace(demo.SCALES['tiny'], seeds=3)
    text = write_report(layout, scale, EVAL_RUNS, ADAPTERS).read_text()
    assert '## Over training seeds (3 per arm)' in text
    refined = [l2['SFT, refined language', k] for k in range(3)]
    assert (f'| SFT, refined language | 3 | {np.mean(refined):.2f} ({min(refined):.2f}-'
            f'{max(refined):.2f}) |') in text
    assert '| SFT, raw language | 2 | ' in text
    for kind in floors.KINDS:
        assert f'| {floors.NAMES[kind]} | 1 | ' in text
    # Seed k against seed k: raw seed 1 is missing, so seeds 0 and 2 are compared (the
    # refined arm wins seed 0 and loses seed 2).
    line = next(s for s in text.splitlines()
                if s.startswith('- Refined vs raw language (SFT) on L2 avg') and 'seeds' in s)
    assert "the paper's side in 1 of 2 seeds" in line, line
    d0 = l2['SFT, refined language', 0] - l2['SFT, raw language', 0]
    assert f'{d0:+.2f}' in line


def test_report_renders_without_any_run(tmp_path):
    from offroad_vla_training.demo import run as demo
    from offroad_vla_training.evaluation.report import write_report

    layout = demo.Layout(tmp_path / 'empty')
    layout.out.mkdir(parents=True)
    text = write_report(layout, demo.SCALES['tiny'], EVAL_RUNS, ADAPTERS).read_text()
    assert 'The image-blind floors could not be made: no training SFT records' in text
    assert 'Not computed: no image-blind floor run was found.' in text
    assert 'Refined vs raw language: not measured' in text
    assert '| (no run found) |' in text
