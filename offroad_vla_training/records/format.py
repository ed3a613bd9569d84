"""Training records for TRL (conversational prompt/completion with images), and frame sources.

One JSON object per line. SFT (``build_sft``)::

    {"prompt": [system msg, user msg with {"type": "image"} and the instruction],
     "completion": [assistant msg "<description>\\n<trajectory>\\n[x,y,z],..."],
     "images": ["/abs/path/image.png"],
     "meta": {"dataset", "split", "sequence", "timestamp", "waypoints", "dt", ...}}

Preference pairs (``build_orpo``) have ``prompt``, ``chosen``, ``rejected`` (assistant message
lists), ``images`` and ``meta``. The prompt text comes only from
:mod:`offroad_vla_planner.prompting` and the completion text only from
:func:`offroad_vla_planner.trajectory.format_completion`, so training sees what the node sends.

A *frame source* hides where frames come from: an ORAD-3D split (:class:`OradSource`) or a
rosbag2/MCAP log (:class:`BagSource`); both builders take either. Records reference images by
path; nothing is decoded.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import pickle
import sys
import tempfile
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.prompting import MODES, check_mode, completion_messages, prompt_messages
from offroad_vla_planner.trajectory import (DEFAULT_DECIMALS, DEFAULT_DT, DEFAULT_NUM_WAYPOINTS,
                                            format_completion)
from offroad_vla_training.data.frames import Frame, SkipReport

LANGUAGES = ('raw', 'refined')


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
    meta.update(extra)
    return meta


def _prompt(frame: Frame, mode: str, decimals: int) -> List[dict]:
    return prompt_messages(mode, num_waypoints=len(frame.waypoints),
                           dt=frame.dt if frame.dt else DEFAULT_DT, decimals=decimals)


def completion_text(description: str, waypoints, mode: str = 'reason',
                    decimals: int = DEFAULT_DECIMALS) -> str:
    """The assistant text; trajectory-only answers carry no description."""
    return format_completion(description if check_mode(mode) == 'reason' else '', waypoints,
                             decimals)


def sft_record(frame: Frame, description: str, mode: str = 'reason',
               decimals: int = DEFAULT_DECIMALS, **meta) -> Dict[str, object]:
    """One SFT record for ``frame``; ``meta`` entries are added to the record's meta."""
    return {'prompt': _prompt(frame, mode, decimals),
            'completion': completion_messages(completion_text(description, frame.waypoints,
                                                              mode, decimals)),
            'images': [os.path.abspath(frame.image_path)],
            'meta': frame_meta(frame, mode=mode, decimals=decimals, **meta)}


def preference_record(frame: Frame, description: str, rejected_waypoints,
                      mode: str = 'reason', decimals: int = DEFAULT_DECIMALS,
                      **meta) -> Dict[str, object]:
    """One ORPO pair: chosen = text + ground truth, rejected = the same text + the negative."""
    return {'prompt': _prompt(frame, mode, decimals),
            'chosen': completion_messages(completion_text(description, frame.waypoints, mode,
                                                          decimals)),
            'rejected': completion_messages(completion_text(description, rejected_waypoints,
                                                            mode, decimals)),
            'images': [os.path.abspath(frame.image_path)],
            'meta': frame_meta(frame, mode=mode, decimals=decimals, **meta)}


def drop(report: SkipReport, key: str, reason: str, category: Optional[str] = None) -> None:
    """Skip a frame the source already counted as kept."""
    report.kept -= 1
    report.skip(key, reason, category=category or reason.split(' (')[0])


# ---------------------------------------------------------------------------------------------
# Frame sources


class OradSource:
    """Frames of one ORAD-3D split (see :class:`offroad_vla_training.data.orad3d.OradDataset`)."""

    def __init__(self, root, split: str, target: str = 'poses',
                 num_waypoints: int = DEFAULT_NUM_WAYPOINTS, dt: float = DEFAULT_DT,
                 sequences: Optional[Sequence[str]] = None):
        from offroad_vla_training.data.orad3d import TARGETS, OradDataset

        if target not in TARGETS:
            raise ValueError(f'target must be one of {TARGETS}, got {target!r}')
        self.dataset = OradDataset(root)
        self.dataset.sequences(split)  # fail early, naming the splits present
        self.split, self.target = split, target
        self.num_waypoints, self.dt, self.sequences = num_waypoints, dt, sequences

    def describe(self) -> Dict[str, object]:
        return {'source': 'orad3d', 'root': str(self.dataset.root), 'split': self.split,
                'target': self.target}

    def iter_frames(self, report: Optional[SkipReport] = None, light: bool = False
                    ) -> Iterator[Frame]:
        return self.dataset.iter_frames(self.split, target=self.target,
                                        num_waypoints=self.num_waypoints, dt=self.dt,
                                        report=report, sequences=self.sequences, light=light)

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
                 workers: Optional[int] = None):
        try:
            from offroad_vla_training.data import bags  # noqa: F401  (optional, heavy)
        except ImportError as exc:
            raise ValueError(f'--bag needs offroad_vla_training.data.bags and its dependencies '
                             f'(rosbags, mcap): {exc}') from None
        self.bag, self.image_dir = Path(bag), Path(image_dir)
        self.image_topic, self.pose_topic = image_topic, pose_topic
        self.num_waypoints, self.dt, self.split = num_waypoints, dt, split
        self.png_level, self.workers = png_level, workers
        self._spool = None  # the first pass's frames, pickled one after the other
        self._count = 0
        self._skips: Optional[SkipReport] = None

    def describe(self) -> Dict[str, object]:
        return {'source': 'bag', 'bag': str(self.bag), 'image_dir': str(self.image_dir),
                'image_topic': self.image_topic, 'pose_topic': self.pose_topic}

    def iter_frames(self, report: Optional[SkipReport] = None, light: bool = False
                    ) -> Iterator[Frame]:
        """The bag's frames, counted and skipped in ``report`` (``light`` changes nothing:
        a geometry pass reads the bag as fully as the one after it would)."""
        report = report if report is not None else SkipReport()
        return self._read(report) if self._spool is None else self._replay(report)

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


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """The options both builders share: where frames come from and what the target is."""
    from offroad_vla_training.data.orad3d import TARGETS

    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument('--dataset', metavar='ROOT', help='ORAD-3D root (holds training/ ...)')
    group.add_argument('--bag', metavar='BAG', help='rosbag2 folder or .mcap/.db3 file')
    parser.add_argument('--split', help='ORAD-3D split (training, validation, testing); '
                        'for --bag the split name written into the records (default: bag)')
    parser.add_argument('--sequences', nargs='+', metavar='SEQ',
                        help='only these sequences of the split')
    parser.add_argument('--image-topic', help='--bag: camera topic (default: the only one)')
    parser.add_argument('--pose-topic', help='--bag: odometry/pose topic or /tf')
    parser.add_argument('--image-dir', help='--bag: where extracted images go '
                        '(default: OUT.images/ beside the output)')
    parser.add_argument('--png-level', default='stored', metavar='{stored,fast,1..9}',
                        help='--bag with raw Image: PNG compression of the extracted frames '
                        '(default stored: lossless and fastest, the size of the pixels; fast '
                        'or 1..9 give smaller files for one zlib pass per frame)')
    parser.add_argument('--workers', type=int, metavar='N',
                        help='--bag with raw Image: PNG encoding threads (default 2; 0: '
                        'encode in the reading thread)')
    parser.add_argument('--out', required=True, metavar='FILE.jsonl')
    parser.add_argument('--language', choices=LANGUAGES, default='refined',
                        help='raw scene_data captions or refined action-aligned text')
    parser.add_argument('--mode', choices=MODES, default='reason',
                        help='reason: description then trajectory; trajectory_only')
    parser.add_argument('--decimals', type=int, default=DEFAULT_DECIMALS)
    parser.add_argument('--num-waypoints', type=int, default=DEFAULT_NUM_WAYPOINTS)
    parser.add_argument('--dt', type=float, default=DEFAULT_DT)
    parser.add_argument('--target', choices=TARGETS, default='poses',
                        help='poses: time-sampled from poses.txt; local_path: the paper\'s '
                        'index-spaced trajectory_ins')
    parser.add_argument('--limit', type=int, help='stop after this many records')
    parser.add_argument('--refiner', choices=('offline', 'llm'),
                        help='refinement backend (default: from --refine-config, else offline)')
    parser.add_argument('--refine-config', metavar='YAML',
                        help='refinement settings (config/refine.yaml layout)')
    parser.add_argument('--report', metavar='FILE.json', help='also write the skip report here')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject inconsistent options with parser.error (exit code 2)."""
    if args.dataset and not args.split:
        parser.error('--dataset needs --split (training, validation or testing)')
    if args.bag and args.target != 'poses':
        parser.error('--bag supports only --target poses (a bag has no local_path)')
    if args.bag and args.sequences:
        parser.error('--sequences applies to --dataset only')
    if args.decimals < 0 or args.decimals > 6:
        parser.error(f'--decimals must be 0..6, got {args.decimals}')
    if args.num_waypoints < 1:
        parser.error(f'--num-waypoints must be >= 1, got {args.num_waypoints}')
    if not args.dt > 0:
        parser.error(f'--dt must be > 0, got {args.dt}')
    if args.limit is not None and args.limit < 1:
        parser.error(f'--limit must be >= 1, got {args.limit}')
    if args.workers is not None and args.workers < 0:
        parser.error(f'--workers must be >= 0, got {args.workers}')
    if args.bag:  # the PNG settings only matter for a bag (no bag reader import otherwise)
        from offroad_vla_training.data.bag_images import parse_png_level

        try:
            args.png_level = parse_png_level(args.png_level)
        except ValueError as exc:
            parser.error(str(exc))


def source_from_args(args: argparse.Namespace):
    """OradSource or BagSource from parsed arguments (ValueError for bad roots/splits)."""
    if args.dataset:
        return OradSource(args.dataset, args.split, target=args.target,
                          num_waypoints=args.num_waypoints, dt=args.dt, sequences=args.sequences)
    image_dir = args.image_dir or (str(Path(args.out)) + '.images')
    return BagSource(args.bag, image_dir, image_topic=args.image_topic,
                     pose_topic=args.pose_topic, num_waypoints=args.num_waypoints, dt=args.dt,
                     split=args.split or 'bag', png_level=args.png_level, workers=args.workers)


# ---------------------------------------------------------------------------------------------
# Output


def atomic_output(path):
    """A text file written via a temporary file in the same folder, fsync'd, then renamed.

    Readers never see a half-written file; on error the temporary file is removed and the old
    file (if any) is left as it was (``file_output.open_atomic``).
    """
    from offroad_vla_training.common.file_output import open_atomic

    return open_atomic(path, 'w', fsync=True)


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


def progress(iterable: Iterable, enabled: bool, desc: str, unit: str = 'frame') -> Iterable:
    """tqdm on stderr when enabled (and installed), else the iterable itself."""
    bar = progress_bar(None, enabled, desc, unit, iterable=iterable)
    return iterable if bar is None else bar


def progress_bar(total: Optional[int], enabled: bool, desc: str, unit: str = 'frame',
                 iterable: Optional[Iterable] = None):
    """A tqdm bar on stderr (to ``update`` by hand, or over ``iterable``), or None (disabled
    or not installed)."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5)


def write_report(path, summary: Dict[str, object]) -> None:
    with atomic_output(path) as handle:
        json.dump(summary, handle, indent=2, default=str)
        handle.write('\n')
