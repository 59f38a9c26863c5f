"""Local mapping's triangulation on synthetic keyframes with ground-truth poses."""

import numpy as np
import pytest

from geoexplore.slam.config import MappingConfig
from geoexplore.slam.local_mapping import LocalMapper
from geoexplore.slam.map import Map
from geoexplore.slam.synthetic import make_scene, observe


def _slow_sideways_map(n_views: int, step: float, n_mapped: int = 100):
    """Keyframes ``step`` metres apart sharing ``n_mapped`` ground-truth points; the last one is new.

    Each keyframe sees the same mapped points (so all are covisible) and has its other keypoints
    unmatched, ready for triangulation. Returns the map, the keyframes and the keypoint -> scene
    point index of each keyframe.
    """
    scene = make_scene(1000, n_views, "sideways", step=step, depth=(3.0, 6.0), seed=3)
    m = Map(covisibility_min_shared=15)
    obs = [observe(scene, i, noise_px=0.3, flip_bits=2, seed=50 + i) for i in range(n_views)]
    kfs = [m.add_keyframe(float(i), scene.T_cam_world(i), f) for i, (f, _) in enumerate(obs)]
    common = obs[0][1]
    for _f, idx in obs[1:]:
        common = np.intersect1d(common, idx)
    common = common[common >= 0][:n_mapped]
    pts = {}
    for kf, (_f, idx) in zip(kfs, obs):
        for p in common.tolist():
            k = int(np.flatnonzero(idx == p)[0])
            if p not in pts:
                pts[p] = m.add_point(scene.points_world[p], kf, k)
            elif kf is not kfs[-1]:
                m.add_observation(pts[p], kf, k)
            else:
                kf.point_ids[k] = pts[p].id  # the new keyframe's tracked points; process_keyframe adds them
    for mp in pts.values():
        m.update_point(mp)
    for kf in kfs[:-1]:
        m.update_connections(kf)
    return scene, m, kfs, obs


def _triangulate_newest(cfg):
    """Process the newest keyframe of the 6 mm-step map and triangulate its new points with ``cfg``.

    Returns (scene, map, new keyframe, observations, mapper, points created).
    """
    scene, m, kfs, obs = _slow_sideways_map(n_views=21, step=0.006)
    mapper = LocalMapper(m, scene.camera.K, cfg)
    new = kfs[-1]
    mapper.process_keyframe(new)
    return scene, m, new, obs, mapper, mapper.create_points(new)


@pytest.mark.parametrize("neighbours, expect_points", [(5, False), (20, True)])
def test_triangulation_reaches_back_to_a_keyframe_with_enough_baseline(neighbours, expect_points):
    # 6 mm per keyframe at ~4.5 m depth: the 5 newest neighbours have baseline/depth < 0.01 and are
    # skipped; only keyframes 8+ back give enough baseline (the slow EuRoC V1_01 hover, issue 4)
    cfg = MappingConfig(triangulation_neighbours=neighbours, min_baseline_depth_ratio=0.01, min_parallax_deg=1.146,
                        sparse_keyframe_points=0)
    scene, m, new, obs, mapper, created = _triangulate_newest(cfg)
    if not expect_points:
        assert created == 0
        return
    assert created > 50
    idx_new = obs[-1][1]
    err = []
    for pid in mapper.recent:
        mp = m.points[pid]
        k = mp.observations[new.id]
        assert idx_new[k] >= 0
        gt = scene.points_world[idx_new[k]]
        err.append(np.linalg.norm(mp.xyz - gt) / np.linalg.norm(gt - new.center))
    # relative to the depth: 0.3 px noise over a ~0.1 m baseline at ~4.5 m gives ~4 %; wrong matches far more
    assert np.median(err) < 0.08


@pytest.mark.parametrize("sparse_points, expect_points", [(0, False), (1000, True)])
def test_sparse_keyframe_triangulates_at_lower_parallax(sparse_points, expect_points):
    # 6 mm per keyframe, only the 3 newest neighbours: baseline/depth 0.004-0.005, parallax < 0.6 deg. The
    # strict checks create nothing; a keyframe counted as sparse (it tracks 100 < 1000 points) does.
    cfg = MappingConfig(triangulation_neighbours=3, sparse_triangulation_neighbours=3,
                        sparse_keyframe_points=sparse_points, sparse_baseline_depth_ratio=0.003,
                        sparse_parallax_deg=0.3)
    scene, m, new, obs, mapper, created = _triangulate_newest(cfg)
    assert (created >= 10) if expect_points else (created == 0)
    if expect_points:
        idx_new = obs[-1][1]
        err = [np.linalg.norm(m.points[p].xyz - scene.points_world[idx_new[m.points[p].observations[new.id]]])
               / np.linalg.norm(m.points[p].xyz - new.center) for p in mapper.recent]
        assert np.median(err) < 0.3  # low parallax: tens of percent in depth, but not wrong matches


@pytest.mark.parametrize("sparse_points, expect_points", [(0, False), (1000, True)])
def test_sparse_keyframe_triangulates_against_more_neighbours(sparse_points, expect_points):
    # ORB-SLAM's strict checks for every keyframe; only the neighbour count differs for a sparse one. The 5
    # newest neighbours lack baseline (previous test), 20 reach back far enough.
    cfg = MappingConfig(triangulation_neighbours=5, sparse_triangulation_neighbours=20,
                        sparse_keyframe_points=sparse_points, sparse_baseline_depth_ratio=0.01,
                        sparse_parallax_deg=1.146)
    created = _triangulate_newest(cfg)[-1]
    assert (created > 50) if expect_points else (created == 0)


def test_parallax_is_the_widest_angle_from_the_first_observer():
    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    mapper = LocalMapper(m, scene.camera.K, MappingConfig())
    pids = sorted(m.points)
    got = mapper.parallax_deg(pids)
    for p, a in zip(pids, got.tolist()):
        mp = m.points[p]
        rays = np.array([mp.xyz - m.keyframes[k].center for k in mp.observations])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        assert a == pytest.approx(np.degrees(np.arccos(np.clip(rays[1:] @ rays[0], -1, 1))).max(), abs=1e-9)
    # 12 cm of sideways baseline at 3-6 m depth: 1.1-2.3 degrees straight ahead, less off-axis
    assert 0.5 < got.min() and got.max() < 2.5
    assert mapper.parallax_deg([]).shape == (0,)


@pytest.mark.parametrize("threshold", [0.0, 1.5])
def test_recent_points_below_the_parallax_threshold_are_culled(threshold):
    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    mapper = LocalMapper(m, scene.camera.K, MappingConfig(min_point_parallax_deg=threshold))
    pids = sorted(m.points)
    par = mapper.parallax_deg(pids)
    mapper.recent = list(pids)  # seen by 20 keyframes since keyframe 0: only the parallax can cull them
    culled = mapper.cull_points(kfs[-1])
    assert culled == int((par < threshold).sum())
    assert set(m.points) == {p for p, a in zip(pids, par.tolist()) if a >= threshold}
    if threshold:
        assert 0 < culled < len(pids)


def test_local_ba_leaves_out_low_parallax_points():
    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    before = {p: mp.xyz.copy() for p, mp in m.points.items()}
    mapper = LocalMapper(m, scene.camera.K, MappingConfig(ba_min_parallax_deg=90.0))
    assert mapper.bundle_adjust(kfs[-2]) is None  # no point spans 90 degrees: nothing to adjust
    assert all(np.array_equal(m.points[p].xyz, X) for p, X in before.items())
    mapper = LocalMapper(m, scene.camera.K, MappingConfig(ba_min_parallax_deg=0.0, ba_lag_frames=0))
    assert mapper.bundle_adjust(kfs[-2]).ok


# --- local BA beside tracking (ba_worker, ba_lag_frames) ------------------------------------------
def _state(m):
    """Every pose and point position of the map, as bytes (for exact comparisons)."""
    return ({k: kf.T_cam_world.tobytes() for k, kf in m.keyframes.items()},
            {p: mp.xyz.tobytes() for p, mp in m.points.items()})


@pytest.fixture
def fresh_ba_pool():
    """Leave the shared BA worker as this test found it (a test below kills it)."""
    from geoexplore.slam import ba_worker

    yield ba_worker
    if ba_worker._POOL.get("failed"):
        ba_worker._POOL.clear()


def test_worker_solution_is_the_inline_one_bit_for_bit(fresh_ba_pool):
    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    problem = LocalMapper(m, scene.camera.K, MappingConfig())._ba_problem(kfs[-2])[0]
    runner = fresh_ba_pool.BundleAdjustRunner(worker=True)
    got = runner.result(runner.submit(problem))
    assert fresh_ba_pool._POOL.get("pool") is not None  # it really ran in the worker process
    ref = fresh_ba_pool.solve(problem)
    assert got.ok and ref.ok and got.reason == ref.reason
    for name in ("kf_ids", "poses", "pt_ids", "xyz", "outliers"):
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name
    # the optimisation did move something: the comparison is not between two copies of the input
    assert not np.array_equal(ref.xyz, problem.xyz)


def test_released_gtsam_objects_change_nothing(fresh_ba_pool):
    """local_bundle_adjust(release=...) hands over the graph, values and result of its pass instead of
    freeing them, and solves the same problem bit for bit."""
    import gtsam

    from geoexplore.slam import backend

    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    p = LocalMapper(m, scene.camera.K, MappingConfig())._ba_problem(kfs[-2])[0]
    poses = {int(k): T for k, T in zip(p.kf_ids.tolist(), p.poses)}
    kept = []
    runs = [backend.local_bundle_adjust(poses, set(p.fixed_ids), (p.pt_ids, p.xyz), p.observations, p.K,
                                        iterations=0, first_pass_iterations=p.iterations, release=r)
            for r in (None, kept.append)]
    assert [type(x) for x in kept[0]] == [gtsam.NonlinearFactorGraph, gtsam.Values, gtsam.Values] and len(kept) == 1
    assert kept[0][0].size() == runs[0].extra["n_factors"]
    for a, b in zip(*(r.extra["point_rows"] for r in runs)):
        assert np.array_equal(a, b)
    assert all(np.array_equal(runs[0].kf_poses[k], runs[1].kf_poses[k]) for k in runs[0].kf_poses)
    assert runs[0].outlier_observations == runs[1].outlier_observations


def test_the_worker_frees_released_objects_later():
    import queue
    import threading

    from geoexplore.slam import ba_worker

    freed = threading.Event()

    class Tracked:
        def __del__(self):
            freed.set()

    q = queue.SimpleQueue()
    threading.Thread(target=ba_worker._release_later, args=(q,), daemon=True).start()
    q.put((Tracked(),))
    assert freed.wait(5.0)


def test_deferred_ba_lands_after_its_lag_with_the_immediate_result(fresh_ba_pool):
    scene, m_now, kfs_now, _ = _slow_sideways_map(n_views=21, step=0.006)
    LocalMapper(m_now, scene.camera.K, MappingConfig(ba_lag_frames=0)).bundle_adjust(kfs_now[-2])
    expected = _state(m_now)

    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    before = _state(m)
    runner = fresh_ba_pool.BundleAdjustRunner(worker=True)
    mapper = LocalMapper(m, scene.camera.K, MappingConfig(ba_lag_frames=3), runner=runner)
    assert mapper.bundle_adjust(kfs[-2]) is None
    assert before != expected
    for _ in range(2):  # tracked frames while the BA runs: the map is the one tracking started from
        assert mapper.busy
        assert _state(m) == before
        mapper.tick()
    mapper.tick()
    assert not mapper.busy
    assert _state(m) == expected
    assert mapper.sync() is None  # nothing left in flight


def test_a_dead_worker_falls_back_to_the_same_inline_result(fresh_ba_pool, caplog):
    scene, m, kfs, _ = _slow_sideways_map(n_views=21, step=0.006)
    problem = LocalMapper(m, scene.camera.K, MappingConfig())._ba_problem(kfs[-2])[0]
    runner = fresh_ba_pool.BundleAdjustRunner(worker=True)
    runner.result(runner.submit(problem))  # the worker is up
    for proc in list(fresh_ba_pool._POOL["pool"]._processes.values()):
        proc.kill()
        proc.join()
    with caplog.at_level("WARNING"):  # the pool notices at submit or in the future: both fall back
        got = runner.result(runner.submit(problem))
    assert "runs in the tracking process" in caplog.text
    assert np.array_equal(got.xyz, fresh_ba_pool.solve(problem).xyz)
    assert not runner.worker and fresh_ba_pool._POOL.get("failed")
    assert runner.result(runner.submit(problem)).ok  # and it keeps working, inline
    st = runner.stats()
    assert st["count"] == 3 and st["in_worker"] == 1 and st["solve_ms_mean"] > 0


# --- the keyframe's steps around a deferred BA -----------------------------------------------------
def _graph(m):
    """Every keyframe's covisibility edges in dict order (the order decides ties downstream)."""
    return {k: list(kf.connections.items()) for k, kf in m.keyframes.items()}


class _Recorder:
    """A real inline BA runner that also keeps the problems submitted to it."""

    def __init__(self):
        from geoexplore.slam.ba_worker import BundleAdjustRunner

        self.inner = BundleAdjustRunner(worker=False)
        self.problems = []

    def submit(self, problem):
        self.problems.append(problem)
        return self.inner.submit(problem)

    def result(self, fut):
        return self.inner.result(fut)


def _uneven_map(step: float, uneven: bool):
    """:func:`_slow_sideways_map` with 8 views; ``uneven``: the newer keyframes lost some mapped points.

    Then the new keyframe's edges before fusion rank the oldest keyframes first, and after it (the
    triangulated points) the newest: the BA window depends on when the edges are counted.
    """
    scene, m, kfs, obs = _slow_sideways_map(n_views=8, step=step)
    if uneven:
        ids = sorted(m.points)
        for j, kf in enumerate(kfs[1:-1], start=1):
            for p in ids[: 10 * j]:
                if kf.id in m.points[p].observations and len(m.points[p].observations) > 2:
                    m.erase_observation(m.points[p], kf)
        for kf in kfs[:-1]:
            m.update_connections(kf)
    return scene, m, kfs


@pytest.mark.parametrize("step, window, uneven", [(0.05, 3, False), (0.08, 4, False), (0.08, 3, True)])
def test_deferred_ba_sees_and_leaves_the_graph_of_orb_slams_order(step, window, uneven):
    # run() submits a deferred BA before recounting the fused neighbours' edges (they overlap the BA).
    # The submitted problem and the graph left after it must equal ORB-SLAM's order: fuse, recount the
    # neighbours' and then the keyframe's edges, build the problem.
    cfg = MappingConfig(ba_lag_frames=3, ba_window=window, triangulation_neighbours=5)

    scene, m_ref, kfs_ref = _uneven_map(step, uneven)
    ref = LocalMapper(m_ref, scene.camera.K, cfg, runner=_Recorder())
    new = kfs_ref[-1]
    ref.process_keyframe(new)
    ref.cull_points(new)
    assert ref.create_points(new) > 0
    ref._flush_touched()
    graph_before_fuse = _graph(m_ref)
    nbs = m_ref.covisible(new, cfg.triangulation_neighbours)
    assert ref.fuse(new, nbs) > 0
    ref.reconnect(new, nbs)
    assert _graph(m_ref) != graph_before_fuse  # fusion changed the edges: the order can matter
    ref_problem = ref._ba_problem(new)[0]
    ref._flush_touched()
    ref.cull_keyframes(new)
    ref_graph = _graph(m_ref)

    if uneven:  # the case where counting the keyframe's edges before the fusion would pick another window
        assert [k.id for k in m_ref.covisible(new, window - 1)] != [0, 1][: window - 1]
    scene, m, kfs = _uneven_map(step, uneven)
    recorder = _Recorder()
    mapper = LocalMapper(m, scene.camera.K, cfg, runner=recorder)
    mapper.run(kfs[-1])
    assert mapper.busy and len(recorder.problems) == 1
    got = recorder.problems[0]
    for name in ("kf_ids", "poses", "pt_ids", "xyz", "observations"):
        assert np.array_equal(getattr(got, name), getattr(ref_problem, name)), name
    assert got.fixed_ids == ref_problem.fixed_ids
    assert _graph(m) == ref_graph
