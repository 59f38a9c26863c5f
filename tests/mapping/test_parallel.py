"""The kernels split over threads give the serial result, bit for bit, for any thread count."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import MappingError
from geoexplore.geometry import ARDRONE_FRONT
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap, ViewpointConfig, parallel
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room
from geoexplore.mapping.viewpoints import viewpoints_for_clusters


@settings(max_examples=200, deadline=None)
@given(weights=st.lists(st.integers(0, 1000), min_size=1, max_size=60), k=st.integers(1, 8))
def test_cuts_partition_the_rows_into_balanced_runs(weights, k):
    w = np.array(weights, float)
    b = parallel.cuts(w, k)
    assert b.shape == (k + 1,) and b[0] == 0 and b[-1] == len(w)
    assert (np.diff(b) >= 0).all()
    # no part outweighs an equal share by more than one row
    share = w.sum() / k
    for a, c in zip(b[:-1], b[1:]):
        assert w[a:c].sum() <= share + w.max() + 1e-9


def test_threads_follows_the_environment(monkeypatch):
    monkeypatch.setenv(parallel.ENV_THREADS, "3")
    assert parallel.threads() == 3
    monkeypatch.delenv(parallel.ENV_THREADS)
    assert 1 <= parallel.threads() <= parallel.MAX_THREADS
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv(parallel.ENV_THREADS, bad)
        with pytest.raises(MappingError, match=parallel.ENV_THREADS):
            parallel.threads()


def test_run_parts_keeps_the_order_and_waits_for_every_part():
    out = parallel.run_parts(lambda a, b: a * b, [(i, 10) for i in range(5)])
    assert out == [0, 10, 20, 30, 40]

    def fails(i):
        if i == 0:
            raise ValueError("part 0")
        return i

    with pytest.raises(ValueError, match="part 0"):
        parallel.run_parts(fails, [(0,), (1,)])


@settings(max_examples=50, deadline=None)
@given(n=st.integers(1, 40), threads=st.integers(1, 5))
def test_interleaved_parts_join_into_the_serial_output(n, threads):
    rows = np.arange(n) * 7 % 11
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(parallel.ENV_THREADS, str(threads))
        mp.setattr(parallel, "MIN_PART_US", 0.0)
        got = parallel.interleaved(lambda r, w: np.stack([r * w, -r], axis=1), (rows,), (2,), row_us=1.0)
        np.testing.assert_array_equal(got, np.stack([rows * 2, -rows], axis=1))


def test_a_forked_child_runs_split_kernels_too(monkeypatch):
    """The parent's pool threads do not survive a fork; the child must not wait for them forever."""
    import multiprocessing as mp

    monkeypatch.setenv(parallel.ENV_THREADS, "2")
    assert parallel.run_parts(pow, [(2, 3), (3, 2)]) == [8, 9]  # the parent's pool exists now
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        assert pool.apply_async(parallel.run_parts, (pow, [(2, 5), (5, 2)])).get(timeout=60) == [32, 25]


def _scene(seed):
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(6.0, 5.0, 2.5), n_boxes=4)
    m = OccupancyMap(0.1, ((-0.2, -0.2, -0.2), (6.2, 5.2, 2.7)))
    for T in free_poses(room, 3, rng, margin=0.3):
        m.insert_scan(depth_scan(room, T, 2000, rng), T[:3, 3], max_range=3.0)
    ft = FrontierTracker(FrontierConfig(min_cluster_size=4, compute_viewpoints=False))
    ft.update(m)
    return m, [f.keys for f in ft.frontiers]


def _as_tuples(vps):
    return [tuple((tuple(v.position), v.yaw, v.gain) for v in c) for c in vps]


@pytest.mark.parametrize("seed", [0, 1])
def test_viewpoints_and_gains_are_the_same_for_any_thread_count(monkeypatch, seed):
    from geoexplore.mapping import raycast as rc
    from geoexplore.mapping.gain_cells import bin_targets_xy, view_gains_cells

    m, clusters = _scene(seed)
    assert len(clusters) >= 6  # enough rows that every thread gets a part
    cfg = ViewpointConfig(clearance=0.2)
    rng = np.random.default_rng(seed)
    pos = np.ascontiguousarray(m.centers_of(np.concatenate(clusters))[rng.choice(sum(map(len, clusters)), 200)])
    yaw = rng.uniform(-np.pi, np.pi, len(pos))
    targets = np.ascontiguousarray(pos[::3] + rng.normal(0, 0.5, (len(pos[::3]), 3)))
    cam = ARDRONE_FRONT
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], dtype=np.float64)
    bits = rc.free_bits(m._bkeys, m._nblk, m._blocks, m._kmin, m._kmax, m._nb)
    res = m.resolution

    def run():
        gains = view_gains_cells(pos, yaw, *bin_targets_xy(targets, 1.0), 1.0, np.ascontiguousarray(T_BODY_CAM[:3, :3]),
                                 np.ascontiguousarray(T_BODY_CAM[:3, 3]), intr, 4.0, res, 1.0 / res, m._kmin, m._kmax,
                                 bits)
        return _as_tuples(viewpoints_for_clusters(m, clusters, cfg)), gains

    monkeypatch.setenv(parallel.ENV_THREADS, "1")
    ref_vps, ref_gains = run()
    assert sum(map(len, ref_vps)) >= 3 and (ref_gains > 0).any()  # not an equality of empty results
    monkeypatch.setattr(parallel, "MIN_PART_US", 0.0)
    for n in ("2", "3", "7"):
        monkeypatch.setenv(parallel.ENV_THREADS, n)
        vps, gains = run()
        assert vps == ref_vps
        np.testing.assert_array_equal(gains, ref_gains)
