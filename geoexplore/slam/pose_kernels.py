"""numba kernels behind :func:`geoexplore.slam.backend.optimize_pose` (the default ``solver="numba"``).

One Levenberg–Marquardt run of the pose-only problem: n fixed world points, one
camera pose, whitened reprojection residuals with an optional Huber kernel. It
is the same model as the GTSAM path (``backend._PoseOnlyProblem``) and the same
LM as ``gtsam.LevenbergMarquardtOptimizer`` with its default parameters, so both
paths reach the same pose (tests/slam/test_pose_solver.py):

* the pose is ``T_world_cam = (R, t)`` (GTSAM's ``Pose3`` of a camera) and is
  retracted on the right, ``T' = T exp([w, v])`` with the SE(3) exponential
  (``gtsam.Pose3.retract`` in the wheel is ``Expmap``);
* the Huber kernel is IRLS as ``noiseModel.Robust``: the linear system is
  whitened by ``sqrt(w(e))``, the nonlinear error is the Huber cost ``rho(e)``;
* LM: ``lambda`` starts at 1e-5 and is divided by 10 after a successful step,
  multiplied by 10 after a failed one, given up at 1e5; a step succeeds when
  the model fidelity (actual over linearised cost decrease, the linearised
  decrease measured on the undamped system from its own value at zero) exceeds
  1e-3; a lambda search stops when the cost changes by less than 1e-5 of
  itself; the outer loop stops after ``max_iter`` successful steps or when the
  error falls by at most 1e-5 absolute or 1e-5 relative (GTSAM's
  ``checkConvergence``).

The 6 × 6 normal equations ``J^T J`` and ``J^T r`` are accumulated point by
point without allocating per point; a GTSAM run of the same problem spends most
of its time calling the Python residual back.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MIN_DEPTH = 1e-6  # as backend._MIN_DEPTH: points closer to the image plane count as behind the camera

# GTSAM LevenbergMarquardtParams defaults (gtsam 4.3)
LAMBDA_INITIAL = 1e-5
LAMBDA_FACTOR = 10.0
LAMBDA_UPPER = 1e5
MIN_MODEL_FIDELITY = 1e-3
RELATIVE_TOL = 1e-5
ABSOLUTE_TOL = 1e-5

STATUS_OK = 0
STATUS_NOT_FINITE = 1


@njit(cache=True)
def _cost(R, t, P, uv, inv_sigma, mask, cam, k, robust):
    """Nonlinear error: sum of 0.5 |e|^2 (or the Huber cost) over the masked points in front of the camera."""
    fx, s, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    total = 0.0
    for i in range(P.shape[0]):
        if not mask[i]:
            continue
        d0 = P[i, 0] - t[0]
        d1 = P[i, 1] - t[1]
        d2 = P[i, 2] - t[2]
        z = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
        if not z > MIN_DEPTH:
            continue  # behind the camera: weight 0, as in the GTSAM factor
        x = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
        y = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
        iz = 1.0 / z
        e0 = ((fx * x + s * y) * iz + (cx - uv[i, 0])) * inv_sigma[i]
        e1 = (fy * y * iz + (cy - uv[i, 1])) * inv_sigma[i]
        sq = e0 * e0 + e1 * e1
        if robust:
            nrm = np.sqrt(sq)
            if nrm > k:
                total += 0.5 * max(2.0 * k * nrm - k * k, 0.0)  # Huber rho(|e|) = k|e| - k^2/2
                continue
        total += 0.5 * sq
    return total


@njit(cache=True)
def _normal_equations(R, t, P, uv, inv_sigma, mask, cam, k, robust, H, g):
    """Fill H = J^T J (6, 6) and g = J^T r (6,) of the IRLS-whitened system; return 0.5 |r|^2.

    Right perturbation T exp([w, v]): pc' ≈ pc + pc x w - v, so a row a of
    d(u, v)/d(pc) gives d(a . pc')/dw = a x pc and d(a . pc')/dv = -a. The 21
    distinct entries of H and the 6 of g are scalar accumulators (registers):
    accumulating into the arrays costs about twice as much per point.
    """
    fx, s, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    h00 = h01 = h02 = h03 = h04 = h05 = h11 = 0.0
    h12 = h13 = h14 = h15 = h22 = h23 = h24 = 0.0
    h25 = h33 = h34 = h35 = h44 = h45 = h55 = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    lin0 = 0.0
    for i in range(P.shape[0]):
        if not mask[i]:
            continue
        d0 = P[i, 0] - t[0]
        d1 = P[i, 1] - t[1]
        d2 = P[i, 2] - t[2]
        z = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
        if not z > MIN_DEPTH:
            continue  # behind the camera: weight 0, as in the GTSAM factor
        x = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
        y = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
        iz = 1.0 / z
        isg = inv_sigma[i]
        e0 = ((fx * x + s * y) * iz + (cx - uv[i, 0])) * isg
        e1 = (fy * y * iz + (cy - uv[i, 1])) * isg
        w = 1.0
        if robust:
            nrm = np.sqrt(e0 * e0 + e1 * e1)
            if nrm > k:
                w = k / nrm  # Huber weight (Huber 1964)
        # pinhole with skew: a_u = (fx, s, -(fx x + s y)/z) / z, a_v = (0, fy, -fy y / z) / z
        au0 = fx * iz
        au1 = s * iz
        au2 = -(fx * x + s * y) * iz * iz
        av1 = fy * iz
        av2 = -fy * y * iz * iz
        # rows [a x pc, -a] of d(u, v)/d[w, v] (jv3 = 0 because a_v[0] = 0)
        ju0 = au1 * z - au2 * y
        ju1 = au2 * x - au0 * z
        ju2 = au0 * y - au1 * x
        ju3 = -au0
        ju4 = -au1
        ju5 = -au2
        jv0 = av1 * z - av2 * y
        jv1 = av2 * x
        jv2 = -av1 * x
        jv4 = -av1
        jv5 = -av2
        # whitened rows sqrt(w) isg j, whitened residual sqrt(w) e (e already carries isg)
        cg = w * isg
        ch = cg * isg
        g0 += cg * (ju0 * e0 + jv0 * e1)
        g1 += cg * (ju1 * e0 + jv1 * e1)
        g2 += cg * (ju2 * e0 + jv2 * e1)
        g3 += cg * (ju3 * e0)
        g4 += cg * (ju4 * e0 + jv4 * e1)
        g5 += cg * (ju5 * e0 + jv5 * e1)
        h00 += ch * (ju0 * ju0 + jv0 * jv0)
        h01 += ch * (ju0 * ju1 + jv0 * jv1)
        h02 += ch * (ju0 * ju2 + jv0 * jv2)
        h03 += ch * (ju0 * ju3)
        h04 += ch * (ju0 * ju4 + jv0 * jv4)
        h05 += ch * (ju0 * ju5 + jv0 * jv5)
        h11 += ch * (ju1 * ju1 + jv1 * jv1)
        h12 += ch * (ju1 * ju2 + jv1 * jv2)
        h13 += ch * (ju1 * ju3)
        h14 += ch * (ju1 * ju4 + jv1 * jv4)
        h15 += ch * (ju1 * ju5 + jv1 * jv5)
        h22 += ch * (ju2 * ju2 + jv2 * jv2)
        h23 += ch * (ju2 * ju3)
        h24 += ch * (ju2 * ju4 + jv2 * jv4)
        h25 += ch * (ju2 * ju5 + jv2 * jv5)
        h33 += ch * (ju3 * ju3)
        h34 += ch * (ju3 * ju4)
        h35 += ch * (ju3 * ju5)
        h44 += ch * (ju4 * ju4 + jv4 * jv4)
        h45 += ch * (ju4 * ju5 + jv4 * jv5)
        h55 += ch * (ju5 * ju5 + jv5 * jv5)
        lin0 += 0.5 * w * (e0 * e0 + e1 * e1)
    H[0, 0] = h00
    H[0, 1] = H[1, 0] = h01
    H[0, 2] = H[2, 0] = h02
    H[0, 3] = H[3, 0] = h03
    H[0, 4] = H[4, 0] = h04
    H[0, 5] = H[5, 0] = h05
    H[1, 1] = h11
    H[1, 2] = H[2, 1] = h12
    H[1, 3] = H[3, 1] = h13
    H[1, 4] = H[4, 1] = h14
    H[1, 5] = H[5, 1] = h15
    H[2, 2] = h22
    H[2, 3] = H[3, 2] = h23
    H[2, 4] = H[4, 2] = h24
    H[2, 5] = H[5, 2] = h25
    H[3, 3] = h33
    H[3, 4] = H[4, 3] = h34
    H[3, 5] = H[5, 3] = h35
    H[4, 4] = h44
    H[4, 5] = H[5, 4] = h45
    H[5, 5] = h55
    g[0], g[1], g[2], g[3], g[4], g[5] = g0, g1, g2, g3, g4, g5
    return lin0


@njit(cache=True)
def _solve_damped(H, g, lam, L, d):
    """Solve (H + lam I) d = -g by Cholesky; False when the damped system is not positive definite."""
    for a in range(6):
        for b in range(a + 1):
            acc = H[a, b] + (lam if a == b else 0.0)
            for c in range(b):
                acc -= L[a, c] * L[b, c]
            if a == b:
                if not acc > 0.0:
                    return False
                L[a, a] = np.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    y = np.empty(6)
    for a in range(6):
        acc = -g[a]
        for c in range(a):
            acc -= L[a, c] * y[c]
        y[a] = acc / L[a, a]
    for a in range(5, -1, -1):
        acc = y[a]
        for c in range(a + 1, 6):
            acc -= L[c, a] * d[c]
        d[a] = acc / L[a, a]
    for a in range(6):
        if not np.isfinite(d[a]):
            return False
    return True


@njit(cache=True)
def _retract(R, t, d, Rn, tn):
    """(Rn, tn) = (R, t) exp([w, v]) with d = [w, v]: Rn = R Exp(w), tn = t + R V(w) v (SE(3) exponential)."""
    w0, w1, w2 = d[0], d[1], d[2]
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-20:
        # Taylor limits: A = 1, B = 1/2, C = 1/6
        A, B, C = 1.0, 0.5, 1.0 / 6.0
    else:
        th = np.sqrt(th2)
        A = np.sin(th) / th
        B = (1.0 - np.cos(th)) / th2
        C = (th - np.sin(th)) / (th2 * th)
    # W = [w]x, W^2 = w w^T - th2 I; Exp(w) = I + A W + B W^2 (Rodrigues), V = I + B W + C W^2
    W = np.zeros((3, 3))
    W[0, 1] = -w2
    W[0, 2] = w1
    W[1, 0] = w2
    W[1, 2] = -w0
    W[2, 0] = -w1
    W[2, 1] = w0
    E = np.empty((3, 3))
    V = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            W2 = d[a] * d[b] - (th2 if a == b else 0.0)
            eye = 1.0 if a == b else 0.0
            E[a, b] = eye + A * W[a, b] + B * W2
            V[a, b] = eye + B * W[a, b] + C * W2
    for a in range(3):
        for b in range(3):
            Rn[a, b] = R[a, 0] * E[0, b] + R[a, 1] * E[1, b] + R[a, 2] * E[2, b]
    vv = np.empty(3)
    for a in range(3):
        vv[a] = V[a, 0] * d[3] + V[a, 1] * d[4] + V[a, 2] * d[5]
    for a in range(3):
        tn[a] = t[a] + R[a, 0] * vv[0] + R[a, 1] * vv[1] + R[a, 2] * vv[2]


@njit(cache=True)
def _converged(current, new):
    """GTSAM's checkConvergence with errorTol 0."""
    if new <= 0.0:
        return True
    dec = current - new
    return dec / current <= RELATIVE_TOL or dec <= ABSOLUTE_TOL


@njit(cache=True)
def pose_lm(R0, t0, P, uv, inv_sigma, mask, cam, huber_k, robust, max_iter):
    """One Levenberg–Marquardt run of the pose-only problem from ``T_world_cam = (R0, t0)``.

    Parameters
    ----------
    R0 : (3, 3) float64
        Initial rotation of ``T_world_cam`` (camera -> world).
    t0 : (3,) float64
        Initial camera centre in the world.
    P : (n, 3) float64
        World points (fixed).
    uv : (n, 2) float64
        Observed pixels.
    inv_sigma : (n,) float64
        ``1 / sigma`` per observation, px^-1.
    mask : (n,) bool
        Observations that take part.
    cam : (5,) float64
        ``fx, skew, cx, fy, cy``.
    huber_k : float
        Huber threshold in whitened units.
    robust : bool
        Use the Huber kernel.
    max_iter : int
        Maximum number of successful LM steps (GTSAM's maxIterations).

    Returns
    -------
    R : (3, 3) float64
    t : (3,) float64
    status : int
        ``STATUS_OK`` or ``STATUS_NOT_FINITE`` (the error became NaN or inf).
    iterations : int
        Successful steps taken.
    """
    R = R0.copy()
    t = t0.copy()
    Rn = np.empty((3, 3))
    tn = np.empty(3)
    H = np.empty((6, 6))
    g = np.empty(6)
    L = np.zeros((6, 6))
    d = np.empty(6)
    err = _cost(R, t, P, uv, inv_sigma, mask, cam, huber_k, robust)
    if not np.isfinite(err):
        return R, t, STATUS_NOT_FINITE, 0
    if err <= 0.0 or max_iter <= 0:
        return R, t, STATUS_OK, 0
    lam = LAMBDA_INITIAL
    iters = 0
    eps = 2.220446049250313e-16  # machine epsilon of float64
    while True:
        current = err
        lin0 = _normal_equations(R, t, P, uv, inv_sigma, mask, cam, huber_k, robust, H, g)
        while True:  # GTSAM's tryLambda until it returns true
            success = False
            stop = False
            new_err = np.inf
            if _solve_damped(H, g, lam, L, d):
                # undamped linear model at d: 0.5 |r + J d|^2 = lin0 + g.d + 0.5 d^T H d
                gd = 0.0
                dHd = 0.0
                for a in range(6):
                    gd += g[a] * d[a]
                    for b in range(6):
                        dHd += d[a] * H[a, b] * d[b]
                lin_change = -(gd + 0.5 * dHd)
                if lin_change >= 0.0:
                    _retract(R, t, d, Rn, tn)
                    new_err = _cost(Rn, tn, P, uv, inv_sigma, mask, cam, huber_k, robust)
                    change = err - new_err
                    if lin_change > eps * lin0:
                        success = change / lin_change > MIN_MODEL_FIDELITY
                    if abs(change) < RELATIVE_TOL * err:
                        stop = True
            if success:
                R[:, :] = Rn
                t[:] = tn
                err = new_err
                lam = lam / LAMBDA_FACTOR
                iters += 1
                break
            if stop:
                break  # the cost change is too small to be worth larger lambdas
            lam *= LAMBDA_FACTOR
            if lam >= LAMBDA_UPPER:
                break  # cannot decrease the error with the largest lambda
        if not np.isfinite(err):
            return R, t, STATUS_NOT_FINITE, iters
        if iters >= max_iter or _converged(current, err) or not np.isfinite(current):
            break
    return R, t, STATUS_OK, iters


@njit(cache=True)
def pose_chi2(R, t, P, uv, inv_sigma, cam):
    """Whitened squared reprojection error (n,) of every observation at ``T_world_cam = (R, t)``; inf behind."""
    fx, s, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    n = P.shape[0]
    out = np.empty(n)
    for i in range(n):
        d0 = P[i, 0] - t[0]
        d1 = P[i, 1] - t[1]
        d2 = P[i, 2] - t[2]
        z = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
        if not z > MIN_DEPTH:
            out[i] = np.inf
            continue
        x = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
        y = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
        iz = 1.0 / z
        e0 = ((fx * x + s * y) * iz + (cx - uv[i, 0])) * inv_sigma[i]
        e1 = (fy * y * iz + (cy - uv[i, 1])) * inv_sigma[i]
        out[i] = e0 * e0 + e1 * e1
    return out


def warmup() -> None:
    """Compile the kernels (or load them from numba's on-disk cache) on a 12-point problem.

    The first call otherwise pays the compilation (seconds) inside the first
    tracked frame; with the cache warm this takes a few hundred milliseconds.
    """
    rng = np.random.default_rng(0)
    P = rng.uniform([-1.0, -1.0, 3.0], [1.0, 1.0, 5.0], (12, 3))
    cam = np.array([400.0, 0.0, 320.0, 400.0, 180.0])
    uv = np.column_stack([cam[0] * P[:, 0] / P[:, 2] + cam[2], cam[3] * P[:, 1] / P[:, 2] + cam[4]])
    inv_sigma = np.ones(12)
    mask = np.ones(12, dtype=np.bool_)
    R, t, _, _ = pose_lm(np.eye(3), np.array([0.01, 0.0, 0.0]), P, uv, inv_sigma, mask, cam, 2.0, True, 3)
    pose_chi2(R, t, P, uv, inv_sigma, cam)
