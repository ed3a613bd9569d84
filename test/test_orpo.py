"""ORPO on image preference pairs: the loss formula, log-prob paths, and training that raises
the chosen-minus-rejected log-odds margin."""
import json
import math

import numpy as np
import pytest

from offroad_vla_planner.answer_format import read_format
from offroad_vla_planner.prompting import user_prompt
from offroad_vla_training.training.config import OrpoConfig, SftConfig, parse_config
from training_records import DECIMALS, NUM_WAYPOINTS, write_records


@pytest.fixture(scope='module')
def records(tmp_path_factory):
    return write_records(tmp_path_factory.mktemp('orpo_records'))


def common_args(model_dir, train_file, out, *extra):
    return ['--model_name_or_path', str(model_dir), '--train_file', str(train_file),
            '--output_dir', str(out), '--per_device_train_batch_size', '4',
            '--gradient_accumulation_steps', '1', '--logging_steps', '1', '--save_steps', '1000',
            '--gradient_checkpointing', 'false', '--device', 'cpu', '--bf16', 'false',
            '--dataloader_num_workers', '0', *extra]


def run_orpo_cli(args):
    from offroad_vla_training.training.orpo import run_orpo

    cfg = parse_config(OrpoConfig, args)
    cfg.check_ready()
    return run_orpo(cfg)


def margins(model_dir, records_file, adapter=None):
    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.training.collate import read_records
    from offroad_vla_training.training.orpo import pair_margins

    model = load_model(str(model_dir), device='cpu', adapter=adapter)
    processor = load_processor(str(model_dir))
    pairs, _ = read_records(str(records_file), 'orpo')
    chosen, rejected = pair_margins(model, processor, pairs)
    return (chosen - rejected).numpy()


# ----- the loss -----

def test_orpo_terms_follow_the_formula():
    import torch

    from offroad_vla_training.training.orpo import orpo_terms

    chosen = torch.tensor([-0.5, -2.0, -0.01])
    rejected = torch.tensor([-1.5, -1.0, -3.0])
    loss, parts = orpo_terms(chosen, rejected, 0.1)

    def odds(lp):
        p = math.exp(lp)
        return math.log(p / (1 - p))

    expected_margin = [odds(c) - odds(r) for c, r in zip(chosen.tolist(), rejected.tolist())]
    assert np.allclose(parts['log_odds_margin'].numpy(), expected_margin, atol=1e-5)
    or_loss = [math.log1p(math.exp(-m)) for m in expected_margin]
    assert np.allclose(parts['or_loss'].numpy(), or_loss, atol=1e-5)
    expected = np.mean([-c + 0.1 * o for c, o in zip(chosen.tolist(), or_loss)])
    assert float(loss) == pytest.approx(expected, abs=1e-5)
    assert parts['pref_accuracy'].tolist() == [1.0, 0.0, 1.0]
    # lambda = 0 leaves the chosen NLL only.
    loss0, _ = orpo_terms(chosen, rejected, 0.0)
    assert float(loss0) == pytest.approx(float(-chosen.mean()), abs=1e-6)


def test_log_odds_stay_finite_at_the_extremes():
    import torch

    from offroad_vla_training.training.orpo import log1m_exp

    x = torch.tensor([0.0, -1e-9, -1e-3, -0.69, -0.7, -30.0, -200.0], dtype=torch.float64)
    out = log1m_exp(x)
    assert torch.isfinite(out).all()
    ref = [math.log(-math.expm1(v)) for v in (-1e-3, -0.69, -0.7, -30.0)]
    assert np.allclose(out[2:6].numpy(), ref, rtol=1e-6)
    chosen = torch.tensor([-1e-8], requires_grad=True)
    from offroad_vla_training.training.orpo import orpo_terms

    loss, _ = orpo_terms(chosen, torch.tensor([-5.0]), 0.1)
    loss.backward()
    assert torch.isfinite(chosen.grad).all()


def _separate_rows_logps(model, processor, pairs):
    """Reference: each completion scored in a row of its own, from the full logits."""
    import torch

    from offroad_vla_training.training.collate import VlmCollator

    out = []
    for key in ('chosen', 'rejected'):
        rows = [{'prompt': p['prompt'], 'completion': p[key], 'images': p['images']}
                for p in pairs]
        batch = VlmCollator(processor)(rows)
        logits = model(**{k: v for k, v in batch.items() if k != 'labels'}).logits
        labels = batch['labels'][:, 1:]
        logp = torch.log_softmax(logits[:, :-1].float(), -1)
        mask = labels != -100
        token = logp.gather(-1, labels.clamp(min=0).unsqueeze(-1)).squeeze(-1) * mask
        out.append(token.sum(-1) / mask.sum(-1))
    return out


def _text_pair(pair, chosen_text, rejected_text):
    from offroad_vla_planner.prompting import completion_messages

    return {**pair, 'chosen': completion_messages(chosen_text),
            'rejected': completion_messages(rejected_text)}


def test_packed_pairs_score_like_separate_rows(tiny_byte_model_dir, records):
    import torch

    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.training.collate import PreferenceCollator, read_records
    from offroad_vla_training.training.logprobs import pair_logps
    from offroad_vla_training.training.orpo import add_fused_head, orpo_terms
    from offroad_vla_training.training.pairs import CHOSEN, REJECTED, SHARED

    processor = load_processor(str(tiny_byte_model_dir))
    model = load_model(str(tiny_byte_model_dir), device='cpu')
    pairs, _ = read_records(str(records['orpo']), 'orpo')
    # Besides two real pairs (the same description, different trajectories): completions that
    # differ from their first token, and two equal completions (no rejected tail).
    chosen_text = pairs[0]['chosen'][0]['content'][0]['text']
    batch_pairs = [pairs[0], pairs[1], _text_pair(pairs[2], 'abc', 'xyz'),
                   _text_pair(pairs[3], chosen_text, chosen_text)]
    batch = PreferenceCollator(processor)(batch_pairs)
    assert batch['input_ids'].shape[0] == 4
    assert batch['attention_mask'].shape == (4, 1) + (batch['input_ids'].shape[1],) * 2
    part = batch['pair_part']
    assert (part[0] == SHARED).sum() > 20 and (part[0] == REJECTED).sum() > 0
    assert (part[2] == SHARED).sum() == 0 and (part[3] == REJECTED).sum() == 0
    # The image is encoded once per pair.
    assert batch['image_grid_thw'].shape[0] == 4
    model.train()
    chosen, rejected = pair_logps(model, batch, fused=False)
    ref_chosen, ref_rejected = _separate_rows_logps(model, processor, batch_pairs)
    assert torch.allclose(chosen, ref_chosen, atol=1e-5), (chosen, ref_chosen)
    assert torch.allclose(rejected, ref_rejected, atol=1e-5), (rejected, ref_rejected)
    assert not torch.allclose(chosen[:2], rejected[:2], atol=1e-3)
    assert float(chosen[3]) == pytest.approx(float(rejected[3]), abs=1e-6)

    # The gradients of the ORPO loss agree too (the tree mask reaches the backward pass).
    weight = model.get_input_embeddings().weight
    loss, _ = orpo_terms(chosen, rejected, 0.5)
    packed_grad = torch.autograd.grad(loss, weight)[0]
    ref_loss, _ = orpo_terms(ref_chosen, ref_rejected, 0.5)
    ref_grad = torch.autograd.grad(ref_loss, weight)[0]
    assert float(loss) == pytest.approx(float(ref_loss), abs=1e-5)
    assert torch.allclose(packed_grad, ref_grad, atol=1e-5 * float(ref_grad.abs().max()) + 1e-7)

    if add_fused_head(model):
        with torch.no_grad():
            fused_chosen, fused_rejected = pair_logps(model, batch, fused=True)
        assert torch.allclose(fused_chosen, ref_chosen.detach(), atol=1e-4)
        assert torch.allclose(fused_rejected, ref_rejected.detach(), atol=1e-4)
    # Each label belongs to the completion its part says.
    labels = batch['labels']
    assert ((labels != -100) == (part > 0)).all()
    assert set(part.unique().tolist()) <= {0, SHARED, CHOSEN, REJECTED}


def test_the_rejected_branch_never_sees_the_chosen_tail():
    import torch

    from offroad_vla_training.training.pairs import pack_pair, pair_attention

    packed = pack_pair([5, 6, 7], [0, 1, 0], [1, 2, 3, 4], [1, 2, 9])
    assert packed.ids == [5, 6, 7, 1, 2, 3, 4, 2, 9]
    assert (packed.shared_end, packed.branch) == (5, 7)
    mask = pair_attention(torch.tensor([[5, 7]]), torch.tensor([9]), 11)[0, 0]
    # The copy of token 4 (index 7) and the rejected tail see the prompt, the first shared
    # token and themselves; not the token the copy stands in for, not the chosen tail.
    assert mask[7].nonzero().flatten().tolist() == [0, 1, 2, 3, 7]
    assert mask[8].nonzero().flatten().tolist() == [0, 1, 2, 3, 7, 8]
    assert mask[6].nonzero().flatten().tolist() == list(range(7))
    # Padding attends to itself only (no empty softmax row).
    assert mask[10].nonzero().flatten().tolist() == [10]
    with pytest.raises(ValueError, match='text token'):
        pack_pair([5, 6], [0, 1], [1], [2])


# ----- training -----

@pytest.mark.slow
def test_orpo_raises_the_log_odds_margin(tiny_byte_model_dir, records, tmp_path):
    before = margins(tiny_byte_model_dir, records['orpo'])
    out = tmp_path / 'orpo'
    summary = run_orpo_cli(common_args(tiny_byte_model_dir, records['orpo'], out,
                                       '--max_steps', '20', '--learning_rate', '3e-3',
                                       '--warmup_ratio', '0.1'))
    after = margins(tiny_byte_model_dir, records['orpo'], adapter=str(out))
    assert after.mean() > before.mean() + 0.1, (before, after)
    assert np.all(after > before), (before, after)
    logged = [h for h in summary['log_history'] if 'loss' in h]
    assert len(logged) == 20
    for key in ('log_odds_chosen', 'log_odds_rejected', 'log_odds_margin', 'nll', 'or_loss'):
        assert all(math.isfinite(h[key]) for h in logged)
    assert logged[-1]['log_odds_margin'] > logged[0]['log_odds_margin']
    assert logged[-1]['nll'] < logged[0]['nll']
    log = json.loads((out / 'training_log.json').read_text())
    assert log['kind'] == 'orpo' and log['config']['orpo_lambda'] == 0.1
    assert (out / 'adapter_model.safetensors').is_file()
    # The train/serve contract of the pairs' prompt and trajectory format, and the budget.
    contract = read_format(out)
    assert contract is not None, 'no answer_format.json beside the ORPO adapter'
    assert (contract.mode, contract.num_waypoints, contract.decimals, contract.dt) == (
        'reason', NUM_WAYPOINTS, DECIMALS, 0.5)
    assert contract.image_max_pixels == log['config']['image_max_pixels']
    assert contract.user_prompt == user_prompt('reason', NUM_WAYPOINTS, 0.5, DECIMALS)


@pytest.mark.slow
def test_orpo_can_start_from_an_sft_adapter(tiny_byte_model_dir, records, tmp_path):
    from offroad_vla_training.training.sft import run_sft

    sft_out = tmp_path / 'sft'
    sft_cfg = parse_config(SftConfig, common_args(tiny_byte_model_dir, records['sft'], sft_out,
                                                  '--max_steps', '2', '--lora_r', '4',
                                                  '--lora_alpha', '8'))
    run_sft(sft_cfg)
    out = tmp_path / 'orpo'
    summary = run_orpo_cli(common_args(tiny_byte_model_dir, records['orpo'], out,
                                       '--max_steps', '2', '--init_adapter', str(sft_out),
                                       '--eval_file', str(records['orpo']), '--eval_steps', '2'))
    assert summary['global_step'] == 2
    evals = [h for h in summary['log_history'] if 'eval_loss' in h]
    assert len(evals) == 1 and math.isfinite(evals[0]['eval_log_odds_margin'])
    config = json.loads((out / 'adapter_config.json').read_text())
    # The SFT adapter's rank, not the ORPO config's default of 32: training continued it.
    assert config['r'] == 4


def test_orpo_runs_are_reproducible(tiny_byte_model_dir, records, tmp_path):
    from safetensors.numpy import load_file

    weights = {}
    for name, seed in (('a', '3'), ('b', '3'), ('c', '4')):
        out = tmp_path / name
        run_orpo_cli(common_args(tiny_byte_model_dir, records['orpo'], out, '--max_steps', '3',
                                 '--lora_r', '4', '--lora_alpha', '8', '--seed', seed))
        weights[name] = load_file(str(out / 'adapter_model.safetensors'))
    assert weights['a'].keys() == weights['b'].keys()
    assert all(np.array_equal(weights['a'][k], weights['b'][k]) for k in weights['a'])
    assert any(not np.array_equal(weights['a'][k], weights['c'][k]) for k in weights['a'])
