"""The one source of the planner's prompt text and chat messages (no torch, no ROS).

Training records (``offroad_vla_training.records``) and the onboard planner
(``offroad_vla_planner.policy``) both build their messages here, so the text a model was
trained on is exactly the text it sees on the vehicle. Messages use the TRL / Hugging Face
conversational layout: ``{"role": ..., "content": [{"type": "image"} | {"type": "text", ...}]}``.
"""
from __future__ import annotations

import functools
from typing import List, Optional, Sequence, Tuple

MODES = ('reason', 'trajectory_only')

# Kept short on purpose: every prompt token is paid on every plan, onboard and in training.
SYSTEM_PROMPT = (
    'You plan an off-road vehicle path from its camera image. Metres, vehicle frame at the '
    'image time: x right, y forward, z up.'
)

_REASON_TASK = (
    'Say how to drive: turn, obstacles, slope. Then {marker} and {n} waypoints [x,y,z] '
    'every {dt:g} s, {decimals} {decimal_word}.'
)
_TRAJECTORY_ONLY_TASK = (
    'Write {marker} and {n} waypoints [x,y,z] every {dt:g} s, {decimals} {decimal_word}.'
)
# The compact format (``compact``): one position token per coordinate instead of digits.
_REASON_TASK_COMPACT = (
    'Say how to drive: turn, obstacles, slope. Then {marker} and {n} waypoints every '
    '{dt:g} s, one token per x, y, z.'
)
_TRAJECTORY_ONLY_TASK_COMPACT = (
    'Write {marker} and {n} waypoints every {dt:g} s, one token per x, y, z.'
)


# The vehicle's speed at the image time, after the instruction of a planner trained with it
# (``answer_format.AnswerFormat.speed_prompt`` saves the template an adapter was trained on).
# One image shows where the track goes but hardly how fast the vehicle moves; a vehicle's
# odometry does, and the forward error of a plan is mostly that speed.
SPEED_PROMPT = 'Speed {speed:.1f} m/s.'


def speed_sentence(speed: float, template: str = SPEED_PROMPT) -> str:
    """The speed sentence of one query; ``speed`` in m/s (finite, >= 0)."""
    value = float(speed)
    if not (value >= 0.0 and value < float('inf')):
        raise ValueError(f'speed must be a finite number of m/s >= 0, got {speed!r}')
    return template.format(speed=value)


def with_speed(instruction: str, speed: float, template: str = SPEED_PROMPT) -> str:
    """The instruction of a query with the vehicle's speed after it (its own line)."""
    return f'{instruction}\n{speed_sentence(speed, template)}'


def check_mode(mode: str) -> str:
    """Return ``mode`` if it is a known planner mode, else raise ValueError naming the choices."""
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    return mode


@functools.lru_cache(maxsize=64)
def user_prompt(mode: str = 'reason', num_waypoints: int = 8, dt: float = 0.5,
                decimals: int = 2, trajectory_format: str = 'text') -> str:
    """The instruction text that follows the image in the user turn (cached: the record
    builders ask for it once per frame)."""
    from offroad_vla_planner.compact import check_trajectory_format
    from offroad_vla_planner.trajectory import TRAJECTORY_MARKER

    reason = check_mode(mode) == 'reason'
    if check_trajectory_format(trajectory_format) == 'compact':
        template = _REASON_TASK_COMPACT if reason else _TRAJECTORY_ONLY_TASK_COMPACT
    else:
        template = _REASON_TASK if reason else _TRAJECTORY_ONLY_TASK
    if num_waypoints < 1:
        raise ValueError(f'num_waypoints must be >= 1, got {num_waypoints}')
    return template.format(marker=TRAJECTORY_MARKER, n=num_waypoints, dt=dt, decimals=decimals,
                           decimal_word='decimal' if decimals == 1 else 'decimals')


def _text(text: str) -> dict:
    return {'type': 'text', 'text': text}


def prompt_messages(mode: str = 'reason', num_waypoints: int = 8, dt: float = 0.5,
                    decimals: int = 2,
                    demos: Optional[Sequence[Tuple[object, str]]] = None,
                    system: Optional[str] = None,
                    instruction: Optional[str] = None,
                    trajectory_format: str = 'text', speed: Optional[float] = None,
                    speed_prompt: str = SPEED_PROMPT) -> List[dict]:
    """System + user messages with one image placeholder per image, in image order.

    ``demos`` are in-context examples ``(image, answer_text)`` for base models (the paper's
    baseline protocol): each becomes a user turn with its image and the instruction followed by
    an assistant turn with its answer, before the final user turn. The caller passes images in
    the same order (demos first, then the query image). ``system`` and ``instruction`` replace
    the texts built here (a planner passes the very texts its adapter's contract saved).
    ``speed`` (m/s) adds the vehicle's speed to the query turn (``with_speed``), worded by
    ``speed_prompt``; demonstrations carry none.
    """
    if instruction is None:
        instruction = user_prompt(mode, num_waypoints, dt, decimals, trajectory_format)
    query = instruction if speed is None else with_speed(instruction, speed, speed_prompt)
    system = SYSTEM_PROMPT if system is None else system
    messages = [{'role': 'system', 'content': [_text(system)]}]
    for _, answer in demos or ():
        messages.append({'role': 'user', 'content': [{'type': 'image'}, _text(instruction)]})
        messages.append({'role': 'assistant', 'content': [_text(answer)]})
    messages.append({'role': 'user', 'content': [{'type': 'image'}, _text(query)]})
    return messages


def completion_messages(text: str) -> List[dict]:
    """The assistant turn holding a target completion."""
    return [{'role': 'assistant', 'content': [_text(text)]}]


def message_text(messages: Sequence[dict]) -> str:
    """Concatenate the text parts of messages (for comparing prompts across code paths)."""
    parts = []
    for message in messages:
        content = message['content']
        if isinstance(content, str):
            parts.append(content)
            continue
        parts.extend(c['text'] for c in content if c.get('type') == 'text')
    return '\n'.join(parts)
