"""The whole method end to end on the embedded synthetic world (the README's ``make demo``).

    python -m offroad_vla_training.demo [--out demo_output] [--scale full|tiny]
        [--force STAGE ...] [--fresh] [--seeds N]

Stages, each cached in ``OUT/stages/<stage>.json`` and reused on a re-run unless its settings
changed or it is forced:

1. ``world``: a synthetic world in the ORAD-3D layout: many short drives per split (so a model
   must read the image rather than recognise the drive), left and right turns in balance, the
   speed set by what the driver sees; plus a few longer held-out drives as rosbag2 MCAP bags
   for the node.
2. ``records``: raw-language and refined-language SFT records, ORPO pairs with geometry-aware
   hard negatives (training split), and the generic pretraining records.
3. ``base``: a small random Qwen3-VL (byte-level vocabulary, digits single tokens)
   pretrained from scratch on the world's training images with generic tasks that are never
   the planning target but give it what a real VLM has: reading positions in the image
   (track edges at image rows, how high the track reaches, the track's shape in words),
   locating objects in metres, counting, and captions (``PRETRAIN_TASKS``; the stage info
   says what it was taught). The planning skill must come from the adapters.
4. ``adapters``: the arms, LoRA on the decoder only or every weight (``arm_modules``), equal
   budgets (every arm the same steps and the same number of supervised examples; an ORPO pair
   counts once): SFT on raw language, SFT on refined language, terrain-aware ORPO from the
   base model (as the paper's authors did) and ORPO from the SFT-refined arm, all in
   ``arm_format`` (the paper's text or the compact one-token-per-coordinate format), plus SFT
   on refined language in the other format; ``--seeds N`` trains each N times. With
   ``ego_speed`` every planning prompt ends with the vehicle's speed.
5. ``evaluate``: every model on the held-out testing split, in-process: the untrained
   (random) model, the base model with the paper's in-context protocol and plain, and every
   arm (every seed).
6. ``node``: ``planner_node`` with the ORPO adapter as its own process; the node's bags are
   replayed into it over DDS (loopback only) and its Paths and descriptions recorded and scored.
7. ``report``: ``OUT/REPORT.md`` with the paper's two tables, the image-blind floors,
   conventions, timings, figures and training curves.

Each heavy stage runs as a child process (two at a time where they are independent), with its
log in ``OUT/logs``; a failing stage stops the demo with its name and the end of its log.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.jsonl import iter_jsonl, read_json
from offroad_vla_training.evaluation.report import eval_dir

from offroad_vla_training.demo.jobs import Job, StageFailed, module, run_jobs, say
from offroad_vla_training.demo.pretrain import PRETRAIN_SYSTEM, PRETRAIN_USER, pretrain_records
from offroad_vla_training.demo.scales import SCALES, DemoScale

STAGES = ('world', 'records', 'base', 'adapters', 'evaluate', 'node', 'report')


# --------------------------------------------------------------------------------------------
# Paths and stage bookkeeping
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Layout:
    out: Path

    @property
    def root(self) -> Path:
        return self.out / 'world' / 'ORAD-3D'

    @property
    def bags(self) -> Path:
        return self.out / 'world' / 'bags'

    @property
    def node_root(self) -> Path:
        """The longer held-out drives replayed into the node (their own ORAD-3D root)."""
        return self.out / 'world' / 'node' / 'ORAD-3D'

    @property
    def records(self) -> Path:
        return self.out / 'records'

    @property
    def models(self) -> Path:
        return self.out / 'models'

    @property
    def evals(self) -> Path:
        return self.out / 'eval'

    @property
    def logs(self) -> Path:
        return self.out / 'logs'

    @property
    def stages(self) -> Path:
        return self.out / 'stages'


# Stages whose results do not depend on how many times each arm is trained.
SEED_FREE_STAGES = ('world', 'records', 'base')


def _settings_hash(stage: str, scale: DemoScale) -> str:
    settings = dataclasses.asdict(scale)
    if stage in SEED_FREE_STAGES:
        settings.pop('seeds')
    text = json.dumps({'stage': stage, **settings}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _stage_file(layout: Layout, stage: str) -> Path:
    return layout.stages / f'{stage}.json'


def stage_done(layout: Layout, stage: str, scale: DemoScale) -> Optional[dict]:
    info = read_json(_stage_file(layout, stage))
    return info if info and info.get('settings') == _settings_hash(stage, scale) else None


def mark_done(layout: Layout, stage: str, scale: DemoScale, seconds: float,
              info: Optional[dict] = None) -> None:
    layout.stages.mkdir(parents=True, exist_ok=True)
    write_text_atomic(_stage_file(layout, stage), json.dumps(
        {'stage': stage, 'settings': _settings_hash(stage, scale), 'seconds': seconds,
         **(info or {})}, indent=1))


# --------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------

def stage_world(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.data.synthetic import generate_world

    if layout.root.parent.exists():
        shutil.rmtree(layout.root.parent)
    scenes = {'training': scale.train_scenes, 'validation': scale.val_scenes,
              'testing': scale.test_scenes}
    scenes = {k: v for k, v in scenes.items() if v}
    frames = {'training': scale.frames, 'validation': scale.eval_drive_frames,
              'testing': scale.eval_drive_frames}
    common = dict(seed=scale.seed, width=scale.width, height=scale.height,
                  frame_ms=scale.frame_ms, pose_tail_s=scale.pose_tail_s, progress=True,
                  workers=2)
    generate_world(layout.root, scenes=scenes, frames={k: frames[k] for k in scenes},
                   splits=tuple(scenes), **common)
    # The node's drives: other seeds, longer, held out like the testing split, also as bags.
    generate_world(layout.node_root, scenes={'testing': scale.node_drives},
                   frames=scale.node_drive_frames, splits=('testing',), bags_dir=layout.bags,
                   **{**common, 'seed': scale.seed + 1_000_003})
    bags = sorted(str(p) for p in (layout.bags / 'testing').iterdir())
    return {'scenes': scenes, 'frames_per_drive': {k: frames[k] for k in scenes},
            'frame_ms': scale.frame_ms, 'pose_tail_s': scale.pose_tail_s,
            'turns_and_slopes': _world_balance(layout.root, scenes),
            'testing_bags': bags}


def _world_balance(root: Path, scenes: Dict[str, int]) -> Dict[str, Dict[str, int]]:
    """Clear left/right turns and climbs/descents of each split's frames (4 s ahead)."""
    from offroad_vla_training.data.orad3d import OradDataset

    out = {}
    for split in scenes:
        ends = np.array([f.waypoints[-1] for f in OradDataset(root).iter_frames(
            split, light=True)])
        if not len(ends):
            continue
        out[split] = {'frames': int(len(ends)), 'left': int(np.sum(ends[:, 0] < -1.5)),
                      'right': int(np.sum(ends[:, 0] > 1.5)),
                      'climb': int(np.sum(ends[:, 2] > 0.4)),
                      'descent': int(np.sum(ends[:, 2] < -0.4))}
    return out


def other_format(scale: DemoScale) -> str:
    """The trajectory format of the one arm that compares formats (not ``arm_format``)."""
    return 'text' if scale.arm_format == 'compact' else 'compact'


def _format_argv(scale: DemoScale, trajectory_format: str) -> list:
    if trajectory_format == 'text':
        return []
    # Bins fitted on the training trajectories: the same for every builder of the split.
    return ['--trajectory-format', 'compact', '--compact-bins', scale.compact_bins]


def _records_jobs(layout: Layout, scale: DemoScale) -> List[Job]:
    common = ['--dataset', layout.root, '--decimals', scale.decimals, '--no-progress',
              *(['--ego-speed'] if scale.ego_speed else [])]
    rec = layout.records
    jobs = []
    for language in ('raw', 'refined'):
        jobs.append(Job(f'build_sft {language}', module(
            'offroad_vla_training.build_sft', *common, '--split', 'training', '--language',
            language, *_format_argv(scale, scale.arm_format),
            '--out', rec / f'sft_{language}_train.jsonl',
            '--report', rec / f'sft_{language}_train.report.json'),
            layout.logs / f'build_sft_{language}.log'))
    # The other trajectory format on the same refined language: the format comparison.
    other = other_format(scale)
    jobs.append(Job(f'build_sft refined {other}', module(
        'offroad_vla_training.build_sft', *common, '--split', 'training', '--language',
        'refined', *_format_argv(scale, other),
        '--out', rec / f'sft_refined_{other}_train.jsonl',
        '--report', rec / f'sft_refined_{other}_train.report.json'),
        layout.logs / f'build_sft_refined_{other}.log'))
    jobs.append(Job('build_sft refined testing', module(
        'offroad_vla_training.build_sft', *common, '--split', 'testing', '--language',
        'refined', *_format_argv(scale, scale.arm_format), '--out', rec / FORCED_RECORDS,
        '--report', rec / FORCED_RECORDS.replace('.jsonl', '.report.json')),
        layout.logs / 'build_sft_refined_testing.log'))
    jobs.append(Job('build_orpo', module(
        'offroad_vla_training.build_orpo', *common, '--split', 'training',
        *_format_argv(scale, scale.arm_format), '--out',
        rec / 'orpo_train.jsonl', '--report', rec / 'orpo_train.report.json'),
        layout.logs / 'build_orpo.log'))
    return jobs


def stage_records(layout: Layout, scale: DemoScale) -> dict:
    seconds = run_jobs(_records_jobs(layout, scale), parallel=2)
    pretrain = pretrain_records(layout.records / 'sft_raw_train.jsonl',
                                layout.records / 'pretrain_train.jsonl',
                                per_frame=scale.pretrain_per_frame, seed=scale.seed)
    counts = {p.name: sum(1 for _ in open(p)) for p in sorted(layout.records.glob('*.jsonl'))}
    return {'jobs': seconds, 'counts': counts, 'pretrain_records': pretrain['records'],
            'pretrain': pretrain}


def _corpus(layout: Layout) -> List[str]:
    from offroad_vla_planner.prompting import SYSTEM_PROMPT, user_prompt

    # The prompts are in every sample: repeat them so their words become single tokens.
    texts = [SYSTEM_PROMPT, PRETRAIN_SYSTEM, PRETRAIN_USER] * 50
    # ... and so do the chat template's role names (one token each instead of three to five).
    texts += ['system\nuser\nassistant'] * 50
    texts += [user_prompt(m, 8, 0.5, d) for m in ('reason', 'trajectory_only')
              for d in (1, 2)] * 50
    questions = set()
    for name in ('sft_raw_train.jsonl', 'sft_refined_train.jsonl', 'pretrain_train.jsonl'):
        for record in itertools.islice(iter_jsonl(layout.records / name), 600):
            text = record['completion'][0]['content'][0]['text']
            texts.append(text.split('\n<trajectory>')[0])
            questions.add(record['prompt'][-1]['content'][-1]['text'])
    # Questions of the generic tasks (their numbers stay digits: the tokenizer never merges
    # digits).
    texts += sorted(questions) * 10
    return texts


def _train_argv(kind: str, model: Path, train_file: Path, out: Path, scale: DemoScale,
                steps: int, lr: float, modules: str, extra: Sequence[str] = ()) -> List[str]:
    config = Path(__file__).resolve().parents[2] / 'config' / f'{kind}.yaml'
    return module(
        f'offroad_vla_training.{kind}', '--config', config, '--model_name_or_path', model,
        '--train_file', train_file, '--output_dir', out, '--max_steps', steps,
        '--per_device_train_batch_size', scale.batch_size, '--gradient_accumulation_steps', 1,
        '--learning_rate', lr, '--warmup_ratio', 0.1, '--train_modules', modules,
        '--lora_r', scale.lora_r, '--lora_alpha', 2 * scale.lora_r,
        '--image_max_pixels', scale.image_max_pixels, '--logging_steps', 5,
        '--save_steps', max(steps, 1), '--save_total_limit', 1, '--device', 'cpu',
        '--bf16', 'false', '--gradient_checkpointing', 'false', '--dataloader_num_workers', 0,
        '--seed', scale.seed, *extra)


PRETRAIN_PROCESSES = 2


def stage_base(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.training.tiny_model import build_tiny_model

    untrained = layout.models / 'untrained'
    if untrained.exists():
        shutil.rmtree(untrained)
    build_tiny_model(untrained, seed=scale.seed, tokenizer='byte', corpus=_corpus(layout),
                     **scale.model)
    base = layout.models / 'base'
    if scale.pretrain_batch_size % PRETRAIN_PROCESSES:
        raise ValueError(f'pretrain_batch_size {scale.pretrain_batch_size} is not a multiple of '
                         f'the {PRETRAIN_PROCESSES} pretraining processes')
    train = _train_argv(
        'sft', untrained, layout.records / 'pretrain_train.jsonl', base, scale,
        scale.pretrain_steps, scale.pretrain_learning_rate, 'full',
        ['--per_device_train_batch_size', scale.pretrain_batch_size // PRETRAIN_PROCESSES])
    # Data-parallel on the two cores, one thread each (gloo over loopback): the pretraining
    # takes 0.88-0.90x the time of one process with two threads (docs/demo_results.md). The
    # rendezvous store takes a free port itself (port 0), so no port is chosen here to race for.
    torchrun = module('torch.distributed.run', '--nnodes', 1, '--nproc_per_node',
                      PRETRAIN_PROCESSES, '--rdzv-backend', 'c10d', '--rdzv-endpoint',
                      '127.0.0.1:0', '--local-addr', '127.0.0.1')
    seconds = run_jobs([Job('pretrain base (full, generic tasks)', torchrun + train,
                            layout.logs / 'pretrain.log', threads=1)], parallel=1)
    records = (stage_done(layout, 'records', scale) or {}).get('pretrain') or {}
    return {'jobs': seconds, 'steps': scale.pretrain_steps,
            'batch_size': scale.pretrain_batch_size,
            'examples_seen': scale.pretrain_steps * scale.pretrain_batch_size,
            'taught': records.get('taught', {}), 'task_records': records.get('tasks', {}),
            'task_examples': records.get('examples', {})}


def demo_adapters(scale: DemoScale) -> Dict[str, tuple]:
    """The arms, name: (trainer, training records, arm it starts from or None for the base
    model). The paper's arms write ``arm_format``; one more SFT arm on refined language writes
    the other format."""
    other = other_format(scale)
    return {
        'sft_raw': ('sft', 'sft_raw_train.jsonl', None),
        'sft_refined': ('sft', 'sft_refined_train.jsonl', None),
        f'sft_refined_{other}': ('sft', f'sft_refined_{other}_train.jsonl', None),
        'orpo': ('orpo', 'orpo_train.jsonl', None),
        'orpo_from_sft': ('orpo', 'orpo_train.jsonl', 'sft_refined'),
    }


def adapter_dir(layout: Layout, name: str, seed_index: int = 0) -> Path:
    """Where arm ``name`` of training seed ``seed_index`` is saved (seed 0: ``models/<name>``)."""
    return layout.models / (name if seed_index == 0 else f'{name}_seed{seed_index}')


def arm_model_argv(layout: Layout, scale: DemoScale, name: str, k: int = 0) -> list:
    """How a planner of arm ``name`` is loaded: the base model and its LoRA adapter, or the
    arm's own whole model (``arm_modules`` 'full')."""
    if scale.arm_modules == 'lora':
        return ['--model', layout.models / 'base', '--adapter', adapter_dir(layout, name, k)]
    return ['--model', adapter_dir(layout, name, k)]


def adapter_job(layout: Layout, scale: DemoScale, name: str, k: int) -> Job:
    """The training job of arm ``name`` for training seed index ``k``."""
    kind, records, init = demo_adapters(scale)[name]
    # Equal budgets: every arm sees adapter_steps x batch_size supervised (chosen) examples;
    # an ORPO step of batch_size pairs scores 2 x batch_size rows.
    extra = ['--seed', scale.seed + k]
    start = layout.models / 'base'
    if init and scale.arm_modules == 'lora':
        extra += ['--init_adapter', adapter_dir(layout, init, k)]
    elif init:
        start = adapter_dir(layout, init, k)  # the whole fine-tuned model
    return Job(adapter_dir(layout, name, k).name, _train_argv(
        kind, start, layout.records / records, adapter_dir(layout, name, k),
        scale, scale.adapter_steps, scale.learning_rate, scale.arm_modules, extra),
        layout.logs / f'train_{adapter_dir(layout, name, k).name}.log',
        after=(adapter_dir(layout, init, k).name,) if init else ())


def stage_adapters(layout: Layout, scale: DemoScale) -> dict:
    seeds = max(1, scale.seeds)
    arms = demo_adapters(scale)
    # Two at a time, the longest first where nothing waits: the other-format SFT arm (longer
    # answers) beside the other SFT arms, then ORPO; ORPO from SFT waits only for its own
    # SFT-refined model, so no slot idles behind a wave of SFT jobs.
    order = sorted(arms, key=lambda n: (arms[n][0] != 'sft', arms[n][2] is not None,
                                        n != f'sft_refined_{other_format(scale)}'))
    seconds = run_jobs([adapter_job(layout, scale, n, k) for k in range(seeds)
                        for n in order], parallel=2)
    return {'jobs': seconds, 'seeds': seeds,
            'examples_per_arm': scale.adapter_steps * scale.batch_size,
            'arms': {n: {'trainer': kind, 'records': rec, 'init': init or 'base model',
                         'folders': [str(adapter_dir(layout, n, k)) for k in range(seeds)]}
                     for n, (kind, rec, init) in arms.items()}}


# The testing split's refined SFT records: their descriptions are forced into the teacher-forced
# run (only the description is read; the trajectory is decoded).
FORCED_RECORDS = 'sft_refined_test.jsonl'


def demo_eval_runs(scale: DemoScale) -> Dict[str, tuple]:
    """name in the tables: (arm, baseline in-context demos[, model folder under models/
    (None: the arm's or the base), records whose descriptions are forced in])."""
    other = other_format(scale)
    return {
        'Untrained model (random weights)': (None, False, 'untrained'),
        'Base model + in-context demos': (None, True),
        'Base model (no adapter)': (None, False),
        'SFT, raw language': ('sft_raw', False),
        'SFT, refined language': ('sft_refined', False),
        f'SFT, refined language, {other} format': (f'sft_refined_{other}', False),
        'Terrain-aware ORPO': ('orpo', False),
        'ORPO from SFT-refined adapter': ('orpo_from_sft', False),
        # Language or trajectory decoding? The same arm with the true description forced in.
        'SFT, refined language, true description forced in': (
            'sft_refined', False, None, FORCED_RECORDS),
    }


def _evaluate_options() -> set:
    from offroad_vla_training.evaluation.evaluate import build_parser

    return {o for action in build_parser()._actions for o in action.option_strings}


def stage_evaluate(layout: Layout, scale: DemoScale) -> dict:
    jobs, runs = [], {}
    options = _evaluate_options()
    for name, spec in demo_eval_runs(scale).items():
        adapter, baseline = spec[0], spec[1]
        model = layout.models / ((spec[2] if len(spec) > 2 else None) or 'base')
        forced = spec[3] if len(spec) > 3 else None
        for k in range(max(1, scale.seeds) if adapter and not forced else 1):
            out = eval_dir(layout, name, k)
            runs.setdefault(name, []).append(str(out))
            argv = ['--dataset', layout.root, '--split', 'testing',
                    '--out', out, '--name', name if k == 0 else f'{name} (seed {k})',
                    '--max-frames', scale.eval_frames, '--batch-size', 8, '--plots', 6,
                    '--device', 'cpu', '--no-progress']
            if adapter:
                argv += arm_model_argv(layout, scale, adapter, k)
            else:
                argv += ['--model', model]
                # No adapter, no contract file: the settings the adapters are trained with.
                argv += ['--decimals', scale.decimals]
                if '--image-max-pixels' in options:
                    argv += ['--image-max-pixels', scale.image_max_pixels]
            if baseline:
                argv += ['--baseline', layout.records / 'sft_refined_train.jsonl']
            if forced:
                argv += ['--force-descriptions', layout.records / forced]
            jobs.append(Job(f'evaluate {out.name}', module('offroad_vla_training.evaluate',
                                                           *argv),
                            layout.logs / f'eval_{out.name}.log'))
    return {'jobs': run_jobs(jobs, parallel=2), 'runs': runs, 'seeds': max(1, scale.seeds)}


def stage_node(layout: Layout, scale: DemoScale) -> dict:
    bags = sorted((layout.bags / 'testing').iterdir())
    jobs = []
    for bag in bags:
        name = f'ORPO through planner_node ({bag.name})'
        argv = ['--bag', bag, '--through-node', *arm_model_argv(layout, scale, 'orpo'),
                '--out', layout.evals / f'node_{bag.name}',
                '--name', name, '--max-frames', scale.node_frames, '--plots', 4,
                '--device', 'cpu', '--no-progress']
        jobs.append(Job(name, module('offroad_vla_training.evaluate', *argv),
                        layout.logs / f'node_{bag.name}.log', threads=2))
    return {'jobs': run_jobs(jobs, parallel=1)}


def stage_report(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.evaluation.report import write_report

    path = write_report(layout, scale, demo_eval_runs(scale), demo_adapters(scale))
    return {'report': str(path)}


STAGE_FUNCS = {'world': stage_world, 'records': stage_records, 'base': stage_base,
               'adapters': stage_adapters, 'evaluate': stage_evaluate, 'node': stage_node,
               'report': stage_report}


def run_demo(out: Path, scale_name: str = 'full', force: Sequence[str] = (),
             fresh: bool = False, seeds: int = 1) -> Path:
    """Run (or resume) every stage; returns the report path. Raises StageFailed.

    ``seeds`` > 1 trains (and evaluates) every arm that many times, with training seeds
    ``seed, seed + 1, ...``; seed k > 0 lives in ``models/<arm>_seed<k>`` and
    ``eval/<run>_seed<k>``.
    """
    if int(seeds) < 1:
        raise ValueError(f'seeds must be >= 1, got {seeds}')
    scale = dataclasses.replace(SCALES[scale_name], seeds=int(seeds))
    layout = Layout(Path(out).resolve())
    if fresh and layout.out.exists():
        shutil.rmtree(layout.out)
    layout.out.mkdir(parents=True, exist_ok=True)
    forced = set(force)
    t_start = time.monotonic()
    for i, stage in enumerate(STAGES):
        done = None if stage in forced else stage_done(layout, stage, scale)
        if done is not None:
            say(f'stage {i + 1}/{len(STAGES)} {stage}: reusing the finished stage '
                f'({done["seconds"]:.0f} s when it ran; --force {stage} to redo it)')
            continue
        # A redone stage invalidates the stages after it.
        forced.update(STAGES[i + 1:])
        say(f'stage {i + 1}/{len(STAGES)} {stage} ...')
        t0 = time.monotonic()
        try:
            info = STAGE_FUNCS[stage](layout, scale)
        except StageFailed as exc:
            raise StageFailed(f'stage {stage} failed: {exc}') from None
        except Exception as exc:  # noqa: BLE001 - any error stops the demo with its stage name
            raise StageFailed(f'stage {stage} failed: {type(exc).__name__}: {exc}') from exc
        seconds = time.monotonic() - t0
        mark_done(layout, stage, scale, seconds, info)
        say(f'stage {stage} done in {seconds:.0f} s')
    say(f'all stages done in {time.monotonic() - t_start:.0f} s; report: '
        f'{layout.out / "REPORT.md"}')
    return layout.out / 'REPORT.md'


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m offroad_vla_training.demo',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--out', default='demo_output',
                        help='output folder (default: %(default)s)')
    parser.add_argument('--scale', choices=sorted(SCALES), default='full')
    parser.add_argument('--force', nargs='*', default=[], choices=STAGES, metavar='STAGE',
                        help=f'redo these stages (and those after them); one of {STAGES}')
    parser.add_argument('--fresh', action='store_true', help='delete OUT and start over')
    parser.add_argument('--seeds', type=int, default=1, metavar='N',
                        help='train and evaluate every arm N times (training seeds 0..N-1); '
                             'world, records and base are shared')
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f'--seeds must be >= 1, got {args.seeds}')
    # SIGTERM unwinds like Ctrl-C, so running stages stop their child processes.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        run_demo(Path(args.out), args.scale, args.force, args.fresh, args.seeds)
    except StageFailed as exc:
        print(f'\n[demo] FAILED: {exc}', file=sys.stderr, flush=True)
        return 1
    return 0
