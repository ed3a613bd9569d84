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


def test_fused_and_plain_log_probs_agree_with_the_full_logits(tiny_byte_model_dir, records):
    import torch

    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.training.collate import PreferenceCollator, read_records
    from offroad_vla_training.training.logprobs import completion_logps
    from offroad_vla_training.training.orpo import add_fused_head

    processor = load_processor(str(tiny_byte_model_dir))
    model = load_model(str(tiny_byte_model_dir), device='cpu')
    pairs, _ = read_records(str(records['orpo']), 'orpo')
    batch = PreferenceCollator(processor)(pairs[:2])
    assert batch['input_ids'].shape[0] == 4
    with torch.no_grad():
        plain, count = completion_logps(model, batch, fused=False)
        logits = model(**{k: v for k, v in batch.items() if k != 'labels'}).logits
        labels = batch['labels'][:, 1:]
        logp = torch.log_softmax(logits[:, :-1].float(), -1)
        mask = labels != -100
        token = logp.gather(-1, labels.clamp(min=0).unsqueeze(-1)).squeeze(-1) * mask
        full = token.sum(-1) / mask.sum(-1)
        assert torch.equal(count, mask.sum(-1))
        assert torch.allclose(plain, full, atol=1e-5)
        if add_fused_head(model):
            fused, _ = completion_logps(model, batch, fused=True)
            assert torch.allclose(fused, full, atol=1e-4)
    # Chosen rows first, then rejected: same prompt, different completions.
    half = batch['input_ids'].shape[0] // 2
    prompt_len = int((batch['labels'][0] == -100).int().argmin())
    assert torch.equal(batch['input_ids'][0, :prompt_len], batch['input_ids'][half, :prompt_len])
    assert not torch.equal(batch['labels'][0], batch['labels'][half])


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
