"""A tiny hand-written ORAD-3D tree for reader tests (exact layout of DESIGN.md section 4).

Independent of ``offroad_vla_training.synthetic`` on purpose: tests that corrupt single files
need to know exactly what each file holds. Drives are integrated from speed, yaw rate and
pitch in the vehicle convention (x right, y forward, z up; Euler 'xyz' degrees).
"""
import json
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

T0_MS = 1623731220000


def drive(n, yaw_rate_deg, pitch_deg, speed=4.0, period_ms=100, jitter_ms=0, seed=0):
    """Timestamps (ms) and poses (x, y, z, roll, pitch, yaw) of a drive of ``n`` frames."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(-jitter_ms, jitter_ms + 1, n) if jitter_ms else 0
    ts = T0_MS + period_ms * np.arange(n) + noise
    ts[0] = T0_MS
    yaw = np.cumsum(np.broadcast_to(yaw_rate_deg, (n,)) * period_ms / 1000.0)
    pitch = np.broadcast_to(pitch_deg, (n,)).astype(float)
    roll = 0.5 * np.sin(np.arange(n) / 7.0)
    pos = np.zeros((n, 3))
    for k in range(1, n):
        rot = Rotation.from_euler('xyz', [roll[k - 1], pitch[k - 1], yaw[k - 1]], degrees=True)
        pos[k] = pos[k - 1] + rot.apply([0.0, speed * (ts[k] - ts[k - 1]) / 1000.0, 0.0])
    return ts.astype(np.int64), np.column_stack([pos, roll, pitch, yaw])


def png_bytes(width=32, height=18, seed=0):
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode('.png', rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


CALIB_TEXT = ('cam_K: 500 0 320 0 500 180 0 0 1\n'
              'cam_RT: 1 0 0 0 0 0 -1 1.5 0 1 0 0 0 0 0 1\n'
              'lidar_R: 1 0 0 0 1 0 0 0 1\n'
              'lidar_T: 0 0 1.8\n')


def _local(T_i, p):
    return (np.linalg.inv(T_i) @ np.append(p, 1.0))[:3]


def pose_T(row):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', row[3:6], degrees=True).as_matrix()
    T[:3, 3] = row[:3]
    return T


def write_sequence(root, split, name, ts, poses, caption='A dirt road under a grey sky.',
                   rock_at=None):
    """Write one sequence; ``rock_at`` = (x, y) in the vehicle frame of every frame."""
    seq = Path(root) / split / name
    for sub in ('image_data', 'calib', 'local_path', 'scene_data', 'occupancy', 'gt_image'):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    with open(seq / 'poses.txt', 'w') as handle:
        for t, row in zip(ts, poses):
            handle.write(f'{t},' + ','.join(f'{v:.6f}' for v in row) + '\n')
    image = png_bytes()
    Ts = [pose_T(row) for row in poses]
    for i, t in enumerate(ts):
        (seq / 'image_data' / f'{t}.png').write_bytes(image)
        (seq / 'gt_image' / f'{t}_fillcolor.png').write_bytes(image)
        (seq / 'calib' / f'{t}.txt').write_text(CALIB_TEXT)
        (seq / 'scene_data' / f'{t}.txt').write_text(caption)
        future, last = [], None
        for j in range(i + 1, len(ts)):
            p = _local(Ts[i], poses[j, :3])
            if last is None or np.linalg.norm(p[:2] - last[:2]) > 2.0:
                future.append(p.tolist())
                last = p
        past = [_local(Ts[i], poses[j, :3]).tolist() for j in (max(i - 20, 0), max(i - 10, 0))]
        if len(future) >= 10:
            (seq / 'local_path' / f'{t}.json').write_text(json.dumps({
                'trajectory_ins': future, 'trajectory_ins_past': past,
                'trajectory_hmi': [[x + 0.7, y, z] for x, y, z in future],
                'trajectory_hmi_past': past, 'timestamp': int(t), 'curvature': 0.0,
                'utm_pose': [0.0, 0.0, 0.0]}))
        grid = np.full((100, 100, 16), 255, dtype=np.uint8)
        grid[:, :, 5] = 0  # road everywhere at z = -0.5 .. 0
        if rock_at is not None:
            ix = int((rock_at[0] + 25.0) / 0.5)
            iy = int((rock_at[1] - 5.7) / 0.5)
            grid[ix:ix + 2, iy:iy + 2, 5:7] = 7
        np.save(seq / 'occupancy' / f'{t}.npy', grid)
    return seq
