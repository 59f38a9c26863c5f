"""Relative pose error (translation part) over a frame delta or a travelled-distance delta.

Follows evo's ``RPE`` with ``PoseRelation.translation_part`` and consecutive
pairs: the pairs ``(i, j)`` are chosen on the (aligned) *estimate*, either every
``delta`` frames or each time the path travelled since the last pair start
reaches ``delta`` metres; the error of a pair is the translation of
``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` (Sturm et al. 2012, eq. 3), whose norm
equals ``|| R_Pi^T (p_j - p_i) - R_Qi^T (q_j - q_i) ||`` because the rotation in
front does not change a norm.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.alignment import apply_alignment, estimate_alignment, match_poses
from geoexplore.eval.stats import ErrorStats, error_stats
from geoexplore.geometry import Sim3, Trajectory

DELTA_UNITS = ("frames", "m")


@dataclass(frozen=True)
class RpeResult:
    """RPE of one estimate.

    Attributes
    ----------
    stats : ErrorStats
        Over the pairs, metres.
    errors : (k,) float64
    pairs : (k, 2) int64
        Indices ``(i, j)`` into the matched pose lists.
    delta : float
    delta_unit : str
        ``"frames"`` or ``"m"``.
    alignment : Sim3
    """

    stats: ErrorStats
    errors: np.ndarray
    pairs: np.ndarray
    delta: float
    delta_unit: str
    alignment: Sim3


def pairs_by_frames(n: int, delta: int) -> np.ndarray:
    """Consecutive pairs ``(0, d), (d, 2d), ...`` of ``n`` poses."""
    ids = np.arange(0, n, delta, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def pairs_by_distance(xyz, delta: float) -> np.ndarray:
    """Consecutive pairs whose path since the pair's start reaches ``delta`` metres.

    The path is summed step by step and reset at each pair end, as evo's
    ``filter_pairs_by_path`` does, so the same pairs come out (a cumulative-sum
    threshold would round differently).
    """
    p = np.asarray(xyz, dtype=np.float64)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1).tolist()
    ids = [0]
    acc = 0.0
    for i, step in enumerate(steps, start=1):
        acc += step
        if acc >= delta:
            ids.append(i)
            acc = 0.0
    ids = np.asarray(ids, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def relative_translation_errors(ref_poses, est_poses, pairs) -> np.ndarray:
    """Translation-part RPE of each pair, metres.

    Parameters
    ----------
    ref_poses, est_poses : (n, 4, 4) float64
        Matched poses, row by row.
    pairs : (k, 2) int
    """
    i, j = pairs[:, 0], pairs[:, 1]
    Q, P = ref_poses, est_poses
    dq = np.einsum("kji,kj->ki", Q[i, :3, :3], Q[j, :3, 3] - Q[i, :3, 3])  # R_Qi^T (q_j - q_i)
    dp = np.einsum("kji,kj->ki", P[i, :3, :3], P[j, :3, 3] - P[i, :3, 3])
    return np.linalg.norm(dp - dq, axis=1)


def rpe(ref: Trajectory, est: Trajectory, delta: float = 1, delta_unit: str = "frames", align: str = "none",
        n_align: int | None = None, max_diff: float = 0.01, offset: float = 0.0,
        ref_name: str = "reference", est_name: str = "estimate") -> RpeResult:
    """Translation RPE of ``est`` against ``ref``.

    Parameters
    ----------
    delta : int or float
        Frames (integer >= 1) or metres (> 0), see ``delta_unit``.
    delta_unit : {"frames", "m"}
    align : {"sim3", "se3", "scale", "none"}
        Applied before the pairs are taken (only the scale changes an RPE; evo's
        ``evo_rpe`` default is ``none``).

    Raises
    ------
    EvaluationError
        Bad delta, no pair for the delta, or the errors of :func:`~geoexplore.eval.ape.ape`.
    """
    if delta_unit not in DELTA_UNITS:
        raise EvaluationError(f"delta_unit must be one of {', '.join(DELTA_UNITS)}, got {delta_unit!r}")
    if delta_unit == "frames" and (int(delta) != delta or delta < 1):
        raise EvaluationError(f"delta must be an integer >= 1 for frames, got {delta}")
    if delta_unit == "m" and not (np.isfinite(delta) and delta > 0):
        raise EvaluationError(f"delta must be > 0 metres, got {delta}")
    m = match_poses(ref, est, max_diff=max_diff, offset=offset, ref_name=ref_name, est_name=est_name)
    ref_poses = ref.poses_se3[m.ref_index]
    est_raw = est.poses_se3[m.est_index]
    try:
        alignment = estimate_alignment(est_raw[:, :3, 3], ref_poses[:, :3, 3], align, n_align)
    except EvaluationError as exc:
        raise EvaluationError(f"{est_name} vs {ref_name}: {exc}") from exc
    est_poses = apply_alignment(Trajectory(est.timestamps[m.est_index], est_raw), alignment).poses_se3
    if delta_unit == "frames":
        pairs = pairs_by_frames(len(m), int(delta))
    else:
        pairs = pairs_by_distance(est_poses[:, :3, 3], float(delta))
    if pairs.shape[0] == 0:
        raise EvaluationError(
            f"{est_name}: delta {delta:g} {delta_unit} gives no pose pair over {len(m)} matched poses; "
            "use a smaller delta"
        )
    errors = relative_translation_errors(ref_poses, est_poses, pairs)
    return RpeResult(error_stats(errors, "RPE"), errors, pairs, float(delta), delta_unit, alignment)
