"""How a run's seed reaches OpenCV's RANSACs.

OpenCV's RANSAC estimators (``findHomography``, ``findEssentialMat``, ``solvePnPRansac``) draw
their minimal samples from a generator that each call seeds with a constant of its own;
``cv2.setRNGSeed`` does not reach it, so until session 7 seeds 0, 1 and 2 gave bit-identical runs.
The seed reaches them through the order of their input instead: the correspondences are
permuted by a generator seeded with the run's seed before the call. The estimators then draw a
different sequence of samples for each seed, and the same one for the same seed.
"""

import numpy as np


def ransac_order(n: int, seed: int) -> np.ndarray:
    """A reproducible permutation (n,) intp of ``n`` correspondences for a RANSAC seeded with ``seed``."""
    return np.random.default_rng(int(seed)).permutation(int(n))


def pnp_ransac(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, seed: int, reproj_px: float,
               min_inliers: int = 10):
    """EPnP in OpenCV's RANSAC (300 iterations, confidence 0.99), seeded through the order of the matches.

    Parameters
    ----------
    xyz : (n, 3) float64
        Map points, world frame, metres.
    uv : (n, 2)
        Their undistorted pixels in the frame.
    K : (3, 3)
    seed : int
    reproj_px : float
        RANSAC inlier threshold, pixels.
    min_inliers : int
        Fewer RANSAC inliers count as no solution.

    Returns
    -------
    (4, 4) float64 ``T_cam_world``, or None.
    """
    import cv2

    order = ransac_order(len(xyz), seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(np.asarray(xyz, np.float64)[order], np.asarray(uv, np.float64)[order],
                                             K, None, iterationsCount=300, reprojectionError=float(reproj_px),
                                             confidence=0.99, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T
