"""Try demo settings on the validation drives: a new base, the SFT arm on refined language for
two training seeds, and its evaluation (one-off diagnostic, never the test split).

    source scripts/ros_env.sh && .venv/bin/python scripts/diagnostics/validate_settings.py \\
        OUT [field=value ...] [--seeds 2] [--split validation]

Each ``field=value`` replaces a field of the demo's 'full' scale (``demo/scales.py``), for
instance ``pretrain_steps=3200`` or ``pretrain_batch_size=8``; ``image_max_pixels=N`` sets
the model's ``max_pixels`` too. World, records and base are made in OUT as the demo makes them
(reused when OUT already holds them with the same settings); the arms go to
``OUT/models/sft_refined[_seedK]`` and the evaluations to ``OUT/eval/val_K``. Score them beside
the floors with ``score_runs.py --records OUT/records/sft_refined_train.jsonl OUT/eval/val_*``.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from offroad_vla_training.demo import run as demo
from offroad_vla_training.demo.jobs import Job, module, run_jobs


def scale_with(overrides) -> demo.DemoScale:
    full = demo.SCALES['full']
    fields = {}
    for item in overrides:
        key, sep, value = item.partition('=')
        if not sep or not hasattr(full, key) or key == 'model':
            raise SystemExit(f'not a scale field=value: {item!r}')
        kind = type(getattr(full, key))
        if kind is bool:  # bool('false') is True: read the word
            if value.lower() not in ('true', 'false'):
                raise SystemExit(f'{key} takes true or false, got {value!r}')
            fields[key] = value.lower() == 'true'
        else:
            fields[key] = kind(value)
    if 'image_max_pixels' in fields:
        fields['model'] = {**full.model, 'max_pixels': fields['image_max_pixels']}
    return dataclasses.replace(full, **fields)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('out')
    parser.add_argument('overrides', nargs='*', metavar='field=value')
    parser.add_argument('--seeds', type=int, default=2)
    parser.add_argument('--split', default='validation')
    args = parser.parse_args(argv)
    scale = scale_with(args.overrides)
    layout = demo.Layout(Path(args.out).resolve())
    layout.out.mkdir(parents=True, exist_ok=True)
    for stage in ('world', 'records', 'base'):
        if demo.stage_done(layout, stage, scale) is None:
            t0 = time.monotonic()
            info = demo.STAGE_FUNCS[stage](layout, scale)
            demo.mark_done(layout, stage, scale, time.monotonic() - t0, info)
    seeds = range(args.seeds)
    run_jobs([demo.adapter_job(layout, scale, 'sft_refined', k) for k in seeds], parallel=2)
    jobs = []
    for k in seeds:
        argv = ['--dataset', layout.root, '--split', args.split, '--out',
                layout.evals / f'val_{k}', '--name', f'sft_refined seed {k}',
                '--batch-size', 8, '--plots', 0, '--device', 'cpu', '--no-progress',
                *demo.arm_model_argv(layout, scale, 'sft_refined', k)]
        jobs.append(Job(f'evaluate seed {k}', module('offroad_vla_training.evaluate', *argv),
                        layout.logs / f'eval_val_{k}.log'))
    run_jobs(jobs, parallel=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())
