"""Raster renderer of the synthetic off-road world (numpy + cv2, no GPU, no scene graph).

The terrain is a heightfield with analytic obstacles on top. A view is drawn in two steps:

1. An *upright* camera (same centre and focal length as the real one, zero pitch and roll,
   yaw = the real camera's heading) is rendered column by column, voxel-space style: every
   image column is a vertical plane, so the terrain is sampled at increasing forward depths
   along it, projected to image rows, and the running minimum of those rows says which sample
   each pixel sees (occlusion behind crests and rocks comes for free). The pixel -> sample
   assignment is a per-column histogram + reverse cumulative sum (no per-pixel ray march).
2. The upright image is warped to the real camera (pitched down, rolled with the vehicle) by
   the exact rotation homography ``K R K_up^-1``.

Ground pixels get their texture (track band, ruts, edge lines, grass) from the exact position
interpolated between samples; obstacles take their colour from the sample that hides the pixel.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

# Material codes of column samples.
MAT_GROUND = 0
MAT_WATER = 1
MAT_SNOW = 2
MAT_OBSTACLE = 3

# Obstacle kinds -> ORAD-3D occupancy class (DESIGN.md section 4).
KIND_LABEL = {'rock': 7, 'car': 2, 'person': 3, 'water': 4, 'snow': 5}
SOLID_KINDS = ('rock', 'car', 'person')


@dataclass
class Obstacle:
    """One obstacle in world coordinates (x right / y forward of the first frame, z up).

    ``a``/``b`` are half-extents (m) along the obstacle's own axes (``yaw`` rad from world x),
    ``height`` its top above the local ground (negative for water). ``on_track`` marks the ones
    the drive had to swerve around.
    """

    kind: str
    x: float
    y: float
    yaw: float
    a: float
    b: float
    height: float
    color: Tuple[float, float, float]
    on_track: bool = False
    phase: float = 0.0

    @property
    def label(self) -> int:
        return KIND_LABEL[self.kind]

    @property
    def radius(self) -> float:
        return float(np.hypot(self.a, self.b)) * 1.25

    def local(self, X: np.ndarray, Y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = X - self.x, Y - self.y
        return c * dx + s * dy, -s * dx + c * dy

    def profile(self, X: np.ndarray, Y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(height above ground, inside mask) of this obstacle at world points."""
        u, v = self.local(X, Y)
        if self.kind == 'car':
            inside = (np.abs(u) < self.a) & (np.abs(v) < self.b)
            cabin = (np.abs(u + 0.1 * self.a) < 0.55 * self.a) & (np.abs(v) < 0.9 * self.b)
            h = np.where(cabin, self.height, 0.62 * self.height)
            return np.where(inside, h, 0.0), inside
        if self.kind == 'person':
            r2 = (u / self.a) ** 2 + (v / self.b) ** 2
            inside = r2 < 1.0
            return np.where(inside, self.height, 0.0), inside
        # Rocks, water and snow: ellipses with a wobbly outline.
        ang = np.arctan2(v * self.a, u * self.b)
        wobble = (1.0 + 0.16 * np.sin(3.0 * ang + self.phase)
                  + 0.08 * np.sin(5.0 * ang - self.phase))
        q = ((u / self.a) ** 2 + (v / self.b) ** 2) / wobble ** 2
        inside = q < 1.0
        if self.kind == 'rock':
            h = self.height * np.sqrt(np.clip(1.0 - q, 0.0, 1.0)) ** 0.7
            return np.where(inside, h, 0.0), inside
        return np.where(inside, self.height, 0.0), inside


@dataclass
class Terrain:
    """Heightfield and track geometry on a regular world grid, indexed [ix, iy]."""

    origin: np.ndarray          # (2,) world x, y of cell [0, 0]
    res: float
    height: np.ndarray          # (nx, ny) float32, m
    lateral: np.ndarray         # (nx, ny) float32, signed offset from the track centre (+ right)
    shade: np.ndarray           # (nx, ny) float32, Lambert factor, 1 on flat ground
    half_width: float
    obstacles: List[Obstacle]

    def _coords(self, X: np.ndarray, Y: np.ndarray):
        nx, ny = self.height.shape
        inv = 1.0 / self.res
        gx = np.clip((X - self.origin[0]) * inv, 0.0, nx - 1.001)
        gy = np.clip((Y - self.origin[1]) * inv, 0.0, ny - 1.001)
        ix = gx.astype(np.int64)
        iy = gy.astype(np.int64)
        return ix, iy, (gx - ix).astype(np.float32), (gy - iy).astype(np.float32)

    def sample(self, grid: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Bilinear lookup of a grid at world points (clamped at the edges)."""
        return self.sample_many((grid,), X, Y)[0]

    def sample_many(self, grids: Sequence[np.ndarray], X: np.ndarray, Y: np.ndarray
                    ) -> List[np.ndarray]:
        """Bilinear lookups of several grids sharing the cell computation."""
        ix, iy, fx, fy = self._coords(X, Y)
        ny = self.height.shape[1]
        i00 = ix * ny + iy
        out = []
        for grid in grids:
            g = grid.ravel()
            g00, g10 = g[i00], g[i00 + ny]
            g01, g11 = g[i00 + 1], g[i00 + ny + 1]
            top = g00 + (g10 - g00) * fx
            bot = g01 + (g11 - g01) * fx
            out.append(top + (bot - top) * fy)
        return out

    def ground(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        return self.sample(self.height, X, Y)


@dataclass
class Palette:
    """Per-scene colours (RGB, 0..255 floats) and light."""

    sky_top: np.ndarray
    sky_horizon: np.ndarray
    haze: np.ndarray
    grass: np.ndarray
    grass_alt: np.ndarray
    track: np.ndarray
    rut: np.ndarray
    edge: np.ndarray
    water: np.ndarray
    snow: np.ndarray
    fog_distance: float
    centre_grass: bool


def _hash_noise(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic value noise in [0, 1) from integer lattice coordinates."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65536.0


def _depth_samples(f: float, cam_height: float, z_min: float = 0.7,
                   z_max: float = 110.0) -> np.ndarray:
    """Forward depths to sample: ~3 image rows apart on flat ground, at most 0.3 m apart up
    to 40 m (so rocks a metre long get several samples) and 0.8 m beyond."""
    k = 3.0 / (f * cam_height)
    depths = [z_min]
    z = z_min
    while z < z_max:
        z += min(max(k * z * z, 0.04), 0.3 if z < 40.0 else 0.8)
        depths.append(z)
    return np.asarray(depths, dtype=np.float32)


def upright_geometry(K: np.ndarray, R_cw: np.ndarray, width: int, height: int):
    """Upright camera for a real one: (R_world_to_upright, K_up, size, H_up_from_real).

    ``R_cw`` is the real camera's camera->world rotation (OpenCV axes).
    """
    fwd = R_cw[:, 2].copy()
    fwd[2] = 0.0
    norm = float(np.linalg.norm(fwd))
    if norm < 1e-6:
        raise ValueError('camera looks straight up or down; cannot render')
    fwd /= norm
    right = np.array([fwd[1], -fwd[0], 0.0])
    R_wu = np.stack([right, [0.0, 0.0, -1.0], fwd])  # rows: upright axes in world
    f = float(K[0, 0])
    M = R_wu @ R_cw @ np.linalg.inv(K)
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1],
                        [width - 1, height - 1, 1]], dtype=np.float64).T
    rays = M @ corners
    if np.any(rays[2] <= 1e-6):
        raise ValueError('camera tilt too large for the upright renderer')
    px = f * rays[0] / rays[2]
    py = f * rays[1] / rays[2]
    x0, y0 = np.floor(px.min()) - 2, np.floor(py.min()) - 2
    w_up = int(np.ceil(px.max() - x0)) + 3
    h_up = int(np.ceil(py.max() - y0)) + 3
    K_up = np.array([[f, 0.0, -x0], [0.0, f, -y0], [0.0, 0.0, 1.0]])
    H = K_up @ R_wu @ R_cw @ np.linalg.inv(K)
    return R_wu, K_up, (w_up, h_up), H


def render_view(terrain: Terrain, palette: Palette, K: np.ndarray, R_cw: np.ndarray,
                cam_pos: np.ndarray, width: int, height: int, supersample: int = 1,
                obstacles: Optional[Sequence[Obstacle]] = None
                ) -> Tuple[np.ndarray, np.ndarray]:
    """Render an RGB uint8 image (height, width, 3) and a traversability mask (255 on track).

    Args:
        terrain: the world.
        palette: scene colours.
        K: (3, 3) intrinsics of the output image.
        R_cw: (3, 3) camera->world rotation (OpenCV camera axes).
        cam_pos: (3,) camera centre in world coordinates.
        supersample: render at this factor and area-downsample (anti-aliasing).
        obstacles: the obstacles to draw (default: all of the terrain's).
    """
    ss = max(1, int(supersample))
    Ks = K.astype(np.float64).copy()
    Ks[:2] *= ss
    Ws, Hs = width * ss, height * ss
    R_wu, K_up, (w_up, h_up), H = upright_geometry(Ks, R_cw, Ws, Hs)
    f = float(K_up[0, 0])
    cx, cy = float(K_up[0, 2]), float(K_up[1, 2])
    cam_z = float(cam_pos[2])
    ground0 = float(terrain.ground(np.array([cam_pos[0]]), np.array([cam_pos[1]]))[0])
    depths = _depth_samples(f, max(0.5, cam_z - ground0))
    n_k = depths.size
    right_w = R_wu[0, :2].astype(np.float32)
    fwd_w = R_wu[2, :2].astype(np.float32)
    xs = (np.arange(w_up, dtype=np.float32) - cx) / f            # (W,)
    # Sample positions (K, W) in world coordinates.
    fx_ = fwd_w[0] + xs * right_w[0]
    fy_ = fwd_w[1] + xs * right_w[1]
    SX = np.float32(cam_pos[0]) + depths[:, None] * fx_[None, :]
    SY = np.float32(cam_pos[1]) + depths[:, None] * fy_[None, :]
    g_h = terrain.ground(SX, SY)
    top = g_h.copy()
    mat = np.zeros(SX.shape, dtype=np.uint8)
    obj = np.full(SX.shape, -1, dtype=np.int16)
    obstacles = terrain.obstacles if obstacles is None else obstacles
    for oi, ob in enumerate(obstacles):
        _stamp_obstacle(ob, oi, SX, SY, g_h, top, mat, obj, depths, xs, R_wu, cam_pos)
    rows = np.float32(cy) + np.float32(f) * (np.float32(cam_z) - top) / depths[:, None]
    runmin = np.minimum.accumulate(rows, axis=0)
    # Pixel (v, u) sees the first sample whose running-min row is <= v. runmin is
    # non-increasing, so that index is the number of samples with runmin > v: a per-column
    # histogram of ceil(runmin) - 1 summed from the bottom up.
    code = np.clip(np.ceil(runmin) - 1.0, -1, h_up).astype(np.int64) + 1   # 0 .. h_up+1
    code += np.arange(w_up)[None, :] * (h_up + 2)
    counts = np.bincount(code.ravel(), minlength=w_up * (h_up + 2)).reshape(w_up, h_up + 2)
    rev = np.cumsum(counts[:, ::-1], axis=1)[:, ::-1]
    kidx = np.ascontiguousarray(rev[:, 1:h_up + 1].T)            # (h_up, w_up)
    ground_pix = np.flatnonzero(kidx.ravel() < n_k)
    kk = kidx.ravel()[ground_pix]
    uu = (ground_pix % w_up).astype(np.int64)
    vv = (ground_pix // w_up).astype(np.float32)
    fi = kk * w_up + uu
    prev = np.maximum(kk - 1, 0) * w_up + uu
    rows_f = rows.ravel()
    row_k = rows_f[fi]
    row_p = rows_f[prev]
    z_k = depths[kk]
    z_p = depths[np.maximum(kk - 1, 0)]
    denom = np.where(row_p - row_k > 1e-4, row_p - row_k, np.float32(1.0))
    frac = np.clip((row_p - vv) / denom, 0.0, 1.0)
    Z = z_p + frac * (z_k - z_p)
    near = kk == 0
    if np.any(near):
        # Below the first sample: flat ground at the first sample's height.
        dv = np.maximum(vv[near] - cy, 1.0)
        Z[near] = np.minimum(f * (cam_z - g_h.ravel()[uu[near]]) / dv, depths[0])
    xw = xs[uu] * Z
    PX = np.float32(cam_pos[0]) + Z * fwd_w[0] + xw * right_w[0]
    PY = np.float32(cam_pos[1]) + Z * fwd_w[1] + xw * right_w[1]

    lat, shade = terrain.sample_many((terrain.lateral, terrain.shade), PX, PY)
    m = mat.ravel()[fi]
    fog = 1.0 - np.exp(-Z / np.float32(palette.fog_distance))
    weights, track = _ground_weights(palette, lat, PX, PY, Z, terrain.half_width, f)
    weights *= (shade * (1.0 - fog))[:, None]
    weights[:, -1] = fog
    color = weights @ _bases(palette)
    water = m == MAT_WATER
    if np.any(water):
        wn = 0.85 + 0.3 * _hash_noise(np.floor(PX[water] * 2), np.floor(PY[water] * 2), 7)
        color[water] = _fogged(palette.water[None, :] * wn[:, None], palette, fog[water])
    snow = m == MAT_SNOW
    if np.any(snow):
        color[snow] = _fogged(palette.snow[None, :] * (0.92 + 0.08 * shade[snow])[:, None],
                              palette, fog[snow])
    solid = m == MAT_OBSTACLE
    if np.any(solid):
        ob_col = np.array([ob.color for ob in obstacles], dtype=np.float32)
        hh = np.array([max(ob.height, 0.1) for ob in obstacles], dtype=np.float32)
        oi = obj.ravel()[fi[solid]].astype(np.int64)
        # Vertical shading: darker toward the ground, lit on top.
        h_pix = cam_z - (vv[solid] - cy) / f * z_k[solid]
        rel = np.clip((h_pix - g_h.ravel()[fi[solid]]) / hh[oi], 0.0, 1.0)
        tex = 0.9 + 0.2 * _hash_noise(np.floor(PX[solid] * 4),
                                      np.floor(PY[solid] * 4 + h_pix * 4), 3)
        color[solid] = _fogged(ob_col[oi] * ((0.55 + 0.5 * rel) * tex)[:, None], palette,
                               fog[solid])
    # Sky: gradient by elevation angle above the true horizon (row cy of the upright view).
    elev = np.clip((cy - np.arange(h_up, dtype=np.float32)) / (0.6 * f), 0.0, 1.0) ** 0.7
    sky_col = palette.sky_horizon[None, :] + (palette.sky_top - palette.sky_horizon)[None, :] \
        * elev[:, None]
    img = np.repeat(np.clip(sky_col, 0, 255).astype(np.uint8)[:, None, :], w_up, axis=1)
    img.reshape(-1, 3)[ground_pix] = np.clip(color, 0, 255).astype(np.uint8)
    mask = np.zeros((h_up, w_up), dtype=np.uint8)
    mask.ravel()[ground_pix[track & (m == MAT_GROUND)]] = 255

    out = cv2.warpPerspective(img, H, (Ws, Hs), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    mask = cv2.warpPerspective(mask, H, (Ws, Hs), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
    if ss > 1:
        out = cv2.resize(out, (width, height), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    return out, mask


def _fogged(color: np.ndarray, p: Palette, fog: np.ndarray) -> np.ndarray:
    return color + (p.haze[None, :] - color) * fog[:, None]


def _stamp_obstacle(ob: Obstacle, oi: int, SX, SY, g_h, top, mat, obj, depths, xs, R_wu,
                    cam_pos) -> None:
    """Write one obstacle into the column samples, only on the block of samples it can touch."""
    rel = R_wu @ np.array([ob.x - cam_pos[0], ob.y - cam_pos[1], 0.0])
    zc, xc, r = rel[2], rel[0], ob.radius
    if zc + r < depths[0] or zc - r > depths[-1]:
        return
    k0 = int(np.searchsorted(depths, max(zc - r, depths[0]))) - 1
    k1 = int(np.searchsorted(depths, zc + r)) + 1
    k0, k1 = max(k0, 0), min(k1, depths.size)
    zlo = max(float(depths[k0]), 0.3)
    lo = min((xc - r) / zlo, (xc - r) / float(depths[k1 - 1]))
    hi = max((xc + r) / zlo, (xc + r) / float(depths[k1 - 1]))
    u0 = int(np.searchsorted(xs, lo)) - 1
    u1 = int(np.searchsorted(xs, hi)) + 1
    u0, u1 = max(u0, 0), min(u1, xs.size)
    if k1 <= k0 or u1 <= u0:
        return
    blk = (slice(k0, k1), slice(u0, u1))
    h, inside = ob.profile(SX[blk], SY[blk])
    if not np.any(inside):
        return
    if ob.kind in SOLID_KINDS:
        cand = g_h[blk] + h
        better = inside & (cand > top[blk])
        top[blk] = np.where(better, cand, top[blk])
        mat[blk] = np.where(better, MAT_OBSTACLE, mat[blk])
        obj[blk] = np.where(better, oi, obj[blk])
    else:
        flat = inside & (mat[blk] == MAT_GROUND)
        code = MAT_WATER if ob.kind == 'water' else MAT_SNOW
        mat[blk] = np.where(flat, code, mat[blk])
        top[blk] = np.where(flat, g_h[blk] + h, top[blk])


def _bases(p: Palette) -> np.ndarray:
    """Base colours mixed by ``_ground_weights`` (the last one is the fog/haze colour)."""
    return np.stack([p.grass, p.grass_alt, p.track, p.rut, p.edge, p.haze]).astype(np.float32)


def _ground_weights(p: Palette, lat: np.ndarray, X: np.ndarray, Y: np.ndarray, Z: np.ndarray,
                    half_width: float, f: float) -> Tuple[np.ndarray, np.ndarray]:
    """Mixing weights (N, 6) over ``_bases``: the track band (ruts, darker edges, optional
    grass centre strip) blended through a soft shoulder into mottled grass; also the on-track
    mask. Weights are scalars per pixel, so the colour is one small matmul."""
    a = np.abs(lat)
    track = a < half_width
    # Fine texture fades with distance (a pixel covers Z/f metres), so far ground does not
    # shimmer.
    fine = np.clip(1.5 - 14.0 * Z / f, 0.0, 1.0)
    n1 = (_hash_noise(np.floor(X * 2.5), np.floor(Y * 2.5), 1) - 0.5) * fine
    gmix = np.clip(_hash_noise(np.floor(X * 0.4), np.floor(Y * 0.4), 2) * 1.6 - 0.3, 0.0, 1.0)
    # Two tyre ruts and darker edges make the band's direction readable at low resolution.
    rut_d = np.minimum(np.abs(lat - 0.8), np.abs(lat + 0.8))
    rut_w = np.clip(1.0 - rut_d / 0.28, 0.0, 1.0)
    edge_w = np.clip(1.0 - np.abs(a - half_width + 0.12) / 0.16, 0.0, 1.0)
    cg = (np.clip(1.0 - a / 0.3, 0.0, 1.0) * 0.6) if p.centre_grass else np.zeros_like(a)
    # Soft shoulder blends the band into the grass.
    t = np.clip((a - half_width) / 0.15, 0.0, 1.0)
    band = 1.0 - t
    keep = band * (1.0 - cg)
    w = np.zeros((a.size, 6), dtype=np.float32)
    gi = t * (1.0 + 0.28 * n1)
    w[:, 0] = gi * (1.0 - gmix)
    w[:, 1] = gi * gmix + band * cg
    w[:, 2] = keep * (1.0 - edge_w) * (1.0 - rut_w) * (1.0 + 0.12 * n1)
    w[:, 3] = keep * (1.0 - edge_w) * rut_w
    w[:, 4] = keep * edge_w
    return w, track


def palette_for(weather: str, surface: str, vegetation: str, rng: np.random.Generator
                ) -> Palette:
    """Colours of a scene from its caption attributes (so captions and pixels agree)."""
    def jit(c) -> np.ndarray:
        scale = rng.uniform(0.92, 1.08) * rng.uniform(0.97, 1.03, 3)
        return np.clip(np.asarray(c, np.float32) * scale, 0, 255).astype(np.float32)

    skies: Dict[str, Tuple] = {
        'clear': ((70, 120, 200), (175, 205, 235), 1400.0),
        'overcast': ((150, 155, 165), (200, 202, 205), 500.0),
        'hazy': ((165, 175, 190), (215, 215, 210), 260.0),
        'foggy': ((190, 192, 195), (210, 211, 212), 110.0),
        'snowy': ((170, 175, 185), (215, 218, 222), 320.0),
    }
    top, hor, fog = skies[weather]
    grasses = {
        'grassland': ((62, 118, 48), (88, 140, 60)),
        'crops': ((78, 130, 40), (110, 150, 55)),
        'trees and bushes': ((45, 92, 40), (70, 110, 45)),
        'dry grass': ((128, 122, 70), (150, 138, 82)),
    }
    g, g2 = grasses[vegetation]
    tracks = {
        'dirt': (196, 162, 118), 'gravel': (168, 164, 156),
        'concrete': (190, 188, 182), 'mud': (150, 118, 84),
    }
    tr = np.asarray(tracks[surface], np.float32)
    if vegetation == 'dry grass' and surface in ('dirt', 'mud'):
        tr = tr * 1.12   # keep the band brighter than straw-coloured grass
    haze = np.asarray(hor, np.float32) * 0.97
    if weather == 'snowy':
        # Snow lying between the grass tufts.
        g2 = tuple(0.3 * np.asarray(g2) + 0.7 * np.array([228.0, 230.0, 235.0]))
    return Palette(sky_top=jit(top), sky_horizon=jit(hor), haze=haze, grass=jit(g),
                   grass_alt=jit(g2), track=np.clip(jit(tr), 0, 255), rut=jit(tr * 0.62),
                   edge=jit(tr * 0.5), water=jit((64, 86, 118)), snow=jit((236, 238, 242)),
                   fog_distance=float(fog) * rng.uniform(0.85, 1.15),
                   centre_grass=surface in ('dirt', 'mud') and rng.random() < 0.5)
