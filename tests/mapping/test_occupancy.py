"""OccupancyMap: OctoMap semantics, properties, agreement with octomap-python, queries, export."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import MappingError
from geoexplore.mapping import OccupancyMap
from geoexplore.mapping.occupancy import _logit
from geoexplore.mapping.octomap_bt import octree_leaf_counts, read_bt_counts
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room

RES = 0.1




def test_single_ray_semantics():
    m = OccupancyMap(RES, ((-5, -5, -5), (5, 5, 5)))
    r = m.insert_scan(np.array([[1.05, 0.05, 0.05]]), np.array([0.05, 0.05, 0.05]))
    # voxels x = 0..9 free (10 of them), end voxel 10 occupied
    assert m.count_occupied() == 1 and m.count_free() == 10
    assert r.n_occupied_hits == 1 and r.n_updated == 11 and len(r.changed_keys) == 11
    assert m.state_at([[1.05, 0.05, 0.05]])[0] == 1
    assert m.state_at([[0.55, 0.05, 0.05], [-0.05, 0.05, 0.05]]).tolist() == [0, -1]
    lo = m.log_odds_at([[1.05, 0.05, 0.05], [0.55, 0.05, 0.05], [2.0, 2.0, 2.0]])
    assert lo[0] == pytest.approx(_logit(0.7), abs=1e-3)
    assert lo[1] == pytest.approx(_logit(0.4), abs=1e-3)
    assert np.isnan(lo[2])


def test_max_range_clears_only():
    m = OccupancyMap(RES, ((-5, -5, -5), (5, 5, 5)))
    r = m.insert_scan(np.array([[3.05, 0.05, 0.05]]), np.array([0.05, 0.05, 0.05]), max_range=1.0)
    assert r.n_beyond_range == 1 and r.n_occupied_hits == 0
    assert m.count_occupied() == 0
    assert m.count_free() == 10  # up to the truncated end voxel (excluded)


def test_boundaries_at_multiples_of_resolution():
    m = OccupancyMap(RES, ((-5, -5, -5), (5, 5, 5)))
    m.insert_scan(np.array([[0.3, 0.0, 0.0]]), np.array([0.0, 0.0, 0.0]))
    # 0.3 lies on a voxel boundary: floor(0.3 / 0.1) = 3 (OctoMap multiplies by 1/res in double)
    assert m.occupied_keys().tolist() == [[int(np.floor(np.float32(0.3) * (1 / RES))), 0, 0]]
    assert np.allclose(m.occupied_centers(), [[0.35, 0.05, 0.05]])


def test_occupied_wins_within_a_scan():
    m = OccupancyMap(RES, ((-5, -5, -5), (5, 5, 5)))
    o = np.array([0.05, 0.05, 0.05])
    # the second ray passes through the first ray's end voxel
    m.insert_scan(np.array([[0.55, 0.05, 0.05], [1.05, 0.05, 0.05]]), o)
    assert m.state_at([[0.55, 0.05, 0.05]])[0] == 1
    assert m.log_odds_at([[0.55, 0.05, 0.05]])[0] == pytest.approx(_logit(0.7), abs=1e-3)


def test_nan_and_outside_points_are_dropped_and_counted():
    m = OccupancyMap(RES, ((0, 0, 0), (2, 2, 2)))
    pts = np.array([[1.0, 1.0, 1.0], [np.nan, 1, 1], [5.0, 1.05, 1.05], [1.5, 1.5, 1.5]])
    r = m.insert_scan(pts, [0.55, 1.05, 1.05])
    assert r.n_nan == 1 and r.n_outside == 1 and r.n_occupied_hits == 2
    assert m.count_occupied() == 2
    # the outside point's ray cleared free space up to the domain's edge, nothing beyond
    assert m.state_at([[1.95, 1.05, 1.05]])[0] == 0
    assert np.all(m.in_domain(m.free_keys()))
    m2 = OccupancyMap(RES, ((0, 0, 0), (2, 2, 2)))
    m2.insert_scan(pts, [0.55, 1.05, 1.05], clear_outside=False)
    assert m2.state_at([[1.95, 1.05, 1.05]])[0] == -1


def test_origin_outside_domain_rays_clipped():
    m = OccupancyMap(RES, ((0, 0, 0), (2, 2, 2)))
    m.insert_scan(np.array([[1.05, 1.05, 1.05]]), [-3.0, 1.05, 1.05])
    assert m.count_occupied() == 1 and m.count_free() == 10  # x voxels 0..9 inside Ω
    assert np.all(m.in_domain(m.free_keys()))


def test_bad_input():
    with pytest.raises(MappingError, match="resolution"):
        OccupancyMap(0.0)
    m = OccupancyMap(RES, ((0, 0, 0), (1, 1, 1)))
    with pytest.raises(MappingError, match=r"points must be \(n, 3\), got \(5, 2\)"):
        m.insert_scan(np.zeros((5, 2)), np.zeros(3))
    with pytest.raises(MappingError, match="origin"):
        m.insert_scan(np.zeros((5, 3)), [np.nan, 0, 0])
    with pytest.raises(MappingError):
        m.state_at(np.zeros((2, 4)))


def _scene(seed, n_poses=4, n_points=3000):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(6.0, 5.0, 3.0), n_boxes=5)
    poses = free_poses(room, n_poses, rng)
    scans = [depth_scan(room, T, n_points, rng, noise=0.01) for T in poses]
    return poses, scans


@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_octomap(seed):
    octomap = pytest.importorskip("octomap")
    poses, scans = _scene(seed)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    t = octomap.OcTree(RES)
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3], max_range=4.0)
        t.insertPointCloud(pts, T[:3, 3].copy(), maxrange=4.0)
    occ, free = octree_leaf_counts(t, RES)
    assert abs(m.count_occupied() - occ) <= 0.005 * occ
    assert abs(m.count_free() - free) <= 0.005 * free
    # and the voxels are the same ones, not just as many
    got = set(map(tuple, m.occupied_keys() + 2**15))
    ref = set()
    for it in t.begin_leafs():
        if t.isNodeOccupied(it):
            # expand pruned leaves into their finest voxels
            n = int(round(it.getSize() / RES))
            lo = np.floor((np.asarray(it.getCoordinate()) - it.getSize() / 2) / RES + 0.5).astype(int)
            g = np.arange(n)
            for d in np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3):
                ref.add(tuple((lo + d + 2**15).tolist()))
    assert len(got ^ ref) <= 0.005 * len(ref)


def test_bt_roundtrip_with_octomap(tmp_path):
    octomap = pytest.importorskip("octomap")
    poses, scans = _scene(3, n_poses=2)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3], max_range=4.0)
    p = tmp_path / "map.bt"
    m.write_bt(p)
    assert p.read_bytes().startswith(b"# Octomap OcTree binary file\n")
    assert read_bt_counts(p)[:2] == (m.count_occupied(), m.count_free())
    t = octomap.OcTree(RES)
    assert t.readBinary(str(p).encode())
    assert octree_leaf_counts(t, RES) == (m.count_occupied(), m.count_free())
    # and we read octomap's own file
    q = tmp_path / "octo.bt"
    t.writeBinary(str(q).encode())
    assert read_bt_counts(q)[:2] == (m.count_occupied(), m.count_free())


def test_ply_export(tmp_path):
    from geoexplore.io import read_ply

    poses, scans = _scene(4, n_poses=1, n_points=500)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    m.insert_scan(scans[0], poses[0][:3, 3])
    m.write_ply(tmp_path / "occ.ply")
    back = read_ply(tmp_path / "occ.ply")
    back = back[0] if isinstance(back, tuple) else back
    assert np.allclose(np.sort(np.asarray(back)[:, :3], axis=0), np.sort(m.occupied_centers(), axis=0), atol=1e-5)


def test_snapshot_is_immutable():
    poses, scans = _scene(5, n_poses=2, n_points=500)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    m.insert_scan(scans[0], poses[0][:3, 3])
    s = m.snapshot()
    occ, free, st0 = s.count_occupied(), s.count_free(), s.state_at(scans[1])
    m.insert_scan(scans[1], poses[1][:3, 3])
    assert (s.count_occupied(), s.count_free()) == (occ, free)
    assert np.array_equal(s.state_at(scans[1]), st0)
    assert not s._blocks.flags.writeable
    assert m.count_free() > free


def test_memory_grows_with_observed_volume_not_omega():
    small = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    huge = OccupancyMap(RES, ((-1000, -1000, -50), (1000, 1000, 100)))
    poses, scans = _scene(6, n_poses=2, n_points=2000)
    for T, pts in zip(poses, scans):
        small.insert_scan(pts, T[:3, 3])
        huge.insert_scan(pts, T[:3, 3])
    assert huge.count_free() == small.count_free()
    assert huge.nbytes < 2 * small.nbytes + 100_000


def test_distance_to_obstacle_matches_brute_force():
    poses, scans = _scene(7, n_poses=2, n_points=2000)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3])
    rng = np.random.default_rng(0)
    q = rng.uniform([0, 0, 0], [6, 5, 3], (200, 3))
    d = m.distance_to_obstacle(q, max_distance=1.0)
    c = m.occupied_centers()
    # brute force: distance from the point to each occupied voxel box
    gap = np.maximum(np.abs(q[:, None, :] - c[None]) - RES / 2, 0.0)
    ref = np.minimum(np.linalg.norm(gap, axis=2).min(axis=1), 1.0)
    assert np.allclose(d, ref, atol=1e-9)
    du = m.distance_to_obstacle(q, unknown_is_obstacle=True, max_distance=1.0)
    assert np.all(du <= d + 1e-12)
    assert np.all(du[m.state_at(q) == -1] == 0)


def test_segments_blocked():
    m = OccupancyMap(RES, ((-2, -2, -2), (2, 2, 2)))
    m.insert_scan(np.array([[1.05, 0.05, 0.05]]), [0.05, 0.05, 0.05])
    b = m.segments_blocked(np.array([[0.05, 0.05, 0.05]] * 2), np.array([[1.55, 0.05, 0.05], [0.85, 0.05, 0.05]]))
    assert b.tolist() == [True, False]


# ---------------------------------------------------------------- properties
_point = st.tuples(*[st.floats(-1.95, 1.95, allow_nan=False)] * 3)


@settings(max_examples=40, deadline=None)
@given(pts=st.lists(_point, min_size=1, max_size=30), origin=_point, repeats=st.integers(1, 6))
def test_properties(pts, origin, repeats):
    pts = np.array(pts)
    origin = np.array(origin)
    m = OccupancyMap(RES, ((-2, -2, -2), (2, 2, 2)))
    counts = []
    prev_lo = np.full(len(pts), -np.inf)
    for k in range(repeats):
        r = m.insert_scan(pts, origin)
        # end-voxel log-odds grow with every hit until they clamp
        lo_end = m.log_odds_at(pts)
        assert np.all((lo_end > prev_lo) | (lo_end >= _logit(0.971) - 1e-3))
        prev_lo = lo_end
        # every end voxel is occupied after each scan (occupied wins, hits accumulate)
        assert np.all(m.state_at(pts) == 1)
        counts.append((m.count_occupied(), m.count_free()))
        # identical scans apply identical updates: after the first, no voxel changes state
        if k > 0:
            assert counts[-1] == counts[-2] and len(r.changed_keys) == 0
    ok, fk = m.occupied_keys(), m.free_keys()
    assert len(ok) == m.count_occupied() and len(fk) == m.count_free()
    # occupied and free are disjoint
    assert not (set(map(tuple, ok)) & set(map(tuple, fk)))
    # state_at agrees with the centre lists
    assert np.all(m.state_at(m.occupied_centers()) == 1)
    assert np.all(m.state_at(m.free_centers()) == 0)
    # keys are floor(x / res): the centres sit at (k + 1/2) res
    assert np.allclose((m.free_centers() / RES - 0.5), fk)
    # log-odds stay within the clamping bounds
    _, lo = m.known_voxels()
    assert lo.min() >= _logit(0.1192) - 1e-3 and lo.max() <= _logit(0.971) + 1e-3
    # changed keys only list real state changes
    r = m.last_scan
    assert np.all(r.old_states != r.new_states)


@settings(max_examples=20, deadline=None)
@given(pts=st.lists(_point, min_size=1, max_size=20), origin=_point)
def test_counts_saturate_under_repeated_scans(pts, origin):
    pts = np.array(pts)
    m = OccupancyMap(RES, ((-2, -2, -2), (2, 2, 2)))
    counts = []
    for _ in range(12):
        m.insert_scan(pts, origin)
        counts.append((m.count_occupied(), m.count_free()))
    # after enough identical scans every voxel is clamped: nothing changes any more
    assert counts[-1] == counts[-2]
    assert len(m.last_scan.changed_keys) == 0


@pytest.mark.slow
def test_agrees_with_octomap_on_benchmark_scans():
    octomap = pytest.importorskip("octomap")
    rng = np.random.default_rng(42)
    room = random_room(rng, size=(20.0, 15.0, 4.0), n_boxes=25)
    poses = free_poses(room, 10, rng, height=(0.8, 2.5))
    m = OccupancyMap(RES, ((-0.5, -0.5, -0.5), (20.5, 15.5, 4.5)))
    t = octomap.OcTree(RES)
    for T in poses:
        pts = depth_scan(room, T, 20000, rng, noise=0.005)
        m.insert_scan(pts, T[:3, 3], max_range=10.0)
        t.insertPointCloud(pts, T[:3, 3].copy(), maxrange=10.0)
    occ, free = octree_leaf_counts(t, RES)
    assert abs(m.count_occupied() - occ) <= 0.005 * occ
    assert abs(m.count_free() - free) <= 0.005 * free
    assert m.nbytes <= 3 * t.memoryUsage()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_agrees_exactly_with_octomap_on_voxel_boundaries(seed):
    # points and origins on voxel borders, every resolution, with and without max_range: the
    # float32 ray set-up mirrors OctoMap's, so ties break alike and the counts are identical
    octomap = pytest.importorskip("octomap")
    rng = np.random.default_rng(seed)
    for res in (0.1, 0.25):
        m = OccupancyMap(res, ((-30, -30, -30), (30, 30, 30)))
        t = octomap.OcTree(res)
        for max_range in (-1.0, 3.0):
            o = np.round(rng.uniform(-2, 2, 3) / res) * res
            pts = np.round(rng.uniform(-5, 5, (400, 3)) / res) * res
            m.insert_scan(pts, o, max_range=max_range)
            t.insertPointCloud(pts, o.copy(), maxrange=max_range)
        assert (m.count_occupied(), m.count_free()) == octree_leaf_counts(t, res)


def test_dense_window_and_distance_grid():
    poses, scans = _scene(8, n_poses=1, n_points=1500)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    m.insert_scan(scans[0], poses[0][:3, 3])
    klo, st = m.dense_window((0, 0, 0), (6, 5, 3))
    K = np.stack(np.meshgrid(*[np.arange(klo[a], klo[a] + st.shape[a]) for a in range(3)], indexing="ij"), -1)
    assert np.array_equal(st.ravel(), m.state_at_keys(K.reshape(-1, 3)))
    klo, dist = m.distance_grid((0, 0, 0), (6, 5, 3))
    occ = st == 1
    assert occ.any()
    c = np.argwhere(occ)
    q = np.argwhere(~occ)[:50]
    ref = np.linalg.norm(q[:, None, :] - c[None], axis=2).min(axis=1) * RES
    assert np.allclose(dist[tuple(q.T)], ref)
    assert np.all(dist[occ] == 0)


def test_dense_window_beyond_the_domain_is_unknown():
    poses, scans = _scene(8, n_poses=1, n_points=1500)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    m.insert_scan(scans[0], poses[0][:3, 3])
    klo, st = m.dense_window((-1.55, -1.3, -1.23), (7.45, 6.7, 4.6))  # sticks out on every face
    K = np.stack(np.meshgrid(*[np.arange(klo[a], klo[a] + st.shape[a]) for a in range(3)], indexing="ij"), -1)
    assert st.dtype == np.int8
    assert np.array_equal(st.ravel(), m.state_at_keys(K.reshape(-1, 3)))
    assert (st == -1).any() and (st == 0).any() and (st == 1).any()


def _occupied_set(view):
    return {tuple(k) for k in view.occupied_keys().tolist()}


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n_scans=st.integers(1, 8))
def test_occupancy_changes_replay_to_the_occupied_set(seed, n_scans):
    """Applying occupancy_changes(since) row by row to the occupied set at ``since`` gives the set now."""
    poses, scans = _scene(seed, n_poses=n_scans, n_points=300)
    m = OccupancyMap(RES, ((-1, -1, -1), (7, 6, 4)))
    sets, snaps = [_occupied_set(m)], [m.snapshot()]
    for T, P in zip(poses, scans):
        m.insert_scan(P, T[:3, 3], max_range=4.0)
        sets.append(_occupied_set(m))
        snaps.append(m.snapshot())
    for since in range(n_scans + 1):
        keys, occ = m.occupancy_changes(since)
        s = set(sets[since])
        for k, o in zip(keys.tolist(), occ.tolist()):
            (s.add if o else s.discard)(tuple(k))
        assert s == sets[-1]
        # a snapshot's log stops at its own scan
        if since < n_scans:
            keys, occ = snaps[since + 1].occupancy_changes(since)
            s = set(sets[since])
            for k, o in zip(keys.tolist(), occ.tolist()):
                (s.add if o else s.discard)(tuple(k))
            assert s == sets[since + 1]
    assert snaps[0].occupancy_changes(n_scans) is None  # ahead of that view
    m.clear()
    assert m.occupancy_changes(0) is None  # the log does not cross a clear


def test_occupancy_log_keeps_the_last_scans_only():
    from geoexplore.mapping.occupancy import OCCUPANCY_LOG_SCANS

    m = OccupancyMap(RES, ((-1, -1, -1), (1, 1, 1)))
    m.insert_scan(np.array([[0.55, 0.05, 0.05]]), [0.05, 0.05, 0.05])
    for _ in range(OCCUPANCY_LOG_SCANS):
        m.insert_scan(np.zeros((0, 3)), [0.05, 0.05, 0.05])
    assert m.occupancy_changes(0) is None  # the first scan fell out of the log
    keys, occ = m.occupancy_changes(1)
    assert keys.shape == (0, 3) and occ.shape == (0,)
