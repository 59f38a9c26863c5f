"""Point-cloud accuracy: every estimated point against the ground-truth cloud.

The estimated cloud is moved with the Sim(3) of the **trajectory** alignment,
never aligned on its own: aligning the cloud to the ground truth would hide the
very error it is meant to measure (thesis sec. 4). The nearest-neighbour
distances come from a scipy ``cKDTree`` over the ground truth, queried on all
cores. The thesis sampled 500 points because comparing all of them by brute
force "would require more than a day"; a KD-tree does all of them in seconds,
and ``sample`` keeps the thesis' protocol available (seeded).

Two distance models, as CloudCompare's cloud-to-cloud tool has:

- ``"nn"`` (the thesis' measure): the distance to the nearest ground-truth point.
  It is the distance to the surface only when the ground truth is much denser
  than the error measured. On a sparse cloud it measures the sampling: a point
  exactly on the surface is, in median, about one sample spacing from the nearest
  sample. :attr:`CloudAccuracy.gt_spacing` reports that floor.
- ``"plane"`` (CloudCompare's "local model", least-squares plane): the distance to
  the plane fitted to the ``k`` nearest ground-truth points, where they are planar,
  and never more than the nearest-neighbour distance (the nearest sample lies on
  the surface, so the surface is at most that far). Where the neighbourhood is not
  planar (an edge, a corner, a thin part) it falls back to the nearest neighbour.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError, GeometryError
from geoexplore.eval.stats import ErrorStats, error_stats
from geoexplore.geometry import Sim3
from geoexplore.geometry.checks import as_points

QUERY_CHUNK = 65536  # points per KD-tree query, so progress can be reported
PLANE_NEIGHBOURS = 6  # CloudCompare's local models default to 6 neighbours
CLOUD_MODEL_NAMES = {"nn": "distance to the nearest ground-truth point",
                     "plane": f"distance to the local plane of the {PLANE_NEIGHBOURS} nearest ground-truth points"}
CLOUD_MODELS = tuple(CLOUD_MODEL_NAMES)
# Surface variation l0 / (l0 + l1 + l2) of the neighbourhood's covariance above which it is not
# taken as a plane: 0 on a plane, 1/3 for isotropic scatter. 0.05 keeps flat patches and the
# gentle curvature of a sphere of radius > ~4 neighbour radii, and rejects 90 degree edges.
PLANE_MAX_VARIATION = 0.05
SPACING_SAMPLE = 20000  # ground-truth points used to estimate its sample spacing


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
    model : {"nn", "plane"}
        The distance model (module docstring).
    gt_spacing : float
        Median distance between neighbouring ground-truth points, metres: the median
        ``"nn"`` distance of a perfect estimate is about this large.
    """

    n_points: int
    distances: np.ndarray
    stats: ErrorStats
    sampled: bool
    aligned_points: np.ndarray
    model: str = "nn"
    gt_spacing: float = float("nan")

    def as_dict(self) -> dict:
        """``{"n_points", "median", "mean", "rmse", "std", "min", "max", "model", "gt_spacing"}``."""
        s = self.stats
        return {"n_points": self.n_points, "median": s.median, "mean": s.mean, "rmse": s.rmse,
                "std": s.std, "min": s.min, "max": s.max, "model": self.model, "gt_spacing": self.gt_spacing}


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


def gt_spacing(tree, sample: int = SPACING_SAMPLE, workers: int = -1) -> float:
    """Median distance from a ground-truth point to its nearest other one, metres (seeded subset)."""
    data = tree.data
    if data.shape[0] < 2:
        return float("nan")
    idx = np.random.default_rng(0).choice(data.shape[0], size=min(sample, data.shape[0]), replace=False)
    d, _ = tree.query(data[np.sort(idx)], k=2, workers=workers)
    return float(np.median(d[:, 1]))


def plane_distances(tree, query, k: int = PLANE_NEIGHBOURS, max_variation: float = PLANE_MAX_VARIATION,
                    workers: int = -1) -> np.ndarray:
    """Distances of ``query`` (n, 3) to the local least-squares planes of the ground truth, metres.

    For each point: the plane through the centroid of its ``k`` nearest ground-truth points,
    normal to their covariance's least eigenvector; the distance is ``min(plane, nearest)``
    where the neighbourhood's surface variation is at most ``max_variation``, else the
    nearest-neighbour distance. Returns (n,) float64.
    """
    data = tree.data
    k = min(int(k), data.shape[0])
    d, idx = tree.query(query, k=max(k, 1), workers=workers)
    d, idx = d.reshape(len(query), -1), idx.reshape(len(query), -1)
    nearest = d[:, 0]
    if k < 3:
        return nearest
    nb = data[idx]                                         # (n, k, 3)
    centroid = nb.mean(axis=1)
    dev = nb - centroid[:, None, :]
    cov = np.einsum("nki,nkj->nij", dev, dev) / k
    w, v = np.linalg.eigh(cov)                             # ascending eigenvalues
    normal = v[:, :, 0]
    total = w.sum(axis=1)
    planar = (total > 0) & (w[:, 0] <= max_variation * np.where(total > 0, total, 1.0))
    dp = np.abs(np.einsum("ni,ni->n", query - centroid, normal))
    return np.where(planar, np.minimum(dp, nearest), nearest)


def cloud_accuracy(est_points, gt_points=None, alignment: Sim3 | None = None, sample: int | None = None,
                   seed: int | np.random.Generator | None = 0, tree=None, workers: int = -1,
                   progress: Callable[[int, int], None] | None = None,
                   name: str = "estimated cloud", gt_name: str = "ground-truth cloud",
                   model: str = "nn", spacing: float | None = None) -> CloudAccuracy:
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
    model : {"nn", "plane"}
        Distance to the nearest ground-truth point (the thesis'), or to its local plane
        (module docstring); use ``"plane"`` when the ground truth is sparse.
    spacing : float or None
        :func:`gt_spacing` of the ground truth, when the caller already has it (one tree, several
        estimates); None computes it.

    Raises
    ------
    EvaluationError
        Empty clouds, a bad shape or a non-finite value, a bad ``sample`` or ``model``.
    """
    if model not in CLOUD_MODELS:
        raise EvaluationError(f"cloud model must be one of {', '.join(CLOUD_MODELS)}, got {model!r}")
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
        if model == "plane":
            dist[lo:hi] = plane_distances(tree, query[lo:hi], workers=workers)
        else:
            dist[lo:hi], _ = tree.query(query[lo:hi], k=1, workers=workers)
        if progress is not None:
            progress(hi, n)
    return CloudAccuracy(int(est.shape[0]), dist, error_stats(dist, name), sampled, aligned, model,
                         gt_spacing(tree, workers=workers) if spacing is None else float(spacing))
