"""evaluate: scoring and outputs on known predictions, pictures that show the trajectories
(pixels checked), comparison tables, node recordings matched to frames, truncated bags, and
the whole ``--bag --through-node`` path with the tiny model."""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import write_arc_bag  # noqa: E402

from offroad_vla_planner.plan import Plan  # noqa: E402
from offroad_vla_training.evaluation import evaluate, through_node  # noqa: E402
from offroad_vla_training.evaluation.plots import (GT_COLOR, PRED_COLOR,  # noqa: E402
                                                   color_near, read_png_rgb)

SHIFT = np.array([1.5, 0.0, 0.0])


@pytest.fixture(scope='module')
def orad_frames(synthetic_root):
    from offroad_vla_training.data.orad3d import OradDataset

    frames = list(OradDataset(synthetic_root).iter_frames('testing'))
    return evaluate.select_frames(frames, 6)


def _shifted(frames, missing=()):
    return {f.key: evaluate.Prediction(f.waypoints + SHIFT, description='shifted')
            for i, f in enumerate(frames) if i not in missing}


def _count_near(image, color, tol=40):
    return int(np.count_nonzero(np.all(np.abs(image.astype(int) - color) <= tol, axis=-1)))


def _check_figures(result, expect_pred=True):
    for path in result['outputs']:
        if path.endswith('.png'):
            read_png_rgb(path)  # a real PNG that decodes
    assert result['plotted']
    for sample in result['plotted']:
        files = {Path(f).name.rsplit('_', 1)[1]: f for f in sample['files']}
        for kind in ('xy.png', 'elevation.png'):
            image = read_png_rgb(files[kind])
            pixels = sample['pixels'][kind.split('.')[0]]
            assert len(pixels['gt']) == 8
            assert sum(color_near(image, p, GT_COLOR) for p in pixels['gt']) >= 6, kind
            if expect_pred:
                assert all(color_near(image, p, PRED_COLOR) for p in pixels['pred']), kind
            # Away from the lines the plot is background, not line colour.
            corner = (3, 3)
            assert not color_near(image, corner, GT_COLOR)
            assert not color_near(image, corner, PRED_COLOR)
        if 'camera.png' in files:
            image = read_png_rgb(files['camera.png'])
            cam = sample['pixels']['camera']
            assert cam['gt'], 'the ground truth ahead projects into the image'
            assert any(color_near(image, p, GT_COLOR, tol=10) for p in cam['gt'])
            if expect_pred and cam.get('pred'):
                assert all(color_near(image, p, PRED_COLOR, tol=10) for p in cam['pred'])


def test_known_predictions_give_known_metrics_and_all_outputs(orad_frames, tmp_path):
    frames = orad_frames
    result = evaluate.evaluate_frames(frames, _shifted(frames, missing={2}), tmp_path,
                                      name='shift', num_plots=2, progress=False)
    m = result['metrics']
    n = len(frames)
    assert m['num_frames'] == n and m['num_parse_failures'] == 1
    assert m['failure_rate'] == pytest.approx(1 / n)  # 1.5 m off is under the 2 m threshold
    for convention in ('window', 'cumulative', 'point'):
        for horizon in ('1s', '2s', '3s', 'avg'):
            assert m['l2'][convention][horizon] == pytest.approx(1.5)
    assert m['s_trav']['num_defined'] == n - 1  # synthetic frames carry occupancy
    assert m['s_z']['num_defined'] == n - 1 and m['s_z']['mean'] > 0
    rows = [json.loads(line) for line in (tmp_path / 'predictions.jsonl').read_text().splitlines()]
    assert [r['key'] for r in rows] == [f.key for f in frames]
    assert rows[2]['pred'] is None and rows[2]['failure'] is True
    np.testing.assert_allclose(rows[0]['pred'], np.asarray(rows[0]['gt']) + SHIFT)
    saved = json.loads((tmp_path / 'metrics.json').read_text())
    assert saved['metrics']['parameters']['failure']['threshold_m'] == 2.0
    table = (tmp_path / 'results.md').read_text()
    assert '| shift | 1.50 | 1.50 | 1.50 | 1.50 |' in table and 'S_trav' in table
    assert (tmp_path / 'summary.png').exists()
    summary = read_png_rgb(tmp_path / 'summary.png')
    assert _count_near(summary, GT_COLOR) > 50 and _count_near(summary, PRED_COLOR) > 50
    _check_figures(result)


def test_compare_puts_runs_in_one_table(orad_frames, tmp_path):
    evaluate.evaluate_frames(orad_frames, _shifted(orad_frames), tmp_path / 'a', name='run A',
                             num_plots=0, progress=False)
    exact = {f.key: evaluate.Prediction(f.waypoints) for f in orad_frames}
    evaluate.evaluate_frames(orad_frames, exact, tmp_path / 'b', name='run B', num_plots=0,
                             progress=False)
    code = evaluate.main(['--compare', str(tmp_path / 'a'), str(tmp_path / 'b'), '--out',
                          str(tmp_path)])
    assert code == 0
    table = (tmp_path / 'comparison.md').read_text()
    assert '| run A | 1.50 | 1.50 | 1.50 | 1.50 | 0.00 |' in table
    assert '| run B | 0.00 | 0.00 | 0.00 | 0.00 | 0.00 |' in table
    assert '| 0.000 |\n' in table  # exact predictions: S_z is 0
    with pytest.raises(ValueError, match='metrics.json'):
        evaluate.compare_runs([tmp_path / 'nothing'])


def test_node_recording_is_matched_to_frames(tmp_path):
    from offroad_vla_training.data.bag_writer import BagWriter, Messages
    from offroad_vla_training.evaluation.replay import SENT_TOPIC

    t1, t2 = 1_700_000_000_100_000_000, 1_700_000_000_200_000_000
    with BagWriter(tmp_path / 'rec') as bag:
        msgs = Messages(bag.store)
        T = bag.store.types
        bag.write(SENT_TOPIC, 'std_msgs/msg/Header', t1, msgs.header(t1, '/cam'))
        poses = [T['geometry_msgs/msg/PoseStamped'](
            header=msgs.header(t1, 'base_link'),
            pose=msgs.pose((5.0 * k, 1.0 * k, 0.1 * k), (0, 0, 0, 1))) for k in (1, 2)]
        bag.write('/planner/path', 'nav_msgs/msg/Path', t1 + 5,
                  T['nav_msgs/msg/Path'](header=msgs.header(t1, 'base_link'), poses=poses))
        bag.write('/planner/reasoning', 'std_msgs/msg/String', t1 + 9,
                  T['std_msgs/msg/String'](data='turn left ahead'))
        bag.write(SENT_TOPIC, 'std_msgs/msg/Header', t2, msgs.header(t2, '/cam'))
        bag.write('/planner/reasoning', 'std_msgs/msg/String', t2 + 7,
                  T['std_msgs/msg/String'](data='[no valid trajectory: 3 waypoints] hm'))
    keys = {'1700000000100': 'k1', '1700000000200': 'k2'}
    preds = through_node.read_node_recording(tmp_path / 'rec', keys)
    # REP-103 (x forward, y left) -> model frame (x right, y forward).
    np.testing.assert_allclose(preds['k1'].waypoints, [[-1.0, 5.0, 0.1], [-2.0, 10.0, 0.2]])
    assert preds['k1'].description == 'turn left ahead' and preds['k1'].error is None
    assert preds['k1'].timings['node_latency_s'] == pytest.approx(9e-9)
    assert preds['k2'].waypoints is None
    assert preds['k2'].error == 'no valid trajectory: 3 waypoints'
    assert preds['k2'].description == 'hm'


class _FixedPlanner:
    def plan_batch(self, images):
        wp = np.stack([np.zeros(8), 2.0 * np.arange(1, 9), np.zeros(8)], axis=1)
        return [Plan('straight on', wp, raw_text='straight on') for _ in images]


def test_truncated_bag_is_evaluated_on_its_readable_part_and_reported(tmp_path, monkeypatch,
                                                                      capsys):
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=10.0, width=256, height=144)
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:int(len(data) * 0.75)])
    monkeypatch.setattr(evaluate, 'make_planner', lambda args: _FixedPlanner())
    code = evaluate.main(['--bag', str(bag), '--model', 'unused', '--out', str(tmp_path / 'out'),
                          '--plots', '1', '--no-progress'])
    assert code == 1
    err = capsys.readouterr().err
    assert str(bag) in err and 'truncated' in err
    saved = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert 'truncated' in saved['run']['source']['error']
    assert saved['metrics']['num_frames'] > 10
    # The arc turns left at 5 m/s: the straight prediction is off, every frame parsed.
    assert saved['metrics']['num_parse_failures'] == 0
    # Bags have CameraInfo: the picture on the camera image is drawn too.
    assert list((tmp_path / 'out' / 'plots').glob('*_camera.png'))


def test_argument_errors_are_named(tmp_path):
    assert evaluate.main(['--out', str(tmp_path), '--model', 'm']) == 2
    with pytest.raises(ValueError, match='--baseline cannot go --through-node'):
        evaluate.run_evaluation(['--bag', 'b', '--model', 'm', '--through-node', '--baseline',
                                 'r.jsonl', '--out', str(tmp_path)])
    with pytest.raises(ValueError, match='--allow-contract-mismatch cannot go --through-node'):
        evaluate.run_evaluation(['--bag', 'b', '--model', 'm', '--through-node',
                                 '--allow-contract-mismatch', '--no-ego-speed',
                                 '--out', str(tmp_path)])
    with pytest.raises(ValueError, match='/compressed'):
        through_node.node_topic_settings('/cam/jpeg', 'sensor_msgs/msg/CompressedImage')
    assert through_node.node_topic_settings('/c/image_raw/compressed',
                                            'sensor_msgs/msg/CompressedImage') == {
        'image_topic': '/c/image_raw', 'compressed': 'true'}


@pytest.mark.slow
@pytest.mark.ros
def test_bag_through_node_end_to_end_with_the_tiny_model(synthetic_root, tiny_model_dir,
                                                         tmp_path):
    split_dir = synthetic_root.parent / 'bags' / 'testing'
    bag = sorted(p for p in split_dir.iterdir() if p.is_dir())[0]
    out = tmp_path / 'eval'
    result = evaluate.run_evaluation([
        '--bag', str(bag), '--model', str(tiny_model_dir), '--through-node',
        '--mode', 'trajectory_only', '--device', 'cpu', '--max-frames', '2', '--rate', '10',
        '--plots', '2', '--out', str(out), '--no-progress', '--node-timeout', '120'])
    for name in ('predictions.jsonl', 'metrics.json', 'results.md', 'summary.png'):
        assert (out / name).is_file(), name
    rows = [json.loads(line) for line in (out / 'predictions.jsonl').read_text().splitlines()]
    assert len(rows) == 2
    node = result['run']['node']
    assert node['replay']['published'] == {'/camera/image_raw': 2}
    assert node['replay']['step_timeouts'] == 0
    for row in rows:
        # Constrained decoding: the node publishes a Path for every frame, matched by stamp.
        assert row['pred'] is not None and len(row['pred']) == 8, row
        assert row['timings']['node_latency_s'] > 0
    assert result['metrics']['num_frames'] == 2 and result['metrics']['num_parse_failures'] == 0
    assert '| L2 1s (m) |' in (out / 'results.md').read_text()
    _check_figures(result)
    shutil.rmtree(out / 'images')


def test_baselines_decode_freely_and_our_models_with_the_grammar():
    from offroad_vla_training.evaluation.evaluate import build_parser, constrained_decoding

    parse = build_parser().parse_args
    assert constrained_decoding(parse(['--out', 'o', '--model', 'm']))
    assert not constrained_decoding(parse(['--out', 'o', '--model', 'm', '--baseline', 'r']))
    assert constrained_decoding(parse(['--out', 'o', '--model', 'm', '--baseline', 'r',
                                       '--decoding', 'constrained']))
    assert not constrained_decoding(parse(['--out', 'o', '--model', 'm', '--decoding', 'free']))


@pytest.mark.slow
def test_forced_descriptions_decode_only_the_trajectory(synthetic_root, tiny_model_dir,
                                                        tmp_path):
    """--force-descriptions: each frame's record description goes into the prompt and the
    model writes only the marker and the trajectory after it (teacher-forced language)."""
    from offroad_vla_training.records import build_sft

    records = tmp_path / 'sft_test.jsonl'
    assert build_sft.main(['--dataset', str(synthetic_root), '--split', 'testing',
                           '--language', 'refined', '--out', str(records),
                           '--no-progress']) == 0
    wanted = evaluate.record_descriptions(records)
    assert wanted and all(wanted.values())
    out = tmp_path / 'eval'
    result = evaluate.run_evaluation([
        '--dataset', str(synthetic_root), '--split', 'testing', '--model', str(tiny_model_dir),
        '--device', 'cpu', '--max-frames', '3', '--plots', '0', '--out', str(out),
        '--no-progress', '--force-descriptions', str(records)])
    rows = [json.loads(line) for line in (out / 'predictions.jsonl').read_text().splitlines()]
    assert len(rows) == 3 and result['run']['forced_descriptions'] == str(records)
    for row in rows:
        frame = (row['sequence'], str(row['timestamp']))
        assert row['description'] == wanted[frame]
        assert row['pred'] is not None and len(row['pred']) == 8, row
    with pytest.raises(ValueError, match='reason mode'):
        evaluate.run_evaluation([
            '--dataset', str(synthetic_root), '--split', 'testing', '--model',
            str(tiny_model_dir), '--device', 'cpu', '--max-frames', '1', '--plots', '0',
            '--out', str(tmp_path / 'e2'), '--no-progress', '--mode', 'trajectory_only',
            '--force-descriptions', str(records)])
