"""Does the planner read the image? Turn side, slope sign and speed change, trajectory and
description.

On the test frames with a clear turn (final ground-truth waypoint more than ``TURN_M`` = 1.5 m
to one side, x), with a clear slope (more than ``SLOPE_M`` = 0.4 m up or down, z) and with a
clear speed change (the mean speed over the horizon more than ``SPEED_CHANGE`` = 10 % below or
above the speed over the first interval: the driver slows down or speeds up), compare the
class the answer gives with the ground truth's:

- trajectory: the sign of the predicted final waypoint's x (turn) or z (slope), or of its
  mean speed against its first interval's (speed); no trajectory or exactly 0 is no answer;
- description: the direction or speed words of the generated text (:func:`parse_turn`,
  :func:`parse_slope`, :func:`parse_speed`, the vocabulary of ``refine.py``'s refined language
  and of the raw captions); no such word, or words for both classes, is no answer.

No answer counts as wrong. Balanced accuracy is the mean of the per-class recalls (left and
right; climb and descent; slowing and speeding up), so always answering one class scores 50 %,
whatever the balance of the test split; the counts are reported with it.
"""
from __future__ import annotations

import math
import re
from typing import Dict, Optional, Sequence

import numpy as np

from offroad_vla_planner.trajectory import speed_ratio

TURN_M = 1.5
SLOPE_M = 0.4
SPEED_CHANGE = 0.1
TURN_CLASSES = ('left', 'right')
SLOPE_CLASSES = ('up', 'down')
SPEED_CLASSES = ('slower', 'faster')

# Obstacle sentences name a side ("rocks on the left") that is not the turn's.
# So do obstacles "right on the line" (an adverb, not a side).
_SIDE_OF_OBSTACLE = re.compile(r'\bon (?:the|its|your) (?:left|right)(?:[- ]hand side)?\b|'
                               r'\bright (?:on|in|across) (?:the|its) '
                               r'(?:line|path|track|way|route|road)\b')
_TURN_WORD = re.compile(r'\b(left|right)\b')
_UP_WORDS = re.compile(r'\b(uphill|up ?hill|climb\w*|ascen\w*|rise|rises|rising|rose|'
                       r'incline|inclines|inclining|upward\w*|up the (?:hill|slope))\b')
_DOWN_WORDS = re.compile(r'\b(downhill|down ?hill|descen\w*|drops?|dropping|dips?|dipping|'
                         r'declin\w*|downward\w*|down the (?:hill|slope))\b')
# "slow" but not "slowly" ("take it slowly" past an obstacle is no speed decision).
_SLOWER_WORDS = re.compile(r'\b(slow(?:s|ing|er)?|eas(?:e|es|ing) off|brak(?:e|es|ing)|'
                           r'decelerat\w*)\b')
_FASTER_WORDS = re.compile(r'\b(speed(?:s|ing)? up|picks? up speed|picking up speed|'
                           r'accelerat\w*|gains? speed|faster)\b')


def parse_turn(text: Optional[str]) -> Optional[str]:
    """``left`` / ``right`` from a description, or None (no side, or both sides named)."""
    if not text:
        return None
    words = set(_TURN_WORD.findall(_SIDE_OF_OBSTACLE.sub(' ', text.lower())))
    return words.pop() if len(words) == 1 else None


def _either(text: Optional[str], first: tuple, second: tuple) -> Optional[str]:
    """The name of ``(name, words)`` ``first`` or ``second`` whose words alone occur in
    ``text``; None when neither or both do."""
    if not text:
        return None
    lower = text.lower()
    one, other = (bool(words.search(lower)) for _, words in (first, second))
    if one == other:
        return None
    return first[0] if one else second[0]


def parse_slope(text: Optional[str]) -> Optional[str]:
    """``up`` / ``down`` from a description, or None (no slope word, or both: a crest or a
    dip, whose net sign the words do not give)."""
    return _either(text, ('up', _UP_WORDS), ('down', _DOWN_WORDS))


def parse_speed(text: Optional[str]) -> Optional[str]:
    """``slower`` / ``faster`` from a description, or None (neither, or both named)."""
    return _either(text, ('slower', _SLOWER_WORDS), ('faster', _FASTER_WORDS))


def truth_turn(gt, threshold: float = TURN_M) -> Optional[str]:
    x = float(np.asarray(gt, dtype=np.float64).reshape(-1, 3)[-1, 0])
    return 'right' if x > threshold else 'left' if x < -threshold else None


def truth_slope(gt, threshold: float = SLOPE_M) -> Optional[str]:
    z = float(np.asarray(gt, dtype=np.float64).reshape(-1, 3)[-1, 2])
    return 'up' if z > threshold else 'down' if z < -threshold else None


def truth_speed(gt, threshold: float = SPEED_CHANGE) -> Optional[str]:
    ratio = speed_ratio(gt)
    if ratio is None:
        return None
    return 'slower' if ratio < 1 - threshold else 'faster' if ratio > 1 + threshold else None


def trajectory_turn(pred) -> Optional[str]:
    if pred is None:
        return None
    x = float(np.asarray(pred, dtype=np.float64).reshape(-1, 3)[-1, 0])
    return 'right' if x > 0 else 'left' if x < 0 else None


def trajectory_slope(pred) -> Optional[str]:
    if pred is None:
        return None
    z = float(np.asarray(pred, dtype=np.float64).reshape(-1, 3)[-1, 2])
    return 'up' if z > 0 else 'down' if z < 0 else None


def trajectory_speed(pred) -> Optional[str]:
    ratio = None if pred is None else speed_ratio(pred)
    if ratio is None:
        return None
    return 'slower' if ratio < 1 else 'faster' if ratio > 1 else None


def balanced(truths: Sequence[str], answers: Sequence[Optional[str]],
             classes: Sequence[str]) -> dict:
    """Per-class recall and their mean over the classes present.

    Returns ``{'balanced_accuracy', 'num_frames', 'num_correct', 'num_unanswered',
    'classes_present', 'per_class': {class: {'num', 'correct', 'recall'}}}``
    (``balanced_accuracy`` NaN without frames).
    """
    per = {}
    for c in classes:
        idx = [i for i, t in enumerate(truths) if t == c]
        correct = sum(answers[i] == c for i in idx)
        per[c] = {'num': len(idx), 'correct': int(correct),
                  'recall': correct / len(idx) if idx else math.nan}
    present = [c for c in classes if per[c]['num']]
    return {'balanced_accuracy': (float(np.mean([per[c]['recall'] for c in present]))
                                  if present else math.nan),
            'num_frames': len(truths),
            'num_correct': int(sum(a == t for a, t in zip(answers, truths))),
            'num_unanswered': int(sum(a is None for a in answers)),
            'classes_present': present, 'per_class': per}


def direction_agreement(rows: Sequence[dict], turn_m: float = TURN_M,
                        slope_m: float = SLOPE_M, speed_change: float = SPEED_CHANGE) -> dict:
    """Turn, slope and speed agreement of a run's ``predictions.jsonl`` rows.

    Returns ``{'turn': {'trajectory': ..., 'description': ...}, 'slope': {...}, 'speed':
    {...}, 'thresholds': {'turn_m', 'slope_m', 'speed_change'}}``, each leaf as
    :func:`balanced` returns it.
    """
    out: Dict[str, object] = {'thresholds': {'turn_m': turn_m, 'slope_m': slope_m,
                                             'speed_change': speed_change}}
    for kind, truth_of, traj_of, text_of, classes, threshold in (
            ('turn', truth_turn, trajectory_turn, parse_turn, TURN_CLASSES, turn_m),
            ('slope', truth_slope, trajectory_slope, parse_slope, SLOPE_CLASSES, slope_m),
            ('speed', truth_speed, trajectory_speed, parse_speed, SPEED_CLASSES,
             speed_change)):
        clear = [(truth_of(r['gt'], threshold), r) for r in rows]
        clear = [(t, r) for t, r in clear if t is not None]
        truths = [t for t, _ in clear]
        out[kind] = {
            'trajectory': balanced(truths, [traj_of(r.get('pred')) for _, r in clear], classes),
            'description': balanced(truths, [text_of(r.get('description')) for _, r in clear],
                                    classes)}
    return out


def format_agreement(entry: dict) -> str:
    """``62.5 % (left 5/8, right 5/8)``; ``n/a`` without clear frames."""
    value = entry['balanced_accuracy']
    if not math.isfinite(value):
        return 'n/a (no clear frame)'
    parts = ', '.join(f'{c} {p["correct"]}/{p["num"]}' for c, p in entry['per_class'].items())
    return f'{100 * value:.1f} % ({parts})'
