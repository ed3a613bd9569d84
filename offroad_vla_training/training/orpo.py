"""Terrain-aware ORPO for the planner VLM on ``build_orpo`` preference pairs (with images).

::

    python -m offroad_vla_training.orpo --config config/orpo.yaml \\
        --model_name_or_path Qwen/Qwen3-VL-2B-Instruct --train_file orpo_train.jsonl \\
        --output_dir runs/orpo [--init_adapter runs/sft]

    torchrun --nproc_per_node 2 --master_addr 127.0.0.1 -m offroad_vla_training.orpo ...

The loss (Hong et al., ORPO; reference-free) for a pair with chosen y+ and rejected y- is

    L = NLL(y+) + lambda * -log sigmoid( log odds(y+) - log odds(y-) ),
    log odds(y) = log p(y) - log(1 - p(y)),   log p(y) = mean over completion tokens of log p,

with the prompt (system, instruction, image tokens) masked and lambda = 0.1 by default. Like
LLaMA-Factory (the authors' framework), NLL(y+) is the length-normalised -log p(y+) of each
pair, averaged over the batch.

Why our own trainer: trl's ORPO trainer is text-only. Given a processor it crashes, and given a
bare tokenizer it trains while silently ignoring the image (DESIGN.md section 7), which would
make the preference blind to the terrain it is about. So this is a ``transformers.Trainer``
subclass that scores chosen and rejected completions of the same image in one forward pass (the
collator packs each pair into one row that holds the prompt, the image and the completions'
common first tokens once, see ``pairs``) and logs the chosen and rejected log-odds and their
margin. As in the authors' configs, ORPO starts from the base model (it
already contains the SFT term); ``--init_adapter`` continues from an SFT adapter instead.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Dict, Optional, Sequence, Tuple

from offroad_vla_training.training.common import (LOG, check_lora_placement, compact_tokens,
                                                  describe_trainable, device_flags, finish,
                                                  load_base, lora_config, resolve_resume, run_cli,
                                                  save_answer_format, training_arguments,
                                                  training_data)
from offroad_vla_training.training.config import OrpoConfig
from offroad_vla_training.training.logprobs import pair_logps

METRICS = ('nll', 'or_loss', 'log_odds_chosen', 'log_odds_rejected', 'log_odds_margin',
           'logps_chosen', 'logps_rejected', 'pref_accuracy')


def log1m_exp(x):
    """log(1 - exp(x)) for x < 0, accurate near 0 and for very negative x."""
    import torch

    # Keep p = exp(x) strictly below 1 so a perfectly learnt completion has finite odds.
    x = x.clamp(max=-1e-6)
    return torch.where(x > -0.6931, torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def orpo_terms(chosen_logps, rejected_logps, orpo_lambda: float) -> Tuple[object, Dict]:
    """ORPO loss (batch mean) and its parts from length-normalised completion log-probs.

    Args:
        chosen_logps, rejected_logps: (B,) mean per-token log-probabilities of the completions.
        orpo_lambda: weight of the odds-ratio term.

    Returns:
        (loss tensor, dict of detached (B,) tensors named as in ``METRICS``).
    """
    import torch.nn.functional as F

    odds_chosen = chosen_logps - log1m_exp(chosen_logps)
    odds_rejected = rejected_logps - log1m_exp(rejected_logps)
    margin = odds_chosen - odds_rejected
    or_loss = -F.logsigmoid(margin)
    nll = -chosen_logps
    loss = (nll + orpo_lambda * or_loss).mean()
    parts = {'nll': nll, 'or_loss': or_loss, 'log_odds_chosen': odds_chosen,
             'log_odds_rejected': odds_rejected, 'log_odds_margin': margin,
             'logps_chosen': chosen_logps, 'logps_rejected': rejected_logps,
             'pref_accuracy': (margin > 0).float()}
    return loss, {k: v.detach() for k, v in parts.items()}


def add_fused_head(model) -> bool:
    """Give ``model`` trl's fused LM head when this trl has it; returns whether it did."""
    try:
        from trl.trainer.utils import add_fused_lm_head
    except ImportError:
        return False
    add_fused_lm_head(model)
    return True


def _trainer_class():
    import torch
    from transformers import Trainer

    class OrpoTrainer(Trainer):
        """``Trainer`` with the ORPO loss on packed preference pairs."""

        # compute_loss returns a per-batch mean; the Trainer divides it for accumulation.
        loss_is_scaled_for_ga = False

        def __init__(self, *args, orpo_lambda: float = 0.1, fused: bool = False, **kwargs):
            super().__init__(*args, **kwargs)
            self.orpo_lambda = float(orpo_lambda)
            self.fused = fused
            self._metrics = {'train': defaultdict(list), 'eval': defaultdict(list)}

        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            chosen, rejected = pair_logps(model, inputs, self.fused)
            loss, parts = orpo_terms(chosen, rejected, self.orpo_lambda)
            mode = 'train' if model.training else 'eval'
            stacked = torch.stack([parts[k].mean() for k in METRICS])
            stacked = self.accelerator.gather_for_metrics(stacked.unsqueeze(0)).mean(0)
            for key, value in zip(METRICS, stacked.tolist()):
                self._metrics[mode][key].append(value)
            if return_outputs:
                return loss, {'chosen_logps': chosen.detach(), 'rejected_logps': rejected.detach()}
            return loss

        def prediction_step(self, model, inputs, prediction_loss_only, ignore_keys=None):
            inputs = self._prepare_inputs(inputs)
            with torch.no_grad(), self.compute_loss_context_manager():
                loss = self.compute_loss(model, inputs)
            return loss.detach(), None, None

        def log(self, logs, start_time=None):
            mode = 'eval' if any(k.startswith('eval_') for k in logs) else 'train'
            prefix = 'eval_' if mode == 'eval' else ''
            for key, values in self._metrics[mode].items():
                if values:
                    logs[prefix + key] = sum(values) / len(values)
            self._metrics[mode].clear()
            super().log(logs, start_time)

    return OrpoTrainer


def build_model(cfg: OrpoConfig, bf16: bool, records: Sequence[dict] = ()):
    """(model ready for training, processor, fused) per the config; compact-format
    ``records`` add their tokens (trainable under LoRA)."""
    from transformers import set_seed

    # The LoRA weights are drawn here, before the Trainer seeds anything: seed first, so that
    # a run is reproducible (trl's SFTTrainer wraps the model after seeding, as this does).
    set_seed(cfg.seed)
    model, processor = load_base(cfg, bf16)
    token_ids = compact_tokens(records, processor, model)
    # trl's fused head reads the output weights directly, past the trainable token rows.
    fused = add_fused_head(model) if token_ids is None else False
    if cfg.train_modules == 'lora':
        from peft import PeftModel, get_peft_model

        if cfg.init_adapter:
            LOG.info('starting from adapter %s (its LoRA settings apply)', cfg.init_adapter)
            model = PeftModel.from_pretrained(model, cfg.init_adapter, is_trainable=True)
        else:
            model = get_peft_model(model, lora_config(cfg, token_ids))
        check_lora_placement(model)
    if cfg.gradient_checkpointing and cfg.train_modules == 'lora':
        # Frozen embeddings give checkpointed blocks inputs without grad; this keeps the
        # LoRA weights inside them in the graph.
        model.enable_input_require_grads()
    return model, processor, fused


def run_orpo(cfg: OrpoConfig) -> dict:
    """Train as configured; returns the summary that is also written to training_log.json."""
    from transformers import TrainingArguments

    from offroad_vla_training.training.collate import PreferenceCollator

    use_cpu, bf16 = device_flags(cfg)
    records, report, train, evaluation = training_data(cfg, 'orpo')

    model, processor, fused = build_model(cfg, bf16, records)
    LOG.info('%s', describe_trainable(model))
    collator = PreferenceCollator(processor, image_max_pixels=cfg.image_max_pixels,
                                  max_length=cfg.max_length)
    args = TrainingArguments(**training_arguments(cfg, use_cpu, bf16, evaluation is not None))
    trainer = _trainer_class()(
        model=model, args=args, data_collator=collator, train_dataset=train,
        eval_dataset=evaluation, processing_class=processor, orpo_lambda=cfg.orpo_lambda,
        fused=fused)
    resume = resolve_resume(cfg)
    if resume:
        LOG.info('resuming from %s', resume)
    trainer.train(resume_from_checkpoint=resume)
    save_answer_format(trainer, cfg, records, processor)
    return finish(trainer, cfg, 'orpo', report, resume)


def pair_margins(model, processor, records: Sequence[dict], image_max_pixels: int = 65536,
                 batch_size: int = 4):
    """(chosen log-odds, rejected log-odds) per pair under ``model``, without gradients.

    Uses the plain logits path, which works with or without trl's fused head on the model.
    """
    import torch

    from offroad_vla_training.training.collate import PreferenceCollator

    collator = PreferenceCollator(processor, image_max_pixels=image_max_pixels)
    device = next(model.parameters()).device
    chosen_all, rejected_all = [], []
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for start in range(0, len(records), batch_size):
            batch = collator(records[start:start + batch_size])
            batch = {k: v.to(device) for k, v in batch.items()}
            chosen, rejected = (x.float() for x in pair_logps(model, batch, fused=False))
            chosen_all.append(chosen - log1m_exp(chosen))
            rejected_all.append(rejected - log1m_exp(rejected))
    model.train(was_training)
    return torch.cat(chosen_all), torch.cat(rejected_all)


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_cli(OrpoConfig, run_orpo, argv, prog='python -m offroad_vla_training.orpo')
