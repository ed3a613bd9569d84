"""``demo_output/REPORT.md``: the demo's results, stated as measured.

Reads what the stages wrote (``stages/*.json``, each run's ``metrics.json`` and
``predictions.jsonl``, the trainers' ``training_log.json``) and writes the report plus
``figures/training_curves.png``. Comparisons in the text are computed from the numbers, never
written in advance: every run gets a 95 % bootstrap interval over test scenes
(:mod:`.intervals`), every trained arm a paired interval of its difference
to the image-blind floors (:mod:`.floors`), turn and slope agreement
(:mod:`.directions`) says whether the answers follow the image, and the
paper's directions are stated as reproduced or not, with the numbers.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from offroad_vla_training.common.file_output import write_text_atomic
from offroad_vla_training.common.jsonl import read_json
from offroad_vla_training.common.numbers import fixed, percent
from offroad_vla_training.evaluation.metrics import from_jsonable
from offroad_vla_training.evaluation.plots import training_curves
from offroad_vla_training.evaluation.seeds import point, seed_section
from offroad_vla_training.evaluation.tables import contract_section, decode_costs


def _row(metrics: dict) -> Tuple[float, float, float, float]:
    return tuple(point(metrics, key) for key in ('l2_avg', 'failure_rate', 's_trav', 's_z'))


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


# --------------------------------------------------------------------------------------------
# Honest measurement: floors, scene-bootstrap intervals, direction agreement

FLOOR_RECORDS = ('sft_refined_train.jsonl', 'sft_raw_train.jsonl')
ROLE_BLIND = 'image-blind floor'
ROLE_MODEL_FLOOR = 'model floor (no adapter)'
ROLE_ARM = 'trained arm'
ROLE_FORCED = 'trained arm, true description forced in'
RESAMPLES = 2000


@dataclass
class MeasuredRun:
    """One row of the measured tables: a run folder (or why there is none)."""

    name: str
    folder: Path
    role: str
    kind: Optional[str] = None      # sft / orpo for trained arms
    language: Optional[str] = None  # raw / refined for SFT arms
    arm: Optional[str] = None       # the trained model's folder under models/
    rows: Optional[list] = None
    metrics: Optional[dict] = None
    missing: Optional[str] = None


def eval_dir(layout, name: str, seed_index: int = 0) -> Path:
    """The folder of evaluation run ``name`` (its ``seed_index``-th seed) under the demo's
    ``layout.evals``."""
    folder = name.lower().replace(' ', '_').replace(',', '').replace('+', 'plus')
    folder = folder.replace('(', '').replace(')', '')
    return layout.evals / (folder if seed_index == 0 else f'{folder}_seed{seed_index}')


def _has_rows(folder: Path) -> bool:
    return (folder / 'predictions.jsonl').is_file() and (folder / 'metrics.json').is_file()


def ensure_floors(layout, eval_runs: Dict[str, tuple]) -> Optional[str]:
    """Make (or reuse) the image-blind floors in ``eval/floor_<kind>`` on the frames of the
    first in-process run; returns why they could not be made, or None."""
    from offroad_vla_training.evaluation import floors

    records = next((layout.records / n for n in FLOOR_RECORDS
                    if (layout.records / n).is_file()), None)
    if records is None:
        return f'no training SFT records in {layout.records}'
    # The frames of a trained arm first (all in-process runs score the same frames).
    names = sorted(eval_runs, key=lambda n: not _spec(eval_runs[n])[0])
    like = next((eval_dir(layout, n) for n in names if _has_rows(eval_dir(layout, n))),
                None)
    if like is None:
        return 'no in-process evaluation run to take the test frames from'
    try:
        floors.make_floors(records, like, layout.evals)
    except (ValueError, OSError) as exc:
        return f'{type(exc).__name__}: {exc}'
    return None


def _spec(value) -> Tuple[Optional[str], bool]:
    """(adapter, in-context baseline) of an ``EVAL_RUNS`` entry (tuple or dict)."""
    if isinstance(value, dict):
        return value.get('adapter'), bool(value.get('baseline'))
    value = tuple(value) + (None, False)
    return value[0], bool(value[1])


def _forced(value) -> Optional[str]:
    """The records whose descriptions an ``EVAL_RUNS`` entry forces in (None: its own)."""
    if isinstance(value, dict):
        return value.get('forced')
    return value[3] if len(value) > 3 else None


def _arm_kind(adapter: str, adapters: Dict[str, tuple]) -> Tuple[Optional[str], Optional[str]]:
    """(sft|orpo, raw|refined[, compact|text]) of an arm from the demo's arms table
    (``demo_adapters``)."""
    spec = adapters.get(adapter)
    if isinstance(spec, dict):
        kind, records = spec.get('kind'), str(spec.get('records', ''))
    elif spec:
        kind, records = spec[0], str(spec[1]) if len(spec) > 1 else ''
    else:
        kind, records = ('orpo' if 'orpo' in adapter else 'sft'), adapter
    text = f'{adapter} {records}'
    language = 'raw' if 'raw' in text else 'refined'
    # The arm in the other trajectory format (``sft_refined_<format>``) is this project's
    # format comparison, not one of the paper's arms: the paper's directions compare the rest.
    fmt = next((f for f in ('compact', 'text') if adapter.endswith('_' + f)), None)
    return kind, language + (f', {fmt}' if fmt else '')


def _load_run(run: MeasuredRun) -> MeasuredRun:
    from offroad_vla_training.evaluation.intervals import read_rows

    if not _has_rows(run.folder):
        run.missing = f'no predictions.jsonl and metrics.json in {run.folder}'
        return run
    try:
        content = json.loads((run.folder / 'metrics.json').read_text())
        run.rows = read_rows(run.folder)
        run.metrics = from_jsonable(content['metrics'])
    except (OSError, json.JSONDecodeError, KeyError) as exc:
        run.rows = run.metrics = None
        run.missing = f'unreadable run in {run.folder}: {exc}'
        return run
    if not run.rows:
        run.missing, run.rows = f'no frames in {run.folder / "predictions.jsonl"}', None
    return run


def gather_runs(layout, eval_runs: Dict[str, tuple], adapters: Dict[str, tuple],
                floor_error: Optional[str] = None) -> Dict[str, object]:
    """The runs of the measured tables: image-blind floors, other floor folders
    (``eval/floor_*``, e.g. an untrained model), untrained in-process runs, trained arms."""
    from offroad_vla_training.evaluation import floors

    runs: List[MeasuredRun] = []
    for kind in floors.KINDS:
        folder = floors.floor_dir(layout.evals, kind)
        runs.append(_load_run(MeasuredRun(floors.NAMES[kind], folder, ROLE_BLIND)))
    known = {floors.floor_dir(layout.evals, k).name for k in floors.KINDS}
    for folder in sorted(layout.evals.glob('floor_*')) if layout.evals.is_dir() else []:
        if folder.name in known or not folder.is_dir():
            continue
        content = read_json(folder / 'metrics.json') or {}
        blind = bool((content.get('run') or {}).get('image_blind'))
        runs.append(_load_run(MeasuredRun(content.get('name') or folder.name, folder,
                                          ROLE_BLIND if blind else ROLE_MODEL_FLOOR)))
    for name, value in eval_runs.items():
        adapter, _ = _spec(value)
        run = MeasuredRun(name, eval_dir(layout, name),
                          ROLE_FORCED if _forced(value) else ROLE_ARM if adapter
                          else ROLE_MODEL_FLOOR)
        if adapter:
            run.kind, run.language = _arm_kind(adapter, adapters)
            run.arm = adapter
        runs.append(_load_run(run))
    return {'runs': runs, 'floor_error': floor_error}


def _diff_text(entry: dict, digits: int = 2, scale: float = 1.0, unit: str = '') -> str:
    from offroad_vla_training.evaluation.intervals import format_interval

    return format_interval(entry, digits, scale) + unit


def _paper_direction(label: str, metric: str, winner: MeasuredRun, loser: MeasuredRun,
                     paper: str, resamples: int) -> str:
    """One sentence: does ``winner`` (the paper's better method) beat ``loser`` on
    ``metric`` here, with the paired scene-bootstrap interval of the difference."""
    from offroad_vla_training.evaluation.intervals import (LOWER_IS_BETTER, paired_intervals,
                                                           verdict)

    try:
        diff = paired_intervals(winner.rows, loser.rows, resamples=resamples)[metric]
    except ValueError as exc:
        return f'- {label} ({paper}): not measured ({exc}).'
    digits, scale, unit, diff_unit = {
        'l2_avg': (2, 1.0, ' m', ' m'), 'failure_rate': (1, 100.0, ' %', ' pp'),
        's_trav': (3, 1.0, '', ''), 's_z': (3, 1.0, '', '')}[metric]
    a, b, d = diff['a'], diff['b'], diff['value']
    lower = LOWER_IS_BETTER[metric]
    what = {'l2_avg': 'L2 avg', 'failure_rate': 'failure rate', 's_trav': 'S_trav',
            's_z': 'S_z'}[metric]
    numbers = (f'{what} {scale * a:.{digits}f} vs {scale * b:.{digits}f}{unit}, difference '
               f'{_diff_text(diff, digits, scale, diff_unit)} (paired, 95 % over test scenes)')
    v = verdict(diff, metric)
    if v == 'undefined' or not math.isfinite(d):
        outcome = 'cannot be judged (the metric is undefined for one of the runs)'
    elif v == 'better':
        outcome = 'reproduces: the interval lies entirely on the paper\'s side of 0'
    elif (d < 0) == lower and d != 0:
        outcome = ('points the paper\'s way but is not shown: the interval includes 0')
    else:
        outcome = ('does not reproduce: ' + winner.name + ' is '
                   + ('worse' if v == 'worse' else 'not better') + ' here')
    return f'- {label} ({paper}): {numbers}; the direction {outcome}.'


def measured_sections(gathered: Dict[str, object], resamples: int = RESAMPLES,
                      seed: int = 0) -> List[str]:
    """Markdown lines: every run with scene-bootstrap intervals, each trained arm against the
    image-blind floors (paired), turn, slope and speed agreement, and the paper's directions."""
    from offroad_vla_training.evaluation import directions
    from offroad_vla_training.evaluation import floors
    from offroad_vla_training.evaluation import intervals

    runs: List[MeasuredRun] = gathered['runs']
    present = [r for r in runs if r.rows]
    lines = ['', '## Against image-blind floors, with 95 % intervals over test scenes', '']
    if gathered.get('floor_error'):
        lines.append(f'- The image-blind floors could not be made: {gathered["floor_error"]}.')
    lines.append(
        f'Floors answer without the image: `{floors.NAMES["mean"]}` repeats the mean of the '
        'training trajectories; `' + floors.NAMES['straight'] + '` drives straight ahead, flat, '
        'at the mean training speed; `' + floors.NAMES['speed'] + '` straight ahead at the '
        "speed the vehicle's poses give at the image time (what an arm with the speed in its "
        'prompt is told). Intervals: percentile bootstrap over test scenes '
        f'(drives; their frames are near-copies), {resamples} draws, seed {seed}; the paired '
        'intervals use the same draw for both runs on the same frames.')
    for run in runs:
        info = ((read_json(run.folder / 'metrics.json') or {}).get('run') or {}
                if run.role == ROLE_BLIND and run.metrics is not None else {})
        if info.get('num_training_trajectories'):
            speed = info.get('mean_training_speed_mps')
            lines.append(f'- {run.name}: from {info["num_training_trajectories"]} training '
                         'trajectories' + (f'; mean speed {speed:.2f} m/s (mean path length '
                                           f'{info["mean_training_path_length_m"]:.2f} m)'
                                           if info.get('floor') == 'straight' and speed
                                           else '') + '.')
    lines += ['', '| Run | Role | L2 avg (m) | Failure rate (%) | Parse failures | S_trav | S_z '
              '| Frames / scenes |', '|---|---|---:|---:|---:|---:|---:|---:|']
    boot: Dict[str, dict] = {}
    for run in runs:
        if not run.rows:
            lines.append(f'| {run.name} | {run.role} | missing | | | | | |')
            continue
        b = boot[run.name] = intervals.run_intervals(run.rows, resamples=resamples, seed=seed)
        m = run.metrics
        lines.append(
            f'| {run.name} | {run.role} | {intervals.format_interval(b["l2_avg"])} | '
            f'{intervals.format_interval(b["failure_rate"], 1, 100.0)} | '
            f'{m["num_parse_failures"]} ({percent(m["parse_failure_rate"])}) | '
            f'{intervals.format_interval(b["s_trav"], 3)} | '
            f'{intervals.format_interval(b["s_z"], 3)} | {b["num_frames"]} / '
            f'{b["num_scenes"]} |')
    for run in runs:
        if run.missing:
            lines.append(f'- {run.name}: not measured ({run.missing}).')

    blind = [r for r in present if r.role == ROLE_BLIND]
    arms = [r for r in present if r.role == ROLE_ARM]
    lines += ['', '### Each trained arm against the image-blind floors (paired)', '']
    if not blind or not arms:
        lines.append('Not computed: ' + ('no image-blind floor run' if not blind
                                         else 'no trained arm run') + ' was found.')
    else:
        best_l2 = min(blind, key=lambda r: _finite(boot[r.name]['l2_avg']['value']))
        best_fail = min(blind, key=lambda r: _finite(boot[r.name]['failure_rate']['value']))
        lines.append(f'Best image-blind floor: on L2 avg `{best_l2.name}`, on failure rate '
                     f'`{best_fail.name}`. Differences are arm minus floor (negative: the arm '
                     'is better); "beats" means the whole 95 % interval is below 0.')
        lines += ['', '| Arm | Floor | L2 avg difference (m) | Failure rate difference (pp) '
                  '| Beats it on both |', '|---|---|---:|---:|---|']
        ratios: Dict[str, float] = {}
        beats: Dict[str, bool] = {}
        for arm in arms:
            beaten = []
            for floor in blind:
                try:
                    d = intervals.paired_intervals(arm.rows, floor.rows, resamples=resamples,
                                                   seed=seed)
                except ValueError as exc:  # no shared frame: say so, do not pair
                    lines.append(f'| {arm.name} | {floor.name} | {exc} | | no |')
                    beaten.append(False)
                    continue
                both = (intervals.verdict(d['l2_avg'], 'l2_avg') == 'better'
                        and intervals.verdict(d['failure_rate'], 'failure_rate') == 'better')
                beaten.append(both)
                tags = [t for t, r in (('best on L2', best_l2), ('best on failure', best_fail))
                        if r is floor]
                lines.append(
                    f'| {arm.name} | {floor.name}' + (f' ({", ".join(tags)})' if tags else '')
                    + f' | {intervals.format_interval(d["l2_avg"])} | '
                    f'{intervals.format_interval(d["failure_rate"], 1, 100.0)} | '
                    f'{"yes" if both else "no"} |')
            floor_l2 = boot[best_l2.name]['l2_avg']['value']
            ratios[arm.name] = (boot[arm.name]['l2_avg']['value'] / floor_l2 if floor_l2
                                else math.nan)
            beats[arm.name] = all(beaten)
        lines.append('')
        best = boot[best_l2.name]['l2_avg']['value']
        for arm in arms:
            m = arm.metrics
            ratio = fixed(ratios[arm.name], unit='x', missing='n/a x')
            lines.append(f'- {arm.name}: beats every image-blind floor on L2 avg and failure rate '
                         f'(paired intervals below 0): **{"yes" if beats[arm.name] else "no"}**; '
                         f'L2 avg {ratio} the best floor\'s '
                         f'({best:.2f} m; goal: at most 0.6x), failure rate '
                         f'{percent(m["failure_rate"])} (goal: under 20 %), parse failures '
                         f'{percent(m["parse_failure_rate"])}.')

    lines += ['', '### Does the answer follow the image? Turn side, slope sign, speed change',
              '',
              f'On the test frames whose final ground-truth waypoint lies more than '
              f'{directions.TURN_M:g} m to one side (turn) or more than {directions.SLOPE_M:g} m '
              'up or down (slope), or whose mean speed over the horizon is more than '
              f'{100 * directions.SPEED_CHANGE:g} % below or above the speed over the first '
              'interval (speed: the driver slows down or speeds up): balanced accuracy (mean '
              'of the per-class recalls; always answering one class scores 50 %) of the '
              'trajectory (the sign of the final predicted waypoint, or of its mean speed '
              'against its first interval\'s) and of the generated description (its '
              'direction or speed words; none, or both named, is no answer). No answer counts '
              'as wrong. Correct / frames per class in brackets.', '',
              '| Run | Turn: trajectory | Turn: description | Slope: trajectory | Slope: '
              'description | Speed: trajectory | Speed: description |',
              '|---|---:|---:|---:|---:|---:|---:|']
    for run in present:
        agree = directions.direction_agreement(run.rows)
        lines.append(f'| {run.name} | '
                     + ' | '.join(directions.format_agreement(agree[k][s])
                                  for k in ('turn', 'slope', 'speed')
                                  for s in ('trajectory', 'description')) + ' |')
    if not present:
        lines.append('| (no run found) | | | | | | |')

    lines += _forced_lines(present, arms, resamples)
    lines += ['', '### The paper\'s directions, as measured here', '']
    sft = {r.language: r for r in arms if r.kind == 'sft'}
    orpos = [r for r in arms if r.kind == 'orpo']
    if 'refined' in sft and 'raw' in sft:
        lines.append(_paper_direction('Refined vs raw language (SFT) on L2 avg', 'l2_avg',
                                      sft['refined'], sft['raw'],
                                      'paper: 0.97 vs 1.01 m', resamples))
    else:
        lines.append('- Refined vs raw language: not measured (an SFT run is missing).')
    if orpos and 'refined' in sft:
        for orpo in orpos:
            lines.append(_paper_direction(f'{orpo.name} vs {sft["refined"].name} on S_z',
                                          's_z', orpo, sft['refined'],
                                          'paper: 0.322 vs 0.428, lower is better',
                                          resamples))
            lines.append(_paper_direction(f'{orpo.name} vs {sft["refined"].name} on S_trav',
                                          's_trav', orpo, sft['refined'],
                                          'paper: 0.644 vs 0.621, higher is better',
                                          resamples))
    else:
        lines.append('- ORPO vs SFT: not measured (' + ('no ORPO run' if not orpos
                                                        else 'the refined SFT run is missing')
                     + ').')
    return lines


def _forced_lines(present: List[MeasuredRun], arms: List[MeasuredRun],
                  resamples: int) -> List[str]:
    """Language or trajectory decoding: each teacher-forced run against its arm (paired)."""
    from offroad_vla_training.evaluation.intervals import format_interval, paired_intervals

    forced = [r for r in present if r.role == ROLE_FORCED]
    if not forced:
        return []
    lines = ['', '### Language or trajectory decoding? The true description forced in', '',
             'The same model, the same frames; its generated description replaced by the '
             'refined description of the test record (ground truth), only the trajectory '
             'decoded. Differences are forced minus generated (negative: the true description '
             'helps, so the language is what fails).', '']
    for run in forced:
        own = next((a for a in arms if a.arm == run.arm), None)
        if own is None:
            lines.append(f'- {run.name}: its arm with its own descriptions was not measured.')
            continue
        try:
            d = paired_intervals(run.rows, own.rows, resamples=resamples)
        except ValueError as exc:
            lines.append(f'- {run.name} vs {own.name}: not paired ({exc}).')
            continue
        lines.append(f'- {run.name} vs {own.name}: L2 avg {point(run.metrics, "l2_avg"):.2f} '
                     f'vs {point(own.metrics, "l2_avg"):.2f} m, difference '
                     f'{format_interval(d["l2_avg"])} m; failure rate '
                     f'{percent(run.metrics["failure_rate"])} vs '
                     f'{percent(own.metrics["failure_rate"])}, difference '
                     f'{format_interval(d["failure_rate"], 1, 100.0)} pp; S_z '
                     f'{point(run.metrics, "s_z"):.3f} vs {point(own.metrics, "s_z"):.3f}, '
                     f'difference {format_interval(d["s_z"], 3)} (paired, 95 % over test '
                     'scenes). Turn side, slope sign and speed change of both: the table above.')
    return lines


def _finite(value: float) -> float:
    return value if math.isfinite(value) else math.inf


def _seed_lines(layout, eval_runs: Dict[str, tuple], seeds: int) -> List[str]:
    from offroad_vla_training.evaluation import floors

    arms = {name: [eval_dir(layout, name, k) for k in range(seeds)]
            for name, value in eval_runs.items() if _spec(value)[0] and not _forced(value)}
    blind = {floors.NAMES[kind]: floors.floor_dir(layout.evals, kind) for kind in floors.KINDS}
    return seed_section(arms, blind)


def write_report(layout, scale, eval_runs: Dict[str, tuple], adapters: Dict[str, tuple]) -> Path:
    from offroad_vla_training.evaluation.tables import results_markdown

    runs: List[Tuple[str, dict]] = []
    contents: Dict[str, dict] = {}
    for name in eval_runs:
        content = read_json(eval_dir(layout, name) / 'metrics.json')
        if content:
            contents[name] = content
            runs.append((name, from_jsonable(content['metrics'])))
    node_runs = []
    for folder in sorted(layout.evals.glob('node_*')):
        content = read_json(folder / 'metrics.json')
        if content:
            node_runs.append((content.get('name', folder.name), from_jsonable(content['metrics']),
                              content, folder))
    stages = {p.stem: read_json(p) or {} for p in sorted(layout.stages.glob('*.json'))}

    figures = layout.out / 'figures'
    labels = {'sft_raw': 'SFT raw', 'sft_refined': 'SFT refined',
              'sft_refined_compact': 'SFT refined, compact',
              'sft_refined_text': 'SFT refined, text', 'orpo': 'ORPO'}
    curves = training_curves(layout, {'base': 'base (full, captions)', **{
        name: label for name, label in labels.items() if name in adapters}},
        figures / 'training_curves.png')
    lines = ['# offroad_vla_planner demo report', '',
             'The whole method on the embedded synthetic off-road world, on this machine, '
             'with no downloads: data -> refined language -> SFT and ORPO arms ('
             + ('LoRA adapters' if scale.arm_modules == 'lora' else 'whole fine-tuned models')
             + ') -> '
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
                 f'(all weights) for {scale.pretrain_steps} steps on generic image tasks, '
                 'never the plan.')
    taught = (stages.get('base') or {}).get('taught') or (records.get('pretrain') or {}).get(
        'taught') or {}
    for task, what in taught.items():
        lines.append(f'  - taught `{task}`: {what}')
    trained = (f'LoRA rank {scale.lora_r} on the decoder linear layers only (vision tower '
               'frozen)' if scale.arm_modules == 'lora' else
               'every weight of the base (full fine-tuning; with LoRA this tiny base does not '
               'learn to read the speed in its prompt)')
    if scale.ego_speed:
        lines.append("- Prompts: every planning prompt ends with the vehicle's speed at the "
                     "image time (from its poses; on the vehicle from odometry), so each arm's "
                     "own floor is the straight line at that speed.")
    lines.append(f'- Arms: {trained}, lr {scale.learning_rate:g}, batch '
                 f'{scale.batch_size}, {scale.adapter_steps} steps for SFT and '
                 f'{scale.orpo_steps} for ORPO (each ORPO step scores chosen and rejected); '
                 'ORPO starts from the base model, as the paper\'s authors did. lr is '
                 f'{scale.learning_rate / 1e-4:g}x the paper\'s 1e-4 because this base model '
                 'is tiny and trained from scratch; it is the same for all adapters.')
    compact_arms = ('the paper\'s arms write' if scale.arm_format == 'compact' else
                    'the compact-format arm writes')
    lines.append(f'- Trajectories: 8 waypoints at 0.5 s, images resized to '
                 f'{scale.image_max_pixels} pixels; {compact_arms} one token per coordinate '
                 f'from {scale.compact_bins} bins per axis (ranges fitted on the training '
                 f'trajectories), the ' + ('text-format arm' if scale.arm_format == 'compact'
                                           else 'others') + f' digits with {scale.decimals} '
                 'decimal(s).')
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
    lines += measured_sections(gather_runs(layout, eval_runs, adapters,
                                           ensure_floors(layout, eval_runs)))
    if getattr(scale, 'seeds', 1) > 1:
        lines += _seed_lines(layout, eval_runs, scale.seeds)
    lines += contract_section(contents)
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
    main = 'SFT, refined language'
    for fmt, main_fmt in (('compact', 'text'), ('text', 'compact')):
        other = f'{main}, {fmt} format'
        if main in by_name and other in by_name:
            lines.append('- ' + _compare(f'{fmt.capitalize()} format', by_name[other],
                                         f'{main_fmt} format', by_name[main]) + ' '
                         + decode_costs({name: eval_dir(layout, name)
                                         for name in (other, main)}))
    for name, metrics in runs:
        if metrics['num_frames'] and metrics['num_parse_failures'] == metrics['num_frames']:
            lines.append(f'- {name}: no answer held a trajectory ({metrics["num_frames"]} of '
                         f'{metrics["num_frames"]} unparseable even with lenient parsing): the '
                         'model answers with its pretraining tasks (captions, track shape, '
                         'image positions), never a trajectory.')
    lines.append('- The paper reports (ORAD-3D, Qwen3-VL-2B): refined SFT 0.97 m / 6.05 %, raw '
                 'SFT 1.01 m / 6.67 %; S_trav / S_z ORPO 0.644 / 0.322, refined SFT 0.621 / '
                 '0.428. This demo is a 1-million-parameter model trained for minutes on a '
                 'synthetic world: compare directions, not magnitudes.')

    lines += ['', '## Figures', '']
    if curves:
        lines.append(f'![training curves]({curves.relative_to(layout.out)})')
        lines.append('')
    folders = [(name, eval_dir(layout, name)) for name in contents]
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
    write_text_atomic(path, '\n'.join(lines))
    return path
