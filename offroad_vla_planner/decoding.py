"""Constrained trajectory decoding at token level: the answers the tokenizer itself writes.

The answer is ``<description>\\n<trajectory>\\n[x,y,z],...,[x,y,z]`` (DESIGN.md section 3), and a
model is trained on the tokens ``tokenizer(completion, add_special_tokens=False)`` gives for it.
:class:`TrajectoryGrammar` is a token automaton that admits exactly those token sequences (the
*canonical* tokenization of every valid answer) and nothing else, so the model is never asked to
continue a spelling it has not seen (a character grammar also admits ``]`` ``,`` ``[`` where the
tokenizer writes the single token ``],[``). With the Qwen vocabulary a trajectory reads::

    '<' 'trajectory' '>\\n' '[' '1' '.' '2' '5' ',-' '3' '.' '0' '0' ... '],[-' ... ']' EOS

Character level (``char_grammar.CharGrammar``)::

    "[" num "," num "," num "]" ( "," "[" num "," num "," num "]" ){N-1}
    num = ["-"] int ["." digit{decimals}]     int = "0" | [1-9] digit{0..int_digits-1}

with no negative zero (``format_trajectory`` never writes ``-0.00``), so ``|value| <
10 ** int_digits`` and the decimals are fixed. Token level: every digit is its own token and the
punctuation between two digits (``.``, ``,``, ``,-``, ``],[``, ``],[-``, ...) is one *run* the
tokenizer writes as a fixed token sequence. The runs' token sequences are not assumed: they are
read off the tokenizer by tokenizing each run between digits, and the build checks that digits
stay single tokens (true for Qwen and the byte-level demo vocabulary; a tokenizer that merges
digits is refused with a clear error). The description (``reason`` mode) is free text on one
line: any ordinary token, no special token, no ``<trajectory>`` inside it, no newline but a last
one; the token that ends the description with its newline (``.\\n`` with Qwen) leads straight to
the marker, so a reason-mode description is never empty.

Jump-forward: wherever exactly one token can follow (the marker after the description's newline,
``.`` after a leading ``0``, the closing ``]``, end of sequence), :meth:`TrajectoryGrammar.forced`
lists the tokens that must come, and ``generation.Decoder`` runs them through the model in one
forward pass instead of one pass each; the output stays that of step-by-step constrained greedy
decoding, which the HF-compatible ``constraint.TrajectoryLogitsProcessor`` performs.

A second answer format plugs in as another grammar with the same interface (states,
``allowed``/``advance``/``forced``, ``mask_table``/``mask_row`` and the entry states), driven by
the same ``constraint.TrajectoryConstraint`` and decode loop.

Speed: each state's admissible tokens are one row of a boolean table (identical rows shared),
built once per tokenizer and configuration, so constraining a whole batch costs one gather and
one masked fill per step; advancing a row is a dictionary lookup.

Why no grammar engine: xgrammar's EBNF has no token-level terminals, so it admits every
spelling of the text and forces its own tokens (``'<tr' 'aje' 'ctor' 'y' '>\\n'`` where training
saw ``'<' 'trajectory' '>\\n'``); llguidance can run this automaton as token-id rules, with the
same forced tokens, but it would still need the tokenizer-derived automaton built here and
its per-token calls and bitmask cost more than a row lookup and a masked fill. So the tables
are kept and no engine is a dependency.
"""
from __future__ import annotations

from typing import Dict, FrozenSet, List, Optional, Tuple

import torch

from offroad_vla_planner.char_grammar import (DIGITS, FINISHED, PUNCTUATION, REJECT, CharGrammar,
                                              GrammarConfig)
from offroad_vla_planner.trajectory import TRAJECTORY_MARKER
from offroad_vla_planner.vocabulary import TokenizerNotSupported, vocabulary_texts

_REJECT = REJECT

# Body node keys: ('D', g) after a digit at character state g; ('R', items) inside a punctuation
# run, items = frozenset of (remaining tokens, character state after the run).
_Items = FrozenSet[Tuple[Tuple[int, ...], int]]


class TrajectoryGrammar:
    """Token automaton of the canonical answers for one tokenizer and GrammarConfig.

    States (ints): description states (``reason`` mode: :attr:`reason_start`, then one per
    marker prefix the text ends with), then body states, starting at :attr:`marker_start`
    (where the marker itself is forced: the state after a description's newline and the start
    of a ``trajectory_only`` answer). :data:`FINISHED` follows end of sequence.

    Build once per tokenizer (:func:`grammar_for` caches); the tables are read-only afterwards.
    """

    def __init__(self, tokenizer, config: GrammarConfig = GrammarConfig(),
                 eos_token_id: Optional[int] = None, marker: str = TRAJECTORY_MARKER):
        self.config = config
        self.marker = marker
        self.chars = CharGrammar(config)
        self.eos_token_id = int(tokenizer.eos_token_id if eos_token_id is None
                                else eos_token_id)
        self._tokenizer = tokenizer
        texts = vocabulary_texts(tokenizer)
        self.texts = texts
        self.vocab_size = len(texts)
        self._encode_cache: Dict[str, List[int]] = {}

        self.newline_id = self._single_token('\n')
        self._run_cache: Dict[Tuple[str, bool], Tuple[int, ...]] = {}
        # Tokens a description may never contain (the compact format's position tokens).
        self.reserved_ids = frozenset(config.compact_ids or ())

        # ----- states -----
        m = len(marker)
        self.num_desc = m + 1          # reason_start, then 'text ends with marker[:k]', k < m
        self.reason_start = 0
        self._desc_k = [0] + list(range(m))
        self._allowed: List[Optional[List[int]]] = [None] * self.num_desc
        self._next: List[Dict[int, int]] = [{} for _ in range(self.num_desc)]
        self._body_keys: Dict[tuple, int] = {}
        self._pending: List[Tuple[int, tuple]] = []
        self.marker_start = self._build_trajectory()
        self._build_description()
        self.done_state = next(s for s in range(self.num_desc, self.num_states)
                               if self._allowed[s] == [self.eos_token_id])
        self._forced: Dict[int, Tuple[int, ...]] = {}
        self._longest: Dict[int, Tuple[int, int]] = {}
        self._rows, self._row_of = self._mask_rows()
        self._tables: Dict[tuple, torch.Tensor] = {}
        # The most tokens (and forced tokens) an answer can still take from the marker on.
        self.max_trajectory_tokens, self.max_trajectory_forced = self._longest_from(
            self.marker_start)

    def _build_trajectory(self) -> int:
        """The body states of the text format; returns the state where the marker starts."""
        self.digit_ids = self._digit_tokens()
        self.marker_ids, tails = self._marker_tokens()
        entry: set = set()
        for run, tail in tails.items():
            entry.add((tuple(self.marker_ids) + tail, self.chars.run(self.chars.start, run)))
        marker_start = self._body_state(('R', frozenset(entry)))
        self._build_body()
        return marker_start

    # ----- tokenizer probes -----

    def _encode(self, text: str) -> List[int]:
        ids = self._encode_cache.get(text)
        if ids is None:
            ids = list(self._tokenizer(text, add_special_tokens=False)['input_ids'])
            self._encode_cache[text] = ids
        return ids

    def _single_token(self, text: str) -> int:
        ids = self._encode(text)
        if len(ids) != 1:
            raise TokenizerNotSupported(f'{text!r} is not a single token with this tokenizer '
                                        f'({ids})')
        return ids[0]

    def _digit_tokens(self) -> Dict[str, int]:
        digits = {d: self._single_token(d) for d in DIGITS}
        for probe in (DIGITS, '9876543210', '00', '1200'):
            if self._encode(probe) != [digits[d] for d in probe]:
                raise TokenizerNotSupported(
                    'the trajectory grammar needs every digit to be its own token (as with the '
                    f'Qwen and byte-level vocabularies); this tokenizer writes {probe!r} as '
                    f'{self._encode(probe)}')
        return digits

    def _strip_digits(self, text: str, left: str, right: str) -> Tuple[int, ...]:
        """Tokens of ``text`` between a leading ``left`` and a trailing ``right`` digit."""
        ids = self._encode(left + text + right)
        lead = [self.digit_ids[left]] if left else []
        trail = [self.digit_ids[right]] if right else []
        if ids[:len(lead)] != lead or (trail and ids[-1:] != trail) or len(ids) <= len(
                lead) + len(trail):
            raise TokenizerNotSupported(f'this tokenizer does not split {left + text + right!r} '
                                        f'at its digits: {ids}')
        return tuple(ids[len(lead):len(ids) - len(trail)])

    def _run_tokens(self, run: str, final: bool) -> Tuple[int, ...]:
        """How the tokenizer writes the punctuation ``run`` between digits (or at the end)."""
        key = (run, final)
        cached = self._run_cache.get(key)
        if cached is None:
            probes = [self._strip_digits(run, a, '' if final else b)
                      for a, b in (('0', '0'), ('7', '3'), ('5', '9'))]
            if len(set(probes)) != 1:
                raise TokenizerNotSupported(f'this tokenizer writes {run!r} differently '
                                            f'depending on the digits around it: {probes}')
            cached = probes[0]
            if ''.join(self.texts[i] or '' for i in cached) != run:
                raise TokenizerNotSupported(f'tokens {cached} do not spell {run!r}')
            self._run_cache[key] = cached
        return cached

    def _marker_tokens(self) -> Tuple[List[int], Dict[str, Tuple[int, ...]]]:
        """The marker's tokens (as a trajectory_only answer and after a description's newline)
        and, per opening run of the body, the tokens between the marker and the first digit."""
        chars = self.chars
        tails: Dict[str, Tuple[int, ...]] = {}
        marker_ids: Optional[List[int]] = None
        for run, _ in self._runs_from(chars.start):
            text = f'{self.marker}\n{run}'
            ids = list(self._strip_digits(text, '', '0'))
            end = self._marker_end(ids, text)
            head = ids[:end]
            if marker_ids is None:
                marker_ids = head
            elif head != marker_ids:
                raise TokenizerNotSupported(f'the marker is tokenized differently before '
                                            f'{run!r}: {head} vs {marker_ids}')
            tails[run] = tuple(ids[end:])
            # After a description the marker must be written the same way, following a token
            # that ends with the description's newline.
            after = self._encode(f'Flat ground.\n{text}0')
            if after[-len(ids) - 1:-1] != ids or not (
                    self.texts[after[-len(ids) - 2]] or '').endswith('\n'):
                raise TokenizerNotSupported(f'after a description the marker is tokenized as '
                                            f'{after}, not as after a newline token + {ids}')
        return marker_ids, tails

    def _marker_end(self, ids: List[int], text: str) -> int:
        """How many of ``ids`` (the tokens of ``text``) it takes to spell the marker."""
        spelled = ''
        for end, token_id in enumerate(ids, 1):
            spelled += self.texts[token_id] or ''
            if self.marker in spelled:
                return end
        raise TokenizerNotSupported(f'the tokens of {text!r} never spell the marker')

    def _runs_from(self, state: int) -> List[Tuple[str, int]]:
        """Maximal punctuation runs from character ``state``: (text, state after it), each
        followed by a digit or ending the trajectory."""
        chars = self.chars
        out = []
        stack = [('', state)]
        while stack:
            text, s = stack.pop()
            for ch in PUNCTUATION:
                nxt = chars.step(s, ch)
                if nxt == _REJECT:
                    continue
                run = text + ch
                if nxt == chars.done or any(chars.step(nxt, d) != _REJECT for d in DIGITS):
                    out.append((run, nxt))
                stack.append((run, nxt))
        return sorted(out)

    # ----- body -----

    def _body_state(self, key: tuple) -> int:
        state = self._body_keys.get(key)
        if state is None:
            state = len(self._allowed)
            self._body_keys[key] = state
            self._allowed.append(None)
            self._next.append({})
            self._pending.append((state, key))
        return state

    def _build_body(self) -> None:
        chars = self.chars
        while self._pending:
            state, key = self._pending.pop()
            trans: Dict[int, int] = {}
            groups: Dict[int, set] = {}
            if key[0] == 'D':
                g = key[1]
                for d, token_id in self.digit_ids.items():
                    nxt = chars.step(g, d)
                    if nxt != _REJECT:
                        trans[token_id] = self._body_state(('D', nxt))
                for run, end in self._runs_from(g):
                    tokens = self._run_tokens(run, end == chars.done)
                    groups.setdefault(tokens[0], set()).add((tokens[1:], end))
            else:
                for rest, end in key[1]:
                    if rest:
                        groups.setdefault(rest[0], set()).add((rest[1:], end))
                    elif end == chars.done:
                        trans[self.eos_token_id] = FINISHED
                    else:
                        for d, token_id in self.digit_ids.items():
                            nxt = chars.step(end, d)
                            if nxt != _REJECT:
                                trans[token_id] = self._body_state(('D', nxt))
            for token_id, items in groups.items():
                if token_id in trans:
                    raise TokenizerNotSupported(f'token {token_id} is both a digit and '
                                                'punctuation')
                trans[token_id] = self._body_state(('R', frozenset(items)))
            if not trans:
                raise ValueError(f'no token continues body state {key}')
            self._allowed[state] = sorted(trans)
            self._next[state] = trans

    @property
    def num_states(self) -> int:
        return len(self._allowed)

    # ----- description -----

    def _build_description(self) -> None:
        """reason mode: free text on one line that never contains the marker, ended by a token
        whose text ends with the (only) newline; that token leads to :attr:`marker_start`."""
        texts = self.texts
        marker = self.marker
        special = [i for i, t in enumerate(texts) if t is None]
        with_lt = [i for i, t in enumerate(texts) if t and '<' in t]
        with_nl = [i for i, t in enumerate(texts) if t and ('\n' in t or '\r' in t)]
        by_first: Dict[str, List[int]] = {}
        for i, t in enumerate(texts):
            if t:
                by_first.setdefault(t[0], []).append(i)
        self._desc_banned: List[List[int]] = []
        self._desc_banned_set: List[set] = []
        self._newline_ok: List[set] = []
        for state in range(self.num_desc):
            k = self._desc_k[state]
            candidates = set(with_lt) | set(with_nl)
            if k:
                candidates.update(by_first.get(marker[k], ()))
            candidates -= self.reserved_ids
            banned, ends, nxt = sorted(set(special) | self.reserved_ids), set(), {}
            for token_id in candidates:
                text = texts[token_id]
                line, newline, rest = text.partition('\n')
                bad_newline = bool(newline) and (rest or '\r' in line or (
                    state == self.reason_start and not line.strip()))
                end_k = self._marker_run(k, line)
                if bad_newline or end_k == _REJECT or (not newline and '\r' in text):
                    banned.append(token_id)
                elif newline:
                    ends.add(token_id)
                elif end_k:
                    nxt[token_id] = 1 + end_k
            self._desc_banned.append(sorted(banned))
            self._desc_banned_set.append(set(banned))
            self._newline_ok.append(ends)
            self._next[state] = nxt

    def _marker_run(self, k: int, text: str) -> int:
        """Marker characters the text ends with after ``text`` from ``k`` (-1: it completes the
        marker, which a description must not contain)."""
        marker = self.marker
        for ch in text:
            # The marker has no proper border, so a mismatch restarts at 0 (or 1 on '<').
            if ch == marker[k]:
                k += 1
            else:
                k = 1 if ch == marker[0] else 0
            if k == len(marker):
                return _REJECT
        return k

    # ----- queries -----

    def is_description(self, state: int) -> bool:
        return 0 <= state < self.num_desc

    def allowed(self, state: int) -> Optional[List[int]]:
        """The admissible token ids of a body state (None for a description state: every
        ordinary token but :meth:`banned`)."""
        return None if state < 0 else self._allowed[state]

    def banned(self, state: int) -> List[int]:
        """Token ids a description state refuses (special tokens, the marker, bad newlines)."""
        return self._desc_banned[state] if self.is_description(state) else []

    def advance(self, state: int, token_id: int) -> int:
        """State after ``token_id``; :data:`REJECT` if the grammar does not admit it."""
        if state < 0:
            return _REJECT
        if state < self.num_desc:
            if token_id == self.newline_id:
                # Also where the model may not pick it (an empty description): a forced end.
                return self.marker_start
            if token_id in self._desc_banned_set[state] or not 0 <= token_id < self.vocab_size:
                return _REJECT
            if token_id in self._newline_ok[state]:
                return self.marker_start
            return self._next[state].get(token_id, 1)
        return self._next[state].get(token_id, _REJECT)

    def forced(self, state: int) -> Tuple[int, ...]:
        """The tokens that must follow ``state`` (empty where the model has a choice); the
        last may be end of sequence."""
        cached = self._forced.get(state)
        if cached is None:
            out, s = [], state
            while s >= self.num_desc and len(self._allowed[s]) == 1:
                token_id = self._allowed[s][0]
                out.append(token_id)
                s = self._next[s][token_id]
                if s == FINISHED:
                    break
            cached = self._forced[state] = tuple(out)
        return cached

    def _longest_from(self, state: int) -> Tuple[int, int]:
        """(most tokens, most forced tokens) from body ``state`` to the end (EOS included)."""
        longest = self._longest
        longest[FINISHED] = (0, 0)
        stack = [state]
        while stack:  # iterative post-order over the (acyclic) body
            s = stack[-1]
            if s in longest:
                stack.pop()
                continue
            todo = [n for n in set(self._next[s].values()) if n not in longest]
            if todo:
                stack.extend(todo)
                continue
            stack.pop()
            forced = int(len(self._allowed[s]) == 1)
            nexts = [longest[n] for n in set(self._next[s].values())]
            longest[s] = (1 + max(n[0] for n in nexts), forced + max(n[1] for n in nexts))
        return longest[state]

    def force_sequence(self, state: int) -> List[int]:
        """What ends a description now (budget running out, or a teacher-forced one): its
        newline; the marker is then forced by the grammar."""
        return [self.newline_id] if self.is_description(state) else []

    # ----- masks -----

    def _mask_rows(self) -> Tuple[List[tuple], List[int]]:
        rows: Dict[tuple, int] = {('all',): 0}
        row_of = []
        for state in range(self.num_states):
            key = (('ban', tuple(self._desc_banned[state])) if state < self.num_desc
                   else ('allow', tuple(self._allowed[state])))
            row_of.append(rows.setdefault(key, len(rows)))
        return sorted(rows, key=rows.get), row_of

    def mask_row(self, state: int) -> int:
        """Row of :meth:`mask_table` for ``state`` (0: everything allowed)."""
        return 0 if state < 0 else self._row_of[state]

    def refused_ids(self, state: int, device, width: int) -> torch.Tensor:
        """A description state's refused ids as a tensor, ids beyond the tokenizer included."""
        key = ('refused', state, str(device), int(width))
        ids = self._tables.get(key)
        if ids is None:
            ids = torch.tensor([i for i in self._desc_banned[state] if i < width]
                               + list(range(self.vocab_size, width)), dtype=torch.long)
            ids = self._tables[key] = ids.to(device)
        return ids

    def mask_table(self, device, width: int) -> torch.Tensor:
        """(rows, width) bool: which logits each state REFUSES (True = masked out); ids beyond
        the tokenizer (a padded embedding) never carry text and are refused too."""
        key = (str(device), int(width))
        table = self._tables.get(key)
        if table is None:
            table = torch.ones((len(self._rows), width), dtype=torch.bool)
            table[0] = False
            for index, (kind, *ids) in enumerate(self._rows[1:], start=1):
                ids = torch.tensor(ids[0] if ids else (), dtype=torch.long)
                ids = ids[ids < width]
                if kind == 'allow':
                    table[index, ids] = False
                else:
                    table[index, :min(width, self.vocab_size)] = False
                    table[index, ids] = True
            table = table.to(device)
            self._tables[key] = table
        return table


class CompactGrammar(TrajectoryGrammar):
    """The token automaton of compact answers (``compact``): the description as in the text
    format (position tokens banned in it), the marker with what the tokenizer writes between
    it and the first position token, then one x, one y and one z token per waypoint, then end
    of sequence. Only the coordinates are choices; everything else is forced."""

    def _build_trajectory(self) -> int:
        ids = self.config.compact_ids
        count = len(ids) // 3
        axes = [list(ids[k * count:(k + 1) * count]) for k in range(3)]
        first = axes[0][0]
        text = f'{self.marker}\n{self.texts[first]}'
        encoded = self._encode(text)
        if encoded[-1:] != [first]:
            raise TokenizerNotSupported(f'{text!r} does not end with its position token '
                                        f'{first}: {encoded}')
        head = encoded[:-1]
        self.marker_ids = head[:self._marker_end(head, text)]
        after, n = self._encode(f'Flat ground.\n{text}'), len(encoded)
        if after[-n:] != encoded or not (self.texts[after[-n - 1]] or '').endswith('\n'):
            raise TokenizerNotSupported(f'after a description the marker is tokenized as '
                                        f'{after}, not as after a newline token + {encoded}')

        def state(allowed: List[int]) -> int:
            self._allowed.append(sorted(allowed))
            self._next.append({})
            return len(self._allowed) - 1

        chain = [state([t]) for t in head]
        slots = [state(axes[k % 3]) for k in range(3 * self.config.num_waypoints)]
        done = state([self.eos_token_id])
        order = chain + slots + [done]
        for here, there in zip(order, order[1:]):
            self._next[here] = {t: there for t in self._allowed[here]}
        self._next[done] = {self.eos_token_id: FINISHED}
        return order[0]


_GRAMMAR_CACHE: Dict[tuple, tuple] = {}


def grammar_for(tokenizer, config: GrammarConfig = GrammarConfig(),
                eos_token_id: Optional[int] = None) -> TrajectoryGrammar:
    """A cached TrajectoryGrammar for this tokenizer object and configuration."""
    key = (id(tokenizer), len(tokenizer), config, eos_token_id)
    cached = _GRAMMAR_CACHE.get(key)
    # The tokenizer is kept with its grammar so its id cannot be reused by another object.
    if cached is None or cached[0] is not tokenizer:
        kind = TrajectoryGrammar if config.compact_ids is None else CompactGrammar
        cached = (tokenizer, kind(tokenizer, config, eos_token_id))
        _GRAMMAR_CACHE[key] = cached
    return cached[1]
