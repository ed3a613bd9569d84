"""What a planner returns, and the interface the node relies on (no torch, no ROS).

The node only ever sees this interface, so it runs the real VLM planner and test doubles alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Protocol, Sequence

import numpy as np


@dataclass
class Plan:
    """One planning result.

    Attributes:
        description: the terrain-aware text the model wrote before the trajectory.
        waypoints: (N, 3) model-frame waypoints (x right, y forward, z up), or None when the
            answer held no valid trajectory (then ``error`` says why).
        raw_text: the model's whole answer.
        num_generated_tokens: tokens generated for this plan.
        timings: seconds, keys ``preprocess_s``, ``generate_s``, ``parse_s``, ``total_s``.
        error: why ``waypoints`` is None, else None.
    """

    description: str
    waypoints: Optional[np.ndarray]
    raw_text: str = ''
    num_generated_tokens: int = 0
    timings: Dict[str, float] = field(default_factory=dict)
    error: Optional[str] = None

    @property
    def valid(self) -> bool:
        return self.waypoints is not None and self.error is None


class Planner(Protocol):
    """Anything that turns an RGB image (H, W, 3) uint8 into a Plan.

    A planner whose prompt holds the vehicle's speed has ``ego_speed = True`` and is called
    ``plan(image, speed=v)`` (m/s); the node gives it the speed from odometry.
    """

    def plan(self, image_rgb: np.ndarray) -> Plan:
        ...

    def plan_batch(self, images: Sequence[np.ndarray]) -> List[Plan]:
        ...
