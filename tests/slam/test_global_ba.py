"""The loop's global BA as arrays, beside tracking: worker = inline, deferred = immediate, and the
correction of a map that grew while it ran (geoexplore.slam.global_ba)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.geometry import make_T
from geoexplore.slam import global_ba
from geoexplore.slam.ba_worker import BASolution, BundleAdjustRunner
from geoexplore.slam.map import Map
from geoexplore.slam.synthetic import make_scene, observe


def _inv(T):
    return np.linalg.inv(T)


def _small_rigid(rng, rot=0.01, trans=0.03):
    return make_T(Rotation.from_rotvec(rng.normal(size=3) * rot).as_matrix(), rng.normal(size=3) * trans)


def _drifted_map(n_views=6, n_points=500, seed=0):
    """Keyframes of a sideways flight with perturbed poses (but the first two) and points, as after a pose graph.

    Each scene point seen by >= 2 views is one map point, its reference keyframe the first observer.
    Returns the map, the scene and, per view, the keypoint -> scene point index.
    """
    rng = np.random.default_rng(seed)
    scene = make_scene(n_points, n_views + 3, "sideways", step=0.12, depth=(3.0, 6.0), seed=seed)
    m = Map()
    obs = [observe(scene, i, noise_px=0.3, seed=100 + i) for i in range(n_views + 3)]
    for i in range(n_views):
        T = scene.T_cam_world(i)
        m.add_keyframe(float(i), T if i < 2 else _small_rigid(rng) @ T, obs[i][0])
    seen = np.zeros(n_points, int)
    for _, idx in obs[:n_views]:
        seen[idx[idx >= 0]] += 1
    point_of = {}
    for i in range(n_views):
        kf = m.keyframes[i]
        for k, j in enumerate(obs[i][1].tolist()):
            if j < 0 or seen[j] < 2:
                continue
            if j not in point_of:
                point_of[j] = m.add_point(scene.points_world[j] + rng.normal(size=3) * 0.02, kf, k)
            else:
                m.add_observation(point_of[j], kf, k)
    for mp in list(m.points.values()):
        m.update_point(mp)
    for kf in m.keyframes.values():
        m.update_connections(kf)
    return m, scene, obs


def _state(m):
    """Every pose, point position and observation of the map, as bytes (exact comparisons)."""
    return ({k: kf.T_cam_world.tobytes() for k, kf in m.keyframes.items()},
            {p: mp.xyz.tobytes() for p, mp in m.points.items()},
            {p: tuple(sorted(mp.observations.items())) for p, mp in m.points.items()})


def _closer(m, scene, **cfg):
    from geoexplore.slam.config import LoopConfig
    from geoexplore.slam.loop_closing import LoopCloser

    return LoopCloser(m, scene.camera.K, LoopConfig(**cfg))


def _old_synchronous_gba(m, K, iterations=3):
    """LoopCloser.global_bundle_adjust before the GBA could be deferred (commit 1a7ed9d), verbatim but for names."""
    from geoexplore.slam import backend

    obs = []
    for kid, kf in m.keyframes.items():
        f = kf.features
        for i in np.flatnonzero(kf.point_ids >= 0).tolist():
            p = int(kf.point_ids[i])
            if p in m.points:
                obs.append((kid, p, float(f.uv_un[i, 0]), float(f.uv_un[i, 1]), int(f.levels[i])))
    pts = {p: m.points[p].xyz for p in {o[1] for o in obs}}
    poses = {kid: kf.T_cam_world for kid, kf in m.keyframes.items()}
    oldest = sorted(m.keyframes)[:1]
    res = backend.global_bundle_adjust(poses, pts, obs, K, fixed_kf_ids=set(oldest), iterations=iterations,
                                       scale_factor=next(iter(m.keyframes.values())).features.scale_factor)
    assert res.ok
    for kid, T in res.kf_poses.items():
        m.keyframes[kid].T_cam_world = T
    for p, x in res.point_xyz.items():
        if p in m.points:
            m.points[p].xyz = np.asarray(x, np.float64)
    for kid, p in res.outlier_observations:
        if p in m.points and kid in m.keyframes:
            m.erase_observation(m.points[p], m.keyframes[kid])


def test_lag_zero_is_the_old_synchronous_global_ba_bit_for_bit():
    m_old, scene, _ = _drifted_map()
    before = _state(m_old)
    _old_synchronous_gba(m_old, scene.camera.K)
    m_new, _, _ = _drifted_map()
    closer = _closer(m_new, scene, global_ba_lag_frames=0)
    assert closer.global_bundle_adjust(update_points=False) > 0
    assert not closer.busy
    assert _state(m_new) == _state(m_old)
    assert _state(m_old)[:2] != before[:2]  # the GBA did move the map


@pytest.fixture
def fresh_gba_pool():
    """Leave the shared global-BA worker as this test found it."""
    from geoexplore.slam import ba_worker

    yield ba_worker
    if ba_worker._GLOBAL_POOL.get("failed"):
        ba_worker._GLOBAL_POOL.clear()


def test_worker_global_ba_is_the_inline_one_bit_for_bit(fresh_gba_pool):
    m, scene, _ = _drifted_map()
    problem = global_ba.build_problem(m, scene.camera.K, 3)
    runner = BundleAdjustRunner(worker=True, pool="global", solver=global_ba.solve)
    got = runner.result(runner.submit(problem))
    assert fresh_gba_pool._GLOBAL_POOL.get("pool") is not None  # its own process, not the local BA's
    assert fresh_gba_pool._GLOBAL_POOL["pool"] is not fresh_gba_pool._POOL.get("pool")
    ref = global_ba.solve(problem)
    assert got.ok and ref.ok and runner.stats()["in_worker"] == 1
    for name in ("kf_ids", "poses", "pt_ids", "xyz", "outliers"):
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name
    assert not np.array_equal(ref.xyz, problem.xyz)


def test_a_dead_global_worker_falls_back_to_the_same_inline_result(fresh_gba_pool, caplog):
    m, scene, _ = _drifted_map(n_views=4, n_points=200)
    problem = global_ba.build_problem(m, scene.camera.K, 2)
    runner = BundleAdjustRunner(worker=True, pool="global", solver=global_ba.solve, inline_at_result=True)
    runner.result(runner.submit(problem))  # the worker is up
    for proc in list(fresh_gba_pool._GLOBAL_POOL["pool"]._processes.values()):
        proc.kill()
        proc.join()
    with caplog.at_level("WARNING"):
        got = runner.result(runner.submit(problem))
    assert "global BA worker" in caplog.text and "runs in the tracking process" in caplog.text
    ref = global_ba.solve(problem)
    assert np.array_equal(got.xyz, ref.xyz) and np.array_equal(got.poses, ref.poses)
    assert not runner.worker and fresh_gba_pool._GLOBAL_POOL.get("failed")
    assert not fresh_gba_pool._POOL.get("failed")  # the local BA's worker is another process, untouched


def test_inline_at_result_solves_where_the_solution_is_taken():
    m, scene, _ = _drifted_map(n_views=4, n_points=200)
    problem = global_ba.build_problem(m, scene.camera.K, 2)
    runner = BundleAdjustRunner(worker=False, pool="global", solver=global_ba.solve, inline_at_result=True)
    fut = runner.submit(problem)
    assert not fut.done()
    sol = runner.result(fut)
    assert np.array_equal(sol.xyz, global_ba.solve(problem).xyz)
    with pytest.raises(ValueError, match="pool"):
        BundleAdjustRunner(pool="elsewhere")


def test_deferred_global_ba_lands_after_its_lag_with_the_immediate_result():
    m_now, scene, _ = _drifted_map()
    _closer(m_now, scene, global_ba_lag_frames=0).global_bundle_adjust()
    expected = _state(m_now)

    m, _, _ = _drifted_map()
    before = _state(m)
    closer = _closer(m, scene, global_ba_lag_frames=3)
    closer.submit_global_ba(loop_kf_id=5)
    assert closer.busy and before != expected
    for _ in range(2):  # frames tracked while the GBA runs: the map stays the one tracking started from
        assert not closer.tick()
        assert _state(m) == before
    assert not closer.tick(local_ba_busy=True)  # due, but a local BA is in flight: the next free frame
    assert _state(m) == before
    assert closer.tick()
    assert not closer.busy and _state(m) == expected
    assert closer.last_gba["frames"] == 4 and closer.last_gba["propagated_keyframes"] == 0
    assert not closer.sync()  # nothing left in flight


def test_a_due_global_ba_lands_after_twice_its_lag_even_beside_local_bas():
    m, scene, _ = _drifted_map(n_views=4, n_points=200)
    closer = _closer(m, scene, global_ba_lag_frames=2)
    closer.submit_global_ba(loop_kf_id=3)
    assert [closer.tick(local_ba_busy=True) for _ in range(4)] == [False, False, False, True]


@given(floor=st.integers(0, 200), per_kobs=st.floats(0.0, 20.0), n_obs=st.integers(0, 10**7))
def test_the_global_ba_lag_grows_with_the_map_from_its_floor(floor, per_kobs, n_obs):
    from geoexplore.slam.config import LoopConfig

    cfg = LoopConfig(global_ba_lag_frames=floor, global_ba_lag_per_kobs=per_kobs)
    lag = cfg.global_ba_lag(n_obs)
    if floor == 0:  # the GBA at the loop, whatever its size
        assert lag == 0
    else:
        assert lag >= floor and lag >= per_kobs * n_obs / 1000 and lag - 1 < max(floor, per_kobs * n_obs / 1000)
        assert cfg.global_ba_lag(n_obs + 1000) >= lag


def test_the_default_global_ba_is_beside_tracking_and_bad_lags_are_refused():
    from geoexplore.slam.config import LoopConfig

    assert LoopConfig().global_ba_lag(39_158) == 59  # the room orbit's loop: 1.5 frames per 1000 observations
    assert LoopConfig().global_ba_lag(1_000) == 40
    with pytest.raises(ValueError, match="global_ba_lag_frames"):
        LoopConfig(global_ba_lag_frames=-1)
    with pytest.raises(ValueError, match="global_ba_lag_per_kobs"):
        LoopConfig(global_ba_lag_per_kobs=float("nan"))


def test_a_big_global_ba_lands_later_than_the_floor():
    m, scene, _ = _drifted_map(n_views=4, n_points=200)
    n_obs = len(global_ba.build_problem(m, scene.camera.K, 3).observations)
    closer = _closer(m, scene, global_ba_lag_frames=2, global_ba_lag_per_kobs=5000 / n_obs)  # 5 frames
    closer.submit_global_ba(loop_kf_id=3)
    assert [closer.tick() for _ in range(5)] == [False] * 4 + [True]
    assert closer.last_gba["lag_frames"] == 5 and closer.last_gba["frames"] == 5


def _grow(m, scene, obs, rng):
    """What tracking and local mapping do while a GBA runs: new keyframes and points, a local BA moving a
    member keyframe, a culled keyframe, an erased and a fused point. Returns the new keyframe and point ids."""
    n0 = len(m.keyframes)
    m.keyframes[n0 - 1].T_cam_world = _small_rigid(rng, 0.002, 0.005) @ m.keyframes[n0 - 1].T_cam_world
    new_kfs, new_pts = [], []
    for i in range(n0, n0 + 3):
        kf = m.add_keyframe(float(i), _small_rigid(rng) @ scene.T_cam_world(i), obs[i][0])
        new_kfs.append(kf.id)
        for k in range(0, len(obs[i][1]), 7):  # a few points of its own
            new_pts.append(m.add_point(scene.points_world[obs[i][1][k]] + rng.normal(size=3) * 0.01, kf, k).id)
    m.erase_keyframe(m.keyframes[2])
    members = sorted(m.points)
    m.erase_point(m.points[members[0]])
    m.replace_point(m.points[members[1]], m.points[members[2]])
    return new_kfs, new_pts


def test_a_map_that_grew_meanwhile_moves_rigidly_with_the_global_ba():
    rng = np.random.default_rng(1)
    m, scene, obs = _drifted_map()
    problem = global_ba.build_problem(m, scene.camera.K, 3)
    sol = global_ba.solve(problem)
    assert sol.ok
    new_kfs, new_pts = _grow(m, scene, obs, rng)
    parents = {new_kfs[0]: 5, new_kfs[1]: new_kfs[0], new_kfs[2]: 3}  # the spanning tree of the new ones
    before_T = {k: kf.T_cam_world.copy() for k, kf in m.keyframes.items()}
    before_X = {p: m.points[p].xyz.copy() for p in new_pts}
    ref_of = {p: m.points[p].ref_kf for p in new_pts}
    out = global_ba.apply_solution(m, sol, parents.get)

    gba_T = dict(zip(sol.kf_ids.tolist(), sol.poses))
    gba_X = dict(zip(sol.pt_ids.tolist(), sol.xyz))
    assert 2 not in m.keyframes and out["keyframes"] == len(m.keyframes) - 3
    for k, kf in m.keyframes.items():
        if k in gba_T:  # members take their GBA pose exactly, also the one a local BA moved meanwhile
            assert kf.T_cam_world.tobytes() == np.asarray(gba_T[k]).tobytes()
    members = [q for q in m.points if q in gba_X]
    assert len(members) > 100
    for q in members:
        assert m.points[q].xyz.tobytes() == np.asarray(gba_X[q]).tobytes()
    # new keyframes keep their pose relative to their parent: T_child_new T_parent_new^-1 = T_child_now T_parent_now^-1
    for k in new_kfs:
        par = parents[k]
        rel_now = before_T[k] @ _inv(before_T[par])
        rel_new = m.keyframes[k].T_cam_world @ _inv(m.keyframes[par].T_cam_world)
        np.testing.assert_allclose(rel_new, rel_now, atol=1e-12)
        assert not np.allclose(m.keyframes[k].T_cam_world, before_T[k], atol=1e-6)  # and they did move
    # new points keep their coordinates in their reference keyframe: X_new = T_ref_new^-1 T_ref_now X_now
    assert out["propagated_points"] == len(new_pts) and out["propagated_keyframes"] == 3
    for q in new_pts:
        r = ref_of[q]
        c_now = before_T[r][:3, :3] @ before_X[q] + before_T[r][:3, 3]
        T = m.keyframes[r].T_cam_world
        np.testing.assert_allclose(T[:3, :3] @ m.points[q].xyz + T[:3, 3], c_now, atol=1e-12)


def test_outliers_whose_observation_is_gone_are_not_erased_again():
    m, scene, _ = _drifted_map(n_views=4, n_points=200)
    sol = global_ba.solve(global_ba.build_problem(m, scene.camera.K, 2))
    # an outlier row for an observation the map no longer has: a point seen by 3 keyframes loses one of them
    p = next(q for q, mp in m.points.items() if len(mp.observations) >= 3)
    k = min(m.points[p].observations)
    m.erase_observation(m.points[p], m.keyframes[k])
    n_obs = len(m.points[p].observations)
    sol = BASolution(True, "ok", sol.kf_ids, sol.poses, sol.pt_ids, sol.xyz, np.array([[k, p]], np.int64), 1.0)
    out = global_ba.apply_solution(m, sol, lambda _k: None)
    assert out["outliers"] == 0 and p in m.points and len(m.points[p].observations) == n_obs


def test_a_new_keyframe_at_the_seam_is_reposed_on_the_points_the_gba_moved():
    """Its spanning-tree parent stayed put (the old side of a loop) but the points it sees moved: with the
    camera matrix, its correction is re-estimated from those points instead of copied from the parent."""
    m, scene, obs = _drifted_map(n_views=6)
    D = make_T(Rotation.from_rotvec([0.0, 0.01, 0.0]).as_matrix(), [0.05, -0.02, 0.03])  # world correction
    ids = np.array(sorted(m.keyframes), np.int64)
    poses = np.array([m.keyframes[k].T_cam_world if k == 0 else m.keyframes[k].T_cam_world @ _inv(D)
                      for k in ids.tolist()])
    scene_of = {}  # map point -> scene point
    for p, mp in m.points.items():
        k0, i0 = next(iter(mp.observations.items()))
        scene_of[p] = int(obs[k0][1][i0])
    # the GBA found the true points, in the corrected world
    pt_ids = np.array(sorted(m.points), np.int64)
    xyz = scene.points_world[[scene_of[p] for p in pt_ids.tolist()]] @ D[:3, :3].T + D[:3, 3]
    sol = BASolution(True, "ok", ids, poses, pt_ids, xyz, np.zeros((0, 2), np.int64), 1.0)
    # the new keyframe sees the mapped points it has in common with the others, at its tracked (uncorrected) pose
    kf = m.add_keyframe(6.0, scene.T_cam_world(6), obs[6][0])
    pt_of = {j: p for p, j in scene_of.items()}
    for k, j in enumerate(obs[6][1].tolist()):
        if j in pt_of:
            m.add_observation(m.points[pt_of[j]], kf, k)
    assert (kf.point_ids >= 0).sum() >= 50
    child = m.add_keyframe(7.0, scene.T_cam_world(7), obs[7][0])  # no GBA points: it follows keyframe 6
    rel_child = child.T_cam_world @ _inv(kf.T_cam_world)
    T_true_new = scene.T_cam_world(6) @ _inv(D)

    import copy

    m2 = copy.deepcopy(m)
    parents = {6: 0, 7: 6}
    global_ba.apply_solution(m2, sol, parents.get)  # without K: rigid with the parent, which did not move
    np.testing.assert_allclose(m2.keyframes[6].T_cam_world, scene.T_cam_world(6), atol=1e-12)
    out = global_ba.apply_solution(m, sol, parents.get, K=scene.camera.K)
    assert out["reposed_keyframes"] == 1
    def centre_error(T):
        return np.linalg.norm(_inv(T)[:3, 3] - _inv(T_true_new)[:3, 3])

    assert centre_error(m.keyframes[6].T_cam_world) < 0.05 * centre_error(scene.T_cam_world(6))
    np.testing.assert_allclose(m.keyframes[7].T_cam_world @ _inv(m.keyframes[6].T_cam_world), rel_child, atol=1e-12)
    assert out["propagated_keyframes"] == 2


def _se3(v):
    return make_T(Rotation.from_rotvec(np.asarray(v[:3]) * 0.5).as_matrix(), np.asarray(v[3:]))


_vec6 = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 12), data=st.data())
def test_corrections_keep_every_new_keyframe_rigid_to_its_parent(n, data):
    parents = {k: data.draw(st.integers(0, k - 1)) for k in range(1, n)}
    members = {0} | set(data.draw(st.sets(st.integers(1, n - 1))))
    now = {k: _se3(data.draw(_vec6)) for k in range(n)}
    gba = {k: _se3(data.draw(_vec6)) for k in members}
    gba[n + 5] = np.eye(4)  # a member culled meanwhile: ignored
    W = global_ba.keyframe_corrections(gba, now, parents.get)
    assert set(W) == set(range(n))
    new = {k: now[k] @ _inv(W[k]) for k in range(n)}
    for k in range(n):
        if k in members:
            np.testing.assert_allclose(new[k], gba[k], atol=1e-9)
        else:
            p = parents[k]
            np.testing.assert_allclose(new[k] @ _inv(new[p]), now[k] @ _inv(now[p]), atol=1e-9)


def test_a_keyframe_whose_chain_reaches_no_member_is_left_alone():
    now = {k: np.eye(4) for k in range(4)}
    W = global_ba.keyframe_corrections({0: np.eye(4)}, now, {1: 0, 2: 3, 3: 2}.get)  # 2 <-> 3: a cycle
    assert set(W) == {0, 1}
