"""The numba pose-only solver against the GTSAM reference (``optimize_pose(solver=...)``)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import SlamError
from geoexplore.geometry import invert, make_T, rotation_angle
from geoexplore.slam import backend
from geoexplore.slam import pose_kernels as pk
from geoexplore.slam.backend import optimize_pose

K = np.array([[420.0, 0.0, 320.0], [0.0, 410.0, 180.0], [0.0, 0.0, 1.0]])
W, H = 640, 360


def random_problem(seed, n, noise_px, outlier_frac, init_rot=0.05, init_trans=0.1):
    """A camera at a random pose, n points in its view at 1-10 m, pixel noise sigma = noise_px * 1.2**level.

    Returns the true T_cam_world, a perturbed initial pose, points, observations, levels and the
    gross-outlier flags (moved 25-80 sigma away).
    """
    rng = np.random.default_rng(seed)
    T = make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.8).as_matrix(), rng.normal(size=3) * 2.0)
    depth = rng.uniform(1.0, 10.0, n)
    uv_true = np.column_stack([rng.uniform(5, W - 5, n), rng.uniform(5, H - 5, n)])
    rays = np.column_stack([(uv_true[:, 0] - K[0, 2]) / K[0, 0], (uv_true[:, 1] - K[1, 2]) / K[1, 1], np.ones(n)])
    pc = rays * depth[:, None]
    T_wc = invert(T)
    P = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
    lv = rng.integers(0, 8, n)
    sig = 1.2 ** lv
    uv = uv_true + rng.normal(size=(n, 2)) * noise_px * sig[:, None]
    out = rng.random(n) < outlier_frac
    ang = rng.uniform(0, 2 * np.pi, out.sum())
    rad = rng.uniform(25, 80, out.sum()) * sig[out]
    uv[out] += np.column_stack([np.cos(ang), np.sin(ang)]) * rad[:, None]
    d = make_T(Rotation.from_rotvec(rng.normal(size=3) * init_rot).as_matrix(), rng.normal(size=3) * init_trans)
    return T, d @ T, P, uv, lv, out


def rot_trans_diff(Ta, Tb):
    """Rotation angle between the poses (rad) and translation difference relative to the camera distance."""
    dr = rotation_angle(Ta[:3, :3] @ Tb[:3, :3].T)
    scale = max(1.0, np.linalg.norm(invert(Ta)[:3, 3]))
    return dr, np.linalg.norm(invert(Ta)[:3, 3] - invert(Tb)[:3, 3]) / scale


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(30, 500), outlier_frac=st.sampled_from([0.0, 0.1, 0.3]))
def test_numba_and_gtsam_agree_on_noise_free_data(seed, n, outlier_frac):
    T, T0, P, uv, lv, out = random_problem(seed, n, 0.0, outlier_frac)
    ref = optimize_pose(T0, P, uv, lv, K, solver="gtsam")
    res = optimize_pose(T0, P, uv, lv, K, solver="numba")
    assert res.ok == ref.ok and res.reason == ref.reason
    dr, dt = rot_trans_diff(res.T_cam_world, ref.T_cam_world)
    assert dr < 1e-6 and dt < 1e-6
    np.testing.assert_array_equal(res.inlier_mask, ref.inlier_mask)
    assert res.n_inliers == ref.n_inliers
    if ref.ok:  # and both found the truth, with every gross outlier out
        dr, dt = rot_trans_diff(res.T_cam_world, T)
        assert dr < 1e-6 and dt < 1e-6
        assert not res.inlier_mask[out].any() and res.inlier_mask[~out].all()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(30, 500), noise_px=st.floats(0.3, 2.0),
       outlier_frac=st.sampled_from([0.0, 0.1, 0.3, 0.45]))
def test_numba_and_gtsam_agree_on_noisy_data(seed, n, noise_px, outlier_frac):
    T, T0, P, uv, lv, out = random_problem(seed, n, noise_px, outlier_frac)
    ref = optimize_pose(T0, P, uv, lv, K, solver="gtsam")
    res = optimize_pose(T0, P, uv, lv, K, solver="numba")
    assert res.ok == ref.ok and res.reason == ref.reason
    dr, dt = rot_trans_diff(res.T_cam_world, ref.T_cam_world)
    assert dr < 1e-4 and dt < 1e-4
    # the same LM steps give poses equal to ~1e-12, so a chi2 value would have to lie within
    # ~1e-10 of 5.991 to be classified differently: the masks must be identical
    np.testing.assert_array_equal(res.inlier_mask, ref.inlier_mask)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(30, 300), noise_px=st.sampled_from([0.0, 1.0]),
       robust=st.booleans(), iterations=st.integers(1, 10))
def test_one_lm_run_takes_gtsams_steps(seed, n, noise_px, robust, iterations):
    """A single LM run: the same number of successful steps as GTSAM's optimizer and the same pose."""
    import gtsam

    T, T0, P, uv, lv, out = random_problem(seed, n, noise_px, 0.2, init_rot=0.1, init_trans=0.3)
    inv_sigma = backend.level_inv_sigma(lv, 1.2)
    prob = backend._PoseOnlyProblem(K, P, uv, inv_sigma, backend.HUBER_2DOF)
    prob.robust = robust
    key = gtsam.symbol("x", 0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * n), [key], prob.error_function))
    values = gtsam.Values()
    pose0 = backend._pose3_from_T_cam_world(T0)
    values.insert(key, pose0)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    T_ref = opt.optimize().atPose3(key).matrix()
    T_wc0 = pose0.matrix()
    cam = np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]])
    R, t, status, iters = pk.pose_lm(np.ascontiguousarray(T_wc0[:3, :3]), T_wc0[:3, 3].copy(), P, uv, inv_sigma,
                                     np.ones(n, bool), cam, backend.HUBER_2DOF, robust, iterations)
    assert status == pk.STATUS_OK
    assert iters == opt.iterations()
    np.testing.assert_allclose(R, T_ref[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t, T_ref[:3, 3], atol=1e-9 * max(1.0, np.abs(T_ref[:3, 3]).max()))
    np.testing.assert_allclose(pk.pose_chi2(R, t, P, uv, inv_sigma, cam), prob.chi2(T_ref), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("solver", backend.POSE_SOLVERS)
def test_too_few_points_is_falsy_with_reason(solver):
    T, T0, P, uv, lv, _ = random_problem(1, 8, 0.5, 0.0)
    r = optimize_pose(T0, P, uv, lv, K, solver=solver)
    assert not r and "correspondences" in r.reason
    np.testing.assert_array_equal(r.T_cam_world, T0)
    assert r.inlier_mask.shape == (8,) and not r.inlier_mask.any()


def test_degenerate_problems_fail_the_same_way():
    """All points behind the camera, or all gross outliers, or one repeated point: both solvers say why alike."""
    T, T0, P, uv, lv, _ = random_problem(2, 40, 0.5, 0.0)
    Tw = invert(T)
    behind = (P - Tw[:3, 3]) @ Tw[:3, :3]  # camera frame
    behind[:, 2] *= -1
    cases = {
        "behind": (behind @ Tw[:3, :3].T + Tw[:3, 3], uv),
        "outliers": (P, uv + 500.0),
        "one point": (np.repeat(P[:1], 40, axis=0), np.repeat(uv[:1], 40, axis=0)),
    }
    for name, (Pc, uvc) in cases.items():
        ref = optimize_pose(T0, Pc, uvc, lv, K, solver="gtsam")
        res = optimize_pose(T0, Pc, uvc, lv, K, solver="numba")
        assert (bool(res), res.reason, res.n_inliers) == (bool(ref), ref.reason, ref.n_inliers), name
        np.testing.assert_array_equal(res.inlier_mask, ref.inlier_mask)
        dr, dt = rot_trans_diff(res.T_cam_world, ref.T_cam_world)
        # one repeated point leaves 4 of the 6 directions to the damping lambda I alone (condition
        # ~1e10), so rounding differences of the two Cholesky solves show up at ~1e-6
        tol = 1e-4 if name == "one point" else 1e-9
        assert dr < tol and dt < tol, name
    assert not optimize_pose(T0, *cases["behind"], lv, K)
    assert not optimize_pose(T0, *cases["outliers"], lv, K)


def test_bad_solver_name_is_one_line_error():
    T, T0, P, uv, lv, _ = random_problem(3, 20, 0.5, 0.0)
    with pytest.raises(SlamError, match="solver must be one of") as e:
        optimize_pose(T0, P, uv, lv, K, solver="g2o")
    assert "\n" not in str(e.value)


def test_warmup_compiles_and_the_kernel_is_deterministic():
    pk.warmup()
    T, T0, P, uv, lv, _ = random_problem(4, 200, 1.0, 0.2)
    a = optimize_pose(T0, P, uv, lv, K)
    b = optimize_pose(T0, P, uv, lv, K)
    assert a.ok and np.array_equal(a.T_cam_world, b.T_cam_world) and np.array_equal(a.inlier_mask, b.inlier_mask)
