"""Train a demo model directly (plain torch loop, no Trainer) and measure what the image adds.

One-off diagnostic, not a demo stage. Trains the whole model (``--modules full``) or LoRA on
the decoder (``--modules lora``) on SFT records, then on held-out records (validation, never
test) reports the completion loss split into description tokens and trajectory tokens, each
with the true image and with the images shuffled across the batch: the gap is what the image
tells the model about that part of the answer.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/diagnostics/train_direct.py \\
        --model demo_output/models/untrained --records R.jsonl --eval-records V.jsonl \\
        --steps 300 --modules full --out /tmp/run
"""
from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from pathlib import Path


def split_masks(tokenizer, batch):
    """(description mask, trajectory mask) over the label positions of a collated batch."""
    import torch

    labels = batch['labels']
    marker = tokenizer('<trajectory>', add_special_tokens=False)['input_ids']
    desc = torch.zeros_like(labels, dtype=torch.bool)
    traj = torch.zeros_like(labels, dtype=torch.bool)
    for i in range(labels.shape[0]):
        idx = (labels[i] != -100).nonzero().flatten().tolist()
        if not idx:
            continue
        ids = labels[i, idx].tolist()
        cut = 0
        for j in range(len(ids) - len(marker) + 1):
            if ids[j:j + len(marker)] == marker:
                cut = j
                break
        for k, pos in enumerate(idx):
            (traj if k >= cut else desc)[i, pos] = True
    return desc, traj


def token_losses(model, batch):
    import torch
    import torch.nn.functional as F

    labels = batch['labels']
    inputs = {k: v for k, v in batch.items() if k != 'labels'}
    logits = model(**inputs, use_cache=False).logits[:, :-1].float()
    target = labels[:, 1:]
    loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.clamp(min=0).reshape(-1),
                           reduction='none').reshape(target.shape)
    pad = torch.zeros_like(labels[:, :1], dtype=loss.dtype)
    return torch.cat([pad, loss], dim=1)   # aligned with labels positions


def shuffled(batch, collator, examples, rng):
    """The same completions with the images rolled by one across the batch."""
    rolled = [dict(e, images=examples[(i + 1) % len(examples)]['images'])
              for i, e in enumerate(examples)]
    return collator(rolled)


def measure(model, collator, tokenizer, records, batch_size=8):
    import torch

    sums = {k: [0.0, 0] for k in ('desc', 'traj', 'desc_shuf', 'traj_shuf')}
    rng = random.Random(0)
    model.eval()
    with torch.no_grad():
        for start in range(0, len(records) - 1, batch_size):
            ex = records[start:start + batch_size]
            if len(ex) < 2:
                break
            for tag, batch in (('', collator(ex)), ('_shuf', shuffled(None, collator, ex, rng))):
                loss = token_losses(model, batch)
                d, t = split_masks(tokenizer, batch)
                for name, m in (('desc', d), ('traj', t)):
                    sums[name + tag][0] += float(loss[m].sum())
                    sums[name + tag][1] += int(m.sum())
    model.train()
    return {k: (s / n if n else float('nan')) for k, (s, n) in sums.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--model', required=True)
    p.add_argument('--records', required=True)
    p.add_argument('--eval-records', default=None)
    p.add_argument('--steps', type=int, default=300)
    p.add_argument('--batch', type=int, default=16)
    p.add_argument('--lr', type=float, default=1e-3)
    p.add_argument('--modules', choices=('full', 'lora'), default='full')
    p.add_argument('--lora-r', type=int, default=32)
    p.add_argument('--max-pixels', type=int, default=128 * 96)
    p.add_argument('--eval-every', type=int, default=0)
    p.add_argument('--eval-n', type=int, default=64)
    p.add_argument('--out', required=True)
    p.add_argument('--seed', type=int, default=0)
    args = p.parse_args(argv)

    import torch

    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.training.collate import VlmCollator, read_records

    torch.manual_seed(args.seed)
    random.seed(args.seed)
    processor = load_processor(args.model, max_pixels=args.max_pixels)
    model = load_model(args.model, dtype='float32', device='cpu')
    if args.modules == 'lora':
        from peft import get_peft_model

        from offroad_vla_training.training.common import lora_config
        from offroad_vla_training.training.config import SftConfig

        cfg = SftConfig(lora_r=args.lora_r, lora_alpha=2 * args.lora_r)
        model = get_peft_model(model, lora_config(cfg))
    model.train()
    records, _ = read_records(args.records, 'sft')
    evals = read_records(args.eval_records, 'sft')[0][:args.eval_n] if args.eval_records \
        else []
    collator = VlmCollator(processor, image_max_pixels=args.max_pixels)
    tok = processor.tokenizer
    params = [q for q in model.parameters() if q.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.0)
    warm = max(1, args.steps // 10)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(
            math.pi * min(1.0, max(0, s - warm) / max(1, args.steps - warm)))))
    order = []
    log = []
    t0 = time.time()
    for step in range(args.steps):
        if len(order) < args.batch:
            perm = list(range(len(records)))
            random.shuffle(perm)
            order += perm
        ex = [records[i] for i in order[:args.batch]]
        order = order[args.batch:]
        batch = collator(ex)
        loss = token_losses(model, batch)
        d, t = split_masks(tok, batch)
        m = batch['labels'] != -100
        total = loss[m].mean()
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        row = {'step': step + 1, 'loss': float(total), 'desc': float(loss[d].mean()) if d.any()
               else None, 'traj': float(loss[t].mean()), 's': time.time() - t0}
        if (step + 1) % 10 == 0 or step == 0:
            print(json.dumps(row), flush=True)
        if args.eval_every and evals and (step + 1) % args.eval_every == 0:
            row['eval'] = measure(model, collator, tok, evals)
            print(json.dumps({'step': step + 1, 'eval': row['eval']}), flush=True)
        log.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    final = measure(model, collator, tok, evals) if evals else {}
    print(json.dumps({'final_eval': final, 'seconds': time.time() - t0}), flush=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    (out / 'train_direct_log.json').write_text(json.dumps({'args': vars(args), 'log': log,
                                                           'final_eval': final}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
