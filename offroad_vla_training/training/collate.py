"""Training records -> model batches for a Qwen3-VL style processor (SFT and ORPO).

Records are the JSON lines written by ``build_sft`` (``prompt``, ``completion``, ``images``) and
``build_orpo`` (``prompt``, ``chosen``, ``rejected``, ``images``), in TRL's conversational
layout with one ``{"type": "image"}`` placeholder per image. Each example is rendered with the
processor's chat template exactly as the planner renders its prompt at inference (generation
prompt included), the images go through the processor after a pixel-budget resize, and the
completion is appended as plain tokens whose labels are the only ones not masked (-100).

Besides ``input_ids``, ``attention_mask`` and ``labels`` a batch carries ``pixel_values``,
``image_grid_thw`` and ``mm_token_type_ids``: Qwen3-VL needs the last one to tell image
positions apart when it builds its multimodal rotary positions (DESIGN.md section 7).

The preference collator packs each pair into one row (``pairs``): the prompt, the image and the
tokens both completions begin with are encoded once, and a tree-shaped attention mask keeps the
rejected branch from seeing the chosen one.
"""
from __future__ import annotations

import json
import logging
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.pixels import fit_pixel_budget
from offroad_vla_training.training.pairs import IGNORE_INDEX, pack_pair, pair_attention

LOG = logging.getLogger(__name__)
SFT_KEYS = ('prompt', 'completion', 'images')
ORPO_KEYS = ('prompt', 'chosen', 'rejected', 'images')


# ----- images -----

def load_image(source, max_pixels: int):
    """A path or an RGB uint8 array -> an RGB PIL image within the pixel budget."""
    from PIL import Image

    if isinstance(source, (str, os.PathLike)):
        with Image.open(source) as handle:
            image = handle.convert('RGB')
    elif isinstance(source, np.ndarray):
        image = Image.fromarray(np.ascontiguousarray(source)).convert('RGB')
    elif isinstance(source, Image.Image):
        image = source.convert('RGB')
    else:
        raise TypeError(f'image must be a path, numpy array or PIL image, got '
                        f'{type(source).__name__}')
    return fit_pixel_budget(image, max_pixels)


# ----- records -----

def clean_messages(messages: Sequence[dict]) -> List[dict]:
    """Drop the ``None`` keys that Arrow adds when it unifies content parts of mixed types."""
    out = []
    for message in messages:
        content = message['content']
        if isinstance(content, list):
            content = [{k: v for k, v in part.items() if v is not None} for part in content]
        out.append({'role': message['role'], 'content': content})
    return out


def _count_images(messages: Sequence[dict]) -> int:
    total = 0
    for message in messages:
        content = message.get('content')
        if isinstance(content, list):
            total += sum(1 for part in content if isinstance(part, dict)
                         and part.get('type') == 'image')
    return total


def _is_messages(value: Any) -> bool:
    return (isinstance(value, list) and bool(value)
            and all(isinstance(m, dict) and 'role' in m and 'content' in m for m in value))


def check_record(record: Any, kind: str, base_dir: Optional[Path] = None) -> Tuple[
        Optional[dict], Optional[str]]:
    """Validate one JSON record; return (record with absolute image paths, None) or (None, why).

    ``kind`` is 'sft' or 'orpo'. Relative image paths are resolved against ``base_dir``. The
    record's ``meta`` (trajectory format, ground truth) is kept when present.
    """
    keys = SFT_KEYS if kind == 'sft' else ORPO_KEYS
    if not isinstance(record, dict):
        return None, 'not a JSON object'
    missing = [k for k in keys if k not in record]
    if missing:
        return None, f'missing key {missing[0]!r}'
    for key in keys[:-1]:
        if not _is_messages(record[key]):
            return None, f'{key!r} is not a list of chat messages'
    images = record['images']
    if isinstance(images, str):
        images = [images]
    if not isinstance(images, list) or not all(isinstance(p, str) for p in images):
        return None, "'images' is not a list of paths"
    if _count_images(record['prompt']) != len(images):
        return None, 'number of image placeholders differs from number of images'
    resolved = []
    for path in images:
        p = Path(path)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.is_file():
            return None, 'image file missing'
        resolved.append(str(p))
    out = {k: record[k] for k in keys}
    out['images'] = resolved
    if isinstance(record.get('meta'), dict):
        # Not for the model: the trainers write the train/serve contract from it.
        out['meta'] = record['meta']
    return out, None


@dataclass
class RecordReport:
    """What ``read_records`` kept and skipped (and why)."""

    path: str
    kept: int = 0
    skipped: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        why = ', '.join(f'{n} {reason}' for reason, n in self.skipped.most_common())
        return (f'{self.path}: {self.kept} records kept, {sum(self.skipped.values())} skipped'
                + (f' ({why})' if why else ''))


def read_records(path: str, kind: str, max_records: int = 0) -> Tuple[List[dict], RecordReport]:
    """Read SFT (``kind='sft'``) or ORPO (``kind='orpo'``) JSON lines, skipping bad ones.

    A malformed line, a record without the expected keys or a missing image is counted in the
    report and skipped; the run goes on. ``max_records`` > 0 stops after that many good ones.
    """
    if kind not in ('sft', 'orpo'):
        raise ValueError(f"kind must be 'sft' or 'orpo', got {kind!r}")
    report = RecordReport(path=str(path))
    records: List[dict] = []
    base = Path(path).resolve().parent
    with open(path, encoding='utf-8') as handle:
        for line in handle:
            if not line.strip():
                continue
            try:
                raw = json.loads(line)
            except json.JSONDecodeError:
                report.skipped['malformed JSON'] += 1
                continue
            record, why = check_record(raw, kind, base)
            if record is None:
                report.skipped[why] += 1
                continue
            records.append(record)
            report.kept += 1
            if max_records and len(records) >= max_records:
                break
    return records, report


# ----- text -----

def render_texts(processor, prompt: Sequence[dict], completion: Sequence[dict]
                 ) -> Tuple[str, str]:
    """(prompt text with the generation prompt, completion text) through the chat template.

    The completion text is what the template appends after the generation prompt for the
    assistant turn, so it ends with the end-of-turn token the model must learn to emit. The
    newline the template writes after that token is dropped: generation stops before it.
    """
    from offroad_vla_planner.model_io import render_prompt

    prompt = clean_messages(prompt)
    completion = clean_messages(completion)
    # The planner renders its prompt with this same function (one source of model text).
    prompt_text = render_prompt(processor, prompt, add_generation_prompt=True)
    full_text = render_prompt(processor, prompt + completion, add_generation_prompt=False)
    if not full_text.startswith(prompt_text):
        raise ValueError('the chat template renders the prompt differently with and without '
                         'the assistant turn, so the completion cannot be separated from it')
    completion_text = full_text[len(prompt_text):]
    eos = getattr(processor.tokenizer, 'eos_token', None)
    if eos and completion_text.rstrip('\n').endswith(eos):
        completion_text = completion_text.rstrip('\n')
    return prompt_text, completion_text


# ----- batching -----

@dataclass
class _Encoded:
    prompt_ids: List[int]
    prompt_mm: List[int]
    pixel_values: Any
    image_grid_thw: Any


class VlmCollator:
    """Prompt/completion records -> a padded Qwen3-VL batch with completion-only labels.

    Args:
        processor: the model's processor (tokenizer + image processor + chat template).
        image_max_pixels: pixel budget applied before the processor (see ``fit_pixel_budget``).
        max_length: when > 0, completions are cut so a row has at most this many tokens; the
            prompt (which holds the image tokens) is never cut, so a prompt longer than this is
            an error.
    """

    def __init__(self, processor, image_max_pixels: int = 65536, max_length: int = 0) -> None:
        self.processor = processor
        self.tokenizer = processor.tokenizer
        self.image_max_pixels = int(image_max_pixels)
        self.max_length = int(max_length or 0)
        pad = self.tokenizer.pad_token_id
        self.pad_id = self.tokenizer.eos_token_id if pad is None else pad

    # One prompt (with its images) -> ids; shared by chosen and rejected in ORPO.
    def _encode_prompt(self, prompt_text: str, images: Sequence) -> _Encoded:
        pil = [load_image(img, self.image_max_pixels) for img in images]
        enc = self.processor(text=[prompt_text], images=pil or None, return_tensors='pt')
        ids = enc['input_ids'][0].tolist()
        if 'mm_token_type_ids' in enc:
            mm = enc['mm_token_type_ids'][0].tolist()
        else:
            mm = [0] * len(ids)
        if self.max_length and len(ids) >= self.max_length:
            raise ValueError(f'max_length {self.max_length} leaves no room for the completion: '
                             f'the prompt with its image takes {len(ids)} tokens')
        return _Encoded(ids, mm, enc.get('pixel_values'), enc.get('image_grid_thw'))

    def _completion_ids(self, text: str, prompt_len: int) -> List[int]:
        ids = self.tokenizer(text, add_special_tokens=False)['input_ids']
        if self.max_length:
            ids = ids[:self.max_length - prompt_len]
        return ids

    def _encode(self, example: dict, completion_keys: Sequence[str]) -> Tuple[
            _Encoded, List[List[int]]]:
        """The prompt with its images, encoded once, and the token ids of each completion."""
        prompt_text = None
        encoded = None
        completions = []
        for key in completion_keys:
            p_text, c_text = render_texts(self.processor, example['prompt'], example[key])
            if encoded is None:
                prompt_text = p_text
                encoded = self._encode_prompt(prompt_text, example.get('images') or [])
            elif p_text != prompt_text:
                raise ValueError(f'the prompt renders differently next to {key!r}')
            completions.append(self._completion_ids(c_text, len(encoded.prompt_ids)))
        return encoded, completions

    def _pad(self, rows: Sequence[Tuple[List[int], List[int], List[int]]]) -> Dict[str, Any]:
        import torch

        width = max(len(r[0]) for r in rows)
        n = len(rows)
        input_ids = torch.full((n, width), self.pad_id, dtype=torch.long)
        labels = torch.full((n, width), IGNORE_INDEX, dtype=torch.long)
        attention = torch.zeros((n, width), dtype=torch.long)
        mm = torch.zeros((n, width), dtype=torch.long)
        # Right padding: the completion of every row starts right after its own prompt, and
        # causal attention never sees the padding that follows.
        for i, (ids, lab, mmi) in enumerate(rows):
            input_ids[i, :len(ids)] = torch.tensor(ids)
            labels[i, :len(lab)] = torch.tensor(lab)
            attention[i, :len(ids)] = 1
            mm[i, :len(mmi)] = torch.tensor(mmi)
        return {'input_ids': input_ids, 'attention_mask': attention, 'labels': labels,
                'mm_token_type_ids': mm}

    @staticmethod
    def _vision(encoded: Sequence[_Encoded]) -> Dict[str, Any]:
        import torch

        pixels = [e.pixel_values for e in encoded if e.pixel_values is not None]
        grids = [e.image_grid_thw for e in encoded if e.image_grid_thw is not None]
        if not pixels:
            return {}
        return {'pixel_values': torch.cat(pixels, dim=0), 'image_grid_thw': torch.cat(grids)}

    def __call__(self, examples: Sequence[dict]) -> Dict[str, Any]:
        rows, encoded = [], []
        for example in examples:
            e, (comp,) = self._encode(example, ('completion',))
            rows.append((e.prompt_ids + comp, [IGNORE_INDEX] * len(e.prompt_ids) + comp,
                         e.prompt_mm + [0] * len(comp)))
            encoded.append(e)
        batch = self._pad(rows)
        batch.update(self._vision(encoded))
        return batch


class PreferenceCollator(VlmCollator):
    """ORPO pairs -> B packed rows (``pairs.pack_pair``), one image each.

    Besides the usual keys the batch holds a (B, 1, L, L) boolean ``attention_mask``,
    ``pair_part`` (whose completion each label belongs to), ``pair_split`` (S, M per row) and
    ``pair_length``; ``logprobs.pair_logps`` scores it. ``max_length`` cuts each completion as
    in a row of its own, so a packed row may be longer than ``max_length``.
    """

    def __call__(self, examples: Sequence[dict]) -> Dict[str, Any]:
        import torch

        packed, encoded = [], []
        for example in examples:
            e, (chosen, rejected) = self._encode(example, ('chosen', 'rejected'))
            packed.append(pack_pair(e.prompt_ids, e.prompt_mm, chosen, rejected))
            encoded.append(e)
        batch = self._pad([(x.ids, x.labels, x.mm) for x in packed])
        part = torch.zeros_like(batch['labels'])
        for i, x in enumerate(packed):
            part[i, :len(x.part)] = torch.tensor(x.part)
        splits = torch.tensor([[x.shared_end, x.branch] for x in packed], dtype=torch.long)
        lengths = torch.tensor([len(x.ids) for x in packed], dtype=torch.long)
        batch.update(attention_mask=pair_attention(splits, lengths, part.shape[1]),
                     pair_part=part, pair_split=splits, pair_length=lengths)
        batch.update(self._vision(encoded))
        return batch
