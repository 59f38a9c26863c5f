"""RANSAC Sim(3) between two keyframes from matched map points (ORB-SLAM's ``Sim3Solver``).

A monocular map drifts in scale, so the transform between the current keyframe
and a loop keyframe is a similarity: ``P1 = s R12 P2 + t12`` for a map point seen
as ``P1`` in camera 1 and ``P2`` in camera 2 (both in their camera frames).
Hypotheses come from 3 random matches through Horn/Umeyama's closed form
(:func:`geoexplore.geometry.umeyama`); a match is an inlier when it reprojects
within ``chi2 * sigma²`` pixels² in *both* images (chi-square 9.210, 99 %, 2 dof, as
ORB-SLAM). The best hypothesis is refit on its inliers (Umeyama) until the
inlier set stops changing. :func:`optimize_sim3` then refines it on the reprojections
(ORB-SLAM's ``OptimizeSim3``), and :func:`loop_sim3` chains the two for loops and merges.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import GeometryError, SlamError
from geoexplore.geometry import Sim3, umeyama
from geoexplore.geometry.checks import as_matrix, as_points

log = logging.getLogger(__name__)

CHI2_SIM3 = 9.210  # 99 % quantile, chi-square with 2 dof (ORB-SLAM Sim3Solver)


@dataclass(frozen=True)
class Sim3Result:
    """Result of :func:`estimate_sim3`; falsy on failure.

    Attributes
    ----------
    S12 : Sim3
        Maps camera-2 points into camera 1: ``P1 = S12.apply(P2)`` (identity on failure).
    inlier_mask : (n,) bool
    n_inliers : int
    ok : bool
    reason : str
    iterations : int
        RANSAC hypotheses evaluated.
    """

    S12: Sim3
    inlier_mask: np.ndarray
    n_inliers: int
    ok: bool
    reason: str = "ok"
    iterations: int = 0

    def __bool__(self) -> bool:
        return bool(self.ok)


def _proj(K, P):
    z = P[:, 2]
    safe = np.where(z > 1e-9, z, 1e-9)
    u = K[0, 0] * P[:, 0] / safe + K[0, 1] * P[:, 1] / safe + K[0, 2]
    v = K[1, 1] * P[:, 1] / safe + K[1, 2]
    return np.column_stack([u, v]), z > 1e-9


def sim3_inliers(S12: Sim3, P1, P2, uv1, uv2, K1, K2, max_err1, max_err2) -> np.ndarray:
    """(n,) bool: matches that reproject within ``max_err`` (pixels², per match) in both images."""
    u1, f1 = _proj(K1, S12.apply(P2))
    u2, f2 = _proj(K2, S12.inverse().apply(P1))
    e1 = ((u1 - uv1) ** 2).sum(1)
    e2 = ((u2 - uv2) ** 2).sum(1)
    return f1 & f2 & (e1 < max_err1) & (e2 < max_err2)


def estimate_sim3(P1, P2, uv1, uv2, levels1, levels2, K1, K2=None, rng=None, iterations: int = 300,
                  min_inliers: int = 20, probability: float = 0.99, scale_factor: float = 1.2,
                  chi2: float = CHI2_SIM3, fix_scale: bool = False, refine_rounds: int = 5) -> Sim3Result:
    """RANSAC Sim(3) ``S12`` with ``P1 ≈ S12(P2)`` from matched 3-D points and their keypoints.

    Parameters
    ----------
    P1, P2 : (n, 3) float64
        The matched map points in camera 1's and camera 2's frame.
    uv1, uv2 : (n, 2) float64
        Their undistorted keypoints in image 1 and image 2, pixels.
    levels1, levels2 : (n,) int
        Pyramid levels; the inlier threshold is ``chi2 * scale_factor ** (2 level)`` px².
    K1, K2 : (3, 3)
        Camera matrices (K2 defaults to K1).
    rng : numpy Generator or seed
    iterations : int
        Maximum hypotheses (ORB-SLAM: 300); fewer when the adaptive bound is met.
    min_inliers : int
        A hypothesis is accepted with at least this many inliers (ORB-SLAM: 20).
    probability : float
        Confidence for the adaptive iteration bound.
    fix_scale : bool
        Estimate SE(3) instead (stereo/RGB-D).
    refine_rounds : int
        Umeyama refits on the inliers of the best hypothesis.

    Returns
    -------
    Sim3Result
    """
    P1 = as_points(P1, "P1", allow_empty=True)
    P2 = as_points(P2, "P2", allow_empty=True)
    uv1 = as_points(uv1, "uv1", dim=2, allow_empty=True)
    uv2 = as_points(uv2, "uv2", dim=2, allow_empty=True)
    n = len(P1)
    if not (len(P2) == len(uv1) == len(uv2) == len(levels1) == len(levels2) == n):
        raise SlamError("P1, P2, uv1, uv2, levels1 and levels2 must have the same length")
    K1 = as_matrix(K1, (3, 3), "K1")
    K2 = K1 if K2 is None else as_matrix(K2, (3, 3), "K2")
    rng = np.random.default_rng(rng)
    fail = Sim3Result(Sim3.identity(), np.zeros(n, bool), 0, False)
    need = max(3, min_inliers)
    if n < need:
        return Sim3Result(fail.S12, fail.inlier_mask, 0, False, f"only {n} matches (< {need})")
    max_err1 = chi2 * scale_factor ** (2.0 * np.asarray(levels1, dtype=np.float64))
    max_err2 = chi2 * scale_factor ** (2.0 * np.asarray(levels2, dtype=np.float64))

    best_mask = np.zeros(n, bool)
    best_S = None
    max_iter = int(iterations)
    it = 0
    while it < max_iter:
        it += 1
        idx = rng.choice(n, 3, replace=False)
        try:
            S = umeyama(P2[idx], P1[idx], with_scale=not fix_scale)  # Horn's closed form on 3 points
        except GeometryError:
            continue  # collinear sample
        mask = sim3_inliers(S, P1, P2, uv1, uv2, K1, K2, max_err1, max_err2)
        m = int(mask.sum())
        if m > best_mask.sum():
            best_mask, best_S = mask, S
            # adaptive bound: N = log(1 - p) / log(1 - w^3) (Fischler & Bolles 1981)
            w = m / n
            denom = np.log(max(1e-12, 1.0 - w**3))
            if denom < 0:
                max_iter = min(max_iter, int(np.ceil(np.log(1.0 - probability) / denom)))
    if best_S is None or best_mask.sum() < need:
        k = int(best_mask.sum())
        return Sim3Result(fail.S12, best_mask, k, False, f"best hypothesis has {k} inliers (< {need})", it)
    S, mask = best_S, best_mask
    for _ in range(refine_rounds):
        try:
            S_new = umeyama(P2[mask], P1[mask], with_scale=not fix_scale)
        except GeometryError:
            break
        mask_new = sim3_inliers(S_new, P1, P2, uv1, uv2, K1, K2, max_err1, max_err2)
        if mask_new.sum() < mask.sum():
            break
        changed = not np.array_equal(mask_new, mask)
        S, mask = S_new, mask_new
        if not changed:
            break
    k = int(mask.sum())
    return Sim3Result(S, mask, k, True, "ok", it)


CHI2_OPTIMIZE = 10.0  # ORB-SLAM's OptimizeSim3: outlier threshold and Huber delta² (chi-square units)


def _perturbed(S: Sim3, d) -> Sim3:
    """``exp(d) * S`` for d = (rotation vector (3), translation (3), log scale): a left perturbation."""
    from scipy.spatial.transform import Rotation

    D = Sim3(float(np.exp(d[6])), Rotation.from_rotvec(d[:3]).as_matrix(), d[3:6])
    return D @ S


def _sim3_residuals(S: Sim3, P1, P2, uv1, uv2, K1, K2, inv_sigma1, inv_sigma2, inv_range=None) -> tuple:
    """Whitened residuals (n, 4): the reprojections of S(P2) in image 1 and of S⁻¹(P1) in image 2; and (n,) in front.

    With ``inv_range`` a fifth column, the whitened log-range residual (:func:`_log_range_residuals`).
    """
    u1, f1 = _proj(K1, S.apply(P2))
    u2, f2 = _proj(K2, S.inverse().apply(P1))
    cols = [(u1 - uv1) * inv_sigma1[:, None], (u2 - uv2) * inv_sigma2[:, None]]
    if inv_range is not None:
        cols.append((_log_range_residuals(S, P1, P2) * inv_range)[:, None])
    return np.hstack(cols), f1 & f2


def _cross_matrices(v) -> np.ndarray:
    """(n, 3, 3) matrices [v]x with [v]x @ w = v x w, for (n, 3) v."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _projection_jacobian(K, X) -> np.ndarray:
    """(n, 2, 3) d pixel / d X of the pinhole :func:`_proj` (with skew)."""
    x, y, z = X[:, 0], X[:, 1], np.where(X[:, 2] > 1e-9, X[:, 2], 1e-9)
    fx, sk, fy = K[0, 0], K[0, 1], K[1, 1]
    zero = np.zeros(len(X))
    return np.stack([np.stack([fx / z, sk / z, -(fx * x + sk * y) / z**2], 1),
                     np.stack([zero, fy / z, -fy * y / z**2], 1)], 1)


def _sim3_jacobian(S: Sim3, P1, P2, uv1, uv2, K1, K2, inv_sigma1, inv_sigma2, inv_range) -> np.ndarray:
    """(n, 5, 7) d residuals / d (rotation vector, translation, log scale) of the left perturbation
    ``exp(d) * S`` (:func:`_perturbed`), analytic, in :func:`_sim3_residuals`' order (with the range edge).

    Image 1 sees X = S(P2): dX = -[X]x dw + dt + X ds. Image 2 sees Y = S^-1(P1), and to first order
    S'^-1(P1) = S^-1(P1 - w x P1 - dt - P1 ds), so dY = R^T ([P1]x dw - dt - P1 ds) / s. The range
    edge's camera-2 centre t' = exp(d)(t) moves by -[t]x dw + dt + t ds, and log s by ds.
    """
    n = len(P1)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    X = S.apply(P2)
    dX = np.concatenate([-_cross_matrices(X), eye, X[:, :, None]], axis=2)  # (n, 3, 7)
    Rt_s = S.R.T / S.s
    dP = np.concatenate([_cross_matrices(P1), -eye, -P1[:, :, None]], axis=2)
    Y = S.inverse().apply(P1)
    dY = np.einsum("ij,njk->nik", Rt_s, dP)
    q = P1 - S.t
    q2 = np.maximum((q * q).sum(1), 1e-24)[:, None, None]
    t = np.broadcast_to(S.t, (n, 3))
    dt = np.concatenate([-_cross_matrices(t), eye, t[:, :, None]], axis=2)
    d_range = -np.einsum("ni,nik->nk", q, dt)[:, None, :] / q2
    d_range[:, 0, 6] -= 1.0
    return np.concatenate([np.einsum("nij,njk->nik", _projection_jacobian(K1, X), dX) * inv_sigma1[:, None, None],
                           np.einsum("nij,njk->nik", _projection_jacobian(K2, Y), dY) * inv_sigma2[:, None, None],
                           d_range * inv_range], axis=1)


def _edge_errors(r) -> np.ndarray:
    """(n, 3) whitened error norms of each match's edges: image 1, image 2 and the range, from (n, 5)."""
    return np.sqrt(np.stack([(r[:, :2] ** 2).sum(1), (r[:, 2:4] ** 2).sum(1), r[:, 4] ** 2], axis=1))


def _huber_cost(e, front, delta) -> float:
    """Sum of Huber's rho over the edges of the matches in front of both cameras (e: (n, 3) error norms)."""
    e = e[front]
    return float(np.where(e <= delta, e**2, 2 * delta * e - delta**2).sum())


def _log_range_residuals(S: Sim3, P1, P2) -> np.ndarray:
    """(n,) log of each point's range from camera 2's centre as side 1 (``|P1 - t|``) and side 2 (``s |P2|``) see it."""
    return np.log(np.maximum(np.linalg.norm(P1 - S.t, axis=1), 1e-12)) - np.log(
        np.maximum(S.s * np.linalg.norm(P2, axis=1), 1e-12))


def _reprojection_inliers(r, front, chi2) -> np.ndarray:
    """(n,) bool: in front of both cameras and within ``chi2`` (whitened px²) in both images."""
    return front & ((r[:, :2] ** 2).sum(1) <= chi2) & ((r[:, 2:4] ** 2).sum(1) <= chi2)


def _range_sigma(S: Sim3, P1, P2, uv1, uv2, K1, K2, inv1, inv2, chi2) -> float:
    """Robust spread (1.4826 MAD) of the log-range residuals over the start's inliers, at least 0.005."""
    r, front = _sim3_residuals(S, P1, P2, uv1, uv2, K1, K2, inv1, inv2)
    inl = _reprojection_inliers(r, front, chi2)
    d = _log_range_residuals(S, P1[inl], P2[inl])
    if len(d) < 3:
        return 0.05
    return max(0.005, 1.4826 * float(np.median(np.abs(d - np.median(d)))))


def optimize_sim3(S12: Sim3, P1, P2, uv1, uv2, levels1, levels2, K1, K2=None, scale_factor: float = 1.2,
                  chi2: float = CHI2_OPTIMIZE, iterations: tuple = (5, 10)) -> tuple:
    """Refine ``S12`` on the reprojection errors in both images, the points held fixed (ORB-SLAM's OptimizeSim3).

    A RANSAC Sim(3) is refit on 3-D points (:func:`estimate_sim3`), where a monocular point's depth
    is its worst-known coordinate; the reprojections are what the keypoints measured. Levenberg-
    Marquardt on the 7 parameters with a Huber kernel (delta² = ``chi2``) per image edge, ``iterations[0]``
    iterations, then the matches whose error exceeds ``chi2`` in either image are dropped and
    ``iterations[1]`` more run on the rest. Sigma per keypoint is ``scale_factor ** level`` pixels.

    One edge per match is added to ORB-SLAM's two: the reprojections see the scale only through the
    baseline between the two cameras (with the centres together, ``s R P2 + t`` projects alike for
    every s), and a loop often revisits the very place, where they let it run off (a synthetic
    revisit: 0.75 -> 7.4). So each match also compares the point's range from camera 2's centre as
    the two sides measured it, ``log |P1 - t| - log (s |P2|)``, in units of the inliers' robust
    spread of it at the start (at least 0.5 %): the depths' evidence, which is what the scale is.

    Parameters
    ----------
    S12 : Sim3
        Initial ``P1 ≈ S12(P2)``.
    P1, P2, uv1, uv2, levels1, levels2, K1, K2 :
        As in :func:`estimate_sim3`.

    Returns
    -------
    (Sim3, (n,) bool)
        The refined transform and the inlier matches (in front of both cameras, error <= ``chi2``
        in both images).
    """
    P1, P2 = np.asarray(P1, np.float64), np.asarray(P2, np.float64)
    uv1, uv2 = np.asarray(uv1, np.float64), np.asarray(uv2, np.float64)
    K1 = as_matrix(K1, (3, 3), "K1")
    K2 = K1 if K2 is None else as_matrix(K2, (3, 3), "K2")
    inv1 = scale_factor ** -np.asarray(levels1, np.float64)
    inv2 = scale_factor ** -np.asarray(levels2, np.float64)
    use = np.ones(len(P1), bool)
    delta = np.sqrt(chi2)
    S = S12
    inv_range = 1.0 / _range_sigma(S12, P1, P2, uv1, uv2, K1, K2, inv1, inv2, chi2)
    for rnd, n_iter in enumerate(iterations):
        lam = None  # each round starts its damping afresh, as each g2o optimize() call does
        for _ in range(n_iter):
            args = (P1[use], P2[use], uv1[use], uv2[use], K1, K2, inv1[use], inv2[use], inv_range)
            r, front = _sim3_residuals(S, *args)
            if not front.any():
                break
            e = _edge_errors(r)  # a Huber kernel on each edge, as on ORB-SLAM's two g2o edges per match
            w = np.where(front[:, None], np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-12)), 0.0)  # IRLS
            cost = _huber_cost(e, front, delta)
            J = _sim3_jacobian(S, *args).reshape(-1, 7)
            W = np.repeat(w, [2, 2, 1], axis=1).ravel()  # (n, 3) edge weights in the (n, 5) residuals' order
            H = J.T @ (J * W[:, None])
            g = J.T @ (W * r.ravel())
            # Levenberg's damping lambda * I from 1e-5 of the largest diagonal entry (g2o's, so ORB-SLAM's):
            # a direction the reprojections hardly see (the scale, when the two centres nearly coincide)
            # then barely moves, where Marquardt's diag(H) scaling let it run off (scale 0.75 -> 7.4)
            if lam is None:
                lam = 1e-5 * float(np.max(np.diag(H)))
            grow = 2.0
            for _ in range(10):
                step = np.linalg.solve(H + lam * np.eye(7), -g)
                S_try = _perturbed(S, step)
                r_try, front_try = _sim3_residuals(S_try, *args)
                if _huber_cost(_edge_errors(r_try), front_try, delta) < cost and front_try.sum() >= front.sum():
                    S, lam = S_try, lam / 3
                    break
                lam, grow = lam * grow, grow * 2
            else:
                break
            if np.abs(step).max() < 1e-10:
                break
        if rnd < len(iterations) - 1:  # drop the outliers before the next round
            r, front = _sim3_residuals(S, P1, P2, uv1, uv2, K1, K2, inv1, inv2)
            use &= _reprojection_inliers(r, front, chi2)
            if use.sum() < 3:
                break
    r, front = _sim3_residuals(S, P1, P2, uv1, uv2, K1, K2, inv1, inv2)
    inliers = _reprojection_inliers(r, front, chi2)
    return S, inliers


def loop_sim3(P1, P2, uv1, uv2, levels1, levels2, K, rng=None, min_inliers: int = 20,
              scale_factor: float = 1.2) -> Sim3Result:
    """What a loop or a map merge accepts between two keyframes: RANSAC, then :func:`optimize_sim3`.

    ORB-SLAM's ComputeSim3 (and ORB-SLAM3's DetectCommonRegions): the RANSAC hypothesis is refined
    on all the matches' reprojections and kept with at least ``min_inliers`` inliers. Arguments as in
    :func:`estimate_sim3`; the result's ``inlier_mask`` is the optimisation's.
    """
    res = estimate_sim3(P1, P2, uv1, uv2, levels1, levels2, K, rng=rng, min_inliers=min_inliers,
                        scale_factor=scale_factor)
    if not res:
        return res
    S, inl = optimize_sim3(res.S12, P1, P2, uv1, uv2, levels1, levels2, K, scale_factor=scale_factor)
    k = int(inl.sum())
    if k < min_inliers:
        return Sim3Result(res.S12, inl, k, False, f"{k} inliers after the optimisation (< {min_inliers})",
                          res.iterations)
    return Sim3Result(S, inl, k, True, "ok", res.iterations)
