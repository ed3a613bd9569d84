"""What the two record builders (``build_sft``, ``build_orpo``) share: source options, their
checks, the source they name, and the atomic output and report files."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, Optional

from offroad_vla_planner.compact import (DEFAULT_BINS, TRAJECTORY_FORMATS, CompactBins,
                                         fit_bins, quantization_error)
from offroad_vla_planner.prompting import MODES
from offroad_vla_planner.trajectory import DEFAULT_DECIMALS, DEFAULT_DT, DEFAULT_NUM_WAYPOINTS
from offroad_vla_training.data.sources import BagSource, OradSource

LANGUAGES = ('raw', 'refined')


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
    parser.add_argument('--trajectory-format', choices=TRAJECTORY_FORMATS, default='text',
                        help='text: the paper\'s [x,y,z] digits; compact: one position token '
                        'per coordinate (fewer decoder passes per plan)')
    parser.add_argument('--compact-bins', type=int, default=DEFAULT_BINS, metavar='N',
                        help='compact format: bins per axis (default %(default)s), over ranges '
                        'fitted from this source\'s trajectories')
    parser.add_argument('--compact-bins-from', metavar='FILE',
                        help='compact format: reuse the bins of these records (.jsonl), of an '
                        'answer_format.json or of an adapter folder (e.g. ORPO pairs in the '
                        'bins of the SFT records)')
    parser.add_argument('--ego-speed', action='store_true',
                        help="put the vehicle's speed at the image time (from the poses) into "
                        'each prompt; the planner then needs it too (the node reads it from '
                        'odometry); frames without one are skipped')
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
    if args.trajectory_format != 'compact' and args.compact_bins_from:
        parser.error('--compact-bins-from needs --trajectory-format compact')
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
                          num_waypoints=args.num_waypoints, dt=args.dt, sequences=args.sequences,
                          ego_speed=args.ego_speed)
    image_dir = args.image_dir or (str(Path(args.out)) + '.images')
    return BagSource(args.bag, image_dir, image_topic=args.image_topic,
                     pose_topic=args.pose_topic, num_waypoints=args.num_waypoints, dt=args.dt,
                     split=args.split or 'bag', png_level=args.png_level, workers=args.workers,
                     ego_speed=args.ego_speed)


def read_bins(path) -> CompactBins:
    """The compact bins of a records file (its first record's meta), an answer_format.json or
    an adapter folder holding one.

    Raises:
        ValueError: the file holds no compact bins (names it).
    """
    from offroad_vla_planner.answer_format import FORMAT_FILE, read_format

    path = Path(path)
    if path.is_dir() or path.name == FORMAT_FILE:
        fmt = read_format(path if path.is_dir() else path.parent)
        if fmt is None or fmt.compact_bins is None:
            raise ValueError(f'{path} has no compact bins (no compact answer_format.json)')
        return fmt.compact_bins
    with open(path) as handle:
        for line in handle:
            if line.strip():
                bins = (json.loads(line).get('meta') or {}).get('compact_bins')
                if bins is None:
                    raise ValueError(f'{path}: its records are not in the compact format')
                return CompactBins.from_dict(bins)
    raise ValueError(f'{path} holds no records')


def bins_from_args(args: argparse.Namespace, source) -> Optional[CompactBins]:
    """The compact bins of a builder run (None for the text format): reused from
    ``--compact-bins-from``, else fitted on the source's trajectories (a geometry-only pass).
    Prints the quantisation error on stderr."""
    from offroad_vla_training.data.frames import SkipReport
    from offroad_vla_training.data.sources import targets_of_frames

    if args.trajectory_format != 'compact':
        return None
    iter_targets = getattr(source, 'iter_targets', None)
    batches = (iter_targets() if iter_targets is not None
               else targets_of_frames(source.iter_frames(report=SkipReport(), light=True)))
    trajectories = [w for _, _, waypoints in batches for w in waypoints]
    if args.compact_bins_from:
        bins = read_bins(args.compact_bins_from)
    else:
        bins = fit_bins(trajectories, args.compact_bins)
    if trajectories:
        err = quantization_error(bins, trajectories)
        ranges = ', '.join(f'{a} [{lo:g}, {hi:g}]' for a, (lo, hi) in zip('xyz', bins.ranges))
        print(f'compact format: {bins.count} bins per axis over {ranges}; quantisation error '
              f'mean |dx| {err["mean_abs_x_m"]:.3f} m, |dy| {err["mean_abs_y_m"]:.3f} m, '
              f'|dz| {err["mean_abs_z_m"]:.3f} m (max {err["max_abs_x_m"]:.3f} / '
              f'{err["max_abs_y_m"]:.3f} / {err["max_abs_z_m"]:.3f} m), '
              f'{100 * err["clamped_share"]:.2f} % of coordinates clamped', file=sys.stderr)
    return bins


def atomic_output(path):
    """A text file written via a temporary file in the same folder, fsync'd, then renamed.

    Readers never see a half-written file; on error the temporary file is removed and the old
    file (if any) is left as it was (``file_output.open_atomic``).
    """
    from offroad_vla_training.common.file_output import open_atomic

    return open_atomic(path, 'w', fsync=True)


def write_report(path, summary: Dict[str, object]) -> None:
    with atomic_output(path) as handle:
        json.dump(summary, handle, indent=2, default=str)
        handle.write('\n')
