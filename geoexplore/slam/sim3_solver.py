"""RANSAC Sim(3) between two keyframes from matched map points (ORB-SLAM's ``Sim3Solver``).

A monocular map drifts in scale, so the transform between the current keyframe
and a loop keyframe is a similarity: ``P1 = s R12 P2 + t12`` for a map point seen
as ``P1`` in camera 1 and ``P2`` in camera 2 (both in their camera frames).
Hypotheses come from 3 random matches through Horn/Umeyama's closed form
(:func:`geoexplore.geometry.umeyama`); a match is an inlier when it reprojects
within ``chi2 * sigma²`` pixels² in *both* images (chi-square 9.210, 99 %, 2 dof, as
ORB-SLAM). The best hypothesis is refit on its inliers (Umeyama) until the
inlier set stops changing.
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
