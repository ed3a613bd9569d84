"""Linear probes: where does the image stop informing the answer? (one-off diagnostic)

Ridge readouts fitted on one split's frames and scored on another (validation, never test):

- ``pixels``: the image itself, area-resized to 16x12 RGB (is the turn in the pixels at all?);
- ``vision_mean`` / ``vision_flat``: the model's image tokens after the merger, mean-pooled or
  flattened (does the vision tower keep where the track goes?);
- ``llm_last``: the decoder's last hidden state at the final prompt token, where generation
  starts (does the decoder carry it to the answer?).

For each: the turn side of clear turns (final waypoint more than 1.5 m to one side; balanced
accuracy of the sign of the predicted final x), climb vs descent of clear slopes (final z more
than 0.4 m), and the mean XY L2 of the whole 8-point trajectory read out linearly, next to
the mean-training-trajectory floor.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/diagnostics/probe_features.py \\
        --root demo_output/world/ORAD-3D --model demo_output/models/base [--adapter A]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def frames_of(root, split, limit=None, stride=1):
    from offroad_vla_training.data.orad3d import OradDataset

    frames = list(OradDataset(root).iter_frames(split))
    frames = frames[::stride]
    return frames[:limit] if limit else frames


def features(model, processor, frames, max_pixels, want_llm=True, batch=8):
    """{name: (N, D)} feature matrices for the frames."""
    import torch

    from offroad_vla_planner.model_io import render_prompt
    from offroad_vla_planner.prompting import prompt_messages
    from offroad_vla_training.training.collate import load_image

    out = {'pixels': [], 'vision_mean': [], 'vision_flat': [], 'llm_last': []}
    prompt = render_prompt(processor, prompt_messages('reason', 8, 0.5, 1), True)
    inner = model.get_base_model() if hasattr(model, 'get_base_model') else model
    for start in range(0, len(frames), batch):
        chunk = frames[start:start + batch]
        pil = [load_image(str(f.image_path), max_pixels) for f in chunk]
        for im in pil:
            small = np.asarray(im.resize((16, 12)), dtype=np.float32) / 255.0
            out['pixels'].append(small.ravel())
        enc = processor(text=[prompt] * len(chunk), images=pil, return_tensors='pt',
                        padding=True)
        with torch.no_grad():
            vis = inner.model.get_image_features(enc['pixel_values'], enc['image_grid_thw'])
            for emb in vis.pooler_output:
                out['vision_mean'].append(emb.mean(0).numpy())
                out['vision_flat'].append(emb.reshape(-1).numpy())
            if want_llm:
                res = model(**enc, output_hidden_states=True, use_cache=False)
                last = enc['attention_mask'].sum(1) - 1
                h = res.hidden_states[-1]
                for i in range(len(chunk)):
                    out['llm_last'].append(h[i, last[i]].numpy())
    return {k: np.stack(v) for k, v in out.items() if v}


def ridge_fit(X, Y, lam):
    mu, sd = X.mean(0), X.std(0) + 1e-6
    Xs = (X - mu) / sd
    ym = Y.mean(0)
    n, d = Xs.shape
    if d > n:
        K = Xs @ Xs.T
        alpha = np.linalg.solve(K + lam * np.eye(n), Y - ym)
        W = Xs.T @ alpha
    else:
        W = np.linalg.solve(Xs.T @ Xs + lam * np.eye(d), Xs.T @ (Y - ym))
    return lambda Z: ((Z - mu) / sd) @ W + ym


def balanced_sign_accuracy(pred, truth, threshold):
    clear = np.abs(truth) > threshold
    if not clear.any():
        return float('nan'), 0, 0
    recalls = []
    pos = clear & (truth > 0)
    neg = clear & (truth < 0)
    for m, s in ((pos, 1), (neg, -1)):
        if m.any():
            recalls.append(float(np.mean(np.sign(pred[m]) == s)))
    return float(np.mean(recalls)), int(pos.sum()), int(neg.sum())


def l2_avg(pred, gt):
    """Mean XY L2 over the 8 waypoints (all horizons), per frame averaged."""
    return float(np.linalg.norm(pred[:, :, :2] - gt[:, :, :2], axis=-1).mean())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--root', required=True)
    p.add_argument('--model', required=True)
    p.add_argument('--adapter', default=None)
    p.add_argument('--fit-split', default='training')
    p.add_argument('--eval-split', default='validation')
    p.add_argument('--max-pixels', type=int, default=128 * 96)
    p.add_argument('--fit-stride', type=int, default=2)
    p.add_argument('--lams', type=float, nargs='+', default=[1.0, 10.0, 100.0, 1000.0])
    p.add_argument('--no-llm', action='store_true')
    p.add_argument('--out', default=None, help='write the figures as JSON here')
    args = p.parse_args(argv)

    from offroad_vla_planner.model_io import load_model, load_processor

    t0 = time.time()
    model = load_model(args.model, dtype='float32', device='cpu', adapter=args.adapter)
    processor = load_processor(args.model, max_pixels=args.max_pixels)
    fit = frames_of(args.root, args.fit_split, stride=args.fit_stride)
    ev = frames_of(args.root, args.eval_split)
    Ffit = features(model, processor, fit, args.max_pixels, not args.no_llm)
    Fev = features(model, processor, ev, args.max_pixels, not args.no_llm)
    Yfit = np.stack([f.waypoints for f in fit])
    Yev = np.stack([f.waypoints for f in ev])
    mean_traj = np.broadcast_to(Yfit.mean(0), Yev.shape)
    result = {'fit_frames': len(fit), 'eval_frames': len(ev),
              'fit_sequences': len({f.sequence for f in fit}),
              'eval_sequences': len({f.sequence for f in ev}),
              'floor_mean_trajectory_l2': l2_avg(mean_traj, Yev), 'probes': {}}
    bx, nl, nr = balanced_sign_accuracy(np.zeros(len(ev)) + 1e-9, Yev[:, -1, 0], 1.5)
    result['clear_turns_eval'] = {'right': nl, 'left': nr}
    for name in Ffit:
        best = None
        for lam in args.lams:
            f = ridge_fit(Ffit[name], Yfit.reshape(len(fit), -1), lam * Ffit[name].shape[1]
                          / 100.0)
            pred = f(Fev[name]).reshape(Yev.shape)
            row = {'lambda': lam, 'l2_avg': l2_avg(pred, Yev),
                   'turn_bal_acc': balanced_sign_accuracy(pred[:, -1, 0], Yev[:, -1, 0],
                                                          1.5)[0],
                   'slope_bal_acc': balanced_sign_accuracy(pred[:, -1, 2], Yev[:, -1, 2],
                                                           0.4)[0],
                   'final_x_r': float(np.corrcoef(pred[:, -1, 0], Yev[:, -1, 0])[0, 1])}
            if best is None or row['l2_avg'] < best['l2_avg']:
                best = row
        result['probes'][name] = best
    result['seconds'] = time.time() - t0
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
