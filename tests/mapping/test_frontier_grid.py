"""The label grid behind FrontierTracker: incremental == full recomputation under every cell size, block reuse."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap, frontier_keys_full
from geoexplore.mapping import frontier_kernels as fk
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room


def _partition(tracker):
    return sorted(tuple(c.tolist()) for c in tracker.components())


def _check_grid(ft, m):
    """The grid holds exactly the tracked components, each voxel with its component's label."""
    lins = [c for c in ft.components()]
    n = sum(c.size for c in lins)
    assert ft.n_frontier_voxels == n
    assert int((ft._lab >= -1).sum()) == n  # no stale voxel left in a recycled block
    for label, comp in ft._comps.items():
        assert np.all(fk.grid_labels(comp, m._kmin, m._kmax, ft._bidx, ft._lab) == label)
    # every block in use is counted, every free block is empty and unreferenced
    used = ft._bidx[ft._bidx >= 0]
    assert np.unique(used).size == used.size
    assert np.all(ft._bcount[used] == (ft._lab[used] >= -1).sum(axis=1))
    free = ft._fstack[:ft._meta[2]]
    assert not np.isin(free, used).any()
    # the per-block bit mask marks exactly the frontier voxels (the component search reads it)
    bits = (ft._fmask[:, None] >> np.arange(fk.BLOCK_VOXELS, dtype=np.uint64)) & np.uint64(1)
    np.testing.assert_array_equal(bits.astype(bool), ft._lab >= -1)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), n_scans=st.integers(2, 6), extent=st.sampled_from([0.25, 0.7, 2.5]),
       min_size=st.sampled_from([1, 5]), max_range=st.sampled_from([-1.0, 1.5, 3.0]))
def test_incremental_equals_full_for_any_cell_size(seed, n_scans, extent, min_size, max_range):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(3.0, 3.0, 2.0), n_boxes=2)
    m = OccupancyMap(0.1, ((-0.2, -0.2, -0.2), (3.2, 3.2, 2.2)))
    cfg = FrontierConfig(min_cluster_size=min_size, max_cluster_extent=extent, compute_viewpoints=False)
    ft = FrontierTracker(cfg)
    ids_before: dict = {}
    for T in free_poses(room, n_scans, rng, margin=0.3):
        m.insert_scan(depth_scan(room, T, 800, rng), T[:3, 3], max_range=max_range)
        upd = ft.update(m)
        full = FrontierTracker(cfg)
        full.recompute(m)
        assert _partition(ft) == _partition(full)
        assert len(ft.frontier_keys()) == len(frontier_keys_full(m))
        _check_grid(ft, m)
        # a cluster that kept its id kept its voxels; the update names exactly the clusters that went
        now = {f.id: f.keys.tobytes() for f in ft.frontiers}
        assert all(ids_before[i] == now[i] for i in set(ids_before) & set(now))
        if not upd.full:
            assert set(upd.removed) == set(ids_before) - set(now)
            assert set(upd.added) == set(now) - set(ids_before)
        ids_before = now


def test_blocks_are_recycled_and_the_grid_grows():
    rng = np.random.default_rng(5)
    room = random_room(rng, size=(4.0, 4.0, 2.5), n_boxes=3)
    m = OccupancyMap(0.1, ((-0.2, -0.2, -0.2), (4.2, 4.2, 2.7)))
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    for T in free_poses(room, 6, rng, margin=0.3):
        m.insert_scan(depth_scan(room, T, 3000, rng), T[:3, 3])
        ft.update(m)
    _check_grid(ft, m)
    assert ft._lab.shape[0] > 256  # grown past the first allocation (resumed delta)
    assert ft._meta[2] > 0  # blocks emptied on the way went back to the free stack
    full = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    full.recompute(m)
    assert _partition(ft) == _partition(full)
