"""The numba search kernels and the map's point table, pinned against the code they replaced.

The references below are the straightforward implementations the kernels and vectorised
updates replaced (cKDTree window search + stable sorts; dense epipolar mask + OpenCV's k=2
masked matcher; per-point loops): the new code must return exactly the same, ties included.
"""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoexplore.slam.map import Map, MapPoint, twice_median
from geoexplore.slam.matching import (
    _order_by,
    _unique_targets,
    epipolar_distance_sq,
    hamming_pairs,
    match_masked,
    rotation_consistent,
    search_by_projection,
    search_for_triangulation,
)
from geoexplore.slam.orb import OrbFeatures
from geoexplore.slam.synthetic import make_scene, observe


# --- references ------------------------------------------------------------------------------
def _ref_best_two(q, c, dist):
    order = _order_by(q, dist)
    q, c, dist = q[order], c[order], dist[order]
    fi = np.flatnonzero(np.r_[True, q[1:] != q[:-1]])
    second = np.full(len(fi), np.inf)
    nxt = fi + 1
    has2 = nxt < len(q)
    has2[has2] = q[nxt[has2]] == q[fi[has2]]
    second[has2] = dist[fi[has2] + 1]
    return q[fi], c[fi], dist[fi], second


def ref_search_by_projection(proj_uv, proj_desc, proj_level, frame_uv, frame_desc, frame_levels, radius, tree=None,
                             max_dist=100, ratio=0.9, level_window=(-1, 1), frame_taken=None, angles=None):
    n = len(proj_uv)
    e = np.zeros(0, np.intp)
    if n == 0 or len(frame_uv) == 0:
        return e, e
    tree = cKDTree(frame_uv) if tree is None else tree
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    lists = tree.query_ball_point(proj_uv, r, return_sorted=False)
    lens = np.array([len(x) for x in lists], np.intp)
    if lens.sum() == 0:
        return e, e
    q = np.repeat(np.arange(n), lens)
    c = np.fromiter(itertools.chain.from_iterable(lists), np.intp, int(lens.sum()))
    lvl, pl = frame_levels[c], np.asarray(proj_level)[q]
    ok = (lvl >= pl + level_window[0]) & (lvl <= pl + level_window[1])
    if frame_taken is not None:
        ok &= ~frame_taken[c]
    q, c = q[ok], c[ok]
    if len(q) == 0:
        return e, e
    d = hamming_pairs(proj_desc[q], frame_desc[c]).astype(np.float64)
    bq, bc, bd, sd = _ref_best_two(q, c, d)
    keep = (bd <= max_dist) & ~(bd > ratio * sd)
    bq, bc, bd = _unique_targets(bq[keep], bc[keep], bd[keep])
    if angles is not None and len(bq):
        rc = rotation_consistent(angles[0][bq], angles[1][bc])
        bq, bc = bq[rc], bc[rc]
    return bq.astype(np.intp), bc.astype(np.intp)


def ref_search_for_triangulation(f1, f2, free1, free2, F21, epipole2=None, scale_factor=1.2, max_dist=50,
                                 ratio=0.6):
    a, b = np.flatnonzero(free1), np.flatnonzero(free2)
    e = np.zeros(0, np.intp)
    if len(a) == 0 or len(b) < 2:
        return e, e
    sig2 = (scale_factor ** (2 * f2.levels[b])).astype(np.float64)
    mask = epipolar_distance_sq(F21, f1.uv_un[a], f2.uv_un[b]) < 3.84 * sig2[None, :]
    mask &= np.abs(f1.levels[a][:, None] - f2.levels[b][None, :]) <= 1
    if epipole2 is not None:
        de = ((f2.uv_un[b] - np.asarray(epipole2)[None]) ** 2).sum(1)
        mask &= (de >= 100.0 * scale_factor ** f2.levels[b])[None, :]
    i1, i2, _ = match_masked(f1.descriptors[a], f2.descriptors[b], mask, max_dist=max_dist, ratio=ratio)
    i1, i2 = a[i1], b[i2]
    if len(i1):
        rc = rotation_consistent(f1.angles[i1], f2.angles[i2])
        i1, i2 = i1[rc], i2[rc]
    return i1, i2


def _features(rng, n, size=200.0, n_words=None):
    """Random keypoints; descriptors drawn from a few prototypes with few flipped bits (many ties)."""
    protos = rng.integers(0, 256, (n_words or max(n // 4, 1), 32), dtype=np.uint8)
    desc = protos[rng.integers(0, len(protos), n)].copy()
    flips = rng.random((n, 32)) < 0.02
    desc[flips] ^= np.uint8(1) << rng.integers(0, 8, int(flips.sum())).astype(np.uint8)
    uv = np.round(rng.uniform(0, size, (n, 2)), 1)  # rounded: coincident points and exact-radius distances
    levels = rng.integers(0, 4, n).astype(np.int32)
    angles = rng.uniform(0, 360, n)
    return OrbFeatures(uv, uv.copy(), levels, angles, np.ones(n), desc, 1.2)


# --- projection search -----------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 80), m=st.integers(1, 120),
       ratio=st.sampled_from([0.6, 0.8, 0.9, 1.0]), window=st.sampled_from([(-1, 1), (-1, 0), (0, 0)]),
       scalar_radius=st.booleans(), with_taken=st.booleans(), with_angles=st.booleans())
def test_projection_search_equals_tree_reference(seed, n, m, ratio, window, scalar_radius, with_taken, with_angles):
    rng = np.random.default_rng(seed)
    fr = _features(rng, m)
    pr = _features(rng, n) if n else None
    puv = pr.uv_un + rng.normal(0, 2.0, pr.uv_un.shape) if n else np.zeros((0, 2))
    pdesc = pr.descriptors if n else np.zeros((0, 32), np.uint8)
    plev = pr.levels.astype(np.int64) if n else np.zeros(0, np.int64)
    radius = 12.0 if scalar_radius else rng.choice([2.0, 5.0, 10.5, 30.0], n)
    taken = rng.random(m) < 0.2 if with_taken else None
    angles = (pr.angles if n else np.zeros(0), fr.angles) if with_angles else None
    tree = cKDTree(fr.uv_un)
    kw = dict(max_dist=100, ratio=ratio, level_window=window, frame_taken=taken, angles=angles)
    got = search_by_projection(puv, pdesc, plev, fr.uv_un, fr.descriptors, fr.levels, radius, tree=tree, **kw)
    ref = ref_search_by_projection(puv, pdesc, plev, fr.uv_un, fr.descriptors, fr.levels, radius, tree=tree, **kw)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_projection_search_breaks_ties_like_the_tree():
    # identical descriptors at distance 0 from the query: the tree's listing order decides (ratio 1.0)
    rng = np.random.default_rng(3)
    m = 60
    uv = rng.uniform(0, 50, (m, 2))
    desc = np.repeat(rng.integers(0, 256, (1, 32), dtype=np.uint8), m, axis=0)
    lv = np.zeros(m, np.int64)
    q = rng.uniform(10, 40, (20, 2))
    qd = np.repeat(desc[:1], 20, axis=0)
    tree = cKDTree(uv)
    got = search_by_projection(q, qd, np.zeros(20, np.int64), uv, desc, lv, 8.0, tree=tree, ratio=1.0)
    ref = ref_search_by_projection(q, qd, np.zeros(20, np.int64), uv, desc, lv, 8.0, tree=tree, ratio=1.0)
    assert len(got[0]) > 0
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


# --- triangulation search --------------------------------------------------------------------
@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), n1=st.integers(0, 120), n2=st.integers(0, 120), epipole=st.booleans(),
       ratio=st.sampled_from([0.6, 0.9, 1.0]), geometry=st.sampled_from(["sideways", "general", "none"]),
       size=st.sampled_from([200.0, 640.0, 20_000.0]))
def test_triangulation_search_equals_opencv_reference(seed, n1, n2, epipole, ratio, geometry, size):
    # epipolar lines in every direction ("general") and without one (F = 0, "none"), and keypoints
    # spread far beyond an image
    rng = np.random.default_rng(seed)
    protos = rng.integers(0, 256, (8, 32), dtype=np.uint8)

    def feats(n):
        f = _features(rng, n, size=size)
        desc = protos[rng.integers(0, len(protos), n)].copy() if n else f.descriptors
        if n:
            flips = rng.random((n, 32)) < 0.03
            desc[flips] ^= np.uint8(4)
        return OrbFeatures(f.uv, f.uv_un, f.levels, f.angles, f.responses, desc, 1.2)

    f1, f2 = feats(n1), feats(n2)
    K = np.array([[200.0, 0, size / 2], [0, 200.0, size / 2], [0, 0, 1]])
    if geometry == "sideways":  # horizontal epipolar lines
        R, t = np.eye(3), np.array([0.3, 0.02 * rng.normal(), 0.0])
    else:
        R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        t = rng.normal(0, 1.0, 3)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F21 = Ki.T @ tx @ R @ Ki if geometry != "none" else np.zeros((3, 3))
    free1, free2 = rng.random(n1) < 0.8, rng.random(n2) < 0.8
    epi = rng.uniform(0, size, 2) if epipole else None
    got = search_for_triangulation(f1, f2, free1, free2, F21, epi, 1.2, ratio=ratio)
    ref = ref_search_for_triangulation(f1, f2, free1, free2, F21, epi, 1.2, ratio=ratio)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def ref_triangulation_search_dense(lines, uv2, thr2, level1, level2, epi_ok, words1, words2, max_dist, ratio):
    """The kernel's contract in plain Python: every pair tested in index order."""
    pop = np.vectorize(int.bit_count)
    bq, bc, bd = [], [], []
    for i, (la, lb, lc) in enumerate(lines.tolist()):
        den = max(la * la + lb * lb, 1e-12)
        b1 = b2 = np.inf
        best = -1
        for j in range(len(uv2)):
            if abs(int(level1[i]) - int(level2[j])) > 1 or not epi_ok[j]:
                continue
            num = la * uv2[j, 0] + lb * uv2[j, 1] + lc
            if not (num * num / den < thr2[j]):
                continue
            d = float(pop((words1[i] ^ words2[j]).astype(object)).sum())
            if d < b1:
                b2, b1, best = b1, d, j
            elif d < b2:
                b2 = d
        if best >= 0 and b1 <= max_dist and not (b1 > ratio * b2):
            bq.append(i), bc.append(best), bd.append(b1)
    keep = {}
    for t, (c, d) in enumerate(zip(bc, bd)):
        if c not in keep or d < bd[keep[c]]:
            keep[c] = t
    sel = sorted(keep.values())
    return np.array([bq[t] for t in sel], np.int64), np.array([bc[t] for t in sel], np.int64)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n1=st.integers(1, 25), n_far=st.integers(0, 60),
       direction=st.sampled_from(["any", "axis", "tiny", "none"]), ratio=st.sampled_from([0.6, 1.0]))
def test_triangulation_search_decides_the_band_edge_and_ties_as_the_dense_reference(seed, n1, n_far, direction,
                                                                                     ratio):
    # keypoints placed at the band's edge (just inside, exactly on, just outside the distance
    # threshold of their level) along each line, with descriptors from two prototypes (ties
    # everywhere), lines in any or axis directions, nearly without or without a direction
    from geoexplore.slam import _kernels

    rng = np.random.default_rng(seed)
    levels1 = rng.integers(0, 4, n1)
    lines, uv, lv2 = [], [], []
    for _ in range(n1):
        if direction == "none":
            ab = np.zeros(2)
        else:
            ang = rng.choice([0.0, np.pi / 2]) if direction == "axis" else rng.uniform(0, 2 * np.pi)
            ab = np.array([np.cos(ang), np.sin(ang)]) * (1e-7 if direction == "tiny" else rng.uniform(0.1, 3))
        p0 = rng.uniform(0, 640, 2)
        lines.append([ab[0], ab[1], -(ab @ p0)])
        if direction != "none":
            nrm = ab / np.linalg.norm(ab)
            for f in (0.0, 0.5, 0.999, 1.0, 1.001, -0.999, -1.0, -1.001):
                lvl = int(rng.integers(0, 4))
                w = np.sqrt(3.84 * 1.2 ** (2 * lvl))
                uv.append(p0 + rng.uniform(-400, 400) * np.array([-nrm[1], nrm[0]]) + f * w * nrm)
                lv2.append(lvl)
    uv.extend(rng.uniform(-50, 700, (n_far, 2)))
    lv2.extend(rng.integers(0, 4, n_far).tolist())
    uv2, lv2 = np.array(uv, np.float64).reshape(-1, 2), np.array(lv2, np.int64)
    if len(uv2) == 0:
        return
    thr2 = 3.84 * 1.2 ** (2 * lv2.astype(np.float64))
    protos = rng.integers(0, 2**63, (2, 4), dtype=np.uint64)
    words1 = protos[rng.integers(0, 2, n1)]
    words2 = protos[rng.integers(0, 2, len(uv2))]
    epi_ok = rng.random(len(uv2)) < 0.9
    args = (np.array(lines, np.float64), uv2, thr2, levels1.astype(np.int64), lv2, epi_ok, words1, words2,
            50.0, ratio)
    got = _kernels.triangulation_search(*args)
    ref = ref_triangulation_search_dense(*args)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


# --- point table and vectorised point updates ------------------------------------------------
def _ref_update_points(m: Map, ids) -> dict:
    """Per-point loops of the former Map.update_points_geometry + update_points; returns new values."""
    out = {}
    kfs = m.keyframes
    for i in ids:
        mp = m.points.get(i)
        if mp is None:
            continue
        obs = [(kfs[k], j) for k, j in mp.observations.items() if k in kfs]
        normal, dmax, dmin, desc = mp.normal, mp.max_distance, mp.min_distance, mp.descriptor
        if obs:
            dirs = np.array([mp.xyz - kf._center for kf, _ in obs])
            dirs /= np.maximum(np.sqrt((dirs * dirs).sum(1)), 1e-12)[:, None]
            acc = np.zeros(3)
            for d in dirs:
                acc += d
            normal = acc / max(float(np.sqrt((acc * acc).sum())), 1e-12)
            ref = kfs.get(mp.ref_kf)
            if ref is not None and ref.id in mp.observations:
                d = mp.xyz - ref._center
                dmax = float(np.sqrt(d @ d)) * m.scale_factor ** int(ref.features.levels[mp.observations[ref.id]])
                dmin = dmax / m.scale_factor ** (m.n_levels - 1)
            descs = np.array([kf.features.descriptors[j] for kf, j in obs])
            if len(obs) > 2:
                w = descs.view(np.uint64)
                H = np.bitwise_count(w[:, None, :] ^ w[None, :, :]).sum(-1)
                desc = descs[int(np.argmin(np.median(H, axis=1)))]
            else:
                desc = descs[0]
        out[i] = (np.array(normal, float), dmax, dmin, np.array(desc))
    return out


def _scene_map(n_views=5, seed=0):
    scene = make_scene(400, n_views, "sideways", step=0.15, seed=seed)
    m = Map()
    feats = [observe(scene, v, noise_px=0.5, seed=seed + v) for v in range(n_views)]
    kfs = [m.add_keyframe(float(v), scene.T_cam_world(v), f) for v, (f, _) in enumerate(feats)]
    pts = {}
    rng = np.random.default_rng(seed)
    for kf, (_f, idx) in zip(kfs, feats):
        for k, p in enumerate(idx.tolist()):
            if rng.random() < 0.15:
                continue  # uneven observation counts (1 .. n_views)
            if p not in pts:
                pts[p] = m.add_point(scene.points_world[p] + rng.normal(0, 0.01, 3), kf, k)
            else:
                m.add_observation(pts[p], kf, k)
    return m, kfs, pts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_update_points_equals_per_point_reference(seed):
    m, kfs, pts = _scene_map(seed=seed)
    ids = sorted(m.points)
    m.update_points(ids)
    # move points and a keyframe, drop a keyframe and re-point some references, then update again
    rng = np.random.default_rng(seed)
    for p in ids[::3]:
        m.points[p].xyz = m.points[p].xyz + rng.normal(0, 0.05, 3)
    kfs[1].T_cam_world = kfs[1].T_cam_world @ np.diag([1.0, 1.0, 1.0, 1.0])
    for p in ids[::7]:
        m.points[p].ref_kf = 99  # unknown reference: the range is left as it was
    m.erase_keyframe(kfs[3])
    ids = sorted(m.points)
    expect = _ref_update_points(m, ids)
    m.update_points(ids)
    for i in ids:
        mp = m.points[i]
        n_ref, dmax_ref, dmin_ref, d_ref = expect[i]
        assert np.array_equal(mp.normal, n_ref)
        # the former code took |d| by np.dot, which uses FMA on some hosts (AVX-512 EPYC): 1 ulp apart there
        assert math.isclose(mp.max_distance, dmax_ref, rel_tol=1e-15, abs_tol=0.0)
        assert math.isclose(mp.min_distance, dmin_ref, rel_tol=1e-15, abs_tol=0.0)
        assert np.array_equal(mp.descriptor, d_ref)
    # and the table the tracking reads agrees with the objects
    got = m.gather(ids, "xyz", "descriptor", "normal", "max_distance", "min_distance")
    assert np.array_equal(got[0], np.array([m.points[i].xyz for i in ids]))
    assert np.array_equal(got[1], np.array([m.points[i].descriptor for i in ids]))
    assert np.array_equal(got[2], np.array([m.points[i].normal for i in ids]))
    assert np.array_equal(got[3], np.array([m.points[i].max_distance for i in ids]))
    assert np.array_equal(got[4], np.array([m.points[i].min_distance for i in ids]))


@settings(max_examples=30, deadline=None)
@given(ops=st.lists(st.tuples(st.sampled_from(["xyz", "descriptor", "normal", "max_distance", "min_distance",
                                               "gather", "add", "erase", "move", "triangulate"]),
                              st.integers(0, 10_000)), min_size=1, max_size=40))
def test_point_table_never_disagrees_with_the_objects(ops):
    m, kfs, pts = _scene_map(3, seed=1)
    rng = np.random.default_rng(len(ops))
    for op, k in ops:
        ids = sorted(m.points)
        p = m.points[ids[k % len(ids)]]
        if op == "xyz":
            p.xyz = rng.normal(size=3)
        elif op == "descriptor":
            p.descriptor = rng.integers(0, 256, 32, dtype=np.uint8)
        elif op == "normal":
            p.normal = rng.normal(size=3)
        elif op in ("max_distance", "min_distance"):
            setattr(p, op, float(rng.uniform(0.1, 9)))
        elif op == "add":
            free = np.flatnonzero(kfs[0].point_ids < 0)
            if len(free):
                m.add_point(rng.normal(size=3), kfs[0], int(free[k % len(free)]))
        elif op == "erase":
            m.erase_point(p)
        elif op == "move":  # a bundle adjustment's write-back, with an id that is gone
            some = ids[k % len(ids):][:5] + [10**6]
            m.set_positions(some, rng.normal(size=(len(some), 3)))
        elif op == "triangulate":
            a = np.flatnonzero(kfs[0].point_ids < 0)[:3]
            b = np.flatnonzero(kfs[1].point_ids < 0)[: len(a)]
            m.add_points(rng.normal(size=(len(b), 3)), kfs[0], a[: len(b)], kfs[1], b)
        else:
            m.gather(ids[: k % len(ids) + 1], "xyz")
    ids = sorted(m.points)
    for name in ("xyz", "descriptor", "normal", "max_distance", "min_distance"):
        (got,) = m.gather(ids, name)
        assert np.array_equal(got, np.array([getattr(m.points[i], name) for i in ids])), name


def test_points_inserted_by_hand_are_read_from_the_objects():
    # map_io fills Map.points directly: the table must still serve the objects' values
    m = Map()
    mp = MapPoint(5, [1.0, 2.0, 3.0], np.arange(32, dtype=np.uint8), 0)
    mp.max_distance = 4.0
    m.points[5] = mp
    xyz, dmax = m.gather([5], "xyz", "max_distance")
    assert xyz.tolist() == [[1.0, 2.0, 3.0]] and dmax.tolist() == [4.0]
    mp.xyz = np.array([0.0, 0.0, 1.0])
    assert m.gather([5], "xyz")[0].tolist() == [[0.0, 0.0, 1.0]]


def test_add_points_equals_point_by_point():
    # the triangulation's bulk creation against add_point + add_observation, attribute by attribute
    maps = [_scene_map(3, seed=4) for _ in range(2)]
    rng = np.random.default_rng(4)
    a = np.flatnonzero(maps[0][1][0].point_ids < 0)[:40]
    b = rng.permutation(np.flatnonzero(maps[0][1][2].point_ids < 0))[: len(a)]
    X = rng.normal(size=(len(a), 3))
    (m0, k0, _), (m1, k1, _) = maps
    made = []
    for x, i, j in zip(X, a.tolist(), b.tolist()):
        mp = m0.add_point(x, k0[0], i)
        m0.add_observation(mp, k0[2], j)
        made.append(mp.id)
    ids = m1.add_points(X, k1[0], a, k1[2], b)
    assert ids == made and m0._next_pt == m1._next_pt
    for kf0, kf1 in zip(k0, k1):
        assert np.array_equal(kf0.point_ids, kf1.point_ids)
    for i in ids:
        p0, p1 = m0.points[i], m1.points[i]
        assert list(p0.observations.items()) == list(p1.observations.items())
        for name in ("xyz", "descriptor", "normal", "min_distance", "max_distance", "visible", "found", "first_kf",
                     "ref_kf", "bad"):
            assert np.array_equal(getattr(p0, name), getattr(p1, name)), name
    assert m1.add_points(np.zeros((0, 3)), k1[0], [], k1[2], []) == []
    with pytest.raises(ValueError, match="already has a map point"):
        m1.add_points(X[:1], k1[0], a[:1], k1[2], b[:1])


def test_set_positions_equals_assigning_each():
    (m0, _, _), (m1, _, _) = _scene_map(3, seed=5), _scene_map(3, seed=5)
    ids = sorted(m0.points)
    m0.gather(ids, "xyz")
    m1.gather(ids, "xyz")  # rows read before the move, as tracking has
    some = ids[::4] + [10**6]
    X = np.random.default_rng(5).normal(size=(len(some), 3))
    for p, x in zip(some, X):
        if p in m0.points:
            m0.points[p].xyz = np.array(x)
    m1.set_positions(some, X)
    X[:] = 0.0  # the map owns what it stored
    assert np.array_equal(m0.gather(ids, "xyz")[0], m1.gather(ids, "xyz")[0])
    assert np.array_equal(np.array([m0.points[i].xyz for i in ids]), np.array([m1.points[i].xyz for i in ids]))


def _ref_redundancy(m: Map, kf) -> tuple:
    """The former per-point loop of LocalMapper.cull_keyframes."""
    n_pts = n_red = 0
    for idx, pid in enumerate(kf.point_ids.tolist()):
        mp = m.points.get(pid) if pid >= 0 else None
        if mp is None:
            continue
        n_pts += 1
        if len(mp.observations) > 3:
            lvl = int(kf.features.levels[idx]) + 1
            n_obs = sum(1 for k, j in mp.observations.items()
                        if k != kf.id and k in m.keyframes and int(m.keyframes[k].features.levels[j]) <= lvl)
            n_red += n_obs >= 3
    return n_pts, n_red


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000), n_views=st.integers(5, 8), drop=st.integers(0, 7))
def test_keyframe_redundancy_equals_per_point_reference(seed, n_views, drop):
    import dataclasses

    from geoexplore.slam.local_mapping import LocalMapper

    m, kfs, _ = _scene_map(n_views, seed=seed)
    rng = np.random.default_rng(seed)
    for kf in kfs:  # scattered levels, so the scale condition decides both ways
        kf.features = dataclasses.replace(kf.features, levels=rng.integers(0, 8, len(kf.features)).astype(np.int32))
    if drop < n_views:
        m.erase_keyframe(kfs[drop])
    mapper = LocalMapper(m, np.eye(3))
    for kf in m.keyframes.values():
        assert mapper.redundancy(kf) == _ref_redundancy(m, kf)


def _ref_descend(voc, desc, fv_depth):
    """The former level-by-level numpy descent of Vocabulary._descend."""
    d64 = desc.view(np.uint64)
    cur = np.zeros(len(desc), np.int64)
    at_depth = np.zeros(len(desc), np.int64)
    node64 = voc.node_desc.view(np.uint64)
    for depth in range(1, voc.levels + 1):
        ch = voc.node_children[cur]
        has = ch[:, 0] >= 0
        if not has.any():
            break
        rows = np.flatnonzero(has)
        c = ch[rows]
        dist = np.bitwise_count(d64[rows, None, :] ^ node64[np.maximum(c, 0)]).sum(-1, dtype=np.int32)
        dist[c < 0] = 1 << 20
        cur[rows] = c[np.arange(len(rows)), np.argmin(dist, axis=1)]
        if depth == fv_depth:
            at_depth = cur.copy()
    if fv_depth > voc.levels or fv_depth <= 0:
        at_depth = cur.copy()
    shallow = voc.node_depth[cur] < fv_depth
    at_depth[shallow] = cur[shallow]
    return cur, at_depth


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(2, 6), levels=st.integers(1, 4), n=st.integers(1, 300))
def test_bow_descent_equals_numpy_reference(seed, k, levels, n):
    from geoexplore.slam.bow import Vocabulary

    rng = np.random.default_rng(seed)
    # few distinct training descriptors: unbalanced trees, leaves at several depths, ties
    base = rng.integers(0, 256, (max(k, 12), 32), dtype=np.uint8)
    train = [base[rng.integers(0, len(base), 40)] for _ in range(3)]
    voc = Vocabulary.train(train, k=k, levels=levels, rng=seed)
    desc = np.concatenate([base[rng.integers(0, len(base), n // 2)],
                           rng.integers(0, 256, (n - n // 2, 32), dtype=np.uint8)])
    for fv in range(0, levels + 2):
        for got, want in zip(voc._descend(desc, fv), _ref_descend(voc, desc, fv)):
            assert np.array_equal(got, want)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), rows=st.integers(1, 6), k=st.integers(1, 40), integer=st.booleans(),
       ties=st.booleans())
def test_twice_median_is_twice_numpys_median_exactly(seed, rows, k, integer, ties):
    rng = np.random.default_rng(seed)
    if integer:  # Hamming distances, as the distinctive descriptor's medians see them
        a = rng.integers(0, 4 if ties else 257, size=(rows, k, k)).astype(np.uint64)
    else:  # depths, as the triangulation's baseline check sees them
        a = rng.choice([1.5, 2.25, 3.0], size=(rows, k)) if ties else rng.exponential(3.0, size=(rows, k))
    got = twice_median(a)
    ref = np.median(a, axis=-1)
    assert np.array_equal(got / 2, ref)  # bit for bit, both parities
    if integer:
        assert got.dtype.kind == "u" and np.array_equal(np.argmin(got, axis=1), np.argmin(ref, axis=1))
