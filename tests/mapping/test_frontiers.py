"""Frontiers: invariants, incremental == full recomputation, viewpoints."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.geometry import ARDRONE_FRONT
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap, ViewpointConfig, frontier_keys_full
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room

RES = 0.1
N6 = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


def _room_map(seed, n_scans, n_points=1500, bounds=((-0.2, -0.2, -0.2), (4.2, 4.2, 2.7))):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(4.0, 4.0, 2.5), n_boxes=3)
    poses = free_poses(room, n_scans, rng, margin=0.3)
    scans = [depth_scan(room, T, n_points, rng) for T in poses]
    return OccupancyMap(RES, bounds), poses, scans


def _partition(tracker):
    return sorted(tuple(c.tolist()) for c in tracker.components())


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), n_scans=st.integers(2, 5), max_range=st.sampled_from([-1.0, 2.5]))
def test_incremental_equals_full_recomputation(seed, n_scans, max_range):
    m, poses, scans = _room_map(seed, n_scans)
    ft = FrontierTracker(FrontierConfig(min_cluster_size=4, compute_viewpoints=False))
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3], max_range=max_range)
        ft.update(m)
        full = FrontierTracker(FrontierConfig(min_cluster_size=4, compute_viewpoints=False))
        full.recompute(m)
        assert _partition(ft) == _partition(full)
        got = sorted(tuple(f.keys.ravel().tolist()) for f in ft.frontiers)
        ref = sorted(tuple(f.keys.ravel().tolist()) for f in full.frontiers)
        assert got == ref
    # frontier invariants: free, inside Ω, an unknown 6-neighbour inside Ω
    keys = ft.frontier_keys()
    assert len(keys) == len(frontier_keys_full(m))
    assert np.all(m.state_at_keys(keys) == 0)
    assert np.all(m.in_domain(keys))
    nk = (keys[:, None, :] + N6[None]).reshape(-1, 3)
    unk = ((m.state_at_keys(nk) == -1) & m.in_domain(nk)).reshape(-1, 6)
    assert np.all(unk.any(axis=1))
    for f in ft.frontiers:
        assert f.size >= 4
        assert np.allclose(f.centroid, f.voxels.mean(axis=0))
        # no cluster spans more than a cell (max_cluster_extent, 2.5 m by default)
        assert np.ptp(f.voxels, axis=0).max() < 2.5


def test_unchanged_clusters_keep_their_ids():
    m, poses, scans = _room_map(3, 3)
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3])
        ft.update(m)
    before = {f.id: f.keys.tobytes() for f in ft.frontiers}
    # a scan that changes nothing far away: the same scan again from the same pose, clamped region aside
    T = poses[-1]
    m.insert_scan(scans[-1][:10], T[:3, 3])
    upd = ft.update(m)
    after = {f.id: f.keys.tobytes() for f in ft.frontiers}
    kept = set(before) & set(after)
    assert all(before[i] == after[i] for i in kept)
    assert set(upd.removed) == set(before) - set(after)


def test_nothing_outside_omega_is_a_frontier():
    # Ω is the room's interior: once the walls are seen, no frontier hugs Ω's faces
    m = OccupancyMap(RES, ((0, 0, 0), (2, 2, 2)))
    rng = np.random.default_rng(0)
    o = np.array([1.0, 1.0, 1.0])
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = o + d * 5.0  # every ray leaves Ω: free space up to the faces, no end point inside
    m.insert_scan(pts, o)
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    ft.update(m)
    keys = ft.frontier_keys()
    assert np.all(m.in_domain(keys))
    # frontier voxels only where rays left unknown gaps inside Ω, never because of the outside
    nk = (keys[:, None, :] + N6[None]).reshape(-1, 3)
    unk = ((m.state_at_keys(nk) == -1) & m.in_domain(nk)).reshape(-1, 6)
    assert np.all(unk.any(axis=1))


def test_viewpoints_are_safe_face_the_cluster_and_see_unknown():
    m, poses, scans = _room_map(11, 2, n_points=4000)
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3], max_range=3.0)
    cfg = ViewpointConfig(clearance=0.3)
    ft = FrontierTracker(FrontierConfig(min_cluster_size=8), cfg, camera=ARDRONE_FRONT, T_body_cam=T_BODY_CAM)
    ft.update(m)
    fr = ft.frontiers
    assert fr
    n_with = 0
    for f in fr:
        if not f.viewpoints:
            continue
        n_with += 1
        gains = [v.gain for v in f.viewpoints]
        assert gains == sorted(gains, reverse=True) and min(gains) >= 1
        P = np.array([v.position for v in f.viewpoints])
        assert np.all(m.state_at(P) == 0)
        assert np.all(m.distance_to_obstacle(P, unknown_is_obstacle=True, max_distance=1.0) >= 0.3)
        for v in f.viewpoints:
            to_c = f.centroid[:2] - v.position[:2]
            assert abs(np.angle(np.exp(1j * (np.arctan2(to_c[1], to_c[0]) - v.yaw)))) < 1e-9
    assert n_with >= 1


def test_viewpoint_gain_counts_visible_unknown():
    # a free corridor along +x ending in unknown: a viewpoint looking +x sees it, one looking away does not
    from geoexplore.mapping.raycast import view_gains
    from geoexplore.mapping.viewpoints import cluster_unknown_neighbours

    m = OccupancyMap(RES, ((-3, -3, -3), (3, 3, 3)))
    o = np.array([-2.0, 0.05, 0.05])
    ys, zs = np.meshgrid(np.linspace(-0.5, 0.5, 30), np.linspace(-0.5, 0.5, 30))
    ends = np.stack([np.full(ys.size, 1.0), ys.ravel(), zs.ravel()], 1)
    m.insert_scan(ends, o, max_range=2.5)  # free up to x = 0.5, unknown beyond
    ft = FrontierTracker(FrontierConfig(min_cluster_size=8, compute_viewpoints=False))
    ft.update(m)
    f = max(ft.frontiers, key=lambda f: f.size)
    targets = m.centers_of(cluster_unknown_neighbours(m, f.keys))
    # the corridor's far end (its sides are unknown too, seen edge-on through unknown)
    targets = targets[(targets[:, 0] > 0.4) & (np.abs(targets[:, 1]) < 0.3) & (np.abs(targets[:, 2]) < 0.3)]
    assert len(targets) > 10
    intr = np.array([ARDRONE_FRONT.fx, ARDRONE_FRONT.fy, ARDRONE_FRONT.cx, ARDRONE_FRONT.cy, 640, 360], float)
    cand = np.array([[-1.0, 0.05, 0.05], [-1.0, 0.05, 0.05]])
    g = view_gains(cand, np.array([0.0, np.pi]), np.zeros(2, np.int64), np.full(2, len(targets), np.int64),
                   np.ascontiguousarray(targets), T_BODY_CAM[:3, :3].copy(),
                   T_BODY_CAM[:3, 3].copy(), intr, 5.0, RES, 1 / RES, m._kmin, m._kmax, m._nb, m._tkeys, m._tvals,
                   m._blocks)
    assert g[0] > 0.5 * len(targets) and g[1] == 0


def test_missed_scans_and_clear_trigger_recompute():
    m, poses, scans = _room_map(21, 3)
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    m.insert_scan(scans[0], poses[0][:3, 3])
    assert ft.update(m).full  # first contact
    m.insert_scan(scans[1], poses[1][:3, 3])
    m.insert_scan(scans[2], poses[2][:3, 3])
    upd = ft.update(m)  # two scans since the last update: recomputed
    assert upd.full and len(ft.frontier_keys()) == len(frontier_keys_full(m))
    assert not ft.update(m).added  # nothing new
    m.clear()
    assert ft.update(m).full and len(ft.frontier_keys()) == 0 and ft.frontiers == ()


def test_tracker_accepts_snapshots():
    m, poses, scans = _room_map(22, 2)
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    for T, pts in zip(poses, scans):
        m.insert_scan(pts, T[:3, 3])
        ft.update(m.snapshot())
    full = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    full.recompute(m)
    assert _partition(ft) == _partition(full)


def test_refresh_viewpoints_keeps_them_safe():
    m, poses, scans = _room_map(31, 3, n_points=3000)
    cfg = ViewpointConfig(clearance=0.3)
    ft = FrontierTracker(FrontierConfig(), cfg)
    m.insert_scan(scans[0], poses[0][:3, 3], max_range=3.0)
    ft.update(m)
    assert ft.frontiers
    for T, pts in zip(poses[1:], scans[1:]):
        m.insert_scan(pts, T[:3, 3], max_range=3.0)
    # the tracker missed those scans: refresh re-checks the cached viewpoints against the new map
    ft.refresh_viewpoints(m)
    for f in ft.frontiers:
        if f.viewpoints:
            P = np.array([v.position for v in f.viewpoints])
            assert np.all(m.state_at(P) == 0)
            assert np.all(m.distance_to_obstacle(P, unknown_is_obstacle=True, max_distance=0.3) >= 0.3)


def test_warmup_runs():
    from geoexplore.mapping import warmup

    warmup()
