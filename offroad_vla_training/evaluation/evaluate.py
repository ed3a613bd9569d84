"""Evaluate a planner on ORAD-3D frames or a rosbag2 drive: predictions, the paper's metrics,
Markdown tables and pictures.

    # in-process, batched
    python -m offroad_vla_training.evaluate --dataset /data/ORAD-3D --split testing \\
        --model Qwen/Qwen3-VL-2B-Instruct --adapter runs/sft --out eval/sft
    # over DDS: the bag is replayed into a running planner_node and its Paths recorded
    python -m offroad_vla_training.evaluate --bag drive/ --model M --adapter A \\
        --through-node --out eval/node
    # a base model with in-context demos, parsed leniently (the paper's baselines)
    python -m offroad_vla_training.evaluate --dataset ROOT --model M \\
        --baseline records/train.jsonl --out eval/base
    # several runs in one table
    python -m offroad_vla_training.evaluate --compare eval/sft eval/node --out eval

Writes to ``--out``: ``predictions.jsonl`` (one row per frame: ground truth, prediction, text,
per-frame metrics), ``metrics.json`` (DESIGN.md section 5 through ``metrics.MetricsAccumulator``,
with the conventions, thresholds and counts used, the skip report and the run settings),
``results.md`` (the paper's two tables: L2 at 1/2/3 s, average and failure rate; S_trav and
S_z), ``plots/<key>_{xy,elevation,camera}.png`` for a spread of samples and ``summary.png``.

Python API: ``run_evaluation(args)`` (argv list or namespace) and ``evaluate_frames(frames,
predictions, out_dir, ...)`` for frames and predictions made elsewhere.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.numbers import fixed
from offroad_vla_training.common.progress import progress as with_progress
from offroad_vla_training.data.frames import Frame, SkipReport
from offroad_vla_training.evaluation.metrics import to_jsonable
from offroad_vla_training.evaluation.prediction import Prediction, read_rgb
from offroad_vla_training.evaluation.tables import compare_runs, results_markdown
from offroad_vla_training.evaluation.through_node import predict_through_node

# --------------------------------------------------------------------------------------------
# Arguments
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='offroad_vla_evaluate', description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group('frames')
    src.add_argument('--dataset', help='ORAD-3D root (with --split)')
    src.add_argument('--split', default='testing')
    src.add_argument('--target', default=None, choices=('poses', 'local_path'),
                     help='ground truth: timed poses or the local_path polyline (default: the '
                     "adapter's contract, else poses)")
    src.add_argument('--bag', help='rosbag2 directory, .db3 or .mcap file')
    src.add_argument('--image-topic', default=None)
    src.add_argument('--pose-topic', default=None)
    src.add_argument('--camera-xyz', type=float, nargs=3, default=(0.0, 0.0, 1.5),
                     help='camera mount in base_link for bags without a camera transform')
    src.add_argument('--camera-rpy', type=float, nargs=3, default=(0.0, 0.0, 0.0))
    src.add_argument('--max-frames', type=int, default=None,
                     help='evaluate this many frames, evenly spread over the set')
    src.add_argument('--num-waypoints', type=int, default=None,
                     help="default: the adapter's contract (answer_format.json), else 8")
    src.add_argument('--dt', type=float, default=None,
                     help="seconds between waypoints (default: the contract's, else 0.5)")
    model = p.add_argument_group('planner')
    model.add_argument('--model', help='base model: Hugging Face id or local folder')
    model.add_argument('--adapter', default=None, help='LoRA adapter folder')
    model.add_argument('--baseline', default=None, metavar='RECORDS',
                       help='SFT records to pick in-context demos from; lenient parsing')
    model.add_argument('--mode', default=None, choices=('reason', 'trajectory_only'),
                       help="default: the adapter's contract, else reason")
    model.add_argument('--decimals', type=int, default=None,
                       help="decimals of the trajectory text (default: the adapter's "
                            'contract, else 2)')
    model.add_argument('--trajectory-format', default=None, choices=('text', 'compact'),
                       help="how the trajectory is written (default: the adapter's "
                            'contract, else text; compact needs the bins of a contract)')
    model.add_argument('--image-max-pixels', type=int, default=None,
                       help="image budget (default: the contract's, else 65536)")
    model.add_argument('--image-min-pixels', type=int, default=None,
                       help="least pixels the processor resizes to (default: the contract's)")
    model.add_argument('--ego-speed', default=None, action=argparse.BooleanOptionalAction,
                       help="the vehicle's speed (from the frames' poses) in the prompt "
                       "(default: the adapter's contract, else off)")
    model.add_argument('--force-descriptions', default=None, metavar='RECORDS',
                       help='SFT records of the evaluated frames (reason mode): their '
                       'descriptions are forced in and only the trajectory is decoded '
                       '(teacher-forced language; frames without a record are left out)')
    model.add_argument('--allow-contract-mismatch', action='store_true',
                       help='accept settings that contradict the adapter\'s contract '
                       '(warned loudly; plans will suffer)')
    model.add_argument('--decoding', default='auto', choices=('auto', 'constrained', 'free'),
                       help='constrained trajectory grammar or free text; auto: free with '
                            '--baseline (the paper\'s protocol), constrained otherwise')
    model.add_argument('--device', default='auto')
    model.add_argument('--dtype', default='auto')
    model.add_argument('--max-new-tokens', type=int, default=None)
    model.add_argument('--batch-size', type=int, default=4)
    node = p.add_argument_group('through the node')
    node.add_argument('--through-node', action='store_true',
                      help='replay into a planner_node process and record its Paths')
    node.add_argument('--rate', type=float, default=1.0, help='replay speed factor')
    node.add_argument('--node-timeout', type=float, default=300.0,
                      help='seconds for the node to load its model and subscribe')
    node.add_argument('--step-timeout', type=float, default=120.0,
                      help='seconds to wait for the node to answer one frame')
    out = p.add_argument_group('output')
    out.add_argument('--out', required=True, help='output folder')
    out.add_argument('--name', default=None, help='method name in the tables')
    out.add_argument('--plots', type=int, default=12, help='samples to draw (0: none)')
    out.add_argument('--failure-threshold', type=float, default=2.0)
    out.add_argument('--compare', nargs='+', default=None, metavar='RUN',
                     help='only tabulate these earlier runs (folders with metrics.json)')
    out.add_argument('--no-progress', action='store_true')
    return p


def _check_args(args: argparse.Namespace) -> None:
    if args.compare:
        return
    if bool(args.dataset) == bool(args.bag):
        raise ValueError('give exactly one of --dataset ROOT or --bag BAG')
    if not args.model:
        raise ValueError('--model is required (a Hugging Face id or a local folder)')
    if args.through_node and args.baseline:
        raise ValueError('--baseline cannot go --through-node: planner_node has no in-context '
                         'demo parameter; evaluate baselines in-process')
    if args.through_node and args.allow_contract_mismatch:
        raise ValueError('--allow-contract-mismatch cannot go --through-node: planner_node '
                         'plans with the adapter\'s contract (it refuses a contradicting '
                         'setting and has no ego_speed parameter); evaluate in-process')
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f'--max-frames must be >= 1, got {args.max_frames}')
    if args.batch_size < 1:
        raise ValueError(f'--batch-size must be >= 1, got {args.batch_size}')


def run_name(args: argparse.Namespace) -> str:
    if args.name:
        return args.name
    base = Path(str(args.adapter or args.model).rstrip('/')).name or 'model'
    if args.baseline:
        base += ' (in-context)'
    if args.through_node:
        base += ' via node'
    return base


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------

def load_frames(args: argparse.Namespace, out: Path, report: SkipReport) -> tuple:
    """(frames, source description) from ``--dataset``/``--split`` or ``--bag``."""
    if args.dataset:
        from offroad_vla_training.data.orad3d import OradDataset

        dataset = OradDataset(args.dataset)
        frames = list(with_progress(dataset.iter_frames(args.split, target=args.target,
                                                        num_waypoints=args.num_waypoints,
                                                        dt=args.dt, report=report),
                                    not args.no_progress, f'reading {args.split}'))
        return frames, {'kind': 'orad3d', 'root': str(dataset.root), 'split': args.split,
                        'target': args.target}
    from offroad_vla_training.data.bags import read_bag_frames

    got = read_bag_frames(args.bag, out / 'images', image_topic=args.image_topic,
                          pose_topic=args.pose_topic, num_waypoints=args.num_waypoints,
                          dt=args.dt, report=report, camera_xyz=tuple(args.camera_xyz),
                          camera_rpy=tuple(args.camera_rpy), progress=not args.no_progress)
    source = {'kind': 'bag', **{k: v for k, v in got.info.items() if k != 'messages'},
              'messages': got.info.get('messages')}
    if got.error is not None:
        # The readable part is evaluated; the error is reported, not swallowed.
        print(f'offroad_vla_evaluate: warning: {got.error}', file=sys.stderr)
        source['error'] = str(got.error)
    return got.frames, source


def select_frames(frames: Sequence[Frame], max_frames: Optional[int]) -> List[Frame]:
    """At most ``max_frames`` frames, evenly spread (first and last included)."""
    frames = list(frames)
    if max_frames is None or len(frames) <= max_frames:
        return frames
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, max_frames)).astype(int))
    return [frames[i] for i in idx]


# --------------------------------------------------------------------------------------------
# Predictions: in-process
# --------------------------------------------------------------------------------------------

def resolve_contract(args: argparse.Namespace) -> dict:
    """Fill the unset contract settings of ``args`` from the adapter's (or model's)
    ``answer_format.json``; returns what the report records (source, contract, settings,
    and which settings were given).

    Raises:
        ValueError (answer_format.ContractMismatch): a given setting contradicts the contract.
    """
    from offroad_vla_planner import answer_format

    contract, where = answer_format.find_contract(args.adapter, args.model)
    # Each setting of the contract (answer_format.SETTINGS) is an option of the same name.
    given = {name: getattr(args, name) for name in answer_format.SETTINGS}
    settings = answer_format.resolve(contract, given, source=where,
                                     allow_mismatch=args.allow_contract_mismatch)
    args.given_settings = {k: v for k, v in given.items() if v is not None}
    for name, value in settings.items():
        setattr(args, name, value)
    return {'source': where, 'contract': None if contract is None else contract.to_dict(),
            'settings': settings, 'given': args.given_settings}


def make_planner(args: argparse.Namespace):
    from offroad_vla_planner.policy import VlaPlanner

    # Settings resolved from the contract are passed as given: they equal the contract's.
    return VlaPlanner(args.model, adapter=args.adapter, device=args.device, dtype=args.dtype,
                      num_waypoints=args.num_waypoints, mode=args.mode, dt=args.dt,
                      decimals=args.decimals, target=args.target,
                      max_pixels=args.image_max_pixels, min_pixels=args.image_min_pixels,
                      max_new_tokens=args.max_new_tokens, baseline_demos=args.baseline,
                      constrained=constrained_decoding(args),
                      allow_contract_mismatch=args.allow_contract_mismatch,
                      trajectory_format=args.trajectory_format, ego_speed=args.ego_speed)


def constrained_decoding(args: argparse.Namespace) -> bool:
    """Whether the planner decodes with the trajectory grammar (see ``--decoding``)."""
    if args.decoding == 'auto':
        return not args.baseline
    return args.decoding == 'constrained'


def record_descriptions(path: Union[str, Path]) -> Dict[tuple, str]:
    """{(sequence, timestamp): description} of SFT records (the text before the marker)."""
    from offroad_vla_planner.trajectory import split_completion
    from offroad_vla_training.common.jsonl import read_jsonl

    out = {}
    for record in read_jsonl(path):
        meta = record.get('meta') or {}
        text = ''.join(part.get('text', '') for message in record.get('completion') or ()
                       for part in message.get('content') or () if isinstance(part, dict))
        description, body = split_completion(text)
        if body is not None and description and 'sequence' in meta:
            out[(str(meta['sequence']), str(meta['timestamp']))] = description
    return out


def predict_in_process(planner, frames: Sequence[Frame], batch_size: int = 4,
                       progress: bool = True,
                       descriptions: Optional[Dict[tuple, str]] = None
                       ) -> Dict[str, Prediction]:
    """Batched ``plan_batch`` over the frames' images; {frame key: Prediction}.

    ``descriptions`` ({(sequence, timestamp): text}, every frame's) are forced in before the
    trajectory (``VlaPlanner.plan_batch``). A planner with ``ego_speed`` gets each frame's
    speed; a frame without one fails.
    """
    ego_speed = getattr(planner, 'ego_speed', False)
    out: Dict[str, Prediction] = {}
    batches = [frames[i:i + batch_size] for i in range(0, len(frames), batch_size)]
    for batch in with_progress(batches, progress, 'planning', unit='batch'):
        images, ok = [], []
        for frame in batch:
            if ego_speed and frame.speed is None:
                out[frame.key] = Prediction(None, error='no speed at the image time (the '
                                            'planner needs it: ego_speed)')
                continue
            try:
                images.append(read_rgb(frame.image_path))
                ok.append(frame)
            except ValueError as exc:
                out[frame.key] = Prediction(None, error=str(exc))
        if not images:
            continue
        speeds = {'speeds': [f.speed for f in ok]} if ego_speed else {}
        try:
            if descriptions is None:
                plans = planner.plan_batch(images, **speeds)
            else:
                plans = planner.plan_batch(images, [
                    descriptions[(f.sequence, str(f.timestamp))] for f in ok], **speeds)
        except Exception as exc:  # a failing batch fails its frames, not the run
            for frame in ok:
                out[frame.key] = Prediction(None, error=f'planner raised {type(exc).__name__}: '
                                                        f'{exc}')
            continue
        for frame, plan in zip(ok, plans):
            out[frame.key] = Prediction.from_plan(plan)
    return out


# --------------------------------------------------------------------------------------------
# Scoring, files, plots
# --------------------------------------------------------------------------------------------

def evaluate_frames(frames: Sequence[Frame], predictions: Dict[str, Prediction], out_dir,
                    name: str = 'run', run_info: Optional[dict] = None,
                    report: Optional[SkipReport] = None, num_plots: int = 12,
                    failure_threshold: float = 2.0, progress: bool = True) -> dict:
    """Score predictions against the frames and write every output into ``out_dir``.

    A frame without a prediction counts as a failure (no valid trajectory). Returns the
    content of ``metrics.json`` plus ``outputs`` (the files written).
    """
    from offroad_vla_training.data.occupancy import load_occupancy
    from offroad_vla_training.evaluation import plots
    from offroad_vla_training.evaluation.metrics import MetricsAccumulator

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dt = frames[0].dt if frames else 0.5
    acc = MetricsAccumulator(dt=dt, failure_threshold=failure_threshold)
    rows = []
    occupancy_errors = 0
    for frame in with_progress(frames, progress, 'scoring'):
        pred = predictions.get(frame.key) or Prediction(None, error='no answer')
        occupancy = None
        if frame.occupancy_path is not None:
            try:
                occupancy = load_occupancy(frame.occupancy_path)
            except (ValueError, OSError):
                occupancy_errors += 1
        per_frame = acc.add(pred.waypoints, frame.waypoints, occupancy=occupancy, key=frame.key)
        rows.append({
            'key': frame.key, 'dataset': frame.dataset, 'split': frame.split,
            'sequence': frame.sequence, 'timestamp': frame.timestamp,
            'image': str(frame.image_path), 'gt': frame.waypoints, 'speed': frame.speed,
            'pred': pred.waypoints, 'description': pred.description,
            'raw_text': pred.raw_text, 'error': pred.error, 'timings': pred.timings,
            'num_generated_tokens': pred.num_generated_tokens,
            **{k: v for k, v in per_frame.items() if k != 'key'}})
    result = acc.result()
    result['num_occupancy_unreadable'] = occupancy_errors
    outputs = [out / 'predictions.jsonl', out / 'metrics.json', out / 'results.md']
    write_text_atomic(out / 'predictions.jsonl',
                      ''.join(json.dumps(to_jsonable(r)) + '\n' for r in rows))
    content = {'name': name, 'run': run_info or {}, 'metrics': result,
               'skips': report.as_dict() if report is not None else None}
    write_text_atomic(out / 'metrics.json', json.dumps(to_jsonable(content), indent=1))
    write_text_atomic(out / 'results.md', results_markdown([(name, result)], run_info, report))

    plotted = []
    if num_plots > 0 and rows:
        picks = np.unique(np.round(np.linspace(0, len(rows) - 1, min(num_plots, len(rows))))
                          .astype(int))
        for i in with_progress(picks, progress, 'plots', unit='sample'):
            row, frame = rows[i], frames[i]
            plotted.append(plot_sample(frame, row, out / 'plots'))
        for sample in plotted:
            outputs += [Path(p) for p in sample['files']]
    rows_json = [to_jsonable(r) for r in rows]
    plots.plot_summary(rows_json, to_jsonable(result), out / 'summary.png', title=name)
    outputs.append(out / 'summary.png')
    content['outputs'] = [str(p) for p in outputs]
    content['plotted'] = plotted
    return content


def plot_sample(frame: Frame, row: dict, folder: Path) -> dict:
    """XY, elevation and camera-image pictures of one frame; their files and drawn pixels."""
    from offroad_vla_training.evaluation import plots

    folder.mkdir(parents=True, exist_ok=True)
    gt, pred = frame.waypoints, row['pred']
    title = f'{frame.key}  final L2 ' + (f'{row["final_l2"]:.2f} m' if row.get('final_l2')
                                         is not None else 'n/a')
    sample = {'key': frame.key, 'files': [], 'pixels': {}}
    xy = plots.plot_xy(gt, pred, folder / f'{frame.key}_xy.png', title=title)
    elev = plots.plot_elevation(gt, pred, folder / f'{frame.key}_elevation.png', title=title)
    sample['files'] += [xy['path'], elev['path']]
    sample['pixels'].update(xy=xy['pixels'], elevation=elev['pixels'])
    if frame.calib is not None:
        try:
            cam = plots.plot_on_image(frame.image_path, frame.calib, gt, pred,
                                      folder / f'{frame.key}_camera.png')
            sample['files'].append(cam['path'])
            sample['pixels']['camera'] = cam['pixels']
        except ValueError as exc:
            sample['camera_error'] = str(exc)
    return sample


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------

def run_evaluation(args: Union[argparse.Namespace, Sequence[str], None] = None) -> dict:
    """Run one evaluation (or a comparison) as the CLI would; returns the metrics.json content
    (with ``outputs``), or ``{'comparison': markdown}`` for ``--compare``.

    Raises:
        ValueError: bad arguments (named) or unreadable inputs.
    """
    if not isinstance(args, argparse.Namespace):
        args = build_parser().parse_args(args)
    _check_args(args)
    if args.compare:
        return {'comparison': compare_runs(args.compare, args.out)}
    out = Path(args.out)
    contract = resolve_contract(args)
    if args.force_descriptions and (args.mode != 'reason' or args.baseline
                                    or not constrained_decoding(args)):
        raise ValueError('--force-descriptions needs reason mode with constrained decoding '
                         f'and no --baseline (mode is {args.mode!r})')
    out.mkdir(parents=True, exist_ok=True)
    report = SkipReport()
    frames, source = load_frames(args, out, report)
    selected = select_frames(frames, args.max_frames)
    descriptions = None
    if args.force_descriptions:
        descriptions = record_descriptions(args.force_descriptions)
        described = [f for f in selected if (f.sequence, str(f.timestamp)) in descriptions]
        print(f'forced descriptions from {args.force_descriptions}: {len(described)} of '
              f'{len(selected)} frames have one', file=sys.stderr)
        selected = described
    if not selected:
        raise ValueError(f'no usable frames to evaluate:\n{report.summary()}')
    run_info = {'model': args.model, 'adapter': args.adapter, 'baseline': args.baseline,
                'mode': args.mode, 'constrained_decoding': constrained_decoding(args),
                'through_node': bool(args.through_node), 'source': source,
                'num_frames_available': len(frames), 'num_frames_evaluated': len(selected),
                'num_waypoints': args.num_waypoints, 'dt': args.dt, 'contract': contract,
                'forced_descriptions': args.force_descriptions}
    t0 = time.perf_counter()
    if args.through_node:
        predictions, node_info = predict_through_node(args, selected, source, out)
        run_info['node'] = node_info
    else:
        planner = make_planner(args)
        predictions = predict_in_process(planner, selected, args.batch_size,
                                         progress=not args.no_progress,
                                         descriptions=descriptions)
    run_info['planning_s'] = time.perf_counter() - t0
    return evaluate_frames(selected, predictions, out, name=run_name(args), run_info=run_info,
                           report=report, num_plots=args.plots,
                           failure_threshold=args.failure_threshold,
                           progress=not args.no_progress)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console script ``offroad_vla_evaluate``."""
    from offroad_vla_training.data.bags import BagReadError

    try:
        result = run_evaluation(argv)
    except (ValueError, FileNotFoundError, BagReadError, RuntimeError) as exc:
        print(f'offroad_vla_evaluate: error: {exc}', file=sys.stderr)
        return 2
    if 'comparison' in result:
        print(result['comparison'])
        return 0
    metrics = result['metrics']
    l2 = metrics['l2']['window']
    print(f'{metrics["num_frames"]} frames: L2 avg {fixed(l2["avg"])} m, failure rate '
          f'{fixed(metrics["failure_rate"], 2, 100.0)} %, S_trav '
          f'{fixed(metrics["s_trav"]["mean"], 3)}, S_z {fixed(metrics["s_z"]["mean"], 3)}; '
          f'outputs in {result["outputs"][0].rsplit("/", 1)[0]}')
    return 1 if result['run'].get('source', {}).get('error') else 0
