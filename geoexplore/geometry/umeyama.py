"""Umeyama's closed-form least-squares similarity (Umeyama 1991, IEEE PAMI 13(4)).

The thesis' listing has three errata that this module does not copy:
the reflection fix applies when det(U)·det(V) < 0 (not "= 0"),
t = mu_target - s R mu_source, and the aligned point is s R x + t (not - t).
"""

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.checks import as_points
from geoexplore.geometry.sim3 import Sim3


def umeyama(source, target, with_scale: bool = True) -> Sim3:
    """Least-squares Sim(3) (or SE(3)) with ``target ≈ s R source + t``.

    Parameters
    ----------
    source : (n, 3) float64
        Points to be moved (e.g. estimated positions).
    target : (n, 3) float64
        Reference points (e.g. ground-truth positions), matched row by row.
    with_scale : bool
        Estimate the scale; when False, s = 1 (rigid alignment).

    Returns
    -------
    Sim3

    Raises
    ------
    GeometryError
        Fewer than 3 pairs, mismatched shapes, zero variance of the source, or a
        covariance of rank < 2 (collinear points): the alignment is not unique.
    """
    x = as_points(source, "source")
    y = as_points(target, "target")
    if x.shape != y.shape:
        raise GeometryError(f"source and target must have the same shape, got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise GeometryError(f"Umeyama alignment needs at least 3 point pairs, got {n}")
    mu_x = x.mean(axis=0)  # eq. 34
    mu_y = y.mean(axis=0)  # eq. 35
    xc = x - mu_x
    yc = y - mu_y
    var_x = float(np.einsum("ij,ij->", xc, xc)) / n  # eq. 36
    if var_x <= 1e-18 * max(1.0, float(np.abs(x).max()) ** 2):
        raise GeometryError("Umeyama alignment is degenerate: the source points have zero variance")
    cov = (yc.T @ xc) / n  # eq. 38, Sigma_xy
    U, d, Vt = np.linalg.svd(cov)
    # rank < 2 (collinear or coincident) leaves the rotation about the line undetermined
    if d[1] <= 1e-12 * max(d[0], 1e-300):
        raise GeometryError("Umeyama alignment is degenerate: the covariance has rank < 2 (collinear points)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eq. 39, reflection case
        S[2, 2] = -1.0
    R = U @ S @ Vt  # eq. 40
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0  # eq. 42
    if not s > 0:
        raise GeometryError(f"Umeyama alignment is degenerate: scale {s} is not positive")
    t = mu_y - s * (R @ mu_x)  # eq. 41
    return Sim3(s, R, t)
