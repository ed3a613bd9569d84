"""``demo_output/REPORT.md``: the demo's results, stated as measured.

Reads what the stages wrote (``stages/*.json``, each run's ``metrics.json``, the trainers'
``training_log.json``) and writes the report plus ``figures/training_curves.png``. Comparisons
in the text are computed from the numbers, never written in advance.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Tuple


def _load(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _nan(value) -> float:
    return math.nan if value is None else float(value)


def _restore(metrics: dict) -> dict:
    from offroad_vla_training.evaluate import _restore_nan

    return _restore_nan(metrics)


def training_curves(layout, names: Dict[str, str], out: Path) -> Optional[Path]:
    """Loss against step for every trained model; returns the PNG path (None without logs)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    drawn = False
    for folder, label in names.items():
        log = _load(layout.models / folder / 'training_log.json')
        if not log:
            continue
        hist = [h for h in log.get('log_history', []) if 'loss' in h and 'step' in h]
        if not hist:
            continue
        ax = axes[0] if folder == 'base' else axes[1]
        ax.plot([h['step'] for h in hist], [h['loss'] for h in hist], label=label)
        drawn = True
        margins = [h for h in log.get('log_history', []) if 'margin' in h or 'log_odds_margin'
                   in h]
        if margins and folder == 'orpo':
            key = 'margin' if 'margin' in margins[0] else 'log_odds_margin'
            axes[1].plot([h['step'] for h in margins], [h[key] for h in margins], '--',
                         label=f'{label}: chosen - rejected log-odds')
    if not drawn:
        plt.close(fig)
        return None
    axes[0].set_title('Pretraining of the demo base model (captions)')
    axes[1].set_title('LoRA adapters (decoder only)')
    for ax in axes:
        ax.set_xlabel('optimizer step')
        ax.set_ylabel('loss')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _row(metrics: dict) -> Tuple[float, float, float, float]:
    return (_nan(metrics['l2']['window']['avg']), _nan(metrics['failure_rate']),
            _nan(metrics['s_trav']['mean']), _nan(metrics['s_z']['mean']))


def _compare(label_a: str, a: dict, label_b: str, b: dict) -> str:
    la, fa, ta, za = _row(a)
    lb, fb, tb, zb = _row(b)

    def word(x, y, lower_better):
        if math.isnan(x) or math.isnan(y):
            return 'cannot be compared (undefined)'
        if abs(x - y) < 1e-9:
            return 'is equal'
        better = (x < y) if lower_better else (x > y)
        return 'is better' if better else 'is worse'

    return (f'{label_a} vs {label_b}: L2 avg {la:.2f} vs {lb:.2f} m ({word(la, lb, True)}), '
            f'failure rate {100 * fa:.1f} vs {100 * fb:.1f} % ({word(fa, fb, True)}), '
            f'S_trav {ta:.3f} vs {tb:.3f} ({word(ta, tb, False)}), '
            f'S_z {za:.3f} vs {zb:.3f} ({word(za, zb, True)}).')


def write_report(layout, scale, eval_runs: Dict[str, tuple], adapters: Dict[str, tuple]) -> Path:
    from offroad_vla_training.demo import _eval_dir, atomic_write
    from offroad_vla_training.evaluate import results_markdown

    runs: List[Tuple[str, dict]] = []
    contents: Dict[str, dict] = {}
    for name in eval_runs:
        content = _load(_eval_dir(layout, name) / 'metrics.json')
        if content:
            contents[name] = content
            runs.append((name, _restore(content['metrics'])))
    node_runs = []
    for folder in sorted(layout.evals.glob('node_*')):
        content = _load(folder / 'metrics.json')
        if content:
            node_runs.append((content.get('name', folder.name), _restore(content['metrics']),
                              content, folder))
    stages = {p.stem: _load(p) or {} for p in sorted(layout.stages.glob('*.json'))}

    figures = layout.out / 'figures'
    curves = training_curves(layout, {'base': 'base (full, captions)', 'sft_raw': 'SFT raw',
                                      'sft_refined': 'SFT refined', 'orpo': 'ORPO'},
                             figures / 'training_curves.png')
    lines = ['# offroad_vla_planner demo report', '',
             'The whole method on the embedded synthetic off-road world, on this machine, '
             'with no downloads: data -> refined language -> SFT and ORPO LoRA adapters -> '
             'evaluation in-process and through `planner_node` over DDS. Every number below '
             'was measured in this run.', '']
    lines += ['## What ran', '']
    world = stages.get('world', {})
    records = stages.get('records', {})
    scenes = ', '.join(f'{n} {split}' for split, n in (world.get('scenes') or {}).items())
    lines.append(f'- World: drives ({scenes}) of {scale.frames} frames at '
                 f'{scale.width}x{scale.height} (ORAD-3D layout), testing drives also as MCAP '
                 'bags.')
    if records.get('counts'):
        lines.append('- Records: ' + ', '.join(f'`{k}` {v}' for k, v in
                                               records['counts'].items()) + '.')
    model = scale.model
    lines.append(f'- Base model: random Qwen3-VL (text hidden {model["text_hidden_size"]}, '
                 f'{model["text_layers"]} layers; vision depth {model["vision_depth"]}, patch '
                 f'{model["patch_size"]}, merge {model["spatial_merge_size"]}; byte-level '
                 f'vocabulary with {model["byte_merges"]} merges), pretrained from scratch '
                 f'(all weights) for {scale.pretrain_steps} steps on captions plus the obstacle '
                 'classes in view: a generic objective, not the plan.')
    lines.append(f'- Adapters: LoRA rank {scale.lora_r} on the decoder linear layers only '
                 f'(vision tower frozen), lr {scale.learning_rate:g}, batch '
                 f'{scale.batch_size}, {scale.adapter_steps} steps for SFT and '
                 f'{scale.orpo_steps} for ORPO (each ORPO step scores chosen and rejected); '
                 'ORPO starts from the base model, as the paper\'s authors did. lr is '
                 f'{scale.learning_rate / 1e-4:g}x the paper\'s 1e-4 because this base model '
                 'is tiny and trained from scratch; it is the same for all adapters.')
    lines.append(f'- Trajectories: 8 waypoints at 0.5 s, {scale.decimals} decimal(s), images '
                 f'resized to {scale.image_max_pixels} pixels.')
    lines += ['', '## Timings', '', '| Stage | Seconds |', '|---|---:|']
    total = 0.0
    for stage, info in stages.items():
        if 'seconds' in info:
            total += info['seconds']
            lines.append(f'| {stage} | {info["seconds"]:.0f} |')
    lines.append(f'| total | {total:.0f} |')
    for stage in ('adapters', 'evaluate'):
        jobs = stages.get(stage, {}).get('jobs') or {}
        if jobs:
            lines.append('')
            lines.append(f'{stage}: ' + ', '.join(f'{k} {v:.0f} s' for k, v in jobs.items())
                         + ' (two jobs at a time on two cores).')

    lines += ['', '## Results on the held-out testing drives (in-process)', '']
    if runs:
        table = results_markdown(runs)
        lines += table.split('\n', 2)[2].replace('## ', '### ').splitlines()
    else:
        lines.append('No evaluation results were found.')
    lines += ['', '## Through planner_node (bags replayed over DDS)', '']
    if node_runs:
        lines += results_markdown([(n, m) for n, m, _, _ in node_runs]).split(
            '\n', 2)[2].replace('## ', '### ').splitlines()
        for name, metrics, content, _ in node_runs:
            node = (content.get('run') or {}).get('node') or {}
            if node:
                lines.append(f'- {name}: ' + ', '.join(
                    f'{k} {v}' for k, v in node.items() if not isinstance(v, (dict, list))))
        lines.append('- Bags carry no occupancy grid, so S_trav is undefined through the node; '
                     'the in-process table scores the same drives with their occupancy.')
    else:
        lines.append('No node run was found.')

    lines += ['', '## Findings (computed from the tables above)', '']
    by_name = dict(runs)
    base_name = next((n for n in by_name if n.startswith('Base model + in-context')), None)
    plain_base = next((n for n in by_name if n == 'Base model (no adapter)'), None)
    for trained in ('SFT, raw language', 'SFT, refined language', 'Terrain-aware ORPO'):
        # The in-context row has no trajectory to compare with (see below) when it never parses.
        for untrained in (plain_base or base_name,):
            if trained in by_name and untrained:
                lines.append('- ' + _compare(trained, by_name[trained], untrained,
                                             by_name[untrained]))
    if 'SFT, refined language' in by_name and 'SFT, raw language' in by_name:
        lines.append('- ' + _compare('Refined language', by_name['SFT, refined language'],
                                     'raw language', by_name['SFT, raw language']))
    if 'Terrain-aware ORPO' in by_name and 'SFT, refined language' in by_name:
        lines.append('- ' + _compare('ORPO', by_name['Terrain-aware ORPO'], 'refined SFT',
                                     by_name['SFT, refined language']))
    for name, metrics in runs:
        if metrics['num_frames'] and metrics['num_parse_failures'] == metrics['num_frames']:
            lines.append(f'- {name}: no answer held a trajectory ({metrics["num_frames"]} of '
                         f'{metrics["num_frames"]} unparseable even with lenient parsing): the '
                         'model answers with a caption, the only task it was pretrained on.')
    lines.append('- The paper reports (ORAD-3D, Qwen3-VL-2B): refined SFT 0.97 m / 6.05 %, raw '
                 'SFT 1.01 m / 6.67 %; S_trav / S_z ORPO 0.644 / 0.322, refined SFT 0.621 / '
                 '0.428. This demo is a 1-million-parameter model trained for minutes on a '
                 'synthetic world: compare directions, not magnitudes.')

    lines += ['', '## Figures', '']
    if curves:
        lines.append(f'![training curves]({curves.relative_to(layout.out)})')
        lines.append('')
    folders = [(name, _eval_dir(layout, name)) for name in contents]
    folders += [(name, folder) for name, _, _, folder in node_runs]
    for name, folder in folders:
        summary = folder / 'summary.png'
        lines.append(f'### {name}')
        lines.append('')
        if summary.is_file():
            lines.append(f'![summary]({summary.relative_to(layout.out)})')
        pictures = sorted((folder / 'plots').glob('*.png'))[:3]
        for pic in pictures:
            lines.append(f'![{pic.stem}]({pic.relative_to(layout.out)})')
        lines.append('')
    lines += ['## Settings', '', '```json',
              json.dumps(dataclasses.asdict(scale), indent=1, default=str), '```', '']
    path = layout.out / 'REPORT.md'
    atomic_write(path, '\n'.join(lines))
    return path
