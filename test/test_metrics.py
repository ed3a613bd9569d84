"""Metrics of DESIGN.md section 5: hand-computed cases, invariants, the definitions written out
plainly (BEV labels, clearances, S_trav, S_z), occupancy formats, and the real VLM answers
against real GT."""
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import ndimage

from offroad_vla_planner.trajectory import parse_trajectory_lenient
from offroad_vla_training.data import occupancy as G
from offroad_vla_training.evaluation import metrics as M

ROAD, ROCK, WATER, GRASS = 0, 7, 4, 6


def flat_grid(label=ROAD, z=4):
    """A 100x100x16 grid whose every column has one voxel of ``label`` at height ``z``."""
    occ = np.full(G.GRID_SHAPE, G.EMPTY_LABEL, dtype=np.uint8)
    occ[:, :, z] = label
    return occ


def cell_x(x):
    return int(math.floor((x - G.GRID_ORIGIN[0]) / G.GRID_RESOLUTION))


def cell_y(y):
    return int(math.floor((y - G.GRID_ORIGIN[1]) / G.GRID_RESOLUTION))


def straight(length, x=0.25, n=8, z=0.0):
    """n waypoints evenly along y up to ``length`` at lateral position x."""
    ys = np.linspace(length / n, length, n)
    return np.stack([np.full(n, x), ys, np.full(n, z)], axis=1)


# ----------------------------------------------------------------------------- reference

def reference_bev(occ, empty=255, bad=G.NON_TRAVERSABLE_LABELS):
    out = np.zeros(occ.shape[:2], dtype=bool)
    for i in range(occ.shape[0]):
        for j in range(occ.shape[1]):
            column = occ[i, j]
            hits = np.nonzero(column != empty)[0]
            if len(hits):
                out[i, j] = int(column[hits[0]]) in bad
    return out


def reference_point(poly, cum, s):
    """Point at XY arc length s; where vertices share XY the later one wins."""
    if s >= cum[-1]:
        return poly[-1]
    best = None
    for i in range(len(poly) - 1):
        seg = cum[i + 1] - cum[i]
        if seg > 0 and cum[i] <= s:
            best = i
    if best is None:
        return poly[-1]
    t = (s - cum[best]) / (cum[best + 1] - cum[best])
    return poly[best] + t * (poly[best + 1] - poly[best])


def reference_samples(points, step, max_len=None):
    poly = np.vstack([np.zeros((1, 3)), np.asarray(points, dtype=float)])
    seg = [math.hypot(*(poly[i + 1, :2] - poly[i, :2])) for i in range(len(poly) - 1)]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = cum[-1] if max_len is None else min(cum[-1], max_len)
    count = int(math.floor(length / step + 1e-9)) + 1
    return np.array([reference_point(poly, cum, step * k) for k in range(count)])


def reference_trav(points, occ, origin=G.GRID_ORIGIN, res=0.5, alpha=3.0, k=20,
                   thresholds=(0.0, 0.5, 1.0), lam=1.0):
    """The straightforward S_trav: whole-grid EDT, Python loops over the samples."""
    nt = reference_bev(occ)
    if nt.any():
        clear_map = ndimage.distance_transform_edt(~nt) * res
    else:
        clear_map = np.full(nt.shape, np.inf)
    samples = reference_samples(points, 0.25)
    cells = []
    for p in samples:
        i = int(math.floor((p[0] - origin[0]) / res))
        j = int(math.floor((p[1] - origin[1]) / res))
        inside = 0 <= i < nt.shape[0] and 0 <= j < nt.shape[1]
        cells.append((i, j) if inside else None)
    clear = [clear_map[c] if c is not None else None for c in cells]
    on_bad = [nt[c] if c is not None else None for c in cells]
    inside_c = sorted(c for c in clear if c is not None)
    if not inside_c:
        return math.nan
    chosen = inside_c[:k]
    risk = sum(math.exp(-alpha * c) for c in chosen) / len(chosen)
    s_base = min(max(1 - risk, 0.0), 1.0)
    r_bad = []
    for d in thresholds:
        bad_len = total = 0.0
        for a in range(len(samples) - 1):
            b = a + 1
            if cells[a] is None or cells[b] is None:
                continue
            length = math.hypot(*(samples[b, :2] - samples[a, :2]))
            total += length
            if clear[a] < d or clear[b] < d or on_bad[a] or on_bad[b]:
                bad_len += length
        r_bad.append(bad_len / total if total > 0 else 0.0)
    return s_base * max(0.0, 1 - lam * sum(r_bad) / len(r_bad))


def reference_sz(pred, gt, step=0.5, max_dist=20.0, center=False, w=(5.0, 1.0, 10.0)):
    def profile(points):
        poly = np.vstack([np.zeros((1, 3)), np.asarray(points, dtype=float)])
        seg = [math.hypot(*(poly[i + 1, :2] - poly[i, :2])) for i in range(len(poly) - 1)]
        return poly, np.concatenate([[0.0], np.cumsum(seg)])

    (pp, cp), (pg, cg) = profile(pred), profile(gt)
    length = min(cp[-1], cg[-1], max_dist)
    count = int(math.floor(length / step + 1e-9)) + 1
    zp = np.array([reference_point(pp, cp, step * i)[2] for i in range(count)])
    zg = np.array([reference_point(pg, cg, step * i)[2] for i in range(count)])
    if count < 2:
        return math.nan
    if center:
        zp, zg = zp - zp.mean(), zg - zg.mean()
    mse = np.mean((zp - zg) ** 2)
    mse_dz = np.mean((np.gradient(zp, step) - np.gradient(zg, step)) ** 2)
    return w[0] * mse + w[1] * math.sqrt(mse) + w[2] * mse_dz


def random_grid(rng, shape=G.GRID_SHAPE, density=None):
    """Random terrain: a ground voxel per column with random labels, grass above, holes."""
    nx, ny, nz = shape
    occ = np.full(shape, G.EMPTY_LABEL, dtype=np.uint8)
    density = rng.uniform(0.0, 0.3) if density is None else density
    ground = rng.integers(0, max(1, nz - 3), size=(nx, ny))
    labels = np.where(rng.random((nx, ny)) < density, rng.choice([2, 3, 4, 5, 7], (nx, ny)),
                      rng.choice([0, 1, 6], (nx, ny)))
    xi, yi = np.meshgrid(np.arange(nx), np.arange(ny), indexing='ij')
    occ[xi, yi, ground] = labels
    # Vegetation above some ground voxels: must not change the lowest-voxel label.
    tall = rng.random((nx, ny)) < 0.3
    occ[xi[tall], yi[tall], np.minimum(ground[tall] + 1, nz - 1)] = GRASS
    occ[rng.random((nx, ny)) < 0.05] = G.EMPTY_LABEL  # unobserved columns
    return occ


def random_path(rng, n=None):
    n = int(rng.integers(1, 10)) if n is None else n
    heading = rng.uniform(-0.6, 0.6)
    curvature = rng.uniform(-0.08, 0.08)
    step = rng.uniform(1.0, 9.0)
    pts, x, y, z = [], 0.0, 0.0, 0.0
    for _ in range(n):
        x += step * math.sin(heading)
        y += step * math.cos(heading)
        z += rng.normal(0, 0.3)
        heading += curvature * step
        pts.append([x, y, z])
    return np.array(pts)


# ----------------------------------------------------------------------------- planar L2

def offsets_path(n=8):
    gt = straight(20.0, n=n)
    pred = gt.copy()
    pred[:, 0] += np.arange(1, n + 1)  # waypoint i is off by i + 1 metres
    pred[:, 2] += 5.0  # z never enters planar L2
    return pred, gt


def test_l2_conventions_hand_computed():
    pred, gt = offsets_path()
    assert M.planar_l2(pred, gt) == pytest.approx({'1s': 1.5, '2s': 3.5, '3s': 5.5, 'avg': 3.5})
    assert M.planar_l2(pred, gt, convention='cumulative') == pytest.approx(
        {'1s': 1.5, '2s': 2.5, '3s': 3.5, 'avg': 2.5})
    assert M.planar_l2(pred, gt, convention='point') == pytest.approx(
        {'1s': 2.0, '2s': 4.0, '3s': 6.0, 'avg': 4.0})
    assert M.planar_l2(pred, gt, dt=1.0) == pytest.approx(
        {'1s': 1.0, '2s': 2.0, '3s': 3.0, 'avg': 2.0})


def test_l2_identical_is_zero_and_short_horizon_is_nan():
    _, gt = offsets_path()
    assert M.planar_l2(gt, gt) == {'1s': 0.0, '2s': 0.0, '3s': 0.0, 'avg': 0.0}
    short = M.planar_l2(gt[:4], gt)  # 2 s of waypoints: no 3 s horizon
    assert short['1s'] == 0.0 and short['2s'] == 0.0
    assert math.isnan(short['3s']) and math.isnan(short['avg'])
    for convention in M.L2_CONVENTIONS:  # 2.5 s: the 3 s horizon is not reached
        five = M.planar_l2(gt[:5], gt, convention=convention)
        assert five['2s'] == 0.0 and math.isnan(five['3s'])
    assert M.planar_l2(gt, gt[:6], convention='point')['3s'] == 0.0


def test_l2_rejects_bad_convention_and_dt():
    _, gt = offsets_path()
    with pytest.raises(ValueError, match='convention'):
        M.planar_l2(gt, gt, convention='mean')
    with pytest.raises(ValueError, match='dt'):
        M.planar_l2(gt, gt, dt=0.0)
    with pytest.raises(ValueError, match='pred'):
        M.planar_l2(np.zeros((3, 4)), gt)


xy = st.floats(-50, 50, allow_nan=False)
paths = st.lists(st.tuples(xy, xy, xy), min_size=1, max_size=10).map(np.array)


@settings(max_examples=60, deadline=None)
@given(paths, paths)
def test_l2_symmetric_nonnegative_zero_on_self(a, b):
    for convention in M.L2_CONVENTIONS:
        ab = M.planar_l2(a, b, convention=convention)
        ba = M.planar_l2(b, a, convention=convention)
        for key in ('1s', '2s', '3s', 'avg'):
            assert (math.isnan(ab[key]) and math.isnan(ba[key])) or ab[key] == ba[key]
            assert math.isnan(ab[key]) or ab[key] >= 0
        self_l2 = M.planar_l2(a, a, convention=convention)
        assert all(v == 0 or math.isnan(v) for v in self_l2.values())


# ----------------------------------------------------------------------------- S_trav

def test_rock_wall_beside_straight_path():
    # Every sample sits in cell column 50 (x = 0.25); a rock wall two cells away (x cell 52)
    # gives clearance 1.0 m everywhere: Risk = exp(-3), nothing below any threshold.
    path = straight(40.0)
    occ = flat_grid()
    occ[cell_x(0.25) + 2, :, 4] = ROCK
    terms = M.traversability_terms(path, G.bev_nontraversable(occ))
    assert terms['min_clearance'] == 1.0
    assert terms['risk'] == pytest.approx(math.exp(-3.0), abs=1e-12)
    assert terms['r_bad'] == [0.0, 0.0, 0.0]
    assert M.traversability_compliance(path, occ) == pytest.approx(1 - math.exp(-3.0))
    # One cell away: 0.5 m, which is below the 1.0 m threshold only: P = 1 - 1/3.
    occ[cell_x(0.25) + 2, :, 4] = ROAD
    occ[cell_x(0.25) + 1, :, 4] = ROCK
    expected = (1 - math.exp(-1.5)) * (1 - 1 / 3)
    assert M.traversability_compliance(path, occ) == pytest.approx(expected, abs=1e-12)


def test_single_rock_column_risk_on_paper():
    # Path along x = 0.25 (cell 50) to y = 40 m; samples every 0.25 m fall two per cell row.
    # A rock column at cell (53, 30): clearance 0.5 * sqrt(9 + j^2) for rows 30 +- j. The 20
    # lowest: j = 0 (2 samples), j = 1..4 (4 each), j = 5 (2 of 4 equal values).
    path = straight(40.0)
    occ = flat_grid()
    occ[53, 30, 3:6] = ROCK  # a rock column three voxels high; its base is the lowest voxel
    counts = {0: 2, 1: 4, 2: 4, 3: 4, 4: 4, 5: 2}
    risk = sum(n * math.exp(-3 * 0.5 * math.sqrt(9 + j * j)) for j, n in counts.items()) / 20
    terms = M.traversability_terms(path, G.bev_nontraversable(occ))
    assert terms['risk'] == pytest.approx(risk, abs=1e-12)
    assert terms['min_clearance'] == 1.5
    assert terms['r_bad'] == [0.0, 0.0, 0.0] and terms['penalty'] == 1.0
    assert terms['s_trav'] == pytest.approx(1 - risk, abs=1e-12)


def test_path_crossing_water_r_bad():
    # Straight path to y = 30 m: samples k = 0..120 at y = 0.25 k, in the grid from k = 23,
    # so 97 in-grid segments of 0.25 m. A water band over cell rows 40..43 (y 25.7..27.7)
    # holds samples k = 103..110: 9 segments touch them. Rows 39 and 44 (0.5 m clearance)
    # hold k = 101, 102, 111, 112, so below the 1.0 m threshold 13 segments are bad.
    path = straight(30.0)
    occ = flat_grid()
    occ[:, 40:44, 4] = WATER
    terms = M.traversability_terms(path, G.bev_nontraversable(occ))
    assert terms['num_samples'] == 98
    assert terms['length'] == pytest.approx(97 * 0.25)
    assert terms['r_bad'] == pytest.approx([9 / 97, 9 / 97, 13 / 97])
    # The 20 lowest clearances: 8 samples on water, then 4 each at 0.5, 1.0 and 1.5 m.
    risk = (8 + 4 * math.exp(-1.5) + 4 * math.exp(-3.0) + 4 * math.exp(-4.5)) / 20
    assert terms['risk'] == pytest.approx(risk)
    penalty = 1 - (9 + 9 + 13) / 97 / 3
    assert terms['s_trav'] == pytest.approx((1 - risk) * penalty)


def test_lowest_voxel_decides_and_grass_over_water_is_water():
    occ = flat_grid()
    occ[10, 10, 2] = WATER
    occ[10, 10, 3] = GRASS  # vegetation over water: the lowest voxel is water
    occ[20, 20, 4] = ROAD
    occ[20, 20, 5] = ROCK  # a rock on top of road: the lowest voxel is road
    occ[30, 30, :] = G.EMPTY_LABEL  # unobserved column: traversable
    nt = G.bev_nontraversable(occ)
    assert nt[10, 10] and not nt[20, 20] and not nt[30, 30]
    assert nt.sum() == 1


def test_s_trav_free_grid_outside_grid_and_errors():
    path = straight(40.0)
    assert M.traversability_compliance(path, flat_grid()) == 1.0  # no obstacle: Risk 0
    assert M.traversability_compliance(path, np.full(G.GRID_SHAPE, 255, np.uint8)) == 1.0
    behind = straight(-3.0)  # entirely behind the grid (y < 5.7)
    assert math.isnan(M.traversability_compliance(behind, flat_grid()))
    terms = M.traversability_terms(behind, np.zeros((100, 100), bool))
    assert terms['num_samples'] == 0 and math.isnan(terms['risk'])
    with pytest.raises(ValueError, match='k must be'):
        M.traversability_terms(path, np.zeros((100, 100), bool), k=0)
    with pytest.raises(ValueError, match='occupancy'):
        M.traversability_compliance(path, np.zeros((100, 100)))


def test_bev_and_clearance_follow_the_definition():
    """The lowest occupied voxel decides a column; a cell's clearance is its Euclidean
    distance to the nearest non-traversable cell (0 on one, +inf when there is none)."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        occ = random_grid(rng)
        assert np.array_equal(G.bev_nontraversable(occ), reference_bev(occ))
        assert np.array_equal(G.bev_nontraversable(occ.astype(np.int64)), reference_bev(occ))
    for nz in (1, 9, 20, 33, 64):  # other heights than ORAD-3D's 16
        occ = random_grid(rng, shape=(12, 15, nz))
        assert np.array_equal(G.bev_nontraversable(occ), reference_bev(occ))
    with pytest.raises(ValueError, match='64 voxels'):
        G.bev_nontraversable(np.zeros((2, 2, 65), np.uint8))
    for _ in range(100):  # small odd shapes, sparse to dense, incl. no obstacle at all
        shape = tuple(int(v) for v in rng.integers(1, 25, size=2))
        nt = rng.random(shape) < rng.choice([0.0, 0.01, 0.1, 0.5, 1.0])
        ix, iy = np.nonzero(np.ones(shape, bool))
        order = rng.permutation(len(ix))  # asked in any order, repeated cells too
        ix, iy = np.concatenate([ix[order], ix]), np.concatenate([iy[order], iy])
        got = G.clearance_at(nt, ix, iy, 0.5)
        bad = np.argwhere(nt)
        for x, y, value in zip(ix, iy, got):
            expected = (0.5 * np.sqrt(((bad - (x, y)) ** 2).sum(axis=1)).min() if len(bad)
                        else np.inf)
            assert value == expected
        if nt.any():  # the library's whole-grid transform agrees
            np.testing.assert_array_equal(
                got, (ndimage.distance_transform_edt(~nt) * 0.5)[ix, iy])
    with pytest.raises(IndexError):
        G.clearance_at(np.ones((5, 7), bool), [5], [0])


def test_s_trav_equals_the_definition_on_random_grids_and_paths():
    rng = np.random.default_rng(2)
    checked = 0
    for trial in range(120):
        occ = random_grid(rng)
        path = random_path(rng)
        got = M.traversability_compliance(path, occ)
        ref = reference_trav(path, occ)
        if math.isnan(ref):
            assert math.isnan(got)
            continue
        assert got == pytest.approx(ref, abs=1e-9), trial
        checked += 1
    assert checked > 80


def test_s_trav_other_grid_sizes_and_parameters():
    rng = np.random.default_rng(3)
    for _ in range(10):
        occ = random_grid(rng, shape=(40, 60, 9))  # not the ORAD-3D layout
        path = random_path(rng)
        kw = dict(origin=(-10.0, 2.0, 0.0), resolution=0.4, alpha=1.5, k=7,
                  thresholds=(0.3, 0.8), lam=2.0)
        got = M.traversability_compliance(path, occ, **kw)
        ref = reference_trav(path, occ, origin=kw['origin'], res=0.4, alpha=1.5, k=7,
                             thresholds=(0.3, 0.8), lam=2.0)
        assert (math.isnan(got) and math.isnan(ref)) or got == pytest.approx(ref, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_s_trav_in_unit_interval_and_monotone_in_obstacles(seed):
    rng = np.random.default_rng(seed)
    occ = random_grid(rng)
    path = random_path(rng)
    nt = G.bev_nontraversable(occ)
    before = M.traversability_terms(path, nt)
    more = nt | (rng.random(nt.shape) < 0.05)
    after = M.traversability_terms(path, more)
    if math.isnan(before['s_trav']):
        assert math.isnan(after['s_trav'])
        return
    assert 0.0 <= before['s_trav'] <= 1.0 and 0.0 <= after['s_trav'] <= 1.0
    assert after['s_trav'] <= before['s_trav'] + 1e-12
    assert all(a >= b - 1e-12 for a, b in zip(after['r_bad'], before['r_bad']))
    # Thresholds are nested, so r_bad never decreases with d.
    assert before['r_bad'] == sorted(before['r_bad'])


# ----------------------------------------------------------------------------- S_z

def test_constant_z_offset_gives_c_squared_and_zero_centered():
    c = 0.7
    gt = np.array([[0.0, 5.0 * i, 0.0] for i in range(8)])  # first waypoint at the origin
    pred = gt + [0.0, 0.0, c]  # right above it: the whole predicted profile is at height c
    terms = M.elevation_terms(*M.elevation_profiles(pred, gt)[1:])
    assert terms['mse_z'] == pytest.approx(c * c)
    assert terms['rmse_z'] == pytest.approx(c)
    assert terms['mse_dz'] == pytest.approx(0.0, abs=1e-24)
    assert M.elevation_consistency(pred, gt) == pytest.approx(5 * c * c + c)
    assert M.elevation_consistency(pred, gt, center=True) == pytest.approx(0.0, abs=1e-12)
    assert M.elevation_terms(np.full(9, c), np.zeros(9))['mse_z'] == pytest.approx(c * c)


def test_slope_error_and_sample_count():
    # pred climbs at slope a along y; gt is flat: dz/ds differs by a everywhere, and the
    # height error a*s at s = 0, 0.5, ..., 20 (41 samples, max_dist caps the 35 m paths).
    a = 0.1
    gt = straight(35.0, x=0.0)
    pred = gt.copy()
    pred[:, 2] = a * pred[:, 1]
    s, zp, zg = M.elevation_profiles(pred, gt)
    assert len(s) == 41 and s[-1] == 20.0
    terms = M.elevation_terms(zp, zg)
    expected_mse = np.mean((a * s) ** 2)
    assert terms['mse_z'] == pytest.approx(expected_mse)
    assert terms['mse_dz'] == pytest.approx(a * a)
    assert terms['s_z'] == pytest.approx(5 * expected_mse + math.sqrt(expected_mse) + 10 * a * a)


def test_s_z_identical_zero_and_undefined_when_short():
    gt = straight(20.0, z=0.3)
    gt[:, 2] += np.linspace(0, 1, 8)
    assert M.elevation_consistency(gt, gt) == 0.0
    tiny = np.array([[0.0, 0.3, 0.1]])  # 0.3 m long: only the s = 0 sample
    assert math.isnan(M.elevation_consistency(tiny, gt))
    assert math.isnan(M.elevation_terms([1.0], [0.0])['s_z'])


def test_s_z_equals_the_definition():
    rng = np.random.default_rng(4)
    for _ in range(60):
        pred, gt = random_path(rng), random_path(rng)
        for center in (False, True):
            got = M.elevation_consistency(pred, gt, center=center)
            ref = reference_sz(pred, gt, center=center)
            if math.isnan(ref):
                assert math.isnan(got)
            else:
                assert got == pytest.approx(ref, rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(paths, paths, st.floats(-math.pi, math.pi))
def test_s_z_symmetric_nonnegative_and_rotation_invariant(a, b, angle):
    value = M.elevation_consistency(a, b)
    other = M.elevation_consistency(b, a)
    if math.isnan(value):
        assert math.isnan(other)
        return
    assert value >= 0 and value == pytest.approx(other, rel=1e-9, abs=1e-12)
    rot = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                    [0, 0, 1]])
    rotated = M.elevation_consistency(a @ rot.T, b @ rot.T)
    assert rotated == pytest.approx(value, rel=1e-6, abs=1e-6)


def test_densify_grid_and_end_point():
    samples, s = M.densify([[0.0, 1.0, 0.0], [0.0, 2.1, 1.1]], step=0.25)
    assert len(s) == 9 and s[-1] == 2.0  # 2.1 m long: the end point is not on the grid
    assert samples[4] == pytest.approx([0.0, 1.0, 0.0])
    assert samples[-1] == pytest.approx([0.0, 2.0, 1.0])
    exact, s2 = M.densify([[0.0, 2.0, 0.0]], step=0.25)
    assert s2[-1] == 2.0 and len(s2) == 9


# ----------------------------------------------------------------------------- occupancy

def test_occupancy_sparse_and_dense_files(tmp_path):
    rng = np.random.default_rng(5)
    occ = random_grid(rng)
    idx = np.argwhere(occ != G.EMPTY_LABEL)
    sparse = np.concatenate([idx, occ[tuple(idx.T)][:, None]], axis=1)
    assert np.array_equal(G.occupancy_from_array(sparse), occ)
    assert np.array_equal(G.occupancy_from_array(sparse.astype(np.float32)), occ)
    np.save(tmp_path / 'dense.npy', occ)
    np.save(tmp_path / 'sparse.npy', sparse)
    np.savez(tmp_path / 'named.npz', occupancy=occ, origin=np.array(G.GRID_ORIGIN))
    np.savez_compressed(tmp_path / 'single.npz', sparse)
    for name in ('dense.npy', 'sparse.npy', 'named.npz', 'single.npz'):
        loaded = G.load_occupancy(tmp_path / name)
        assert loaded.dtype == np.uint8 and np.array_equal(loaded, occ), name
    path = random_path(rng)
    assert M.traversability_compliance(path, G.load_occupancy(tmp_path / 'sparse.npy')) == \
        M.traversability_compliance(path, occ)


def test_occupancy_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match=r'\[100, 3, 0\] is outside the grid'):
        G.occupancy_from_array(np.array([[1, 2, 3, 0], [100, 3, 0, 7]]))
    with pytest.raises(ValueError, match='shape'):
        G.occupancy_from_array(np.zeros((5, 3)))
    with pytest.raises(ValueError, match='integers'):
        G.occupancy_from_array(np.array([[1.5, 2, 3, 0]]))
    np.savez(tmp_path / 'two.npz', a=np.zeros(3), b=np.zeros(3))
    with pytest.raises(ValueError, match='two.npz'):
        G.load_occupancy(tmp_path / 'two.npz')
    (tmp_path / 'x.bin').write_bytes(b'\0')
    with pytest.raises(ValueError, match='suffix'):
        G.load_occupancy(tmp_path / 'x.bin')


# ----------------------------------------------------------------------------- dataset

def test_resample_by_index():
    pts = np.arange(30, dtype=float).reshape(10, 3)
    assert np.array_equal(M.resample_by_index(pts, 8)[:, 0], pts[[0, 1, 3, 4, 5, 6, 8, 9], 0])
    assert np.array_equal(M.resample_by_index(pts, 12), pts)
    assert np.array_equal(M.resample_by_index(pts, 2), pts[[0, 9]])
    with pytest.raises(ValueError, match='n must be'):
        M.resample_by_index(pts, 0)


def test_accumulator_counts_rates_and_parameters():
    _, gt = offsets_path()
    occ = flat_grid()
    occ[:, 40:44, 4] = WATER
    acc = M.MetricsAccumulator(keep_frames=True)
    acc.add(gt, gt, occupancy=occ, key='a')            # perfect
    far = gt.copy()
    far[-1, 0] += 3.0                                    # final waypoint 3 m off
    acc.add(far, gt, occupancy=occ, key='b')
    acc.add(None, gt, occupancy=occ, key='c')            # no parseable trajectory
    acc.add(gt[:4], gt, key='d')                         # short, no occupancy
    result = acc.result()
    assert result['num_frames'] == 4 and result['num_parsed'] == 3
    assert result['parse_failure_rate'] == 0.25
    assert result['num_failures'] == 2 and result['failure_rate'] == 0.5
    window = result['l2']['window']
    assert window['counts'] == {'1s': 3, '2s': 3, '3s': 2}
    assert window['3s'] == pytest.approx(0.0) and window['2s'] == 0.0
    assert result['l2']['point']['3s'] == pytest.approx(0.0)
    assert result['s_trav']['num_defined'] == 2
    assert result['s_trav']['num_without_occupancy'] == 1
    expected = M.traversability_compliance(gt, occ)
    assert result['s_trav']['mean'] == pytest.approx(
        (expected + M.traversability_compliance(far, occ)) / 2)
    assert result['s_z']['num_defined'] == 3
    params = result['parameters']
    assert params['failure']['threshold_m'] == 2.0 and params['s_trav']['k'] == 20
    assert params['s_z']['weights'] == [5.0, 1.0, 10.0] and params['l2']['dt'] == 0.5
    assert [f['key'] for f in acc.frames] == ['a', 'b', 'c', 'd']
    json.dumps(M.to_jsonable(result), allow_nan=False)
    empty = M.MetricsAccumulator().result()
    assert empty['num_frames'] == 0 and math.isnan(empty['failure_rate'])
    json.dumps(M.to_jsonable(empty), allow_nan=False)


def test_aggregate_matches_accumulator():
    rng = np.random.default_rng(6)
    frames = [(random_path(rng, 8), random_path(rng, 8), random_grid(rng)) for _ in range(5)]
    acc = M.MetricsAccumulator()
    for f in frames:
        acc.add(*f)
    assert json.dumps(M.to_jsonable(M.aggregate(frames))) == json.dumps(
        M.to_jsonable(acc.result()))


# ----------------------------------------------------------------------------- real data

def load_real(real_data_dir):
    path = real_data_dir / 'test_frames_claude_haiku_outputs.jsonl'
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_metrics_on_real_answers_against_real_gt(real_data_dir):
    rows = load_real(real_data_dir)
    assert len(rows) == 797
    acc = M.MetricsAccumulator()
    for row in rows:
        pred = parse_trajectory_lenient(row['output_text'])
        gt_line = np.asarray(row['gt_points'], dtype=float)
        gt = None if pred is None else M.resample_by_index(gt_line, len(pred))
        acc.add(pred, gt, gt_profile=gt_line)
        if pred is not None:
            # Every real answer must score finite S_z against its own ground truth.
            assert M.elevation_consistency(gt_line, gt_line) == 0.0
    result = acc.result()
    assert result['num_parsed'] == 797  # the paper's regex accepted 792
    assert sum(not r['valid'] for r in rows) == 5
    window = result['l2']['window']
    assert window['counts']['1s'] == 797 and window['counts']['3s'] > 500
    assert all(0.0 < window[h] < 100.0 for h in ('1s', '2s', '3s', 'avg'))
    assert 0.0 < result['failure_rate'] <= 1.0
    assert result['s_z']['num_defined'] == 797 and result['s_z']['mean'] > 0.0
    assert result['s_trav']['num_without_occupancy'] == 797


def test_metrics_cli_writes_json(real_data_dir, tmp_path, capsys):
    from offroad_vla_training.evaluation import metrics_cli

    out = tmp_path / 'metrics.json'
    assert metrics_cli.main(['--real-data', str(real_data_dir), '--out', str(out)]) == 0
    result = json.loads(out.read_text())
    assert result['num_frames'] == 797 and result['parse_failure_rate'] == 0.0
    assert result['regex_parse_failure_rate'] == pytest.approx(5 / 797)
    printed = capsys.readouterr().out
    assert 'window' in printed and 'S_z' in printed
