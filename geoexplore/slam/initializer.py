"""Monocular two-view initialisation (ORB-SLAM ``Initializer``; Mur-Artal et al. 2015, sec. IV).

A homography and a fundamental matrix are fitted to the same matches, each scored
with ORB-SLAM's symmetric transfer score

    S_M = sum_i  rho(d^2_cr(x_c, x_r)) + rho(d^2_rc(x_r, x_c)),   rho(d^2) = Gamma - d^2/sigma^2 if d^2/sigma^2 < T_M

(T_H = 5.991, T_F = 3.841, Gamma = 5.991). The homography is chosen when
``R_H = S_H / (S_H + S_F) > 0.40``. The chosen model is decomposed into its motion
hypotheses (4 for E, up to 8 for H; OpenCV returns the 4 physically distinct ones),
each is checked by triangulation (cheirality, reprojection error < 2 sigma, parallax)
and accepted only if one hypothesis is clearly best, enough points are triangulated
and their parallax exceeds 1 degree. A static or purely rotating camera gives no
parallax and is refused.
"""

import logging
from dataclasses import dataclass, field

import numpy as np

from geoexplore.slam.config import InitConfig
from geoexplore.slam.seeding import ransac_order

log = logging.getLogger(__name__)

CHI2_1DOF = 3.841
CHI2_2DOF = 5.991


@dataclass(frozen=True)
class TwoViewResult:
    """Result of :func:`reconstruct_two_view`; falsy when initialisation must not happen.

    Attributes
    ----------
    ok : bool
    reason : str
    model : str
        ``"H"`` or ``"F"`` (``""`` when nothing was fitted).
    T_c2_c1 : (4, 4) float64
        Motion from camera 1 to camera 2, translation scaled so that the median depth of
        the triangulated points in camera 1 is 1.
    points_c1 : (n, 3) float64
        Triangulated points (camera-1 frame, same scale), one per match; rows of bad matches are NaN.
    good : (n,) bool
        Matches with a good triangulation.
    parallax_deg : float
    rh : float
        ``S_H / (S_H + S_F)``.
    """

    ok: bool
    reason: str
    model: str = ""
    T_c2_c1: np.ndarray = field(default_factory=lambda: np.eye(4))
    points_c1: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    good: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    parallax_deg: float = 0.0
    rh: float = float("nan")

    def __bool__(self) -> bool:
        return bool(self.ok)

    @property
    def n_good(self) -> int:
        return int(self.good.sum())


def triangulate(P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of matched pixels, vectorised (Hartley & Zisserman eq. 12.2).

    Parameters
    ----------
    P1, P2 : (3, 4)
        Projection matrices.
    uv1, uv2 : (n, 2)

    Returns
    -------
    (n, 3) float64
        Points (non-finite where the solution is at infinity).
    """
    n = len(uv1)
    A = np.empty((n, 4, 4))
    A[:, 0] = uv1[:, :1] * P1[2] - P1[0]
    A[:, 1] = uv1[:, 1:2] * P1[2] - P1[1]
    A[:, 2] = uv2[:, :1] * P2[2] - P2[0]
    A[:, 3] = uv2[:, 1:2] * P2[2] - P2[1]
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:4]


def homography_score(H21, uv1, uv2, sigma=1.0):
    """ORB-SLAM ``CheckHomography``: score and inlier mask of a homography mapping image 1 to 2."""
    inv_s2 = 1.0 / sigma**2
    H12 = np.linalg.inv(H21)
    score = np.zeros(len(uv1))
    inl = np.ones(len(uv1), bool)
    for H, a, b in ((H21, uv1, uv2), (H12, uv2, uv1)):
        x = np.c_[a, np.ones(len(a))] @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = x[:, :2] / x[:, 2:3]
        chi = ((proj - b) ** 2).sum(1) * inv_s2
        chi = np.where(np.isfinite(chi), chi, np.inf)
        ok = chi <= CHI2_2DOF
        inl &= ok
        score += np.where(ok, CHI2_2DOF - chi, 0.0)
    return float(score.sum()), inl


def fundamental_score(F21, uv1, uv2, sigma=1.0):
    """ORB-SLAM ``CheckFundamental``: point-to-epipolar-line distances in both images."""
    inv_s2 = 1.0 / sigma**2
    score = np.zeros(len(uv1))
    inl = np.ones(len(uv1), bool)
    for F, a, b in ((F21, uv1, uv2), (F21.T, uv2, uv1)):
        lines = np.c_[a, np.ones(len(a))] @ F.T
        num = (lines[:, :2] * b).sum(1) + lines[:, 2]
        chi = num**2 / np.maximum((lines[:, :2] ** 2).sum(1), 1e-18) * inv_s2
        ok = chi <= CHI2_1DOF
        inl &= ok
        score += np.where(ok, CHI2_2DOF - chi, 0.0)  # ORB-SLAM scores with the 2-dof constant
    return float(score.sum()), inl


def check_rt(R, t, uv1, uv2, inliers, K, sigma=1.0):
    """Triangulate with a motion hypothesis and count good points (ORB-SLAM ``CheckRT``).

    Returns
    -------
    n_good : int
    points : (n, 3)
    good : (n,) bool
    parallax_deg : float
        Parallax of the 50th largest angle (ORB-SLAM's robust parallax).
    """
    P1 = K @ np.c_[np.eye(3), np.zeros(3)]
    P2 = K @ np.c_[R, t.reshape(3)]
    X = triangulate(P1, P2, uv1, uv2)
    finite = np.isfinite(X).all(1) & inliers
    Xs = np.where(finite[:, None], X, 0.0)
    O2 = -R.T @ t.reshape(3)
    n1 = Xs
    n2 = Xs - O2
    cos_par = (n1 * n2).sum(1) / np.maximum(np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1), 1e-18)
    X2 = Xs @ R.T + t.reshape(3)
    z1, z2 = Xs[:, 2], X2[:, 2]
    th2 = 4.0 * sigma**2
    with np.errstate(divide="ignore", invalid="ignore"):
        p1 = Xs[:, :2] / z1[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        p2 = X2[:, :2] / z2[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        e1 = ((p1 - uv1) ** 2).sum(1)
        e2 = ((p2 - uv2) ** 2).sum(1)
    low_par = cos_par >= 0.99998
    # points with almost no parallax may have any depth sign: ORB-SLAM only tests depth above it
    depth_ok = low_par | ((z1 > 0) & (z2 > 0))
    ok = finite & depth_ok & (e1 <= th2) & (e2 <= th2)
    good = ok & ~low_par
    n_good = int(ok.sum())
    if good.any():
        cp = np.sort(cos_par[ok])
        idx = min(50, len(cp) - 1)
        parallax = float(np.degrees(np.arccos(np.clip(cp[idx], -1, 1))))
    else:
        parallax = 0.0
    return n_good, X, good, parallax


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def refine_motion(R, t, uv1, uv2, K):
    """Refine (R, t) of an essential matrix by minimising the Sampson error of the inliers.

    The 5-point RANSAC solution is the best minimal sample, not the least-squares fit;
    ORB-SLAM fixes this with a global BA after initialisation. Here a 5-dof Levenberg-Marquardt
    on ``R exp(w)`` and the unit direction of ``t`` (Hartley & Zisserman eq. 11.9) does it
    before triangulation, so the map starts from the refined motion.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    Kinv = np.linalg.inv(K)
    x1 = np.c_[uv1, np.ones(len(uv1))] @ Kinv.T
    x2 = np.c_[uv2, np.ones(len(uv2))] @ Kinv.T
    t0 = t / np.linalg.norm(t)
    a = np.cross(t0, [1.0, 0.0, 0.0] if abs(t0[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(t0, a)
    f = 0.5 * (K[0, 0] + K[1, 1])  # residuals in pixels

    def params(p):
        Rr = R @ Rotation.from_rotvec(p[:3]).as_matrix()
        tt = t0 + p[3] * a + p[4] * b
        return Rr, tt / np.linalg.norm(tt)

    def residual(p):
        Rr, tt = params(p)
        E = _skew(tt) @ Rr
        Ex1 = x1 @ E.T
        Etx2 = x2 @ E
        num = (x2 * Ex1).sum(1)
        den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
        return f * num / np.sqrt(np.maximum(den, 1e-18))

    sol = least_squares(residual, np.zeros(5), method="lm", max_nfev=50)
    Rr, tt = params(sol.x)
    return Rr, tt * np.linalg.norm(t)


def _decide(cands, n_inliers, cfg: InitConfig, similar_frac: float):
    """Pick the unique best hypothesis, or return a reason why none is accepted."""
    goods = np.array([c[0] for c in cands])
    order = np.argsort(-goods)
    best = cands[order[0]]
    n_min_good = max(int(0.9 * n_inliers), cfg.min_triangulated)
    if best[0] < n_min_good:
        return None, f"best hypothesis triangulates {best[0]} points (< {n_min_good})"
    n_similar = int((goods > similar_frac * best[0]).sum())
    if n_similar > 1:
        return None, f"{n_similar} motion hypotheses are similar (ambiguous)"
    if best[3] < cfg.min_parallax_deg:
        return None, f"parallax {best[3]:.2f} deg (< {cfg.min_parallax_deg} deg)"
    if int(best[2].sum()) < cfg.min_triangulated:
        return None, f"only {int(best[2].sum())} points with parallax (< {cfg.min_triangulated})"
    return best, "ok"


def reconstruct_two_view(uv1, uv2, K, config: InitConfig | None = None, seed: int = 0) -> TwoViewResult:
    """Relative motion and structure from matched undistorted pixels of two views.

    Parameters
    ----------
    uv1, uv2 : (n, 2) float64
        Matched undistorted keypoints, pixels.
    K : (3, 3)
    config : InitConfig
    seed : int
        Orders the matches the RANSACs see (:mod:`geoexplore.slam.seeding`): a run is reproducible,
        and another seed draws other samples.

    Returns
    -------
    TwoViewResult
        Falsy with a reason for too few matches, a static camera, pure rotation,
        too little parallax or an ambiguous decomposition.
    """
    import cv2

    config = config if config is not None else InitConfig()
    uv1 = np.asarray(uv1, np.float64).reshape(-1, 2)
    uv2 = np.asarray(uv2, np.float64).reshape(-1, 2)
    n = len(uv1)
    if n < max(config.min_matches, 8):
        return TwoViewResult(False, f"only {n} matches (< {config.min_matches})")
    flow = float(np.median(np.linalg.norm(uv2 - uv1, axis=1)))
    if flow < config.min_median_flow_px:
        return TwoViewResult(False, f"median keypoint motion {flow:.2f} px: camera static")
    sigma = config.sigma
    # the RANSACs see the matches in a seeded order (seeding.py); the scores below use the given order
    order = ransac_order(n, seed)
    r1, r2 = uv1[order], uv2[order]
    try:
        H, _ = cv2.findHomography(r1, r2, cv2.RANSAC, float(np.sqrt(CHI2_2DOF) * sigma),
                                  maxIters=config.ransac_iterations * 10, confidence=0.999)
    except cv2.error as exc:
        log.debug("homography RANSAC failed: %s", exc)
        H = None
    K = np.asarray(K, np.float64)
    # The essential matrix by the 5-point solver is better conditioned than E = K^T F K from the
    # 8-point F (it is a valid E by construction); it is scored as F = K^-T E K^-1 like ORB-SLAM's F.
    F = None
    thr = float(np.sqrt(CHI2_1DOF) * sigma)
    try:
        E, _ = cv2.findEssentialMat(r1, r2, K, cv2.RANSAC, 0.999, thr, maxIters=config.ransac_iterations * 5)
    except cv2.error as exc:
        # OpenCV's RANSAC 5-point solver asserts on some inputs whatever the seed (solvePoly's leading
        # coefficient ~0; seen on a testworld lawnmower frame pair). USAC's 5-point path (deterministic,
        # its own fixed seed) does not: use it for that pair.
        log.debug("essential-matrix RANSAC failed (%s); trying USAC", exc)
        try:
            E, _ = cv2.findEssentialMat(r1, r2, K, cv2.USAC_DEFAULT, 0.999, thr,
                                        maxIters=config.ransac_iterations * 5)
        except cv2.error as exc2:
            log.debug("essential-matrix USAC failed too (%s)", exc2)
            E = None
    if E is not None and E.shape == (3, 3):
        Kinv = np.linalg.inv(K)
        F = Kinv.T @ E @ Kinv
    SH, inl_h = homography_score(H, uv1, uv2, sigma) if H is not None else (0.0, np.zeros(n, bool))
    if F is not None and F.shape == (3, 3):
        SF, inl_f = fundamental_score(F, uv1, uv2, sigma)
    else:
        SF, inl_f = 0.0, np.zeros(n, bool)
    if SH + SF <= 0:
        return TwoViewResult(False, "neither a homography nor a fundamental matrix fits")
    rh = SH / (SH + SF)
    h_cands = []

    def from_h():
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
        cands = [check_rt(R, t.reshape(3), uv1, uv2, inl_h, K, sigma) + (R, t.reshape(3)) for R, t in zip(Rs, ts)]
        h_cands.extend(cands)
        return _decide(cands, int(inl_h.sum()), config, similar_frac=0.75)

    def agrees_with_h(best_e) -> bool:
        """The E solution must be one of the homography's strong hypotheses (same R within 1 deg, same t
        direction): a far, near-planar scene also lets E's depth-reversed twin pass the cheirality test."""
        top = max(c[0] for c in h_cands) if h_cands else 0
        for c in h_cands:
            if c[0] < 0.75 * top:
                continue
            dR = np.degrees(np.arccos(np.clip((np.trace(c[4].T @ best_e[4]) - 1) / 2, -1, 1)))
            th, te = c[5] / max(np.linalg.norm(c[5]), 1e-12), best_e[5] / max(np.linalg.norm(best_e[5]), 1e-12)
            if dR < 1.0 and th @ te > 0.99:
                return True
        return False

    def from_e():
        R1, R2, t = cv2.decomposeEssentialMat(E)
        t = t.reshape(3)
        cands = [check_rt(R, tt, uv1, uv2, inl_f, K, sigma) + (R, tt) for R in (R1, R2) for tt in (t, -t)]
        return _decide(cands, int(inl_f.sum()), config, similar_frac=0.7)

    if rh > config.rh_threshold:
        model, inl = "H", inl_h
        best, reason = from_h()
        if best is None and "ambiguous" in reason and SF > 0:
            # a homography of a dominant plane has two valid decompositions; the 5-point essential
            # matrix is not degenerate for planes, so let it decide (ORB-SLAM waits for more parallax)
            best_e, reason_e = from_e()
            if best_e is not None and agrees_with_h(best_e):
                model, inl, best, reason = "F", inl_f, best_e, reason_e
    else:
        model, inl = "F", inl_f
        best, reason = from_e()
    if best is None:
        return TwoViewResult(False, f"{model}: {reason}", model, rh=rh)
    _, X, good, parallax, R, t = best
    if model == "F" and int(inl.sum()) >= 8:
        Rr, tr = refine_motion(R, t, uv1[inl & good], uv2[inl & good], K) if int((inl & good).sum()) >= 8 \
            else (R, t)
        n2, X2, good2, par2 = check_rt(Rr, tr, uv1, uv2, inl, K, sigma)
        if n2 >= 0.95 * best[0] and good2.sum() >= config.min_triangulated and par2 >= config.min_parallax_deg:
            X, good, parallax, R, t = X2, good2, par2, Rr, tr
    depth = np.median(X[good, 2])
    if not depth > 0:
        return TwoViewResult(False, f"{model}: median depth {depth} not positive", model, rh=rh)
    s = 1.0 / depth  # scale the map to median depth 1 (ORB-SLAM CreateInitialMapMonocular)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * s
    pts = np.full((n, 3), np.nan)
    pts[good] = X[good] * s
    return TwoViewResult(True, "ok", model, T, pts, good, parallax, rh)
