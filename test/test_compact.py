"""The compact trajectory format: bins, records, the token grammar, the decode loop, training
and the planner, on real tokenizers and real forward passes of the tiny Qwen3-VL."""
import json
import shutil

import numpy as np
import pytest
import torch

from offroad_vla_planner.compact import CompactBins, fit_bins, quantization_error
from offroad_vla_planner.prompting import user_prompt
from training_records import NUM_WAYPOINTS, _track_image, compact_bins, write_records

BINS = CompactBins(count=16, ranges=((-4.0, 4.0), (0.0, 16.0), (-2.0, 2.0)))


# ----- bins (pure numpy) -----

def test_bins_round_trip_within_half_a_bin_and_clamp_outside():
    rng = np.random.default_rng(0)
    points = rng.uniform([-4, 0, -2], [4, 16, 2], size=(200, 3))
    back = BINS.values(BINS.quantize(points))
    assert np.all(np.abs(back - points) <= BINS.widths / 2 + 1e-12)
    # Beyond the range: the end bins.
    far = np.array([[-9.0, 40.0, 3.0], [9.0, -1.0, -7.0]])
    assert BINS.quantize(far).tolist() == [[0, 15, 15], [15, 0, 0]]
    text = BINS.format(points[:4])
    assert len(text) == 12 * len('<x000>') and text.startswith('<x')
    assert np.allclose(BINS.parse(text, 4), BINS.values(BINS.quantize(points[:4])))
    assert CompactBins.from_dict(json.loads(json.dumps(BINS.to_dict()))) == BINS


@pytest.mark.parametrize('text, message', [
    ('<x001><y002>', 'expected 3'),
    ('<x001><x002><z003>', 'must be a y token'),
    ('<x001><y002><z099>', 'beyond the 16 bins'),
    ('<x001>[1.0,2.0,3.0]', 'expected a compact token'),
])
def test_parse_names_what_is_wrong(text, message):
    with pytest.raises(ValueError, match=message):
        BINS.parse(text, 1)


def test_fitted_bins_hold_the_data_and_report_their_error():
    rng = np.random.default_rng(1)
    trajectories = rng.normal([0, 8, 0], [1.5, 3, 0.4], size=(50, 8, 3))
    bins = fit_bins(trajectories, count=64)
    lo, hi = np.asarray(bins.ranges).T
    flat = trajectories.reshape(-1, 3)
    assert np.all(flat.min(axis=0) > lo) and np.all(flat.max(axis=0) < hi)
    err = quantization_error(bins, trajectories)
    assert err['clamped_share'] == 0.0
    for k, axis in enumerate('xyz'):
        assert 0 < err[f'mean_abs_{axis}_m'] <= bins.widths[k] / 2
    with pytest.raises(ValueError, match='hi > lo'):
        CompactBins(count=8, ranges=((0.0, 0.0), (0.0, 1.0), (0.0, 1.0)))


def test_ordinal_start_rows_order_the_bins_of_each_axis():
    from offroad_vla_training.training.common import ordinal_rows

    rows = ordinal_rows(256, 128)
    assert rows.shape == (768, 128)
    assert np.allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(rows, ordinal_rows(256, 128))
    for axis in range(3):
        block = rows[axis * 256:(axis + 1) * 256]
        sim = block @ block.T
        # Neighbours alike, and the likeness falls with the distance between bins.
        assert np.diag(sim, 1).min() > 0.9
        assert sim[0, 8] > sim[0, 64] and sim[0, 64] > 0.0 and sim[0, 255] < 0.4
    # A token of one axis is never closer to a token of another than to its own neighbours.
    cross = rows[:256] @ rows[256:512].T
    assert cross.max() < np.diag(rows[:256] @ rows[:256].T, 1).min()


# ----- records -----

def test_builders_write_compact_records_and_orpo_reuses_the_sft_bins(synthetic_root, tmp_path,
                                                                     capsys):
    from offroad_vla_training.build_orpo import main as orpo_main
    from offroad_vla_training.build_sft import main as sft_main

    sft = tmp_path / 'sft.jsonl'
    common = ['--dataset', str(synthetic_root), '--split', 'training', '--language', 'raw',
              '--no-progress']
    assert sft_main([*common, '--out', str(sft), '--trajectory-format', 'compact',
                     '--compact-bins', '64']) == 0
    err = capsys.readouterr().err
    assert 'compact format: 64 bins per axis' in err and 'quantisation error' in err
    records = [json.loads(line) for line in sft.read_text().splitlines()]
    bins = CompactBins.from_dict(records[0]['meta']['compact_bins'])
    assert bins.count == 64
    for record in records[:20]:
        meta = record['meta']
        assert meta['trajectory_format'] == 'compact'
        text = record['completion'][0]['content'][0]['text']
        description, _, body = text.partition('\n<trajectory>\n')
        assert description and body.startswith('<x')
        decoded = bins.parse(body, len(meta['waypoints']))
        assert np.all(np.abs(decoded - meta['waypoints']) <= bins.widths / 2 + 1e-9)
        prompt = record['prompt'][1]['content'][1]['text']
        assert prompt == user_prompt('reason', len(meta['waypoints']), meta['dt'],
                                     meta['decimals'], 'compact')
    orpo = tmp_path / 'orpo.jsonl'
    assert orpo_main([*common, '--out', str(orpo), '--trajectory-format', 'compact',
                      '--compact-bins-from', str(sft)]) == 0
    pairs = [json.loads(line) for line in orpo.read_text().splitlines()]
    assert pairs and all(CompactBins.from_dict(p['meta']['compact_bins']) == bins
                         for p in pairs)
    for pair in pairs[:20]:
        chosen = pair['chosen'][0]['content'][0]['text'].split('<trajectory>\n')[1]
        rejected = pair['rejected'][0]['content'][0]['text'].split('<trajectory>\n')[1]
        assert chosen != rejected and rejected.startswith('<x')


# ----- grammar and decode loop (real Qwen3 tokenizer) -----

@pytest.fixture(scope='module')
def compact_model(tiny_model_dir, tmp_path_factory):
    """The tiny Qwen-tokenizer model with a compact contract of its own (no adapter): the
    planner takes format and bins from it, and adds the tokens into the spare rows."""
    from offroad_vla_planner.answer_format import AnswerFormat, write_format

    folder = tmp_path_factory.mktemp('compact_model') / 'model'
    shutil.copytree(tiny_model_dir, folder)
    write_format(folder, AnswerFormat(mode='reason', num_waypoints=NUM_WAYPOINTS, decimals=1,
                                      dt=0.5, target='poses', trajectory_format='compact',
                                      compact_bins=BINS))
    return folder


@pytest.fixture(scope='module')
def compact_planners(compact_model):
    from offroad_vla_planner.policy import VlaPlanner

    reason = VlaPlanner(compact_model, device='cpu', max_new_tokens=40)
    only = VlaPlanner(compact_model, device='cpu', mode='trajectory_only',
                      allow_contract_mismatch=True)
    return {'reason': reason, 'trajectory_only': only}


@pytest.mark.slow
def test_the_grammar_admits_exactly_the_training_tokens(compact_planners):
    from offroad_vla_planner.char_grammar import FINISHED, REJECT
    from offroad_vla_planner.trajectory import format_completion

    planner = compact_planners['reason']
    grammar, tokenizer = planner.grammar, planner.tokenizer
    assert planner.model.get_input_embeddings().num_embeddings == 151_936  # spare rows used
    ids = planner.grammar_config.compact_ids
    points = np.array([[0.3, 2.0, 0.1], [0.9, 4.1, 0.2], [1.8, 6.0, 0.25], [2.9, 8.2, 0.3]])
    text = format_completion('Bend right on flat ground.', points, bins=BINS)
    tokens = tokenizer(text, add_special_tokens=False)['input_ids']
    state = grammar.reason_start
    for token in tokens:
        state = grammar.advance(state, token)
        assert state != REJECT, tokenizer.convert_ids_to_tokens([token])
    assert grammar.allowed(state) == [grammar.eos_token_id]
    assert grammar.advance(state, grammar.eos_token_id) == FINISHED
    # One coordinate fewer, and the end is refused (REJECT and FINISHED share a value, so
    # the state before the last token must not allow the end).
    state = grammar.reason_start
    for token in tokens[:-1]:
        state = grammar.advance(state, token)
    assert grammar.eos_token_id not in grammar.allowed(state)
    # The body: marker and its newline forced, then x, y, z choices from their own bins only.
    forced = grammar.forced(grammar.marker_start)
    assert tokenizer.decode(list(forced)) == '<trajectory>\n'
    state = grammar.marker_start
    for token in forced:
        state = grammar.advance(state, token)
    for k in range(3 * NUM_WAYPOINTS):
        assert grammar.allowed(state) == sorted(ids[(k % 3) * 16:(k % 3 + 1) * 16])
        state = grammar.advance(state, grammar.allowed(state)[k % 16])
    assert grammar.allowed(state) == [grammar.eos_token_id]
    # A description never contains a position token.
    assert set(ids) <= set(grammar.banned(grammar.reason_start))


@pytest.mark.slow
@pytest.mark.parametrize('mode', ['trajectory_only', 'reason'])
def test_compact_loop_equals_step_by_step_generate(compact_planners, mode):
    from offroad_vla_planner.generation import DecodeOptions, Decoder

    planner = compact_planners[mode]
    rng = np.random.default_rng(2)
    images = [rng.integers(0, 256, size=(96 + 24 * i, 128, 3), dtype=np.uint8)
              for i in range(3)]
    inputs = planner.model_inputs(images)
    with torch.inference_mode():
        out = planner.model.generate(
            **inputs, max_new_tokens=planner.max_new_tokens, do_sample=False,
            pad_token_id=planner.tokenizer.pad_token_id, eos_token_id=planner.eos_token_ids(),
            logits_processor=[planner._logits_processor()])
    reference = []
    for row in out[:, inputs['input_ids'].shape[1]:].tolist():
        end = next(i for i, t in enumerate(row) if t in planner.eos_token_ids())
        reference.append(row[:end + 1])

    def loop(jump):
        return Decoder(planner.model, DecodeOptions(jump_forward=jump)).generate(
            inputs, planner.constraint(len(images)), planner.max_new_tokens,
            planner.eos_token_ids(), planner.tokenizer.pad_token_id)

    jumped, stepped = loop(True), loop(False)
    assert jumped.tokens == stepped.tokens == reference
    plans = planner.plan_batch(images)
    assert all(p.valid and p.waypoints.shape == (NUM_WAYPOINTS, 3) for p in plans)
    for plan in plans:
        assert np.allclose(plan.waypoints, BINS.values(BINS.quantize(plan.waypoints)))
    if mode == 'trajectory_only':
        # One pass per coordinate: the marker rides with the prefill, the end is forced.
        assert jumped.forward_passes == 3 * NUM_WAYPOINTS <= 30
        assert stepped.forward_passes == len(reference[0])


@pytest.mark.slow
def test_a_loaded_model_plans_compact_with_explicit_bins(compact_planners):
    """No contract (an in-memory model, as the benchmark uses): bins given explicitly."""
    from offroad_vla_planner.policy import VlaPlanner

    text = compact_planners['reason']
    planner = VlaPlanner(text.model, processor=text.processor, mode='trajectory_only',
                         num_waypoints=2, decimals=1, trajectory_format='compact',
                         compact_bins=BINS)
    assert planner.grammar_config.compact_ids == text.grammar_config.compact_ids
    plan = planner.plan(np.zeros((64, 96, 3), dtype=np.uint8))
    assert plan.valid and plan.waypoints.shape == (2, 3)
    with pytest.raises(ValueError, match='needs its bins'):
        VlaPlanner(text.model, processor=text.processor, trajectory_format='compact')


# ----- training and serving -----

@pytest.fixture(scope='module')
def compact_records(tmp_path_factory):
    return write_records(tmp_path_factory.mktemp('compact_records'), bins=compact_bins(16))


def _train(kind, model_dir, records, out, steps=20):
    from offroad_vla_training.training.config import OrpoConfig, SftConfig, parse_config

    args = ['--model_name_or_path', str(model_dir), '--train_file', str(records[kind]),
            '--output_dir', str(out), '--per_device_train_batch_size', '4',
            '--gradient_accumulation_steps', '1', '--logging_steps', '1', '--save_steps',
            '1000', '--gradient_checkpointing', 'false', '--device', 'cpu', '--bf16', 'false',
            '--dataloader_num_workers', '0', '--max_steps', str(steps), '--learning_rate',
            '3e-3']
    if kind == 'sft':
        from offroad_vla_training.training.sft import run_sft

        cfg = parse_config(SftConfig, args)
        cfg.check_ready()
        return run_sft(cfg)
    from offroad_vla_training.training.orpo import run_orpo

    cfg = parse_config(OrpoConfig, args)
    cfg.check_ready()
    return run_orpo(cfg)


def test_compact_tokens_start_training_from_the_ordinal_rows(tiny_byte_model_dir,
                                                             compact_records):
    from peft import get_peft_model

    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.common.jsonl import iter_jsonl
    from offroad_vla_training.training.common import compact_tokens, lora_config, ordinal_rows
    from offroad_vla_training.training.config import SftConfig, parse_config

    processor = load_processor(tiny_byte_model_dir)
    model = load_model(tiny_byte_model_dir, device='cpu')
    records = list(iter_jsonl(compact_records['sft']))
    ids = compact_tokens(records, processor, model)
    assert len(ids) == 48 and len(processor.tokenizer) > max(ids)
    weight = model.get_input_embeddings().weight.detach()
    start = weight[list(ids)].numpy()
    expected = ordinal_rows(16, weight.shape[1])
    scale = float(weight[:min(ids)].norm(dim=1).mean())
    assert np.allclose(start, expected * scale, atol=1e-5)
    cfg = parse_config(SftConfig, ['--model_name_or_path', str(tiny_byte_model_dir),
                                   '--train_file', str(compact_records['sft'])])
    peft_model = get_peft_model(model, lora_config(cfg, ids))
    trainable = [p for n, p in peft_model.named_parameters() if 'trainable_tokens_delta' in n]
    assert trainable and np.allclose(trainable[0].detach().numpy(), start)


def test_sft_plain_loss_is_the_completion_nll_from_the_completion_positions_only(
        tiny_byte_model_dir, compact_records):
    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.common.jsonl import iter_jsonl
    from offroad_vla_training.training.collate import VlmCollator
    from offroad_vla_training.training.common import compact_tokens
    from offroad_vla_training.training.sft import _plain_loss_trainer

    processor = load_processor(tiny_byte_model_dir)
    model = load_model(tiny_byte_model_dir, device='cpu')
    records = list(iter_jsonl(compact_records['sft']))
    compact_tokens(records, processor, model)
    batch = VlmCollator(processor)([{k: r[k] for k in ('prompt', 'completion', 'images')}
                                    for r in records[:3]])
    labels = batch['labels']
    with torch.no_grad():
        full = model(**{k: v for k, v in batch.items() if k != 'labels'}).logits
        nll = torch.nn.functional.cross_entropy(
            full[:, :-1].reshape(-1, full.shape[-1]).float(), labels[:, 1:].reshape(-1),
            ignore_index=-100)
        loss, outputs = _plain_loss_trainer().compute_loss(None, model, batch,
                                                           return_outputs=True)
    assert torch.allclose(loss, nll, atol=1e-5), (loss, nll)
    # The head ran from the earliest completion token on, not over the prompt and image.
    first = int((labels != -100).int().argmax(dim=1).min())
    assert outputs.logits.shape[1] == labels.shape[1] - first + 1 < labels.shape[1] // 2


@pytest.mark.slow
@pytest.mark.parametrize('kind', ['sft', 'orpo'])
def test_compact_training_trains_the_new_tokens_and_the_planner_serves_them(
        kind, tiny_byte_model_dir, compact_records, tmp_path):
    from safetensors import safe_open

    from offroad_vla_planner.answer_format import read_format
    from offroad_vla_planner.policy import VlaPlanner

    out = tmp_path / kind
    summary = _train(kind, tiny_byte_model_dir, compact_records, out)
    losses = [h['loss'] for h in summary['log_history'] if 'loss' in h]
    assert np.mean(losses[-3:]) < 0.8 * losses[0], losses
    contract = read_format(out)
    bins = compact_bins(16)
    assert contract.trajectory_format == 'compact' and contract.compact_bins == bins
    assert len(contract.compact_token_ids) == 48
    with safe_open(str(out / 'adapter_model.safetensors'), 'pt') as handle:
        rows = [k for k in handle.keys() if 'trainable_tokens' in k]
        assert len(rows) == 1
        saved = handle.get_tensor(rows[0])
    assert saved.shape[0] == 48
    # No format settings given: the contract says compact, the planner adds the same tokens
    # (the byte model's embedding grows to hold them) and checks their ids.
    planner = VlaPlanner(str(tiny_byte_model_dir), adapter=str(out), device='cpu',
                         max_new_tokens=200)
    assert planner.trajectory_format == 'compact'
    assert planner.grammar_config.compact_ids == contract.compact_token_ids
    # The trained rows reach the vehicle: the planner's embedding of the tokens is the saved
    # one (and, tied, its output head's).
    with torch.no_grad():
        served = planner.model.get_input_embeddings()(
            torch.tensor(contract.compact_token_ids))
    assert torch.equal(served, saved.to(served.dtype))
    plan = planner.plan(_track_image(1.0, 0.0))
    assert plan.valid, plan.error
    assert '<trajectory>\n<x' in plan.raw_text
    assert np.allclose(plan.waypoints, bins.values(bins.quantize(plan.waypoints)))
