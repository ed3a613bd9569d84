"""SFT trainer, collator and training config: loss goes down, resume, adapters load, errors."""
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from offroad_vla_training.training.config import OrpoConfig, SftConfig, build_config, parse_config
from training_records import DECIMALS, NUM_WAYPOINTS, _track_image, write_records

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def records(tmp_path_factory):
    return write_records(tmp_path_factory.mktemp('sft_records'))


def sft_args(model_dir, records, out, *extra):
    return ['--model_name_or_path', str(model_dir), '--train_file', str(records['sft']),
            '--output_dir', str(out), '--per_device_train_batch_size', '4',
            '--gradient_accumulation_steps', '1', '--logging_steps', '1', '--save_steps', '1000',
            '--gradient_checkpointing', 'false', '--device', 'cpu', '--bf16', 'false',
            '--dataloader_num_workers', '0', *extra]


def run(args, kind='sft'):
    from offroad_vla_training.training.orpo import run_orpo
    from offroad_vla_training.training.sft import run_sft

    cfg = parse_config(SftConfig if kind == 'sft' else OrpoConfig, args)
    cfg.check_ready()
    return (run_sft if kind == 'sft' else run_orpo)(cfg)


def losses(summary):
    return [(h['step'], h['loss']) for h in summary['log_history'] if 'loss' in h]


@pytest.fixture(scope='module')
def trained(tiny_byte_model_dir, records, tmp_path_factory):
    """30 LoRA steps on a fixed batch of the 4 records (lr raised for a random tiny model)."""
    out = tmp_path_factory.mktemp('sft_run')
    summary = run(sft_args(tiny_byte_model_dir, records, out, '--max_steps', '30',
                           '--learning_rate', '3e-3', '--warmup_ratio', '0.1'))
    return out, summary


# ----- training -----

@pytest.mark.slow
def test_sft_cuts_the_loss_and_saves_a_decoder_only_adapter(trained):
    from safetensors import safe_open

    out, summary = trained
    curve = losses(summary)
    assert [s for s, _ in curve] == list(range(1, 31))
    first, last = curve[0][1], np.mean([v for _, v in curve[-3:]])
    assert last < 0.6 * first, curve
    assert summary['global_step'] == 30
    log = json.loads((out / 'training_log.json').read_text())
    assert log['log_history'] == summary['log_history']
    assert log['config']['lora_r'] == 32
    with safe_open(str(out / 'adapter_model.safetensors'), 'pt') as handle:
        keys = list(handle.keys())
    assert keys and all('language_model' in k and 'lora_' in k for k in keys)
    assert not any('visual' in k for k in keys)
    layers = {k.split('.lora_')[0].rsplit('.', 1)[-1] for k in keys}
    assert layers == {'q_proj', 'k_proj', 'v_proj', 'o_proj', 'gate_proj', 'up_proj',
                      'down_proj'}
    assert (out / 'processor_config.json').is_file()


@pytest.mark.slow
def test_saved_adapter_loads_into_vla_planner(trained, tiny_byte_model_dir):
    from offroad_vla_planner.policy import VlaPlanner

    out, _ = trained
    image = _track_image(1.0, 0.0)
    # No trajectory settings: waypoints and decimals come from the adapter's contract.
    tuned = VlaPlanner(str(tiny_byte_model_dir), adapter=str(out), device='cpu',
                       max_new_tokens=120)
    assert (tuned.num_waypoints, tuned.decimals) == (NUM_WAYPOINTS, DECIMALS)
    plan = tuned.plan(image)
    assert plan.waypoints.shape == (NUM_WAYPOINTS, 3)
    assert np.all(np.isfinite(plan.waypoints))
    assert isinstance(plan.description, str)
    assert '<trajectory>' in plan.raw_text
    base = VlaPlanner(str(tiny_byte_model_dir), device='cpu', num_waypoints=NUM_WAYPOINTS,
                      decimals=DECIMALS, max_new_tokens=120)
    # The adapter really changed the model's answer for the same image.
    assert base.plan(image).raw_text != plan.raw_text


def test_collator_prompt_is_the_planner_prompt(tiny_byte_model_dir, records):
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_training.training.collate import read_records, render_texts

    planner = VlaPlanner(str(tiny_byte_model_dir), device='cpu', num_waypoints=NUM_WAYPOINTS,
                         decimals=DECIMALS, constrained=False)
    rec = read_records(str(records['sft']), 'sft')[0][0]
    prompt_text, _ = render_texts(planner.processor, rec['prompt'], rec['completion'])
    assert prompt_text == planner.prompt_text


@pytest.mark.slow
def test_real_tokenizer_adapter_loads_into_vla_planner(tiny_model_dir, records, tmp_path):
    """The same path with the real 151k-token Qwen3 vocabulary (one step: its LM head is slow
    on CPU)."""
    from offroad_vla_planner.policy import VlaPlanner

    out = tmp_path / 'real'
    summary = run(sft_args(tiny_model_dir, records, out, '--max_steps', '1',
                           '--per_device_train_batch_size', '1', '--lora_r', '4',
                           '--lora_alpha', '8'))
    assert summary['global_step'] == 1 and np.isfinite(summary['first_loss'])
    planner = VlaPlanner(str(tiny_model_dir), adapter=str(out), device='cpu',
                         num_waypoints=NUM_WAYPOINTS, decimals=DECIMALS, max_new_tokens=100)
    plan = planner.plan(_track_image(-1.0, 0.0))
    assert plan.waypoints.shape == (NUM_WAYPOINTS, 3)
    assert np.all(np.isfinite(plan.waypoints)) and isinstance(plan.description, str)


@pytest.mark.slow
def test_resume_continues_the_step_count(tiny_byte_model_dir, records, tmp_path):
    out = tmp_path / 'run'
    first = run(sft_args(tiny_byte_model_dir, records, out, '--max_steps', '2',
                         '--save_steps', '2', '--learning_rate', '1e-3'))
    assert first['global_step'] == 2 and (out / 'checkpoint-2').is_dir()
    second = run(sft_args(tiny_byte_model_dir, records, out, '--max_steps', '4',
                          '--save_steps', '2', '--learning_rate', '1e-3',
                          '--resume_from_checkpoint', 'last'))
    assert second['resumed_from'].endswith('checkpoint-2')
    assert second['global_step'] == 4
    assert [s for s, _ in losses(second)] == [1, 2, 3, 4]
    # The restored steps are the first run's, not a re-run of them.
    assert losses(second)[:2] == losses(first)
    assert (out / 'checkpoint-4').is_dir()


@pytest.mark.slow
def test_full_training_mode_saves_a_whole_model(tiny_byte_model_dir, records, tmp_path):
    from offroad_vla_planner.model_io import load_model

    out = tmp_path / 'full'
    summary = run(sft_args(tiny_byte_model_dir, records, out, '--max_steps', '2',
                           '--train_modules', 'full', '--learning_rate', '1e-3',
                           '--eval_file', str(records['sft']), '--eval_steps', '1'))
    assert summary['train_modules'] == 'full'
    evals = [h for h in summary['log_history'] if 'eval_loss' in h]
    assert [h['step'] for h in evals] == [1, 2]
    assert all(np.isfinite(h['eval_loss']) for h in evals)
    assert (out / 'model.safetensors').is_file()
    assert not (out / 'adapter_config.json').exists()
    base = load_model(str(tiny_byte_model_dir), device='cpu')
    tuned = load_model(str(out), device='cpu')
    changed = [n for (n, a), (_, b) in zip(base.named_parameters(), tuned.named_parameters())
               if not np.allclose(a.detach().numpy(), b.detach().numpy())]
    assert any('visual' in n for n in changed) and any('language_model' in n for n in changed)


@pytest.mark.slow
@pytest.mark.parametrize('kind', ['sft', 'orpo'])
def test_language_mode_trains_every_weight_but_the_vision_tower(tiny_byte_model_dir, records,
                                                                tmp_path, kind):
    from offroad_vla_planner.model_io import load_model

    out = tmp_path / 'language'
    summary = run(sft_args(tiny_byte_model_dir, {'sft': records[kind]}, out, '--max_steps', '2',
                           '--train_modules', 'language', '--learning_rate', '1e-3'), kind)
    assert summary['train_modules'] == 'language'
    assert (out / 'model.safetensors').is_file()
    assert not (out / 'adapter_config.json').exists()
    base = dict(load_model(str(tiny_byte_model_dir), device='cpu').named_parameters())
    tuned = dict(load_model(str(out), device='cpu').named_parameters())
    assert base.keys() == tuned.keys()
    changed = {n for n in base
               if not np.array_equal(base[n].detach().numpy(), tuned[n].detach().numpy())}
    vision = {n for n in base if n.startswith('model.visual.')}
    assert vision and not changed & vision
    assert any('language_model' in n for n in changed)


# ----- collator -----

def test_collator_masks_everything_but_the_completion(tiny_byte_model_dir, records):
    from offroad_vla_planner.model_io import load_processor
    from offroad_vla_training.training.collate import VlmCollator, read_records, render_texts

    processor = load_processor(str(tiny_byte_model_dir))
    recs, report = read_records(str(records['sft']), 'sft')
    assert report.kept == 4
    batch = VlmCollator(processor, image_max_pixels=65536)(recs[:2])
    for key in ('input_ids', 'attention_mask', 'labels', 'mm_token_type_ids', 'pixel_values',
                'image_grid_thw'):
        assert key in batch
    tok = processor.tokenizer
    for row, rec in enumerate(recs[:2]):
        labels = batch['labels'][row]
        target = tok.decode(labels[labels != -100])
        _, completion = render_texts(processor, rec['prompt'], rec['completion'])
        assert target == completion
        assert target.endswith(tok.eos_token)
        assert rec['completion'][0]['content'][0]['text'] in target
        # Image positions are flagged for the multimodal rotary positions.
        ids = batch['input_ids'][row]
        image_id = tok.convert_tokens_to_ids('<|image_pad|>')
        assert bool(((ids == image_id) == (batch['mm_token_type_ids'][row] == 1)).all())
        assert int((ids == image_id).sum()) > 0
    # Padding is never a target.
    assert bool((batch['labels'][batch['attention_mask'] == 0] == -100).all())


def test_collator_applies_the_pixel_budget(tiny_byte_model_dir, tmp_path, records):
    from PIL import Image

    from offroad_vla_planner.model_io import load_processor
    from offroad_vla_training.training.collate import VlmCollator, read_records

    processor = load_processor(str(tiny_byte_model_dir))
    big = tmp_path / 'big.png'
    Image.fromarray(np.zeros((480, 640, 3), dtype=np.uint8)).save(big)
    rec = dict(read_records(str(records['sft']), 'sft')[0][0], images=[str(big)])
    grid = VlmCollator(processor, image_max_pixels=16384)([rec])['image_grid_thw'][0]
    patch = processor.image_processor.patch_size
    pixels = int(grid[1]) * int(grid[2]) * patch * patch
    assert pixels <= 16384 * 1.25
    assert int(grid[2]) > int(grid[1])  # landscape kept


def test_read_records_skips_and_counts_bad_lines(records, tmp_path):
    from offroad_vla_training.training.collate import read_records

    good = records['sft'].read_text().splitlines()
    bad_image = json.loads(good[0])
    bad_image['images'] = [str(tmp_path / 'missing.png')]
    no_completion = {k: v for k, v in json.loads(good[1]).items() if k != 'completion'}
    path = tmp_path / 'mixed.jsonl'
    path.write_text('\n'.join([good[0], '{not json', json.dumps(bad_image),
                               json.dumps(no_completion), good[2]]) + '\n')
    recs, report = read_records(str(path), 'sft')
    assert len(recs) == 2 and report.kept == 2
    assert report.skipped == {'malformed JSON': 1, 'image file missing': 1,
                              "missing key 'completion'": 1}
    assert '3 skipped' in report.summary()


# ----- config -----

def test_yaml_defaults_follow_the_authors_configs():
    sft = parse_config(SftConfig, ['--config', str(REPO / 'config' / 'sft.yaml')])
    orpo = parse_config(OrpoConfig, ['--config', str(REPO / 'config' / 'orpo.yaml')])
    for cfg in (sft, orpo):
        assert cfg.learning_rate == 1e-4 and cfg.lr_scheduler_type == 'cosine'
        assert cfg.warmup_ratio == 0.1 and cfg.num_train_epochs == 10
        assert cfg.per_device_train_batch_size == 8 and cfg.gradient_accumulation_steps == 2
        assert cfg.lora_r == 32 and cfg.image_max_pixels == 65536 and cfg.bf16 == 'auto'
        assert cfg.train_modules == 'lora'
    assert orpo.orpo_lambda == 0.1 and orpo.init_adapter == ''


def test_command_line_overrides_the_yaml_file():
    cfg = parse_config(SftConfig, ['--config', str(REPO / 'config' / 'sft.yaml'),
                                   '--max_steps', '7', '--lora_r=8', '--output_dir', '/tmp/x',
                                   '--lora_target_modules', 'q_proj,v_proj',
                                   '--gradient_checkpointing', 'false'])
    assert cfg.max_steps == 7 and cfg.lora_r == 8 and cfg.output_dir == '/tmp/x'
    assert cfg.lora_target_modules == ('q_proj', 'v_proj')
    assert cfg.gradient_checkpointing is False
    assert cfg.learning_rate == 1e-4  # untouched fields keep the file's values


def test_unknown_fields_suggest_the_closest_name(tmp_path):
    with pytest.raises(ValueError, match=r"'max_step'.*did you mean 'max_steps'"):
        parse_config(SftConfig, ['--max_step', '3'])
    path = tmp_path / 'bad.yaml'
    path.write_text('learning_rat: 0.1\n')
    with pytest.raises(ValueError, match=r"learning_rat.*bad\.yaml.*did you mean "
                                         r"'learning_rate'"):
        parse_config(SftConfig, ['--config', str(path)])
    with pytest.raises(ValueError, match="did you mean 'orpo_lambda'"):
        parse_config(OrpoConfig, ['--orpo_lamda', '0.2'])
    # ORPO-only fields are not SFT fields.
    with pytest.raises(ValueError, match='orpo_lambda'):
        parse_config(SftConfig, ['--orpo_lambda', '0.2'])


@pytest.mark.parametrize('field,value,message', [
    ('learning_rate', 'fast', 'learning_rate must be a number'),
    ('learning_rate', '-1', 'learning_rate must be > 0'),
    ('warmup_ratio', '1.5', 'warmup_ratio must be in'),
    ('lora_r', '0', 'lora_r must be >= 1'),
    ('max_steps', '0', 'max_steps must be -1'),
    ('train_modules', 'half', 'train_modules must be one of'),
    ('bf16', 'maybe', 'bf16 must be one of'),
    ('gradient_checkpointing', 'perhaps', 'gradient_checkpointing must be true or false'),
    ('per_device_train_batch_size', '2.5', 'per_device_train_batch_size must be an integer'),
    ('image_max_pixels', '100', 'image_max_pixels must be >='),
    ('lora_target_modules', 'q_proj,not a name', 'lora_target_modules entries'),
])
def test_bad_values_name_the_field(field, value, message):
    with pytest.raises((ValueError, TypeError), match=message):
        parse_config(SftConfig, [f'--{field}', value])


def test_main_reports_missing_inputs_in_one_line(capsys, tmp_path):
    from offroad_vla_training.training.sft import main

    assert main(['--model_name_or_path', 'Qwen/Qwen3-VL-2B-Instruct']) == 2
    assert 'train_file is required' in capsys.readouterr().err
    assert main(['--model_name_or_path', 'm', '--train_file', str(tmp_path / 'no.jsonl'),
                 '--output_dir', str(tmp_path)]) == 2
    assert 'is not a file' in capsys.readouterr().err
    with pytest.raises(ValueError, match="init_adapter needs train_modules='lora'"):
        build_config(OrpoConfig, {'init_adapter': '/x', 'train_modules': 'full'})


# ----- the train/serve contract -----

BUDGET = 2048  # pixels: well below the 96x64 (6,144-pixel) training images


@pytest.fixture(scope='module')
def budget_adapter(tiny_byte_model_dir, records, tmp_path_factory):
    """One SFT step at a small image budget: enough to leave an adapter and its contract."""
    out = tmp_path_factory.mktemp('sft_budget')
    run(sft_args(tiny_byte_model_dir, records, out, '--max_steps', '1', '--lora_r', '4',
                 '--lora_alpha', '8', '--image_max_pixels', str(BUDGET)))
    return out


@pytest.mark.slow
def test_sft_leaves_a_contract_that_matches_its_records(budget_adapter, records):
    from offroad_vla_planner.answer_format import SCHEMA_VERSION, read_format
    from offroad_vla_planner.prompting import SYSTEM_PROMPT, user_prompt

    contract = read_format(budget_adapter)
    assert contract is not None, 'no answer_format.json beside the adapter'
    assert contract.schema_version == SCHEMA_VERSION
    assert (contract.mode, contract.num_waypoints, contract.decimals, contract.dt,
            contract.target) == ('reason', NUM_WAYPOINTS, DECIMALS, 0.5, 'poses')
    assert contract.image_max_pixels == BUDGET
    # The tiny model's processor minimum (4,096) is capped by the smaller budget.
    assert contract.image_min_pixels == BUDGET
    record = json.loads(records['sft'].read_text().splitlines()[0])
    texts = [part['text'] for m in record['prompt'] for part in m['content']
             if part.get('type') == 'text']
    assert [contract.system_prompt, contract.user_prompt] == texts
    assert texts == [SYSTEM_PROMPT, user_prompt('reason', NUM_WAYPOINTS, 0.5, DECIMALS)]


@pytest.mark.slow
def test_planner_and_evaluate_serve_at_the_training_budget(budget_adapter, records,
                                                           tiny_byte_model_dir, tmp_path):
    """Images larger than the training budget reach the model with the same image grid in
    training, in VlaPlanner and in evaluate, with no setting given: the contract carries it."""
    from offroad_vla_planner.model_io import load_processor
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_training.evaluation import evaluate
    from offroad_vla_training.training.collate import VlmCollator, read_records

    examples, _ = read_records(str(records['sft']), 'sft')
    processor = load_processor(str(tiny_byte_model_dir), max_pixels=BUDGET)  # as training does
    trained = VlmCollator(processor, image_max_pixels=BUDGET)(examples[:1])['image_grid_thw']
    planner = VlaPlanner(str(tiny_byte_model_dir), adapter=str(budget_adapter), device='cpu')
    assert (planner.num_waypoints, planner.decimals, planner.max_pixels) == (
        NUM_WAYPOINTS, DECIMALS, BUDGET)
    image = np.asarray(Image.open(examples[0]['images'][0]).convert('RGB'))
    served = planner.model_inputs([image])['image_grid_thw']
    assert served.tolist() == trained.tolist()
    unbudgeted = VlmCollator(load_processor(str(tiny_byte_model_dir)))(examples[:1])
    assert unbudgeted['image_grid_thw'].tolist() != trained.tolist()  # the budget matters

    args = evaluate.build_parser().parse_args([
        '--dataset', str(tmp_path), '--model', str(tiny_byte_model_dir), '--adapter',
        str(budget_adapter), '--out', str(tmp_path / 'eval'), '--device', 'cpu'])
    info = evaluate.resolve_contract(args)
    assert info['settings']['image_max_pixels'] == BUDGET and info['given'] == {}
    assert (args.num_waypoints, args.decimals, args.mode) == (NUM_WAYPOINTS, DECIMALS, 'reason')
    assert evaluate.make_planner(args).model_inputs([image])['image_grid_thw'].tolist() == \
        trained.tolist()


@pytest.mark.slow
def test_a_setting_that_contradicts_the_contract_is_refused(budget_adapter, tiny_byte_model_dir,
                                                            tmp_path, capsys):
    from offroad_vla_planner.answer_format import ContractMismatch
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_training.evaluation import evaluate

    with pytest.raises(ContractMismatch, match=r'decimals=2 .*decimals=1'):
        VlaPlanner(str(tiny_byte_model_dir), adapter=str(budget_adapter), device='cpu',
                   decimals=2)
    with pytest.warns(UserWarning, match='CONTRACT MISMATCH'):
        planner = VlaPlanner(str(tiny_byte_model_dir), adapter=str(budget_adapter),
                             device='cpu', max_pixels=4096, allow_contract_mismatch=True)
    assert planner.max_pixels == 4096
    # The same value as the contract is fine.
    assert VlaPlanner(str(tiny_byte_model_dir), adapter=str(budget_adapter), device='cpu',
                      decimals=DECIMALS).decimals == DECIMALS
    code = evaluate.main(['--dataset', str(tmp_path), '--model', str(tiny_byte_model_dir),
                          '--adapter', str(budget_adapter), '--out', str(tmp_path / 'e'),
                          '--num-waypoints', '8'])
    assert code == 2
    assert f'num_waypoints=8 was asked for, but the model was trained with num_waypoints=' \
        f'{NUM_WAYPOINTS}' in capsys.readouterr().err


@pytest.mark.slow
def test_the_speed_in_the_prompt_reaches_the_planner_unchanged(tiny_byte_model_dir, records,
                                                               tmp_path):
    """Records with the vehicle's speed (as ``build_sft --ego-speed`` writes them) train an
    adapter whose contract says so; the planner then renders, for each record's speed, exactly
    the prompt training saw, and refuses to plan without a speed."""
    from offroad_vla_planner.answer_format import read_format
    from offroad_vla_planner.model_io import render_prompt
    from offroad_vla_planner.policy import VlaPlanner
    from offroad_vla_planner.prompting import SPEED_PROMPT, speed_sentence
    from offroad_vla_training.training.collate import render_texts

    lines = []
    for i, line in enumerate(records['sft'].read_text().splitlines()):
        record = json.loads(line)
        speed = round(2.0 + 0.737 * i, 3)
        record['prompt'][-1]['content'][-1]['text'] += '\n' + speed_sentence(speed)
        record['meta'].update(speed=speed, speed_prompt=SPEED_PROMPT)
        lines.append(json.dumps(record))
    speed_records = tmp_path / 'speed.jsonl'
    speed_records.write_text('\n'.join(lines) + '\n')
    out = tmp_path / 'adapter'
    run(sft_args(tiny_byte_model_dir, {'sft': speed_records}, out, '--max_steps', '1',
                 '--lora_r', '4', '--lora_alpha', '8'))
    contract = read_format(out)
    assert contract.ego_speed is True and contract.speed_prompt == SPEED_PROMPT

    planner = VlaPlanner(str(tiny_byte_model_dir), adapter=str(out), device='cpu')
    assert planner.ego_speed
    image = np.zeros((64, 96, 3), np.uint8)
    for line in lines:
        record = json.loads(line)
        trained, _ = render_texts(planner.processor, record['prompt'], record['completion'])
        speed = record['meta']['speed']
        assert render_prompt(planner.processor, planner.messages(speed=speed)) == trained
        served = planner.processor.tokenizer.decode(
            planner.model_inputs([image], speeds=[speed])['input_ids'][0])
        assert served.endswith(trained.split('<|vision_end|>')[-1])
    image = np.asarray(Image.open(json.loads(lines[0])['images'][0]).convert('RGB'))
    with pytest.raises(ValueError, match='speed'):
        planner.plan(image)
    plan = planner.plan(image, speed=3.2)
    assert plan.raw_text is not None and plan.num_generated_tokens > 0
