"""Time matching of an estimate to a reference, and the trajectory alignment modes.

The modes reproduce evo's ``evo_ape`` flags:

========  ==============  ===========================================================
mode      evo flags       what is applied to the estimate
========  ==============  ===========================================================
sim3      ``-as``         Umeyama with scale: ``p' = s R p + t`` (monocular default)
se3       ``-a``          Umeyama without scale: ``p' = R p + t``
scale     ``-s``          Umeyama *with* scale, then only its scale: ``p' = s p``
                          (evo's ``correct_only_scale``)
none      (none)          nothing
========  ==============  ===========================================================

``n_align`` is evo's ``-n``: only the first ``n`` *matched* pose pairs enter the
Umeyama fit; the fitted transform is then applied to the whole estimate.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError, GeometryError
from geoexplore.geometry import Sim3, Trajectory, associate_nearest, umeyama

ALIGN_MODES = ("sim3", "se3", "scale", "none")


@dataclass(frozen=True)
class Matches:
    """Index pairs of time-matched poses: ``ref[ref_index[k]]`` <-> ``est[est_index[k]]``.

    Attributes
    ----------
    ref_index, est_index : (m,) int64
    gaps : (m,) float64
        Absolute time differences after the offset, seconds.
    """

    ref_index: np.ndarray
    est_index: np.ndarray
    gaps: np.ndarray

    def __len__(self) -> int:
        return int(self.ref_index.shape[0])


def check_stamps(traj: Trajectory, name: str) -> None:
    """Raise naming ``name`` when the trajectory is empty or its stamps are not strictly increasing."""
    t = traj.timestamps
    if t.size == 0:
        raise EvaluationError(f"{name}: trajectory is empty")
    if not np.isfinite(t).all():
        raise EvaluationError(f"{name}: timestamp {int(np.flatnonzero(~np.isfinite(t))[0])} is not finite")
    if not np.isfinite(traj.poses_se3).all():
        bad = int(np.flatnonzero(~np.isfinite(traj.poses_se3).all(axis=(1, 2)))[0])
        raise EvaluationError(f"{name}: pose {bad} has a non-finite value")
    d = np.diff(t)
    if d.size and not (d > 0).all():
        k = int(np.flatnonzero(~(d > 0))[0])
        what = "duplicate" if d[k] == 0 else "decreasing"
        raise EvaluationError(
            f"{name}: timestamps are not strictly increasing ({what} stamp {t[k + 1]!r} at index {k + 1} "
            f"after {t[k]!r}); sort the file or pass --sort"
        )


def match_poses(ref: Trajectory, est: Trajectory, max_diff: float = 0.01, offset: float = 0.0,
                ref_name: str = "reference", est_name: str = "estimate") -> Matches:
    """Associate the estimate's stamps to the reference's with evo's nearest-stamp rule.

    Parameters
    ----------
    ref, est : Trajectory
        Strictly increasing stamps, seconds.
    max_diff : float
        Largest accepted stamp gap, seconds (evo's ``--t_max_diff``).
    offset : float
        Added to the estimate's stamps before matching (evo's ``--t_offset``).

    Raises
    ------
    EvaluationError
        No pair is within ``max_diff``; the message says how far apart the two
        time ranges are and which ``--offset`` would line up their starts.
    """
    check_stamps(ref, ref_name)
    check_stamps(est, est_name)
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise EvaluationError(f"max_diff must be a finite number >= 0, got {max_diff}")
    if not np.isfinite(offset):
        raise EvaluationError(f"offset must be finite, got {offset}")
    a = associate_nearest(ref.timestamps, est.timestamps, max_diff=max_diff, offset=offset)
    if len(a) == 0:
        r0, r1 = float(ref.timestamps[0]), float(ref.timestamps[-1])
        e0, e1 = float(est.timestamps[0]) + offset, float(est.timestamps[-1]) + offset
        gap = max(e0 - r1, r0 - e1)
        if gap > 0:
            where = f"the time ranges are {gap:.3f} s apart"
        else:
            where = "the time ranges overlap but no stamps are close enough"
        raise EvaluationError(
            f"no matching stamps within max_diff {max_diff:g} s between {ref_name} [{r0:.6f}, {r1:.6f}] and "
            f"{est_name} [{e0:.6f}, {e1:.6f}] (offset {offset:g} s): {where}; "
            f"try --offset {r0 - (e0 - offset):.6f} or a larger --max-diff"
        )
    return Matches(a.index_a, a.index_b, a.gaps)


def estimate_alignment(est_xyz, ref_xyz, mode: str = "sim3", n_align: int | None = None) -> Sim3:
    """The Sim(3) that maps estimated positions onto reference positions for an alignment ``mode``.

    Parameters
    ----------
    est_xyz, ref_xyz : (m, 3) float64
        Matched positions, row by row, metres (the estimate in its own units).
    mode : {"sim3", "se3", "scale", "none"}
        See the module docstring.
    n_align : int or None
        Fit on the first ``n_align`` pairs only (evo's ``-n``); ``None`` or ``-1``
        uses all. A value above ``m`` uses all, as evo's slicing does.

    Returns
    -------
    Sim3
        The transform actually applied: for ``"scale"`` it is ``(s, I, 0)``, for
        ``"se3"`` ``s = 1``, for ``"none"`` the identity.

    Raises
    ------
    EvaluationError
        Unknown mode, fewer than 3 pairs to fit, or degenerate geometry
        (collinear or coincident positions).
    """
    if mode not in ALIGN_MODES:
        raise EvaluationError(f"align must be one of {', '.join(ALIGN_MODES)}, got {mode!r}")
    if mode == "none":
        return Sim3.identity()
    x = np.asarray(est_xyz, dtype=np.float64)
    y = np.asarray(ref_xyz, dtype=np.float64)
    if n_align is not None and n_align != -1:
        if int(n_align) != n_align or n_align < 1:
            raise EvaluationError(f"n_align must be a positive integer (or -1 for all), got {n_align}")
        x, y = x[: int(n_align)], y[: int(n_align)]
    if x.shape[0] < 3:
        raise EvaluationError(f"{mode} alignment needs at least 3 matched poses, got {x.shape[0]}")
    try:
        fit = umeyama(x, y, with_scale=mode in ("sim3", "scale"))
    except GeometryError as exc:
        raise EvaluationError(f"{mode} alignment is not possible: {exc}") from exc
    if mode == "scale":
        return Sim3(fit.s, np.eye(3), np.zeros(3))
    return fit


def apply_alignment(traj: Trajectory, alignment: Sim3) -> Trajectory:
    """The trajectory with positions mapped by the similarity and orientations rotated by its R."""
    return Trajectory(traj.timestamps, alignment.apply_pose(traj.poses_se3))
