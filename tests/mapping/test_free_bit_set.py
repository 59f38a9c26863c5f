"""The map's cached free bit set: equal to the map, rebuilt after every change, shared by a snapshot of the
same scan, absent for a domain too big for it; the viewpoint layer gives the same viewpoints with or without it."""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap, ViewpointConfig
from geoexplore.mapping import raycast as rc
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room
from geoexplore.mapping.viewpoints import viewpoints_for_clusters


def _scanned(seed, n_scans=2):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(5.0, 4.0, 2.5), n_boxes=3)
    m = OccupancyMap(0.1, ((-0.2, -0.2, -0.2), (5.2, 4.2, 2.7)))
    poses = free_poses(room, n_scans + 1, rng, margin=0.3)
    for T in poses[:n_scans]:
        m.insert_scan(depth_scan(room, T, 1500, rng), T[:3, 3], max_range=3.0)
    return m, room, poses[-1], rng


def _fresh(view):
    return rc.free_bits(view._bkeys, view._nblk, view._blocks, view._kmin, view._kmax, view._nb)


def test_cached_until_the_map_changes_and_shared_by_a_snapshot():
    m, room, T, rng = _scanned(0)
    held = m.nbytes
    bits = m.free_bit_set()
    assert m.nbytes == held + bits.nbytes  # the map's memory counts the set it keeps
    np.testing.assert_array_equal(bits, _fresh(m))
    assert not bits.flags.writeable
    assert m.free_bit_set() is bits  # kept until the next scan
    snap = m.snapshot()
    assert snap.free_bit_set() is bits  # the same map state: the same set
    m.insert_scan(depth_scan(room, T, 1500, rng), T[:3, 3], max_range=3.0)
    after = m.free_bit_set()
    assert after is not bits
    np.testing.assert_array_equal(after, _fresh(m))
    np.testing.assert_array_equal(snap.free_bit_set(), bits)  # the snapshot keeps its own state
    assert m.snapshot().free_bit_set() is after
    m.clear()
    assert not m.free_bit_set().any()


def test_a_domain_too_big_for_a_bit_set_has_none(monkeypatch):
    m, *_ = _scanned(1, n_scans=1)
    monkeypatch.setattr(rc, "MAX_BITSET_VOXELS", 1000)
    assert m.free_bit_set() is None and m.snapshot().free_bit_set() is None


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), clearance=st.sampled_from([0.0, 0.3]))
def test_viewpoints_with_the_bit_set_equal_the_hash_walk(seed, clearance):
    m, *_ = _scanned(seed)
    ft = FrontierTracker(FrontierConfig(min_cluster_size=4, compute_viewpoints=False))
    ft.update(m)
    keys = [f.keys for f in ft.frontiers]
    cfg = ViewpointConfig(clearance=clearance, max_range=3.0)
    with_bits = viewpoints_for_clusters(m, keys, cfg)
    limit = rc.MAX_BITSET_VOXELS
    try:
        rc.MAX_BITSET_VOXELS = 0  # no bit set: the selection walks the block hash
        m._fbits_cache = None
        assert m.free_bit_set() is None
        hashed = viewpoints_for_clusters(m, keys, cfg)
    finally:
        rc.MAX_BITSET_VOXELS = limit
    assume(sum(len(v) for v in with_bits) > 0)  # a scene with viewpoints to compare
    assert [[(tuple(v.position), v.yaw, v.gain) for v in vs] for vs in with_bits] == \
        [[(tuple(v.position), v.yaw, v.gain) for v in vs] for vs in hashed]
