"""Build ORPO preference pairs (JSON lines) with geometry-aware hard negatives.

Examples::

    python -m offroad_vla_training.build_orpo --dataset /data/ORAD-3D --split training \\
        --out orpo_train.jsonl
    python -m offroad_vla_training.build_orpo --dataset /data/ORAD-3D --split training \\
        --out orpo_train_zflip.jsonl --z-flip --min-dz 0.15 --exclude-s 3
    python -m offroad_vla_training.build_orpo --bag drive.mcap --out orpo_bag.jsonl

Each line: ``{"prompt", "chosen", "rejected", "images", "meta"}``; chosen = the (refined)
description + the ground truth, rejected = the same description + a trajectory of the same
scene that maximises S(tau) among the frames at least ``--exclude-s`` away in time whose mean
|dz| to the ground truth reaches ``--min-dz``; where none does, the z-flip of the ground truth
(``z' = 2 z0 - z``, same XY) if it differs that much, else the frame is skipped with a reason
(see :mod:`offroad_vla_training.records.preference`, which also says how the defaults were
measured).
``meta.negative`` records the negative's kind (``hard`` or ``z_flip``), whether it is the
fallback, its timestamp, score, waypoints and its mean |dz| (``dz``) and mean XY distance
(``dxy``) to the ground truth. With ``--z-flip`` every frame whose negative was retrieved gets
a second pair whose rejected trajectory is its z-flip (none for a flat ground truth).

The distribution of the negatives' dz and dxy (one per frame, the extra z-flips not counted)
and the number of fallbacks are printed and written to the ``--report`` JSON (``negatives``).
Frames stream through one sequence at a time: while a sequence's negatives are searched its
frames and texts wait in a temporary file, so memory holds only the sequence's trajectories
and timestamps (about 200 bytes a frame), never frames, texts or images.
"""
from __future__ import annotations

import argparse
import itertools
import pickle
from array import array
import sys
import tempfile
import time
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.common.progress import progress
from offroad_vla_training.data.frames import Frame, SkipReport
from offroad_vla_training.data.sources import chunks
from offroad_vla_training.records.build_sft import Describer, source_and_describer
from offroad_vla_training.records.cli import (add_source_arguments, atomic_output,
                                              bins_from_args, check_arguments, write_report)
from offroad_vla_training.records.format import dumps, preference_record
from offroad_vla_training.records.preference import (DEFAULT_EXCLUDE_S, DEFAULT_LAMBDA_GEO,
                                                     DEFAULT_MIN_DZ, FLIP_PIVOTS, SCENE_WINDOW_S,
                                                     distances, frame_times, negatives, z_flip)


def _negative_meta(sequence: str, timestamp: str, kind: str, fallback: bool, score: float,
                   dz: float, dxy: float, waypoints, **extra) -> Dict:
    meta = {'kind': kind, 'fallback': fallback, 'sequence': sequence, 'timestamp': timestamp,
            'score': float(score), 'dz': float(dz), 'dxy': float(dxy),
            'waypoints': np.asarray(waypoints).tolist()}
    meta.update(extra)
    return meta


def _spooled_sequences(frames: Iterable[Frame], describer: Describer, report: SkipReport,
                       spool) -> Iterator[Tuple[List[str], np.ndarray, np.ndarray]]:
    """For each sequence in turn: its frames with a usable text, described a chunk at a time
    and pickled as ``(frame, text, meta)`` into ``spool`` (from its start), then
    ``(timestamps, waypoints (n, N, 3), has_text (n,))`` of them. Frames without a text are
    dropped from ``report``. A sequence ends at the first frame of the next (as it streams).
    """
    for _, group in itertools.groupby(frames, key=lambda f: (f.split, f.sequence)):
        spool.seek(0)
        spool.truncate()
        stamps: List[str] = []
        waypoints: List[np.ndarray] = []  # one (n, N, 3) array per chunk of frames
        has_text = array('b')
        for chunk in chunks(group):
            kept = []
            for frame, (text, meta) in zip(chunk, describer.many(chunk)):
                if text is None:
                    report.drop(frame.key, meta['reason'])
                    continue
                pickle.dump((frame, text, meta), spool, protocol=pickle.HIGHEST_PROTOCOL)
                stamps.append(frame.timestamp)
                kept.append(frame.waypoints)
                # Trajectory-only records have no text; the text condition applies to reason
                # mode.
                has_text.append(bool(text) or describer.mode != 'reason')
            if kept:
                waypoints.append(np.stack(kept))
        if stamps:
            yield stamps, np.concatenate(waypoints), np.array(has_text, dtype=bool)


def distribution(values: Sequence[float]) -> Dict[str, Optional[float]]:
    """min / median / p90 / max of ``values`` (None each when empty)."""
    if not len(values):
        return {'min': None, 'median': None, 'p90': None, 'max': None}
    v = np.asarray(values, dtype=np.float64)
    return {'min': float(v.min()), 'median': float(np.median(v)),
            'p90': float(np.percentile(v, 90)), 'max': float(v.max())}


def build_orpo(source, out, describer: Describer, lambda_geo: float = DEFAULT_LAMBDA_GEO,
               min_dz: float = DEFAULT_MIN_DZ, exclude_s: float = DEFAULT_EXCLUDE_S,
               window_s: float = SCENE_WINDOW_S, with_z_flip: bool = False,
               flip_pivot: str = 'start', decimals: int = 2, limit: Optional[int] = None,
               report: Optional[SkipReport] = None,
               show_progress: bool = True, bins=None) -> Dict[str, object]:
    """Stream the source sequence by sequence into preference pairs at ``out`` (atomic);
    ``bins`` (``compact.CompactBins``) writes the compact format."""
    report = report if report is not None else SkipReport()
    written = flat_flips = 0
    kinds = {'hard': 0, 'z_flip': 0}
    dz_seen, dxy_seen = array('d'), array('d')
    settings = {'lambda_geo': float(lambda_geo), 'min_dz': float(min_dz),
                'exclude_s': float(exclude_s)}
    no_negative = (f'no negative (no candidate {exclude_s:g} s or more away reaches mean |dz| '
                   f'{min_dz:g} m, nor does the z-flip)')
    start = time.perf_counter()
    frames = progress(source.iter_frames(report=report), show_progress, 'orpo frames')
    with atomic_output(out) as handle, tempfile.TemporaryFile() as spool:
        for stamps, waypoints, has_text in _spooled_sequences(frames, describer, report, spool):
            found = negatives(waypoints, frame_times(stamps), lambda_geo=lambda_geo,
                              min_dz=min_dz, exclude_s=exclude_s, eligible=has_text,
                              window_s=window_s, pivot=flip_pivot)
            spool.seek(0)
            for i in range(len(stamps)):
                frame, text, meta = pickle.load(spool)
                kind = found.kind[i]
                if not kind:
                    report.drop(frame.key, no_negative)
                    continue
                extra = settings if kind == 'hard' else {'pivot': flip_pivot,
                                                         'min_dz': float(min_dz)}
                record = preference_record(
                    frame, text, found.waypoints[i], mode=describer.mode, decimals=decimals,
                    bins=bins,
                    negative=_negative_meta(frame.sequence, stamps[found.index[i]], kind,
                                            kind == 'z_flip', found.score[i], found.dz[i],
                                            found.dxy[i], found.waypoints[i], **extra),
                    **meta)
                handle.write(dumps(record) + '\n')
                written += 1
                kinds[kind] += 1
                dz_seen.append(float(found.dz[i]))
                dxy_seen.append(float(found.dxy[i]))
                if with_z_flip and kind == 'hard':
                    flipped = z_flip(frame.waypoints, flip_pivot)
                    dz = distances(flipped, frame.waypoints)[0]
                    if dz >= min_dz:
                        record = preference_record(
                            frame, text, flipped, mode=describer.mode, decimals=decimals,
                            bins=bins,
                            negative=_negative_meta(frame.sequence, frame.timestamp, 'z_flip',
                                                    False, dz, dz, 0.0, flipped,
                                                    pivot=flip_pivot, min_dz=float(min_dz)),
                            **meta)
                        handle.write(dumps(record) + '\n')
                        written += 1
                    else:
                        flat_flips += 1
                if limit is not None and written >= limit:
                    break
            if limit is not None and written >= limit:
                break
    return {'records': written, 'seconds': time.perf_counter() - start, 'out': str(out),
            'source': source.describe(), 'skips': report.as_dict(), **settings,
            'window_s': float(window_s), 'z_flip': with_z_flip, 'flip_pivot': flip_pivot,
            'z_flip_omitted_flat': flat_flips,
            'compact_bins': None if bins is None else bins.to_dict(),
            'negatives': {'pairs': kinds['hard'] + kinds['z_flip'], 'hard': kinds['hard'],
                          'fallback_z_flip': kinds['z_flip'], 'dz': distribution(dz_seen),
                          'dxy': distribution(dxy_seen)}}


def negatives_summary(summary: Dict[str, object]) -> str:
    """The lines build_orpo prints about its negatives."""
    neg = summary['negatives']

    def line(name, label):
        d = neg[name]
        if d['min'] is None:
            return f'  {label}: none'
        return (f'  {label} (m): min {d["min"]:.3f}, median {d["median"]:.3f}, '
                f'p90 {d["p90"]:.3f}, max {d["max"]:.3f}')

    return '\n'.join([
        f'negatives: {neg["pairs"]} ({neg["hard"]} retrieved, {neg["fallback_z_flip"]} z-flip '
        f'fallbacks); lambda_geo {summary["lambda_geo"]:g}, min mean |dz| '
        f'{summary["min_dz"]:g} m, exclusion {summary["exclude_s"]:g} s',
        line('dz', 'mean |dz| to the ground truth'),
        line('dxy', 'mean XY distance to the ground truth')])


def _non_negative(flag: str, value: float, positive: bool = False) -> Optional[str]:
    if not np.isfinite(value) or value < 0 or (positive and value == 0):
        return f'{flag} must be a finite number {">" if positive else ">="} 0, got {value}'
    return None


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='offroad_vla_build_orpo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_source_arguments(parser)
    parser.add_argument('--lambda-geo', type=float, default=DEFAULT_LAMBDA_GEO,
                        help='weight of the XY deviation in S(tau) (default %(default)s)')
    parser.add_argument('--min-dz', type=float, default=DEFAULT_MIN_DZ, metavar='M',
                        help='smallest mean |dz| (m) of a negative to the ground truth '
                        '(default %(default)s)')
    parser.add_argument('--exclude-s', type=float, default=DEFAULT_EXCLUDE_S, metavar='S',
                        help='candidates closer in time than this to the frame are not '
                        'negatives (default %(default)s)')
    parser.add_argument('--window-s', type=float, default=SCENE_WINDOW_S, metavar='S',
                        help='scene length: longer sequences (a bag) are cut into windows of '
                        'about this, and negatives come from the frame\'s window '
                        '(default %(default)s)')
    parser.add_argument('--z-flip', action='store_true',
                        help='also write, for each frame with a retrieved negative, a pair '
                        'whose rejected trajectory is the mirrored elevation of the ground truth')
    parser.add_argument('--flip-pivot', choices=FLIP_PIVOTS, default='start',
                        help='z0 of the z-flip: first waypoint (start) or the ego (origin)')
    args = parser.parse_args(argv)
    check_arguments(parser, args)
    for problem in (_non_negative('--lambda-geo', args.lambda_geo),
                    _non_negative('--min-dz', args.min_dz),
                    _non_negative('--exclude-s', args.exclude_s),
                    _non_negative('--window-s', args.window_s, positive=True)):
        if problem:
            parser.error(problem)
    show = not args.no_progress
    source, describer = source_and_describer(parser, args)
    try:
        bins = bins_from_args(args, source)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    report = SkipReport()
    summary = build_orpo(source, args.out, describer, lambda_geo=args.lambda_geo,
                         min_dz=args.min_dz, exclude_s=args.exclude_s, window_s=args.window_s,
                         with_z_flip=args.z_flip, flip_pivot=args.flip_pivot,
                         decimals=args.decimals, limit=args.limit, report=report,
                         show_progress=show, bins=bins)
    print(report.summary(), file=sys.stderr)
    print(negatives_summary(summary), file=sys.stderr)
    if args.z_flip:
        print(f'z-flip pairs omitted for flat ground truth: {summary["z_flip_omitted_flat"]}',
              file=sys.stderr)
    print(f'wrote {summary["records"]} pairs to {args.out} in {summary["seconds"]:.1f} s',
          file=sys.stderr)
    if args.report:
        write_report(args.report, summary)
    return 0 if summary['records'] else 1
