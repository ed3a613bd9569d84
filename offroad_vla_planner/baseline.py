"""In-context demonstrations for evaluating base VLMs the paper's way (no torch).

The paper prompted base models with three image/trajectory examples, one turning left, one
turning right and one going straight. ``select_demos`` picks them automatically from SFT
training records (``build_sft`` JSON lines: ``prompt``, ``completion``, ``images``,
``meta.waypoints``): per direction the most typical record, i.e. the one whose heading is the
median of that direction's headings, so demos are neither extreme nor borderline. Answers of
base models are then parsed leniently (``trajectory.parse_trajectory_lenient``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.prompting import check_mode
from offroad_vla_planner.trajectory import (as_waypoints, format_completion,
                                            parse_trajectory_lenient, split_completion)

DIRECTIONS = ('left', 'right', 'straight')
# Heading of the final waypoint seen from the ego origin, beyond which a drive "turns".
DEFAULT_TURN_DEG = 8.0

Demo = Tuple[object, str]


def heading_deg(waypoints) -> float:
    """Angle of the final waypoint from straight ahead, degrees, positive to the right.

    Model frame: x right, y forward.
    """
    points = as_waypoints(waypoints)
    x, y = points[-1, 0], points[-1, 1]
    return math.degrees(math.atan2(x, max(y, 1e-6)))


def classify_turn(waypoints, turn_deg: float = DEFAULT_TURN_DEG) -> str:
    """'left', 'right' or 'straight' from the final waypoint's heading."""
    angle = heading_deg(waypoints)
    if angle <= -turn_deg:
        return 'left'
    if angle >= turn_deg:
        return 'right'
    return 'straight'


def _answer_text(record: dict) -> str:
    completion = record.get('completion')
    if isinstance(completion, list):
        parts = []
        for message in completion:
            content = message.get('content')
            if isinstance(content, str):
                parts.append(content)
            else:
                parts.extend(c.get('text', '') for c in content if c.get('type') == 'text')
        return ''.join(parts)
    if isinstance(completion, str):
        return completion
    raise ValueError(f'record completion must be chat messages or text, got '
                     f'{type(completion).__name__}')


def iter_records(path) -> Iterable[dict]:
    """SFT records of a JSON-lines file; malformed lines are skipped."""
    with open(path, encoding='utf-8') as handle:
        for line in handle:
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                yield record


def select_demos(records: Iterable[dict], turn_deg: float = DEFAULT_TURN_DEG,
                 base_dir: Optional[Path] = None,
                 num_waypoints: Optional[int] = None) -> Dict[str, dict]:
    """Pick one left, one right and one straight record: {direction: record}.

    Records without usable ``meta.waypoints`` or image are skipped. When a direction has no
    record beyond ``turn_deg`` the record turning furthest that way is used (a left demo is
    the leftmost drive), so three distinct demos come out of any three or more records.

    Raises:
        ValueError: fewer than three usable records.
    """
    usable = []
    for record in records:
        try:
            points = as_waypoints(record['meta']['waypoints'], name='meta.waypoints')
            images = record['images']
            image = images[0] if isinstance(images, list) else images
            if not isinstance(image, str):
                continue
        except (KeyError, TypeError, IndexError, ValueError):
            continue
        if num_waypoints is not None and len(points) != num_waypoints:
            continue
        path = Path(image)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        usable.append((heading_deg(points), str(path), points, record))
    if len(usable) < 3:
        need = '' if num_waypoints is None else f' of {num_waypoints} points'
        raise ValueError(f'baseline demos need at least 3 usable SFT records (with '
                         f'meta.waypoints{need} and an image), got {len(usable)}')
    usable.sort(key=lambda u: u[0])
    chosen: Dict[str, tuple] = {}
    groups = {'left': [u for u in usable if u[0] <= -turn_deg],
              'right': [u for u in usable if u[0] >= turn_deg],
              'straight': [u for u in usable if abs(u[0]) < turn_deg]}
    taken = set()
    fallbacks = {'left': usable, 'right': usable[::-1],
                 'straight': sorted(usable, key=lambda u: abs(u[0]))}
    for direction in ('straight', 'left', 'right'):
        group = [u for u in groups[direction] if id(u) not in taken]
        if group:
            pick = group[len(group) // 2]
        else:
            pick = next(u for u in fallbacks[direction] if id(u) not in taken)
        taken.add(id(pick))
        chosen[direction] = pick
    return {d: {**chosen[d][3], 'images': [chosen[d][1]], '_heading_deg': chosen[d][0]}
            for d in DIRECTIONS}


def load_demos(records_path, num_waypoints: Optional[int] = None,
               decimals: Optional[int] = None, turn_deg: float = DEFAULT_TURN_DEG
               ) -> List[Demo]:
    """Three ``(image_path, answer_text)`` demos (left, right, straight) from a records file.

    The answer is the record's completion text; with ``decimals`` its trajectory is rewritten
    from ``meta.waypoints`` at that precision.
    """
    path = Path(records_path)
    if not path.is_file():
        raise FileNotFoundError(f'baseline demo records {str(path)!r} not found: pass an SFT '
                                f'records file written by build_sft')
    picked = select_demos(iter_records(path), turn_deg=turn_deg, base_dir=path.parent,
                          num_waypoints=num_waypoints)
    demos = []
    for direction in DIRECTIONS:
        record = picked[direction]
        answer = _answer_text(record)
        if decimals is not None:
            description, _ = split_completion(answer)
            answer = format_completion(description, record['meta']['waypoints'], decimals)
        demos.append((record['images'][0], answer))
    return demos


def demos_for_prompt(demos: Sequence[Demo], mode: str, decimals: int) -> List[Demo]:
    """Demos rewritten for the planner's mode and precision (trajectory_only drops the text).

    Raises:
        ValueError: a demo answer without a readable trajectory.
    """
    check_mode(mode)
    out = []
    for index, (image, answer) in enumerate(demos):
        points = parse_trajectory_lenient(answer)
        if points is None:
            raise ValueError(f'baseline demo {index} has no readable trajectory: {answer!r:.80}')
        description, _ = split_completion(answer)
        if mode == 'trajectory_only':
            description = ''
        out.append((image, format_completion(description, np.asarray(points), decimals)))
    return out
