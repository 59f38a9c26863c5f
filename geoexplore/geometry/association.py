"""Time association of two stamp sequences.

Three rules:

* :func:`associate_nearest` -- evo's rule: for every stamp of the *shorter*
  sequence, the nearest stamp of the other one (after ``offset``) if it lies
  within ``max_diff``. Several stamps may match the same partner.
* :func:`associate_greedy` -- the one-to-one rule of TUM's ``associate.py``
  (used by rpg_trajectory_evaluation): all pairs within ``max_diff`` sorted by
  gap, taken greedily so each stamp is used at most once.
* :func:`associate_keyframes` -- the thesis' rule for keyframes: each keyframe
  against the nearest ground-truth sample in time, with a bound.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.checks import as_stamps


@dataclass(frozen=True)
class Association:
    """Matched index pairs.

    Attributes
    ----------
    index_a, index_b : (m,) int64
        ``stamps_a[index_a[k]]`` is matched to ``stamps_b[index_b[k]]``; sorted by ``index_a``.
    gaps : (m,) float64
        ``|stamps_b + offset - stamps_a|`` of each pair, seconds.
    """

    index_a: np.ndarray
    index_b: np.ndarray
    gaps: np.ndarray

    def __len__(self) -> int:
        return int(self.index_a.shape[0])


def _check_sorted(stamps: np.ndarray, name: str) -> None:
    if stamps.size > 1 and not np.all(np.diff(stamps) > 0):
        raise GeometryError(f"{name} must be strictly increasing")


def _nearest(query: np.ndarray, ref_shifted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into sorted ``ref_shifted`` nearest to each query stamp, and the gap.

    Ties go to the earlier reference stamp, as ``np.argmin`` does in evo.
    """
    pos = np.searchsorted(ref_shifted, query, side="left")
    lo = np.clip(pos - 1, 0, ref_shifted.size - 1)
    hi = np.clip(pos, 0, ref_shifted.size - 1)
    gap_lo = np.abs(ref_shifted[lo] - query)
    gap_hi = np.abs(ref_shifted[hi] - query)
    take_hi = gap_hi < gap_lo
    idx = np.where(take_hi, hi, lo)
    return idx, np.where(take_hi, gap_hi, gap_lo)


def associate_nearest(stamps_a, stamps_b, max_diff: float = 0.01, offset: float = 0.0) -> Association:
    """evo's association: nearest partner of each stamp of the shorter sequence.

    Parameters
    ----------
    stamps_a, stamps_b : (n,), (m,) float64, seconds, strictly increasing
        Typically reference and estimate.
    max_diff : float
        Largest accepted gap, seconds.
    offset : float
        Added to ``stamps_b`` before matching (evo's ``--t_offset``).
    """
    a = as_stamps(stamps_a, "stamps_a")
    b = as_stamps(stamps_b, "stamps_b")
    _check_sorted(a, "stamps_a")
    _check_sorted(b, "stamps_b")
    if max_diff < 0:
        raise GeometryError(f"max_diff must be >= 0, got {max_diff}")
    if a.size == 0 or b.size == 0:
        e = np.zeros(0, dtype=np.int64)
        return Association(e, e.copy(), np.zeros(0))
    # evo walks the shorter trajectory, shifting the other by +offset or -offset
    if b.size > a.size:
        idx_b, gaps = _nearest(a, b + offset)
        keep = gaps <= max_diff
        ia, ib = np.flatnonzero(keep), idx_b[keep]
    else:
        idx_a, gaps = _nearest(b, a - offset)
        keep = gaps <= max_diff
        ib, ia = np.flatnonzero(keep), idx_a[keep]
        order = np.argsort(ia, kind="stable")
        ia, ib, gaps = ia[order], ib[order], gaps[keep][order]
        return Association(ia.astype(np.int64), ib.astype(np.int64), gaps)
    return Association(ia.astype(np.int64), ib.astype(np.int64), gaps[keep])


def associate_greedy(stamps_a, stamps_b, max_diff: float = 0.01, offset: float = 0.0) -> Association:
    """One-to-one association: candidate pairs sorted by gap, taken greedily (TUM ``associate.py``)."""
    a = as_stamps(stamps_a, "stamps_a")
    b = as_stamps(stamps_b, "stamps_b")
    _check_sorted(a, "stamps_a")
    _check_sorted(b, "stamps_b")
    bs = b + offset
    lo = np.searchsorted(bs, a - max_diff, side="left")
    hi = np.searchsorted(bs, a + max_diff, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(a.size), counts)
    ib = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) + np.repeat(lo, counts)
    gaps = np.abs(bs[ib] - a[ia])
    ok = gaps <= max_diff
    ia, ib, gaps = ia[ok], ib[ok], gaps[ok]
    order = np.lexsort((ib, ia, gaps))
    used_a = np.zeros(a.size, bool)
    used_b = np.zeros(b.size, bool)
    keep = []
    for k in order:  # greedy pass; candidates are few per stamp
        i, j = ia[k], ib[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            keep.append(k)
    keep = np.array(sorted(keep, key=lambda k: ia[k]), dtype=np.int64)
    if keep.size == 0:
        e = np.zeros(0, dtype=np.int64)
        return Association(e, e.copy(), np.zeros(0))
    return Association(ia[keep].astype(np.int64), ib[keep].astype(np.int64), gaps[keep])


def associate_keyframes(keyframe_stamps, gt_stamps, max_diff: float = 0.05) -> Association:
    """The thesis' keyframe rule: each keyframe gets its nearest ground-truth sample within ``max_diff``.

    Unlike :func:`associate_nearest`, the walk is always over the keyframes,
    whichever sequence is shorter.
    """
    k = as_stamps(keyframe_stamps, "keyframe_stamps")
    g = as_stamps(gt_stamps, "gt_stamps")
    _check_sorted(k, "keyframe_stamps")
    _check_sorted(g, "gt_stamps")
    if k.size == 0 or g.size == 0:
        e = np.zeros(0, dtype=np.int64)
        return Association(e, e.copy(), np.zeros(0))
    idx, gaps = _nearest(k, g)
    keep = gaps <= max_diff
    return Association(np.flatnonzero(keep).astype(np.int64), idx[keep].astype(np.int64), gaps[keep])
