"""Image-blind floors: what a planner scores without looking at the image.

    python -m offroad_vla_training.evaluation.floors --records R.jsonl --like EVAL_RUN --out DIR \\
        --kind mean|straight|speed

Three floors, built from the training SFT records' ground truth (``meta.waypoints``) and, for
the third, each frame's own speed:

- ``mean``: the mean training trajectory, the same answer for every frame;
- ``straight``: a straight line ahead (model frame: x right, y forward, z up) at the mean
  training speed, waypoint i at ``(i + 1) * dt`` (its XY path length is the mean training
  path length, so the same line serves distance-spaced ``local_path`` targets);
- ``speed``: a straight line ahead at the frame's own speed at the image time (what odometry
  tells a planner with ``ego_speed``; ``Frame.speed``), waypoint i at ``(i + 1) * dt * v``;
  a frame without a speed (or distance-spaced targets) gets the ``straight`` line, counted.
  A planner given the speed must beat this one to show it reads the image.

They are scored on exactly the frames of an earlier evaluation run (``--like``: a folder with
``predictions.jsonl`` and ``metrics.json``), through ``evaluate.evaluate_frames``: the same
metrics code, the frames' occupancy for S_trav (found like ``evaluate`` finds it), and a run
folder of the same layout (``metrics.json``, ``predictions.jsonl``, ``results.md``,
``summary.png``), so a report treats a floor like any run. A planner that does not beat these
has not shown that it reads the image.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_training.common.jsonl import read_json, read_jsonl

KINDS = ('mean', 'straight', 'speed')
NAMES = {'mean': 'Floor: mean training trajectory',
         'straight': 'Floor: straight line at the mean training speed',
         'speed': "Floor: straight line at the frame's own speed"}


def floor_dir(evals_dir, kind: str) -> Path:
    """Where the demo keeps a floor run: ``<evals>/floor_<kind>``."""
    return Path(evals_dir) / f'floor_{kind}'


# --------------------------------------------------------------------------------------------
# Training statistics


def training_waypoints(records_path) -> Tuple[np.ndarray, Optional[float]]:
    """``(F, N, 3)`` ground-truth waypoints of the records (the most common shape) and their
    ``dt`` (None for distance-spaced targets).

    Raises:
        ValueError: when no record carries ``meta.waypoints``.
    """
    trajectories, dts = [], Counter()
    for record in read_jsonl(records_path):
        meta = record.get('meta') or {}
        if meta.get('waypoints') is None:
            continue
        trajectories.append(np.asarray(meta['waypoints'], dtype=np.float64))
        dts[meta.get('dt')] += 1
    if not trajectories:
        raise ValueError(f'{records_path}: no record has meta.waypoints')
    shape = Counter(t.shape for t in trajectories).most_common(1)[0][0]
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f'{records_path}: waypoints must be (N, 3), got {shape}')
    dt = dts.most_common(1)[0][0]
    return np.stack([t for t in trajectories if t.shape == shape]), (
        None if dt is None else float(dt))


def path_lengths(waypoints: np.ndarray) -> np.ndarray:
    """XY length of each ``(F, N, 3)`` trajectory from the ego origin through its waypoints."""
    points = np.concatenate([np.zeros((len(waypoints), 1, 3)), waypoints], axis=1)
    return np.hypot(*np.moveaxis(np.diff(points[..., :2], axis=1), -1, 0)).sum(axis=1)


def mean_trajectory(waypoints: np.ndarray) -> np.ndarray:
    return np.asarray(waypoints, dtype=np.float64).mean(axis=0)


def straight_line(num_waypoints: int, length: float) -> np.ndarray:
    """Straight ahead (+y), flat, evenly spaced up to ``length`` m at the last waypoint."""
    out = np.zeros((num_waypoints, 3))
    out[:, 1] = length * np.arange(1, num_waypoints + 1) / num_waypoints
    return out


def floor_trajectory(kind: str, waypoints: np.ndarray, speed: Optional[float] = None,
                     dt: Optional[float] = None) -> np.ndarray:
    """The trajectory a floor answers: the same for every frame, except ``speed``'s (the
    frame's ``speed`` in m/s over ``dt``-spaced waypoints; without both, ``straight``'s)."""
    if kind == 'mean':
        return mean_trajectory(waypoints)
    if kind == 'speed' and speed is not None and dt:
        return straight_line(waypoints.shape[1], float(speed) * dt * waypoints.shape[1])
    if kind in ('straight', 'speed'):
        return straight_line(waypoints.shape[1], float(path_lengths(waypoints).mean()))
    raise ValueError(f'kind must be one of {KINDS}, got {kind!r}')


# --------------------------------------------------------------------------------------------
# The frames of an earlier run


def _like_content(like) -> Tuple[List[dict], dict]:
    like = Path(like)
    try:
        rows = read_jsonl(like / 'predictions.jsonl')
    except OSError as exc:
        raise ValueError(f'--like {like}: cannot read predictions.jsonl: {exc}') from None
    content = read_json(like / 'metrics.json') or {}
    if not rows:
        raise ValueError(f'--like {like}: predictions.jsonl has no frames')
    return rows, content


def frames_like(rows: Sequence[dict], run_info: dict) -> Tuple[list, int]:
    """The run's frames in its order, with their occupancy; ``(frames, without_source)``.

    ORAD-3D runs read their split again (geometry only) to find each frame's occupancy file,
    as ``evaluate`` does; a frame that is not found there (or a bag run) is rebuilt from its
    row, without occupancy. The ground truth is always the row's, the one the run was scored
    on.
    """
    from offroad_vla_training.data.frames import Frame

    source = run_info.get('source') or {}
    found: Dict[str, object] = {}
    if source.get('kind') == 'orad3d' and source.get('root') and Path(source['root']).is_dir():
        from offroad_vla_training.data.orad3d import OradDataset

        wanted = {r['key'] for r in rows}
        sequences = sorted({r['sequence'] for r in rows if r.get('sequence')})
        dataset = OradDataset(source['root'])
        try:
            for frame in dataset.iter_frames(
                    source.get('split', rows[0].get('split')),
                    target=source.get('target', 'poses'),
                    num_waypoints=int(run_info.get('num_waypoints') or len(rows[0]['gt'])),
                    dt=float(run_info.get('dt') or 0.5), light=True, sequences=sequences):
                if frame.key in wanted:
                    found[frame.key] = frame
        except ValueError:
            found = {}
    dt = float(run_info.get('dt') or 0.5)
    frames, missing = [], 0
    for row in rows:
        gt = np.asarray(row['gt'], dtype=np.float64)
        frame = found.get(row['key'])
        if frame is None:
            missing += 1
            frame = Frame(dataset=row.get('dataset', ''), split=row.get('split', ''),
                          sequence=row.get('sequence', ''), timestamp=row.get('timestamp', ''),
                          image_path=Path(row.get('image', '')), waypoints=gt, dt=dt,
                          speed=row.get('speed'))
        else:
            frame = dataclasses.replace(frame, waypoints=gt)
        frames.append(frame)
    return frames, missing


def _digest(rows: Sequence[dict]) -> str:
    return hashlib.sha256('\n'.join(r['key'] for r in rows).encode()).hexdigest()[:16]


def _records_stamp(records) -> dict:
    stat = Path(records).stat()
    return {'path': str(Path(records).resolve()), 'size': stat.st_size,
            'mtime_ns': stat.st_mtime_ns}


# --------------------------------------------------------------------------------------------
# Floor runs


def run_floor(records, like, out, kind: str, name: Optional[str] = None,
              progress: bool = False) -> dict:
    """Score one floor on the frames of run ``like``; writes the run folder ``out``.

    Returns the ``metrics.json`` content (as ``evaluate.evaluate_frames`` does).

    Raises:
        ValueError: unknown kind, unreadable run or records, or records whose trajectories
            have another number of waypoints than the run's frames.
    """
    from offroad_vla_training.evaluation.evaluate import evaluate_frames
    from offroad_vla_training.evaluation.prediction import Prediction

    if kind not in KINDS:
        raise ValueError(f'kind must be one of {KINDS}, got {kind!r}')
    rows, content = _like_content(like)
    run_info = content.get('run') or {}
    waypoints, dt = training_waypoints(records)
    n_run = len(rows[0]['gt'])
    if waypoints.shape[1] != n_run:
        raise ValueError(f'records have {waypoints.shape[1]} waypoints per frame, the run '
                         f'{like} {n_run}')
    frames, missing = frames_like(rows, run_info)
    target = (run_info.get('source') or {}).get('target', 'poses')
    run_dt = run_info.get('dt', dt) if target == 'poses' else None
    predictions = {f.key: Prediction(floor_trajectory(kind, waypoints, f.speed, run_dt),
                                     description='', raw_text=f'(image-blind floor: {kind})')
                   for f in frames}
    trajectory = floor_trajectory(kind, waypoints)
    lengths = path_lengths(waypoints)
    info = {'floor': kind, 'image_blind': True, 'records': _records_stamp(records),
            'like': str(Path(like).resolve()), 'like_keys': _digest(rows),
            'source': run_info.get('source'), 'num_waypoints': n_run,
            'dt': run_info.get('dt', dt), 'num_training_trajectories': int(len(waypoints)),
            'trajectory': trajectory.tolist(),
            'mean_training_path_length_m': float(lengths.mean()),
            'num_frames_without_occupancy_source': missing}
    if kind == 'speed':
        info['num_frames_without_speed'] = sum(
            f.speed is None or not run_dt for f in frames)
    if dt:
        info['mean_training_speed_mps'] = float(lengths.mean() / (n_run * dt))
    return evaluate_frames(frames, predictions, out, name=name or NAMES[kind], run_info=info,
                           num_plots=0, progress=progress,
                           failure_threshold=_threshold(content))


def _threshold(content: dict) -> float:
    params = ((content.get('metrics') or {}).get('parameters') or {}).get('failure') or {}
    return float(params.get('threshold_m', 2.0))


def floor_is_current(out, records, like) -> bool:
    """Whether ``out`` already holds a floor of these records on the frames of ``like``."""
    try:
        content = json.loads((Path(out) / 'metrics.json').read_text())
        rows, _ = _like_content(like)
    except (OSError, ValueError):
        return False
    run = content.get('run') or {}
    try:
        stamp = _records_stamp(records)
    except OSError:
        return False
    return (run.get('records') == stamp and run.get('like_keys') == _digest(rows)
            and (Path(out) / 'predictions.jsonl').is_file())


def make_floors(records, like, evals_dir, kinds: Sequence[str] = KINDS,
                reuse: bool = True) -> Dict[str, Path]:
    """Both floors on the frames of ``like``, in ``<evals_dir>/floor_<kind>``; their folders.

    A folder that already holds the floor of the same records on the same frames is reused.
    """
    out = {}
    for kind in kinds:
        folder = floor_dir(evals_dir, kind)
        if not (reuse and floor_is_current(folder, records, like)):
            run_floor(records, like, folder, kind)
        out[kind] = folder
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='offroad_vla_floors',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--records', required=True, help='training SFT records (JSONL)')
    parser.add_argument('--like', required=True,
                        help='evaluation run folder whose frames the floor answers')
    parser.add_argument('--out', required=True, help='output run folder')
    parser.add_argument('--kind', required=True, choices=KINDS)
    parser.add_argument('--name', default=None, help='method name in the tables')
    args = parser.parse_args(argv)
    try:
        result = run_floor(args.records, args.like, args.out, args.kind, args.name)
    except (ValueError, OSError) as exc:
        print(f'offroad_vla_floors: error: {exc}', file=sys.stderr)
        return 2
    m = result['metrics']
    avg = m['l2']['window']['avg']
    print(f'{result["name"]}: {m["num_frames"]} frames, L2 avg {avg:.2f} m, failure rate '
          f'{100 * m["failure_rate"]:.1f} %; outputs in {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
