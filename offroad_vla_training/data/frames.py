"""The record every data source yields (ORAD-3D folders, rosbag2 logs), and the skip report.

Converters (``build_sft``, ``build_orpo``, ``evaluate``) only see ``Frame`` objects, so an
ORAD-3D root and a user's bag go through the very same record code.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np


@dataclass(frozen=True)
class Calibration:
    """Pinhole camera: ``p_cam = RT @ [p_vehicle, 1]``, pixels = ``K @ p_cam`` / depth.

    ``RT`` maps model/vehicle-frame points (x right, y forward, z up) into the camera frame
    (OpenCV: x right, y down, z forward).
    """

    K: np.ndarray   # (3, 3)
    RT: np.ndarray  # (4, 4)
    lidar_R: Optional[np.ndarray] = None  # (3, 3)
    lidar_T: Optional[np.ndarray] = None  # (3,)

    def project(self, points) -> Tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) vehicle-frame points to (N, 2) pixels; also returns in-front mask."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = (self.RT[:3, :3] @ p.T + self.RT[:3, 3:4]).T
        in_front = cam[:, 2] > 1e-6
        depth = np.where(in_front, cam[:, 2], 1.0)
        pix = (self.K @ (cam / depth[:, None]).T).T[:, :2]
        return pix, in_front


@dataclass
class Frame:
    """One camera frame with its ground-truth future, in the model frame.

    Attributes:
        dataset: where it came from (``orad3d`` or ``bag``); split, sequence, timestamp (the
            13-digit ms string of ORAD-3D, also used for bag frames) identify it.
        image_path: the image file on disk (bag images are extracted to files once).
        waypoints: (N, 3) future positions at ``dt`` intervals (or along ``local_path``),
            model frame of this frame (x right, y forward, z up).
        caption: the raw language (``scene_data``), empty when the source has none.
        calib: camera calibration, when known.
        occupancy_path: the frame's occupancy file, when present.
        past: (M, 3) past positions in the same frame, when known.
        target: how ``waypoints`` was made (``poses`` time sampling or ``local_path``).
        speed: the vehicle's speed (m/s) at the image time, from its poses, when known (what
            odometry tells a planner on the vehicle; ``poses.window_speeds``).
    """

    dataset: str
    split: str
    sequence: str
    timestamp: str
    image_path: Path
    waypoints: np.ndarray
    dt: float = 0.5
    caption: str = ''
    calib: Optional[Calibration] = None
    occupancy_path: Optional[Path] = None
    past: Optional[np.ndarray] = None
    target: str = 'poses'
    speed: Optional[float] = None
    extra: Dict[str, object] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f'{self.split}_{self.sequence}_{self.timestamp}'


class SkipReport:
    """Counts and remembers frames a converter skipped, with the reason for each."""

    def __init__(self, keep: int = 50):
        self.counts: collections.Counter = collections.Counter()
        self.examples: List[Tuple[str, str]] = []
        self.kept = 0
        self._keep = keep

    def skip(self, key: str, reason: str, category: Optional[str] = None) -> None:
        self.counts[category or reason.split(':')[0]] += 1
        if len(self.examples) < self._keep:
            self.examples.append((key, reason))

    def keep(self) -> None:
        self.kept += 1

    def drop(self, key: str, reason: str, category: Optional[str] = None) -> None:
        """Skip a frame already counted as kept (a later stage found it unusable)."""
        self.kept -= 1
        self.skip(key, reason, category=category or reason.split(' (')[0])

    def add_skips(self, other: 'SkipReport') -> None:
        """Count the skips of ``other`` here too (its kept frames are not added)."""
        self.counts.update(other.counts)
        self.examples.extend(other.examples[:max(0, self._keep - len(self.examples))])

    @property
    def skipped(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        lines = [f'kept {self.kept} frames, skipped {self.skipped}']
        lines += [f'  {n:6d}  {reason}' for reason, n in self.counts.most_common()]
        lines += [f'  e.g. {key}: {reason}' for key, reason in self.examples[:10]]
        return '\n'.join(lines)

    def as_dict(self) -> dict:
        return {'kept': self.kept, 'skipped': self.skipped, 'by_reason': dict(self.counts),
                'examples': [{'key': k, 'reason': r} for k, r in self.examples]}
