"""The generic pretraining records of the demo base: captions and image-reading tasks,
never the plan."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.jsonl import iter_jsonl


# The generic pretraining task: a caption, not a plan.
PRETRAIN_SYSTEM = 'You describe images.'
PRETRAIN_USER = 'Describe the place, weather, ground and what is in view.'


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
        question = ('Track edges, percent of width, at rows '
                    + ', '.join(str(int(r)) for r in rows) + ' percent of height?')
        return question, ','.join(parts)
    if task == 'track_top':
        rows = np.nonzero((mask > 0).any(axis=1))[0]
        answer = 'none' if rows.size == 0 else str(int(round(100.0 * rows.min() / h)))
        return 'Track top row, percent of height?', answer
    visible = [o for o in seq.visible(ts, w, h) if o['kind'] in KIND_WORDS]
    if task == 'track_shape':
        return 'Track shape?', _shape_words(mask, visible, rng)
    if task == 'locate':
        rocks = [o for o in visible if o['kind'] == 'rock']
        if len(rocks) >= 2 and rng.random() < 0.4:
            points = ','.join(f'[{o["local"][0]:.1f},{o["local"][1]:.1f}]' for o in rocks)
            return 'Rocks in view, [x,y] metres, nearest first?', points
        kind = str(rng.choice(sorted(KIND_WORDS)) if rng.random() < 0.3 or not visible
                   else visible[0]['kind'])
        word = KIND_WORDS[kind][0]
        question = f'Nearest {word}, [x,y] metres?'
        hits = [o for o in visible if o['kind'] == kind]
        if not hits:
            return question, f'There is no {word} in view.'
        x, y = hits[0]['local'][:2]
        return question, f'[{x:.1f},{y:.1f}]'
    if task == 'count':
        if rng.random() < 0.5:
            n = sum(o['kind'] == 'rock' for o in visible)
            return f'Rocks within {VIEW_RANGE_M:g} m?', str(n)
        return f'Obstacles within {VIEW_RANGE_M:g} m?', str(len(visible))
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
                question = 'One answer per line.\n' + '\n'.join(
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
