"""Training records for TRL (conversational prompt/completion with images).

One JSON object per line. SFT (``build_sft``)::

    {"prompt": [system msg, user msg with {"type": "image"} and the instruction],
     "completion": [assistant msg "<description>\\n<trajectory>\\n[x,y,z],..."],
     "images": ["/abs/path/image.png"],
     "meta": {"dataset", "split", "sequence", "timestamp", "waypoints", "dt", ...}}

Preference pairs (``build_orpo``) have ``prompt``, ``chosen``, ``rejected`` (assistant message
lists), ``images`` and ``meta``. The prompt text comes only from
:mod:`offroad_vla_planner.prompting` and the completion text only from
:func:`offroad_vla_planner.trajectory.format_completion`, so training sees what the node sends.
Records reference images by path; nothing is decoded. A frame with a ``speed`` (a source
opened with ``ego_speed``) has it in its prompt and in ``meta`` (``speed``, ``speed_prompt``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from offroad_vla_planner.compact import CompactBins
from offroad_vla_planner.prompting import (SPEED_PROMPT, check_mode, completion_messages,
                                           prompt_messages)
from offroad_vla_planner.trajectory import DEFAULT_DECIMALS, DEFAULT_DT, format_completion
from offroad_vla_training.data.frames import Frame

# ---------------------------------------------------------------------------------------------
# Records (pure functions of a frame and its text)


def frame_meta(frame: Frame, **extra) -> Dict[str, object]:
    """The ``meta`` block: identity, exact ground truth and how it was made."""
    meta = {'dataset': frame.dataset, 'split': frame.split, 'sequence': frame.sequence,
            'timestamp': frame.timestamp,
            'waypoints': np.asarray(frame.waypoints, dtype=np.float64).tolist(),
            # local_path targets are spaced by distance, not time.
            'dt': None if frame.target == 'local_path' else float(frame.dt),
            'target': frame.target}
    if frame.speed is not None:
        meta.update(speed=float(frame.speed), speed_prompt=SPEED_PROMPT)
    meta.update(extra)
    return meta


def _prompt(frame: Frame, mode: str, decimals: int, bins: Optional[CompactBins]) -> List[dict]:
    return prompt_messages(mode, num_waypoints=len(frame.waypoints),
                           dt=frame.dt if frame.dt else DEFAULT_DT, decimals=decimals,
                           trajectory_format='text' if bins is None else 'compact',
                           speed=frame.speed)


def _format_meta(bins: Optional[CompactBins]) -> Dict[str, object]:
    """The trajectory format in ``meta`` (text records keep their earlier meta unchanged)."""
    return {} if bins is None else {'trajectory_format': 'compact',
                                    'compact_bins': bins.to_dict()}


def completion_text(description: str, waypoints, mode: str = 'reason',
                    decimals: int = DEFAULT_DECIMALS,
                    bins: Optional[CompactBins] = None) -> str:
    """The assistant text; trajectory-only answers carry no description. ``bins``: write the
    compact format (one token per coordinate) instead of the text format."""
    return format_completion(description if check_mode(mode) == 'reason' else '', waypoints,
                             decimals, bins=bins)


def sft_record(frame: Frame, description: str, mode: str = 'reason',
               decimals: int = DEFAULT_DECIMALS, bins: Optional[CompactBins] = None,
               **meta) -> Dict[str, object]:
    """One SFT record for ``frame``; ``meta`` entries are added to the record's meta."""
    return {'prompt': _prompt(frame, mode, decimals, bins),
            'completion': completion_messages(completion_text(description, frame.waypoints,
                                                              mode, decimals, bins)),
            'images': [os.path.abspath(frame.image_path)],
            'meta': frame_meta(frame, mode=mode, decimals=decimals, **_format_meta(bins),
                               **meta)}


def preference_record(frame: Frame, description: str, rejected_waypoints,
                      mode: str = 'reason', decimals: int = DEFAULT_DECIMALS,
                      bins: Optional[CompactBins] = None, **meta) -> Dict[str, object]:
    """One ORPO pair: chosen = text + ground truth, rejected = the same text + the negative."""
    return {'prompt': _prompt(frame, mode, decimals, bins),
            'chosen': completion_messages(completion_text(description, frame.waypoints, mode,
                                                          decimals, bins)),
            'rejected': completion_messages(completion_text(description, rejected_waypoints,
                                                            mode, decimals, bins)),
            'images': [os.path.abspath(frame.image_path)],
            'meta': frame_meta(frame, mode=mode, decimals=decimals, **_format_meta(bins),
                               **meta)}


def dumps(record: dict) -> str:
    """One compact JSON line (UTF-8 text, no spaces, shortest round-trip floats)."""
    return json.dumps(record, ensure_ascii=False, separators=(',', ':'), default=_plain)


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f'{type(value).__name__} is not JSON serialisable')
