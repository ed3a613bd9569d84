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
4. ``adapters``: LoRA on the decoder only, equal budgets (every arm the same steps and the
   same number of supervised examples; an ORPO pair counts once): SFT on raw language, SFT
   on refined language, terrain-aware ORPO from the base model (as the paper's authors did)
   and ORPO from the SFT-refined adapter; ``--seeds N`` trains each N times.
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
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.jsonl import iter_jsonl
from offroad_vla_training.common.processes import Child, log_tail, loopback_env
from offroad_vla_training.evaluation.report import eval_dir

STAGES = ('world', 'records', 'base', 'adapters', 'evaluate', 'node', 'report')

# The generic pretraining task: a caption, not a plan.
PRETRAIN_SYSTEM = 'You are a helpful assistant that describes images.'
PRETRAIN_USER = 'Describe this image: the place, the weather, the ground and what is in view.'


@dataclass(frozen=True)
class DemoScale:
    """Sizes of one demo run; ``full`` is the README's demo, ``tiny`` the test suite's.

    ``frames`` is the number of image frames of a training drive and ``eval_drive_frames``
    that of a validation or testing drive (many short drives, so a model must read the image
    rather than recognise the drive); ``node_drives`` longer drives of ``node_drive_frames``
    are written as bags for the node stage. Every arm sees ``adapter_steps`` x
    ``batch_size`` supervised examples (an ORPO step holds ``batch_size`` pairs).
    """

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
    eval_drive_frames: int = 4
    frame_ms: int = 200
    pose_tail_s: float = 8.6
    node_drives: int = 2
    node_drive_frames: int = 20
    pretrain_per_frame: int = 2
    pretrain_batch_size: int = 16
    seeds: int = 1

    def __post_init__(self) -> None:
        if self.orpo_steps != self.adapter_steps:
            raise ValueError(f'equal budgets: orpo_steps ({self.orpo_steps}) must equal '
                             f'adapter_steps ({self.adapter_steps})')


SCALES = {
    'full': DemoScale(
        train_scenes=96, val_scenes=32, test_scenes=40, frames=16, eval_drive_frames=3,
        width=256, height=192,
        image_max_pixels=128 * 96, decimals=1, pretrain_steps=800, adapter_steps=300,
        orpo_steps=300, batch_size=8, learning_rate=4e-3, pretrain_learning_rate=1e-3,
        lora_r=32, eval_frames=120, node_frames=40,
        model=dict(text_hidden_size=128, text_layers=4, num_attention_heads=4,
                   num_key_value_heads=2, head_dim=32, text_intermediate_size=384,
                   mrope_section=(8, 4, 4), vision_depth=2, vision_hidden_size=64,
                   vision_heads=2, vision_intermediate_size=128, patch_size=16,
                   spatial_merge_size=2, num_position_embeddings=64, rope_theta=10_000.0,
                   deepstack_visual_indexes=(1,), min_pixels=1024, max_pixels=128 * 96,
                   byte_merges=1000)),
    'tiny': DemoScale(
        train_scenes=2, val_scenes=0, test_scenes=2, frames=12, eval_drive_frames=2,
        width=128, height=96, node_drives=1, node_drive_frames=4,
        image_max_pixels=128 * 96, decimals=1, pretrain_steps=2, adapter_steps=2,
        orpo_steps=2, batch_size=2, learning_rate=1e-3, pretrain_learning_rate=1e-3,
        lora_r=8, eval_frames=4, node_frames=3, pretrain_batch_size=2,
        model=dict(text_hidden_size=64, text_layers=1, num_attention_heads=2,
                   num_key_value_heads=1, head_dim=32, text_intermediate_size=128,
                   mrope_section=(8, 4, 4), vision_depth=1, vision_hidden_size=32,
                   vision_heads=2, vision_intermediate_size=64, patch_size=16,
                   spatial_merge_size=2, num_position_embeddings=64, rope_theta=10_000.0,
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
    path = _stage_file(layout, stage)
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return info if info.get('settings') == _settings_hash(stage, scale) else None


def mark_done(layout: Layout, stage: str, scale: DemoScale, seconds: float,
              info: Optional[dict] = None) -> None:
    layout.stages.mkdir(parents=True, exist_ok=True)
    write_text_atomic(_stage_file(layout, stage), json.dumps(
        {'stage': stage, 'settings': _settings_hash(stage, scale), 'seconds': seconds,
         **(info or {})}, indent=1))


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
    env = loopback_env(dict(os.environ))
    env.update({'OMP_NUM_THREADS': str(threads), 'MKL_NUM_THREADS': str(threads),
                'TOKENIZERS_PARALLELISM': 'false', 'HF_HUB_OFFLINE': '1',
                'TRANSFORMERS_OFFLINE': '1', 'PYTHONUNBUFFERED': '1'})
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
                child = Child(job.name, [sys.executable, *job.argv], job.log,
                              child_env(job.threads))
                running[job.name] = (child, time.monotonic(), job)
                say(f'  started {job.name} (log: {job.log})')
            time.sleep(0.5)
            for name in list(running):
                child, t0, job = running[name]
                code = child.poll()
                if code is None:
                    continue
                del running[name]
                seconds[name] = time.monotonic() - t0
                if code != 0:
                    raise StageFailed(f'{name} exited with code {code}; end of {job.log}:\n'
                                      + (log_tail(job.log) or '(no log)'))
                say(f'  finished {name} in {seconds[name]:.0f} s')
            if running and time.monotonic() - last_note > 30:
                last_note = time.monotonic()
                for name, (_, t0, job) in running.items():
                    say(f'  {name} ({time.monotonic() - t0:.0f} s): {_last_line(job.log)}')
    finally:
        # Failure, Ctrl-C or SIGTERM: no child outlives the demo.
        for child, _, _ in running.values():
            child.proc.terminate()
        for child, _, _ in running.values():
            child.stop(timeout=20, first=signal.SIGTERM)
    return seconds


def _last_line(path: Path) -> str:
    text = log_tail(path, 2000).replace('\r', '\n').strip().splitlines()
    return text[-1][:160] if text else ''


def module(name: str, *args: object) -> List[str]:
    return ['-m', name, *[str(a) for a in args]]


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


# ---- generic pretraining tasks of the demo base (never the plan) ----
#
# A real VLM reads where things are in an image and writes numbers before any adapter is
# trained. The from-scratch demo base learns that here, from what the synthetic world knows
# about each image: the track mask (``gt_image``) and the obstacles (``synthetic_world.json``).
# Image positions are percent of the width / height (0 top-left), distances metres in the
# vehicle frame (x right, y ahead). None of them is the trajectory or the driving text.
PRETRAIN_TASKS = {
    'caption': 'a caption of the scene (the raw caption) and the obstacle classes in view',
    'track_edges': 'the left and right edge of the track (percent of the width) at 3-5 '
                   'image rows (percent of the height)',
    'track_top': 'the highest image row (percent of the height) the track reaches',
    'locate': 'where the nearest rock, puddle, car or person is, or where all the rocks '
              'are, as [x,y] points in metres (x right, y ahead), or that there is none',
    'track_shape': 'in words, the shape of the track in the image: straight or bending '
                   'gently, clearly or sharply left or right (from the track mask: how far '
                   'its middle shifts between the near and the far rows), rising, level or '
                   'dropping away (how high it reaches), and what lies on it',
    'count': 'how many rocks (or obstacles of any kind) are in view within 25 m',
}
# The caption share, then the weights of the questions asked beside the track edges.
TASK_MIX = {'caption': 0.08, 'track_edges': 1.0, 'track_shape': 1.0, 'track_top': 0.25,
            'locate': 0.5, 'count': 0.25}
# Asked about every image of a bundle (the rest are drawn by TASK_MIX).
ALWAYS_ASKED = ('track_edges', 'track_shape')
# Image rows of the track shape: its middle near (65 %) and far (48 %, about 15 m ahead);
# the horizon of flat ground lies at about 41 %.
SHAPE_ROWS = (65, 48)
HORIZON_PCT = 41
# Image rows (percent of the height) the track edges are asked at: the far rows just below the
# horizon (about 41 % on flat ground), where the track 8-25 m ahead and its bends show, and a
# few near ones.
FAR_EDGE_ROWS = (43, 45, 47, 49, 51, 53)
NEAR_EDGE_ROWS = (56, 60, 65, 70, 80, 90)
KIND_WORDS = {'rock': ('rock', 'rocks'), 'water': ('puddle', 'puddles'),
              'car': ('car', 'cars'), 'person': ('person', 'people')}
VIEW_RANGE_M = 25.0


def _pretrain_record(image: str, question: str, answer: str, meta: dict) -> dict:
    return {'prompt': [{'role': 'system', 'content': [{'type': 'text', 'text': PRETRAIN_SYSTEM}]},
                       {'role': 'user', 'content': [{'type': 'image'},
                                                    {'type': 'text', 'text': question}]}],
            'completion': [{'role': 'assistant', 'content': [{'type': 'text', 'text': answer}]}],
            'images': [image], 'meta': meta}


class _Sequence:
    """What the generic tasks read of one synthetic sequence: poses, calibration, obstacles."""

    def __init__(self, folder: Path):
        from offroad_vla_training.data.orad3d import pose_matrix, read_calib, read_poses

        poses = read_poses(folder / 'poses.txt')
        self.T = dict(zip((str(t) for t in poses.ts_ms), pose_matrix(poses.xyz, poses.rpy_deg)))
        calib = read_calib(next((folder / 'calib').iterdir()))
        self.K, self.RT = calib.K, calib.RT
        world = json.loads((folder / 'synthetic_world.json').read_text())
        self.obstacles = world['obstacles']
        self.folder = folder

    def visible(self, timestamp: str, width: int, height: int) -> List[dict]:
        """Obstacles ahead within VIEW_RANGE_M whose middle projects into the image, nearest
        first, with their position in this frame."""
        inv = np.linalg.inv(self.T[timestamp])
        out = []
        for ob in self.obstacles:
            p = inv[:3, :3] @ np.asarray(ob['centre']) + inv[:3, 3]
            if not 1.0 < p[1] < VIEW_RANGE_M:
                continue
            c = self.RT[:3, :3] @ (p + [0.0, 0.0, max(ob['height'], 0.0) / 2]) + self.RT[:3, 3]
            if c[2] <= 0:
                continue
            u, v = (self.K @ (c / c[2]))[:2]
            if 0 <= u < width and 0 <= v < height:
                out.append({**ob, 'local': p, 'distance': float(np.hypot(p[0], p[1]))})
        return sorted(out, key=lambda o: o['distance'])


def _edges(mask: np.ndarray, row_pct: int) -> Optional[Tuple[int, int]]:
    h, w = mask.shape
    row = mask[min(h - 1, int(round(row_pct / 100.0 * h)))]
    cols = np.nonzero(row > 0)[0]
    if cols.size == 0:
        return None
    return (int(round(100.0 * cols.min() / w)), int(round(100.0 * (cols.max() + 1) / w)))


def _middle(mask: np.ndarray, row_pct: int) -> Optional[float]:
    e = _edges(mask, row_pct)
    return None if e is None else (e[0] + e[1]) / 2.0


def _shape_words(mask: np.ndarray, visible: List[dict], rng: np.random.Generator) -> str:
    """A caption of the track's shape as the image shows it (mask only, no motion)."""
    near, far = (_middle(mask, r) for r in SHAPE_ROWS)
    if near is None or far is None:
        bend = 'The track leaves the view.'
    else:
        shift = far - near
        side = 'left' if shift < 0 else 'right'
        verb = str(rng.choice(['bends', 'curves', 'turns']))
        if abs(shift) < 4:
            bend = str(rng.choice(['The track runs straight ahead.',
                                   'The track goes straight on.']))
        elif abs(shift) < 10:
            bend = f'The track {verb} gently to the {side}.'
        elif abs(shift) < 20:
            bend = f'The track {verb} clearly to the {side}.'
        else:
            bend = f'The track {verb} sharply to the {side}.'
    rows = np.nonzero((mask > 0).any(axis=1))[0]
    top = 100.0 * rows.min() / mask.shape[0] if rows.size else HORIZON_PCT
    if top < HORIZON_PCT - 4:
        slope = str(rng.choice(['It rises ahead, uphill.', 'It climbs ahead.']))
    elif top > HORIZON_PCT + 5:
        slope = str(rng.choice(['It drops away ahead, downhill.', 'It descends ahead.']))
    else:
        slope = str(rng.choice(['It looks level.', 'It stays flat.']))
    on = sorted({KIND_WORDS[o['kind']][0] for o in visible if o.get('on_track')})
    what = (f'A {on[0]} lies on the track.' if len(on) == 1 else
            'Nothing lies on the track.' if not on else
            'A ' + ' and a '.join(on) + ' lie on the track.')
    return f'{bend} {slope} {what}'


def generic_tasks(frame: dict, seq: _Sequence, rng: np.random.Generator, task: str
                  ) -> Optional[Tuple[str, str]]:
    """(question, answer) of one generic task for one frame, or None when it does not apply."""
    import cv2

    ts = frame['timestamp']
    mask = cv2.imread(str(seq.folder / 'gt_image' / f'{ts}_fillcolor.png'), cv2.IMREAD_GRAYSCALE)
    h, w = mask.shape
    if task == 'caption':
        seen = sorted({KIND_WORDS[o['kind']][1] for o in seq.visible(ts, w, h)
                       if o['kind'] in KIND_WORDS})
        extra = ('In view: ' + ', '.join(seen) + '.') if seen else 'Nothing else in view.'
        return PRETRAIN_USER, f'{frame["caption"]} {extra}'
    if task == 'track_edges':
        rows = sorted([*rng.choice(FAR_EDGE_ROWS, size=int(rng.integers(2, 4)), replace=False),
                       *rng.choice(NEAR_EDGE_ROWS, size=int(rng.integers(1, 3)), replace=False)],
                      reverse=True)
        parts = []
        for r in rows:
            e = _edges(mask, int(r))
            parts.append('none' if e is None else f'[{e[0]},{e[1]}]')
        question = ('Where are the left and right edges of the track in the image rows at '
                    + ', '.join(str(int(r)) for r in rows)
                    + ' percent of the height? Answer in percent of the width.')
        return question, ','.join(parts)
    if task == 'track_top':
        rows = np.nonzero((mask > 0).any(axis=1))[0]
        answer = 'none' if rows.size == 0 else str(int(round(100.0 * rows.min() / h)))
        return 'How high up the image does the track reach, in percent of the height?', answer
    visible = [o for o in seq.visible(ts, w, h) if o['kind'] in KIND_WORDS]
    if task == 'track_shape':
        return 'Describe the shape of the track ahead.', _shape_words(mask, visible, rng)
    if task == 'locate':
        rocks = [o for o in visible if o['kind'] == 'rock']
        if len(rocks) >= 2 and rng.random() < 0.4:
            points = ','.join(f'[{o["local"][0]:.1f},{o["local"][1]:.1f}]' for o in rocks)
            return ('Where are the rocks in view? Answer [x,y] in metres for each, nearest '
                    'first, x to the right and y ahead.', points)
        kind = str(rng.choice(sorted(KIND_WORDS)) if rng.random() < 0.3 or not visible
                   else visible[0]['kind'])
        word = KIND_WORDS[kind][0]
        question = (f'Where is the nearest {word}? Answer [x,y] in metres, x to the right and '
                    'y ahead.')
        hits = [o for o in visible if o['kind'] == kind]
        if not hits:
            return question, f'There is no {word} in view.'
        x, y = hits[0]['local'][:2]
        return question, f'[{x:.1f},{y:.1f}]'
    if task == 'count':
        if rng.random() < 0.5:
            n = sum(o['kind'] == 'rock' for o in visible)
            return f'How many rocks are in view within {VIEW_RANGE_M:g} m?', str(n)
        return (f'How many obstacles (rocks, puddles, cars, people) are in view within '
                f'{VIEW_RANGE_M:g} m?', str(len(visible)))
    raise ValueError(f'unknown generic task {task!r}')


def pretrain_records(sft_raw_path: Path, out_path: Path, per_frame: int = 2, seed: int = 0,
                     bundle: int = 3) -> Dict[str, object]:
    """Generic pretraining records for the frames of the raw SFT records, ``per_frame`` per
    frame: a caption (share ``TASK_MIX['caption']``) or ``bundle`` questions about the one
    image, answered line by line (``ALWAYS_ASKED`` and others drawn by ``TASK_MIX``, in a
    random order):
    several answers per image make each pretraining step read the image more. Returns
    counts per task and one example per task."""
    rng = np.random.default_rng([seed, 17])
    sequences: Dict[str, _Sequence] = {}
    others = sorted(n for n in TASK_MIX if n not in ('caption',) + ALWAYS_ASKED)
    weights = np.array([TASK_MIX[n] for n in others])
    lines, counts, examples = [], {n: 0 for n in TASK_MIX}, {}
    for record in iter_jsonl(sft_raw_path):
        meta = record['meta']
        image = record['images'][0]
        folder = Path(image).parents[1]
        seq = sequences.get(str(folder))
        if seq is None:
            seq = sequences[str(folder)] = _Sequence(folder)
        text = record['completion'][0]['content'][0]['text']
        frame = {'timestamp': meta['timestamp'],
                 'caption': text.split('\n<trajectory>')[0].strip()}
        for _ in range(per_frame):
            if rng.random() < TASK_MIX['caption']:
                tasks = ['caption']
            else:
                extra = max(bundle - len(ALWAYS_ASKED), 0)
                tasks = list(ALWAYS_ASKED) + [str(n) for n in rng.choice(
                    others, size=min(extra, len(others)), replace=False,
                    p=weights / weights.sum())]
                tasks = [str(n) for n in rng.permutation(tasks[:max(bundle, 1)])]
            qas = [(task, generic_tasks(frame, seq, rng, task)) for task in tasks]
            qas = [(task, qa) for task, qa in qas if qa is not None]
            if not qas:
                continue
            for task, qa in qas:
                counts[task] += 1
                examples.setdefault(task, {'question': qa[0], 'answer': qa[1]})
            if len(qas) == 1:
                question, answer = qas[0][1]
            else:
                # One answer per line, in order (lines start like the planner's answer
                # lines do, with a word or a bracket).
                question = 'Answer each question on its own line, in order.\n' + '\n'.join(
                    qa[0] for _, qa in qas)
                answer = '\n'.join(qa[1] for _, qa in qas)
            lines.append(json.dumps(_pretrain_record(
                image, question, answer,
                {'split': meta['split'], 'sequence': meta['sequence'],
                 'timestamp': meta['timestamp'], 'task': qas[0][0] if len(qas) == 1
                 else 'questions', 'tasks': [task for task, _ in qas]})))
    rng.shuffle(lines)
    write_text_atomic(out_path, '\n'.join(lines) + '\n')
    return {'records': len(lines), 'tasks': counts, 'examples': examples,
            'per_frame': per_frame, 'questions_per_record': bundle,
            'taught': {n: PRETRAIN_TASKS[n] for n in TASK_MIX if counts[n]}}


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
    from offroad_vla_training.training.tiny_model import build_tiny_model

    untrained = layout.models / 'untrained'
    if untrained.exists():
        shutil.rmtree(untrained)
    build_tiny_model(untrained, seed=scale.seed, tokenizer='byte', corpus=_corpus(layout),
                     **scale.model)
    base = layout.models / 'base'
    seconds = run_jobs([Job('pretrain base (full, generic tasks)', _train_argv(
        'sft', untrained, layout.records / 'pretrain_train.jsonl', base, scale,
        scale.pretrain_steps, scale.pretrain_learning_rate, 'full',
        ['--per_device_train_batch_size', scale.pretrain_batch_size]),
        layout.logs / 'pretrain.log', threads=2)], parallel=1)
    records = (stage_done(layout, 'records', scale) or {}).get('pretrain') or {}
    return {'jobs': seconds, 'steps': scale.pretrain_steps,
            'batch_size': scale.pretrain_batch_size,
            'examples_seen': scale.pretrain_steps * scale.pretrain_batch_size,
            'taught': records.get('taught', {}), 'task_records': records.get('tasks', {}),
            'task_examples': records.get('examples', {})}


# name: (trainer, training records, adapter it starts from or None for the base model)
ADAPTERS = {
    'sft_raw': ('sft', 'sft_raw_train.jsonl', None),
    'sft_refined': ('sft', 'sft_refined_train.jsonl', None),
    'orpo': ('orpo', 'orpo_train.jsonl', None),
    'orpo_from_sft': ('orpo', 'orpo_train.jsonl', 'sft_refined'),
}


def adapter_dir(layout: Layout, name: str, seed_index: int = 0) -> Path:
    """Where arm ``name`` of training seed ``seed_index`` is saved (seed 0: ``models/<name>``)."""
    return layout.models / (name if seed_index == 0 else f'{name}_seed{seed_index}')


def _adapter_job(layout: Layout, scale: DemoScale, name: str, k: int) -> Job:
    kind, records, init = ADAPTERS[name]
    # Equal budgets: every arm sees adapter_steps x batch_size supervised (chosen) examples;
    # an ORPO step of batch_size pairs scores 2 x batch_size rows.
    extra = ['--seed', scale.seed + k]
    if init:
        extra += ['--init_adapter', adapter_dir(layout, init, k)]
    return Job(adapter_dir(layout, name, k).name, _train_argv(
        kind, layout.models / 'base', layout.records / records, adapter_dir(layout, name, k),
        scale, scale.adapter_steps, scale.learning_rate, 'lora', extra),
        layout.logs / f'train_{adapter_dir(layout, name, k).name}.log')


def stage_adapters(layout: Layout, scale: DemoScale) -> dict:
    seeds = max(1, scale.seeds)
    first = [n for n, spec in ADAPTERS.items() if spec[2] is None and spec[0] == 'sft']
    later = [n for n in ADAPTERS if n not in first]
    seconds = {}
    # SFT arms first (ORPO from the SFT-refined adapter needs it), then both ORPO arms.
    for wave in (first, later):
        seconds.update(run_jobs([_adapter_job(layout, scale, n, k) for k in range(seeds)
                                 for n in wave], parallel=2))
    return {'jobs': seconds, 'seeds': seeds,
            'examples_per_arm': scale.adapter_steps * scale.batch_size,
            'arms': {n: {'trainer': kind, 'records': rec, 'init': init or 'base model',
                         'folders': [str(adapter_dir(layout, n, k)) for k in range(seeds)]}
                     for n, (kind, rec, init) in ADAPTERS.items()}}


EVAL_RUNS = {
    # name in the tables: (adapter, baseline in-context demos[, model folder under models/])
    'Untrained model (random weights)': (None, False, 'untrained'),
    'Base model + in-context demos': (None, True),
    'Base model (no adapter)': (None, False),
    'SFT, raw language': ('sft_raw', False),
    'SFT, refined language': ('sft_refined', False),
    'Terrain-aware ORPO': ('orpo', False),
    'ORPO from SFT-refined adapter': ('orpo_from_sft', False),
}


def _evaluate_options() -> set:
    from offroad_vla_training.evaluation.evaluate import build_parser

    return {o for action in build_parser()._actions for o in action.option_strings}


def stage_evaluate(layout: Layout, scale: DemoScale) -> dict:
    jobs, runs = [], {}
    options = _evaluate_options()
    for name, spec in EVAL_RUNS.items():
        adapter, baseline = spec[0], spec[1]
        model = layout.models / (spec[2] if len(spec) > 2 else 'base')
        for k in range(max(1, scale.seeds) if adapter else 1):
            out = eval_dir(layout, name, k)
            runs.setdefault(name, []).append(str(out))
            argv = ['--dataset', layout.root, '--split', 'testing', '--model', model,
                    '--out', out, '--name', name if k == 0 else f'{name} (seed {k})',
                    '--max-frames', scale.eval_frames, '--batch-size', 8, '--plots', 6,
                    '--device', 'cpu', '--no-progress']
            if adapter:
                argv += ['--adapter', adapter_dir(layout, adapter, k)]
            else:
                # No adapter, no contract file: the settings the adapters are trained with.
                argv += ['--decimals', scale.decimals]
                if '--image-max-pixels' in options:
                    argv += ['--image-max-pixels', scale.image_max_pixels]
            if baseline:
                argv += ['--baseline', layout.records / 'sft_refined_train.jsonl']
            jobs.append(Job(f'evaluate {out.name}', module('offroad_vla_training.evaluate',
                                                           *argv),
                            layout.logs / f'eval_{out.name}.log'))
    return {'jobs': run_jobs(jobs, parallel=2), 'runs': runs, 'seeds': max(1, scale.seeds)}


def stage_node(layout: Layout, scale: DemoScale) -> dict:
    bags = sorted((layout.bags / 'testing').iterdir())
    jobs = []
    for bag in bags:
        name = f'ORPO through planner_node ({bag.name})'
        argv = ['--bag', bag, '--through-node', '--model', layout.models / 'base',
                '--adapter', layout.models / 'orpo', '--out', layout.evals / f'node_{bag.name}',
                '--name', name, '--max-frames', scale.node_frames, '--plots', 4,
                '--device', 'cpu', '--no-progress']
        jobs.append(Job(name, module('offroad_vla_training.evaluate', *argv),
                        layout.logs / f'node_{bag.name}.log', threads=2))
    return {'jobs': run_jobs(jobs, parallel=1)}


def stage_report(layout: Layout, scale: DemoScale) -> dict:
    from offroad_vla_training.evaluation.report import write_report

    path = write_report(layout, scale, EVAL_RUNS, ADAPTERS)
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
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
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
