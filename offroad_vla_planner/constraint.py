"""The grammar state of each row of a batch during constrained decoding (torch edge).

:class:`TrajectoryConstraint` is what ``generation.Decoder`` constrains with (greedy choice,
forced tokens for jump-forward, masks); :class:`TrajectoryLogitsProcessor` does the same one
token per step inside Hugging Face ``generate``, the reference the decode loop is tested
against. Both work with any grammar of ``decoding`` (text or compact format).
"""
from __future__ import annotations

from typing import List, Optional

import torch
from transformers import LogitsProcessor

from offroad_vla_planner.char_grammar import FINISHED
from offroad_vla_planner.decoding import TrajectoryGrammar

MODES = ('reason', 'trajectory_only')


class TrajectoryConstraint:
    """The grammar state of each row of one batch: what ``generation.Decoder`` (and the
    step-by-step :class:`TrajectoryLogitsProcessor`) constrain with.

    Args:
        grammar: tables from :func:`grammar_for`.
        batch: number of rows.
        mode: 'reason' (a description, then the marker) or 'trajectory_only' (the marker at
            once).
        max_new_tokens: the generation budget; in 'reason' mode the description is ended (its
            newline forced) when only the longest trajectory still fits.
        after_description: 'reason' mode with the description and its newline already in the
            prompt (teacher-forced): the answer starts at the marker.
    """

    def __init__(self, grammar: TrajectoryGrammar, batch: int, mode: str = 'reason',
                 max_new_tokens: Optional[int] = None, after_description: bool = False):
        if mode not in MODES:
            raise ValueError(f"mode must be 'reason' or 'trajectory_only', got {mode!r}")
        if after_description and mode != 'reason':
            raise ValueError("after_description needs mode 'reason'")
        check_budget(grammar, mode, max_new_tokens)
        self.grammar = grammar
        self.mode = mode
        self.max_new_tokens = max_new_tokens
        start = (grammar.marker_start if mode == 'trajectory_only' or after_description
                 else grammar.reason_start)
        self.states = [start] * batch
        self.queues: List[List[int]] = [[] for _ in range(batch)]
        self.counts = [0] * batch
        self._reserve = 1 + grammar.max_trajectory_tokens

    @property
    def batch(self) -> int:
        return len(self.states)

    def max_forced_tokens(self) -> int:
        """The most tokens one row can be given without a forward pass of their own."""
        return len(self.grammar.force_sequence(0)) + self.grammar.max_trajectory_forced

    def _maybe_force(self, row: int) -> None:
        if self.max_new_tokens is None or self.queues[row]:
            return
        state = self.states[row]
        if (self.grammar.is_description(state)
                and self.max_new_tokens - self.counts[row] <= self._reserve):
            self.queues[row] = self.grammar.force_sequence(state)

    def forced(self, row: int) -> List[int]:
        """Every token that must follow in ``row`` now, up to the next free choice."""
        self._maybe_force(row)
        queue = self.queues[row]
        state = self.states[row]
        for token_id in queue:
            state = self.grammar.advance(state, token_id)
        return list(queue) + list(self.grammar.forced(state))

    def advance(self, row: int, token_id: int) -> None:
        if self.states[row] == FINISHED:
            return
        self.counts[row] += 1
        queue = self.queues[row]
        if queue:
            if queue[0] != token_id:
                raise ValueError(f'row {row}: token {token_id} where {queue[0]} was forced')
            queue.pop(0)
        self.states[row] = self.grammar.advance(self.states[row], token_id)

    def done(self, row: int) -> bool:
        return self.states[row] == FINISHED

    def choose(self, scores: torch.Tensor) -> List[int]:
        """The greedy token of every row: the best-scoring token its state admits (what
        ``argmax(restrict(scores))`` gives, ties included, without touching the whole
        vocabulary in the trajectory: a forced token is taken as is, a choice among a few
        tokens looks at those few scores only; a description bans its few refused ids).
        Finished rows get 0."""
        grammar = self.grammar
        choice = [0] * self.batch
        desc, body, body_ids = [], [], []
        for row in range(self.batch):
            self._maybe_force(row)
            state = self.states[row]
            if state == FINISHED:
                continue
            if self.queues[row]:
                choice[row] = self.queues[row][0]
                continue
            allowed = grammar.allowed(state)
            if allowed is None:
                desc.append(row)
            elif len(allowed) == 1:
                choice[row] = allowed[0]
            else:
                body.append(row)
                body_ids.append(allowed)
        device = scores.device
        picks = []
        if body:
            # Padded with each row's first id: a duplicate never changes which id wins.
            width = max(len(ids) for ids in body_ids)
            index = torch.tensor([ids + ids[:1] * (width - len(ids)) for ids in body_ids],
                                 dtype=torch.long).to(device)
            rows = torch.tensor(body, dtype=torch.long).to(device)
            sub = scores[rows[:, None], index]
            picks.append(index.gather(1, sub.argmax(dim=1, keepdim=True))[:, 0])
        if desc:
            low = torch.finfo(scores.dtype).min
            for row in desc:
                scores[row].index_fill_(0, grammar.refused_ids(self.states[row], device,
                                                               scores.shape[1]), low)
            rows = torch.tensor(desc, dtype=torch.long).to(device)
            picks.append(scores[rows].argmax(dim=1))
        if picks:
            for row, token_id in zip(body + desc, torch.cat(picks).tolist()):
                choice[row] = token_id
        return choice

    def restrict(self, scores: torch.Tensor) -> torch.Tensor:
        """Mask every row of ``scores`` (batch, vocab) to what its state admits, in place."""
        low = torch.finfo(scores.dtype).min
        rows, onehot = [], []
        for row in range(self.batch):
            self._maybe_force(row)
            if self.queues[row]:
                onehot.append(row)
            rows.append(self.grammar.mask_row(self.states[row]))
        table = self.grammar.mask_table(scores.device, scores.shape[1])
        index = torch.tensor(rows, dtype=torch.long).to(scores.device, non_blocking=True)
        scores.masked_fill_(table[index], low)
        for row in onehot:
            forced = self.queues[row][0]
            keep = scores[row, forced].clone()
            scores[row].fill_(low)
            scores[row, forced] = keep
        return scores


def check_budget(grammar: TrajectoryGrammar, mode: str, max_new_tokens: Optional[int]) -> None:
    """Refuse a budget that cannot fit the longest legal answer (ValueError)."""
    need = grammar.max_trajectory_tokens + (1 if mode == 'reason' else 0)
    if max_new_tokens is not None and max_new_tokens < need:
        raise ValueError(f'max_new_tokens {max_new_tokens} cannot fit a {mode} answer: '
                         f'the longest legal trajectory needs {need} tokens')


class TrajectoryLogitsProcessor(LogitsProcessor):
    """Step-by-step constrained generation with ``model.generate`` (one per generate call):
    the reference the jump-forward decode loop is tested against.

    Rows are tracked by position, so beam search (which reorders rows) is not supported.
    """

    def __init__(self, grammar: TrajectoryGrammar, mode: str = 'reason',
                 max_new_tokens: Optional[int] = None, after_description: bool = False):
        check_budget(grammar, mode, max_new_tokens)
        if mode not in MODES:
            raise ValueError(f"mode must be 'reason' or 'trajectory_only', got {mode!r}")
        self.grammar = grammar
        self.mode = mode
        self.max_new_tokens = max_new_tokens
        self.after_description = bool(after_description)
        self.constraint: Optional[TrajectoryConstraint] = None
        self._last_len: Optional[int] = None

    def states(self) -> List[int]:
        return list(self.constraint.states) if self.constraint else []

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor
                 ) -> torch.FloatTensor:
        batch, length = input_ids.shape
        if (self.constraint is None or length != self._last_len + 1
                or batch != self.constraint.batch):
            self.constraint = TrajectoryConstraint(self.grammar, batch, self.mode,
                                                   self.max_new_tokens, self.after_description)
        else:
            for row, token_id in enumerate(input_ids[:, -1].tolist()):
                self.constraint.advance(row, token_id)
        self._last_len = length
        return self.constraint.restrict(scores)
