"""Loop closing: consistency groups, and a drifted map of rendered views that revisits its start."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.geometry import ARDRONE_FRONT, Sim3, invert, make_T
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.slam.loop_closing import LoopDetector


def test_loop_detector_needs_consecutive_consistent_groups():
    d = LoopDetector(consistency=3)
    assert d.update({5: {4, 6}}) == []  # group {4,5,6}, consistency 0
    assert d.update({6: {5, 7}}) == []  # shares 5/6: 1
    assert d.update({7: {6, 8}}) == []  # 2
    assert d.update({8: {7, 9}}) == [8]  # 3 -> enough
    # an unrelated group starts over
    assert d.update({30: {31}}) == []
    assert d.update({31: {30}}) == []
    d.reset()
    assert d.groups == []


def body_pose(x, y, z, yaw_deg):
    return make_T(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), [x, y, z])


def drift(k):
    """World drift of keyframe k: the scale shrinks 1.5 % and the heading turns 0.4 deg per keyframe."""
    return Sim3(1.0 - 0.015 * k, Rotation.from_euler("z", 0.4 * k, degrees=True).as_matrix(),
                np.array([0.01 * k, -0.005 * k, 0.0]))


@pytest.fixture(scope="module")
def room_renderer():
    pytest.importorskip("trimesh")
    from geoexplore.sim import load_world, make_renderer

    r = make_renderer(load_world("room"), ARDRONE_FRONT)
    yield r
    r.close()


def build_drifted_loop(renderer, closer_factory, n_loop=16, n_revisit=6, radius=1.2):
    """Keyframes on a circle looking outwards, then again over the first ones; points from the rendered depth.

    Keyframe k's pose and the points it creates carry the drift D_k (a Sim(3) of the world), so each
    keyframe is consistent with its recent neighbours but the revisit is far off the start. Points are
    shared only with the 2 previous keyframes (as tracking against the local map would), so the revisit
    creates duplicates of the start's points: the loop to close.
    """
    from scipy.spatial import cKDTree

    from geoexplore.slam import backend
    from geoexplore.slam.map import Map
    from geoexplore.slam.orb import OrbExtractor

    K = renderer.camera.K
    ex = OrbExtractor()
    m = Map()
    closer = closer_factory(m, K)
    truth, results = {}, []
    created: dict[int, tuple] = {}  # kf -> (truth xyz array, point ids)
    for k in range(n_loop + n_revisit):
        yaw = 360.0 * k / n_loop
        a = np.radians(yaw)
        T_wc = body_pose(radius * np.cos(a), radius * np.sin(a), 1.3, yaw) @ T_BODY_CAM
        fr = renderer.render(T_wc)
        f = ex(fr.grey)
        D = drift(k)
        T_drift = backend.T_from_sim3(backend.sim3_from_T(invert(T_wc)) @ D.inverse())
        kf = m.add_keyframe(float(k), T_drift, f)
        truth[kf.id] = invert(T_wc)
        u = np.round(f.uv[:, 0]).astype(int)
        v = np.round(f.uv[:, 1]).astype(int)
        ok = (u >= 2) & (v >= 2) & (u < renderer.camera.width - 2) & (v < renderer.camera.height - 2)
        z = np.zeros(len(f))
        for i in np.flatnonzero(ok):
            patch = fr.depth[v[i] - 2: v[i] + 3, u[i] - 2: u[i] + 3]
            if patch.min() > 0 and patch.max() - patch.min() < 0.03 * patch.min():
                z[i] = fr.depth[v[i], u[i]]
        good = np.flatnonzero(z > 0)
        pc = np.column_stack([(f.uv[good, 0] - K[0, 2]) / K[0, 0], (f.uv[good, 1] - K[1, 2]) / K[1, 1],
                              np.ones(len(good))]) * z[good, None]
        pw = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
        recent = [created[j] for j in (k - 1, k - 2) if j in created]
        xyz_r = np.concatenate([r[0] for r in recent]) if recent else np.zeros((0, 3))
        ids_r = np.concatenate([r[1] for r in recent]) if recent else np.zeros(0, int)
        tree = cKDTree(xyz_r) if len(xyz_r) else None
        mine_xyz, mine_ids = [], []
        for i, p in zip(good.tolist(), pw):
            if tree is not None:
                dist, j = tree.query(p)
                pid = int(ids_r[j])
                if dist < 0.02 and pid in m.points and kf.id not in m.points[pid].observations:
                    m.add_observation(m.points[pid], kf, i)
                    continue
            mp = m.add_point(D.apply(p[None])[0], kf, i)
            mine_xyz.append(p)
            mine_ids.append(mp.id)
        created[k] = (np.array(mine_xyz).reshape(-1, 3), np.array(mine_ids, int))
        for pid in set(kf.point_ids[kf.point_ids >= 0].tolist()):
            if pid in m.points:
                m.update_point(m.points[pid])
        m.update_connections(kf)
        results.append(closer.process(kf))
    return m, closer, truth, results


def centre(T):
    return invert(T)[:3, 3]


@pytest.mark.parametrize("global_ba", [False])
def test_loop_closer_closes_a_drifted_loop(room_renderer, global_ba):
    from geoexplore.slam.loop_closing import LoopCloser, LoopConfig

    cfg = LoopConfig(global_ba=global_ba)
    m, closer, truth, results = build_drifted_loop(room_renderer, lambda m, K: LoopCloser(m, K, cfg))
    closed = [r for r in results if r]
    assert len(closed) == 1, [r.reason for r in results]
    r = closed[0]
    assert r.loop_kf_id <= 3 and r.kf_id >= 16
    # camera-frame coordinates of keyframe k are s_k times the true ones, so S_cur_loop has scale s_cur / s_loop
    assert r.S_cur_loop.s == pytest.approx(drift(r.kf_id).s / drift(r.loop_kf_id).s, rel=0.03)
    assert r.n_matches >= 40
    # keyframe centres after the correction, against the truth (keyframe 0 has no drift and anchors both)
    err = {k: np.linalg.norm(centre(kf.T_cam_world) - centre(truth[k])) for k, kf in m.keyframes.items()}
    before = {k: np.linalg.norm(centre(backend_T_drift(truth[k], k)) - centre(truth[k])) for k in m.keyframes}
    late = [k for k in m.keyframes if k >= 12 and k <= r.kf_id]
    assert max(err[k] for k in late) < 0.35 * max(before[k] for k in late)
    assert err[r.kf_id] < 0.1
    # the revisit's duplicated points were fused into the start's
    loop_pts = [p for p in m.keyframes[r.kf_id].point_ids.tolist() if p >= 0 and p in m.points]
    assert sum(1 for p in loop_pts if min(m.points[p].observations) <= 3) >= 40
    assert closer.loops == 1 and closer.loop_edges


def backend_T_drift(T_cw_true, k):
    from geoexplore.slam import backend

    return backend.T_from_sim3(backend.sim3_from_T(T_cw_true) @ drift(k).inverse())


def test_loop_closer_indexes_keyframes_and_forgets_culled_ones():
    from geoexplore.slam.loop_closing import LoopCloser
    from geoexplore.slam.map import Map
    from geoexplore.slam.orb import OrbFeatures

    rng = np.random.default_rng(0)
    m = Map()
    closer = LoopCloser(m, np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]]))
    kfs = []
    for k in range(3):
        n = 200
        uv = rng.uniform([0, 0], [640, 360], (n, 2))
        f = OrbFeatures(uv, uv, np.zeros(n, np.int32), np.zeros(n), np.zeros(n),
                        rng.integers(0, 256, (n, 32), dtype=np.uint8))
        kfs.append(m.add_keyframe(float(k), np.eye(4), f))
        res = closer.process(kfs[-1])
        assert not res and "too few keyframes" in res.reason
    assert closer.database.ids() == [0, 1, 2]
    m.erase_keyframe(kfs[1])
    closer.process(kfs[2])  # re-processing is harmless and syncs the database with the map
    assert closer.database.ids() == [0, 2]
