"""The synthetic world's drives: track geometry, speed, terrain, and each frame's products.

A drive is a pure function of its plan (split, sequence, seed, sizes): the track (curvature and
grade segments, bank, obstacles it swerves around), the speed the driver would choose for what
is visible ahead, the heightfield around it, and per frame the occupancy grid and the
``local_path`` record. :mod:`offroad_vla_training.data.synthetic` renders and writes them.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from scipy.ndimage import (distance_transform_edt, gaussian_filter, gaussian_filter1d,
                           maximum_filter1d)

from offroad_vla_training.data.synthetic_render import (SOLID_KINDS, Obstacle, Palette, Terrain,
                                                        palette_for)

SPLITS = ('training', 'validation', 'testing')
SPLIT_SALT = {'training': 0, 'validation': 1, 'testing': 2}

# Occupancy grid (DESIGN.md section 4).
OCC_ORIGIN = np.array([-25.0, 5.7, -3.0])
OCC_RES = 0.5
OCC_SHAPE = (100, 100, 16)
OCC_EMPTY = 255
LABEL_ROAD = 0
LABEL_GRASS = 6

FRAME_MS = 100          # ~10 Hz
LOCAL_PATH_STEP = 2.0   # trajectory_ins keeps a point every >2 m of travel
PAST_KEEP = 12
ODOM_PERIOD_NS = 20_000_000   # 50 Hz in the bags

CAM_HEIGHT = 1.5
CAM_FORWARD = 0.5
CAM_PITCH_DEG = 6.0
FOCAL_FRACTION = 0.62   # f = 0.62 * width: ~78 degree horizontal field of view

WEATHERS = ('clear', 'overcast', 'hazy', 'foggy', 'snowy')
SURFACES = ('dirt', 'gravel', 'concrete', 'mud')
VEGETATIONS = ('grassland', 'crops', 'trees and bushes', 'dry grass')

_DS = 0.1   # centreline sample spacing (m)

# The driver's speed (m/s) on each surface before slowing for bends, grades and bumps.
SURFACE_SPEED = {'dirt': 5.4, 'gravel': 5.0, 'concrete': 5.4, 'mud': 4.5}
SPEED_RANGE = (2.4, 5.4)
WANDER_M = 0.05


# --------------------------------------------------------------------------- geometry helpers

def camera_calibration(width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    """(K, RT) of the synthetic front camera; RT maps vehicle-frame points to OpenCV camera."""
    if width < 8 or height < 8:
        raise ValueError(f'image size must be at least 8x8, got {width}x{height}')
    f = FOCAL_FRACTION * width
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    d = np.radians(CAM_PITCH_DEG)
    c, s = np.cos(d), np.sin(d)
    # Camera axes in vehicle coordinates: x right, y down (tilted back), z forward (tilted down).
    R_vc = np.array([[1.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]])
    centre = np.array([0.0, CAM_FORWARD, CAM_HEIGHT])
    RT = np.eye(4)
    RT[:3, :3] = R_vc
    RT[:3, 3] = -R_vc @ centre
    return K, RT


def _rotation(heading: np.ndarray, pitch: np.ndarray, bank: np.ndarray) -> np.ndarray:
    """Vehicle->world rotations (N, 3, 3): columns are the body axes right, forward, up.

    ``heading`` is measured from +y toward -x (left turns increase it), ``pitch`` is the nose-up
    angle and ``bank`` the rise of the right side per metre.
    """
    fwd = np.stack([-np.sin(heading) * np.cos(pitch), np.cos(heading) * np.cos(pitch),
                    np.sin(pitch)], axis=-1)
    right0 = np.stack([np.cos(heading), np.sin(heading), bank], axis=-1)
    right = right0 - np.sum(right0 * fwd, axis=-1, keepdims=True) * fwd
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    up = np.cross(right, fwd)
    return np.stack([right, fwd, up], axis=-1)


def _segments(rng: np.random.Generator, n: int, lo: float, hi: float, draw) -> np.ndarray:
    """Piecewise-constant profile over n samples, segments of lo..hi metres, values from draw."""
    out = np.zeros(n)
    i = 0
    while i < n:
        length = int(rng.uniform(lo, hi) / _DS)
        out[i:i + length] = draw(i)
        i += length
    return out


def _ahead_max(values: np.ndarray, start: float, end: float) -> np.ndarray:
    """max(values[s + start .. s + end]) at every sample s (clamped at the far end)."""
    lo, hi = int(round(start / _DS)), int(round(end / _DS))
    width = hi - lo + 1
    padded = np.concatenate([values, np.full(hi + 1, values[-1])])
    centred = maximum_filter1d(padded, size=width, mode='nearest')
    return centred[np.arange(len(values)) + lo + width // 2]


def speed_profile(kappa: np.ndarray, grade: np.ndarray, surface: str,
                  bumps: float) -> np.ndarray:
    """Speed (m/s) at every centreline sample from what lies ahead of it.

    The surface sets the top speed (``SURFACE_SPEED``); the sharpest bend within 1-13 m ahead
    takes up to 32 % off it (full at curvature 0.08 /m), the steepest grade within 10 m ahead
    up to 30 % (full at 10 %), bumpy ground (undulation amplitude up to 0.18 m) up to 11 %;
    smoothed over 2 m and kept within ``SPEED_RANGE``. Everything it uses is visible ahead of
    the vehicle, so a single image determines the speed.
    """
    bend = _ahead_max(np.abs(kappa), 1.0, 13.0)
    steep = _ahead_max(np.abs(grade), 0.0, 10.0)
    v = (SURFACE_SPEED[surface] * (1.0 - 0.32 * np.clip(bend / 0.08, 0.0, 1.0))
         * (1.0 - 0.3 * np.clip(steep / 0.1, 0.0, 1.0)) * (1.0 - 0.6 * float(bumps)))
    return np.clip(gaussian_filter1d(v, 2.0 / _DS), *SPEED_RANGE)


# --------------------------------------------------------------------------------- the drive

@dataclass
class Drive:
    """One generated drive: world, poses at frame times, calibration and scene attributes."""

    split: str
    sequence: str
    timestamps: List[int]          # 13-digit ms
    poses_world: np.ndarray        # (F, 4, 4) vehicle->world
    terrain: Terrain
    palette: Palette
    style: Dict[str, str]
    K: np.ndarray
    RT: np.ndarray
    width: int
    height: int
    rng_seed: int
    s_of_t: Tuple[np.ndarray, np.ndarray] = field(repr=False, default=None)
    path_s: Dict[str, np.ndarray] = field(repr=False, default=None)
    # Frames with an image: the first ``images`` timestamps (the rest are poses only).
    images: Optional[int] = None

    @property
    def image_count(self) -> int:
        return len(self.timestamps) if self.images is None else int(self.images)

    def future_ends(self, seconds: float = 4.0) -> np.ndarray:
        """(images, 3) position ``seconds`` after each image frame, in that frame."""
        t = (np.asarray(self.timestamps[:self.image_count]) - self.timestamps[0]) / 1000.0
        ahead = self.pose_at_time(t + seconds)
        inv = np.linalg.inv(self.poses_world[:self.image_count])
        return np.einsum('nab,nb->na', inv, ahead[:, :, 3])[:, :3]

    def pose_at_time(self, t: np.ndarray) -> np.ndarray:
        """Vehicle->world poses (N, 4, 4) at times t (s since the first frame)."""
        t_grid, s_grid = self.s_of_t
        return self._pose_at_s(np.interp(t, t_grid, s_grid))

    def _pose_at_s(self, s: np.ndarray) -> np.ndarray:
        p = self.path_s
        g = p['s']
        R = _rotation(np.interp(s, g, p['heading']), np.interp(s, g, p['pitch']),
                      np.interp(s, g, p['bank']))
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, :3] = R
        T[:, 0, 3] = np.interp(s, g, p['x'])
        T[:, 1, 3] = np.interp(s, g, p['y'])
        T[:, 2, 3] = np.interp(s, g, p['z'])
        return T


def sequence_name(rng: np.random.Generator, taken: set) -> Tuple[str, _dt.datetime]:
    while True:
        day = _dt.datetime(2021, 1, 1) + _dt.timedelta(days=int(rng.integers(0, 365)),
                                                       hours=int(rng.integers(7, 18)),
                                                       minutes=int(rng.integers(0, 60)))
        name = f"{'xy'[int(rng.integers(0, 2))]}{day:%m%d_%H%M}"
        if name not in taken:
            taken.add(name)
            return name, day


def make_drive(split: str, sequence: str, start: _dt.datetime, frames: int, seed: int,
               width: int, height: int, pose_tail_s: float = 0.0, mirror: bool = False,
               flip_grade: bool = False, plan_only: bool = False,
               frame_ms: int = FRAME_MS) -> Drive:
    """Generate the world and motion of one drive (deterministic in its arguments).

    ``frames`` frames, ``frame_ms`` apart, get an image; ``pose_tail_s`` seconds of poses
    follow the last image (the pose logger runs on after the camera stops), so every image
    frame can have its future trajectory. ``mirror`` turns every bend the other way and
    ``flip_grade`` every climb into a descent, the rest of the drive (look, obstacles, timing)
    unchanged: ``generate_world`` uses them to balance the splits. ``plan_only`` returns the
    motion alone (no terrain, heights from the track profile), cheaply, for that choice.
    """
    if frames < 2:
        raise ValueError(f'frames must be >= 2, got {frames}')
    if not pose_tail_s >= 0:
        raise ValueError(f'pose_tail_s must be >= 0, got {pose_tail_s}')
    if not 20 <= frame_ms <= 2000:
        raise ValueError(f'frame_ms must be within 20..2000, got {frame_ms}')
    rng = np.random.default_rng(seed)
    style = {'weather': str(rng.choice(WEATHERS, p=[0.3, 0.3, 0.15, 0.1, 0.15])),
             'surface': str(rng.choice(SURFACES, p=[0.45, 0.25, 0.15, 0.15])),
             'vegetation': str(rng.choice(VEGETATIONS))}
    if style['surface'] == 'mud' and style['vegetation'] == 'dry grass':
        style['surface'] = 'dirt'
    palette = palette_for(style['weather'], style['surface'], style['vegetation'], rng)
    half_width = float(rng.uniform(1.7, 2.4))

    # Timing: 10 Hz (by default) with a few ms of jitter, like a real logger.
    poses = frames + int(round(pose_tail_s * 1000.0 / frame_ms))
    steps = int(frame_ms) + rng.integers(-3, 4, size=poses - 1)
    t0_ms = int(start.replace(tzinfo=_dt.timezone(_dt.timedelta(hours=8))).timestamp() * 1000)
    t0_ms += int(rng.integers(0, 60_000))
    stamps = np.concatenate([[t0_ms], t0_ms + np.cumsum(steps)]).astype(np.int64)
    duration = (stamps[-1] - stamps[0]) / 1000.0

    s_back, ahead = 15.0, 115.0
    length = s_back + 5.4 * duration + ahead
    n = int(length / _DS) + 1
    s = np.arange(n) * _DS - s_back

    # Curvature: segments of straight, gentle and sharp bends; the sign is pulled back toward
    # the start heading once the track has turned far, so it never loops onto itself.
    state = {'heading': 0.0}

    def draw_kappa(i: int) -> float:
        kind = rng.choice(3, p=[0.4, 0.35, 0.25])
        mag = (0.0, rng.uniform(0.004, 0.02), rng.uniform(0.04, 0.085))[kind]
        sign = rng.choice([-1.0, 1.0])
        if abs(state['heading']) > 0.9:
            sign = -np.sign(state['heading'])
        state['heading'] += sign * mag * 20.0
        return sign * mag

    kappa = gaussian_filter1d(_segments(rng, n, 10.0, 32.0, draw_kappa), 3.0 / _DS)
    if mirror:
        kappa = -kappa
    heading = np.cumsum(kappa) * _DS
    heading -= np.interp(0.0, s, heading)
    cx = np.cumsum(-np.sin(heading)) * _DS
    cy = np.cumsum(np.cos(heading)) * _DS
    cx -= np.interp(0.0, s, cx)
    cy -= np.interp(0.0, s, cy)
    right = np.stack([np.cos(heading), np.sin(heading)], axis=1)

    # Elevation: grade segments (flat, gentle, steep), smoothed into crests and sags, plus
    # short undulations.
    def draw_grade(i: int) -> float:
        kind = rng.choice(3, p=[0.3, 0.4, 0.3])
        mag = (0.0, rng.uniform(0.02, 0.05), rng.uniform(0.055, 0.11))[kind]
        return rng.choice([-1.0, 1.0]) * mag

    grade = gaussian_filter1d(_segments(rng, n, 12.0, 35.0, draw_grade), 5.0 / _DS)
    bumps = rng.uniform(0.0, 0.18)
    undul = bumps * np.sin(2 * np.pi * s / rng.uniform(9.0, 22.0) + rng.uniform(0, 2 * np.pi))
    if flip_grade:
        grade, undul = -grade, -undul
    elev = np.cumsum(grade) * _DS + undul
    elev -= np.interp(0.0, s, elev)
    bank = gaussian_filter1d(rng.normal(size=n), 10.0 / _DS)
    bank *= 0.02 / max(float(np.std(bank)), 1e-9)

    # Speed: set by what the driver sees, as real drivers drive, so one image tells it (no
    # hidden per-drive speed): slower on rough surfaces (gravel, mud), on bumpy ground, and
    # before and in bends and on steep climbs and descents in the next metres of track.
    v = speed_profile(kappa, grade, style['surface'], bumps)
    t_of_s = np.concatenate([[0.0], np.cumsum(_DS / v[:-1])])
    t_of_s -= np.interp(0.0, s, t_of_s)
    s_end = float(np.interp(duration, t_of_s, s))

    # Lateral offset of the drive from the centre: a slight wander (5 cm, the one thing an
    # image cannot tell), replaced by a swerve around every obstacle on the track.
    wander = gaussian_filter1d(rng.normal(size=n), 8.0 / _DS)
    offset = wander * WANDER_M / max(float(np.std(wander)), 1e-9)
    obstacles: List[Obstacle] = []
    on_track_s: List[float] = []
    pos = 6.0 + rng.uniform(0.0, 8.0)

    def place(s_at: float, lat: float) -> Tuple[float, float, float]:
        i = int(np.clip(round((s_at + s_back) / _DS), 0, n - 1))
        return (cx[i] + lat * right[i, 0], cy[i] + lat * right[i, 1], heading[i])

    while pos < s_end + 35.0:
        if rng.random() < 0.8:
            kind = 'rock' if rng.random() < 0.65 else 'water'
            side = rng.choice([-1.0, 1.0])
            lat = side * rng.uniform(0.2, 0.9)
            if kind == 'rock':
                a, b, h = rng.uniform(0.35, 0.7), rng.uniform(0.35, 0.6), rng.uniform(0.3, 0.6)
                col = tuple(rng.uniform(95, 140) * np.array([1.0, 0.97, 0.92]))
            else:
                a, b, h = rng.uniform(0.7, 1.4), rng.uniform(0.45, 0.8), -0.04
                col = (70.0, 90.0, 120.0)
            x, y, hd = place(pos, lat)
            obstacles.append(Obstacle(kind, x, y, hd + np.pi / 2, a, b, h, col, True,
                                      float(rng.uniform(0, 6.3))))
            on_track_s.append(pos)
            need = lat - side * (b + 1.3)
            need = float(np.clip(need, -half_width - 0.4, half_width + 0.4))
            # Smootherstep ramps keep the swerve's curvature continuous (and gentle), so the
            # 50 Hz odometry of the bags interpolates as well as the 10 Hz ORAD poses.
            ramp, hold = 12.0, a + 1.5
            dist = np.abs(s - pos)
            w = np.clip((hold + ramp - dist) / ramp, 0.0, 1.0)
            w = w * w * w * (10.0 + w * (6.0 * w - 15.0))
            offset = offset * (1 - w) + need * w
        pos += rng.uniform(18.0, 32.0)

    K, RT = camera_calibration(width, height)
    times = (stamps - stamps[0]) / 1000.0

    def finish(terrain: Optional[Terrain], path_s: Dict[str, np.ndarray]) -> Drive:
        drive = Drive(split=split, sequence=sequence, timestamps=[int(v) for v in stamps],
                      poses_world=np.zeros((poses, 4, 4)), terrain=terrain, palette=palette,
                      style=style, K=K, RT=RT, width=width, height=height, rng_seed=seed,
                      s_of_t=(t_of_s, s), path_s=path_s, images=frames)
        drive.poses_world = drive.pose_at_time(times)
        return drive

    px = cx + offset * right[:, 0]
    py = cy + offset * right[:, 1]
    if plan_only:
        # The motion alone, heights from the track profile (no terrain is built): enough to
        # tell which way the drive turns and climbs.
        pz = gaussian_filter1d(elev + bank * offset, 0.8 / _DS)
        return finish(None, _path_profile(s, px, py, pz, None))

    # Beside the track: rocks, puddles, a parked car, people, snow patches.
    pos = -s_back
    while pos < s_end + ahead - 10.0:
        pos += rng.uniform(3.0, 10.0)
        if any(abs(pos - q) < 12.0 for q in on_track_s):
            continue
        r = rng.random()
        side = rng.choice([-1.0, 1.0])
        hd_off = 0.0
        if r < 0.55:
            kind, a, b = 'rock', rng.uniform(0.3, 1.1), rng.uniform(0.3, 0.9)
            h = rng.uniform(0.4, 0.9) * max(a, b)
            col = tuple(rng.uniform(90, 150) * np.array([1.0, 0.96, 0.9]))
        elif r < 0.67:
            kind, a, b, h = 'water', rng.uniform(0.8, 2.2), rng.uniform(0.5, 1.3), -0.04
            col = (70.0, 90.0, 120.0)
        elif r < 0.74:
            kind, a, b, h = 'car', 2.2, 0.9, rng.uniform(1.45, 1.7)
            col = [(180, 30, 30), (40, 70, 170), (225, 225, 225), (30, 30, 35),
                   (200, 170, 40)][int(rng.integers(0, 5))]
            hd_off = rng.normal(0.0, 0.1)
        elif r < 0.8:
            kind, a, b, h = 'person', 0.28, 0.28, rng.uniform(1.6, 1.85)
            col = [(230, 110, 30), (40, 90, 200), (200, 40, 60)][int(rng.integers(0, 3))]
        elif style['weather'] == 'snowy':
            kind, a, b, h = 'snow', rng.uniform(1.0, 3.0), rng.uniform(0.7, 2.0), 0.03
            col = (236.0, 238.0, 242.0)
        else:
            continue
        # Half the rocks lie close to the track edge, where a path off the track meets them.
        if kind == 'rock' and rng.random() < 0.5:
            gap = rng.uniform(0.1, 1.0)
        else:
            gap = rng.uniform(0.4, 7.0) if kind != 'car' else rng.uniform(0.6, 2.5)
        lat = side * (half_width + gap + max(a, b))
        x, y, hd = place(pos, lat)
        obstacles.append(Obstacle(kind, x, y, hd + np.pi / 2 + hd_off, a, b, h,
                                  tuple(float(c) for c in col), False,
                                  float(rng.uniform(0, 6.3))))

    terrain = _build_terrain(rng, s, cx, cy, heading, right, elev, bank, half_width, obstacles)

    # The drive's own path: centre + offset; height from the terrain, attitude from its slope.
    pz = gaussian_filter1d(terrain.ground(px, py).astype(np.float64), 0.8 / _DS)
    return finish(terrain, _path_profile(s, px, py, pz, terrain))


def _path_profile(s: np.ndarray, px: np.ndarray, py: np.ndarray, pz: np.ndarray,
                  terrain: Optional[Terrain]) -> Dict[str, np.ndarray]:
    """Position and attitude along the path: heading from the track, pitch from the height
    profile, roll from the terrain's cross slope (none without a terrain)."""
    hv = np.unwrap(np.arctan2(-np.gradient(px), np.gradient(py)))
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    pitch = np.arctan(gaussian_filter1d(np.gradient(pz, arc), 1.4 / _DS))
    if terrain is None:
        roll_bank = np.zeros_like(pz)
    else:
        rx, ry = np.cos(hv), np.sin(hv)
        cross = (terrain.ground(px + 0.8 * rx, py + 0.8 * ry)
                 - terrain.ground(px - 0.8 * rx, py - 0.8 * ry)) / 1.6
        roll_bank = gaussian_filter1d(cross.astype(np.float64), 1.0 / _DS)
    return {'s': s, 'x': px, 'y': py, 'z': pz, 'heading': hv, 'pitch': pitch,
            'bank': roll_bank}


def _nearest_sample(cx: np.ndarray, cy: np.ndarray, lo: np.ndarray, res: float, shape,
                    X: np.ndarray, Y: np.ndarray, reach: int = 24) -> np.ndarray:
    """Index of the centreline sample nearest to every grid point (same shape as X).

    A distance transform of the centreline's cells gives each grid point a sample near its
    nearest one in linear time (a k-d tree is slow for points far from a line of samples);
    the samples within ``reach`` either side of it are then compared exactly (every second
    one, then the neighbours of the best). Lateral offsets are exact by projection on the
    normal of the chosen sample.
    """
    gi = np.clip(np.rint((cx - lo[0]) / res).astype(np.int64), 0, shape[0] - 1)
    gj = np.clip(np.rint((cy - lo[1]) / res).astype(np.int64), 0, shape[1] - 1)
    owner = np.full(shape, -1, dtype=np.int64)
    owner[gi, gj] = np.arange(len(cx))
    _, (ii, jj) = distance_transform_edt(owner < 0, return_indices=True)
    start = owner[ii, jj]
    best = start.copy()
    best_d = (X - cx[start]) ** 2 + (Y - cy[start]) ** 2

    def consider(centre: np.ndarray, offsets) -> None:
        nonlocal best, best_d
        for k in offsets:
            cand = np.clip(centre + k, 0, len(cx) - 1)
            d = (X - cx[cand]) ** 2 + (Y - cy[cand]) ** 2
            better = d < best_d
            best = np.where(better, cand, best)
            best_d = np.where(better, d, best_d)

    consider(start, [k for k in range(-reach, reach + 1, 2) if k])
    consider(best.copy(), (-1, 1))
    return best


def _build_terrain(rng, s, cx, cy, heading, right, elev, bank, half_width,
                   obstacles: List[Obstacle]) -> Terrain:
    """Heightfield around the track: smooth under the track, shoulders, ditches and hills."""
    res = 0.5
    margin = 70.0
    lo = np.array([cx.min() - margin, cy.min() - margin])
    hi = np.array([cx.max() + margin, cy.max() + margin])
    nx, ny = (np.ceil((hi - lo) / res).astype(int) + 1)
    gx = lo[0] + np.arange(nx) * res
    gy = lo[1] + np.arange(ny) * res
    X, Y = np.meshgrid(gx, gy, indexing='ij')
    i = _nearest_sample(cx, cy, lo, res, (nx, ny), X, Y)
    lat = (X - cx[i]) * right[i, 0] + (Y - cy[i]) * right[i, 1]
    d = np.abs(lat) - half_width
    h_track = elev[i] + bank[i] * np.clip(lat, -half_width - 0.5, half_width + 0.5)
    # Per side: a slope up (hillside) or down (valley), a shallow ditch, rolling hills.
    slope_l, slope_r = rng.uniform(-0.06, 0.2, size=2)
    side_slope = np.where(lat < 0, slope_l, slope_r)
    dpos = np.maximum(d, 0.0)
    ditch = -0.14 * np.exp(-((d - 0.6) / 0.45) ** 2)
    coarse = rng.normal(size=(nx // 24 + 3, ny // 24 + 3)).astype(np.float32)
    hills = cv2.resize(coarse, (ny, nx), interpolation=cv2.INTER_CUBIC)
    medium = rng.normal(size=(nx // 8 + 3, ny // 8 + 3)).astype(np.float32)
    bumps = cv2.resize(medium, (ny, nx), interpolation=cv2.INTER_CUBIC)
    rough = (1.0 - np.exp(-dpos / 6.0))
    height = (h_track + ditch + side_slope * dpos
              + rough * (rng.uniform(0.6, 2.5) * hills + 0.25 * bumps))
    # Far from the track the nearest-centre construction can jump (medial axis): smooth there.
    smooth = gaussian_filter(height, 4.0 / res)
    wfar = np.clip((d - 5.0) / 10.0, 0.0, 1.0)
    height = (height * (1 - wfar) + smooth * wfar).astype(np.float32)
    gxh, gyh = np.gradient(height, res)
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(35, 60))
    sun = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    lam = (-gxh * sun[0] - gyh * sun[1] + sun[2]) / np.sqrt(gxh ** 2 + gyh ** 2 + 1.0)
    shade = (0.5 + 0.5 * np.clip(lam, 0.0, 1.0)) / (0.5 + 0.5 * sun[2])
    terrain = Terrain(origin=lo, res=res, height=height, lateral=lat.astype(np.float32),
                      shade=np.clip(shade, 0.55, 1.25).astype(np.float32),
                      half_width=half_width, obstacles=obstacles)
    return terrain


# ------------------------------------------------------------------------ per-frame products

def occupancy(drive: Drive, T_world: np.ndarray) -> np.ndarray:
    """Dense uint8 [100, 100, 16] semantic voxels in the frame's vehicle frame, 255 = empty."""
    xs = OCC_ORIGIN[0] + (np.arange(OCC_SHAPE[0]) + 0.5) * OCC_RES
    ys = OCC_ORIGIN[1] + (np.arange(OCC_SHAPE[1]) + 0.5) * OCC_RES
    VX, VY = np.meshgrid(xs, ys, indexing='ij')
    R, t = T_world[:3, :3], T_world[:3, 3]
    ter = drive.terrain
    # Columns are vertical in the vehicle frame, so where one meets the ground depends on the
    # ground's height there (the vehicle is pitched and rolled): two fixed-point steps.
    zv = np.zeros_like(VX)
    for _ in range(2):
        WX = t[0] + R[0, 0] * VX + R[0, 1] * VY + R[0, 2] * zv
        WY = t[1] + R[1, 0] * VX + R[1, 1] * VY + R[1, 2] * zv
        g = ter.ground(WX, WY).astype(np.float64)
        zv = R[0, 2] * (WX - t[0]) + R[1, 2] * (WY - t[1]) + R[2, 2] * (g - t[2])
    lat = ter.sample(ter.lateral, WX, WY)
    label = np.where(np.abs(lat) < ter.half_width, LABEL_ROAD, LABEL_GRASS).astype(np.uint8)
    top = np.zeros_like(g)
    solid = np.full(g.shape, OCC_EMPTY, dtype=np.uint8)
    for ob in ter.obstacles:
        # Only the block of columns the obstacle can reach (grid axes = vehicle x, y).
        lx, ly = R[:2, :2].T @ (np.array([ob.x, ob.y]) - t[:2])
        r = ob.radius + 0.5
        i0, i1 = (np.array([lx - r, lx + r]) - OCC_ORIGIN[0]) / OCC_RES
        j0, j1 = (np.array([ly - r, ly + r]) - OCC_ORIGIN[1]) / OCC_RES
        i0, j0 = max(int(i0), 0), max(int(j0), 0)
        i1, j1 = min(int(np.ceil(i1)) + 1, OCC_SHAPE[0]), min(int(np.ceil(j1)) + 1, OCC_SHAPE[1])
        if i1 <= i0 or j1 <= j0:
            continue
        blk = (slice(i0, i1), slice(j0, j1))
        # A voxel column is occupied if the obstacle covers any of four points inside it, so
        # rocks smaller than a voxel still show up.
        h = inside = None
        for ox, oy in ((-0.125, -0.125), (-0.125, 0.125), (0.125, -0.125), (0.125, 0.125)):
            dx = R[0, 0] * ox + R[0, 1] * oy
            dy = R[1, 0] * ox + R[1, 1] * oy
            hq, iq = ob.profile(WX[blk] + dx, WY[blk] + dy)
            h = hq if h is None else np.maximum(h, hq)
            inside = iq if inside is None else inside | iq
        if not np.any(inside):
            continue
        if ob.kind in SOLID_KINDS:
            better = inside & (h > top[blk])
            top[blk] = np.where(better, h, top[blk])
            solid[blk] = np.where(better, ob.label, solid[blk])
        else:
            label[blk] = np.where(inside & (solid[blk] == OCC_EMPTY), ob.label, label[blk])

    def to_vehicle_z(z_world: np.ndarray) -> np.ndarray:
        return R[0, 2] * (WX - t[0]) + R[1, 2] * (WY - t[1]) + R[2, 2] * (z_world - t[2])

    kz = np.arange(OCC_SHAPE[2])
    k_ground = np.floor((to_vehicle_z(g) - OCC_ORIGIN[2]) / OCC_RES).astype(int)
    k_top = np.floor((to_vehicle_z(g + top) - 1e-3 - OCC_ORIGIN[2]) / OCC_RES).astype(int)
    occ = np.full(OCC_SHAPE, OCC_EMPTY, dtype=np.uint8)
    ground = kz[None, None, :] == k_ground[..., None]
    occ = np.where(ground, label[..., None], occ)
    has = solid != OCC_EMPTY
    body = has[..., None] & (kz[None, None, :] >= k_ground[..., None]) \
        & (kz[None, None, :] <= np.maximum(k_top, k_ground)[..., None])
    occ = np.where(body, solid[..., None], occ)
    return occ.astype(np.uint8)


def local_positions(T_rel: np.ndarray, i: int, idx: Sequence[int]) -> np.ndarray:
    """Positions of frames ``idx`` in frame i's vehicle frame: (inv(T_i) @ T_j)[:3, 3]."""
    inv = np.linalg.inv(T_rel[i])
    if len(idx) == 0:
        return np.zeros((0, 3))
    return np.einsum('ab,nbc->nac', inv, T_rel[list(idx)])[:, :3, 3]


def kept_frames(T_rel: np.ndarray, step: float = LOCAL_PATH_STEP) -> List[int]:
    """Frames kept for ``local_path``: each more than ``step`` m from the previous kept one."""
    kept = [0]
    last = T_rel[0, :3, 3]
    for j in range(1, len(T_rel)):
        if np.linalg.norm(T_rel[j, :3, 3] - last) > step:
            kept.append(j)
            last = T_rel[j, :3, 3]
    return kept


def local_path_record(T_rel: np.ndarray, i: int, ts: int, kept: Sequence[int],
                      rng: np.random.Generator) -> Optional[dict]:
    """The frame's ``local_path`` JSON, or None when <10 future or <2 past points exist."""
    future = [j for j in kept if j > i]
    past = [j for j in kept if j <= i][-PAST_KEEP:]
    if len(future) < 10 or len(past) < 2:
        return None
    fut = local_positions(T_rel, i, future)
    pst = local_positions(T_rel, i, past)
    shift = np.array([rng.uniform(-1.5, 1.5), 0.0, 0.0])
    r = lambda a: [[round(float(v), 6) for v in p] for p in a]  # noqa: E731
    return {'trajectory_ins': r(fut), 'trajectory_ins_past': r(pst),
            'trajectory_hmi': r(fut + shift), 'trajectory_hmi_past': r(pst + shift),
            'timestamp': int(ts), 'curvature': 0.0, 'utm_pose': [0.0, 0.0, 0.0]}
