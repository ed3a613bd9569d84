"""Evaluation pictures: per-sample XY and elevation plots, the trajectory on the camera image,
and a summary figure (matplotlib with the Agg backend; no display needed).

Trajectories are model-frame (x right, y forward, z up) ``(N, 3)`` arrays. Ground truth is
drawn in ``GT_COLOR`` and the prediction in ``PRED_COLOR``, both with a dot at every waypoint;
the per-sample functions return the pixel positions of those dots in the saved PNG, so callers
(and tests) can check what was drawn where.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from offroad_vla_training.common.file_output import open_atomic, write_atomic
from offroad_vla_training.common.jsonl import read_json
from offroad_vla_training.common.numbers import fixed

GT_COLOR = (0, 160, 0)      # RGB
PRED_COLOR = (220, 0, 0)
DPI = 100


def _mpl():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def _hex(rgb) -> str:
    return '#%02x%02x%02x' % tuple(int(c) for c in rgb)


def _save(fig, path: Path) -> None:
    """Write a figure atomically (temp file in the same folder, then rename)."""
    with open_atomic(path, 'wb') as handle:
        fig.savefig(handle, dpi=DPI, format='png')


def _pixels(fig, ax, xs, ys) -> List[List[float]]:
    """Data coordinates -> (column, row) pixels of the saved PNG (origin top left)."""
    fig.canvas.draw()
    height = fig.get_size_inches()[1] * DPI
    pts = ax.transData.transform(np.column_stack([xs, ys]))
    return [[float(u), float(height - v)] for u, v in pts]


def arc_length_profile(points) -> np.ndarray:
    """(travelled XY distance, z - z0) along a trajectory, starting at the ego origin."""
    p = np.vstack([np.zeros((1, 3)), np.asarray(points, dtype=np.float64).reshape(-1, 3)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
    return np.column_stack([s, p[:, 2] - p[0, 2]])


def plot_xy(gt, pred, path, title: str = '') -> Dict[str, object]:
    """Bird's-eye view: x (right) horizontal, y (forward) up, equal scale, ego at the origin."""
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(4, 5))
    try:
        gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
        series = [('ground truth', gt, GT_COLOR)]
        if pred is not None:
            series.append(('prediction', np.asarray(pred, dtype=np.float64).reshape(-1, 3),
                           PRED_COLOR))
        for label, pts, color in series:
            xy = np.vstack([[0.0, 0.0], pts[:, :2]])
            ax.plot(xy[:, 0], xy[:, 1], '-', color=_hex(color), lw=2, label=label)
            ax.plot(pts[:, 0], pts[:, 1], 'o', color=_hex(color), ms=6)
        ax.plot([0], [0], marker='^', color='k', ms=8, ls='none', label='ego')
        every = np.vstack([s[1][:, :2] for s in series] + [np.zeros((1, 2))])
        lo, hi = every.min(axis=0), every.max(axis=0)
        pad = max(1.0, 0.05 * float(np.max(hi - lo)))
        # At least 4 m wide so a straight drive does not look like a wiggle.
        half_x = max(2.0, (hi[0] - lo[0]) / 2 + pad)
        cx = float(lo[0] + hi[0]) / 2
        ax.set_xlim(cx - half_x, cx + half_x)
        ax.set_ylim(float(lo[1]) - pad, float(hi[1]) + pad)
        ax.set_aspect('equal', adjustable='box')
        ax.set_xlabel('x right (m)')
        ax.set_ylabel('y forward (m)')
        ax.grid(True, alpha=0.3)
        # Below the axes, so it never hides a waypoint.
        ax.legend(loc='upper center', bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=8)
        if pred is None:
            ax.text(0.5, 0.02, 'no valid prediction', transform=ax.transAxes, ha='center',
                    color=_hex(PRED_COLOR))
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        pixels = {name: _pixels(fig, ax, pts[:, 0], pts[:, 1])
                  for name, (_, pts, _) in zip(('gt', 'pred'), series)}
        _save(fig, path)
    finally:
        plt.close(fig)
    return {'path': str(path), 'pixels': pixels}


def plot_elevation(gt, pred, path, title: str = '') -> Dict[str, object]:
    """Elevation profile: z - z0 against travelled XY distance, for both trajectories."""
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(6, 3))
    try:
        series = [('gt', 'ground truth', arc_length_profile(gt), GT_COLOR)]
        if pred is not None:
            series.append(('pred', 'prediction', arc_length_profile(pred), PRED_COLOR))
        for _, label, prof, color in series:
            ax.plot(prof[:, 0], prof[:, 1], '-', color=_hex(color), lw=2, label=label)
            ax.plot(prof[1:, 0], prof[1:, 1], 'o', color=_hex(color), ms=6)
        zs = np.concatenate([s[2][:, 1] for s in series])
        pad = max(0.5, 0.15 * float(np.ptp(zs)))
        ax.set_ylim(float(zs.min()) - pad, float(zs.max()) + pad)
        ax.set_xlabel('travelled distance (m)')
        ax.set_ylabel('z - z0 (m)')
        ax.grid(True, alpha=0.3)
        # Below the axes, so it never hides a waypoint.
        ax.legend(loc='upper center', bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=8)
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        pixels = {name: _pixels(fig, ax, prof[1:, 0], prof[1:, 1])
                  for name, _, prof, _ in series}
        _save(fig, path)
    finally:
        plt.close(fig)
    return {'path': str(path), 'pixels': pixels}


def draw_on_image(image_rgb: np.ndarray, calib, gt, pred) -> Dict[str, object]:
    """The image with both trajectories projected through ``calib`` (a ``Calibration``).

    Returns ``{'image': rgb, 'pixels': {'gt': [...], 'pred': [...]}}`` with the pixel of every
    waypoint that is in front of the camera and inside the image.
    """
    import cv2

    out = np.ascontiguousarray(image_rgb, dtype=np.uint8).copy()
    h, w = out.shape[:2]
    thickness = max(1, w // 320)
    pixels: Dict[str, List[List[float]]] = {}
    for name, pts, color in (('gt', gt, GT_COLOR), ('pred', pred, PRED_COLOR)):
        if pts is None:
            continue
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        uv, front = calib.project(pts)
        limit = 4 * max(h, w)
        ints = [tuple(int(round(float(np.clip(c, -limit, limit)))) for c in q) if ok else None
                for q, ok in zip(uv, front)]
        for a, b in zip(ints[:-1], ints[1:]):
            if a is not None and b is not None:
                cv2.line(out, a, b, color, thickness + 1, cv2.LINE_AA)
        inside = []
        for q in ints:
            if q is not None:
                cv2.circle(out, q, 2 * thickness + 2, color, -1)
                if 0 <= q[0] < w and 0 <= q[1] < h:
                    inside.append([float(q[0]), float(q[1])])
        pixels[name] = inside
    return {'image': out, 'pixels': pixels}


def plot_on_image(image_path, calib, gt, pred, path) -> Dict[str, object]:
    """``draw_on_image`` on an image file, saved as PNG at the image's own resolution."""
    import cv2

    bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f'cannot read image {image_path}')
    drawn = draw_on_image(bgr[..., ::-1], calib, gt, pred)
    ok, png = cv2.imencode('.png', np.ascontiguousarray(drawn['image'][..., ::-1]))
    if not ok:
        raise ValueError(f'PNG encoding failed for {path}')
    write_atomic(path, png)
    return {'path': str(Path(path)), 'pixels': drawn['pixels']}


def _finite(values) -> np.ndarray:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return arr[np.isfinite(arr)]


def plot_summary(records: Sequence[dict], metrics: dict, path, title: str = ''
                 ) -> Dict[str, object]:
    """One figure for a run: L2 by horizon, final-L2 histogram, S_trav and S_z histograms, and
    every trajectory overlaid (ground truth vs prediction).

    ``records`` are predictions.jsonl rows (``gt``, ``pred``, ``final_l2``, ``s_trav``,
    ``s_z``); ``metrics`` is the aggregate (``metrics.MetricsAccumulator.result()``).
    """
    plt = _mpl()
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    try:
        ax = axes[0, 0]
        l2 = metrics.get('l2', {}).get('window', {})
        values = [l2.get(h) for h in ('1s', '2s', '3s')]
        shown = [v if v is not None and math.isfinite(v) else 0.0 for v in values]
        ax.bar(['1 s', '2 s', '3 s'], shown, color=_hex(PRED_COLOR))
        for i, v in enumerate(values):
            ax.text(i, shown[i], fixed(v),
                    ha='center', va='bottom', fontsize=8)
        ax.set_ylabel('L2 (m), window convention')
        rate = metrics.get('failure_rate')
        ax.set_title('planar L2' + (f' - failure {100 * rate:.1f} %'
                                    if rate is not None and math.isfinite(rate) else ''),
                     fontsize=9)
        for ax, key, label in ((axes[0, 1], 'final_l2', 'final-waypoint L2 (m)'),
                               (axes[0, 2], 's_trav', 'S_trav (higher is better)'),
                               (axes[1, 0], 's_z', 'S_z (lower is better)')):
            data = _finite(r.get(key) for r in records)
            if data.size:
                lo, hi = float(data.min()), float(data.max())
                if hi - lo < 1e-6:  # all (nearly) equal: one bar around the value
                    lo, hi = lo - 0.5, hi + 0.5
                ax.hist(data, bins=min(20, max(3, data.size)), range=(lo, hi),
                        color='#4060c0')
            else:
                ax.text(0.5, 0.5, 'undefined for every frame', ha='center',
                        transform=ax.transAxes)
            ax.set_xlabel(label)
            ax.set_ylabel('frames')
        ax = axes[1, 1]
        for r in records:
            gt = np.asarray(r['gt'], dtype=np.float64).reshape(-1, 3)
            ax.plot(np.r_[0, gt[:, 0]], np.r_[0, gt[:, 1]], '-', color=_hex(GT_COLOR), lw=1.5)
            if r.get('pred') is not None:
                pred = np.asarray(r['pred'], dtype=np.float64).reshape(-1, 3)
                ax.plot(np.r_[0, pred[:, 0]], np.r_[0, pred[:, 1]], '-',
                        color=_hex(PRED_COLOR), lw=1.5)
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_xlabel('x right (m)')
        ax.set_ylabel('y forward (m)')
        ax.set_title('all trajectories (green GT, red prediction)', fontsize=9)
        ax = axes[1, 2]
        ax.axis('off')
        lines = [f'frames: {metrics.get("num_frames")}',
                 f'parse failures: {metrics.get("num_parse_failures")}',
                 f'failures: {metrics.get("num_failures")}']
        s_trav = metrics.get('s_trav', {})
        s_z = metrics.get('s_z', {})
        lines.append(f'S_trav mean: {fixed(s_trav.get("mean"), 3)} '
                     f'({s_trav.get("num_defined", 0)} defined)')
        lines.append(f'S_z mean: {fixed(s_z.get("mean"), 3)} '
                     f'({s_z.get("num_defined", 0)} defined)')
        ax.text(0.0, 1.0, '\n'.join(lines), va='top', family='monospace', fontsize=9)
        fig.suptitle(title, fontsize=11)
        fig.tight_layout()
        _save(fig, path)
    finally:
        plt.close(fig)
    return {'path': str(path)}


def read_png_rgb(path) -> np.ndarray:
    """A PNG as (H, W, 3) uint8 RGB (for checks); raises ValueError if it is not a PNG."""
    import cv2

    data = Path(path).read_bytes()
    if data[:8] != b'\x89PNG\r\n\x1a\n':
        raise ValueError(f'{path} is not a PNG file')
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f'{path}: PNG does not decode')
    return bgr[..., ::-1]


def color_near(image: np.ndarray, pixel, color, radius: int = 2, tol: int = 40) -> bool:
    """True when some pixel within ``radius`` of ``pixel`` (col, row) is within ``tol`` of
    ``color`` in every channel."""
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    h, w = image.shape[:2]
    patch = image[max(0, v - radius):min(h, v + radius + 1),
                  max(0, u - radius):min(w, u + radius + 1)].astype(int)
    if patch.size == 0:
        return False
    return bool(np.any(np.all(np.abs(patch - np.asarray(color)) <= tol, axis=-1)))


def training_curves(layout, names: Dict[str, str], out: Path) -> Optional[Path]:
    """Loss against step for every trained model; returns the PNG path (None without logs)."""
    plt = _mpl()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    drawn = False
    for folder, label in names.items():
        log = read_json(layout.models / folder / 'training_log.json')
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
    axes[1].set_title('The arms (SFT and ORPO)')
    for ax in axes:
        ax.set_xlabel('optimizer step')
        ax.set_ylabel('loss')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, out)
    plt.close(fig)
    return out
