"""Decoding cost side by side: tokens per answer, seconds per plan, constrained-decoding overhead.

    .venv/bin/python benchmarks/bench_decode.py                       # CPU, a few minutes
    .venv/bin/python benchmarks/bench_decode.py --device cuda --dtype bfloat16

What it measures, all in one run:

1. Token counts with the real Qwen3 tokenizer: an 8-point trajectory at 1 / 2 / 3 decimals,
   the refined descriptions of the real ORAD-3D samples (``test/data/orad3d_real``), and
   what a ``reason`` answer costs against a ``trajectory_only`` one.
2. Seconds per plan on the tiny Qwen3-VL for paper-format text without constraints, the same
   with the trajectory grammar, and ``trajectory_only`` with the grammar. An untrained model
   writes nothing sensible, so every run is teacher-forced to the same real answer (a forcing
   processor after ours): the runs generate identical tokens and differ only in the work of
   the constraint.
3. Per-token overhead of the constrained processor: time spent inside it, and the end-to-end
   difference, per generated token.
4. The same per-token figures on a randomly initialised model with the real Qwen3-VL-2B
   architecture (dimensions of the public ``Qwen/Qwen3-VL-2B-Instruct`` config, no weights):
   decode time per token from generate(n) - generate(1), so the prefill cancels.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault('HF_HUB_OFFLINE', '1')
os.environ.setdefault('TOKENIZERS_PARALLELISM', 'false')

REAL_SAMPLES = REPO / 'test' / 'data' / 'orad3d_real' / 'refine_samples.jsonl'

# Qwen/Qwen3-VL-2B-Instruct as published (text backbone = Qwen3-1.7B; vision tower of the
# small Qwen3-VL models). Assumed from public configs; only the shapes matter here.
QWEN3_VL_2B_TEXT = dict(vocab_size=151_936, hidden_size=2048, intermediate_size=6144,
                        num_hidden_layers=28, num_attention_heads=16, num_key_value_heads=8,
                        head_dim=128, max_position_embeddings=262_144, tie_word_embeddings=True,
                        rope_parameters={'rope_type': 'default', 'rope_theta': 5_000_000.0,
                                         'mrope_section': [24, 20, 20],
                                         'mrope_interleaved': True})
QWEN3_VL_2B_VISION = dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16,
                          patch_size=16, spatial_merge_size=2, temporal_patch_size=2,
                          out_hidden_size=2048, num_position_embeddings=2304,
                          deepstack_visual_indexes=[5, 11, 17], hidden_act='gelu_pytorch_tanh')


def real_samples(limit: int, num_waypoints: int = 8):
    """(refined description, (N,3) waypoints) pairs from the real samples, or synthetic ones."""
    out = []
    if REAL_SAMPLES.is_file():
        for line in REAL_SAMPLES.read_text().splitlines():
            row = json.loads(line)
            points = np.asarray(row['gt_points'], dtype=float)
            # The paper's target: N points evenly spaced by index along the polyline.
            idx = np.linspace(0, len(points) - 1, num_waypoints).round().astype(int)
            out.append((row['refined_text'], points[idx]))
    rng = np.random.default_rng(0)
    while len(out) < limit:
        t = np.arange(1, num_waypoints + 1)
        points = np.stack([rng.normal(0, 0.3) * t ** 1.5, 2.5 * t, rng.normal(0, 0.05) * t], 1)
        out.append(('Drive straight on the dirt track, the ground stays flat.', points))
    return out[:limit]


def section_token_counts(tokenizer, samples) -> dict:
    from offroad_vla_planner.trajectory import TRAJECTORY_MARKER, format_trajectory

    def count(text):
        return len(tokenizer(text, add_special_tokens=False)['input_ids'])

    print('\n== 1. Tokens with the real Qwen3 tokenizer (8 waypoints) ==')
    rows = {}
    for decimals in (1, 2, 3):
        counts = [count(format_trajectory(p, decimals)) for _, p in samples]
        rows[decimals] = counts
        print(f'  trajectory at {decimals} decimals: mean {statistics.mean(counts):6.1f}  '
              f'min {min(counts):4d}  max {max(counts):4d} tokens')
    desc = [count(d) for d, _ in samples]
    print(f'  refined description ({len(desc)} real samples): mean '
          f'{statistics.mean(desc):.1f}  max {max(desc)} tokens')
    marker = count('\n' + TRAJECTORY_MARKER + '\n')
    reason = statistics.mean(desc) + marker + statistics.mean(rows[2]) + 1
    only = count(TRAJECTORY_MARKER + '\n') + statistics.mean(rows[2]) + 1
    print(f'  answer incl. EOS at 2 decimals: reason {reason:.1f}, trajectory_only {only:.1f} '
          f'tokens -> {reason / only:.2f}x fewer in trajectory_only')
    return {'reason': reason, 'trajectory_only': only}


class ForceTarget:
    """Teacher forcing inside generate: row i emits targets[i] then EOS (runs after ours)."""

    def __init__(self, targets: Sequence[Sequence[int]], eos: int, start: int):
        self.targets = [list(t) + [eos] for t in targets]
        self.start = start

    def __call__(self, input_ids, scores):
        step = input_ids.shape[1] - self.start
        low = float('-inf')
        for row, target in enumerate(self.targets):
            token = target[min(step, len(target) - 1)]
            keep = scores[row, token].clone()
            scores[row].fill_(low)
            scores[row, token] = keep if bool(keep > low) else 0.0
        return scores


class Timed:
    """Wraps a logits processor and sums the wall time spent in it."""

    def __init__(self, inner, device):
        self.inner = inner
        self.seconds = 0.0
        self.calls = 0
        self.per_call: List[float] = []
        self.cuda = str(device).startswith('cuda')

    def __call__(self, input_ids, scores):
        import torch

        if self.cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = self.inner(input_ids, scores)
        if self.cuda:
            torch.cuda.synchronize()
        self.calls += 1
        self.per_call.append(time.perf_counter() - t0)
        self.seconds += self.per_call[-1]
        return out


class StepClock:
    """Last processor of the list: stamps each decoding step, so per-token time is robust."""

    def __init__(self, device):
        self.stamps: List[float] = []
        self.cuda = str(device).startswith('cuda')

    def __call__(self, input_ids, scores):
        if self.cuda:
            import torch

            torch.cuda.synchronize()
        self.stamps.append(time.perf_counter())
        return scores

    def step_seconds(self) -> List[float]:
        return [b - a for a, b in zip(self.stamps, self.stamps[1:])]


def generate_forced(model, inputs, target_ids, eos, grammar=None, mode='reason',
                    max_new_tokens=None, device='cpu', clock=False):
    """One forced generate.

    Returns (new token ids, total seconds, median seconds per call inside the grammar
    processor, per-step seconds between consecutive decoding steps (empty unless ``clock``)).
    """
    import torch

    from offroad_vla_planner.decoding import TrajectoryLogitsProcessor

    start = inputs['input_ids'].shape[1]
    processors = []
    timed = None
    budget = max_new_tokens or len(target_ids) + 1
    if grammar is not None:
        # A budget this large never triggers the processor's marker forcing mid-target.
        timed = Timed(TrajectoryLogitsProcessor(
            grammar, mode=mode,
            max_new_tokens=budget + grammar.max_trajectory_tokens + 32), device)
        processors.append(timed)
    processors.append(ForceTarget([target_ids], eos, start))
    stepper = StepClock(device) if clock else None
    if stepper is not None:
        processors.append(stepper)
    if str(device).startswith('cuda'):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    with torch.inference_mode():
        out = model.generate(**inputs, max_new_tokens=budget, do_sample=False,
                             logits_processor=processors, pad_token_id=eos)
    if str(device).startswith('cuda'):
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    steps = stepper.step_seconds() if stepper is not None else []
    inside = statistics.median(timed.per_call) if timed and timed.per_call else 0.0
    return out[0, start:].tolist(), seconds, inside, steps


def prepare(processor, mode, image, device, dtype, num_waypoints=8, decimals=2):
    from offroad_vla_planner.model_io import render_prompt
    from offroad_vla_planner.prompting import prompt_messages

    text = render_prompt(processor, prompt_messages(mode, num_waypoints, 0.5, decimals))
    inputs = processor(text=[text], images=[image], return_tensors='pt').to(device)
    inputs['pixel_values'] = inputs['pixel_values'].to(dtype)
    return inputs


def section_tiny(model_dir, samples, device, dtype_name, repeats) -> None:
    from offroad_vla_planner.decoding import GrammarConfig, grammar_for
    from offroad_vla_planner.model_io import load_model, load_processor, resolve_dtype
    from offroad_vla_planner.trajectory import format_completion, parse_trajectory

    processor = load_processor(model_dir)
    model = load_model(model_dir, dtype=dtype_name, device=device)
    dtype = resolve_dtype(dtype_name, device)
    tokenizer = processor.tokenizer
    eos = tokenizer.eos_token_id
    grammar = grammar_for(tokenizer, GrammarConfig(8, 2))
    image = np.random.default_rng(0).integers(0, 256, (144, 256, 3), dtype=np.uint8)
    inputs = {m: prepare(processor, m, image, device, dtype)
              for m in ('reason', 'trajectory_only')}
    runs = (('unconstrained, paper format', 'reason', False),
            ('constrained, reason', 'reason', True),
            ('constrained, trajectory_only', 'trajectory_only', True))
    print(f'\n== 2. Seconds per plan, tiny Qwen3-VL ({device}, {dtype}), teacher-forced to '
          f'{len(samples)} real answers ==')
    print(f'  {"":32s} {"tokens/plan":>11s} {"s/plan":>8s} {"ms/token":>9s} '
          f'{"in grammar ms/call":>18s} {"parsed":>7s}')
    # Interleaved (sample, repeat, mode) so that load changes on a shared machine hit every
    # mode alike; the best of the repeats counts per sample and mode.
    best = {}
    for index, (description, points) in enumerate(samples):
        targets = {mode: tokenizer(format_completion(description if mode == 'reason' else '',
                                                     points, 2),
                                   add_special_tokens=False)['input_ids']
                   for mode in ('reason', 'trajectory_only')}
        for _ in range(repeats):
            for label, mode, constrained in runs:
                run = generate_forced(model, inputs[mode], targets[mode], eos,
                                      grammar if constrained else None, mode, device=device,
                                      clock=True)
                key = (label, index)
                if key not in best or run[1] < best[key][1]:
                    best[key] = run
    results = {}
    for label, mode, constrained in runs:
        tokens, seconds, inside, steps, parsed = [], [], [], [], 0
        for index in range(len(samples)):
            ids, secs, in_grammar, step_s = best[(label, index)]
            tokens.append(len(ids))
            seconds.append(secs)
            inside.append(in_grammar)
            steps.append(statistics.median(step_s))
            try:
                parse_trajectory(tokenizer.decode(ids, skip_special_tokens=True), 8)
                parsed += 1
            except ValueError:
                pass
        per_token = statistics.median(steps)
        results[label] = (statistics.mean(tokens), statistics.mean(seconds), per_token)
        print(f'  {label:32s} {statistics.mean(tokens):11.1f} {statistics.mean(seconds):8.3f} '
              f'{1e3 * per_token:9.2f} {1e3 * statistics.mean(inside):18.3f} '
              f'{parsed:4d}/{len(samples)}')
    free = results['unconstrained, paper format']
    cons = results['constrained, reason']
    only = results['constrained, trajectory_only']
    print('  (ms/token: median time between decoding steps; same tokens in every row)')
    print(f'  constrained vs unconstrained per token: {100 * (cons[2] / free[2] - 1):+.1f} % '
          f'(per plan: {100 * (cons[1] / free[1] - 1):+.1f} %)')
    print(f'  trajectory_only vs constrained reason: {cons[0] / only[0]:.2f}x fewer tokens, '
          f'{cons[1] / only[1]:.2f}x faster per plan')


def section_processor_alone(tokenizer, samples, device) -> None:
    """The constrained processor by itself on real-size (151,936-wide) logits, per step."""
    import torch

    from offroad_vla_planner.decoding import (GrammarConfig, TrajectoryLogitsProcessor,
                                              grammar_for)
    from offroad_vla_planner.trajectory import format_completion

    t0 = time.perf_counter()
    grammar = grammar_for(tokenizer, GrammarConfig(8, 2))
    # grammar_for caches; a fresh one shows the one-off build cost.
    fresh = type(grammar)(tokenizer, GrammarConfig(8, 3))
    build = time.perf_counter() - t0
    print(f'\n== 3. Constrained processor alone ({device}, logits 151,936 wide) ==')
    print(f'  grammar tables: {fresh.chars.num_states} DFA states, built in {build:.2f} s '
          f'(once per tokenizer; vocabulary decoded once)')
    description, points = samples[0]
    target = tokenizer(format_completion(description, points, 2),
                       add_special_tokens=False)['input_ids']
    for batch in (1, 8):
        processor = TrajectoryLogitsProcessor(grammar, 'reason', 10_000)
        ids = torch.zeros((batch, 4), dtype=torch.long, device=device)
        base = torch.randn((batch, 151_936), device=device)
        times = {'description': [], 'trajectory': []}
        for token in target:
            scores = base.clone()
            if str(device).startswith('cuda'):
                torch.cuda.synchronize()
            t1 = time.perf_counter()
            processor(ids, scores)
            if str(device).startswith('cuda'):
                torch.cuda.synchronize()
            phase = ('trajectory' if grammar.is_grammar(processor.states()[0])
                     else 'description')
            times[phase].append(time.perf_counter() - t1)
            ids = torch.cat([ids, torch.full((batch, 1), token, device=device)], dim=1)
        print(f'  batch {batch}: ' + ', '.join(
            f'{phase} {1e6 * statistics.median(v):.0f} us/step (median of {len(v)})'
            for phase, v in times.items() if v))


def cpu_supports_bf16() -> bool:
    try:
        flags = Path('/proc/cpuinfo').read_text()
    except OSError:
        return False
    return 'avx512_bf16' in flags or 'amx_bf16' in flags


def section_2b(tokenizer_dir, device, dtype_name, tokens, repeats) -> None:
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from offroad_vla_planner.decoding import GrammarConfig, grammar_for
    from offroad_vla_planner.model_io import load_processor, resolve_dtype
    from offroad_vla_planner.trajectory import format_completion

    if dtype_name == 'auto':
        dtype = (torch.bfloat16 if str(device).startswith('cuda') or cpu_supports_bf16()
                 else torch.float32)
    else:
        dtype = resolve_dtype(dtype_name, device)
    processor = load_processor(tokenizer_dir)
    tokenizer = processor.tokenizer
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in
           ('<|image_pad|>', '<|video_pad|>', '<|vision_start|>', '<|vision_end|>')}
    config = Qwen3VLConfig(
        text_config={**QWEN3_VL_2B_TEXT, 'eos_token_id': tokenizer.eos_token_id,
                     'pad_token_id': tokenizer.pad_token_id},
        vision_config=QWEN3_VL_2B_VISION, image_token_id=ids['<|image_pad|>'],
        video_token_id=ids['<|video_pad|>'], vision_start_token_id=ids['<|vision_start|>'],
        vision_end_token_id=ids['<|vision_end|>'], tie_word_embeddings=True)
    from transformers.initialization import no_init_weights

    t0 = time.perf_counter()
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        # Skip the library's (slow) initialisers and draw the random weights directly.
        with torch.device(device), no_init_weights():
            model = Qwen3VLForConditionalGeneration(config).eval()
    finally:
        torch.set_default_dtype(previous)
    gen = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if param.ndim >= 2:
                param.normal_(0.0, 0.02, generator=gen)
            elif 'norm' in name:
                param.fill_(1.0)
            else:
                param.zero_()
    model.tie_weights()
    params = sum(p.numel() for p in model.parameters())
    print(f'\n== 4. Random Qwen3-VL-2B architecture ({params / 1e9:.2f} B parameters, {device}, '
          f'{dtype}; built in {time.perf_counter() - t0:.0f} s) ==')
    eos = tokenizer.eos_token_id
    grammar = grammar_for(tokenizer, GrammarConfig(8, 2))
    image = np.random.default_rng(1).integers(0, 256, (128, 224, 3), dtype=np.uint8)
    inputs = prepare(processor, 'trajectory_only', image, device, dtype)
    _, points = real_samples(1)[0]
    target = tokenizer(format_completion('', points, 2), add_special_tokens=False)['input_ids']
    target = target[:tokens]
    n = len(target)

    generate_forced(model, inputs, target[:2], eos, None, max_new_tokens=2, device=device)
    best = {}
    for _ in range(repeats):
        # Alternating, so that both see the same machine load.
        for constrained in (False, True):
            run = generate_forced(model, inputs, target, eos, grammar if constrained else None,
                                  'trajectory_only', max_new_tokens=n, device=device,
                                  clock=True)
            step = statistics.median(run[3])
            if constrained not in best or step < best[constrained][0]:
                best[constrained] = (step, run[2], run[1])
    free_step, _, free_total = best[False]
    cons_step, inside, cons_total = best[True]
    print(f'  prompt {inputs["input_ids"].shape[1]} tokens; {n} forced trajectory tokens; '
          f'per token = median time between decoding steps (best of {repeats})')
    print(f'  unconstrained: {1e3 * free_step:9.2f} ms/token   generate {free_total:.2f} s')
    print(f'  constrained:   {1e3 * cons_step:9.2f} ms/token   generate {cons_total:.2f} s   '
          f'(inside the processor {1e3 * inside:.3f} ms/token = '
          f'{100 * inside / free_step:.2f} % of a token)')
    print(f'  constrained overhead per token: {100 * (cons_step / free_step - 1):+.2f} % '
          f'(whole generate: {100 * (cons_total / free_total - 1):+.2f} %; target < 5 %)')


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--model', default=None,
                        help='tiny model folder (default: build one with the real tokenizer)')
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--dtype', default='auto',
                        help="'auto', 'bfloat16', 'float16' or 'float32'")
    parser.add_argument('--samples', type=int, default=8, help='real answers to force')
    parser.add_argument('--repeats', type=int, default=3, help='best of N timings')
    parser.add_argument('--arch2b-tokens', type=int, default=12,
                        help='forced tokens on the 2B architecture (0 skips it)')
    args = parser.parse_args(argv)

    import torch

    from offroad_vla_planner.model_io import load_tokenizer
    from offroad_vla_training.tiny_model import build_tiny_model

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = args.model or str(build_tiny_model(Path(tmp) / 'tiny', seed=0))
        tokenizer = load_tokenizer(model_dir)
        samples = real_samples(max(args.samples, 1))
        print(f'bench_decode: torch {torch.__version__}, {torch.get_num_threads()} threads, '
              f'device {args.device}; real samples: {REAL_SAMPLES.is_file()}')
        section_token_counts(tokenizer, real_samples(20))
        section_tiny(model_dir, samples, args.device, args.dtype, args.repeats)
        section_processor_alone(tokenizer, samples, args.device)
        if args.arch2b_tokens > 1:
            section_2b(model_dir, args.device, args.dtype, args.arch2b_tokens, args.repeats)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
