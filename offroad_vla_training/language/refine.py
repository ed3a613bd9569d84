"""Offline, deterministic, action-aligned language refinement (DESIGN.md section 6).

The raw ORAD-3D captions describe weather and surface; the planner needs language that says
how the vehicle moves. This module rewrites each frame's description from the ground truth it
will be trained on, in two stages (the paper's refinement section):

Stage 1, joint inspection (:func:`motion_features`, :func:`obstacles_near_path`): from the
ground-truth XY path, its elevation profile and the occupancy near the path it reads the
turning direction, its strength and where it starts, the obstacles to keep clear of and on
which side, whether the ground goes uphill, downhill or stays level and where that
changes, and (for timed targets) whether the driver slows down, keeps the speed or speeds up
(:func:`speed_class`). Only words come out, never numbers.

Stage 2, scene-based normalisation (:class:`MotionPool`): what counts as a "sharp" turn or a
"steep" climb is relative. The pool holds the motion of every frame of the dataset; for a
frame it retrieves the ``k`` most similar drives from *other* sequences (similar travel
distance, i.e. speed, and similar motion in the other axis) and words the strength by the
frame's percentile among them. Absolute limits keep the words honest at the extremes, and a
pool-less refiner falls back to fixed thresholds.

Phrasing varies between several templates per slot, chosen by a hash of the frame key, so the
descriptions are not a fixed code; the choice is deterministic. An optional backend that asks
an OpenAI-compatible chat endpoint lives in :mod:`offroad_vla_training.language.refine_llm`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.data.frames import Frame
from offroad_vla_training.language.motion import (Motion, MotionPool, RefineConfig,
                                                  motion_features, obstacles_near_path,
                                                  obstacles_near_paths, slope_strength,
                                                  speed_class, turn_strength)
from offroad_vla_training.language.refine_obstacles import Obstacle
from offroad_vla_training.language.wording import (obstacle_sentence, pace_sentence, pick,
                                                   scene_sentence, sentence, slope_sentence,
                                                   turn_sentence)


@dataclass
class Refinement:
    """The refined text and the facts it was written from (for metadata and debugging)."""

    text: str
    motion: Motion
    turn_strength: Optional[str]
    slope_strength: str
    turn_percentile: Optional[float]
    slope_percentile: Optional[float]
    obstacles: Optional[List[Obstacle]] = None
    speed: Optional[str] = None

    def summary(self) -> Dict[str, object]:
        """Small JSON-able facts: direction, strengths, slope phases, speed, obstacles."""
        out = {'turn': self.motion.turn, 'turn_strength': self.turn_strength,
               'slope': self.motion.slope, 'slope_strength': self.slope_strength,
               'slope_phases': list(self.motion.phases)}
        if self.speed is not None:
            out['speed'] = self.speed
        if self.obstacles is not None:
            out['obstacles'] = [{'label': o.label, 'side': o.side} for o in self.obstacles[:2]]
        return out


def _timed(frame: Frame) -> Optional[float]:
    """The frame's waypoint interval, None for untimed ``local_path`` targets."""
    return None if frame.target == 'local_path' else frame.dt


class OfflineRefiner:
    """The default refiner: deterministic, no network, no model.

    Args:
        config: thresholds; pool: Stage 2 statistics (None: absolute strength bands);
        use_occupancy: read ``frame.occupancy_path`` for obstacles (Stage 1);
        use_caption: carry surface and light words over from the raw caption.
    """

    name = 'offline'

    def __init__(self, config: RefineConfig = RefineConfig(), pool: Optional[MotionPool] = None,
                 use_occupancy: bool = True, use_caption: bool = True):
        self.config = config
        self.pool = pool
        self.use_occupancy = use_occupancy
        self.use_caption = use_caption
        self.occupancy_errors = 0

    def fit(self, frames: Iterable[Frame]) -> 'OfflineRefiner':
        """Build the Stage 2 pool from frames (only their waypoints are used)."""
        self.pool = MotionPool.from_frames(frames, self.config)
        return self

    def describe_waypoints(self, waypoints, key: str, sequence: str = '', caption: str = '',
                           occupancy: Optional[np.ndarray] = None,
                           obstacles: Optional[List[Obstacle]] = None,
                           dt: Optional[float] = None) -> Refinement:
        """Refine from raw ingredients (what :meth:`describe` does for a frame): an
        ``occupancy`` grid, or the ``obstacles`` already found in it; ``dt`` for timed
        waypoints (None: untimed, no speed sentence)."""
        motion = motion_features(waypoints, self.config)
        tp, sp = self.pool.percentiles(motion, sequence) if self.pool is not None else (None,
                                                                                        None)
        if obstacles is None and occupancy is not None:
            obstacles = obstacles_near_path(waypoints, occupancy, self.config)
        return self._compose(key, caption, motion, tp, sp, obstacles,
                             speed_class(waypoints, dt, self.config))

    def _compose(self, key: str, caption: str, motion: Motion, tp: Optional[float],
                 sp: Optional[float], obstacles: Optional[List[Obstacle]],
                 speed: Optional[str]) -> Refinement:
        t_strength = (turn_strength(motion, tp, self.config)
                      if motion.turn in ('left', 'right') else None)
        s_strength = slope_strength(motion, sp, self.config)
        sentences = []
        scene = scene_sentence(caption, key) if self.use_caption and caption else None
        if scene:
            sentences.append(scene)
        sentences.append(turn_sentence(motion, t_strength, key))
        slope = slope_sentence(motion, s_strength, key, self.config)
        obstacle = obstacle_sentence(obstacles, key)
        tail = [slope] + ([obstacle] if obstacle else [])
        if obstacle and pick(key, 'order', (0, 1)):
            tail.reverse()
        sentences.extend(tail)
        # Last: the speed follows from what the sentences before it say (bends, grades).
        pace = pace_sentence(speed, key)
        if pace:
            sentences.append(pace)
        text = ' '.join(sentence(s) for s in sentences)
        return Refinement(text, motion, t_strength, s_strength, tp, sp, obstacles, speed)

    def describe(self, frame: Frame) -> Refinement:
        return self.describe_many([frame])[0]

    def describe_many(self, frames: Sequence[Frame]) -> List[Refinement]:
        """:meth:`describe` of several frames: the Stage 2 percentiles of a sequence's frames
        and the obstacles of all frames are looked up together."""
        n = len(frames)
        motions: List[Optional[Motion]] = [None] * n
        groups: Dict[str, List[int]] = {}
        for i, f in enumerate(frames):
            groups.setdefault(f.sequence, []).append(i)
        pct: List[Tuple[Optional[float], Optional[float]]] = [(None, None)] * n
        for sequence, index in groups.items():
            found = [motion_features(frames[i].waypoints, self.config) for i in index]
            if self.pool is not None:
                for i, p in zip(index, self.pool.percentiles_many(found, sequence)):
                    pct[i] = p
            for i, motion in zip(index, found):
                motions[i] = motion
        obstacles: List[Optional[List[Obstacle]]] = [None] * n
        if self.use_occupancy:
            with_grid = [i for i, f in enumerate(frames) if f.occupancy_path is not None]
            found_obstacles = obstacles_near_paths(
                [frames[i].waypoints for i in with_grid],
                [frames[i].occupancy_path for i in with_grid], self.config)
            for i, result in zip(with_grid, found_obstacles):
                obstacles[i] = result
                # An unreadable grid: no obstacle sentence rather than a lost frame.
                self.occupancy_errors += result is None
        return [self._compose(f.key, f.caption, motions[i], pct[i][0], pct[i][1], obstacles[i],
                              speed_class(f.waypoints, _timed(f), self.config))
                for i, f in enumerate(frames)]

    def refine(self, frame: Frame) -> str:
        return self.describe(frame).text
