"""The thesis' per-keyframe positional error, and error over time across sequences (thesis Fig. 10).

Each keyframe is compared with the ground-truth sample nearest to it in time
(:func:`geoexplore.geometry.associate_keyframes`, bounded by ``max_diff``) after
the keyframe trajectory has been aligned to the ground truth. When several
sequences are evaluated one after another, their error curves are laid end to
end on one time axis and the sequence boundaries are kept for the plot.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.alignment import check_stamps, estimate_alignment
from geoexplore.eval.stats import ErrorStats, error_stats
from geoexplore.geometry import Sim3, Trajectory, associate_keyframes


@dataclass(frozen=True)
class KeyframeErrors:
    """Positional error of each matched keyframe.

    Attributes
    ----------
    timestamps : (m,) float64
        Keyframe stamps, seconds.
    errors : (m,) float64
        ``|| s R p_kf + t - p_gt ||``, metres.
    keyframe_index, gt_index : (m,) int64
        Matched indices.
    alignment : Sim3
    stats : ErrorStats
    """

    timestamps: np.ndarray
    errors: np.ndarray
    keyframe_index: np.ndarray
    gt_index: np.ndarray
    alignment: Sim3
    stats: ErrorStats


@dataclass(frozen=True)
class ErrorOverTime:
    """Error curves of consecutive sequences on one time axis.

    Attributes
    ----------
    time : (m,) float64
        Seconds since the start of the first sequence, each sequence starting where the previous ended.
    errors : (m,) float64
        Metres.
    sequence : (m,) int64
        Index into ``names`` of each sample.
    boundaries : (k - 1,) float64
        Time at which sequences 2..k start.
    names : tuple of str
    """

    time: np.ndarray
    errors: np.ndarray
    sequence: np.ndarray
    boundaries: np.ndarray
    names: tuple


def keyframe_errors(keyframes: Trajectory, gt: Trajectory, alignment: Sim3 | None = None, align: str = "sim3",
                    max_diff: float = 0.05, offset: float = 0.0, kf_name: str = "keyframes",
                    gt_name: str = "ground truth") -> KeyframeErrors:
    """Per-keyframe positional error against the nearest ground-truth sample in time.

    Parameters
    ----------
    keyframes, gt : Trajectory
    alignment : Sim3 or None
        Use this transform (e.g. the one from the all-frame trajectory's APE);
        when None it is fitted on the keyframe/ground-truth pairs with ``align``.
    align : str
        Mode for the fit when ``alignment`` is None.
    max_diff : float
        Largest accepted time gap to the ground-truth sample, seconds.
    offset : float
        Added to the keyframe stamps before matching, seconds.

    Raises
    ------
    EvaluationError
        No keyframe has a ground-truth sample within ``max_diff``, or the fit fails.
    """
    check_stamps(keyframes, kf_name)
    check_stamps(gt, gt_name)
    a = associate_keyframes(keyframes.timestamps + offset, gt.timestamps, max_diff=max_diff)
    if len(a) == 0:
        raise EvaluationError(
            f"{kf_name}: no keyframe has a {gt_name} sample within {max_diff:g} s (offset {offset:g} s); "
            f"try --offset {gt.timestamps[0] - keyframes.timestamps[0]:.6f}"
        )
    kf_xyz = keyframes.positions_xyz[a.index_a]
    gt_xyz = gt.positions_xyz[a.index_b]
    if alignment is None:
        try:
            alignment = estimate_alignment(kf_xyz, gt_xyz, align)
        except EvaluationError as exc:
            raise EvaluationError(f"{kf_name} vs {gt_name}: {exc}") from exc
    errors = np.linalg.norm(alignment.apply(kf_xyz) - gt_xyz, axis=1)
    return KeyframeErrors(keyframes.timestamps[a.index_a], errors, a.index_a, a.index_b, alignment,
                          error_stats(errors, kf_name))


def concatenate_over_time(parts: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> ErrorOverTime:
    """Lay error curves of several sequences end to end (thesis Fig. 10).

    Parameters
    ----------
    parts : sequence of (name, timestamps (m_i,), errors (m_i,))
        In the order the sequences were flown; each curve's own time starts at its first stamp.
    """
    if not parts:
        raise EvaluationError("no sequences to concatenate")
    times, errs, seq, bounds, names = [], [], [], [], []
    start = 0.0
    step = 1.0  # gap after a one-sample sequence when no sample period is known yet
    for k, (name, t, e) in enumerate(parts):
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        e = np.asarray(e, dtype=np.float64).reshape(-1)
        if t.shape != e.shape:
            raise EvaluationError(f"{name}: {t.size} stamps but {e.size} errors")
        if t.size == 0:
            raise EvaluationError(f"{name}: no errors to plot")
        if k:
            bounds.append(start)
        rel = t - t[0] + start
        times.append(rel)
        errs.append(e)
        seq.append(np.full(t.size, k, dtype=np.int64))
        names.append(str(name))
        # the next sequence starts one median sample period later, so curves do not touch
        if t.size > 1 and np.median(np.diff(t)) > 0:
            step = float(np.median(np.diff(t)))
        start = float(rel[-1]) + step
    return ErrorOverTime(np.concatenate(times), np.concatenate(errs), np.concatenate(seq),
                         np.asarray(bounds, dtype=np.float64), tuple(names))
