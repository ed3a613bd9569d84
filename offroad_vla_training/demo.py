"""The whole method end to end on the embedded synthetic world (the README's ``make demo``).

    python -m offroad_vla_training.demo [--out demo_output] [--scale full|tiny]
        [--force STAGE ...] [--fresh]

Stages, each cached in ``OUT/stages/<stage>.json`` and reused on a re-run unless its settings
changed or it is forced:

1. ``world``: a synthetic world in the ORAD-3D layout, plus rosbag2 MCAP bags of the testing
   drives.
2. ``records``: raw-language and refined-language SFT records, ORPO pairs with geometry-aware
   hard negatives (training split), generic caption records for pretraining.
3. ``base``: a small random Qwen3-VL (byte-level vocabulary) pretrained from scratch on the
   world's images with a generic captioning objective (the raw caption plus the obstacle
   classes in view), never the planning target, so the planning skill must come from the
   adapters, as with a real pretrained VLM.
4. ``adapters``: LoRA on the decoder only, equal settings: SFT on raw language, SFT on refined
   language, terrain-aware ORPO from the base model (as the paper's authors did).
5. ``evaluate``: every model on the held-out testing split, in-process (the base model with the
   paper's in-context protocol, and plain).
6. ``node``: ``planner_node`` with the ORPO adapter as its own process; the testing bags are
   replayed into it over DDS (loopback only) and its Paths and descriptions recorded and scored.
7. ``report``: ``OUT/REPORT.md`` with the paper's two tables, conventions, timings, figures and
   training curves.

Each heavy stage runs as a child process (two at a time where they are independent), with its
log in ``OUT/logs``; a failing stage stops the demo with its name and the end of its log.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from offroad_vla_training.file_output import write_text_atomic

STAGES = ('world', 'records', 'base', 'adapters', 'evaluate', 'node', 'report')

# The generic pretraining task: a caption, not a plan.
PRETRAIN_SYSTEM = 'You are a helpful assistant that describes images.'
PRETRAIN_USER = 'Describe this image: the place, the weather, the ground and what is in view.'
OCCUPANCY_NAMES = {2: 'a parked car', 3: 'people', 4: 'water', 5: 'snow', 7: 'rocks'}


@dataclass(frozen=True)
class DemoScale:
    """Sizes of one demo run; ``full`` is the README's demo, ``tiny`` the test suite's."""

    train_scenes: int
    val_scenes: int
    test_scenes: int
    frames: int
    width: int
    height: int
    image_max_pixels: int
    decimals: int
    pretrain_steps: int
    adapter_steps: int
    orpo_steps: int
    batch_size: int
    learning_rate: float
    pretrain_learning_rate: float
    lora_r: int
    eval_frames: int
    node_frames: int
    model: Dict[str, object]
    seed: int = 0


SCALES = {
    'full': DemoScale(
        train_scenes=8, val_scenes=1, test_scenes=2, frames=200, width=256, height=192,
        image_max_pixels=128 * 96, decimals=1, pretrain_steps=200, adapter_steps=250,
        orpo_steps=200, batch_size=16, learning_rate=2e-3, pretrain_learning_rate=1e-3,
        lora_r=32, eval_frames=120, node_frames=40,
        model=dict(text_hidden_size=128, text_layers=4, num_attention_heads=4,
                   num_key_value_heads=2, head_dim=32, text_intermediate_size=384,
                   mrope_section=(8, 4, 4), vision_depth=2, vision_hidden_size=64,
                   vision_heads=2, vision_intermediate_size=128, patch_size=16,
                   spatial_merge_size=1, num_position_embeddings=64,
                   deepstack_visual_indexes=(1,), min_pixels=1024, max_pixels=128 * 96,
                   byte_merges=400)),
    'tiny': DemoScale(
        train_scenes=1, val_scenes=0, test_scenes=1, frames=56, width=128, height=96,
        image_max_pixels=128 * 96, decimals=1, pretrain_steps=2, adapter_steps=2,
        orpo_steps=2, batch_size=2, learning_rate=1e-3, pretrain_learning_rate=1e-3,
        lora_r=8, eval_frames=4, node_frames=3,
        model=dict(text_hidden_size=64, text_layers=1, num_attention_heads=2,
                   num_key_value_heads=1, head_dim=32, text_intermediate_size=128,
                   mrope_section=(8, 4, 4), vision_depth=1, vision_hidden_size=32,
                   vision_heads=2, vision_intermediate_size=64, patch_size=16,
                   spatial_merge_size=1, num_position_embeddings=64,
                   deepstack_visual_indexes=(0,), min_pixels=1024, max_pixels=128 * 96,
                   byte_merges=100)),
}


class StageFailed(RuntimeError):
    """A stage did not finish; the message names it and says why."""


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


def _settings_hash(stage: str, scale: DemoScale) -> str:
    text = json.dumps({'stage': stage, **dataclasses.asdict(scale)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _stage_file(layout: Layout, stage: str) -> Path:
    return layout.stages / f'{stage}.json'


def stage_done(layout: Layout, stage: str, scale: DemoScale) -> Optional[dict]:
    path = _stage_file(layout, stage)
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return info if info.get('settings') == _settings_hash(stage, scale) else None


def mark_done(layout: Layout, stage: str, scale: DemoScale, seconds: float,
              info: Optional[dict] = None) -> None:
    layout.stages.mkdir(parents=True, exist_ok=True)
    atomic_write(_stage_file(layout, stage), json.dumps(
        {'stage': stage, 'settings': _settings_hash(stage, scale), 'seconds': seconds,
         **(info or {})}, indent=1))


def atomic_write(path: Path, text: str) -> None:
    write_text_atomic(path, text)


def say(message: str) -> None:
    print(f'[demo {time.strftime("%H:%M:%S")}] {message}', flush=True)


# --------------------------------------------------------------------------------------------
# Child processes
# --------------------------------------------------------------------------------------------

@dataclass
class Job:
    name: str
    argv: List[str]
    log: Path
    threads: int = 1


def child_env(threads: int) -> dict:
    env = dict(os.environ)
    env.update({'OMP_NUM_THREADS': str(threads), 'MKL_NUM_THREADS': str(threads),
                'TOKENIZERS_PARALLELISM': 'false', 'HF_HUB_OFFLINE': '1',
                'TRANSFORMERS_OFFLINE': '1', 'PYTHONUNBUFFERED': '1',
                # DESIGN.md section 8: DDS stays on this machine.
                'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                'FASTDDS_BUILTIN_TRANSPORTS': os.environ.get(
                    'FASTDDS_BUILTIN_TRANSPORTS', 'SHM?max_msg_size=4MB&sockets_size=16MB')})
    env.setdefault('ROS_DOMAIN_ID', str(int.from_bytes(os.urandom(2), 'little') % 100 + 1))
    return env


def run_jobs(jobs: Sequence[Job], parallel: int = 2) -> Dict[str, float]:
    """Run module invocations as child processes, ``parallel`` at a time; raise on failure.

    Returns each job's wall time. Progress: one line when a job starts and when it ends, and
    every 30 s the last line of each running job's log.
    """
    pending = list(jobs)
    running: Dict[str, tuple] = {}
    seconds: Dict[str, float] = {}
    last_note = time.monotonic()
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                job.log.parent.mkdir(parents=True, exist_ok=True)
                handle = open(job.log, 'w')
                proc = subprocess.Popen([sys.executable, *job.argv], stdout=handle,
                                        stderr=subprocess.STDOUT, env=child_env(job.threads))
                running[job.name] = (proc, handle, time.monotonic(), job)
                say(f'  started {job.name} (log: {job.log})')
            time.sleep(0.5)
            for name in list(running):
                proc, handle, t0, job = running[name]
                code = proc.poll()
                if code is None:
                    continue
                handle.close()
                del running[name]
                seconds[name] = time.monotonic() - t0
                if code != 0:
                    raise StageFailed(f'{name} exited with code {code}; end of {job.log}:\n'
                                      + _tail(job.log))
                say(f'  finished {name} in {seconds[name]:.0f} s')
            if running and time.monotonic() - last_note > 30:
                last_note = time.monotonic()
                for name, (_, _, t0, job) in running.items():
                    say(f'  {name} ({time.monotonic() - t0:.0f} s): {_last_line(job.log)}')
    finally:
        # Failure, Ctrl-C or SIGTERM: no child outlives the demo.
        for proc, handle, _, _ in running.values():
            proc.terminate()
        for proc, handle, _, _ in running.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
            handle.close()
    return seconds


def _tail(path: Path, chars: int = 3000) -> str:
    try:
        return path.read_text(errors='replace')[-chars:]
    except OSError:
        return '(no log)'


def _last_line(path: Path) -> str:
    text = _tail(path, 2000).replace('\r', '\n').strip().splitlines()
    return text[-1][:160] if text else ''


def module(name: str, *args: object) -> List[str]:
    return ['-m', name, *[str(a) for a in args]]


# --------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------

def stage_world(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.synthetic import generate_world

    if layout.root.parent.exists():
        shutil.rmtree(layout.root.parent)
    scenes = {'training': scale.train_scenes, 'validation': scale.val_scenes,
              'testing': scale.test_scenes}
    generate_world(layout.root, scenes={k: v for k, v in scenes.items() if v}, frames=scale.frames,
                   seed=scale.seed, width=scale.width, height=scale.height,
                   bags_dir=layout.bags, progress=True)
    bags = sorted(str(p) for p in (layout.bags / 'testing').iterdir())
    return {'scenes': scenes, 'testing_bags': bags}


def _records_jobs(layout: Layout, scale: DemoScale) -> List[Job]:
    common = ['--dataset', layout.root, '--decimals', scale.decimals, '--no-progress']
    rec = layout.records
    jobs = []
    for language in ('raw', 'refined'):
        jobs.append(Job(f'build_sft {language}', module(
            'offroad_vla_training.build_sft', *common, '--split', 'training', '--language',
            language, '--out', rec / f'sft_{language}_train.jsonl',
            '--report', rec / f'sft_{language}_train.report.json'),
            layout.logs / f'build_sft_{language}.log'))
    jobs.append(Job('build_orpo', module(
        'offroad_vla_training.build_orpo', *common, '--split', 'training', '--out',
        rec / 'orpo_train.jsonl', '--report', rec / 'orpo_train.report.json'),
        layout.logs / 'build_orpo.log'))
    return jobs


def pretrain_records(sft_raw_path: Path, out_path: Path) -> int:
    """Generic caption records (raw caption + obstacle classes in view) from raw SFT records."""
    from offroad_vla_training.metrics import load_occupancy

    lines = []
    with open(sft_raw_path) as handle:
        for line in handle:
            record = json.loads(line)
            text = record['completion'][0]['content'][0]['text']
            caption = text.split('\n<trajectory>')[0].strip()
            meta = record['meta']
            occ_path = (Path(record['images'][0]).parents[1] / 'occupancy'
                        / f'{meta["timestamp"]}.npy')
            seen = []
            if occ_path.is_file():
                labels = set(np.unique(load_occupancy(occ_path)).tolist())
                seen = [name for label, name in OCCUPANCY_NAMES.items() if label in labels]
            extra = ('In view: ' + ', '.join(seen) + '.') if seen else 'Nothing else in view.'
            lines.append(json.dumps({
                'prompt': [{'role': 'system', 'content': [{'type': 'text',
                                                           'text': PRETRAIN_SYSTEM}]},
                           {'role': 'user', 'content': [{'type': 'image'},
                                                        {'type': 'text', 'text': PRETRAIN_USER}]}],
                'completion': [{'role': 'assistant',
                                'content': [{'type': 'text', 'text': f'{caption} {extra}'}]}],
                'images': record['images'], 'meta': {**meta, 'task': 'caption'}}))
    atomic_write(out_path, '\n'.join(lines) + '\n')
    return len(lines)


def stage_records(layout: Layout, scale: DemoScale) -> dict:
    seconds = run_jobs(_records_jobs(layout, scale), parallel=2)
    n = pretrain_records(layout.records / 'sft_raw_train.jsonl',
                         layout.records / 'pretrain_train.jsonl')
    counts = {p.name: sum(1 for _ in open(p)) for p in sorted(layout.records.glob('*.jsonl'))}
    return {'jobs': seconds, 'counts': counts, 'pretrain_records': n}


def _corpus(layout: Layout) -> List[str]:
    from offroad_vla_planner.prompting import SYSTEM_PROMPT, user_prompt

    # The prompts are in every sample: repeat them so their words become single tokens.
    texts = [SYSTEM_PROMPT, PRETRAIN_SYSTEM, PRETRAIN_USER] * 50
    texts += [user_prompt(m, 8, 0.5, d) for m in ('reason', 'trajectory_only')
              for d in (1, 2)] * 50
    for name in ('sft_raw_train.jsonl', 'sft_refined_train.jsonl', 'pretrain_train.jsonl'):
        with open(layout.records / name) as handle:
            for i, line in enumerate(handle):
                if i >= 400:
                    break
                text = json.loads(line)['completion'][0]['content'][0]['text']
                texts.append(text.split('\n<trajectory>')[0])
    return texts


def _train_argv(kind: str, model: Path, train_file: Path, out: Path, scale: DemoScale,
                steps: int, lr: float, modules: str, extra: Sequence[str] = ()) -> List[str]:
    config = Path(__file__).resolve().parents[1] / 'config' / f'{kind}.yaml'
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


def stage_base(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.tiny_model import build_tiny_model

    untrained = layout.models / 'untrained'
    if untrained.exists():
        shutil.rmtree(untrained)
    build_tiny_model(untrained, seed=scale.seed, tokenizer='byte', corpus=_corpus(layout),
                     **scale.model)
    base = layout.models / 'base'
    seconds = run_jobs([Job('pretrain base (full, captions)', _train_argv(
        'sft', untrained, layout.records / 'pretrain_train.jsonl', base, scale,
        scale.pretrain_steps, scale.pretrain_learning_rate, 'full'),
        layout.logs / 'pretrain.log', threads=2)], parallel=1)
    return {'jobs': seconds}


ADAPTERS = {
    'sft_raw': ('sft', 'sft_raw_train.jsonl'),
    'sft_refined': ('sft', 'sft_refined_train.jsonl'),
    'orpo': ('orpo', 'orpo_train.jsonl'),
}


def stage_adapters(layout: Layout, scale: DemoScale) -> dict:
    base = layout.models / 'base'
    jobs = []
    for name, (kind, records) in ADAPTERS.items():
        steps = scale.orpo_steps if kind == 'orpo' else scale.adapter_steps
        # An ORPO pair is two rows (chosen and rejected): half the pairs per step keeps the
        # rows per step, and so the cost per step, equal to SFT's.
        extra = (['--per_device_train_batch_size', max(1, scale.batch_size // 2)]
                 if kind == 'orpo' else [])
        jobs.append(Job(name, _train_argv(kind, base, layout.records / records,
                                          layout.models / name, scale, steps,
                                          scale.learning_rate, 'lora', extra),
                        layout.logs / f'train_{name}.log'))
    return {'jobs': run_jobs(jobs, parallel=2)}


EVAL_RUNS = {
    # name in the tables: (adapter, baseline in-context demos)
    'Base model + in-context demos': (None, True),
    'Base model (no adapter)': (None, False),
    'SFT, raw language': ('sft_raw', False),
    'SFT, refined language': ('sft_refined', False),
    'Terrain-aware ORPO': ('orpo', False),
}


def _eval_dir(layout: Layout, name: str) -> Path:
    return layout.evals / name.lower().replace(' ', '_').replace(',', '').replace('+', 'plus')


def stage_evaluate(layout: Layout, scale: DemoScale) -> dict:
    jobs = []
    for name, (adapter, baseline) in EVAL_RUNS.items():
        argv = ['--dataset', layout.root, '--split', 'testing', '--model',
                layout.models / 'base', '--out', _eval_dir(layout, name), '--name', name,
                '--max-frames', scale.eval_frames, '--batch-size', 8, '--plots', 6,
                '--decimals', scale.decimals,
                '--device', 'cpu', '--no-progress']
        if adapter:
            argv += ['--adapter', layout.models / adapter]
        if baseline:
            argv += ['--baseline', layout.records / 'sft_refined_train.jsonl']
        jobs.append(Job(f'evaluate {name}', module('offroad_vla_training.evaluate', *argv),
                        layout.logs / f'eval_{_eval_dir(layout, name).name}.log'))
    return {'jobs': run_jobs(jobs, parallel=2)}


def stage_node(layout: Layout, scale: DemoScale) -> dict:
    bags = sorted((layout.bags / 'testing').iterdir())
    jobs = []
    for bag in bags:
        name = f'ORPO through planner_node ({bag.name})'
        argv = ['--bag', bag, '--through-node', '--model', layout.models / 'base',
                '--adapter', layout.models / 'orpo', '--out', layout.evals / f'node_{bag.name}',
                '--name', name, '--max-frames', scale.node_frames, '--plots', 4,
                '--decimals', scale.decimals,
                '--device', 'cpu', '--no-progress']
        jobs.append(Job(name, module('offroad_vla_training.evaluate', *argv),
                        layout.logs / f'node_{bag.name}.log', threads=2))
    return {'jobs': run_jobs(jobs, parallel=1)}


def stage_report(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.demo_report import write_report

    path = write_report(layout, scale, EVAL_RUNS, ADAPTERS)
    return {'report': str(path)}


STAGE_FUNCS = {'world': stage_world, 'records': stage_records, 'base': stage_base,
               'adapters': stage_adapters, 'evaluate': stage_evaluate, 'node': stage_node,
               'report': stage_report}


def run_demo(out: Path, scale_name: str = 'full', force: Sequence[str] = (),
             fresh: bool = False) -> Path:
    """Run (or resume) every stage; returns the report path. Raises StageFailed."""
    scale = SCALES[scale_name]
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
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--out', default='demo_output',
                        help='output folder (default: %(default)s)')
    parser.add_argument('--scale', choices=sorted(SCALES), default='full')
    parser.add_argument('--force', nargs='*', default=[], choices=STAGES, metavar='STAGE',
                        help=f'redo these stages (and those after them); one of {STAGES}')
    parser.add_argument('--fresh', action='store_true', help='delete OUT and start over')
    args = parser.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, so running stages stop their child processes.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        run_demo(Path(args.out), args.scale, args.force, args.fresh)
    except StageFailed as exc:
        print(f'\n[demo] FAILED: {exc}', file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
