"""Small SFT / ORPO record files for trainer tests, in the exact build_sft / build_orpo format.

Prompts come from ``prompting.prompt_messages`` and completions from
``trajectory.format_completion``, the same sources the record builders use; the images are
tiny PNGs of a track bending left or right so the examples differ in what they show.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import List

import numpy as np

from offroad_vla_planner.prompting import completion_messages, prompt_messages
from offroad_vla_planner.trajectory import format_completion

NUM_WAYPOINTS = 4
DECIMALS = 1

_SCENES = (
    ('Turn gently left on flat dirt.', -1.0, 0.0),
    ('Turn sharply right and climb.', 2.0, 0.6),
    ('Go straight on flat grass.', 0.0, 0.0),
    ('Turn gently right and descend.', 1.0, -0.5),
)


def _track_image(curve: float, climb: float, width: int = 96, height: int = 64) -> np.ndarray:
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[:, :] = (70, 120 + int(40 * climb), 60)
    for row in range(height // 3, height):
        depth = (height - row) / height
        centre = width / 2 + curve * 25 * depth ** 2
        half = 4 + 16 * (1 - depth)
        lo, hi = int(max(0, centre - half)), int(min(width, centre + half))
        image[row, lo:hi] = (150, 120, 90)
    return image


def _waypoints(curve: float, climb: float) -> np.ndarray:
    t = np.arange(1, NUM_WAYPOINTS + 1, dtype=float)
    return np.stack([0.3 * curve * t ** 1.5, 2.0 * t, climb * 0.3 * t], axis=1)


def compact_bins(count: int = 16):
    """Compact bins fitted on the fixture's trajectories (and its negatives)."""
    from offroad_vla_planner.compact import fit_bins

    points = [_waypoints(curve, climb) for _, curve, climb in _SCENES]
    return fit_bins(points + [p * np.array([-1.0, 1.0, -1.0]) + np.array([0.5, 0.0, 0.4])
                              for p in points], count)


def write_records(folder: Path, bins=None) -> dict:
    """Write images, ``sft.jsonl`` and ``orpo.jsonl`` into ``folder``; return their paths.
    ``bins`` (``compact.CompactBins``): the compact trajectory format."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    fmt = 'text' if bins is None else 'compact'
    prompt = prompt_messages('reason', num_waypoints=NUM_WAYPOINTS, dt=0.5, decimals=DECIMALS,
                             trajectory_format=fmt)
    sft: List[dict] = []
    orpo: List[dict] = []
    for i, (text, curve, climb) in enumerate(_SCENES):
        path = folder / f'frame_{i}.png'
        Image.fromarray(_track_image(curve, climb)).save(path)
        points = _waypoints(curve, climb)
        # The paper's hard negative keeps the text and swaps in a geometrically wrong path;
        # here the elevation is flipped and the bend mirrored.
        negative = points * np.array([-1.0, 1.0, -1.0]) + np.array([0.5, 0.0, 0.4])
        # As records.frame_meta writes it: the trainers take the contract from these keys.
        meta = {'dataset': 'fixture', 'split': 'training', 'sequence': 'fixture_seq',
                'timestamp': 1700000000000 + 100 * i, 'waypoints': points.tolist(), 'dt': 0.5,
                'target': 'poses', 'mode': 'reason', 'decimals': DECIMALS}
        if bins is not None:
            meta.update(trajectory_format='compact', compact_bins=bins.to_dict())
        chosen = completion_messages(format_completion(text, points, DECIMALS, bins=bins))
        sft.append({'prompt': prompt, 'completion': chosen, 'images': [str(path)],
                    'meta': meta})
        orpo.append({'prompt': prompt, 'chosen': chosen,
                     'rejected': completion_messages(format_completion(text, negative,
                                                                       DECIMALS, bins=bins)),
                     'images': [str(path)], 'meta': {**meta, 'negative_score': 1.0}})
    files = {'sft': folder / 'sft.jsonl', 'orpo': folder / 'orpo.jsonl', 'folder': folder}
    for key, rows in (('sft', sft), ('orpo', orpo)):
        files[key].write_text(''.join(json.dumps(r) + '\n' for r in rows))
    return files
