"""Sim(3) essential-graph optimisation and global BA on synthetic loops with known truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeoexploreError
from geoexplore.geometry import Sim3, invert, make_T
from geoexplore.slam.backend import T_from_sim3, global_bundle_adjust, pose_graph_sim3, sim3_from_T

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 180.0], [0.0, 0.0, 1.0]])


def circle_truth(n=24, radius=5.0):
    """T_cam_world of n cameras on a circle, looking outwards-ish (yaw follows the tangent)."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), 0.0])
        # camera z along the tangent, y down (world z up)
        z = np.array([-np.sin(a), np.cos(a), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        R_wc = np.column_stack([x, y, z])
        poses.append(invert(make_T(R_wc, c)))
    return poses


def drifted(truth, scale_drift=0.02, yaw_drift=0.01):
    """Integrate the true relative motions with a shrinking scale and a yaw bias (monocular drift)."""
    est = [truth[0]]
    for k in range(1, len(truth)):
        T_rel = truth[k] @ invert(truth[k - 1])  # T_ck_ck-1
        T_rel = T_rel.copy()
        T_rel[:3, 3] *= (1.0 - scale_drift) ** k
        T_rel = make_T(Rotation.from_rotvec([0, yaw_drift, 0]).as_matrix(), np.zeros(3)) @ T_rel
        est.append(T_rel @ est[-1])
    return est


def centres(Ts):
    return np.array([invert(T)[:3, 3] for T in Ts])


def test_pose_graph_sim3_closes_a_scale_drift_loop():
    truth = circle_truth()
    n = len(truth)
    est = drifted(truth)
    # the loop: the last keyframe sees keyframe 0 again. The Sim3 solver would give its corrected pose: the
    # true pose, in the local (drifted) scale c at the end of the loop, i.e. S_cw = c * [R, t] of the truth.
    c = (1.0 - 0.02) ** (n - 1)
    Tt = truth[-1]
    corrected = {n - 1: Sim3(c, Tt[:3, :3], c * Tt[:3, 3])}
    kf = dict(enumerate(est))
    edges = [(k - 1, k) for k in range(1, n)]
    res = pose_graph_sim3(kf, edges, [(n - 1, 0)], corrected, fixed_kf_ids={0})
    assert res.ok and res.final_error < res.initial_error
    err_before = np.linalg.norm(centres(est) - centres(truth), axis=1)
    err_after = np.linalg.norm(centres([res.kf_poses[k] for k in range(n)]) - centres(truth), axis=1)
    assert err_after.max() < 0.25 * err_before.max()
    assert err_after[-1] < 0.05  # the loop is closed
    np.testing.assert_allclose(res.kf_poses[0], truth[0], atol=1e-6)  # the gauge keyframe stays
    assert abs(res.S_cw[n - 1].s / c - 1) < 0.05  # scale propagated along the chain


def test_pose_graph_without_loop_keeps_poses():
    truth = circle_truth(8)
    kf = dict(enumerate(truth))
    res = pose_graph_sim3(kf, [(k - 1, k) for k in range(1, 8)], [])
    assert res.ok and res.final_error < 1e-9
    for k in range(8):
        np.testing.assert_allclose(res.kf_poses[k], truth[k], atol=1e-6)


def test_sim3_pose_conversions_keep_the_camera_centre():
    T = invert(make_T(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), [1.0, 2.0, 3.0]))
    S = sim3_from_T(T)
    np.testing.assert_allclose(T_from_sim3(S), T)
    S2 = Sim3(2.0, S.R, 2.0 * S.t)  # same camera in a map twice as large
    np.testing.assert_allclose(T_from_sim3(S2), T)


def test_pose_graph_rejects_unknown_edges():
    truth = circle_truth(4)
    with pytest.raises(GeoexploreError, match="unknown"):
        pose_graph_sim3(dict(enumerate(truth)), [(0, 9)], [])


def test_global_ba_refines_after_pose_graph():
    rng = np.random.default_rng(0)
    truth = circle_truth(12, radius=3.0)
    P = rng.uniform([-8, -8, -1.5], [8, 8, 1.5], (2500, 3))
    P = P[np.linalg.norm(P[:, :2], axis=1) > 4.5]  # a ring of points outside the circle
    obs = []
    for i, T in enumerate(truth):
        pc = P @ T[:3, :3].T + T[:3, 3]
        uv = np.column_stack([400 * pc[:, 0] / pc[:, 2] + 320, 400 * pc[:, 1] / pc[:, 2] + 180])
        ok = (pc[:, 2] > 0.3) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 360)
        for j in np.flatnonzero(ok):
            obs.append((i, int(j), *(uv[j] + rng.normal(size=2) * 0.5), 0))
    seen = {o[1] for o in obs}
    pts = {j: P[j] + rng.normal(size=3) * 0.05 for j in seen}
    kf = {i: (T if i < 2 else make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.005).as_matrix(),
                                      rng.normal(size=3) * 0.03) @ T) for i, T in enumerate(truth)}
    res = global_bundle_adjust(kf, pts, obs, K)
    assert res.ok and res.final_rms_px < 0.8 < res.initial_rms_px
    assert res.extra["fixed_kf_ids"] == {0, 1}
    before = np.linalg.norm(centres([kf[i] for i in range(12)]) - centres(truth), axis=1)
    after = np.linalg.norm(centres([res.kf_poses[i] for i in range(12)]) - centres(truth), axis=1)
    assert after.max() < 0.03 and after.mean() < 0.5 * before.mean()
