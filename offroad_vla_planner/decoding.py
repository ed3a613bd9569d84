"""Constrained trajectory decoding: a ``transformers.LogitsProcessor`` over a character grammar.

The answer is ``<description>\\n<trajectory>\\n[x,y,z],...,[x,y,z]`` (DESIGN.md section 3). While
the description is written every ordinary token is allowed; ``<trajectory>`` is plain text in our
format, so it is detected as a string however the tokenizer splits it (``<`` ``trajectory``
``>\\n`` with the Qwen vocabulary). From the marker on, only tokens whose text keeps the output
inside this grammar are admitted::

    [ws] "[" num "," num "," num "]" ( "," "[" num "," num "," num "]" ){N-1}  then EOS
    num = ["-"] int ["." digit{decimals}]     int = "0" | [1-9] digit{0..int_digits-1}

so every finished answer has exactly N triplets with the configured decimals and
``|value| < 10 ** int_digits``. Any vocabulary token whose text fits at that point is allowed
(multi-character tokens such as ``],[`` or ``[-`` included), and nothing depends on hard-coded
ids: the tables are built from the tokenizer's own vocabulary, each id decoded to its text once.

Speed: the grammar is a small DFA over characters. For every DFA state the admissible token ids
(and the state each one leads to) are precomputed once per tokenizer and configuration, so a
decoding step costs a dictionary lookup per row and a masked copy of the logits (no per-step
vocabulary scan). In ``reason`` mode the description phase only masks special tokens (an end of
sequence before the trajectory would leave the plan empty) and marker completions the grammar
could not continue; when the remaining token budget only just covers the longest possible
trajectory, the marker is forced, so a plan always parses whatever the model does.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from transformers import LogitsProcessor

from offroad_vla_planner.trajectory import (DEFAULT_DECIMALS, DEFAULT_NUM_WAYPOINTS,
                                            TRAJECTORY_MARKER)

DIGITS = '0123456789'
WHITESPACE = ' \n'
_REJECT = -1


@dataclass(frozen=True)
class GrammarConfig:
    """What the trajectory must look like."""

    num_waypoints: int = DEFAULT_NUM_WAYPOINTS
    decimals: int = DEFAULT_DECIMALS
    # At most this many integer digits: values stay below 10 ** int_digits in magnitude.
    int_digits: int = 2
    allow_negative: bool = True

    def __post_init__(self):
        if self.num_waypoints < 1:
            raise ValueError(f'num_waypoints must be >= 1, got {self.num_waypoints}')
        if not 0 <= self.decimals <= 6:
            raise ValueError(f'decimals must be in 0..6, got {self.decimals}')
        if not 1 <= self.int_digits <= 6:
            raise ValueError(f'int_digits must be in 1..6, got {self.int_digits}')

    @property
    def max_abs(self) -> float:
        return float(10 ** self.int_digits)

    def max_number_chars(self) -> int:
        return int(self.allow_negative) + self.int_digits + (
            1 + self.decimals if self.decimals else 0)

    def max_trajectory_chars(self) -> int:
        """Longest text the grammar admits after the marker (one leading whitespace incl.)."""
        point = 3 * self.max_number_chars() + 4  # '[', two commas, ']'
        return 1 + self.num_waypoints * point + (self.num_waypoints - 1)


class CharGrammar:
    """The trajectory DFA over characters; states are small ints, ``done`` accepts only EOS."""

    def __init__(self, config: GrammarConfig):
        self.config = config
        self._ids: Dict[tuple, int] = {}
        self._keys: List[tuple] = []
        self.start = self._id(('pre', 0))
        self.done = self._id(('done',))
        self._table: Dict[Tuple[int, str], int] = {}

    def _id(self, key: tuple) -> int:
        if key not in self._ids:
            self._ids[key] = len(self._keys)
            self._keys.append(key)
        return self._ids[key]

    @property
    def num_states(self) -> int:
        return len(self._keys)

    def step(self, state: int, char: str) -> int:
        """Next state after ``char``, or -1 when the character breaks the grammar."""
        cached = self._table.get((state, char))
        if cached is None:
            key = self._next(self._keys[state], char)
            cached = _REJECT if key is None else self._id(key)
            self._table[(state, char)] = cached
        return cached

    def run(self, state: int, text: str) -> int:
        for char in text:
            state = self.step(state, char)
            if state == _REJECT:
                return _REJECT
        return state

    def _next(self, key: tuple, ch: str) -> Optional[tuple]:
        cfg = self.config
        kind = key[0]
        if kind == 'pre':
            if ch == '[':
                return ('num', 0, 0, 'start')
            if ch in WHITESPACE and key[1] == 0:
                return ('pre', 1)
            return None
        if kind == 'open':
            return ('num', key[1], 0, 'start') if ch == '[' else None
        if kind == 'after':
            point = key[1]
            if ch == ',' and point < cfg.num_waypoints - 1:
                return ('open', point + 1)
            return None
        if kind == 'done':
            return None
        _, point, coord, phase = key[:4]
        if phase in ('start', 'sign'):
            if ch == '-' and phase == 'start' and cfg.allow_negative:
                return ('num', point, coord, 'sign')
            if ch == '0':
                return ('num', point, coord, 'int', 1, True)
            if ch in DIGITS:
                return ('num', point, coord, 'int', 1, False)
            return None
        if phase == 'int':
            count, zero = key[4], key[5]
            if ch in DIGITS and not zero and count < cfg.int_digits:
                return ('num', point, coord, 'int', count + 1, False)
            if cfg.decimals:
                return ('num', point, coord, 'frac', 0) if ch == '.' else None
            return self._end_number(point, coord, ch)
        # phase == 'frac'
        count = key[4]
        if count < cfg.decimals:
            return ('num', point, coord, 'frac', count + 1) if ch in DIGITS else None
        return self._end_number(point, coord, ch)

    def _end_number(self, point: int, coord: int, ch: str) -> Optional[tuple]:
        if coord < 2:
            return ('num', point, coord + 1, 'start') if ch == ',' else None
        if ch != ']':
            return None
        return ('done',) if point == self.config.num_waypoints - 1 else ('after', point)


def vocabulary_texts(tokenizer) -> List[Optional[str]]:
    """The text of every token id (None for special tokens), decoded once per tokenizer."""
    key = (id(tokenizer), len(tokenizer))
    cached = _VOCAB_CACHE.get(key)
    if cached is not None and cached[0] is tokenizer:
        return cached[1]
    size = len(tokenizer)
    texts: List[Optional[str]] = _byte_level_texts(tokenizer, size)
    if texts is None:
        texts = tokenizer.batch_decode([[i] for i in range(size)], skip_special_tokens=False,
                                       clean_up_tokenization_spaces=False)
    special = set(tokenizer.all_special_ids)
    for token_id, added in getattr(tokenizer, 'added_tokens_decoder', {}).items():
        if getattr(added, 'special', False):
            special.add(token_id)
    for token_id in special:
        if 0 <= token_id < size:
            texts[token_id] = None
    _VOCAB_CACHE[key] = (tokenizer, texts)
    return texts


_VOCAB_CACHE: Dict[tuple, tuple] = {}


def _byte_level_texts(tokenizer, size: int) -> Optional[List[Optional[str]]]:
    """Fast path for byte-level BPE vocabularies (Qwen, GPT-2): map symbols back to bytes."""
    backend = getattr(tokenizer, 'backend_tokenizer', None)
    if backend is None or 'ByteLevel' not in repr(backend.decoder):
        return None
    from tokenizers import pre_tokenizers

    alphabet = pre_tokenizers.ByteLevel.alphabet()
    # The GPT-2 byte <-> printable-unicode table: printable bytes map to themselves, the rest
    # to 256 + n in order; rebuild it to invert token symbols.
    printable = [b for b in range(256) if chr(b) in alphabet and _gpt2_printable(b)]
    to_byte = {chr(b): b for b in printable}
    shift = 0
    for b in range(256):
        if b not in to_byte.values():
            to_byte[chr(256 + shift)] = b
            shift += 1
    if set(to_byte) != set(alphabet):
        return None
    tokens = tokenizer.convert_ids_to_tokens(list(range(size)))
    added = {i: t.content for i, t in getattr(tokenizer, 'added_tokens_decoder', {}).items()}
    texts: List[Optional[str]] = []
    for token_id, symbol in enumerate(tokens):
        if token_id in added:
            texts.append(added[token_id])
            continue
        if symbol is None:
            texts.append(None)
            continue
        try:
            texts.append(bytes(to_byte[c] for c in symbol).decode('utf-8', errors='replace'))
        except KeyError:
            texts.append(tokenizer.decode([token_id]))
    return texts


def _gpt2_printable(b: int) -> bool:
    return ord('!') <= b <= ord('~') or 0xA1 <= b <= 0xAC or 0xAE <= b <= 0xFF


def _prefix_ids(tokenizer, text: str, upto: str) -> List[int]:
    """The shortest prefix of ``tokenizer(text)`` whose decoded text contains ``upto``."""
    ids = tokenizer(text, add_special_tokens=False)['input_ids']
    for n in range(1, len(ids) + 1):
        if upto in tokenizer.decode(ids[:n]):
            return ids[:n]
    raise ValueError(f'the tokenizer does not reproduce {upto!r} from {text!r}')


class TrajectoryGrammar:
    """Token-level tables for one tokenizer and one GrammarConfig (build once, reuse).

    Unified states: ``0 .. M-1`` are description states (how many marker characters the text
    currently ends with, M = len(marker)); ``M + g`` is grammar state ``g``.
    """

    def __init__(self, tokenizer, config: GrammarConfig = GrammarConfig(),
                 eos_token_id: Optional[int] = None, marker: str = TRAJECTORY_MARKER):
        self.config = config
        self.marker = marker
        self.chars = CharGrammar(config)
        self.eos_token_id = int(tokenizer.eos_token_id if eos_token_id is None
                                else eos_token_id)
        texts = vocabulary_texts(tokenizer)
        self.vocab_size = len(texts)
        m = len(marker)
        self.num_desc = m
        # Forced marker sequences, tokenized as the training text would be.
        self.force_start = _prefix_ids(tokenizer, f'{marker}\n[', marker)
        self.force_reason = _prefix_ids(tokenizer, f'\n{marker}\n[', marker)
        self.max_trajectory_tokens = config.max_trajectory_chars() + 1  # + EOS

        alphabet = set(DIGITS + '.-,[]' + WHITESPACE)
        grammar_tokens = [(i, t) for i, t in enumerate(texts)
                          if t and set(t) <= alphabet]
        # Grammar states are discovered by walking from the start with every grammar token.
        self.allowed: Dict[int, List[int]] = {}
        self.next_state: Dict[int, Dict[int, int]] = {}
        frontier = [self.chars.start]
        seen = {self.chars.start}
        while frontier:
            g = frontier.pop()
            allowed, nxt = [], {}
            if g == self.chars.done:
                allowed.append(self.eos_token_id)
            else:
                for token_id, text in grammar_tokens:
                    end = self.chars.run(g, text)
                    if end != _REJECT:
                        allowed.append(token_id)
                        nxt[token_id] = m + end
                        if end not in seen:
                            seen.add(end)
                            frontier.append(end)
            if not allowed:
                raise ValueError(f'no token of this vocabulary continues grammar state '
                                 f'{self.chars._keys[g]}')
            self.allowed[m + g] = allowed
            self.next_state[m + g] = nxt
        self.done_state = m + self.chars.done

        # Description states: only tokens that can touch the marker need simulation.
        special = [i for i, t in enumerate(texts) if t is None]
        with_lt = [i for i, t in enumerate(texts) if t and '<' in t]
        by_first: Dict[str, List[int]] = {}
        for i, t in enumerate(texts):
            if t:
                by_first.setdefault(t[0], []).append(i)
        self.desc_next: Dict[int, Dict[int, int]] = {}
        self.desc_banned: Dict[int, List[int]] = {}
        for k in range(m):
            candidates = set(with_lt)
            if k:
                candidates.update(by_first.get(marker[k], ()))
            nxt, banned = {}, list(special)
            for token_id in candidates:
                end = self._desc_run(k, texts[token_id])
                if end == _REJECT:
                    banned.append(token_id)
                elif end != 0:
                    nxt[token_id] = end
            self.desc_next[k] = nxt
            self.desc_banned[k] = sorted(banned)
        self._tensors: Dict[tuple, torch.Tensor] = {}

    def _desc_run(self, k: int, text: str) -> int:
        """Unified state after ``text`` from description state ``k`` (-1: grammar broken)."""
        marker = self.marker
        for pos, ch in enumerate(text):
            # The marker has no proper border, so a mismatch restarts at 0 (or 1 on '<').
            if ch == marker[k]:
                k += 1
            else:
                k = 1 if ch == marker[0] else 0
            if k == len(marker):
                g = self.chars.run(self.chars.start, text[pos + 1:])
                return _REJECT if g == _REJECT else self.num_desc + g
        return k

    def is_grammar(self, state: int) -> bool:
        return state >= self.num_desc

    def advance(self, state: int, token_id: int) -> int:
        """Unified state after ``token_id``; -1 if the grammar did not admit it."""
        if state < self.num_desc:
            return self.desc_next[state].get(token_id, 0)
        if state == self.done_state:
            return _REJECT
        return self.next_state[state].get(token_id, _REJECT)

    def tensor(self, kind: str, state: int, device) -> torch.Tensor:
        key = (kind, state, str(device))
        cached = self._tensors.get(key)
        if cached is None:
            ids = self.allowed[state] if kind == 'allowed' else self.desc_banned[state]
            cached = torch.tensor(ids, dtype=torch.long, device=device)
            self._tensors[key] = cached
        return cached


_GRAMMAR_CACHE: Dict[tuple, tuple] = {}


def grammar_for(tokenizer, config: GrammarConfig = GrammarConfig(),
                eos_token_id: Optional[int] = None) -> TrajectoryGrammar:
    """A cached TrajectoryGrammar for this tokenizer object and configuration."""
    key = (id(tokenizer), len(tokenizer), config, eos_token_id)
    cached = _GRAMMAR_CACHE.get(key)
    # The tokenizer is kept with its grammar so its id cannot be reused by another object.
    if cached is None or cached[0] is not tokenizer:
        cached = (tokenizer, TrajectoryGrammar(tokenizer, config, eos_token_id))
        _GRAMMAR_CACHE[key] = cached
    return cached[1]


def reason_token_budget(config: GrammarConfig = GrammarConfig(),
                        description_tokens: int = 160) -> int:
    """A max_new_tokens that always fits a description plus the longest legal trajectory.

    Measured with the real tokenizer: refined descriptions take ~92 tokens (max 124); an
    8-point trajectory at 2 decimals takes 127 tokens (every digit is one token).
    """
    return description_tokens + len(TRAJECTORY_MARKER) + 1 + config.max_trajectory_chars() + 1


def trajectory_only_token_budget(config: GrammarConfig = GrammarConfig()) -> int:
    """A max_new_tokens that always fits the marker plus the longest legal trajectory."""
    return len(TRAJECTORY_MARKER) + config.max_trajectory_chars() + 1


class TrajectoryLogitsProcessor(LogitsProcessor):
    """Keeps greedy or sampled generation inside the trajectory grammar (one per generate call).

    Args:
        grammar: tables from :func:`grammar_for`.
        mode: 'reason' (free description until the marker) or 'trajectory_only' (the marker
            is forced at once).
        max_new_tokens: the generate budget; in 'reason' mode the marker is forced when only
            the longest trajectory still fits.
        after_description: 'reason' mode with the description already in the prompt
            (teacher-forced): the marker is forced at once, then the trajectory follows.

    Rows are tracked by position, so beam search (which reorders rows) is not supported.
    """

    def __init__(self, grammar: TrajectoryGrammar, mode: str = 'reason',
                 max_new_tokens: Optional[int] = None, after_description: bool = False):
        if mode not in ('reason', 'trajectory_only'):
            raise ValueError(f"mode must be 'reason' or 'trajectory_only', got {mode!r}")
        if after_description and mode != 'reason':
            raise ValueError("after_description needs mode 'reason'")
        self.grammar = grammar
        self.mode = mode
        self.after_description = bool(after_description)
        self.max_new_tokens = max_new_tokens
        need = grammar.max_trajectory_tokens + len(
            grammar.force_start if mode == 'trajectory_only' else grammar.force_reason)
        if max_new_tokens is not None and max_new_tokens < need:
            raise ValueError(f'max_new_tokens {max_new_tokens} cannot fit a {mode} answer: '
                             f'the longest legal trajectory needs {need} tokens')
        self._last_len: Optional[int] = None
        self._states: List[int] = []
        self._forced: List[List[int]] = []
        self._generated = 0

    def _reset(self, batch: int, length: int) -> None:
        self._last_len = length
        self._generated = 0
        self._states = [0] * batch
        forced = self.grammar.force_start if self.mode == 'trajectory_only' else (
            self.grammar.force_reason if self.after_description else [])
        self._forced = [list(forced) for _ in range(batch)]

    def states(self) -> List[int]:
        return list(self._states)

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor
                 ) -> torch.FloatTensor:
        batch, length = input_ids.shape
        if self._last_len is None or length != self._last_len + 1 or batch != len(
                self._states):
            self._reset(batch, length)
        else:
            self._last_len = length
            self._generated += 1
            for row, token_id in enumerate(input_ids[:, -1].tolist()):
                state = self._states[row]
                if state == _REJECT:
                    continue
                if self._forced[row]:
                    self._forced[row].pop(0)
                self._states[row] = self.grammar.advance(state, token_id)
        self._maybe_force()
        return self._mask(scores)

    def _maybe_force(self) -> None:
        if self.mode != 'reason' or self.max_new_tokens is None:
            return
        remaining = self.max_new_tokens - self._generated
        reserve = self.grammar.max_trajectory_tokens + len(self.grammar.force_reason)
        for row, state in enumerate(self._states):
            if (0 <= state < self.grammar.num_desc and not self._forced[row]
                    and remaining <= reserve):
                self._forced[row] = list(self.grammar.force_reason)

    def _mask(self, scores: torch.FloatTensor) -> torch.FloatTensor:
        grammar = self.grammar
        device = scores.device
        low = torch.finfo(scores.dtype).min
        for row, state in enumerate(self._states):
            if state == _REJECT:
                # Finished (after EOS) or pushed off the grammar by another processor.
                continue
            if self._forced[row]:
                forced = self._forced[row][0]
                keep = scores[row, forced].clone()
                scores[row].fill_(low)
                scores[row, forced] = keep
            elif grammar.is_grammar(state):
                ids = grammar.tensor('allowed', state, device)
                keep = scores[row, ids]
                scores[row].fill_(low)
                scores[row, ids] = keep
            else:
                scores[row, grammar.tensor('banned', state, device)] = low
            # Rows beyond the tokenizer (padded embedding) never carry text.
            if scores.shape[1] > grammar.vocab_size:
                scores[row, grammar.vocab_size:] = low
        return scores


def trajectory_logits_processor(tokenizer, num_waypoints: int = DEFAULT_NUM_WAYPOINTS,
                                decimals: int = DEFAULT_DECIMALS, mode: str = 'reason',
                                max_new_tokens: Optional[int] = None, int_digits: int = 2,
                                eos_token_id: Optional[int] = None
                                ) -> TrajectoryLogitsProcessor:
    """Convenience: the (cached) grammar for ``tokenizer`` and a fresh processor over it."""
    config = GrammarConfig(num_waypoints=num_waypoints, decimals=decimals,
                           int_digits=int_digits)
    return TrajectoryLogitsProcessor(grammar_for(tokenizer, config, eos_token_id), mode=mode,
                                     max_new_tokens=max_new_tokens)


def count_trajectory_tokens(tokenizer, texts: Sequence[str]) -> List[int]:
    """Tokens each text costs with this tokenizer (no special tokens)."""
    return [len(tokenizer(t, add_special_tokens=False)['input_ids']) for t in texts]
