"""Point-cloud accuracy: every estimated point against its nearest ground-truth point.

The estimated cloud is moved with the Sim(3) of the **trajectory** alignment,
never aligned on its own: aligning the cloud to the ground truth would hide the
very error it is meant to measure (thesis sec. 4). The nearest-neighbour
distances come from a scipy ``cKDTree`` over the ground truth, queried on all
cores. The thesis sampled 500 points because comparing all of them by brute
force "would require more than a day"; a KD-tree does all of them in seconds,
and ``sample`` keeps the thesis' protocol available (seeded).
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError, GeometryError
from geoexplore.eval.stats import ErrorStats, error_stats
from geoexplore.geometry import Sim3
from geoexplore.geometry.checks import as_points

QUERY_CHUNK = 65536  # points per KD-tree query, so progress can be reported


@dataclass(frozen=True)
class CloudAccuracy:
    """Distances of estimated points to the ground-truth cloud.

    Attributes
    ----------
    n_points : int
        Number of estimated points (the density criterion).
    distances : (k,) float64
        Nearest-neighbour distance of each evaluated point, metres
        (``k = n_points`` unless sampled).
    stats : ErrorStats
    sampled : bool
        True when only a seeded random subset was evaluated.
    aligned_points : (n_points, 3) float64
        The estimated cloud after the trajectory's Sim(3) (for plots).
    """

    n_points: int
    distances: np.ndarray
    stats: ErrorStats
    sampled: bool
    aligned_points: np.ndarray

    def as_dict(self) -> dict:
        """``{"n_points", "median", "mean", "rmse", "std", "min", "max"}``."""
        s = self.stats
        return {"n_points": self.n_points, "median": s.median, "mean": s.mean, "rmse": s.rmse,
                "std": s.std, "min": s.min, "max": s.max}


def build_gt_index(gt_points, name: str = "ground-truth cloud"):
    """A ``cKDTree`` over the ground-truth cloud, to share between several estimates.

    ``balanced_tree=False`` builds in about half the time on large clouds (sliding midpoint rule);
    queries are exact either way.
    """
    from scipy.spatial import cKDTree

    try:
        gt = as_points(gt_points, name)
    except GeometryError as exc:
        raise EvaluationError(str(exc).replace(f"{name} is empty", f"{name} has no points")) from exc
    return cKDTree(gt, balanced_tree=False)


def cloud_accuracy(est_points, gt_points=None, alignment: Sim3 | None = None, sample: int | None = None,
                   seed: int | np.random.Generator | None = 0, tree=None, workers: int = -1,
                   progress: Callable[[int, int], None] | None = None,
                   name: str = "estimated cloud", gt_name: str = "ground-truth cloud") -> CloudAccuracy:
    """Accuracy of an estimated cloud after the trajectory alignment.

    Parameters
    ----------
    est_points : (n, 3) float64
        Estimated map points in the SLAM frame.
    gt_points : (m, 3) float64 or None
        Ground-truth cloud in the world frame; may be None when ``tree`` is given.
    alignment : Sim3 or None
        SLAM frame -> world, from the trajectory's alignment; None means identity.
    sample : int or None
        Evaluate only this many points drawn without replacement (the thesis used 500).
    seed : int or numpy.random.Generator
        For ``sample``.
    tree : scipy.spatial.cKDTree or None
        Prebuilt index over the ground truth (:func:`build_gt_index`).
    workers : int
        Threads for the KD-tree query (-1: all cores).
    progress : callable(done, total) or None
        Called after each chunk of queried points.

    Raises
    ------
    EvaluationError
        Empty clouds, a bad shape or a non-finite value, or a bad ``sample``.
    """
    try:
        est = as_points(est_points, name)
    except GeometryError as exc:
        raise EvaluationError(str(exc).replace(f"{name} is empty", f"{name} has no points")) from exc
    if tree is None:
        if gt_points is None:
            raise EvaluationError("cloud_accuracy needs gt_points or a prebuilt tree")
        tree = build_gt_index(gt_points, gt_name)
    aligned = est if alignment is None else alignment.apply(est)
    query = aligned
    sampled = False
    if sample is not None:
        if int(sample) != sample or sample < 1:
            raise EvaluationError(f"sample must be a positive integer, got {sample}")
        if sample < est.shape[0]:
            rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
            idx = np.sort(rng.choice(est.shape[0], size=int(sample), replace=False))
            query = aligned[idx]
            sampled = True
    n = query.shape[0]
    dist = np.empty(n)
    for lo in range(0, n, QUERY_CHUNK):
        hi = min(lo + QUERY_CHUNK, n)
        dist[lo:hi], _ = tree.query(query[lo:hi], k=1, workers=workers)
        if progress is not None:
            progress(hi, n)
    return CloudAccuracy(int(est.shape[0]), dist, error_stats(dist, name), sampled, aligned)
