"""Supervised fine-tuning of the planner VLM on ``build_sft`` records (LoRA by default).

One process::

    python -m offroad_vla_training.sft --config config/sft.yaml \\
        --model_name_or_path Qwen/Qwen3-VL-2B-Instruct --train_file sft_train.jsonl \\
        --output_dir runs/sft

Several GPUs (or, for a check, two CPU processes with gloo)::

    torchrun --nproc_per_node 2 --master_addr 127.0.0.1 -m offroad_vla_training.sft \\
        --config config/sft.yaml ...

Uses trl's ``SFTTrainer`` with our own collator (``collate.VlmCollator``): it loads each image
from its path, applies the pixel budget and masks everything but the completion, so the loss is
the completion's token-averaged NLL. LoRA (rank 32, decoder linear layers only) is added by
``SFTTrainer`` from a peft config; ``--train_modules full`` trains every weight instead (tiny
models trained from scratch). Checkpoints go to ``output_dir/checkpoint-N`` every
``save_steps``; ``--resume_from_checkpoint last`` continues from the newest one. At the end
``output_dir`` holds the adapter (or the full model), the processor and ``training_log.json``
(config, skip summary and the log history, i.e. the training curve).
"""
from __future__ import annotations

from typing import Optional, Sequence

from offroad_vla_training.training.common import (LOG, check_lora_placement, compact_tokens,
                                                  describe_trainable, device_flags, finish,
                                                  load_base, lora_config, resolve_resume, run_cli,
                                                  save_answer_format, training_arguments,
                                                  training_data)
from offroad_vla_training.training.config import SftConfig


def run_sft(cfg: SftConfig) -> dict:
    """Train as configured; returns the summary that is also written to training_log.json."""
    from trl import SFTConfig as TrlSFTConfig
    from trl import SFTTrainer

    from offroad_vla_training.training.collate import VlmCollator

    use_cpu, bf16 = device_flags(cfg)
    records, report, train, evaluation = training_data(cfg, 'sft')

    model, processor = load_base(cfg, bf16)
    token_ids = compact_tokens(records, processor, model)
    collator = VlmCollator(processor, image_max_pixels=cfg.image_max_pixels,
                           max_length=cfg.max_length)
    args = TrlSFTConfig(
        **training_arguments(cfg, use_cpu, bf16, evaluation is not None),
        # The collator does all tokenisation and truncation; trl must not prepare the data.
        max_length=None,
        packing=False,
        dataset_kwargs={'skip_prepare_dataset': True},
    )
    trainer = (SFTTrainer if token_ids is None else _plain_loss_trainer())(
        model=model,
        args=args,
        data_collator=collator,
        train_dataset=train,
        eval_dataset=evaluation,
        processing_class=processor,
        peft_config=(lora_config(cfg, token_ids) if cfg.train_modules == 'lora' else None),
    )
    if cfg.train_modules == 'lora':
        check_lora_placement(trainer.model)
    LOG.info('%s', describe_trainable(trainer.model))
    resume = resolve_resume(cfg)
    if resume:
        LOG.info('resuming from %s', resume)
    trainer.train(resume_from_checkpoint=resume)
    save_answer_format(trainer, cfg, records, processor)
    return finish(trainer, cfg, 'sft', report, resume)


def _plain_loss_trainer():
    """SFTTrainer scoring with the model's own logits.

    trl's SFTTrainer scores tokens with a fused LM head that multiplies by ``lm_head.weight``
    directly, past peft's trainable token rows, so the compact tokens' output rows would never
    be used or trained. This subclass computes the same loss (the mean negative
    log-likelihood of the completion tokens) from the model's ordinary output head, applied to
    the completion positions only (``logprobs.forward_completion``).
    """
    import torch
    from trl import SFTTrainer

    from offroad_vla_training.training.logprobs import forward_completion, token_logps_from_logits

    class PlainLossSFTTrainer(SFTTrainer):
        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            outputs = forward_completion(model, inputs)
            token, mask = token_logps_from_logits(outputs.logits, inputs['labels'].to(
                outputs.logits.device))
            count = num_items_in_batch if num_items_in_batch is not None else mask.sum()
            loss = -token.sum() / torch.as_tensor(count, device=token.device).clamp(min=1)
            return (loss, outputs) if return_outputs else loss

    return PlainLossSFTTrainer


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_cli(SftConfig, run_sft, argv, prog='python -m offroad_vla_training.sft')
