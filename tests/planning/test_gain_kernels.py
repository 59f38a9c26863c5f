"""The compiled kernels behind the ``gain`` policy's replan equal the code they replaced.

Each fast path (numba tour moves, the free-voxel bit set with its backward "blocked" proof,
the filtered neighbour search) must give exactly the answer of the straightforward version:
the policy's decisions, and so a seeded exploration, stay bit for bit the same.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.geometry import ARDRONE_FRONT
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping import frontier_kernels as fk
from geoexplore.mapping import raycast as rc
from geoexplore.mapping.frontiers import FrontierTracker
from geoexplore.planning.policies import GainPlanner, PolicyConfig
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
from geoexplore.planning.snapshot import PlannerSnapshot
from geoexplore.planning.tour import solve_open_tour, tour_costs

# ---------------------------------------------------------------- reference tour (the numpy version it replaced)


def _ref_held_karp(D):
    n = D.shape[0] - 1
    full = 1 << n
    dp = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, dtype=np.int64)
    for j in range(n):
        dp[1 << j, j] = D[0, j + 1]
    C = D[1:, 1:]
    for mask in range(1, full):
        if mask & (mask - 1) == 0:
            continue
        for j in range(n):
            if not mask & (1 << j):
                continue
            cand = dp[mask ^ (1 << j)] + C[:, j]
            i = int(np.argmin(cand))
            dp[mask, j], parent[mask, j] = cand[i], i
    last, order, mask = int(np.argmin(dp[full - 1])), [], full - 1
    while last >= 0:
        order.append(last)
        nxt = int(parent[mask, last])
        mask ^= 1 << last
        last = nxt
    return np.array(order[::-1], dtype=np.int64)


def _ref_nearest(D):
    n = D.shape[0] - 1
    left = np.ones(n + 1, dtype=bool)
    left[0] = False
    cur, out = 0, []
    for _ in range(n):
        cur = int(np.argmin(np.where(left, D[cur], np.inf)))
        left[cur] = False
        out.append(cur)
    return np.array(out, dtype=np.int64)


def _ref_improve(D, nodes, max_passes=50):
    t = np.concatenate([[0], nodes])
    m, eps = len(t), 1e-9
    for _ in range(max_passes):
        improved = False
        fwd, bwd = D[t[:-1], t[1:]], D[t[1:], t[:-1]]
        cf, cb = np.concatenate([[0.0], np.cumsum(fwd)]), np.concatenate([[0.0], np.cumsum(bwd)])
        best = (eps, None)
        for i in range(1, m - 1):
            k = np.arange(i + 1, m)
            a = t[i - 1]
            old = D[a, t[i]] + (cf[k] - cf[i])
            new = D[a, t[k]] + (cb[k] - cb[i])
            has_next = k < m - 1
            nxt = t[np.minimum(k + 1, m - 1)]
            gain = (old + np.where(has_next, D[t[k], nxt], 0.0)) - (new + np.where(has_next, D[t[i], nxt], 0.0))
            j = int(np.argmax(gain))
            if gain[j] > best[0]:
                best = (float(gain[j]), (i, int(k[j])))
        if best[1] is not None:
            i, k = best[1]
            t[i:k + 1] = t[i:k + 1][::-1]
            improved = True
        for L in (1, 2, 3):
            if L >= m - 1:
                break
            done = False
            for i in range(1, m - L + 1):
                run = t[i:i + L]
                prev, after = t[i - 1], (t[i + L] if i + L < m else None)
                removed = D[prev, run[0]] + (D[run[-1], after] - D[prev, after] if after is not None else 0.0)
                rest = np.concatenate([t[:i], t[i + L:]])
                b = np.concatenate([rest[1:], [-1]])
                ins = D[rest, run[0]] + np.where(b >= 0, D[run[-1], np.maximum(b, 0)] - D[rest, np.maximum(b, 0)],
                                                 0.0)
                ins[i - 1] = np.inf
                q = int(np.argmin(ins))
                if removed - ins[q] > eps:
                    t = np.concatenate([rest[:q + 1], run, rest[q + 1:]])
                    improved = done = True
                    break
            if done:
                break
        if not improved:
            break
    return t[1:]


def _ref_solve(D, exact_max=8):
    n = D.shape[0] - 1
    if n <= 1:
        return np.arange(n, dtype=np.int64)
    if n <= exact_max:
        return _ref_held_karp(D)
    return _ref_improve(D, _ref_nearest(D)) - 1


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 45), heading=st.booleans(), grid=st.booleans(),
       exact_max=st.sampled_from([0, 8]))
def test_compiled_tour_equals_the_numpy_tour(seed, n, heading, grid, exact_max):
    """Same order on random instances, and on grid ones full of equal costs (the tie rules)."""
    rng = np.random.default_rng(seed)
    P = rng.uniform(0.0, 12.0, (n, 3))
    Y = rng.uniform(-np.pi, np.pi, n)
    if grid:
        P, Y = np.round(P), np.round(Y)
    D = tour_costs(rng.uniform(0.0, 12.0, 3), 0.4, P, Y, 1.5, 1.0, 0.3 * grid, heading)
    np.testing.assert_array_equal(solve_open_tour(D, exact_max), _ref_solve(D, exact_max))


# ---------------------------------------------------------------- visible gains on a real map


@pytest.fixture(scope="module")
def scene():
    """A partly scanned room: its map, frontiers and the gain policy's candidate viewpoints."""
    m = scanned_map(room_boxes(), [(1.5, 1.5, 1.0), (6.5, 6.5, 2.0), (2.5, 5.0, 1.5)], n_rays=4000)
    ft = FrontierTracker()
    ft.update(m)
    T = np.eye(4)
    T[:3, 3] = (1.5, 1.5, 1.0)
    snap = PlannerSnapshot(0.0, T, m.snapshot(), ROOM, frontiers=ft.frontiers)
    return snap


def _walk_args(view):
    k0, k1, k2 = (int(v) for v in view._kmin)
    R = view._kmax - view._kmin
    return k0, k1, k2, int(R[0]), int(R[1]), int(R[2])


def test_free_bits_hold_exactly_the_free_voxels(scene):
    view = scene.map
    bits = rc.free_bits(view._bkeys, view._nblk, view._blocks, view._kmin, view._kmax, view._nb)
    shape = view._kmax - view._kmin + 1
    lin = np.arange(int(np.prod(shape)))
    on = ((bits[lin >> 3] >> (lin & 7)) & 1).astype(bool)
    rx, ry, rz = lin % shape[0], (lin // shape[0]) % shape[1], lin // (shape[0] * shape[1])
    keys = np.stack([rx, ry, rz], axis=1) + view._kmin
    np.testing.assert_array_equal(on, view.state_at_keys(keys) == 0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), snap_to_grid=st.booleans())
def test_bit_set_walk_and_blocked_proof_agree_with_the_hash_walk(scene, seed, snap_to_grid):
    """Rays between random points, and between voxel centres and corners (exact ties in the walk)."""
    view = scene.map
    res = float(view.resolution)
    bits = rc.free_bits(view._bkeys, view._nblk, view._blocks, view._kmin, view._kmax, view._nb)
    rng = np.random.default_rng(seed)
    O = rng.uniform((0.05, 0.05, 0.05), (7.95, 7.95, 3.95), (300, 3))
    Tg = rng.uniform((0.05, 0.05, 0.05), (7.95, 7.95, 3.95), (300, 3))
    if snap_to_grid:  # centres and corners: rays along axes and diagonals through voxel edges
        O = (np.floor(O / res) + rng.choice([0.0, 0.5], (300, 3))) * res
        Tg = (np.floor(Tg / res) + 0.5) * res
    k0, k1, k2, R0, R1, R2 = _walk_args(view)
    nb = view._nb
    hmask = view._tkeys.shape[0] - 1
    for o, t in zip(O, Tg):
        free = rc.line_of_sight_free(o[0], o[1], o[2], t[0], t[1], t[2], res, 1.0 / res, k0, k1, k2, R0, R1, R2,
                                     int(nb[0]), int(nb[1]), hmask, view._tkeys, view._tvals, view._blocks)
        assert rc.line_of_sight_bits(o[0], o[1], o[2], t[0], t[1], t[2], res, 1.0 / res, k0, k1, k2, R0, R1, R2,
                                     bits) == free
        if free:  # the proof may only ever claim lines the walk finds blocked
            assert not rc._blocked_near_target(o[0], o[1], o[2], t[0], t[1], t[2], res, 1.0 / res, k0, k1, k2, R0,
                                               R1, R2, bits, 1000)


def _pitched(R_bc, deg):
    """The camera mount turned about the camera's x axis (so the wedge cull must stay off)."""
    a = np.radians(deg)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    return np.ascontiguousarray(R_bc @ Rx)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), cell=st.floats(0.05, 6.0), max_range=st.floats(0.5, 9.0),
       pitch=st.sampled_from([0.0, 0.0, 20.0, -35.0]), grid_targets=st.booleans())
def test_view_gains_cells_equal_view_gains(scene, seed, cell, max_range, pitch, grid_targets):
    """Every frontier viewpoint of the scene and the same at random yaws, against targets near the
    frontiers (or on voxel corners, where the column culls meet exact ties), any column size."""
    from geoexplore.mapping.gain_cells import bin_targets_xy, view_gains_cells
    from geoexplore.planning.policies import FrontierPlanner

    view = scene.map
    res = float(view.resolution)
    cands = FrontierPlanner.candidates(GainPlanner(PolicyConfig()), scene)
    rng = np.random.default_rng(seed)
    pos = np.ascontiguousarray(np.vstack([cands.position, cands.position]))
    yaw = np.concatenate([cands.yaw, rng.uniform(-np.pi, np.pi, len(cands))])
    fr = np.concatenate([np.asarray(f.keys) for f in scene.frontiers])
    targets = (fr[rng.choice(len(fr), 1500)] + 0.5) * res
    targets = np.floor(targets / cell) * cell if grid_targets else targets + rng.normal(0, 0.03, targets.shape)
    targets = np.ascontiguousarray(targets)
    n = len(pos)
    cam = ARDRONE_FRONT
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], dtype=np.float64)
    R_bc, t_bc = _pitched(T_BODY_CAM[:3, :3], pitch), np.ascontiguousarray(T_BODY_CAM[:3, 3])
    ref = rc.view_gains(pos, yaw, np.zeros(n, np.int64), np.full(n, len(targets), np.int64), targets, R_bc, t_bc,
                        intr, max_range, res, 1.0 / res, view._kmin, view._kmax, view._nb, view._tkeys, view._tvals,
                        view._blocks)
    bits = rc.free_bits(view._bkeys, view._nblk, view._blocks, view._kmin, view._kmax, view._nb)
    fast = view_gains_cells(pos, yaw, *bin_targets_xy(targets, cell), cell, R_bc, t_bc, intr, max_range, res,
                            1.0 / res, view._kmin, view._kmax, bits)
    np.testing.assert_array_equal(fast, ref)


def test_view_gains_cells_see_something_in_the_scene(scene):
    """The equality above is not between two zero vectors: the scene's viewpoints see targets."""
    g = GainPlanner(PolicyConfig())
    from geoexplore.planning.policies import FrontierPlanner

    gains = g.visible_gains(scene, FrontierPlanner.candidates(g, scene))
    assert (gains > 0).mean() > 0.5


def test_bin_targets_xy_keeps_every_target_in_its_column():
    from geoexplore.mapping.gain_cells import bin_targets_xy

    rng = np.random.default_rng(1)
    P = rng.uniform((-3.0, 2.0, 0.0), (5.0, 4.5, 3.0), (500, 3))
    S, start, origin, shape = bin_targets_xy(P, 0.7)
    assert start[0] == 0 and start[-1] == len(P) and np.all(np.diff(start) >= 0)
    np.testing.assert_array_equal(np.sort(S.view("f8,f8,f8"), axis=0), np.sort(P.view("f8,f8,f8"), axis=0))
    for c in range(int(shape[0] * shape[1])):
        ix, iy = c % shape[0], c // shape[0]
        lo = origin + np.array([ix, iy]) * 0.7 - 1e-9
        pts = S[start[c]:start[c + 1], :2]
        assert np.all(pts >= lo) and np.all(pts <= lo + 0.7 + 2e-9)
    with pytest.raises(ValueError, match="bin_targets_xy"):
        bin_targets_xy(np.zeros((0, 3)), 1.0)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), size=st.tuples(st.integers(3, 29), st.integers(3, 29), st.integers(3, 19)))
def test_free_bits_on_domains_that_are_not_whole_blocks(seed, size):
    """Domains of any voxel count (the bit set is built one 8-voxel block row at a time)."""
    from geoexplore.mapping.occupancy import OccupancyMap

    res = 0.1
    hi = np.array(size, float) * res
    m = OccupancyMap(res, ((0.0, 0.0, 0.0), tuple(hi)))
    rng = np.random.default_rng(seed)
    for _ in range(3):
        o = rng.uniform(0.05, hi - 0.05)
        m.insert_scan(rng.uniform(0.0, hi, (200, 3)), o, max_range=float(rng.uniform(0.3, 3.0)))
    bits = rc.free_bits(m._bkeys, m._nblk, m._blocks, m._kmin, m._kmax, m._nb)
    shape = m._kmax - m._kmin + 1
    assert bits.shape[0] == (int(np.prod(shape)) + 7) >> 3
    lin = np.arange(int(np.prod(shape)))
    on = ((bits[lin >> 3] >> (lin & 7)) & 1).astype(bool)
    keys = np.stack([lin % shape[0], (lin // shape[0]) % shape[1], lin // (shape[0] * shape[1])], axis=1) + m._kmin
    np.testing.assert_array_equal(on, m.state_at_keys(keys) == 0)
    assert on.sum() == m.count_free()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dedupe=st.booleans())
def test_unknown_face_neighbours_equal_the_numpy_search(scene, seed, dedupe):
    """Distinct unknown 6-neighbours strictly inside Ω, in key order, as the numpy version found them."""
    view = scene.map
    res = float(view.resolution)
    rng = np.random.default_rng(seed)
    fr = np.concatenate([np.asarray(f.keys) for f in scene.frontiers])
    K = np.ascontiguousarray(fr[rng.choice(len(fr), min(len(fr), 1500), replace=False)])
    lo, hi = np.asarray(ROOM.lo, float), np.asarray(ROOM.hi, float)
    faces = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    nb = np.unique((K[:, None, :] + faces[None]).reshape(-1, 3), axis=0)
    P = (nb + 0.5) * res
    nb = nb[np.all((P > lo) & (P < hi), axis=1)]
    ref = nb[view.state_at_keys(nb) == -1]
    shape = view._kmax - view._kmin + 1
    seen = np.zeros((int(np.prod(shape)) + 7) >> 3 if dedupe else 0, np.uint8)
    code = fk.unknown_face_neighbours(K, lo, hi, res, view._kmin, view._kmax, view._nb, view._tkeys, view._tvals,
                                      view._blocks, seen)
    code = np.sort(code) if dedupe else np.unique(code)
    nyz = int(shape[1] * shape[2])
    got = np.stack([code // nyz, (code // int(shape[2])) % int(shape[1]), code % int(shape[2])], axis=1) + view._kmin
    assert len(ref) > 0
    np.testing.assert_array_equal(got, ref)
