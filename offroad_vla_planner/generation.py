"""One KV-cached greedy decode loop for the planner, built for latency.

:class:`Decoder` runs a Qwen3-VL in four timed phases: the vision tower (``vision_s``), one
prefill pass over the prompt (``prefill_s``), then the decode loop (``decode_s``). Every step
constrains the logits of each row (a ``constraint.TrajectoryConstraint``, or
:class:`FreeConstraint` for unconstrained decoding), picks the greedy token, and appends after
it every token the grammar forces (jump-forward), so a row's forced tokens and the token before
them go through the model in ONE forward pass. Tokens forced before the first choice (the
marker of a ``trajectory_only`` answer, or after a teacher-forced description) are appended to
the prompt and run with the prefill. A step whose rows all end needs no pass at all: an answer
costs one decoder pass per token the model actually chooses.

A constraint (``choose``) picks each row's greedy token among what its state admits, looking
only at the scores of the few admissible tokens inside the trajectory. Batches are left-padded
as the processor returns them. Rows advance by different numbers of
tokens per pass; a shorter row's chunk is left-padded inside the pass (masked, its positions
kept), so the cache stays one rectangular tensor and the same loop serves one plan and a
batched evaluation alike. The result is token for token that of step-by-step constrained greedy
decoding (``jump_forward=False`` is that, through the same loop).

Switches of the same loop (:class:`DecodeOptions`): ``jump_forward``; ``static_cache``
(a preallocated ``transformers.StaticCache`` kept between calls of the same shape); ``compile``
(``torch.compile`` of the decode-step forward over the static cache; implies it; chunk widths
are padded to powers of two so only a few shapes are ever compiled; the prefill stays eager).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import torch

# A hook sees (tokens generated so far per row, scores (batch, vocab)) before the constraint
# chooses and returns the scores (e.g. teacher forcing in benchmarks).
Hook = Callable[[List[List[int]], torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class DecodeOptions:
    """How :class:`Decoder` runs (the output is the same whatever is chosen)."""

    jump_forward: bool = True
    static_cache: bool = False
    compile: bool = False
    # torch.compile mode; None: 'reduce-overhead' (CUDA graphs) on CUDA, 'default' elsewhere.
    compile_mode: Optional[str] = None

    @classmethod
    def from_value(cls, value) -> 'DecodeOptions':
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            return cls(**value)
        raise TypeError(f'decoding options must be DecodeOptions or a dict, got {value!r}')


@dataclass
class DecodeResult:
    """What one :meth:`Decoder.generate` call produced."""

    tokens: List[List[int]]          # per row: the answer's tokens, end of sequence included
    forward_passes: int              # decoder passes of the batch, prefill included
    forced_tokens: List[int]         # per row: tokens appended without a pass of their own
    timings: Dict[str, float] = field(default_factory=dict)  # vision_s, prefill_s, decode_s
    # Seconds between consecutive choices: one decode pass each (with the choosing around it).
    step_seconds: List[float] = field(default_factory=list)


class FreeConstraint:
    """No constraint: every token allowed, nothing forced (unconstrained decoding)."""

    def __init__(self, batch: int):
        self.batch = batch

    def max_forced_tokens(self) -> int:
        return 0

    def forced(self, row: int) -> List[int]:
        return []

    def advance(self, row: int, token_id: int) -> None:
        pass

    def done(self, row: int) -> bool:
        return False

    def choose(self, scores: torch.Tensor) -> List[int]:
        return scores.argmax(dim=-1).tolist()


def _core(model):
    """The Qwen3VLModel under a ForConditionalGeneration (peft wrapper or not)."""
    base = model.get_base_model() if hasattr(model, 'get_base_model') else model
    return base.model


def _bucket(width: int) -> int:
    return 1 << (width - 1).bit_length()


class Decoder:
    """The decode loop for one model (keep one per model: it holds the static cache and the
    compiled step)."""

    def __init__(self, model, options: Optional[DecodeOptions] = None,
                 clock: Callable[[], float] = time.perf_counter):
        self.model = model
        self.options = DecodeOptions.from_value(options)
        # What the timings are read from (a benchmark on a shared CPU may pass process_time).
        self.clock = clock
        self._static = None          # (key, StaticCache)
        self._compiled = None

    @property
    def static(self) -> bool:
        return self.options.static_cache or self.options.compile

    def _sync(self, device) -> None:
        if device.type == 'cuda':
            torch.cuda.synchronize(device)

    def _cache(self, batch: int, capacity: int, device, dtype):
        from transformers import DynamicCache, StaticCache

        config = self.model.config
        if not self.static:
            return DynamicCache(config=config), capacity
        # Capacity in steps of 256 so that calls of similar lengths reuse one cache (and the
        # compiled graphs over it).
        capacity = -(-capacity // 256) * 256
        key = (batch, capacity, str(device), dtype)
        if self._static is not None and self._static[0] == key:
            cache = self._static[1]
            cache.reset()
        else:
            cache = StaticCache(config=config, max_cache_len=capacity)
            self._static = (key, cache)
        return cache, capacity

    def _step(self):
        if not self.options.compile:
            return self.model
        if self._compiled is None:
            device = next(self.model.parameters()).device
            mode = self.options.compile_mode or (
                'reduce-overhead' if device.type == 'cuda' else 'default')
            self._compiled = torch.compile(self.model, mode=mode, dynamic=False)
        return self._compiled

    @torch.inference_mode()
    def generate(self, inputs, constraint, max_new_tokens: int, eos_token_ids: Sequence[int],
                 pad_token_id: int, hooks: Sequence[Hook] = ()) -> DecodeResult:
        """Greedy decoding of a processor batch (``input_ids``, ``attention_mask`` and, with
        images, ``pixel_values``, ``image_grid_thw``, ``mm_token_type_ids``) on the model's
        device, each row constrained by ``constraint``; at most ``max_new_tokens`` per row."""
        model = self.model
        core = _core(model)
        device = inputs['input_ids'].device
        eos = set(int(e) for e in eos_token_ids)
        jump = self.options.jump_forward
        ids = inputs['input_ids']
        mask = inputs['attention_mask']
        batch = ids.shape[0]
        timings: Dict[str, float] = {}

        self._sync(device)
        t0 = self.clock()
        mm_outputs = None
        if inputs.get('pixel_values') is not None:
            pixels = inputs['pixel_values'].to(core.visual.dtype)
            mm_outputs = {'image': core.get_image_features(
                pixels, inputs['image_grid_thw'], return_dict=True)}
        self._sync(device)
        t1 = self.clock()
        timings['vision_s'] = t1 - t0

        # Tokens forced before any choice ride along with the prompt.
        generated: List[List[int]] = [[] for _ in range(batch)]
        forced_count = [0] * batch
        done = [False] * batch
        prefix = []
        for row in range(batch):
            tokens = constraint.forced(row) if jump else []
            tokens = tokens[:max_new_tokens]
            for token_id in tokens:
                constraint.advance(row, token_id)
            generated[row].extend(tokens)
            forced_count[row] += len(tokens)
            if tokens and (tokens[-1] in eos or len(tokens) >= max_new_tokens):
                done[row] = True
                tokens = [t for t in tokens if t not in eos]
            prefix.append(tokens)
        mm_types = inputs.get('mm_token_type_ids')
        if any(prefix):
            ids, mask, mm_types = _append_left_padded(ids, mask, mm_types, prefix, pad_token_id)
        prompt_len = ids.shape[1]
        if mm_types is not None and inputs.get('image_grid_thw') is not None:
            position_ids, _ = core.get_rope_index(ids, mm_types, inputs['image_grid_thw'],
                                                  attention_mask=mask)
        else:
            position_ids = (mask.long().cumsum(-1) - 1).clamp(min=0)[None].expand(3, -1, -1)
        next_pos = (position_ids.amax(dim=(0, 2)) + 1).tolist()

        widest = max_new_tokens + batch * constraint.max_forced_tokens()
        capacity = prompt_len + (2 * widest if self.options.compile else widest) + 1
        cache, capacity = self._cache(batch, capacity, device, next(model.parameters()).dtype)
        full_mask = torch.zeros((batch, capacity), dtype=mask.dtype, device=device)
        full_mask[:, :prompt_len] = mask
        used = prompt_len
        out = model(input_ids=ids, attention_mask=full_mask if self.static else mask,
                    position_ids=position_ids, cache=cache, mm_encoder_outputs=mm_outputs,
                    use_cache=True, logits_to_keep=1)
        logits = out.logits[:, -1, :]
        passes = 1
        self._sync(device)
        t2 = self.clock()
        timings['prefill_s'] = t2 - t1

        step = self._step()
        stamps: List[float] = []
        while not all(done):
            # A compiled (CUDA graph) step owns its output: choose on a copy.
            scores = logits.to(torch.float32, copy=self.options.compile)
            for hook in hooks:
                scores = hook(generated, scores)
            choice = constraint.choose(scores)
            stamps.append(self.clock())
            chunks: List[List[int]] = []
            for row in range(batch):
                if done[row]:
                    chunks.append([])
                    continue
                token_id = int(choice[row])
                tokens = [token_id]
                constraint.advance(row, token_id)
                if jump and token_id not in eos:
                    extra = constraint.forced(row)
                    extra = extra[:max(0, max_new_tokens - len(generated[row]) - 1)]
                    for forced in extra:
                        constraint.advance(row, forced)
                    tokens += extra
                    forced_count[row] += len(extra)
                generated[row].extend(tokens)
                if tokens[-1] in eos or len(generated[row]) >= max_new_tokens:
                    done[row] = True
                    tokens = []      # nothing more to predict for this row
                chunks.append(tokens)
            width = max(len(c) for c in chunks)
            if all(done) or width == 0:
                break
            if self.options.compile:
                width = _bucket(width)
            if used + width > capacity:
                raise RuntimeError(f'decode cache of {capacity} slots is full')
            chunk_ids = torch.full((batch, width), pad_token_id, dtype=torch.long)
            chunk_mask = torch.zeros((batch, width), dtype=mask.dtype)
            chunk_pos = torch.zeros((batch, width), dtype=torch.long)
            for row, tokens in enumerate(chunks):
                n = len(tokens)
                start = next_pos[row]
                chunk_pos[row] = start
                if n:
                    chunk_ids[row, width - n:] = torch.tensor(tokens)
                    chunk_mask[row, width - n:] = 1
                    chunk_pos[row, width - n:] = torch.arange(start, start + n)
                    next_pos[row] = start + n
            full_mask[:, used:used + width] = chunk_mask.to(device)
            used += width
            out = step(input_ids=chunk_ids.to(device),
                       attention_mask=full_mask if self.static else full_mask[:, :used],
                       position_ids=chunk_pos.to(device)[None].expand(3, -1, -1), cache=cache,
                       use_cache=True, logits_to_keep=1)
            logits = out.logits[:, -1, :]
            passes += 1
        self._sync(device)
        timings['decode_s'] = self.clock() - t2
        return DecodeResult(tokens=generated, forward_passes=passes, forced_tokens=forced_count,
                            timings=timings,
                            step_seconds=[b - a for a, b in zip(stamps, stamps[1:])])


def _append_left_padded(ids, mask, mm_types, prefix: List[List[int]], pad_token_id: int):
    """Each row's real prompt tokens followed by its ``prefix`` tokens, left-padded again."""
    rows = []
    for row in range(ids.shape[0]):
        keep = mask[row].bool()
        extra = torch.tensor(prefix[row], dtype=ids.dtype, device=ids.device)
        types = None
        if mm_types is not None:
            types = torch.cat([mm_types[row][keep], torch.zeros(len(prefix[row]),
                                                                dtype=mm_types.dtype,
                                                                device=ids.device)])
        rows.append((torch.cat([ids[row][keep], extra]), types))
    length = max(len(r[0]) for r in rows)
    new_ids = torch.full((len(rows), length), pad_token_id, dtype=ids.dtype, device=ids.device)
    new_mask = torch.zeros((len(rows), length), dtype=mask.dtype, device=ids.device)
    new_types = (None if mm_types is None else
                 torch.zeros((len(rows), length), dtype=mm_types.dtype, device=ids.device))
    for row, (tokens, types) in enumerate(rows):
        new_ids[row, length - len(tokens):] = tokens
        new_mask[row, length - len(tokens):] = 1
        if types is not None:
            new_types[row, length - len(tokens):] = types
    return new_ids, new_mask, new_types
