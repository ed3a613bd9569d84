"""What a text-format trajectory must look like, character by character (no torch, no ROS).

:class:`GrammarConfig` says how many waypoints, decimals and integer digits an answer has (and,
for the compact format, the ids of its position tokens); :class:`CharGrammar` is the
character-level automaton of the text format that ``decoding.TrajectoryGrammar`` lifts to
tokens; the token budgets say how many new tokens always fit an answer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

from offroad_vla_planner.trajectory import (DEFAULT_DECIMALS, DEFAULT_NUM_WAYPOINTS,
                                            TRAJECTORY_MARKER)

DIGITS = '0123456789'
PUNCTUATION = '.-,[]'
# advance() result for a token the grammar does not admit, and the state after end of sequence.
REJECT = -1
FINISHED = -1
_REJECT = REJECT


@dataclass(frozen=True)
class GrammarConfig:
    """What the trajectory must look like."""

    num_waypoints: int = DEFAULT_NUM_WAYPOINTS
    decimals: int = DEFAULT_DECIMALS
    # At most this many integer digits: values stay below 10 ** int_digits in magnitude.
    int_digits: int = 2
    allow_negative: bool = True
    # The compact format: the ids of its position tokens, x bins then y then z (equal counts);
    # None for the text format.
    compact_ids: Optional[Tuple[int, ...]] = None

    def __post_init__(self):
        if self.compact_ids is not None and (not self.compact_ids
                                             or len(self.compact_ids) % 3):
            raise ValueError(f'compact_ids must hold 3 equal sets of token ids, got '
                             f'{len(self.compact_ids)} ids')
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
        """Longest text the grammar admits after the marker (its newline included); for the
        compact format, its most tokens (one per coordinate, plus the newline)."""
        if self.compact_ids is not None:
            return 1 + 3 * self.num_waypoints
        point = 3 * self.max_number_chars() + 4  # '[', two commas, ']'
        return 1 + self.num_waypoints * point + (self.num_waypoints - 1)


class CharGrammar:
    """The trajectory DFA over characters; states are small ints, ``done`` accepts nothing more.

    A number state is ``('num', point, coord, phase, count, negzero, leading_zero)``: ``negzero``
    is set while the number is negative and all its digits so far are zeros, so its last digit
    cannot be a zero (no ``-0.00``, which the formatter never writes).
    """

    def __init__(self, config: GrammarConfig):
        self.config = config
        self._ids: Dict[tuple, int] = {}
        self._keys: List[tuple] = []
        self.start = self._id(('open', 0))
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

    def key(self, state: int) -> tuple:
        return self._keys[state]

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
        if kind == 'open':
            return ('num', key[1], 0, 'start', 0, False, False) if ch == '[' else None
        if kind == 'after':
            point = key[1]
            if ch == ',' and point < cfg.num_waypoints - 1:
                return ('open', point + 1)
            return None
        if kind == 'done':
            return None
        _, point, coord, phase, count, negzero, leading_zero = key
        if phase in ('start', 'sign'):
            if ch == '-' and phase == 'start' and cfg.allow_negative:
                return ('num', point, coord, 'sign', 0, True, False)
            if ch == '0':
                if negzero and not cfg.decimals:
                    return None  # '-0'
                return ('num', point, coord, 'int', 1, negzero, True)
            if ch in DIGITS:
                return ('num', point, coord, 'int', 1, False, False)
            return None
        if phase == 'int':
            if ch in DIGITS and not leading_zero and count < cfg.int_digits:
                return ('num', point, coord, 'int', count + 1, False, False)
            if cfg.decimals:
                return ('num', point, coord, 'frac', 0, negzero, False) if ch == '.' else None
            return self._end_number(point, coord, ch)
        # phase == 'frac'
        if count < cfg.decimals:
            if ch not in DIGITS:
                return None
            if negzero and ch == '0' and count == cfg.decimals - 1:
                return None  # '-0.00'
            return ('num', point, coord, 'frac', count + 1, negzero and ch == '0', False)
        return self._end_number(point, coord, ch)

    def _end_number(self, point: int, coord: int, ch: str) -> Optional[tuple]:
        if coord < 2:
            return ('num', point, coord + 1, 'start', 0, False, False) if ch == ',' else None
        if ch != ']':
            return None
        return ('done',) if point == self.config.num_waypoints - 1 else ('after', point)

    def accepts(self, text: str) -> bool:
        return self.run(self.start, text) == self.done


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
