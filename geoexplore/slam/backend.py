"""GTSAM back end: pose-only optimisation, local and global bundle adjustment, Sim(3) pose graph.

This is the only module of geoexplore that imports gtsam. Everything here is a
function on arrays (no map object): the caller (tracking, local mapping, loop
closing) gathers the arrays from its map, calls one of these functions and
writes the result back.

Conventions
-----------
geoexplore and ORB-SLAM keep keyframe poses as ``T_cam_world`` (world -> camera).
GTSAM's ``Pose3`` of a camera (``PinholeCamera``, ``GenericProjectionFactor``)
is the camera's pose in the world, ``T_world_cam``. Every conversion happens in
:func:`_pose3_from_T_cam_world` / :func:`_T_cam_world_from_pose3` and nowhere else.

Noise follows ORB-SLAM: a keypoint detected at pyramid level ``l`` has an
isotropic pixel standard deviation ``sigma = scale_factor ** l`` (information
``1 / sigma**2`` with ``sigma**2 = 1.2 ** (2 l)``); the chi-square test on the
whitened squared error uses 5.991 (95 %, 2 dof) and the Huber threshold is
``sqrt(5.991)`` in whitened units.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import SlamError, require
from geoexplore.geometry.checks import as_matrix, as_points

log = logging.getLogger(__name__)

CHI2_2DOF = 5.991  # 95 % quantile of chi-square with 2 dof (ORB-SLAM)
HUBER_2DOF = float(np.sqrt(CHI2_2DOF))
_MIN_DEPTH = 1e-6  # points closer than this to the image plane are treated as behind the camera


def _gtsam():
    return require("gtsam", "gtsam")


# --------------------------------------------------------------------------------------------------
# Conversions (the only place where T_cam_world <-> gtsam's T_world_cam happens)
# --------------------------------------------------------------------------------------------------
def _pose3_from_T_cam_world(T_cam_world: np.ndarray):
    gtsam = _gtsam()
    R = T_cam_world[:3, :3]
    t = T_cam_world[:3, 3]
    # T_world_cam = inverse(T_cam_world) = [R^T, -R^T t]
    return gtsam.Pose3(gtsam.Rot3(R.T.copy()), -(R.T @ t))


def _T_cam_world_from_pose3(pose) -> np.ndarray:
    T_world_cam = pose.matrix()
    R = T_world_cam[:3, :3]
    t = T_world_cam[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -(R.T @ t)
    return T


def _cal3_s2(K: np.ndarray):
    gtsam = _gtsam()
    return gtsam.Cal3_S2(float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2]))


def _check_K(K) -> np.ndarray:
    K = as_matrix(K, (3, 3), "K")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
        raise SlamError(f"K must be an upper-triangular camera matrix with fx, fy > 0 and K[2,2] = 1, got {K.tolist()}")
    return K


def _check_T(T, name: str) -> np.ndarray:
    T = as_matrix(T, (4, 4), name)
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise SlamError(f"{name} must be a rigid transform (orthonormal rotation), got det {np.linalg.det(R):.3g}")
    return T


def _project(K: np.ndarray, T_cam_world: np.ndarray, points_world: np.ndarray):
    """Pixel projections (n, 2) and camera-frame points (n, 3) of world points."""
    pc = points_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    safe = np.where(np.abs(z) > _MIN_DEPTH, z, _MIN_DEPTH)
    u = K[0, 0] * pc[:, 0] / safe + K[0, 1] * pc[:, 1] / safe + K[0, 2]
    v = K[1, 1] * pc[:, 1] / safe + K[1, 2]
    return np.column_stack([u, v]), pc


def level_inv_sigma(levels: np.ndarray, scale_factor: float) -> np.ndarray:
    """``1 / sigma`` per keypoint, ``sigma = scale_factor ** level`` px (ORB-SLAM's mvInvLevelSigma2 = 1/sigma²)."""
    return scale_factor ** (-np.asarray(levels, dtype=np.float64))


# --------------------------------------------------------------------------------------------------
# Pose-only optimisation (ORB-SLAM Optimizer::PoseOptimization)
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseOptResult:
    """Result of :func:`optimize_pose`; falsy when the pose is not trustworthy.

    Attributes
    ----------
    T_cam_world : (4, 4) float64
        Optimised pose (the initial pose when ``ok`` is False because of bad input).
    inlier_mask : (n,) bool
        Observations that passed the final chi-square test.
    n_inliers : int
    ok : bool
    reason : str
        Why it failed, or ``"ok"``.
    """

    T_cam_world: np.ndarray
    inlier_mask: np.ndarray
    n_inliers: int
    ok: bool
    reason: str = "ok"

    def __bool__(self) -> bool:
        return bool(self.ok)


class _PoseOnlyProblem:
    """Vectorised reprojection residuals of n fixed points, as one GTSAM CustomFactor on the pose.

    One ``GenericProjectionFactorCal3_S2`` per point with the landmarks pinned by
    ``NonlinearEqualityPoint3`` is correct too, but it solves a 3n+6 problem and
    costs ~7 ms per LM run for 300 points (benchmarks/bench_backend.py); a single
    factor whose residual and Jacobian numpy computes for all points at once runs
    the same LM in ~0.4 ms. The robust kernel is applied inside the factor
    exactly as ``noiseModel.Robust`` does: the linear system is whitened by
    ``sqrt(w(e))`` (IRLS) and the reported error is the Huber cost ``rho(e)``.
    """

    def __init__(self, K, points_world, uv, inv_sigma, huber_delta):
        self.K = K
        self.P_all, self.uv_all, self.inv_sigma_all = points_world, uv, inv_sigma
        self.k = huber_delta
        self.robust = True
        self.select(np.ones(len(points_world), dtype=bool))

    def select(self, mask: np.ndarray) -> int:
        """Restrict the factor to the observations in ``mask``; returns their number."""
        self.P, self.uv, self.inv_sigma = self.P_all[mask], self.uv_all[mask], self.inv_sigma_all[mask]
        return len(self.P)

    def whitened(self, T_world_cam: np.ndarray, P, uv, inv_sigma):
        """Whitened residuals (n, 2), camera points (n, 3), 1/z and in-front flags for a pose T_world_cam."""
        R = T_world_cam[:3, :3]
        pc = (P - T_world_cam[:3, 3]) @ R  # R^T (p - t), row-wise
        z = pc[:, 2]
        front = z > _MIN_DEPTH
        iz = 1.0 / np.where(front, z, 1.0)
        K = self.K
        e = np.empty((len(P), 2))
        e[:, 0] = (K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) * iz + (K[0, 2] - uv[:, 0])
        e[:, 1] = K[1, 1] * pc[:, 1] * iz + (K[1, 2] - uv[:, 1])
        e *= inv_sigma[:, None]
        return e, pc, iz, front

    def chi2(self, T_world_cam: np.ndarray):
        """Whitened squared error of every observation (inf behind the camera)."""
        e, _, _, front = self.whitened(T_world_cam, self.P_all, self.uv_all, self.inv_sigma_all)
        c = np.einsum("ij,ij->i", e, e)
        c[~front] = np.inf
        return c

    def error_function(self, this, values, H):
        T = values.atPose3(this.keys()[0]).matrix()
        e, pc, iz, use = self.whitened(T, self.P, self.uv, self.inv_sigma)
        norm = np.sqrt(np.einsum("ij,ij->i", e, e))
        k = self.k
        if self.robust:
            big = norm > k
            # Huber weight w = k/|e| beyond the threshold (Huber 1964); sqrt(w) whitens the linear system
            sqrt_w = np.ones_like(norm)
            sqrt_w[big] = np.sqrt(k / norm[big])
        else:
            big = np.zeros_like(norm, dtype=bool)
            sqrt_w = np.ones_like(norm)
        sqrt_w[~use] = 0.0
        if H is None:
            # error(): make 0.5 |r|^2 equal the Huber cost rho(|e|) = k|e| - k^2/2 for |e| > k
            scale = sqrt_w.copy()
            if self.robust:
                rb = big & use
                scale[rb] = np.sqrt(np.maximum(2.0 * k * norm[rb] - k * k, 0.0)) / norm[rb]
            return (e * scale[:, None]).ravel()
        K = self.K
        n = len(e)
        # d(u,v)/d(pc) of the pinhole with skew: rows a_u, a_v
        a_u = np.empty((n, 3))
        a_u[:, 0] = K[0, 0] * iz
        a_u[:, 1] = K[0, 1] * iz
        a_u[:, 2] = -(K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) * iz * iz
        a_v = np.zeros((n, 3))
        a_v[:, 1] = K[1, 1] * iz
        a_v[:, 2] = -K[1, 1] * pc[:, 1] * iz * iz
        # GTSAM retracts Pose3 on the right, T' = T exp([w, v]), so pc' ≈ pc + pc x w - v and
        # d(a.pc')/dw = a x pc, d(a.pc')/dv = -a
        f = (self.inv_sigma * sqrt_w)[:, None]
        J = np.empty((n, 2, 6))
        x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
        J[:, 0, 0] = a_u[:, 1] * z - a_u[:, 2] * y  # a_u x pc (np.cross is slow for small rows)
        J[:, 0, 1] = a_u[:, 2] * x - a_u[:, 0] * z
        J[:, 0, 2] = a_u[:, 0] * y - a_u[:, 1] * x
        J[:, 0, 3:] = -a_u
        J[:, 1, 0] = a_v[:, 1] * z - a_v[:, 2] * y  # a_v x pc, with a_v[0] = 0
        J[:, 1, 1] = a_v[:, 2] * x
        J[:, 1, 2] = -a_v[:, 1] * x
        J[:, 1, 3:] = -a_v
        J *= f[:, :, None]
        H[0] = J.reshape(2 * n, 6)
        return (e * sqrt_w[:, None]).ravel()


POSE_SOLVERS = ("numba", "gtsam")


def optimize_pose(
    T_cam_world_init,
    points_world,
    keypoints_uv,
    levels,
    K,
    rounds: int = 4,
    chi2: float = CHI2_2DOF,
    scale_factor: float = 1.2,
    huber_delta: float = HUBER_2DOF,
    iterations: int = 10,
    min_inliers: int = 10,
    robust_rounds: int = 2,
    solver: str = "numba",
) -> PoseOptResult:
    """Pose-only optimisation of one camera against fixed map points (ORB-SLAM's PoseOptimization).

    Runs ``rounds`` rounds of up to ``iterations`` Levenberg–Marquardt iterations,
    each starting from the initial pose as ORB-SLAM does; after each
    round every observation (inliers and current outliers) is reclassified by
    its whitened squared error against ``chi2``, and outliers are excluded from
    the next round. The Huber kernel is used in the first ``robust_rounds``
    rounds and dropped afterwards (ORB-SLAM drops it at round index 2).
    A round whose kernel and inlier set equal the previous round's is skipped:
    from the same start it would return the same pose (the result is the same
    as running it, at a third less solver time on a typical frame).

    Parameters
    ----------
    T_cam_world_init : (4, 4) float64
        Initial pose, world -> camera (e.g. from the motion model).
    points_world : (n, 3) float64
        Map points in the world frame (kept fixed).
    keypoints_uv : (n, 2) float64
        Matched undistorted keypoints, pixels.
    levels : (n,) int
        Pyramid level of each keypoint; sigma = scale_factor ** level pixels.
    K : (3, 3) float64
        Camera matrix of the undistorted image.
    rounds, chi2, scale_factor, huber_delta, iterations, robust_rounds
        ORB-SLAM's values by default (4, 5.991, 1.2, sqrt(5.991), 10, 2).
    min_inliers : int
        ``ok`` requires at least this many inliers (ORB-SLAM stops below 10 edges).
    solver : {"numba", "gtsam"}
        ``"numba"`` (default): the fused LM kernel of :mod:`geoexplore.slam.pose_kernels`.
        ``"gtsam"``: ``gtsam.LevenbergMarquardtOptimizer`` on one vectorised
        CustomFactor, the reference the numba LM follows step for step (same
        model, retraction, damping schedule and stopping rules; ~10x slower,
        docs/slam_backend.md).

    Returns
    -------
    PoseOptResult
        Falsy with a reason when there are too few correspondences or inliers
        or the optimisation fails.
    """
    if solver not in POSE_SOLVERS:
        raise SlamError(f"solver must be one of {POSE_SOLVERS}, got {solver!r}")
    T0 = _check_T(T_cam_world_init, "T_cam_world_init")
    P = as_points(points_world, "points_world", allow_empty=True)
    uv = as_points(keypoints_uv, "keypoints_uv", dim=2, allow_empty=True)
    lv = np.asarray(levels).reshape(-1)
    K = _check_K(K)
    n = len(P)
    if len(uv) != n or len(lv) != n:
        raise SlamError(f"points_world, keypoints_uv and levels must have the same length, "
                        f"got {n}, {len(uv)}, {len(lv)}")
    need = max(min_inliers, 3)
    if n < need:
        return PoseOptResult(T0.copy(), np.zeros(n, bool), 0, False, f"only {n} correspondences (< {need})")

    inv_sigma = level_inv_sigma(lv, scale_factor)
    rounds_of = _gtsam_pose_rounds if solver == "gtsam" else _numba_pose_rounds
    run, classify, pose, matrix_of = rounds_of(K, P, uv, inv_sigma, huber_delta, T0, iterations)
    inlier = np.ones(n, dtype=bool)
    last = None  # (robust, inlier mask) of the round that produced pose
    for r in range(rounds):
        robust = r < robust_rounds
        if last is not None and last[0] == robust and np.array_equal(last[1], inlier):
            # every round starts from pose0: the same kernel on the same inliers gives the same
            # pose and the same classification again, so the round would change nothing
            continue
        if int(inlier.sum()) < min_inliers:
            break  # ORB-SLAM stops when fewer than 10 edges are left
        last = (robust, inlier)
        pose, failure = run(robust, inlier)
        if failure:
            return PoseOptResult(T0.copy(), np.zeros(n, bool), 0, False, f"optimisation failed: {failure}")
        inlier = classify(pose) <= chi2
    T_cw = np.linalg.inv(matrix_of(pose))
    T_cw[3] = (0, 0, 0, 1)
    n_in = int(inlier.sum())
    if n_in < min_inliers:
        return PoseOptResult(T_cw, inlier, n_in, False, f"only {n_in} inliers (< {min_inliers})")
    return PoseOptResult(T_cw, inlier, n_in, True, "ok")


def _gtsam_pose_rounds(K, P, uv, inv_sigma, huber_delta, T0, iterations):
    """``(run, classify, pose0, matrix_of)`` of the GTSAM reference: LM on one CustomFactor per round.

    ``run(robust, inlier) -> (pose, failure)`` runs one round from the initial pose,
    ``classify(pose)`` returns every observation's whitened squared error and
    ``matrix_of(pose)`` the (4, 4) ``T_world_cam``; here a pose is that matrix.
    """
    gtsam = _gtsam()
    prob = _PoseOnlyProblem(K, P, uv, inv_sigma, huber_delta)
    key = gtsam.symbol("x", 0)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(iterations))
    params.setVerbosityLM("SILENT")
    pose0 = _pose3_from_T_cam_world(T0)

    def run(robust, inlier):
        prob.robust = robust
        m = prob.select(inlier)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * m), [key], prob.error_function))
        values = gtsam.Values()
        values.insert(key, pose0)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError as exc:  # indeterminant system: too few or degenerate points
            return None, str(exc)
        return result.atPose3(key).matrix(), ""

    return run, prob.chi2, pose0.matrix(), lambda T_wc: T_wc


def _numba_pose_rounds(K, P, uv, inv_sigma, huber_delta, T0, iterations):
    """As :func:`_gtsam_pose_rounds` for the numba LM (:func:`geoexplore.slam.pose_kernels.pose_lm`).

    A pose is ``(R, t)`` of ``T_world_cam``.
    """
    from geoexplore.slam import pose_kernels as pk

    cam = np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]])
    # T_world_cam = inverse(T_cam_world), written as _pose3_from_T_cam_world does
    R0 = np.ascontiguousarray(T0[:3, :3].T)
    t0 = -(T0[:3, :3].T @ T0[:3, 3])
    k = float(huber_delta)
    it = int(iterations)

    def run(robust, inlier):
        R, t, status, _ = pk.pose_lm(R0, t0, P, uv, inv_sigma, inlier, cam, k, robust, it)
        if status != pk.STATUS_OK:
            return None, "the reprojection error is not finite"
        return (R, t), ""

    def classify(pose):
        return pk.pose_chi2(pose[0], pose[1], P, uv, inv_sigma, cam)

    def matrix_of(pose):
        T = np.eye(4)
        T[:3, :3] = pose[0]
        T[:3, 3] = pose[1]
        return T

    return run, classify, (R0, t0), matrix_of


# --------------------------------------------------------------------------------------------------
# Bundle adjustment (ORB-SLAM Optimizer::LocalBundleAdjustment / GlobalBundleAdjustemnt)
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BAResult:
    """Result of :func:`local_bundle_adjust` / :func:`global_bundle_adjust`; falsy on failure.

    Attributes
    ----------
    kf_poses : dict[int, (4, 4) float64]
        Optimised ``T_cam_world`` of every keyframe that was passed in (fixed ones unchanged).
    point_xyz : dict[int, (3,) float64]
        Optimised map points.
    outlier_observations : set[tuple[int, int]]
        ``(kf_id, pt_id)`` observations whose final chi-square exceeds the threshold
        or that lie behind the camera; the caller erases them from the map. Points
        with a single observation are not optimised (their depth is free) and not judged.
    ok, reason
    initial_rms_px, final_rms_px : float
        RMS reprojection error (pixels) of all observations in front of their camera before,
        and of the final inliers of points seen at least twice after.
    time_ms : float
    """

    kf_poses: dict
    point_xyz: dict
    outlier_observations: set
    ok: bool
    reason: str = "ok"
    initial_rms_px: float = float("nan")
    final_rms_px: float = float("nan")
    time_ms: float = 0.0
    extra: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.ok)


def _obs_arrays(observations):
    if len(observations) == 0:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
    arr = np.asarray(observations, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise SlamError(f"observations must be (kf_id, pt_id, u, v, level) tuples, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise SlamError("observations contain a non-finite value")
    return arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64), arr[:, 2:4].copy(), arr[:, 4]


def _kf_groups(kf: np.ndarray) -> list:
    """``[(kf_id, observation indices)]`` per keyframe, built once per BA for :func:`_obs_chi2`."""
    order = np.argsort(kf, kind="stable")
    ids, starts = np.unique(kf[order], return_index=True)
    return list(zip(ids.tolist(), np.split(order, starts[1:])))


def _obs_chi2(K, kf_poses, P, groups, uv, inv_sigma):
    """Whitened squared errors per observation (inf when behind the camera) and pixel errors.

    ``P`` (m, 3) holds the observed point of each observation; ``groups`` is :func:`_kf_groups`.
    """
    chi = np.empty(len(P))
    px = np.empty(len(P))
    for i, m in groups:
        proj, pc = _project(K, kf_poses[i], P[m])
        d = proj - uv[m]
        sq = np.einsum("ij,ij->i", d, d)
        c = sq * inv_sigma[m] ** 2
        c[pc[:, 2] <= _MIN_DEPTH] = np.inf
        chi[m] = c
        px[m] = sq
    return chi, px


def _rms(px, mask):
    return float(np.sqrt(px[mask].mean())) if mask.any() else float("nan")


def local_bundle_adjust(
    kf_poses: dict,
    fixed_kf_ids: set,
    point_xyz: dict,
    observations: list,
    K,
    iterations: int = 10,
    chi2: float = CHI2_2DOF,
    scale_factor: float = 1.2,
    huber_delta: float = HUBER_2DOF,
    first_pass_iterations: int = 5,
    rel_tol: float = 1e-4,
    release=None,
) -> BAResult:
    """Local bundle adjustment of keyframe poses and map points in GTSAM (ORB-SLAM's LocalBundleAdjustment).

    The graph has one pose ``X(i)`` (GTSAM ``Pose3`` = ``T_world_cam``) per free keyframe
    and one ``L(j)`` per point, and one ``GenericProjectionFactorCal3_S2`` per
    observation (``TriangulationFactorCal3_S2`` in a fixed keyframe) with a Huber kernel
    on an isotropic noise of ``scale_factor**level`` pixels. It runs like ORB-SLAM:
    ``first_pass_iterations`` LM iterations with the robust kernel, then observations
    with chi-square > ``chi2`` or behind the camera are removed and ``iterations`` more
    run without the kernel. Finally every observation of a point seen at least twice is
    classified against ``chi2`` again. Points seen by a single keyframe are not
    optimised (their depth is free).

    Gauge: ``fixed_kf_ids`` are constant cameras, not variables: their observations are
    ``TriangulationFactorCal3_S2`` factors on the point alone (the returned poses of fixed
    keyframes are the input ones, bit for bit). A monocular map has 7
    gauge freedoms (pose + scale), so at least 2 keyframes must be fixed; when
    fewer are given, the oldest (smallest id) observed keyframes are added to the
    fixed set until there are 2 (``extra["fixed_kf_ids"]`` reports the set).

    Parameters
    ----------
    kf_poses : dict[int, (4, 4)]
        ``T_cam_world`` of every keyframe that observes the points (local and fixed).
    fixed_kf_ids : set[int]
        Keyframes kept constant (ORB-SLAM: those that see local points but are not local).
    point_xyz : dict[int, (3,)], or a pair (ids (n,) int, xyz (n, 3))
        World positions of the local map points. ``extra["point_rows"]`` of the result gives the
        optimised ones as such a pair, ids ascending.
    observations : (n, 5) array-like or list of (kf_id, pt_id, u, v, level)
        Undistorted keypoint pixels and their pyramid level.
    K : (3, 3)
    iterations, chi2, scale_factor, huber_delta, first_pass_iterations
    rel_tol : float
        LM stops early when the relative cost decrease falls below this. 1e-4 instead of GTSAM's
        1e-5 saves ~3 of 8 iterations on a 10-keyframe window for a 0.01 % higher cost and a
        0.1 mm different pose (benchmarks/bench_backend.py).
    release : callable, optional
        Given each pass's GTSAM graph, values and result, which are otherwise freed as the call returns
        (~1.4 ms for the ~3600 factors of a maze BA). The BA worker frees them after it has sent the
        solution (:mod:`geoexplore.slam.ba_worker`).

    Returns
    -------
    BAResult
    """
    return _bundle_adjust(kf_poses, fixed_kf_ids, point_xyz, observations, K, iterations, chi2, scale_factor,
                          huber_delta, first_pass_iterations, robust_first=True, rel_tol=rel_tol, release=release)


def _point_rows(point_xyz) -> tuple[np.ndarray, np.ndarray]:
    """``point_xyz`` (a dict, or an ``(ids, xyz)`` pair) as (ids (n,) int64 ascending, xyz (n, 3) float64)."""
    if isinstance(point_xyz, tuple):
        ids = np.asarray(point_xyz[0], np.int64).ravel()
        xyz = np.asarray(point_xyz[1], np.float64)
        if xyz.shape != (len(ids), 3):
            raise SlamError(f"point_xyz must pair {len(ids)} ids with ({len(ids)}, 3) positions, got {xyz.shape}")
    else:
        ids = np.fromiter((int(j) for j in point_xyz), np.int64, len(point_xyz))
        try:
            xyz = np.array([np.ravel(v) for v in point_xyz.values()], np.float64).reshape(len(ids), 3)
        except ValueError:
            bad = next(j for j, v in point_xyz.items() if np.size(v) != 3)
            raise SlamError(f"point_xyz[{bad}] must be (3,), got {np.shape(point_xyz[bad])}") from None
    if not np.isfinite(xyz).all():
        bad = int(ids[np.flatnonzero(~np.isfinite(xyz).all(axis=1))[0]])
        raise SlamError(f"point_xyz[{bad}] has non-finite values")
    order = np.argsort(ids, kind="stable")
    ids, xyz = ids[order], xyz[order]
    if len(ids) > 1 and (np.diff(ids) == 0).any():
        raise SlamError(f"point_xyz has the id {int(ids[np.flatnonzero(np.diff(ids) == 0)[0]])} twice")
    return ids, xyz


def _bundle_adjust(kf_poses, fixed_kf_ids, point_xyz, observations, K, iterations, chi2, scale_factor, huber_delta,
                   first_pass_iterations, robust_first, rel_tol=1e-4, release=None):
    gtsam = _gtsam()
    from gtsam.symbol_shorthand import L, X

    t_start = time.perf_counter()
    K = _check_K(K)
    poses = {int(i): _check_T(T, f"kf_poses[{i}]") for i, T in kf_poses.items()}
    pt_ids, P0 = _point_rows(point_xyz)
    kf, pt, uv, lv = _obs_arrays(observations)
    unknown_kf = set(np.unique(kf).tolist()) - poses.keys()
    row = np.searchsorted(pt_ids, pt)  # observation -> row of its point in pt_ids / P
    known = row < len(pt_ids)
    known[known] = pt_ids[row[known]] == pt[known]
    if unknown_kf or not known.all():
        raise SlamError(f"observations reference unknown keyframes {sorted(unknown_kf)[:5]} "
                        f"or points {sorted(set(pt[~known].tolist()))[:5]}")
    if len(kf) == 0 or len(pt_ids) == 0:
        return BAResult(poses, dict(zip(pt_ids.tolist(), P0)), set(), False, "no observations")
    inv_sigma = level_inv_sigma(lv, scale_factor)
    groups = _kf_groups(kf)
    chi_before, px_before = _obs_chi2(K, poses, P0[row], groups, uv, inv_sigma)
    initial_rms = _rms(px_before, np.isfinite(chi_before))
    fixed_req = {int(i) for i in fixed_kf_ids}

    cal = _cal3_s2(K)
    sigmas = 1.0 / inv_sigma
    # one noise model per distinct level: the models are shared between factors
    levels_u, level_idx = np.unique(sigmas, return_inverse=True)
    base_models = [gtsam.noiseModel.Isotropic.Sigma(2, float(s)) for s in levels_u]
    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(huber_delta))
    robust_models = [gtsam.noiseModel.Robust.Create(huber, m) for m in base_models]
    # per-observation factor arguments, built once: the factor loop below is the Python cost of a BA
    uv_rows = list(uv)
    pt_keys = [L(j) for j in pt_ids.tolist()]
    obs_lkey = [pt_keys[r] for r in row.tolist()]
    kf_keys = {i: X(i) for i in poses}
    obs_kf = kf.tolist()
    obs_xkey = [kf_keys[i] for i in obs_kf]
    level_of = level_idx.tolist()
    factor = gtsam.GenericProjectionFactorCal3_S2
    tri_factor = gtsam.TriangulationFactorCal3_S2
    cur_poses, cur_P = dict(poses), P0.copy()
    used_fixed: set[int] = set()

    def constrained(active):
        """Observations of points seen at least twice among ``active`` (a single view leaves depth free)."""
        cnt = np.bincount(row[active], minlength=len(pt_ids))
        return active & (cnt[row] >= 2)

    def run_pass(active, robust, iters):
        """One LM run over the observations in ``active``, from the current estimate."""
        use = constrained(active)
        if not use.any():
            return
        kfs = sorted(set(kf[use].tolist()))
        rows = np.unique(row[use])  # ascending ids, so also the order of their L keys
        fixed = {i for i in fixed_req if i in kfs}
        for i in kfs:  # monocular gauge: 6 dof of pose + 1 of scale need two fixed keyframes
            if len(fixed) >= 2:
                break
            fixed.add(i)
        used_fixed.update(fixed)
        # The fixed keyframes are constants, not variables (g2o's fixed vertices in ORB-SLAM): their
        # observations are TriangulationFactors on the point alone. Priors on pose variables would
        # put 6 more dimensions per fixed keyframe into every landmark clique they see.
        free = [i for i in kfs if i not in fixed]
        cameras = {i: gtsam.PinholeCameraCal3_S2(_pose3_from_T_cam_world(cur_poses[i]), cal) for i in fixed}
        values = gtsam.Values()
        for i in free:
            values.insert(X(i), _pose3_from_T_cam_world(cur_poses[i]))
        for r in rows.tolist():
            values.insert(pt_keys[r], cur_P[r])
        graph = gtsam.NonlinearFactorGraph()
        models = robust_models if robust else base_models
        add = graph.add
        # one factor per observation, in observation order
        for o in np.flatnonzero(use).tolist():
            cam = cameras.get(obs_kf[o])
            if cam is None:
                add(factor(uv_rows[o], models[level_of[o]], obs_xkey[o], obs_lkey[o], cal))
            else:
                add(tri_factor(cam, uv_rows[o], models[level_of[o]], obs_lkey[o]))
        # eliminate the landmarks first and the poses last (the Schur complement of BA): faster than COLAMD
        ordering = gtsam.Ordering()
        for r in rows.tolist():
            ordering.push_back(pt_keys[r])
        for i in free:
            ordering.push_back(X(i))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(iters))
        params.setRelativeErrorTol(float(rel_tol))
        params.setVerbosityLM("SILENT")
        params.setOrdering(ordering)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        for i in free:
            cur_poses[i] = _T_cam_world_from_pose3(result.atPose3(X(i)))
        # every Point3 of the result, in key order: the rows above
        cur_P[rows] = gtsam.utilities.extractPoint3(result).reshape(-1, 3)
        if release is not None:  # freeing thousands of factors takes ~1.4 ms: let the caller do it later
            release((graph, values, result))

    active = np.isfinite(chi_before)  # points behind a camera would make the factor throw
    try:
        if first_pass_iterations > 0:
            run_pass(active, robust_first, first_pass_iterations)
            if iterations > 0:
                chi_mid, _ = _obs_chi2(K, cur_poses, cur_P[row], groups, uv, inv_sigma)
                # ORB-SLAM: drop outliers and points behind the camera, then optimise without the kernel
                active = chi_mid <= chi2
        if iterations > 0:
            run_pass(active, False, iterations)
    except RuntimeError as exc:
        log.warning("bundle adjustment failed: %s", exc)
        return BAResult(poses, dict(zip(pt_ids.tolist(), P0)), set(), False, f"optimisation failed: {exc}",
                        initial_rms, initial_rms, 1e3 * (time.perf_counter() - t_start))
    chi_after, px_after = _obs_chi2(K, cur_poses, cur_P[row], groups, uv, inv_sigma)
    # only observations of points the BA could move are judged; points seen once are left as they were
    judged = constrained(np.ones(len(kf), bool))
    bad = judged & (chi_after > chi2)
    outliers = set(zip(kf[bad].tolist(), pt[bad].tolist()))
    dt = 1e3 * (time.perf_counter() - t_start)
    return BAResult(cur_poses, dict(zip(pt_ids.tolist(), cur_P)), outliers, True, "ok", initial_rms,
                    _rms(px_after, judged & ~bad), dt,
                    {"fixed_kf_ids": used_fixed, "n_factors": int(constrained(np.isfinite(chi_before)).sum()),
                     "point_rows": (pt_ids, cur_P)})


def global_bundle_adjust(kf_poses: dict, point_xyz: dict, observations: list, K, fixed_kf_ids=None,
                         iterations: int = 10, chi2: float = CHI2_2DOF, scale_factor: float = 1.2,
                         huber_delta: float = HUBER_2DOF, rel_tol: float = 1e-4) -> BAResult:
    """Global bundle adjustment of all keyframes and points (ORB-SLAM's GlobalBundleAdjustemnt).

    Every projection has a Huber kernel for all ``iterations`` (ORB-SLAM runs GBA
    once with the kernel, no second pass); outliers are classified at the end.
    Gauge: ``fixed_kf_ids`` (default: the oldest keyframe) plus, for the monocular
    scale, the next-oldest keyframe when only one is given.

    Parameters and result as :func:`local_bundle_adjust`.
    """
    fixed = {min(kf_poses)} if fixed_kf_ids is None and kf_poses else set(fixed_kf_ids or ())
    return _bundle_adjust(kf_poses, fixed, point_xyz, observations, K, 0, chi2, scale_factor, huber_delta,
                          iterations, robust_first=True, rel_tol=rel_tol)


# --------------------------------------------------------------------------------------------------
# Essential-graph optimisation with Sim(3) vertices (ORB-SLAM Optimizer::OptimizeEssentialGraph)
# --------------------------------------------------------------------------------------------------
def _sim3_to_gtsam(S):
    """geoexplore ``Sim3`` (x -> s R x + t) to ``gtsam.Similarity3`` (x -> s (R x + t'), so t' = t / s)."""
    gtsam = _gtsam()
    return gtsam.Similarity3(gtsam.Rot3(np.asarray(S.R)), np.asarray(S.t) / S.s, float(S.s))


def _sim3_from_gtsam(G):
    from geoexplore.geometry import Sim3

    s = float(G.scale())
    return Sim3(s, G.rotation().matrix(), np.asarray(G.translation()) * s)


def sim3_from_T(T_cam_world):
    """A rigid ``T_cam_world`` as a Sim(3) with s = 1."""
    from geoexplore.geometry import Sim3

    return Sim3(1.0, T_cam_world[:3, :3], T_cam_world[:3, 3])


def T_from_sim3(S_cw) -> np.ndarray:
    """ORB-SLAM's Sim(3) -> SE(3) after the pose graph: ``[R, t / s]`` (the camera keeps its centre)."""
    T = np.eye(4)
    T[:3, :3] = S_cw.R
    T[:3, 3] = S_cw.t / S_cw.s
    return T


@dataclass(frozen=True)
class PoseGraphResult:
    """Result of :func:`pose_graph_sim3`; falsy on failure.

    Attributes
    ----------
    S_cw : dict[int, Sim3]
        Optimised world -> camera similarities.
    kf_poses : dict[int, (4, 4)]
        The rigid poses ``T_cam_world = [R, t / s]`` to write back.
    ok, reason
    initial_error, final_error : float
        Graph error (0.5 sum of squared whitened residuals) before and after.
    """

    S_cw: dict
    kf_poses: dict
    ok: bool
    reason: str = "ok"
    initial_error: float = float("nan")
    final_error: float = float("nan")

    def __bool__(self) -> bool:
        return bool(self.ok)


def pose_graph_sim3(kf_poses: dict, edges, loop_edges, corrected_S_cw: dict | None = None,
                    fixed_kf_ids=None, iterations: int = 20, edge_sigma: float = 1.0,
                    loop_sigma: float = 1.0) -> PoseGraphResult:
    """Essential-graph optimisation over Sim(3) keyframe poses in GTSAM (monocular loop closing).

    Keys ``X(i)`` hold ``S_wc`` (camera -> world) of each keyframe as a
    ``gtsam.Similarity3``; each edge ``(i, j)`` is a ``BetweenFactorSimilarity3``
    measuring ``S_ci_cj``:

    * ``edges`` (spanning tree, strong covisibility, old loops): measured from the
      poses *before* the correction, ``kf_poses`` (scale 1), so the graph keeps the
      local shape of the map;
    * ``loop_edges`` (the new loop connections): measured from the *corrected*
      values ``corrected_S_cw`` (those from the Sim3 solver propagated to the
      current keyframe's neighbourhood), so the graph pulls the loop closed.

    Parameters
    ----------
    kf_poses : dict[int, (4, 4)]
        ``T_cam_world`` of every keyframe before the correction.
    edges, loop_edges : iterable of (int, int)
    corrected_S_cw : dict[int, Sim3], optional
        Corrected world -> camera similarities (initial values for these keyframes).
    fixed_kf_ids : set[int], optional
        Pinned keyframes (ORB-SLAM: the loop keyframe); default the oldest one.
    iterations : int
        Levenberg–Marquardt iterations (ORB-SLAM: 20).
    edge_sigma, loop_sigma : float
        Isotropic sigma of the 7-dof residual of normal and loop edges (ORB-SLAM: identity information).

    Returns
    -------
    PoseGraphResult
    """
    gtsam = _gtsam()
    from gtsam.symbol_shorthand import X

    corrected_S_cw = dict(corrected_S_cw or {})
    poses = {int(i): _check_T(T, f"kf_poses[{i}]") for i, T in kf_poses.items()}
    if not poses:
        return PoseGraphResult({}, {}, False, "no keyframes")
    edges = [(int(a), int(b)) for a, b in edges]
    loop_edges = [(int(a), int(b)) for a, b in loop_edges]
    for a, b in edges + loop_edges:
        if a not in poses or b not in poses:
            raise SlamError(f"pose graph edge ({a}, {b}) references an unknown keyframe")
    unknown = set(corrected_S_cw) - poses.keys()
    if unknown:
        raise SlamError(f"corrected_S_cw has unknown keyframes {sorted(unknown)[:5]}")
    fixed = {min(poses)} if not fixed_kf_ids else {int(i) for i in fixed_kf_ids}
    before = {i: sim3_from_T(T) for i, T in poses.items()}
    init = {i: corrected_S_cw.get(i, before[i]) for i in poses}

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, S in init.items():
        values.insert(X(i), _sim3_to_gtsam(S.inverse()))
    edge_model = gtsam.noiseModel.Isotropic.Sigma(7, float(edge_sigma))
    loop_model = gtsam.noiseModel.Isotropic.Sigma(7, float(loop_sigma))
    seen = set()
    for (a, b), src, model in [(e, init, loop_model) for e in loop_edges] + [(e, before, edge_model) for e in edges]:
        key = (min(a, b), max(a, b))
        if a == b or key in seen:
            continue  # one factor per pair; loop edges come first and win
        seen.add(key)
        S_ab = src[a] @ src[b].inverse()  # S_ca_cb = S_ca_w S_w_cb
        graph.add(gtsam.BetweenFactorSimilarity3(X(a), X(b), _sim3_to_gtsam(S_ab), model))
    pin = gtsam.noiseModel.Isotropic.Sigma(7, 1e-6)
    for i in sorted(fixed):
        # gauge: a Sim(3) graph is free up to one similarity (7 dof); pinning the loop keyframe removes it
        graph.add(gtsam.PriorFactorSimilarity3(X(i), values.atSimilarity3(X(i)), pin))
    e0 = graph.error(values)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(iterations))
    params.setVerbosityLM("SILENT")
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as exc:
        log.warning("pose graph optimisation failed: %s", exc)
        return PoseGraphResult(init, {i: T_from_sim3(S) for i, S in init.items()}, False,
                               f"optimisation failed: {exc}", e0, e0)
    S_cw = {i: _sim3_from_gtsam(result.atSimilarity3(X(i))).inverse() for i in poses}
    return PoseGraphResult(S_cw, {i: T_from_sim3(S) for i, S in S_cw.items()}, True, "ok", e0, graph.error(result))
