"""Build SFT records (JSON lines, TRL prompt/completion with images) from ORAD-3D or a bag.

Examples::

    python -m offroad_vla_training.build_sft --dataset /data/ORAD-3D --split training \\
        --language refined --out sft_train.jsonl
    python -m offroad_vla_training.build_sft --dataset /data/ORAD-3D --split testing \\
        --language raw --target local_path --out sft_test_raw.jsonl
    python -m offroad_vla_training.build_sft --bag drive.mcap --image-topic /cam/image_raw \\
        --pose-topic /odom --out sft_bag.jsonl

With ``--language refined`` a first, geometry-only pass fits the Stage 2 statistics of the
refiner (no images, calibration or captions are read); the second pass writes the records.
Only per-frame motion features are held between the passes. The skip summary goes to stderr.
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

from offroad_vla_training.common.progress import progress
from offroad_vla_training.data.frames import Frame, SkipReport
from offroad_vla_training.data.sources import chunks, targets_of_frames
from offroad_vla_training.language.motion import MotionPool
from offroad_vla_training.records.cli import (add_source_arguments, atomic_output,
                                              bins_from_args, check_arguments,
                                              source_from_args, write_report)
from offroad_vla_training.records.format import dumps, sft_record


class Describer:
    """The description of a frame for the chosen language and mode (None: skip the frame)."""

    def __init__(self, language: str, mode: str, refiner=None):
        self.language, self.mode, self.refiner = language, mode, refiner

    def needs_refiner(self) -> bool:
        return self.mode == 'reason' and self.language == 'refined'

    def __call__(self, frame: Frame) -> Tuple[Optional[str], Dict[str, object]]:
        """``(text, meta)``; text None with meta['reason'] when the frame has no usable text."""
        return self.many([frame])[0]

    def many(self, frames: Sequence[Frame]) -> List[Tuple[Optional[str], Dict[str, object]]]:
        """``self(frame)`` for several frames (the offline refiner does them at once)."""
        if self.mode != 'reason':
            return [('', {'language': None}) for _ in frames]
        if self.language == 'raw':
            texts = [' '.join(frame.caption.split()) for frame in frames]
            return [(t, {'language': 'raw'}) if t else (None, {'reason': 'no caption'})
                    for t in texts]
        name = self.refiner.name
        describe_many = getattr(self.refiner, 'describe_many', None)
        if describe_many is not None:
            return [(r.text, {'language': 'refined', 'refiner': name, 'refine': r.summary()})
                    for r in describe_many(frames)]
        return [(self.refiner.refine(frame), {'language': 'refined', 'refiner': name})
                for frame in frames]


def fit_pool(source, refiner, show_progress: bool = True) -> MotionPool:
    """Stage 2 statistics from a geometry-only pass over the source."""
    config = getattr(refiner, 'config', None) or getattr(refiner.offline, 'config')
    iter_targets = getattr(source, 'iter_targets', None)
    batches = (iter_targets() if iter_targets is not None
               else targets_of_frames(source.iter_frames(report=SkipReport(), light=True)))
    pool = MotionPool(config)
    for sequence, _, waypoints in progress(batches, show_progress, 'refiner statistics',
                                           unit='batch'):
        pool.add_many(sequence, waypoints)
    refiner.pool = pool
    return pool


def make_describer(args: argparse.Namespace, source, show_progress: bool) -> Describer:
    from offroad_vla_training.language.refine_llm import load_settings, make_refiner

    describer = Describer(args.language, args.mode)
    if describer.needs_refiner():
        settings = load_settings(args.refine_config)
        describer.refiner = make_refiner(settings, backend=args.refiner)
        fit_pool(source, describer.refiner, show_progress)
    return describer


def source_and_describer(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """``(frame source, describer)`` of a builder's arguments; a bad one ends the command
    through ``parser.error`` with the reason."""
    try:
        source = source_from_args(args)
        return source, make_describer(args, source, not args.no_progress)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))


def sft_lines(frames: Sequence[Frame], describer: Describer, decimals: int = 2,
              limit: Optional[int] = None, bins=None
              ) -> Tuple[str, List[Tuple[str, str]], int]:
    """The records of ``frames`` as JSON lines (one string), the ``(key, reason)`` of the
    frames without a usable text, and how many records; at most ``limit`` records."""
    lines: List[str] = []
    dropped: List[Tuple[str, str]] = []
    for frame, (text, meta) in zip(frames, describer.many(frames)):
        if text is None:
            dropped.append((frame.key, meta['reason']))
            continue
        record = sft_record(frame, text, mode=describer.mode, decimals=decimals, bins=bins,
                            **meta)
        lines.append(dumps(record) + '\n')
        if limit is not None and len(lines) >= limit:
            break
    return ''.join(lines), dropped, len(lines)


def build_sft(source, out, describer: Describer, decimals: int = 2,
              limit: Optional[int] = None, report: Optional[SkipReport] = None,
              show_progress: bool = True, bins=None) -> Dict[str, object]:
    """The source's frames as SFT records at ``out`` (written atomically), streamed a chunk
    of frames at a time; ``bins`` (``compact.CompactBins``) writes the compact format."""
    report = report if report is not None else SkipReport()
    written = 0
    start = time.perf_counter()
    frames = progress(source.iter_frames(report=report), show_progress, 'sft records')
    with atomic_output(out) as handle:
        for chunk in chunks(frames):
            text, dropped, count = sft_lines(chunk, describer, decimals,
                                             None if limit is None else limit - written, bins)
            handle.write(text)
            for key, reason in dropped:
                report.drop(key, reason)
            written += count
            if limit is not None and written >= limit:
                break
    return {'records': written, 'seconds': time.perf_counter() - start, 'out': str(out),
            'source': source.describe(), 'skips': report.as_dict(),
            'compact_bins': None if bins is None else bins.to_dict()}


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='offroad_vla_build_sft', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_source_arguments(parser)
    args = parser.parse_args(argv)
    check_arguments(parser, args)
    show = not args.no_progress
    source, describer = source_and_describer(parser, args)
    try:
        bins = bins_from_args(args, source)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    report = SkipReport()
    summary = build_sft(source, args.out, describer, decimals=args.decimals, limit=args.limit,
                        report=report, show_progress=show, bins=bins)
    refiner = describer.refiner
    if refiner is not None and getattr(refiner, 'fallbacks', 0):
        summary['llm_fallbacks'] = refiner.fallbacks
        print(f'llm refiner: {refiner.fallbacks} of {refiner.calls} answers replaced by the '
              f'offline text (last error: {refiner.last_error})', file=sys.stderr)
    print(report.summary(), file=sys.stderr)
    print(f'wrote {summary["records"]} records to {args.out} in {summary["seconds"]:.1f} s',
          file=sys.stderr)
    if args.report:
        write_report(args.report, summary)
    return 0 if summary['records'] else 1
