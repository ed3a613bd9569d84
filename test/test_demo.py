"""The demo pipeline at tiny sizes, end to end: every stage's outputs exist and feed the next."""
import dataclasses
import json
from pathlib import Path

import pytest

from offroad_vla_planner.prompting import speed_sentence
from offroad_vla_training.demo import run as demo
from offroad_vla_training.demo.pretrain import PRETRAIN_TASKS


def _lines(path: Path) -> list:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.slow
@pytest.mark.ros
def test_tiny_demo_runs_every_stage_and_stages_agree(tmp_path, capsys):
    out = tmp_path / 'demo'
    report = demo.run_demo(out, 'tiny')
    scale = demo.SCALES['tiny']
    layout = demo.Layout(out.resolve())

    # Stage bookkeeping: every stage finished and recorded its settings.
    for stage in demo.STAGES:
        info = json.loads((layout.stages / f'{stage}.json').read_text())
        assert info['stage'] == stage and info['seconds'] >= 0

    # world -> records: records point at images of the training split of this world.
    sequences = sorted(p.name for p in (layout.root / 'training').iterdir())
    assert len(sequences) == scale.train_scenes
    assert len(list((layout.root / 'testing').iterdir())) == scale.test_scenes
    bags = sorted((layout.bags / 'testing').iterdir())
    assert len(bags) == scale.node_drives and all((b / 'metadata.yaml').is_file() for b in bags)
    raw = _lines(layout.records / 'sft_raw_train.jsonl')
    refined = _lines(layout.records / 'sft_refined_train.jsonl')
    pairs = _lines(layout.records / 'orpo_train.jsonl')
    pretrain = _lines(layout.records / 'pretrain_train.jsonl')
    assert raw and len(raw) == len(refined)
    assert len(pretrain) == scale.pretrain_per_frame * len(raw)
    for record in raw + refined + pairs:
        image = Path(record['images'][0])
        assert image.is_file() and image.parts[-3] in sequences
    # Same frames, same trajectory; only the language differs.
    assert [r['meta']['waypoints'] for r in raw] == [r['meta']['waypoints'] for r in refined]
    assert raw[0]['completion'] != refined[0]['completion']
    assert all('<trajectory>' not in r['completion'][0]['content'][0]['text'] for r in pretrain)
    # Generic tasks, never the plan; the base stage says what it was taught.
    assert {t for r in pretrain for t in r['meta']['tasks']} <= set(PRETRAIN_TASKS)
    base_info = json.loads((layout.stages / 'base.json').read_text())
    assert base_info['taught'] and set(base_info['taught']) <= set(PRETRAIN_TASKS)
    assert all(p['chosen'] != p['rejected'] for p in pairs)

    # The planning prompts end with the vehicle's speed, the one its poses give.
    if scale.ego_speed:
        for record in raw + refined + pairs:
            said = speed_sentence(record['meta']['speed'])
            assert record['prompt'][-1]['content'][-1]['text'].endswith('\n' + said)
        assert all('speed' not in r['meta'] for r in pretrain)

    # records -> base -> arms: the base is a full model; arms are LoRA adapters on it or
    # whole fine-tuned models (ORPO from SFT starting from the SFT arm's).
    assert (layout.models / 'base' / 'model.safetensors').is_file()
    # Pretrained data-parallel (torchrun, one process per core), at the scale's global batch.
    base_log = json.loads((layout.models / 'base' / 'training_log.json').read_text())
    assert base_log['world_size'] == demo.PRETRAIN_PROCESSES
    for name, (kind, _, init) in demo.demo_adapters(scale).items():
        folder = layout.models / name
        log = json.loads((folder / 'training_log.json').read_text())
        if scale.arm_modules == 'lora':
            config = json.loads((folder / 'adapter_config.json').read_text())
            assert Path(config['base_model_name_or_path']).resolve() == (layout.models / 'base')
            assert bool(log['config'].get('init_adapter')) == bool(init)
        else:
            assert (folder / 'model.safetensors').is_file()
            assert not (folder / 'adapter_config.json').exists()
            start = layout.models / (init or 'base')
            assert Path(log['config']['model_name_or_path']).resolve() == start
        contract = json.loads((folder / 'answer_format.json').read_text())
        assert contract['ego_speed'] is scale.ego_speed
        # Equal budgets: same steps and supervised (chosen) examples per step for every arm.
        assert log['global_step'] == scale.adapter_steps
        assert log['config']['per_device_train_batch_size'] == scale.batch_size
        assert log['config']['train_modules'] == scale.arm_modules

    # adapters -> evaluate: every run scored the same held-out frames with its own model.
    keys = None
    for name, (adapter, *_) in demo.demo_eval_runs(scale).items():
        folder = demo.eval_dir(layout, name)
        content = json.loads((folder / 'metrics.json').read_text())
        assert content['metrics']['num_frames'] == scale.eval_frames
        if adapter and scale.arm_modules == 'full':
            assert content['run']['model'] == str(layout.models / adapter)
            assert content['run']['adapter'] is None
        else:
            assert (content['run']['adapter'] or None) == (
                str(layout.models / adapter) if adapter else None)
        run_keys = [r['key'] for r in _lines(folder / 'predictions.jsonl')]
        assert all(k.startswith('testing_') for k in run_keys)
        keys = keys or run_keys
        assert run_keys == keys
        assert (folder / 'summary.png').stat().st_size > 1000

    # The teacher-forced run planned every frame after the test record's own description.
    forced = [n for n, spec in demo.demo_eval_runs(scale).items() if len(spec) > 3]
    assert forced
    from offroad_vla_training.evaluation.evaluate import record_descriptions

    truth = record_descriptions(layout.records / demo.FORCED_RECORDS)
    rows = _lines(demo.eval_dir(layout, forced[0]) / 'predictions.jsonl')
    assert rows and all(r['description'] == truth[(r['sequence'], r['timestamp'])]
                        for r in rows)

    # node: the ORPO adapter answered over DDS for the replayed bag frames.
    node_dirs = sorted(layout.evals.glob('node_*'))
    assert len(node_dirs) == scale.node_drives
    node = json.loads((node_dirs[0] / 'metrics.json').read_text())
    assert node['run']['through_node'] and node['metrics']['num_frames'] == scale.node_frames
    # The node's answer is its Path (the String may be empty for a barely trained model).
    answered = [r for r in _lines(node_dirs[0] / 'predictions.jsonl') if r['pred'] is not None]
    assert answered, 'the node answered no frame'
    if scale.ego_speed:
        # The node measured the speed from the bag's odometry for every frame.
        assert len(answered) == scale.node_frames

    # report: both tables for every model, with the measured numbers of metrics.json.
    text = report.read_text()
    for name in demo.demo_eval_runs(scale):
        assert f'| {name} |' in text
    assert 'through planner_node' in text and 'training_curves.png' in text
    assert f'- {forced[0]} vs SFT, refined language: L2 avg ' in text
    assert (out / 'figures' / 'training_curves.png').is_file()

    # A second run reuses every finished stage.
    capsys.readouterr()
    demo.run_demo(out, 'tiny')
    assert capsys.readouterr().out.count('reusing the finished stage') == len(demo.STAGES)


def test_failing_stage_stops_with_its_name(tmp_path, monkeypatch):
    def broken(layout, scale):
        raise ValueError('no drives')

    monkeypatch.setitem(demo.STAGE_FUNCS, 'world', broken)
    with pytest.raises(demo.StageFailed, match='stage world failed: ValueError: no drives'):
        demo.run_demo(tmp_path / 'demo', 'tiny')
    assert not (tmp_path / 'demo' / 'stages' / 'world.json').exists()


def test_equal_budgets_and_seed_folders(tmp_path):
    for scale in demo.SCALES.values():
        assert scale.orpo_steps == scale.adapter_steps
    with pytest.raises(ValueError, match='equal budgets'):
        dataclasses.replace(demo.SCALES['tiny'], orpo_steps=3)
    layout = demo.Layout(tmp_path)
    assert demo.adapter_dir(layout, 'orpo', 0) == tmp_path / 'models' / 'orpo'
    assert demo.adapter_dir(layout, 'orpo', 2) == tmp_path / 'models' / 'orpo_seed2'
    assert demo.eval_dir(layout, 'SFT, raw language', 1).name == 'sft_raw_language_seed1'
    # More seeds redo the arms, not the world, records or base.
    one, three = demo.SCALES['tiny'], dataclasses.replace(demo.SCALES['tiny'], seeds=3)
    for stage in demo.STAGES:
        same = demo._settings_hash(stage, one) == demo._settings_hash(stage, three)
        assert same == (stage in demo.SEED_FREE_STAGES), stage
    with pytest.raises(SystemExit):
        demo.main(['--seeds', '0'])


def _stamp_job(tmp_path, name, after=(), seconds=0.0):
    """A child that checks its prerequisites' stamps exist, waits, then writes its own."""
    from offroad_vla_training.demo.jobs import Job
    code = (f'import pathlib, sys, time; d = pathlib.Path({str(tmp_path)!r}); '
            f'missing = [a for a in {list(after)!r} if not (d / (a + ".done")).exists()]; '
            f'sys.exit(3) if missing else time.sleep({seconds}); '
            f'(d / "{name}.done").write_text("")')
    return Job(name, ['-c', code], tmp_path / f'{name}.log', after=tuple(after))


def test_jobs_start_only_after_the_jobs_they_wait_for(tmp_path):
    from offroad_vla_training.demo.jobs import StageFailed, run_jobs
    # "slow" holds one slot; "second" would start next in list order, but waits for "first".
    jobs = [_stamp_job(tmp_path, 'slow', seconds=2.0), _stamp_job(tmp_path, 'second', ['first']),
            _stamp_job(tmp_path, 'first'), _stamp_job(tmp_path, 'last', ['slow', 'second'])]
    seconds = run_jobs(jobs, parallel=2)
    assert set(seconds) == {'slow', 'second', 'first', 'last'}
    assert all((tmp_path / f'{n}.done').exists() for n in seconds)
    with pytest.raises(ValueError, match=r"b waits for jobs that are not given: \['nothing'\]"):
        run_jobs([_stamp_job(tmp_path, 'b', ['nothing'])])
    with pytest.raises(StageFailed, match='jobs wait for each other: x after'):
        run_jobs([_stamp_job(tmp_path, 'x', ['y']), _stamp_job(tmp_path, 'y', ['x'])])
