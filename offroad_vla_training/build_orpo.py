"""Build ORPO preference pairs (JSON lines) with geometry-aware hard negatives.

Examples::

    python -m offroad_vla_training.build_orpo --dataset /data/ORAD-3D --split training \\
        --out orpo_train.jsonl --lambda-geo 1.0
    python -m offroad_vla_training.build_orpo --dataset /data/ORAD-3D --split training \\
        --out orpo_train_zflip.jsonl --z-flip
    python -m offroad_vla_training.build_orpo --bag drive.mcap --out orpo_bag.jsonl

Each line: ``{"prompt", "chosen", "rejected", "images", "meta"}``; chosen = the (refined)
description + the ground truth, rejected = the same description + the trajectory of the same
sequence that maximises S(tau) (see :mod:`offroad_vla_training.preference`).
``meta.negative`` records the negative's timestamp, its score and its waypoints. With
``--z-flip`` every frame gets a second pair whose rejected trajectory is the ground truth with
its elevation mirrored (``z' = 2 z0 - z``, same XY); frames with a flat ground truth get none.

Frames are processed one sequence at a time: only that sequence's metadata (waypoints, text)
is held, never images.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
from typing import Dict, Optional, Sequence

import numpy as np

from offroad_vla_training.build_sft import Describer, make_describer
from offroad_vla_training.frames import SkipReport
from offroad_vla_training.preference import DEFAULT_LAMBDA_GEO, hard_negatives, z_flip
from offroad_vla_training.records import (add_source_arguments, atomic_output, check_arguments,
                                          drop, dumps, preference_record, progress,
                                          source_from_args, write_report)

# A mirrored profile closer than this (m, mean |dz|) to the original teaches nothing.
MIN_FLIP_DZ = 0.02


def _negative_meta(frame, kind, score_value, waypoints, lambda_geo, **extra) -> Dict:
    meta = {'kind': kind, 'sequence': frame.sequence, 'timestamp': frame.timestamp,
            'score': float(score_value), 'waypoints': np.asarray(waypoints).tolist()}
    if kind == 'hard':
        meta['lambda_geo'] = float(lambda_geo)
    meta.update(extra)
    return meta


def build_orpo(source, out, describer: Describer, lambda_geo: float = DEFAULT_LAMBDA_GEO,
               with_z_flip: bool = False, flip_pivot: str = 'start', decimals: int = 2,
               limit: Optional[int] = None, report: Optional[SkipReport] = None,
               show_progress: bool = True) -> Dict[str, object]:
    """Stream the source sequence by sequence into preference pairs at ``out`` (atomic)."""
    report = report if report is not None else SkipReport()
    written = flat_flips = 0
    start = time.perf_counter()
    frames_iter = progress(source.iter_frames(report=report), show_progress, 'orpo frames')
    with atomic_output(out) as handle:
        for _, group in itertools.groupby(frames_iter, key=lambda f: (f.split, f.sequence)):
            frames, texts, metas = [], [], []
            group = list(group)
            for frame, (text, meta) in zip(group, describer.many(group)):
                if text is None:
                    drop(report, frame.key, meta['reason'])
                    continue
                frames.append(frame)
                texts.append(text)
                metas.append(meta)
            if not frames:
                continue
            waypoints = np.stack([f.waypoints for f in frames])
            # Trajectory-only records have no text; the text condition applies to reason mode.
            has_text = np.array([bool(t) or describer.mode != 'reason' for t in texts])
            index, scores = hard_negatives(waypoints, lambda_geo, eligible=has_text)
            for i, frame in enumerate(frames):
                j = int(index[i])
                if j < 0:
                    drop(report, frame.key, 'no negative candidate in the sequence')
                    continue
                negative = frames[j]
                record = preference_record(
                    frame, texts[i], waypoints[j], mode=describer.mode, decimals=decimals,
                    negative=_negative_meta(negative, 'hard', scores[i], waypoints[j],
                                            lambda_geo),
                    **metas[i])
                handle.write(dumps(record) + '\n')
                written += 1
                if with_z_flip:
                    flipped = z_flip(frame.waypoints, flip_pivot)
                    dz = float(np.mean(np.abs(flipped[:, 2] - frame.waypoints[:, 2])))
                    if dz >= MIN_FLIP_DZ:
                        record = preference_record(
                            frame, texts[i], flipped, mode=describer.mode, decimals=decimals,
                            negative=_negative_meta(frame, 'z_flip', dz, flipped, lambda_geo,
                                                    pivot=flip_pivot),
                            **metas[i])
                        handle.write(dumps(record) + '\n')
                        written += 1
                    else:
                        flat_flips += 1
                if limit is not None and written >= limit:
                    break
            if limit is not None and written >= limit:
                break
    return {'records': written, 'seconds': time.perf_counter() - start, 'out': str(out),
            'source': source.describe(), 'skips': report.as_dict(),
            'lambda_geo': lambda_geo, 'z_flip': with_z_flip, 'z_flip_omitted_flat': flat_flips}


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='offroad_vla_build_orpo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_source_arguments(parser)
    parser.add_argument('--lambda-geo', type=float, default=DEFAULT_LAMBDA_GEO,
                        help='weight of the XY deviation in S(tau) (default %(default)s)')
    parser.add_argument('--z-flip', action='store_true',
                        help='also write a pair whose rejected trajectory is the mirrored '
                        'elevation of the ground truth')
    parser.add_argument('--flip-pivot', choices=('start', 'origin'), default='start',
                        help='z0 of the z-flip: first waypoint (start) or the ego (origin)')
    args = parser.parse_args(argv)
    check_arguments(parser, args)
    if not np.isfinite(args.lambda_geo) or args.lambda_geo < 0:
        parser.error(f'--lambda-geo must be a finite number >= 0, got {args.lambda_geo}')
    show = not args.no_progress
    try:
        source = source_from_args(args)
        describer = make_describer(args, source, show)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    report = SkipReport()
    summary = build_orpo(source, args.out, describer, lambda_geo=args.lambda_geo,
                         with_z_flip=args.z_flip, flip_pivot=args.flip_pivot,
                         decimals=args.decimals, limit=args.limit, report=report,
                         show_progress=show)
    print(report.summary(), file=sys.stderr)
    if args.z_flip:
        print(f'z-flip pairs omitted for flat ground truth: {summary["z_flip_omitted_flat"]}',
              file=sys.stderr)
    print(f'wrote {summary["records"]} pairs to {args.out} in {summary["seconds"]:.1f} s',
          file=sys.stderr)
    if args.report:
        write_report(args.report, summary)
    return 0 if summary['records'] else 1


if __name__ == '__main__':
    sys.exit(main())
