"""How well a demo base answers its generic pretraining tasks on held-out frames (diagnostic).

Makes the generic task records (``demo.pretrain.pretrain_records``) for the frames of a validation
SFT record file, answers them greedily with the model, and scores each task: track edges and
track top (mean absolute error, percent of the image), locate (metres, on frames where the
object exists and the answer is a position), count (exact). Next to each: the same score for
always answering the training mean (a floor).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/diagnostics/base_tasks.py \\
        --model demo_output/models/base --records V_raw.jsonl --train T_pretrain.jsonl
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

NUM = re.compile(r'-?\d+(?:\.\d+)?')


def numbers(text):
    return [float(v) for v in NUM.findall(text)]


def split_lines(text, n):
    """The answers of a bundle (one per line); the text itself for one question."""
    if n == 1:
        return [text]
    parts = text.strip().split('\n')
    return (parts + [''] * n)[:n]


def score(task, answer, truth):
    """Absolute error (or 0/1 miss for count), None when not comparable."""
    a, t = numbers(answer), numbers(truth)
    if task == 'count':
        return None if not t else float(a[:1] != t[:1])
    if not t:
        return None
    if len(a) != len(t):
        return float('nan')
    return float(np.mean(np.abs(np.array(a) - np.array(t))))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--model', required=True)
    p.add_argument('--records', required=True, help='raw SFT records of held-out frames')
    p.add_argument('--train', default=None, help='pretraining records (for the mean floor)')
    p.add_argument('--max-pixels', type=int, default=128 * 96)
    p.add_argument('--limit', type=int, default=96)
    p.add_argument('--bundle', type=int, default=3, help='questions per record (as trained)')
    p.add_argument('--out', default=None)
    args = p.parse_args(argv)

    import torch

    from offroad_vla_planner.model_io import load_model, load_processor, render_prompt
    from offroad_vla_training.demo.pretrain import pretrain_records
    from offroad_vla_training.training.collate import load_image

    tmp = Path(tempfile.mkdtemp()) / 'tasks.jsonl'
    pretrain_records(Path(args.records), tmp, per_frame=3, seed=99, bundle=args.bundle)
    records = [json.loads(line) for line in tmp.read_text().splitlines()][:args.limit]
    model = load_model(args.model, dtype='float32', device='cpu')
    processor = load_processor(args.model, max_pixels=args.max_pixels)
    tok = processor.tokenizer
    results = {}
    train_answers = {}
    if args.train:
        for line in open(args.train):
            r = json.loads(line)
            tasks = r['meta'].get('tasks', [r['meta']['task']])
            text = r['completion'][0]['content'][0]['text']
            for task, a in zip(tasks, split_lines(text, len(tasks))):
                train_answers.setdefault(task, []).append(a)
    singles = []   # (task, truth) per question, for the constant-answer floor
    for r in records:
        tasks = r['meta']['tasks']
        truth = r['completion'][0]['content'][0]['text']
        if tasks == ['caption']:
            continue
        prompt = render_prompt(processor, r['prompt'], True)
        enc = processor(text=[prompt], images=[load_image(r['images'][0], args.max_pixels)],
                        return_tensors='pt')
        with torch.no_grad():
            out = model.generate(**enc, max_new_tokens=96, do_sample=False)
        answer = tok.decode(out[0, enc['input_ids'].shape[1]:], skip_special_tokens=True)
        truths, answers = split_lines(truth, len(tasks)), split_lines(answer, len(tasks))
        for task, t_, a_ in zip(tasks, truths, answers):
            singles.append((task, t_))
            row = results.setdefault(task, {'err': [], 'floor': [], 'examples': []})
            e = score(task, a_, t_)
            if e is not None:
                row['err'].append(e)
            if len(row['examples']) < 3:
                row['examples'].append({'truth': t_, 'answer': a_})
    summary = {}
    for task, row in results.items():
        errs = np.array(row['err'], dtype=float)
        floor = None
        pool = [numbers(a) for a in train_answers.get(task, [])]
        if pool:
            # The most common answer length's mean (a constant answer).
            lengths = [len(v) for v in pool if v]
            if lengths:
                n = max(set(lengths), key=lengths.count)
                mean = np.mean([v for v in pool if len(v) == n], axis=0)
                if task == 'count':
                    mean = np.round(mean)
                const = ','.join(f'{v:.1f}' for v in mean)
                floor_errs = []
                for task_, truth in singles:
                    if task_ != task:
                        continue
                    e = score(task, const, truth)
                    if e is not None:
                        floor_errs.append(e)
                floor = float(np.nanmean(floor_errs)) if floor_errs else None
        summary[task] = {'n': int(errs.size), 'mean_error': float(np.nanmean(errs))
                         if errs.size else None,
                         'unparsed_or_wrong_length': int(np.isnan(errs).sum()),
                         'constant_answer_error': floor, 'examples': row['examples']}
    text = json.dumps(summary, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
