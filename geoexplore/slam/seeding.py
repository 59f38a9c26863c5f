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
