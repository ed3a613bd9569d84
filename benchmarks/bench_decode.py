"""Plans per second side by side: today's step-by-step generate vs the jump-forward decode loop.

    .venv/bin/python benchmarks/bench_decode.py                # CPU: 1/28 layers, ~4 minutes
    .venv/bin/python benchmarks/bench_decode.py --device cuda  # GPU: the full 2B in bf16

One run, one model, one machine, every figure measured side by side (variants interleaved,
best of ``--repeats``):

1. Tokens (real Qwen3 tokenizer, real ORAD-3D answers, 8 waypoints) per mode and decimals,
   and the share the token grammar forces (marker, ``.`` after a leading ``0``, ``]``, EOS).
2. A random Qwen3-VL of the real 2B architecture (``Qwen/Qwen3-VL-2B-Instruct`` dimensions;
   bf16 on GPU; on CPU at reduced depth, ``--text-layers`` / ``--vision-depth``),
   teacher-forced to real answers (random weights write nothing of real length): per mode,
   vision / prefill / decode ms per plan, plans/s, decoder passes and the forced share, for
   ``today`` (``model.generate`` with the step-by-step logits processor) and the decode loop
   step by step, with jump-forward, with a static cache and with torch.compile over it
   (default on CUDA; ``--compile on`` on CPU), each as a decode-phase ratio to ``today``.
3. Batched evaluation (left-padded ``--batch`` images, trajectory_only): today's batched
   generate, the loop one plan at a time, the loop batched.
4. Constrained-decoding overhead per token: the loop with the grammar vs without any
   constraint on the very same tokens, and the time inside the constraint.
5. The compact format (one token per coordinate) on the same model, images and samples:
   tokens, passes and decode ms per plan against the text format's rows of section 2.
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
from typing import Dict, List, Optional, Sequence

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
MODES = ('trajectory_only', 'reason')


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


def answer_ids(tokenizer, mode: str, description: str, points, decimals: int = 2,
               bins=None) -> List[int]:
    """The answer as training tokenizes it (one string), end of sequence excluded; ``bins``:
    in the compact format."""
    from offroad_vla_planner.trajectory import format_completion

    text = format_completion(description if mode == 'reason' else '', points, decimals,
                             bins=bins)
    return tokenizer(text, add_special_tokens=False)['input_ids']


def forced_count(grammar, mode: str, ids: Sequence[int]) -> int:
    """Tokens of this answer (+ EOS) the grammar forces: no decoder pass of their own."""
    state = grammar.reason_start if mode == 'reason' else grammar.marker_start
    forced = 0
    for token_id in list(ids) + [grammar.eos_token_id]:
        allowed = grammar.allowed(state)
        forced += int(allowed is not None and len(allowed) == 1)
        state = grammar.advance(state, token_id)
    return forced


def section_tokens(tokenizer, samples) -> dict:
    from offroad_vla_planner.char_grammar import GrammarConfig
    from offroad_vla_planner.decoding import TrajectoryGrammar

    print('\n== 1. Answer tokens with the real Qwen3 tokenizer (8 waypoints, real samples) ==')
    print(f'  {"":28s} {"tokens":>8s} {"forced":>8s} {"share":>7s} {"passes":>8s}')
    out = {}
    for decimals in (1, 2, 3):
        grammar = TrajectoryGrammar(tokenizer, GrammarConfig(8, decimals))
        for mode in MODES:
            tokens, forced = [], []
            for description, points in samples:
                ids = answer_ids(tokenizer, mode, description, points, decimals)
                tokens.append(len(ids) + 1)
                forced.append(forced_count(grammar, mode, ids))
            mean_t, mean_f = statistics.mean(tokens), statistics.mean(forced)
            out[(mode, decimals)] = (mean_t, mean_f)
            print(f'  {mode + f", {decimals} decimals":28s} {mean_t:8.1f} {mean_f:8.1f} '
                  f'{100 * mean_f / mean_t:6.1f}% {mean_t - mean_f:8.1f}')
    print('  (tokens incl. end of sequence; passes = decoder forward passes with jump-forward, '
          'prefill included; step by step it is one per token)')
    return out


def cpu_supports_bf16() -> bool:
    try:
        flags = Path('/proc/cpuinfo').read_text()
    except OSError:
        return False
    return 'avx512_bf16' in flags or 'amx_bf16' in flags


def build_2b(tokenizer, device: str, dtype, text_layers: int, vision_depth: int):
    """The Qwen3-VL-2B architecture with random weights (``text_layers`` / ``vision_depth``
    of 28 / 24 layers)."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.initialization import no_init_weights

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in
           ('<|image_pad|>', '<|video_pad|>', '<|vision_start|>', '<|vision_end|>')}
    deepstack = sorted({min(vision_depth - 1, i * vision_depth // 24) for i in (5, 11, 17)})
    config = Qwen3VLConfig(
        text_config={**QWEN3_VL_2B_TEXT, 'num_hidden_layers': text_layers,
                     'eos_token_id': tokenizer.eos_token_id,
                     'pad_token_id': tokenizer.pad_token_id},
        vision_config={**QWEN3_VL_2B_VISION, 'depth': vision_depth,
                       'deepstack_visual_indexes': deepstack},
        image_token_id=ids['<|image_pad|>'], video_token_id=ids['<|video_pad|>'],
        vision_start_token_id=ids['<|vision_start|>'], vision_end_token_id=ids['<|vision_end|>'],
        tie_word_embeddings=True)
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
    model.generation_config.eos_token_id = [tokenizer.eos_token_id,
                                            tokenizer.convert_tokens_to_ids('<|endoftext|>')]
    model.generation_config.pad_token_id = tokenizer.pad_token_id
    return model


class ForceHook:
    """Teacher forcing inside the decode loop: row i writes targets[i] then EOS (the target's
    score is raised above every other, so any constraint that admits it picks it)."""

    def __init__(self, targets: Sequence[Sequence[int]], eos: int):
        self.targets = [list(t) + [eos] for t in targets]

    def __call__(self, generated, scores):
        import torch

        top = torch.finfo(scores.dtype).max
        for row, target in enumerate(self.targets):
            scores[row, target[min(len(generated[row]), len(target) - 1)]] = top
        return scores


class ForceTarget:
    """Teacher forcing inside ``generate``: row i emits targets[i] then EOS (after ours)."""

    def __init__(self, targets: Sequence[Sequence[int]], eos: int, start: int):
        self.hook = ForceHook(targets, eos)
        self.start = start

    def __call__(self, input_ids, scores):
        step = input_ids.shape[1] - self.start
        return self.hook([[0] * step] * input_ids.shape[0], scores)


# Wall time on a GPU; on a (shared) CPU the process's CPU time, single-threaded, so that time
# the process spends descheduled does not count against whichever variant was running.
CLOCK = time.perf_counter


class StepClock:
    """Last processor of ``generate``: stamps each choice (one per forward pass)."""

    def __init__(self, device):
        self.stamps: List[float] = []
        self.cuda = str(device).startswith('cuda')

    def __call__(self, input_ids, scores):
        if self.cuda:
            import torch

            torch.cuda.synchronize()
        self.stamps.append(CLOCK())
        return scores

    def step_seconds(self) -> List[float]:
        return [b - a for a, b in zip(self.stamps, self.stamps[1:])]


class TimedConstraint:
    """A constraint whose ``choose`` time is summed (its per-token work on the logits)."""

    def __init__(self, inner, device):
        self.inner = inner
        self.seconds = 0.0
        self.cuda = str(device).startswith('cuda')

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def choose(self, scores):
        import torch

        if self.cuda:
            torch.cuda.synchronize()
        t0 = CLOCK()
        out = self.inner.choose(scores)
        if self.cuda:
            torch.cuda.synchronize()
        self.seconds += CLOCK() - t0
        return out


class Bench:
    def __init__(self, model, processor, device):
        self.model = model
        self.processor = processor
        self.device = device
        self.decoders: Dict[object, object] = {}
        self.planners: Dict[str, object] = {}

    def planner(self, mode: str, bins=None):
        from offroad_vla_planner.policy import VlaPlanner

        key = (mode, bins)
        if key not in self.planners:
            self.planners[key] = VlaPlanner(
                self.model, processor=self.processor, mode=mode, num_waypoints=8, decimals=2,
                trajectory_format='text' if bins is None else 'compact', compact_bins=bins)
        return self.planners[key]

    def inputs(self, mode, images, bins=None):
        planner = self.planner(mode, bins)
        inputs = planner.model_inputs(images).to(self.device)
        inputs['pixel_values'] = inputs['pixel_values'].to(self.model.dtype)
        return inputs

    def loop(self, mode, images, targets, options, constrained=True, bins=None) -> dict:
        from offroad_vla_planner.generation import Decoder, FreeConstraint

        planner = self.planner(mode, bins)
        decoder = self.decoders.get(options)
        if decoder is None:
            decoder = self.decoders[options] = Decoder(self.model, options, clock=CLOCK)
        inner = (planner.constraint(len(images)) if constrained
                 else FreeConstraint(len(images)))
        constraint = TimedConstraint(inner, self.device)
        eos = planner.tokenizer.eos_token_id
        result = decoder.generate(self.inputs(mode, images, bins), constraint,
                                  planner.max_new_tokens, planner.eos_token_ids(),
                                  planner.tokenizer.pad_token_id,
                                  hooks=[ForceHook(targets, eos)])
        for row, target in zip(result.tokens, targets):
            assert row == list(target) + [eos], 'teacher forcing failed'
        t = result.timings
        steps = result.step_seconds
        step = statistics.median(steps) if steps else 0.0
        return dict(vision=t['vision_s'], prefill=t['prefill_s'], wall=t['decode_s'],
                    step=step, decode=step * len(steps), passes=result.forward_passes,
                    forced=sum(result.forced_tokens), tokens=sum(len(r) for r in result.tokens),
                    inside=constraint.seconds, rows=len(images))

    def today(self, mode, images, targets, max_new_tokens=None) -> dict:
        """model.generate + the step-by-step logits processor (what plan_batch did before)."""
        import torch

        planner = self.planner(mode)
        inputs = self.inputs(mode, images)
        eos = planner.tokenizer.eos_token_id
        start = inputs['input_ids'].shape[1]
        clock = StepClock(self.device)
        processors = [planner._logits_processor(), ForceTarget(targets, eos, start), clock]
        sync = torch.cuda.synchronize if str(self.device).startswith('cuda') else (lambda: None)
        sync()
        t0 = CLOCK()
        with torch.inference_mode():
            out = self.model.generate(**inputs, max_new_tokens=max_new_tokens or max(
                len(t) for t in targets) + 1, do_sample=False, logits_processor=processors,
                pad_token_id=planner.tokenizer.pad_token_id)
        sync()
        seconds = CLOCK() - t0
        new = out[:, start:].tolist()
        if max_new_tokens is None:
            for row, target in zip(new, targets):
                assert row[:len(target) + 1] == list(target) + [eos], 'teacher forcing failed'
        steps = clock.step_seconds()
        step = statistics.median(steps) if steps else 0.0
        return dict(generate=seconds, tokens=sum(len(t) + 1 for t in targets),
                    passes=max(len(t) for t in targets) + 1, rows=len(images), step=step,
                    decode=step * len(steps))


def best(runs: List[dict], key: str) -> dict:
    return min(runs, key=lambda r: r[key])


def section_modes(bench, tokenizer, samples, images, variants, repeats) -> dict:
    results = {}
    for mode in MODES:
        targets = [answer_ids(tokenizer, mode, d, p) for d, p in samples]
        runs: Dict[str, List[List[dict]]] = {name: [[] for _ in samples] for name, _ in variants}
        runs['today'] = [[] for _ in samples]
        runs['today prefill'] = [[] for _ in samples]
        for repeat in range(repeats):
            # Every other repeat in reverse order, so a load that drifts during the run
            # favours no variant.
            order = [('today', None)] + list(variants)
            for index, (image, target) in enumerate(zip(images, targets)):
                for name, options in (order if repeat % 2 == 0 else order[::-1]):
                    if options is None:
                        runs['today'][index].append(bench.today(mode, [image], [target]))
                        runs['today prefill'][index].append(
                            bench.today(mode, [image], [target], max_new_tokens=1))
                    else:
                        runs[name][index].append(bench.loop(mode, [image], [target], options))
        rows = {}
        n = len(samples)

        def mean(items, key):
            return sum(r[key] for r in items) / n

        today = [best(r, 'decode') for r in runs['today']]
        first = [best(r, 'generate') for r in runs['today prefill']]
        rows['today'] = dict(tokens=mean(today, 'tokens'), passes=mean(today, 'passes'),
                             forced=0.0, vision=None, prefill=mean(first, 'generate'),
                             step=mean(today, 'step'), decode=mean(today, 'decode'),
                             wall=mean(today, 'generate') - mean(first, 'generate'))
        for name, _ in variants:
            got = [best(r, 'decode') for r in runs[name]]
            if mode == 'trajectory_only' and name == 'loop, step by step':
                results['stepped'] = got[0]
            rows[name] = {key: mean(got, key) for key in
                          ('tokens', 'passes', 'forced', 'vision', 'prefill', 'step', 'decode',
                           'wall')}
        for row in rows.values():
            row['total'] = (row['vision'] or 0.0) + row['prefill'] + row['decode']
        results[mode] = rows
        print(f'\n  -- {mode} (teacher-forced to {n} real answer(s)) --')
        print(f'  {"":37s} {"tokens":>6s} {"passes":>6s} {"forced":>6s} {"vision":>7s} '
              f'{"prefill":>7s} {"ms/pass":>7s} {"decode":>8s} {"(wall)":>8s} {"plans/s":>7s} '
              f'{"decode x":>8s}')
        base = rows['today']['decode']
        for name, row in rows.items():
            vision = '   (in)' if row['vision'] is None else f'{1e3 * row["vision"]:7.0f}'
            label = ('today: generate + step processor' if name == 'today' else name)
            print(f'  {label:37s} {row["tokens"]:6.1f} {row["passes"]:6.1f} '
                  f'{100 * row["forced"] / row["tokens"]:5.1f}% {vision} '
                  f'{1e3 * row["prefill"]:7.0f} {1e3 * row["step"]:7.1f} '
                  f'{1e3 * row["decode"]:8.0f} {1e3 * row["wall"]:8.0f} '
                  f'{1 / row["total"]:7.3f} {base / row["decode"]:7.2f}x')
    print('  (ms per plan. decode = decode passes x the median ms per pass, robust to load on '
          'a shared machine; (wall) = as timed. today\'s prefill = a one-token generate, '
          'vision included. plans/s from vision + prefill + decode; decode x = today\'s '
          'decode / this row\'s)')
    return results


def section_batched(bench, tokenizer, samples, batch, options, repeats) -> dict:
    mode = 'trajectory_only'
    rng = np.random.default_rng(7)
    sizes = ((256, 256), (192, 320), (224, 288), (240, 272))
    images = [rng.integers(0, 256, (*sizes[i % 4], 3), dtype=np.uint8) for i in range(batch)]
    targets = [answer_ids(tokenizer, mode, *samples[i % len(samples)]) for i in range(batch)]
    runs = {'today, batched generate': [], 'loop, one plan at a time': [],
            'loop, batched': []}

    def plan_seconds(r):
        return r['vision'] + r['prefill'] + r['decode']

    for _ in range(repeats):
        first = bench.today(mode, images, targets, max_new_tokens=1)['generate']
        runs['today, batched generate'].append(first + bench.today(mode, images,
                                                                   targets)['decode'])
        runs['loop, one plan at a time'].append(sum(
            plan_seconds(bench.loop(mode, [img], [t], options))
            for img, t in zip(images, targets)))
        runs['loop, batched'].append(plan_seconds(bench.loop(mode, images, targets, options)))
    out = {name: batch / min(v) for name, v in runs.items()}
    print(f'\n== 3. Batched evaluation throughput ({batch} images, left-padded, {mode}, '
          f'loop = {options_label(options)}) ==')
    base = out['today, batched generate']
    for name, rate in out.items():
        print(f'  {name:30s} {rate:8.3f} plans/s   {rate / base:5.2f}x')
    print('  (decode timed as passes x median ms per pass, as in section 2)')
    return out


def section_overhead(bench, tokenizer, samples, images, repeats, stepped: dict) -> dict:
    """``stepped``: the grammar-constrained step-by-step trajectory_only row of section 2."""
    from offroad_vla_planner.generation import DecodeOptions

    mode = 'trajectory_only'
    target = answer_ids(tokenizer, mode, *samples[0])
    free = best([bench.loop(mode, images[:1], [target], DecodeOptions(jump_forward=False),
                            constrained=False) for _ in range(repeats)], 'decode')
    cons = stepped
    per_free, per_cons = free['step'], cons['step']
    inside = cons['inside'] / cons['passes']
    print('\n== 4. Constrained-decoding overhead per token (loop step by step, same tokens) ==')
    print(f'  no constraint:   {1e3 * per_free:9.2f} ms/token (median pass)')
    print(f'  token grammar:   {1e3 * per_cons:9.2f} ms/token   (inside the constraint '
          f'{1e3 * inside:.3f} ms/token = {100 * inside / per_free:.2f} % of a token)')
    print(f'  overhead per token: {100 * (per_cons / per_free - 1):+.2f} % end to end, '
          f'{100 * inside / per_free:.2f} % measured inside (target < 5 %)')
    return dict(free_ms=1e3 * per_free, grammar_ms=1e3 * per_cons, inside_ms=1e3 * inside)


# The compact format of section 5: the demo's 256 bins per axis over ranges that hold the
# ORAD-3D futures of the real samples (one token per coordinate).
def compact_bins():
    from offroad_vla_planner.compact import CompactBins

    return CompactBins(count=256, ranges=((-12.0, 12.0), (-1.0, 31.0), (-4.0, 4.0)))


def section_compact(bench, tokenizer, samples, images, repeats, text_rows) -> dict:
    """The compact format against the text format: same model, images and samples; run last,
    since its tokens are added to the tokenizer (and rows to the output layer)."""
    from offroad_vla_planner.generation import DecodeOptions

    bins = compact_bins()
    variants = [('compact, step by step', DecodeOptions(jump_forward=False)),
                ('compact, jump-forward', DecodeOptions(jump_forward=True))]
    bench.planner('trajectory_only', bins)  # adds the tokens before they are tokenized
    print('\n== 5. Compact trajectory format (one token per coordinate, 256 bins per axis) vs '
          'text (2 decimals) ==')
    print(f'  {"":40s} {"tokens":>6s} {"passes":>6s} {"prefill":>7s} {"ms/pass":>7s} '
          f'{"decode":>8s} {"vs text today":>13s} {"vs text jump":>12s}')
    out = {}
    for mode in MODES:
        targets = [answer_ids(tokenizer, mode, d, p, bins=bins) for d, p in samples]
        rows = {}
        for name, options in variants:
            got = [best([bench.loop(mode, [image], [target], options, bins=bins)
                         for _ in range(repeats)], 'decode')
                   for image, target in zip(images, targets)]
            rows[name] = {key: sum(r[key] for r in got) / len(got)
                          for key in ('tokens', 'passes', 'prefill', 'step', 'decode')}
        today = text_rows[mode]['today']['decode']
        jump = text_rows[mode]['loop, jump-forward']['decode']
        for name, row in rows.items():
            print(f'  {mode + ", " + name:40s} {row["tokens"]:6.1f} {row["passes"]:6.1f} '
                  f'{1e3 * row["prefill"]:7.0f} {1e3 * row["step"]:7.1f} '
                  f'{1e3 * row["decode"]:8.0f} {today / row["decode"]:12.2f}x '
                  f'{jump / row["decode"]:11.2f}x')
            row['vs_text_today'] = today / row['decode']
            row['vs_text_jump_forward'] = jump / row['decode']
        out[mode] = rows
    print('  (ms per plan, timed as in section 2; "vs text": the text format\'s decode ms per '
          'plan of section 2 (today\'s generate, and the jump-forward loop) / this row\'s)')
    return out


def options_label(options) -> str:
    parts = ['jump-forward' if options.jump_forward else 'step by step']
    if options.compile:
        parts.append('static + compile')
    elif options.static_cache:
        parts.append('static cache')
    return ', '.join(parts)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--dtype', default='auto', help="'auto', 'bfloat16' or 'float32'")
    parser.add_argument('--text-layers', type=int, default=None,
                        help='decoder layers of 28 (default: 28 on CUDA, 1 on CPU)')
    parser.add_argument('--vision-depth', type=int, default=None,
                        help='vision blocks of 24 (default: 24 on CUDA, 2 on CPU)')
    parser.add_argument('--samples', type=int, default=None,
                        help='real answers per mode (default: 2 on CUDA, 1 on CPU)')
    parser.add_argument('--repeats', type=int, default=1,
                        help='best of N timings (every other repeat in reverse order)')
    parser.add_argument('--batch', type=int, default=None,
                        help='batched-evaluation images (default: 16 on CUDA, 2 on CPU)')
    parser.add_argument('--compile', default='auto', choices=('auto', 'on', 'off'),
                        help='add the torch.compile variant (auto: on CUDA only)')
    parser.add_argument('--threads', type=int, default=None,
                        help='CPU threads (default: 1 on CPU, timed in process CPU time)')
    parser.add_argument('--json', default=None, help='also write the figures here')
    args = parser.parse_args(argv)

    import torch

    global CLOCK

    from offroad_vla_planner.generation import DecodeOptions
    from offroad_vla_planner.model_io import load_processor
    from offroad_vla_training.training.tiny_model import build_tiny_model

    cuda = args.device.startswith('cuda')
    text_layers = args.text_layers or (28 if cuda else 1)
    vision_depth = args.vision_depth or (24 if cuda else 2)
    n_samples = args.samples or (2 if cuda else 1)
    batch = args.batch or (16 if cuda else 2)
    compile_on = args.compile == 'on' or (args.compile == 'auto' and cuda)
    if not cuda:
        torch.set_num_threads(args.threads or 1)
        if torch.get_num_threads() == 1:
            CLOCK = time.process_time
    if args.dtype == 'auto':
        dtype = torch.bfloat16 if cuda or cpu_supports_bf16() else torch.float32
    else:
        dtype = getattr(torch, args.dtype)
    torch.manual_seed(0)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        # The tiny model folder only lends its (real Qwen3) tokenizer and the 2B's image
        # processor settings (16 px patches, merge 2, 65,536-pixel budget).
        processor = load_processor(build_tiny_model(Path(tmp) / 'tiny', seed=0))
    tokenizer = processor.tokenizer
    print(f'bench_decode: torch {torch.__version__}, {torch.get_num_threads()} threads, device '
          f'{args.device}, {dtype}; real samples: {REAL_SAMPLES.is_file()}; timed in '
          f'{"process CPU time" if CLOCK is time.process_time else "wall time"}')
    figures = {'tokens': {f'{m}/{d}': v for (m, d), v in
                          section_tokens(tokenizer, real_samples(20)).items()}}

    t0 = time.perf_counter()
    model = build_2b(tokenizer, args.device, dtype, text_layers, vision_depth)
    params = sum(p.numel() for p in model.parameters())
    print(f'\n== 2. Random Qwen3-VL-2B architecture: {text_layers}/28 decoder layers, '
          f'{vision_depth}/24 vision blocks ({params / 1e9:.2f} B parameters, {args.device}, '
          f'{dtype}; built in {time.perf_counter() - t0:.0f} s) ==')
    bench = Bench(model, processor, args.device)
    samples = real_samples(n_samples)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in samples]
    variants = [('loop, step by step', DecodeOptions(jump_forward=False)),
                ('loop, jump-forward', DecodeOptions(jump_forward=True)),
                ('loop, jump-forward + static cache',
                 DecodeOptions(jump_forward=True, static_cache=True))]
    if compile_on:
        variants.append(('loop, jump-forward + static + compile',
                         DecodeOptions(jump_forward=True, static_cache=True, compile=True)))
    # Warm-up outside the timings: a few tokens per loop variant; whole plans of both modes
    # for the compiled one (every chunk width it will meet gets compiled here).
    short = answer_ids(tokenizer, 'trajectory_only', *samples[0])[:4]
    for _, options in variants:
        t0 = time.perf_counter()
        if options.compile:
            for mode in MODES:
                bench.loop(mode, images[:1], [answer_ids(tokenizer, mode, *samples[0])],
                           options)
            print(f'  torch.compile warm-up (both modes): {time.perf_counter() - t0:.0f} s')
        else:
            bench.loop('trajectory_only', images[:1], [short], options, constrained=False)
    bench.today('trajectory_only', images[:1], [short], max_new_tokens=2)
    figures['modes'] = section_modes(bench, tokenizer, samples, images, variants, args.repeats)
    batched_options = variants[-1][1]
    figures['batched'] = section_batched(bench, tokenizer, samples, batch, batched_options,
                                         args.repeats)
    figures['overhead'] = section_overhead(bench, tokenizer, samples, images, args.repeats,
                                           figures['modes'].pop('stepped'))
    figures['compact'] = section_compact(bench, tokenizer, samples, images, args.repeats,
                                         figures['modes'])
    print(f'\nbench_decode: {time.perf_counter() - t_start:.0f} s in all')
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1, default=str) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
