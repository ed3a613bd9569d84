"""What a planner answered for a frame, and the frame's image as the planner gets it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np


@dataclass
class Prediction:
    """What a planner answered for one frame (waypoints in the model frame, or None)."""

    waypoints: Optional[np.ndarray]
    description: str = ''
    raw_text: str = ''
    error: Optional[str] = None
    timings: Dict[str, float] = field(default_factory=dict)
    num_generated_tokens: int = 0

    @classmethod
    def from_plan(cls, plan) -> 'Prediction':
        return cls(waypoints=plan.waypoints if plan.valid else None,
                   description=plan.description, raw_text=plan.raw_text,
                   error=plan.error, timings=dict(plan.timings or {}),
                   num_generated_tokens=int(plan.num_generated_tokens))


def read_rgb(path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f'cannot read image {path}')
    return np.ascontiguousarray(bgr[..., ::-1])
