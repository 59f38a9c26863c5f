"""The thesis' alignment node: an online Sim(3) from the SLAM frame to the world.

SLAM positions are matched in time to reference positions (ground truth in the
simulator, dead-reckoned navdata in real-life mode): each SLAM sample takes the
reference sample nearest in time, if within ``max_gap`` (the thesis' listing
appended to the wrong list in its else branch; here the rule is explicit). The
last ``window`` pairs (50, as in the thesis) go into Umeyama's closed form
(``target ≈ s R source + t``, with the thesis' errata fixed in
:func:`geoexplore.geometry.umeyama`). Degenerate windows return an explicit,
falsy :class:`AlignmentFailure` with the reason.
"""

import bisect
import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import GeometryError, MappingError
from geoexplore.geometry import Sim3, umeyama

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AlignmentConfig:
    """Alignment stage settings.

    Attributes
    ----------
    window : int
        Pairs used per estimate (the most recent ones); the thesis used 50.
    max_gap : float
        Largest accepted time difference between a SLAM and a reference stamp, seconds.
    min_pairs : int
        Fewer pairs give a failure.
    min_motion : float
        RMS distance of the reference positions from their mean below which the
        window is degenerate (scale and rotation unobservable), metres.
    min_planarity : float
        Ratio of the second to the first singular value of the centred reference
        positions below which the motion is collinear (rotation about the line unobservable).
    with_scale : bool
        Estimate the scale (monocular SLAM); False for SE(3).
    buffer_seconds : float
        Reference samples kept for matching, seconds.
    """

    window: int = 50
    max_gap: float = 0.05
    min_pairs: int = 10
    min_motion: float = 0.2
    min_planarity: float = 0.05
    with_scale: bool = True
    buffer_seconds: float = 5.0

    def __post_init__(self):
        if self.window < 3 or self.min_pairs < 3 or self.min_pairs > self.window:
            raise MappingError(f"need 3 <= min_pairs <= window, got min_pairs={self.min_pairs} window={self.window}")
        if self.max_gap < 0 or self.min_motion < 0 or self.buffer_seconds <= 0:
            raise MappingError("max_gap and min_motion must be >= 0, buffer_seconds > 0")


@dataclass(frozen=True)
class AlignmentEstimate:
    """A published alignment: world = s R slam + t.

    Attributes
    ----------
    sim3 : Sim3
    stamp : float
        Stamp of the newest pair used, seconds.
    residual_rmse : float
        RMS of ``|ref - sim3(slam)|`` over the window, metres.
    n_pairs : int
    """

    sim3: Sim3
    stamp: float
    residual_rmse: float
    n_pairs: int

    def __bool__(self) -> bool:
        return True

    @property
    def s(self) -> float:
        return self.sim3.s

    @property
    def R(self) -> np.ndarray:
        return self.sim3.R

    @property
    def t(self) -> np.ndarray:
        return self.sim3.t

    def as_dict(self) -> dict:
        return {**self.sim3.as_dict(), "stamp": self.stamp, "residual_rmse": self.residual_rmse,
                "n_pairs": self.n_pairs}


@dataclass(frozen=True)
class AlignmentFailure:
    """No alignment could be estimated; falsy. ``reason`` says why."""

    reason: str
    stamp: float = float("nan")
    n_pairs: int = 0

    def __bool__(self) -> bool:
        return False


@dataclass
class _Pair:
    stamp: float
    slam: np.ndarray = field(repr=False)
    ref: np.ndarray = field(repr=False)


def _as_position(p, name) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise MappingError(f"{name} must be a 3-vector, got shape {np.shape(p)}")
    return a


class AlignmentStage:
    """Online Sim(3) estimation from time-matched SLAM and reference positions.

    Feed it with :meth:`add_reference` and :meth:`add_slam` (any order, each
    stream in increasing time), call :meth:`estimate` at its rate (10 Hz in the
    thesis). :attr:`current` is the last successful estimate (or a failure before
    the first one).
    """

    def __init__(self, config: AlignmentConfig | None = None):
        self.config = config or AlignmentConfig()
        self._ref_t: list[float] = []
        self._ref_p: list[np.ndarray] = []
        # SLAM samples waiting for a reference; bounded so a missing reference stream cannot grow it
        self._pending: deque = deque(maxlen=20 * self.config.window)
        self._pairs: deque = deque(maxlen=self.config.window)
        self._current: AlignmentEstimate | AlignmentFailure = AlignmentFailure("no estimate yet")
        self.n_unmatched = 0

    # ----------------------------------------------------------------- input
    def add_reference(self, stamp: float, position) -> None:
        """A reference (true or dead-reckoned) world position at ``stamp``."""
        t = float(stamp)
        p = _as_position(position, "position")
        if not np.isfinite(p).all() or not np.isfinite(t):
            return
        if self._ref_t and t <= self._ref_t[-1]:
            log.debug("alignment: reference stamp %.6f not after %.6f, ignored", t, self._ref_t[-1])
            return
        self._ref_t.append(t)
        self._ref_p.append(p)
        # forget what no pending or future SLAM sample can match
        horizon = t - self.config.buffer_seconds
        if self._ref_t[0] < horizon:
            k = bisect.bisect_left(self._ref_t, horizon)
            del self._ref_t[:k]
            del self._ref_p[:k]
        self._resolve()

    def add_slam(self, stamp: float, position) -> None:
        """A SLAM position (SLAM frame, arbitrary scale) at ``stamp``; NaN samples are ignored."""
        t = float(stamp)
        p = _as_position(position, "position")
        if not np.isfinite(p).all() or not np.isfinite(t):
            return
        self._pending.append((t, p))
        self._resolve()

    def _resolve(self) -> None:
        """Match pending SLAM samples whose nearest reference can no longer change."""
        if not self._ref_t:
            return
        latest = self._ref_t[-1]
        gap = self.config.max_gap
        while self._pending:
            t, p = self._pending[0]
            if t > latest and t - latest <= gap:
                break  # a later reference may still be nearer
            self._pending.popleft()
            i = bisect.bisect_left(self._ref_t, t)
            best, best_gap = -1, np.inf
            for j in (i - 1, i):
                if 0 <= j < len(self._ref_t):
                    g = abs(self._ref_t[j] - t)
                    if g < best_gap:  # ties go to the earlier stamp, as evo does
                        best, best_gap = j, g
            if best >= 0 and best_gap <= gap:
                self._pairs.append(_Pair(t, p, self._ref_p[best]))
            else:
                self.n_unmatched += 1

    # -------------------------------------------------------------- estimate
    @property
    def current(self) -> AlignmentEstimate | AlignmentFailure:
        return self._current

    @property
    def n_pairs(self) -> int:
        return len(self._pairs)

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (n,), SLAM positions (n, 3) and reference positions (n, 3) of the window."""
        if not self._pairs:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        return (np.array([q.stamp for q in self._pairs]), np.array([q.slam for q in self._pairs]),
                np.array([q.ref for q in self._pairs]))

    def estimate(self) -> AlignmentEstimate | AlignmentFailure:
        """Umeyama over the window; on success it becomes :attr:`current`."""
        res = estimate_window(*self.pairs(), self.config)
        if res:
            self._current = res
        else:
            log.debug("alignment: %s", res.reason)
        return res

    def reset(self) -> None:
        """Forget all pairs and the estimate (e.g. SLAM re-initialised in a new frame)."""
        self._pending.clear()
        self._pairs.clear()
        self._current = AlignmentFailure("reset")

    def on_map_changed(self, slam_stamps=None, slam_positions=None) -> AlignmentEstimate | AlignmentFailure:
        """Re-estimate after a loop closure or map change.

        Parameters
        ----------
        slam_stamps, slam_positions : (m,), (m, 3), optional
            Corrected SLAM positions (e.g. the optimised keyframe trajectory). Pairs
            with a stamp within ``max_gap`` of one get its corrected position;
            pairs without are dropped. Without them, all pairs are dropped.
        """
        if slam_stamps is None:
            self._pairs.clear()
            self._pending.clear()
            return AlignmentFailure("map changed: waiting for new pairs", n_pairs=0)
        ts = np.asarray(slam_stamps, dtype=np.float64).reshape(-1)
        ps = np.asarray(slam_positions, dtype=np.float64).reshape(-1, 3)
        if ts.shape[0] != ps.shape[0]:
            raise MappingError(f"slam_stamps and slam_positions differ in length: {ts.shape[0]} and {ps.shape[0]}")
        order = np.argsort(ts)
        ts, ps = ts[order], ps[order]
        kept = []
        for q in self._pairs:
            i = int(np.searchsorted(ts, q.stamp))
            best = min((j for j in (i - 1, i) if 0 <= j < ts.size), key=lambda j: abs(ts[j] - q.stamp), default=None)
            if best is not None and abs(ts[best] - q.stamp) <= self.config.max_gap and np.isfinite(ps[best]).all():
                kept.append(_Pair(q.stamp, ps[best].copy(), q.ref))
        self._pairs.clear()
        self._pairs.extend(kept)
        return self.estimate()


def estimate_window(stamps, slam, ref, config: AlignmentConfig | None = None) -> AlignmentEstimate | AlignmentFailure:
    """Sim(3) with ``ref ≈ s R slam + t`` from matched positions, or a failure with the reason."""
    cfg = config or AlignmentConfig()
    n = int(len(stamps))
    last = float(stamps[-1]) if n else float("nan")
    if n < cfg.min_pairs:
        return AlignmentFailure(f"only {n} matched pairs (need {cfg.min_pairs})", last, n)
    if not (np.isfinite(slam).all() and np.isfinite(ref).all()):
        return AlignmentFailure("NaN in the matched positions", last, n)
    rc = ref - ref.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.einsum("ij,ij->i", rc, rc))))
    if spread < cfg.min_motion:
        return AlignmentFailure(f"too little motion: reference spread {spread:.3f} m < {cfg.min_motion} m", last, n)
    sv = np.linalg.svd(rc, compute_uv=False)
    if sv[1] < cfg.min_planarity * sv[0]:
        return AlignmentFailure(f"collinear motion: rotation about the path is unobservable "
                                f"(singular values {sv[0]:.3g}, {sv[1]:.3g})", last, n)
    try:
        sim = umeyama(slam, ref, with_scale=cfg.with_scale)
    except GeometryError as exc:
        return AlignmentFailure(f"degenerate window: {exc}", last, n)
    if not (np.isfinite(sim.s) and sim.s > 0 and np.isfinite(sim.R).all() and np.isfinite(sim.t).all()):
        return AlignmentFailure(f"degenerate estimate: scale {sim.s}", last, n)
    r = ref - sim.apply(slam)
    rmse = float(np.sqrt(np.mean(np.einsum("ij,ij->i", r, r))))
    return AlignmentEstimate(sim, last, rmse, n)
