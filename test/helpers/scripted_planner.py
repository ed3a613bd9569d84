"""A planner test double whose behaviour the camera stream controls (no torch).

The mean of the image's top-left 8x8 block (the camera helper fills frames with one grey
value, which survives JPEG) picks the outcome, so a test decides per frame what happens:

- ``MARKER_RAISE`` (250): ``plan`` raises RuntimeError,
- ``MARKER_INVALID`` (128): a Plan without waypoints and with an error,
- ``MARKER_WRONG_COUNT`` (200): a Plan with 3 waypoints instead of ``num_waypoints``,
- ``MARKER_STALL`` (160): a valid Plan after ``stall_s`` seconds (a planner that hangs),
- anything else: a valid Plan with ``fixed_waypoints(num_waypoints)``.

The description carries the wall-clock time planning started (``start=<unix seconds>``), so
a test can tell how old the planned frame was at that moment.
"""
from __future__ import annotations

import re
import time
from typing import List, Sequence

import numpy as np

from offroad_vla_planner.plan import Plan

MARKER_RAISE = 250
MARKER_INVALID = 128
MARKER_WRONG_COUNT = 200
MARKER_STALL = 160
GOOD_MARKERS = (40, 70, 90)
_START_RE = re.compile(r'start=([0-9.]+)')


def fixed_waypoints(num_waypoints: int = 8) -> np.ndarray:
    """Model-frame waypoints (x right, y forward, z up) with a left curve and a climb."""
    i = np.arange(1, num_waypoints + 1, dtype=np.float64)
    return np.stack([-0.05 * i ** 2, 1.5 * i, 0.1 * i], axis=1)


def marker_of(image_rgb: np.ndarray) -> int:
    return int(round(float(image_rgb[:8, :8].mean())))


def start_time(description: str) -> float:
    """The planning start time a ScriptedPlanner wrote into ``description``."""
    match = _START_RE.search(description)
    if match is None:
        raise ValueError(f'no start=... in {description!r}')
    return float(match.group(1))


class ScriptedPlanner:
    """``plan`` sleeps ``delay_s`` (the model's time) and answers as the marker says."""

    def __init__(self, delay_s: float = 0.0, num_waypoints: int = 8,
                 stall_s: float = 0.0) -> None:
        self.delay_s = float(delay_s)
        self.num_waypoints = int(num_waypoints)
        self.stall_s = float(stall_s)

    def plan(self, image_rgb: np.ndarray) -> Plan:
        start = time.time()
        t0 = time.perf_counter()
        marker = marker_of(image_rgb)
        if self.delay_s:
            time.sleep(self.delay_s)
        if marker == MARKER_STALL:
            time.sleep(self.stall_s)
        description = (f'scripted plan start={start:.6f} marker={marker} '
                       f'size={image_rgb.shape[1]}x{image_rgb.shape[0]}')
        timings = {'preprocess_s': 0.0, 'generate_s': time.perf_counter() - t0,
                   'parse_s': 0.0, 'total_s': time.perf_counter() - t0}
        if marker == MARKER_RAISE:
            raise RuntimeError(f'scripted planner failure (marker {marker})')
        if marker == MARKER_INVALID:
            return Plan(description, None, raw_text=description, timings=timings,
                        error='scripted: no <trajectory> in the answer')
        if marker == MARKER_WRONG_COUNT:
            return Plan(description, fixed_waypoints(3), raw_text=description, timings=timings)
        return Plan(description, fixed_waypoints(self.num_waypoints), raw_text=description,
                    timings=timings)

    def plan_batch(self, images: Sequence[np.ndarray]) -> List[Plan]:
        return [self.plan(image) for image in images]
