"""Sim3Solver: recovers known similarities between two cameras from matched map points with outliers."""

import numpy as np
import pytest
from hypothesis import assume, given, reject, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeoexploreError
from geoexplore.geometry import Sim3, rotation_angle
from geoexplore.slam.sim3_solver import estimate_sim3, optimize_sim3

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 180.0], [0.0, 0.0, 1.0]])


def proj(P):
    return np.column_stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]])


def scene(rng, S12: Sim3, n=120, outlier_frac=0.3, noise_px=0.5):
    """Points in camera 1 in front of it, mapped into camera 2 by S12^-1 (so P1 = S12(P2))."""
    for _ in range(50):
        P1 = rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (n, 3))
        P2 = S12.inverse().apply(P1)
        if (P2[:, 2] > 0.5).all():
            break
    else:
        reject()  # hypothesis draws another transform; a pytest.skip here skipped the whole property test
    uv1 = proj(P1) + rng.normal(size=(n, 2)) * noise_px
    uv2 = proj(P2) + rng.normal(size=(n, 2)) * noise_px
    out = rng.random(n) < outlier_frac
    perm = rng.permutation(np.flatnonzero(out))
    P2 = P2.copy()
    P2[out] = P2[perm] + rng.normal(size=(len(perm), 3)) * 0.5  # wrong associations
    uv2 = uv2.copy()
    uv2[out] = uv2[perm]
    lv = np.zeros(n, int)
    return P1, P2, uv1, uv2, lv, out


def check(res, S12, tol_s=0.02, tol_deg=0.5, tol_t=0.05):
    assert res.ok, res.reason
    assert abs(res.S12.s / S12.s - 1) < tol_s
    assert np.degrees(rotation_angle(res.S12.R @ S12.R.T)) < tol_deg
    assert np.linalg.norm(res.S12.t - S12.t) < tol_t * max(1.0, np.linalg.norm(S12.t))


def test_sim3_solver_recovers_scale_drift_with_outliers():
    rng = np.random.default_rng(0)
    S12 = Sim3(0.6, Rotation.from_rotvec([0.05, 0.4, -0.1]).as_matrix(), np.array([0.3, -0.1, 0.5]))
    P1, P2, uv1, uv2, lv, out = scene(rng, S12)
    res = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=rng)
    check(res, S12)
    assert not res.inlier_mask[out].any()
    assert res.inlier_mask[~out].mean() > 0.9


@settings(max_examples=25, deadline=None)
@given(s=st.floats(0.3, 3.0), rv=st.tuples(*[st.floats(-0.5, 0.5)] * 3), t=st.tuples(*[st.floats(-1, 1)] * 3),
       seed=st.integers(0, 2**31 - 1))
def test_sim3_solver_recovers_random_similarities(s, rv, t, seed):
    rng = np.random.default_rng(seed)
    S12 = Sim3(s, Rotation.from_rotvec(rv).as_matrix(), np.array(t))
    P1, P2, uv1, uv2, lv, out = scene(rng, S12, n=80, outlier_frac=0.25, noise_px=0.0)
    res = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=rng)
    if not res.inlier_mask[out].any():
        check(res, S12, tol_s=1e-6, tol_deg=1e-4, tol_t=1e-6)  # noise-free: exact on a clean inlier set
    else:
        # A wrong association can reproject within the chi-square bound in both images (seed 256 of
        # hypothesis: 1.2 m off in 3-D, along both rays), and ORB-SLAM's test, which this is, cannot tell.
        # Then the refit on the inliers is off by its weight: one such point ~1 m off among ~60 moves the
        # fit by ~2 cm (hypothesis seeds 27 and 42: 2.3 and 1.5 cm), so the noisy scene's tolerances apply.
        assert res.inlier_mask[out].sum() <= 0.1 * out.sum() + 1
        check(res, S12, tol_s=2e-2, tol_deg=0.5, tol_t=5e-2)
    assert res.inlier_mask[~out].all()


def test_sim3_solver_fails_cleanly():
    rng = np.random.default_rng(1)
    S12 = Sim3(1.0, np.eye(3), np.zeros(3))
    P1, P2, uv1, uv2, lv, _ = scene(rng, S12, n=10, outlier_frac=0.0)
    res = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=rng)
    assert not res and "matches" in res.reason
    # all wrong associations: no hypothesis gathers 20 inliers
    P1, P2, uv1, uv2, lv, _ = scene(rng, S12, n=60, outlier_frac=0.0)
    perm = rng.permutation(60)
    res = estimate_sim3(P1, P2[perm] + 1.0, uv1, uv2[perm], lv, lv, K, rng=rng)
    assert not res and "inliers" in res.reason
    with pytest.raises(GeoexploreError):
        estimate_sim3(P1, P2[:-1], uv1, uv2, lv, lv, K)


def test_sim3_solver_is_deterministic_for_a_seed():
    S12 = Sim3(1.3, Rotation.from_rotvec([0.1, -0.2, 0.0]).as_matrix(), np.array([0.2, 0.0, -0.3]))
    P1, P2, uv1, uv2, lv, _ = scene(np.random.default_rng(2), S12)
    a = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=5)
    b = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=5)
    np.testing.assert_array_equal(a.S12.matrix(), b.S12.matrix())
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


def test_fixed_scale_gives_a_rigid_transform():
    rng = np.random.default_rng(3)
    S12 = Sim3(1.0, Rotation.from_rotvec([0.0, 0.3, 0.1]).as_matrix(), np.array([0.2, 0.1, -0.2]))
    P1, P2, uv1, uv2, lv, out = scene(rng, S12, outlier_frac=0.2)
    res = estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=rng, fix_scale=True)
    assert res.ok and res.S12.s == 1.0
    check(res, S12)


def _depth_noise(rng, P, frac):
    """Move each point along its camera ray by a random fraction of its depth: a monocular map's error."""
    return P * (1 + rng.normal(size=(len(P), 1)) * frac)


def _errors(S, S12):
    return (abs(S.s / S12.s - 1), np.degrees(rotation_angle(S.R @ S12.R.T)), np.linalg.norm(S.t - S12.t))


def test_optimize_sim3_beats_the_3d_refit_where_depths_are_noisy():
    """Keypoints are good to a pixel, depths to ~2 %: reprojections pin the transform, 3-D points do not."""
    wins = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        S12 = Sim3(0.7, Rotation.from_rotvec([0.05, 0.3, -0.1]).as_matrix(), np.array([0.4, -0.1, 0.3]))
        P1, P2, uv1, uv2, lv, out = scene(rng, S12, n=150, outlier_frac=0.2, noise_px=0.5)
        P1n, P2n = _depth_noise(rng, P1, 0.02), _depth_noise(rng, P2, 0.02)
        res = estimate_sim3(P1n, P2n, uv1, uv2, lv, lv, K, rng=rng)
        assert res.ok
        S, inl = optimize_sim3(res.S12, P1n, P2n, uv1, uv2, lv, lv, K)
        before, after = _errors(res.S12, S12), _errors(S, S12)
        assert after[1] < 0.15 and after[2] < 0.015  # degrees, and in camera 1's units (the scene is 3-7 deep)
        assert inl[~out].mean() > 0.9 and not inl[out].any()
        wins += after[1] < before[1] and after[2] < before[2]
    assert wins == 5  # the RANSAC refit: 0.11-0.83 degrees, 1.2-7.6 cm; refined: 0.04-0.12, 0.1-1.1 cm


@settings(max_examples=25, deadline=None)
@given(s=st.floats(0.3, 3.0), rv=st.tuples(*[st.floats(-0.5, 0.5)] * 3), t=st.tuples(*[st.floats(-1, 1)] * 3),
       d=st.tuples(*[st.floats(-0.03, 0.03)] * 7), seed=st.integers(0, 2**31 - 1))
def test_optimize_sim3_converges_to_the_exact_similarity_from_a_nearby_start(s, rv, t, d, seed):
    from geoexplore.slam.sim3_solver import _perturbed

    # with the camera centres together (t = 0) a reprojection cannot tell the scale: the problem, not the solver
    assume(np.linalg.norm(t) > 0.2)
    rng = np.random.default_rng(seed)
    S12 = Sim3(s, Rotation.from_rotvec(rv).as_matrix(), np.array(t))
    P1, P2, uv1, uv2, lv, out = scene(rng, S12, n=60, outlier_frac=0.0, noise_px=0.0)
    S, inl = optimize_sim3(_perturbed(S12, np.array(d)), P1, P2, uv1, uv2, lv, lv, K)
    assert inl.all()
    err = _errors(S, S12)
    assert err[0] < 1e-6 and err[1] < 1e-4 and err[2] < 1e-6 * max(1.0, np.linalg.norm(t))


def test_optimize_sim3_keeps_the_scale_where_a_revisit_leaves_no_baseline():
    """Both cameras at one place: reprojections cannot see the scale, the points' ranges can."""
    rng = np.random.default_rng(7)
    S12 = Sim3(0.75, Rotation.from_rotvec([0.0, 0.05, 0.02]).as_matrix(), np.zeros(3))
    P1, P2, uv1, uv2, lv, out = scene(rng, S12, n=300, outlier_frac=0.1, noise_px=0.5)
    P1n, P2n = _depth_noise(rng, P1, 0.03), _depth_noise(rng, P2, 0.03)
    res = estimate_sim3(P1n, P2n, uv1, uv2, lv, lv, K, rng=rng)
    S, inl = optimize_sim3(res.S12, P1n, P2n, uv1, uv2, lv, lv, K)
    assert abs(S.s / S12.s - 1) < 0.01 and np.degrees(rotation_angle(S.R @ S12.R.T)) < 0.1
    assert inl[~out].mean() > 0.9


@settings(max_examples=30, deadline=None)
@given(s=st.floats(0.3, 3.0), rv=st.tuples(*[st.floats(-1.0, 1.0)] * 3), t=st.tuples(*[st.floats(-1, 1)] * 3),
       skew=st.floats(-3.0, 3.0), seed=st.integers(0, 2**31 - 1))
def test_the_sim3_jacobian_is_the_residuals_derivative(s, rv, t, skew, seed):
    """The analytic Jacobian of the optimisation against central differences of its residuals."""
    from geoexplore.slam.sim3_solver import _perturbed, _sim3_jacobian, _sim3_residuals

    rng = np.random.default_rng(seed)
    S = Sim3(s, Rotation.from_rotvec(rv).as_matrix(), np.array(t))
    K2 = K.copy()
    K2[0, 1] = skew
    P2 = rng.uniform([-1, -1, 2], [1, 1, 5], (15, 3))
    P1 = S.apply(P2) + rng.normal(size=(15, 3)) * 0.05
    assume((P1[:, 2] > 0.5).all() and (S.inverse().apply(P1)[:, 2] > 0.5).all())
    args = (P1, P2, rng.uniform(0, 640, (15, 2)), rng.uniform(0, 360, (15, 2)), K2, K2,
            rng.uniform(0.3, 1.0, 15), rng.uniform(0.3, 1.0, 15), 20.0)
    J = _sim3_jacobian(S, *args)
    h = 1e-6
    for k in range(7):
        d = np.zeros(7)
        d[k] = h
        numeric = (_sim3_residuals(_perturbed(S, d), *args)[0] - _sim3_residuals(_perturbed(S, -d), *args)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], numeric, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(numeric).max()))
