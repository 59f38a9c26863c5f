"""GTSAM back end: pose-only optimisation and local bundle adjustment on synthetic scenes with known truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeoexploreError
from geoexplore.geometry import invert, make_T, rotation_angle
from geoexplore.slam.backend import local_bundle_adjust, optimize_pose

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 180.0], [0.0, 0.0, 1.0]])


def project(T_cam_world, P):
    pc = P @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    return np.column_stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]]), pc


def pose_scene(rng, n=300, outlier_frac=0.2, noise=True):
    P = rng.uniform([-3, -2, 4], [3, 2, 8], (n, 3))
    T = make_T(Rotation.from_rotvec([0.1, -0.05, 0.02]).as_matrix(), [0.2, 0.1, -0.1])
    uv, _ = project(T, P)
    lv = rng.integers(0, 8, n)
    if noise:
        uv = uv + rng.normal(size=(n, 2)) * 1.2 ** lv[:, None]
    out = rng.random(n) < outlier_frac
    # gross outliers: 20-60 px away, far beyond chi2 5.991 at any level used here
    ang = rng.uniform(0, 2 * np.pi, out.sum())
    rad = rng.uniform(20, 60, out.sum()) * 1.2 ** lv[out]
    uv[out] += np.column_stack([np.cos(ang), np.sin(ang)]) * rad[:, None]
    T0 = make_T(Rotation.from_rotvec([0.13, -0.03, 0.0]).as_matrix(), [0.3, 0.05, -0.2])
    return T, T0, P, uv, lv, out


def pose_error(Ta, Tb):
    return np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]), np.degrees(rotation_angle(Ta[:3, :3] @ Tb[:3, :3].T))


def test_optimize_pose_noise_free_is_exact():
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(0), outlier_frac=0.0, noise=False)
    r = optimize_pose(T0, P, uv, lv, K)
    assert r and r.n_inliers == len(P)
    dt, dr = pose_error(r.T_cam_world, T)
    assert dt < 1e-6 and dr < 1e-6


def test_optimize_pose_rejects_outliers_by_chi2():
    T, T0, P, uv, lv, out = pose_scene(np.random.default_rng(1))
    r = optimize_pose(T0, P, uv, lv, K)
    assert r.ok and r.reason == "ok"
    dt, dr = pose_error(r.T_cam_world, T)
    assert dt < 0.03 and dr < 0.3
    assert not r.inlier_mask[out].any()  # every gross outlier rejected
    assert r.inlier_mask[~out].mean() > 0.9  # ~95 % of inliers pass a 95 % chi-square test
    assert r.n_inliers == int(r.inlier_mask.sum())


def test_optimize_pose_without_rejection_is_worse():
    """The chi2 rounds matter: one plain least-squares round is pulled by the outliers."""
    T, T0, P, uv, lv, out = pose_scene(np.random.default_rng(2), outlier_frac=0.3)
    good = optimize_pose(T0, P, uv, lv, K)
    plain = optimize_pose(T0, P, uv, lv, K, rounds=1, robust_rounds=0, chi2=np.inf)
    assert pose_error(good.T_cam_world, T)[0] < 0.5 * pose_error(plain.T_cam_world, T)[0]


def test_optimize_pose_agrees_with_gtsam_projection_factors():
    """The vectorised factor and GTSAM's own GenericProjectionFactorCal3_S2 reach the same least-squares pose."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(3), n=80, outlier_frac=0.0)
    r = optimize_pose(T0, P, uv, lv, K, rounds=1, robust_rounds=0, chi2=np.inf)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    Twc0 = invert(T0)
    v.insert(X(0), gtsam.Pose3(Twc0))
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    for j in range(len(P)):
        g.add(gtsam.GenericProjectionFactorCal3_S2(uv[j], gtsam.noiseModel.Isotropic.Sigma(2, 1.2 ** lv[j]),
                                                   X(0), L(j), cal))
        g.add(gtsam.NonlinearEqualityPoint3(L(j), P[j]))
        v.insert(L(j), P[j])
    ref = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    dt, dr = pose_error(r.T_cam_world, invert(ref.atPose3(X(0)).matrix()))
    assert dt < 1e-5 and dr < 1e-4


def test_optimize_pose_points_behind_camera_are_outliers():
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(4), outlier_frac=0.0)
    P = P.copy()
    P[:10, 2] = -P[:10, 2]  # behind the camera
    r = optimize_pose(T0, P, uv, lv, K)
    assert r.ok and not r.inlier_mask[:10].any()


def test_optimize_pose_too_few_points_is_falsy():
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(5), n=6)
    r = optimize_pose(T0, P, uv, lv, K)
    assert not r and "correspondences" in r.reason
    np.testing.assert_array_equal(r.T_cam_world, T0)


def test_optimize_pose_bad_shapes_raise():
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(6), n=20)
    with pytest.raises(GeoexploreError, match="keypoints_uv"):
        optimize_pose(T0, P, uv[:, :1], lv, K)
    with pytest.raises(GeoexploreError, match="same length"):
        optimize_pose(T0, P, uv[:-1], lv, K)
    with pytest.raises(GeoexploreError, match="K"):
        optimize_pose(T0, P, uv, lv, np.eye(2))


# ---------------------------------------------------------------------------------------------------
def ba_scene(rng, nk=6, n=300, pix_noise=0.0, outlier_frac=0.0):
    P = rng.uniform([-4, -3, 4], [4, 3, 10], (n, 3))
    poses = {i: invert(make_T(Rotation.from_rotvec([0, 0.03 * i, 0]).as_matrix(), [0.3 * i, 0.02 * i, 0]))
             for i in range(nk)}
    obs, bad = [], set()
    for i, T in poses.items():
        uv, _ = project(T, P)
        for j in range(n):
            if 0 <= uv[j, 0] < 640 and 0 <= uv[j, 1] < 360:
                lv = int(rng.integers(0, 3))
                u = uv[j] + rng.normal(size=2) * pix_noise * 1.2 ** lv
                if rng.random() < outlier_frac:
                    u = u + rng.choice([-1, 1], 2) * rng.uniform(15, 40, 2)
                    bad.add((i, j))
                obs.append((i, j, float(u[0]), float(u[1]), lv))
    pert = {i: T if i < 2 else make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.01).as_matrix(),
                                        rng.normal(size=3) * 0.05) @ T for i, T in poses.items()}
    pts = {j: P[j] + rng.normal(size=3) * 0.05 for j in range(n)}
    return poses, P, pert, pts, obs, bad


def test_local_ba_recovers_truth_and_keeps_gauge():
    poses, P, pert, pts, obs, _ = ba_scene(np.random.default_rng(10))
    r = local_bundle_adjust(pert, {0, 1}, pts, obs, K)
    assert r.ok
    assert r.final_rms_px < 1e-3 < r.initial_rms_px
    for i in (0, 1):  # fixed keyframes: bit for bit unchanged
        np.testing.assert_array_equal(r.kf_poses[i], pert[i])
    for i in poses:
        dt, dr = pose_error(r.kf_poses[i], poses[i])
        assert dt < 1e-4 and dr < 1e-3
    err = np.array([np.linalg.norm(r.point_xyz[j] - P[j]) for j in range(len(P))])
    assert np.median(err) < 1e-4
    assert not r.outlier_observations


def test_local_ba_marks_outliers_and_reduces_error():
    poses, P, pert, pts, obs, bad = ba_scene(np.random.default_rng(11), pix_noise=1.0, outlier_frac=0.05)
    r = local_bundle_adjust(pert, {0, 1}, pts, obs, K)
    assert r.ok and r.final_rms_px < r.initial_rms_px
    assert len(bad & r.outlier_observations) >= 0.95 * len(bad)
    for i in poses:
        assert pose_error(r.kf_poses[i], poses[i])[0] < 0.03


def test_local_ba_adds_oldest_keyframes_to_fix_the_gauge():
    poses, P, pert, pts, obs, _ = ba_scene(np.random.default_rng(12), nk=4, n=150)
    r = local_bundle_adjust(pert, set(), pts, obs, K)
    assert r.ok and r.extra["fixed_kf_ids"] == {0, 1}
    np.testing.assert_array_equal(r.kf_poses[0], pert[0])
    r1 = local_bundle_adjust(pert, {3}, pts, obs, K)
    assert r1.extra["fixed_kf_ids"] == {0, 3}


def test_local_ba_rejects_unknown_ids_and_handles_empty():
    poses, P, pert, pts, obs, _ = ba_scene(np.random.default_rng(13), nk=3, n=50)
    with pytest.raises(GeoexploreError, match="unknown"):
        local_bundle_adjust(pert, {0}, pts, obs + [(99, 0, 1.0, 1.0, 0)], K)
    r = local_bundle_adjust(pert, {0}, pts, [], K)
    assert not r and r.reason == "no observations"


def test_local_ba_takes_point_arrays_as_the_dict():
    poses, P, pert, pts, obs, _ = ba_scene(np.random.default_rng(14), nk=4, n=120, pix_noise=0.5)
    ids = np.array(sorted(pts, reverse=True))  # any order: the result comes back sorted by id
    r_dict = local_bundle_adjust(pert, {0, 1}, pts, obs, K)
    r_rows = local_bundle_adjust(pert, {0, 1}, (ids, np.array([pts[j] for j in ids])), obs, K)
    out_ids, out_xyz = r_rows.extra["point_rows"]
    assert list(out_ids) == sorted(pts)
    for j, X in zip(out_ids.tolist(), out_xyz):
        np.testing.assert_array_equal(X, r_dict.point_xyz[j])
        np.testing.assert_array_equal(r_rows.point_xyz[j], r_dict.point_xyz[j])
    for i in pert:
        np.testing.assert_array_equal(r_rows.kf_poses[i], r_dict.kf_poses[i])


@pytest.mark.parametrize("bad, match", [
    ("nan", r"point_xyz\[7\] has non-finite"),
    ("shape", r"point_xyz\[7\] must be \(3,\)"),
    ("duplicate", "the id 7 twice"),
])
def test_local_ba_names_the_bad_point(bad, match):
    poses, P, pert, pts, obs, _ = ba_scene(np.random.default_rng(15), nk=3, n=20)
    if bad == "nan":
        pts[7] = np.array([np.nan, 0.0, 5.0])
    elif bad == "shape":
        pts[7] = np.zeros(2)
    with pytest.raises(GeoexploreError, match=match):
        if bad == "duplicate":
            ids = np.array(list(pts) + [7])
            local_bundle_adjust(pert, {0, 1}, (ids, np.array([pts[j] for j in ids])), obs, K)
        else:
            local_bundle_adjust(pert, {0, 1}, pts, obs, K)


@pytest.mark.parametrize("solver", ["numba", "gtsam"])
def test_optimize_pose_skips_rounds_that_would_repeat(monkeypatch, solver):
    """A round with the previous round's kernel and inliers is skipped, and the pose is that of running it."""
    if solver == "gtsam":
        import gtsam as owner

        name = "LevenbergMarquardtOptimizer"
    else:
        from geoexplore.slam import pose_kernels as owner

        name = "pose_lm"
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(3), outlier_frac=0.0, noise=False)
    runs = []
    real = getattr(owner, name)

    def counting(*args):
        runs.append(1)
        return real(*args)

    monkeypatch.setattr(owner, name, counting)
    res4 = optimize_pose(T0, P, uv, lv, K, rounds=4, robust_rounds=2, solver=solver)
    n4 = len(runs)
    # exact data: no observation changes class, so rounds 1 and 3 repeat rounds 0 and 2
    assert res4.ok and res4.n_inliers == len(P)
    assert n4 == 2
    # the same pose as the two rounds that ran, bit for bit
    res2 = optimize_pose(T0, P, uv, lv, K, rounds=2, robust_rounds=1, solver=solver)
    assert np.array_equal(res4.T_cam_world, res2.T_cam_world)
    assert np.array_equal(res4.inlier_mask, res2.inlier_mask)
    # with outliers the classification changes after the first round: more rounds run
    T, T0, P, uv, lv, _ = pose_scene(np.random.default_rng(4), outlier_frac=0.3, noise=True)
    runs.clear()
    res = optimize_pose(T0, P, uv, lv, K, rounds=4, robust_rounds=2, solver=solver)
    assert res.ok and len(runs) >= 3
