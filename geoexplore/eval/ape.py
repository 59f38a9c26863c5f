"""Absolute pose error (translation part) after alignment, numerically equal to evo's APE.

Pipeline (evo's ``evo_ape``): match stamps (:func:`~geoexplore.eval.alignment.match_poses`),
fit the alignment on the first ``n_align`` matched pairs, move the whole estimate
with it, then take ``e_k = || p_est,k - p_ref,k ||`` over the matched pairs.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.alignment import Matches, apply_alignment, estimate_alignment, match_poses
from geoexplore.eval.stats import ErrorStats, error_stats
from geoexplore.geometry import Sim3, Trajectory


@dataclass(frozen=True)
class ApeResult:
    """APE of one estimate against a reference.

    Attributes
    ----------
    stats : ErrorStats
        rmse, mean, median, std, min, max, sse over the matched pairs, metres.
    errors : (m,) float64
        Per matched pair, metres.
    timestamps : (m,) float64
        Reference stamps of the matched pairs, seconds.
    alignment : Sim3
        Transform applied to the estimate (estimate frame -> reference frame).
    mode : str
        Alignment mode (``sim3``, ``se3``, ``scale``, ``none``).
    matches : Matches
        Index pairs into the reference and the estimate.
    ref_xyz, est_xyz : (m, 3) float64
        Matched reference positions and matched, aligned estimated positions.
    estimate : Trajectory
        The estimate as given; :attr:`aligned_estimate` is the whole of it after alignment.
    """

    stats: ErrorStats
    errors: np.ndarray
    timestamps: np.ndarray
    alignment: Sim3
    mode: str
    matches: Matches
    ref_xyz: np.ndarray
    est_xyz: np.ndarray
    estimate: Trajectory

    @cached_property
    def aligned_estimate(self) -> Trajectory:
        """The whole estimate after alignment (for plots); computed on first use."""
        return apply_alignment(self.estimate, self.alignment)

    @property
    def n_matched(self) -> int:
        return len(self.matches)

    def as_dict(self) -> dict:
        """``{"ape": {... , "n_matched"}, "alignment": {"scale", "rotation", "translation"}}``."""
        ape = self.stats.as_dict()
        ape["n_matched"] = self.n_matched
        return {"ape": ape, "alignment": self.alignment.as_dict()}


def ape(ref: Trajectory, est: Trajectory, align: str = "sim3", n_align: int | None = None,
        max_diff: float = 0.01, offset: float = 0.0, ref_name: str = "reference",
        est_name: str = "estimate") -> ApeResult:
    """Translation APE of ``est`` against ``ref`` after alignment.

    Parameters
    ----------
    ref, est : Trajectory
        Reference (ground truth) and estimate, strictly increasing stamps.
    align : {"sim3", "se3", "scale", "none"}
        Alignment mode, see :mod:`geoexplore.eval.alignment`.
    n_align : int or None
        Fit the alignment on the first ``n_align`` matched pairs only (evo ``-n``).
    max_diff, offset : float
        Stamp association (evo ``--t_max_diff``, ``--t_offset``), seconds.
    ref_name, est_name : str
        Used in error messages (usually the file names).

    Raises
    ------
    EvaluationError
        No matching stamps, fewer than 3 matches for an alignment, degenerate geometry.
    """
    m = match_poses(ref, est, max_diff=max_diff, offset=offset, ref_name=ref_name, est_name=est_name)
    ref_xyz = ref.positions_xyz[m.ref_index]
    est_xyz_raw = est.positions_xyz[m.est_index]
    try:
        alignment = estimate_alignment(est_xyz_raw, ref_xyz, align, n_align)
    except EvaluationError as exc:  # name the files: the CLI prints this line as is
        raise EvaluationError(f"{est_name} vs {ref_name}: {exc}") from exc
    est_xyz = alignment.apply(est_xyz_raw)  # p' = s R p + t, as evo's scale() then transform()
    errors = np.linalg.norm(est_xyz - ref_xyz, axis=1)
    return ApeResult(
        stats=error_stats(errors, "APE"),
        errors=errors,
        timestamps=ref.timestamps[m.ref_index],
        alignment=alignment,
        mode=align,
        matches=m,
        ref_xyz=ref_xyz,
        est_xyz=est_xyz,
        estimate=est,
    )
