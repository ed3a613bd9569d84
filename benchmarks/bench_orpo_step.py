"""One ORPO training step side by side: each pair packed into one row vs two rows per pair.

    .venv/bin/python benchmarks/bench_orpo_step.py                # CPU: 1/28 layers, ~3 minutes
    .venv/bin/python benchmarks/bench_orpo_step.py --device cuda  # GPU: the full 2B in bf16

A random Qwen3-VL of the real 2B architecture (``bench_decode.build_2b``; on CPU at reduced
depth) under LoRA as ``config/orpo.yaml`` sets it (rank 32 on every projection; gradient
checkpointing on CUDA), the real Qwen3 tokenizer and the real ORAD-3D answers of ``test/data``
(8 waypoints, 2 decimals, reason mode, the paper's text format). The rejected answer keeps
the description and flips the elevation, as ``build_orpo``'s fallback does. Both variants
score the same pairs with the same ORPO loss, forward and backward, interleaved, best of
``--repeats``:

- ``two rows``: the chosen and the rejected completion each in a row of its own with the
  prompt and the image (how ORPO steps ran before ``training/pairs.py``);
- ``packed``: one row per pair (``PreferenceCollator`` + ``logprobs.pair_logps``).

It prints the positions the decoder sees, the milliseconds per step, the ratio, the peak GPU
memory on CUDA, and the loss of both (they must agree).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_decode import build_2b, cpu_supports_bf16, real_samples  # noqa: E402


def make_pairs(folder: Path, count: int, rng) -> List[dict]:
    from PIL import Image

    from offroad_vla_planner.prompting import completion_messages, prompt_messages
    from offroad_vla_planner.trajectory import format_completion

    prompt = prompt_messages('reason', num_waypoints=8, dt=0.5, decimals=2)
    pairs = []
    for i, (description, points) in enumerate(real_samples(count)):
        path = folder / f'frame_{i}.png'
        Image.fromarray(rng.integers(0, 256, (192, 256, 3), dtype=np.uint8)).save(path)
        rejected = np.asarray(points, dtype=float) * np.array([1.0, 1.0, -1.0])
        pairs.append({'prompt': prompt, 'images': [str(path)],
                      'chosen': completion_messages(format_completion(description, points, 2)),
                      'rejected': completion_messages(format_completion(description, rejected,
                                                                        2))})
    return pairs


def lora_model(model, checkpointing: bool):
    from peft import LoraConfig, get_peft_model

    model = get_peft_model(model, LoraConfig(
        r=32, lora_alpha=64, lora_dropout=0.0, target_modules=[
            'q_proj', 'k_proj', 'v_proj', 'o_proj', 'gate_proj', 'up_proj', 'down_proj']))
    if checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={'use_reentrant': False})
        model.enable_input_require_grads()
    model.train()
    return model


def two_rows_loss(model, processor, pairs, device):
    """The ORPO loss with each completion in a row of its own (the reference)."""
    from offroad_vla_training.training.collate import VlmCollator
    from offroad_vla_training.training.logprobs import forward_completion, token_logps_from_logits
    from offroad_vla_training.training.orpo import orpo_terms

    rows = [{'prompt': p['prompt'], 'images': p['images'], 'completion': p[key]}
            for key in ('chosen', 'rejected') for p in pairs]
    batch = {k: v.to(device) for k, v in VlmCollator(processor)(rows).items()}
    token, mask = token_logps_from_logits(forward_completion(model, batch).logits,
                                          batch['labels'])
    chosen, rejected = (token.sum(-1) / mask.sum(-1)).chunk(2)
    return orpo_terms(chosen, rejected, 0.1)[0], int(batch['attention_mask'].sum())


def packed_loss(model, processor, pairs, device):
    from offroad_vla_training.training.collate import PreferenceCollator
    from offroad_vla_training.training.logprobs import pair_logps
    from offroad_vla_training.training.orpo import orpo_terms

    batch = {k: v.to(device) for k, v in PreferenceCollator(processor)(pairs).items()}
    chosen, rejected = (x.float() for x in pair_logps(model, batch, fused=False))
    return orpo_terms(chosen, rejected, 0.1)[0], int(batch['pair_length'].sum())


def timed_step(fn, model, processor, pairs, device):
    import torch

    model.zero_grad(set_to_none=True)
    if device.startswith('cuda'):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    loss, positions = fn(model, processor, pairs, device)
    loss.backward()
    if device.startswith('cuda'):
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    peak = torch.cuda.max_memory_allocated() / 2 ** 30 if device.startswith('cuda') else None
    return seconds, float(loss.detach()), positions, peak


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--text-layers', type=int, default=None,
                        help='decoder layers of 28 (default: 28 on CUDA, 1 on CPU)')
    parser.add_argument('--vision-depth', type=int, default=None,
                        help='vision blocks of 24 (default: 24 on CUDA, 2 on CPU)')
    parser.add_argument('--pairs', type=int, default=None,
                        help='pairs per step (default: 8 on CUDA, 2 on CPU)')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--threads', type=int, default=1, help='CPU threads')
    args = parser.parse_args(argv)

    import torch

    from offroad_vla_planner.model_io import load_processor
    from offroad_vla_training.training.tiny_model import build_tiny_model

    cuda = args.device.startswith('cuda')
    if not cuda:
        torch.set_num_threads(args.threads)
    dtype = torch.bfloat16 if cuda or cpu_supports_bf16() else torch.float32
    text_layers = args.text_layers or (28 if cuda else 1)
    vision_depth = args.vision_depth or (24 if cuda else 2)
    with tempfile.TemporaryDirectory() as tmp:
        processor = load_processor(build_tiny_model(Path(tmp) / 'tiny', seed=0))
        pairs = make_pairs(Path(tmp), args.pairs or (8 if cuda else 2),
                           np.random.default_rng(0))
        model = lora_model(build_2b(processor.tokenizer, args.device, dtype, text_layers,
                                    vision_depth), checkpointing=cuda)
        print(f'bench_orpo_step: torch {torch.__version__}, {args.device}, {dtype}, '
              f'{text_layers}/28 decoder layers, {vision_depth}/24 vision blocks, '
              f'{len(pairs)} pairs per step, best of {args.repeats}')
        variants = {'two rows': two_rows_loss, 'packed': packed_loss}
        results = {name: [] for name in variants}
        timed_step(packed_loss, model, processor, pairs[:1], args.device)  # warm-up
        for repeat in range(args.repeats):
            order = list(variants) if repeat % 2 == 0 else list(variants)[::-1]
            for name in order:
                results[name].append(timed_step(variants[name], model, processor, pairs,
                                                args.device))
    best = {name: min(runs) for name, runs in results.items()}
    print(f'  {"":10s} {"positions":>10s} {"ms/step":>9s} {"ratio":>6s} {"peak GiB":>9s} '
          f'{"loss":>10s}')
    base = best['two rows'][0]
    for name, (seconds, loss, positions, peak) in best.items():
        peak_text = f'{peak:9.2f}' if peak is not None else f'{"-":>9s}'
        print(f'  {name:10s} {positions:10d} {1000 * seconds:9.0f} {seconds / base:6.2f} '
              f'{peak_text} {loss:10.5f}')
    gap = abs(best['packed'][1] - best['two rows'][1])
    print(f'  loss difference {gap:.2e} (same pairs, same weights)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
