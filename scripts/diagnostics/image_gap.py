"""Completion loss with the true image and with the images shuffled, split into description
and trajectory tokens, for a model (and optional adapter) on held-out SFT records
(diagnostic: how much does the image tell each part of the answer?).

    .venv/bin/python scripts/diagnostics/image_gap.py --model BASE [--adapter A] \\
        --records VALIDATION_SFT.jsonl [--n 64]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--model', required=True)
    p.add_argument('--adapter', default=None)
    p.add_argument('--records', required=True)
    p.add_argument('--n', type=int, default=64)
    p.add_argument('--max-pixels', type=int, default=128 * 96)
    args = p.parse_args(argv)
    from train_direct import measure

    from offroad_vla_planner.model_io import load_model, load_processor
    from offroad_vla_training.training.collate import VlmCollator, read_records

    model = load_model(args.model, dtype='float32', device='cpu', adapter=args.adapter)
    processor = load_processor(args.model, max_pixels=args.max_pixels)
    records = read_records(args.records, 'sft')[0][:args.n]
    collator = VlmCollator(processor, image_max_pixels=args.max_pixels)
    out = measure(model, collator, processor.tokenizer, records)
    out['desc_gap'] = out['desc_shuf'] - out['desc']
    out['traj_gap'] = out['traj_shuf'] - out['traj']
    print(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
