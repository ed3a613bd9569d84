"""What the SFT and ORPO entry points share: model loading, LoRA, trainer arguments, resume, logs.

Both trainers run unchanged in one process or under ``torchrun --nproc_per_node N`` (NCCL on
GPUs, gloo on CPUs): the Hugging Face ``Trainer`` reads the launcher's environment, places the
model on the local device, shards the data and saves only from the main process.
"""
from __future__ import annotations

import json
import logging
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Type

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.training.config import TrainConfig, parse_config

LOG = logging.getLogger('offroad_vla_training')
LOG_FILE = 'training_log.json'


def setup_logging() -> None:
    rank = os.environ.get('RANK', '0')
    logging.basicConfig(level=logging.INFO if rank == '0' else logging.WARNING,
                        format=f'%(asctime)s [rank {rank}] %(levelname)s %(name)s: %(message)s')


def keep_gloo_on_loopback() -> None:
    """With a loopback rendezvous (all ranks on this machine) keep gloo on loopback too.

    gloo otherwise binds the address its host name resolves to, which may be a real network
    interface; NCCL on GPUs is not affected.
    """
    if (os.environ.get('MASTER_ADDR') in ('127.0.0.1', 'localhost', '::1')
            and 'GLOO_SOCKET_IFNAME' not in os.environ and os.path.isdir('/sys/class/net/lo')):
        os.environ['GLOO_SOCKET_IFNAME'] = 'lo'


def run_cli(cls: Type[TrainConfig], run: Callable[[Any], dict],
            argv: Optional[Sequence[str]], prog: str) -> int:
    """Parse the config, run, and turn configuration errors into one line + exit status 2."""
    setup_logging()
    keep_gloo_on_loopback()
    try:
        cfg = parse_config(cls, argv, prog=prog)
        cfg.check_ready()
    except (ValueError, TypeError) as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr)
        return 2
    run(cfg)
    _end_process_group()
    return 0


def _end_process_group() -> None:
    """Under torchrun, end the process group before the interpreter exits: left to exit,
    gloo's threads can abort a rank (SIGABRT, 'terminate called without an active exception')
    after the run has finished and saved, and torchrun then reports the run as failed."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def lora_target_regex(names: Sequence[str]) -> str:
    """A peft ``target_modules`` regex: the named linear layers under ``language_model`` only.

    peft full-matches the regex against module names such as
    ``model.language_model.layers.0.self_attn.q_proj``; the vision tower
    (``model.visual...``) never matches, so its weights stay frozen and unadapted.
    """
    alternatives = '|'.join(re.escape(n) for n in names)
    return rf'(?:.*\.)?language_model\..*\.(?:{alternatives})'


def lora_config(cfg: TrainConfig, trainable_tokens: Optional[Sequence[int]] = None):
    """The LoRA settings; ``trainable_tokens``: token ids whose embedding rows (and, tied, the
    output head's) are trained too (the compact format's tokens, new to the base model)."""
    from peft import LoraConfig

    return LoraConfig(r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                      target_modules=lora_target_regex(cfg.lora_target_modules),
                      bias='none', task_type='CAUSAL_LM',
                      trainable_token_indices=list(trainable_tokens) if trainable_tokens
                      else None)


def compact_tokens(records: Sequence[dict], processor, model) -> Optional[Tuple[int, ...]]:
    """For compact-format records: add their tokens to the processor's tokenizer, grow the
    model's embedding to hold them, and return their ids; None for text-format records."""
    import torch

    from offroad_vla_planner.answer_format import format_from_records
    from offroad_vla_planner.model_io import add_compact_tokens, fit_embedding_rows

    fmt = format_from_records(records)
    if fmt is None or fmt.trajectory_format != 'compact':
        return None
    ids = add_compact_tokens(processor.tokenizer, fmt.compact_bins)
    fit_embedding_rows(model, max(ids) + 1)
    embedding = model.get_input_embeddings().weight
    # The scale of the tokens the model already has (a sample of rows: a real vocabulary has
    # 151k of them).
    first = min(ids)
    sample = torch.linspace(0, first - 1, steps=min(first, 4096)).long() if first else None
    scale = float(embedding.detach()[sample].float().norm(dim=1).mean()) if first else 1.0
    rows = ordinal_rows(fmt.compact_bins.count, embedding.shape[1]) * scale
    with torch.no_grad():
        embedding[list(ids)] = torch.from_numpy(rows).to(embedding.dtype)
    LOG.info('compact format: %d tokens (%d bins per axis), ids %d..%d, trainable, ordinal '
             'start rows', len(ids), fmt.compact_bins.count, min(ids), max(ids))
    return ids


def ordinal_rows(count: int, dim: int, seed: int = 0) -> np.ndarray:
    """Start values (3 * count, dim) of the compact tokens' embedding rows: unit rows in which
    the bins of an axis are ordered, so that neighbouring bins start alike and distant ones
    apart.

    Each bin b of an axis is coded by sines and cosines of its position u = b / (count - 1) at
    dim / 2 frequencies, geometric from a quarter period over the whole range to a period of
    8 bins, turned by one random rotation, plus an axis direction that sets the x, y and z
    tokens apart. With the output head tied to these rows, a hidden state scores the bins of
    an axis as a smooth function of their position with a peak it can move, instead of 256
    unrelated tokens each learnt from its own few examples. On the demo's validation split
    (300 steps, SFT on refined language) the correlation of the final waypoint with the truth
    went from 0.51 to 0.64-0.75 in x and from -0.04 to 0.42-0.53 in z over random start rows,
    L2 avg 1.32 -> 1.24-1.27 m (two draws of the rotation).
    """
    rng = np.random.default_rng(seed)
    pairs = max(1, dim // 2)
    u = np.arange(count, dtype=np.float64) / max(count - 1, 1)
    top = max(2.0 * np.pi * (count - 1) / 8.0, np.pi / 2.0)
    omega = (np.pi / 2.0) * (top / (np.pi / 2.0)) ** (np.arange(pairs) / max(pairs - 1, 1))
    code = np.concatenate([np.sin(u[:, None] * omega), np.cos(u[:, None] * omega)], axis=1)
    code = np.pad(code, ((0, 0), (0, dim - code.shape[1])))
    rotation, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    code = code @ rotation.T
    code /= np.linalg.norm(code, axis=1, keepdims=True)
    rows = []
    for _ in range(3):
        axis = rng.normal(size=dim)
        block = code + 0.5 * axis / np.linalg.norm(axis)
        rows.append(block / np.linalg.norm(block, axis=1, keepdims=True))
    return np.concatenate(rows).astype(np.float32)


def device_flags(cfg: TrainConfig) -> Tuple[bool, bool]:
    """(use_cpu, bf16) for this machine and config."""
    import torch

    cuda = torch.cuda.is_available() and cfg.device != 'cpu'
    if cfg.device == 'cuda' and not torch.cuda.is_available():
        raise ValueError("device is 'cuda' but no CUDA device is available")
    bf16 = cfg.use_bf16(cuda, cuda and torch.cuda.is_bf16_supported())
    return not cuda, bf16


def load_base(cfg: TrainConfig, bf16: bool):
    """(model, processor) from ``model_name_or_path``, on CPU; the Trainer moves the model.

    LoRA runs keep the frozen base in bf16 when training in bf16 (the adapter weights stay
    float32, peft's default); full training keeps float32 master weights under autocast.
    """
    from offroad_vla_planner.model_io import load_model, load_processor

    processor = load_processor(cfg.model_name_or_path, max_pixels=cfg.image_max_pixels)
    dtype = 'bfloat16' if (bf16 and cfg.train_modules == 'lora') else 'float32'
    model = load_model(cfg.model_name_or_path, dtype=dtype, device='cpu')
    model.train()
    if cfg.train_modules == 'language':
        LOG.info('vision tower frozen: %s parameters', f'{freeze_vision_tower(model):,}')
    if getattr(model.config, 'use_cache', None) is not None:
        model.config.use_cache = False
    return model, processor


def freeze_vision_tower(model) -> int:
    """Freeze the vision tower (patch embedding, blocks and mergers) of a Qwen3-VL model;
    returns how many parameters were frozen."""
    visual = getattr(getattr(model, 'model', None), 'visual', None)
    if visual is None:
        raise ValueError("train_modules 'language' needs a vision-language model with its "
                         f'vision tower at model.visual; {type(model).__name__} has none')
    count = 0
    for param in visual.parameters():
        param.requires_grad_(False)
        count += param.numel()
    return count


def describe_trainable(model) -> str:
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    return f'{trainable:,} of {total:,} parameters trainable ({100.0 * trainable / total:.2f} %)'


def check_lora_placement(model) -> None:
    """Refuse a LoRA model whose adapters reach the vision tower or miss the decoder."""
    names = [n for n, p in model.named_parameters() if p.requires_grad and 'lora_' in n]
    if not names:
        raise ValueError('no LoRA layer matched lora_target_modules under language_model')
    bad = [n for n in names if 'language_model' not in n]
    if bad:
        raise ValueError(f'LoRA reached layers outside the language model: {bad[0]}')


def records_dataset(records: List[dict]):
    """A ``datasets.Dataset`` of the records (the collator encodes them lazily)."""
    from datasets import Dataset

    if not records:
        raise ValueError('no usable training records (see the skip summary above)')
    # meta is for the contract, not the collator (and its mixed types would trouble Arrow).
    return Dataset.from_list([{k: v for k, v in r.items() if k != 'meta'} for r in records])


def training_data(cfg: TrainConfig, kind: str):
    """``(records, skip report, train dataset, eval dataset or None)`` of a run's files."""
    from offroad_vla_training.training.collate import read_records

    records, report = read_records(cfg.train_file, kind, cfg.max_train_samples)
    LOG.info('%s', report.summary())
    evaluation = None
    if cfg.eval_file:
        eval_records, eval_report = read_records(cfg.eval_file, kind)
        LOG.info('%s', eval_report.summary())
        evaluation = records_dataset(eval_records)
    return records, report, records_dataset(records), evaluation


def resolve_resume(cfg: TrainConfig) -> Optional[str]:
    """The checkpoint folder to resume from, or None for a fresh start."""
    from transformers.trainer_utils import get_last_checkpoint

    if not cfg.resume_from_checkpoint:
        return None
    if cfg.resume_from_checkpoint == 'last':
        if not os.path.isdir(cfg.output_dir):
            LOG.info('resume_from_checkpoint=last: %s does not exist yet, starting fresh',
                     cfg.output_dir)
            return None
        last = get_last_checkpoint(cfg.output_dir)
        if last is None:
            LOG.info('resume_from_checkpoint=last: no checkpoint in %s, starting fresh',
                     cfg.output_dir)
        return last
    return cfg.resume_from_checkpoint


def training_arguments(cfg: TrainConfig, use_cpu: bool, bf16: bool,
                       has_eval: bool) -> Dict[str, Any]:
    """Keyword arguments for ``TrainingArguments`` / trl's ``SFTConfig``."""
    eval_kwargs: Dict[str, Any] = {'eval_strategy': 'no'}
    if has_eval:
        eval_kwargs = {'eval_strategy': 'steps', 'eval_steps': cfg.eval_steps or cfg.save_steps,
                       'per_device_eval_batch_size': cfg.per_device_train_batch_size,
                       'prediction_loss_only': True}
    return dict(
        output_dir=cfg.output_dir,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        gradient_accumulation_steps=cfg.gradient_accumulation_steps,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type=cfg.lr_scheduler_type,
        # transformers 5 reads a float in [0, 1) as a fraction of the total steps.
        warmup_steps=cfg.warmup_ratio,
        num_train_epochs=cfg.num_train_epochs,
        max_steps=cfg.max_steps,
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        bf16=bf16,
        use_cpu=use_cpu,
        **_checkpointing_kwargs(cfg.gradient_checkpointing),
        logging_steps=cfg.logging_steps,
        logging_first_step=True,
        save_strategy='steps',
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit or None,
        seed=cfg.seed,
        data_seed=cfg.seed,
        report_to='none',
        # The collator needs the raw prompt/completion/images columns.
        remove_unused_columns=False,
        dataloader_num_workers=cfg.dataloader_num_workers,
        dataloader_pin_memory=not use_cpu,
        disable_tqdm=True,
        # LoRA weights sit in every decoder layer and are used on every step; a full run on a
        # batch without images leaves the vision tower unused, which DDP must be told about
        # ('language' runs take the same safe setting: DDP checks, at a small cost per step).
        ddp_find_unused_parameters=cfg.train_modules != 'lora',
        **eval_kwargs,
    )


def _checkpointing_kwargs(enabled: bool) -> Dict[str, Any]:
    import dataclasses

    from transformers import TrainingArguments

    # transformers 5.23 renamed gradient_checkpointing to activation_checkpointing.
    names = {f.name for f in dataclasses.fields(TrainingArguments)}
    key = 'activation_checkpointing' if 'activation_checkpointing' in names \
        else 'gradient_checkpointing'
    return {key: enabled}


def atomic_write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=1, default=str))


def save_answer_format(trainer, cfg: TrainConfig, records: Sequence[dict], processor) -> None:
    """Write the train/serve contract (``answer_format.json``) beside the adapter or model.

    It holds the trajectory format and prompt text of the records and the image budget the
    collator and the processor applied; the planner, ``evaluate`` and the node read it back,
    so they ask for exactly what was learnt, at the same image size. Records without planner
    meta (generic caption pretraining) still write the image budget. Main process only.
    """
    from dataclasses import replace

    from offroad_vla_planner.answer_format import AnswerFormat, format_from_records, write_format

    fmt = format_from_records(records) or AnswerFormat()
    size = processor.image_processor.size
    fmt = replace(fmt, image_max_pixels=int(cfg.image_max_pixels),
                  image_min_pixels=int(size['shortest_edge']) if size.get('shortest_edge')
                  else None)
    if fmt.compact_bins is not None:
        texts = fmt.compact_bins.token_texts()
        fmt = replace(fmt, compact_token_ids=tuple(
            int(i) for i in processor.tokenizer.convert_tokens_to_ids(texts)))
    if trainer.is_world_process_zero():
        path = write_format(cfg.output_dir, fmt)
        LOG.info('train/serve contract: %s (mode %s, %s waypoints, %s decimals, %s pixels)',
                 path, fmt.mode, fmt.num_waypoints, fmt.decimals, fmt.image_max_pixels)


def finish(trainer, cfg: TrainConfig, kind: str, report, resumed_from: Optional[str]) -> dict:
    """Save the final adapter (or model) + processor and the training curve; main process only.

    Returns a summary dict (on every rank).
    """
    trainer.save_model(cfg.output_dir)
    state = trainer.state
    history = list(state.log_history)
    losses = [h['loss'] for h in history if 'loss' in h]
    summary = {
        'kind': kind,
        'global_step': state.global_step,
        'world_size': trainer.args.world_size,
        'resumed_from': resumed_from,
        'train_modules': cfg.train_modules,
        'records': report.summary(),
        'first_loss': losses[0] if losses else None,
        'last_loss': losses[-1] if losses else None,
        'config': cfg.to_dict(),
        'log_history': history,
    }
    if trainer.is_world_process_zero():
        atomic_write_json(Path(cfg.output_dir) / LOG_FILE, summary)
        LOG.info('saved %s to %s (step %d, loss %s -> %s)',
                 'adapter' if cfg.train_modules == 'lora' else 'model', cfg.output_dir,
                 state.global_step, summary['first_loss'], summary['last_loss'])
    return summary
