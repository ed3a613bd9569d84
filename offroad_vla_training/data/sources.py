"""Frame sources: where frames come from, hidden behind one interface.

An ORAD-3D split (:class:`OradSource`) or a rosbag2/MCAP log (:class:`BagSource`); both record
builders and the refiner's geometry pass take either.
"""
from __future__ import annotations

import itertools
import pickle
import tempfile
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.trajectory import DEFAULT_DT, DEFAULT_NUM_WAYPOINTS
from offroad_vla_training.data.frames import Frame, SkipReport


def speed_frames(frames: Iterable[Frame], ego_speed: bool, report: Optional[SkipReport]
                 ) -> Iterator[Frame]:
    """The frames with their speed for records that put it in the prompt (``ego_speed``;
    a frame without one is skipped and reported), else with it cleared."""
    for frame in frames:
        if not ego_speed:
            frame.speed = None
        elif frame.speed is None:
            if report is not None:
                report.drop(frame.key, 'no speed at the image time (needs poses around it)',
                            category='no speed')
            continue
        yield frame


class OradSource:
    """Frames of one ORAD-3D split (see :class:`offroad_vla_training.data.orad3d.OradDataset`);
    ``ego_speed`` keeps each frame's speed for the prompt (``speed_frames``)."""

    def __init__(self, root, split: str, target: str = 'poses',
                 num_waypoints: int = DEFAULT_NUM_WAYPOINTS, dt: float = DEFAULT_DT,
                 sequences: Optional[Sequence[str]] = None, ego_speed: bool = False):
        from offroad_vla_training.data.orad3d import TARGETS, OradDataset

        if target not in TARGETS:
            raise ValueError(f'target must be one of {TARGETS}, got {target!r}')
        self.dataset = OradDataset(root)
        self.dataset.sequences(split)  # fail early, naming the splits present
        self.split, self.target = split, target
        self.num_waypoints, self.dt, self.sequences = num_waypoints, dt, sequences
        self.ego_speed = bool(ego_speed)

    def describe(self) -> Dict[str, object]:
        return {'source': 'orad3d', 'root': str(self.dataset.root), 'split': self.split,
                'target': self.target, 'ego_speed': self.ego_speed}

    def iter_frames(self, report: Optional[SkipReport] = None, light: bool = False
                    ) -> Iterator[Frame]:
        return speed_frames(self.dataset.iter_frames(
            self.split, target=self.target, num_waypoints=self.num_waypoints, dt=self.dt,
            report=report, sequences=self.sequences, light=light), self.ego_speed, report)

    def iter_targets(self) -> Iterator[Tuple[str, List[str], np.ndarray]]:
        """``(sequence, keys, waypoints (F, N, 3))`` per sequence, geometry only (a cheap
        first pass; see :meth:`OradDataset.iter_targets`). ``local_path`` targets read one
        file per frame, so they come from a light frame pass."""
        if self.target == 'poses':
            yield from self.dataset.iter_targets(self.split, self.num_waypoints, self.dt,
                                                 self.sequences)
            return
        yield from targets_of_frames(self.iter_frames(SkipReport(), light=True))


def chunks(frames: Iterable[Frame], size: Optional[int] = 256) -> Iterator[List[Frame]]:
    """Consecutive frames of one sequence, at most ``size`` at a time (None: no limit)."""
    chunk: List[Frame] = []
    for frame in frames:
        if chunk and (len(chunk) == size or frame.sequence != chunk[0].sequence):
            yield chunk
            chunk = []
        chunk.append(frame)
    if chunk:
        yield chunk


def targets_of_frames(frames: Iterable[Frame]) -> Iterator[Tuple[str, List[str], np.ndarray]]:
    """Consecutive frames of one sequence (and waypoint count) as target batches of at most
    ``chunks``' size (a long bag streams through)."""
    for chunk in chunks(frames):
        for _, group in itertools.groupby(chunk, key=lambda f: np.shape(f.waypoints)):
            group = list(group)
            yield (group[0].sequence, [f.key for f in group],
                   np.stack([np.asarray(f.waypoints, dtype=np.float64) for f in group]))


class BagSource:
    """Frames of a rosbag2/MCAP log (``offroad_vla_training.bags.iter_bag_frames``).

    The bag is read once, streaming, its images extracted into ``image_dir``: the frames
    (metadata only) and the skips of that first full pass wait in a temporary file, and later
    passes (the records after the refiner's geometry pass) replay them instead of reading and
    decoding the bag again. ``png_level`` and ``workers`` (PNG setting and encoding threads for
    raw images) go to ``iter_bag_frames``.
    """

    def __init__(self, bag, image_dir, image_topic: Optional[str] = None,
                 pose_topic: Optional[str] = None, num_waypoints: int = DEFAULT_NUM_WAYPOINTS,
                 dt: float = DEFAULT_DT, split: str = 'bag', png_level=0,
                 workers: Optional[int] = None, ego_speed: bool = False):
        try:
            from offroad_vla_training.data import bags  # noqa: F401  (optional, heavy)
        except ImportError as exc:
            raise ValueError(f'--bag needs offroad_vla_training.data.bags and its dependencies '
                             f'(rosbags, mcap): {exc}') from None
        self.bag, self.image_dir = Path(bag), Path(image_dir)
        self.image_topic, self.pose_topic = image_topic, pose_topic
        self.num_waypoints, self.dt, self.split = num_waypoints, dt, split
        self.png_level, self.workers = png_level, workers
        self.ego_speed = bool(ego_speed)
        self._spool = None  # the first pass's frames, pickled one after the other
        self._count = 0
        self._skips: Optional[SkipReport] = None

    def describe(self) -> Dict[str, object]:
        return {'source': 'bag', 'bag': str(self.bag), 'image_dir': str(self.image_dir),
                'image_topic': self.image_topic, 'pose_topic': self.pose_topic,
                'ego_speed': self.ego_speed}

    def iter_frames(self, report: Optional[SkipReport] = None, light: bool = False
                    ) -> Iterator[Frame]:
        """The bag's frames, counted and skipped in ``report`` (``light`` changes nothing:
        a geometry pass reads the bag as fully as the one after it would)."""
        report = report if report is not None else SkipReport()
        return speed_frames(self._read(report) if self._spool is None
                            else self._replay(report), self.ego_speed, report)

    def _read(self, report: SkipReport) -> Iterator[Frame]:
        from offroad_vla_training.data.bags import iter_bag_frames

        spool, first, count = tempfile.TemporaryFile(), SkipReport(), 0
        for frame in iter_bag_frames(self.bag, self.image_dir, self.image_topic,
                                     self.pose_topic, num_waypoints=self.num_waypoints,
                                     dt=self.dt, report=first, split=self.split, strict=False,
                                     png_level=self.png_level, workers=self.workers):
            pickle.dump(frame, spool, protocol=pickle.HIGHEST_PROTOCOL)
            count += 1
            report.keep()
            yield frame
        report.add_skips(first)
        # Kept only once the pass is complete (a consumer may stop early).
        self._spool, self._count, self._skips = spool, count, first

    def _replay(self, report: SkipReport) -> Iterator[Frame]:
        self._spool.seek(0)
        for _ in range(self._count):
            report.keep()
            yield pickle.load(self._spool)
        report.add_skips(self._skips)
