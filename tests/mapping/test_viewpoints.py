"""Viewpoints: the branch-and-bound selection equals evaluating every candidate; the gain targets."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.geometry import ARDRONE_FRONT
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap, ViewpointConfig
from geoexplore.mapping.raycast import view_gains
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room
from geoexplore.mapping.viewpoints import candidate_positions, cluster_unknown_neighbours, viewpoints_for_clusters


def _map(seed, n_scans=2):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(5.0, 4.0, 2.5), n_boxes=3)
    m = OccupancyMap(0.1, ((-0.2, -0.2, -0.2), (5.2, 4.2, 2.7)))
    for T in free_poses(room, n_scans, rng, margin=0.3):
        m.insert_scan(depth_scan(room, T, 1500, rng), T[:3, 3], max_range=3.0)
    ft = FrontierTracker(FrontierConfig(min_cluster_size=4, compute_viewpoints=False))
    ft.update(m)
    return m, [f.keys for f in ft.frontiers]


def _targets(m, keys, max_targets):
    tk = cluster_unknown_neighbours(m, keys)
    if tk.shape[0] > max_targets:
        tk = tk[np.linspace(0, tk.shape[0] - 1, max_targets).round().astype(np.int64)]
    return m.centers_of(tk)


def _exhaustive(m, keys, cfg):
    """Every candidate evaluated: inside Ω with margin, free, clear, gain by view_gains; best k by (-gain, near)."""
    res = m.resolution
    targets = np.ascontiguousarray(_targets(m, keys, cfg.max_targets))
    if targets.shape[0] == 0:
        return ()
    c = np.add.reduceat((keys + 0.5) * res, [0], axis=0)[0] / len(keys)  # the mean, summed as the tracker does
    cand = candidate_positions(c, cfg)
    margin = min(cfg.clearance, 0.49 * float(m.domain.size.min()))
    cand = cand[np.all((cand >= m._kmin * res + margin) & (cand <= (m._kmax + 1) * res - margin), axis=1)]
    cand = cand[m.state_at(cand) == 0]
    if cfg.clearance > 0 and len(cand):
        cand = cand[m.distance_to_obstacle(cand, cfg.unknown_is_obstacle, cfg.clearance) >= cfg.clearance]
    if len(cand) == 0:
        return ()
    cand = np.ascontiguousarray(cand)
    yaw = np.arctan2(c[1] - cand[:, 1], c[0] - cand[:, 0])
    cam = ARDRONE_FRONT
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], float)
    n = len(cand)
    g = view_gains(cand, yaw, np.zeros(n, np.int64), np.full(n, len(targets), np.int64), targets,
                   T_BODY_CAM[:3, :3].copy(), T_BODY_CAM[:3, 3].copy(), intr, float(cfg.max_range), res, 1 / res,
                   m._kmin, m._kmax, m._nb, m._tkeys, m._tvals, m._blocks)
    near = np.linalg.norm(cand - c, axis=1)
    order = [i for i in np.lexsort((np.arange(n), near, -g)) if g[i] >= cfg.min_gain][:cfg.max_viewpoints]
    return tuple((tuple(cand[i]), float(yaw[i]), int(g[i])) for i in order)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 5), min_gain=st.sampled_from([1, 4, 20]),
       clearance=st.sampled_from([0.0, 0.3]), max_targets=st.sampled_from([6, 64]),
       unknown_is_obstacle=st.booleans())
def test_branch_and_bound_equals_exhaustive(seed, k, min_gain, clearance, max_targets, unknown_is_obstacle):
    m, clusters = _map(seed)
    cfg = ViewpointConfig(max_viewpoints=k, min_gain=min_gain, clearance=clearance, max_targets=max_targets,
                          unknown_is_obstacle=unknown_is_obstacle)
    got = viewpoints_for_clusters(m, clusters, cfg)
    assert len(got) == len(clusters)
    for keys, vps in zip(clusters, got):
        assert tuple((tuple(v.position), v.yaw, v.gain) for v in vps) == _exhaustive(m, keys, cfg)


def test_branch_and_bound_equals_exhaustive_with_defaults():
    # fixed maps where viewpoints exist, so the comparison is not vacuous
    n_with = 0
    for seed in (1, 2):
        m, clusters = _map(seed, n_scans=3)
        cfg = ViewpointConfig(clearance=0.2)
        for keys, vps in zip(clusters, viewpoints_for_clusters(m, clusters, cfg)):
            assert tuple((tuple(v.position), v.yaw, v.gain) for v in vps) == _exhaustive(m, keys, cfg)
            n_with += bool(vps)
    assert n_with >= 3


def test_targets_are_the_evenly_spread_unknown_neighbours():
    from geoexplore.mapping import frontier_kernels as fk

    m, clusters = _map(3)
    sizes = [len(k) for k in clusters]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    rng = np.random.default_rng(0)
    shuffled = np.concatenate([k[rng.permutation(len(k))] for k in clusters])  # not sorted: the slow path
    for max_targets, all_keys in ((1, None), (7, None), (64, None), (7, shuffled)):
        if all_keys is None:
            all_keys = np.concatenate(clusters)
        tk, t_off = fk.cluster_targets(np.ascontiguousarray(all_keys), offsets, max_targets,
                                       m._kmin, m._kmax, m._nb, m._tkeys, m._tvals, m._blocks)
        for c, keys in enumerate(clusters):
            ref = cluster_unknown_neighbours(m, keys)
            if ref.shape[0] > max_targets:
                ref = ref[np.linspace(0, ref.shape[0] - 1, max_targets).round().astype(np.int64)]
            assert np.array_equal(tk[t_off[c]:t_off[c + 1]], ref)
