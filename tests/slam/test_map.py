"""The keyframe map: observations, covisibility edges, culling bookkeeping, snapshots."""

import numpy as np
import pytest

from geoexplore.slam.map import Map
from geoexplore.slam.synthetic import make_scene, observe


def _map_with_views(n_views=3, n_shared=40):
    scene = make_scene(300, n_views, "sideways", step=0.1, seed=0)
    m = Map(covisibility_min_shared=15)
    feats = [observe(scene, i, noise_px=0.0, seed=i) for i in range(n_views)]
    kfs = [m.add_keyframe(float(i), scene.T_cam_world(i), f) for i, (f, _) in enumerate(feats)]
    common = feats[0][1]
    for v in range(1, n_views):
        common = np.intersect1d(common, feats[v][1])
    pts = {}
    for p in common[:n_shared].tolist():
        for kf, (_f, idx) in zip(kfs, feats):
            k = int(np.flatnonzero(idx == p)[0])
            if p not in pts:
                pts[p] = m.add_point(scene.points_world[p], kf, k)
            else:
                m.add_observation(pts[p], kf, k)
    for mp in pts.values():
        m.update_point(mp)
    for kf in kfs:
        m.update_connections(kf)
    return m, kfs, pts


def test_covisibility_edges_and_order():
    m, kfs, _ = _map_with_views(3, 40)
    assert kfs[0].connections == {1: 40, 2: 40}
    assert [k.id for k in m.covisible(kfs[0])] == [2, 1]  # ties: newer first


def test_weak_edge_kept_only_as_best():
    m, kfs, _ = _map_with_views(2, 10)  # below the 15-point threshold
    assert kfs[0].connections == {1: 10}


def test_point_statistics():
    m, kfs, pts = _map_with_views(3, 20)
    mp = next(iter(pts.values()))
    assert abs(np.linalg.norm(mp.normal) - 1) < 1e-9
    assert 0 < mp.min_distance < mp.max_distance
    lv = m.predict_levels(np.array([mp.max_distance, 1.01 * mp.max_distance / 1.2**3]), np.array([mp.max_distance] * 2))
    assert lv.tolist() == [0, 3]
    before = mp.descriptor.copy()
    m.update_points([mp.id])
    assert np.array_equal(before, mp.descriptor)  # vectorised and single updates agree


def test_erase_and_replace_keep_indices_consistent():
    m, kfs, pts = _map_with_views(3, 20)
    ids = list(pts)
    a, b = pts[ids[0]], pts[ids[1]]
    m.erase_observation(a, kfs[0])
    assert kfs[0].id not in a.observations and a.id not in kfs[0].point_ids
    m.erase_observation(a, kfs[1])  # one observer left: the point goes
    assert a.id not in m.points and a.id not in kfs[2].point_ids
    m.replace_point(b, pts[ids[2]])
    assert b.id not in m.points
    for kf in kfs:
        assert b.id not in kf.point_ids
    m.erase_keyframe(kfs[2])
    assert 2 not in m.keyframes and 2 not in kfs[0].connections
    for mp in m.points.values():
        assert 2 not in mp.observations


def test_snapshots_are_immutable():
    m, kfs, _ = _map_with_views(2, 20)
    snap = m.snapshot(kfs[1])
    with pytest.raises(ValueError):
        snap.T_world_cam[0, 0] = 5.0
    kfs[1].T_cam_world = np.eye(4)
    assert not np.allclose(snap.T_world_cam, np.eye(4))
    assert m.points_xyz().shape == (len(m.points), 3)
