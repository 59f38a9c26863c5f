"""Where the camera looks on the way to a viewpoint (FUEL plans the yaw with the path; greedy here).

A path to a frontier viewpoint crosses space next to other unexplored regions. A drone that
faces its direction of travel sees what lies ahead of it; one that turns its camera toward the
unexplored space beside the path maps it on the way, for free. :func:`look_schedule` puts
stations along the path every ``LookConfig.spacing`` metres and gives each the heading that
sees the most frontier targets (the ``gain`` policy's visible-gain targets) not already seen
from an earlier station or from the goal's viewpoint, within what the drone can turn between
stations and still face the goal's heading on arrival
(:func:`geoexplore.mapping.gain_cells.sweep_yaws`). The
:class:`~geoexplore.planning.follower.PathFollower` reads it with ``look_along`` (oracle mode: no
monocular SLAM to protect, which needs the camera along the motion).

The camera may look away from the direction of travel only where the path's next ``ahead``
metres are already known free: unknown space near the drone blocks the path, and only a camera
that looks ahead turns it into free space (or an obstacle to plan around).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import PlanningError
from geoexplore.planning.snapshot import Path


@dataclass(frozen=True)
class LookConfig:
    """Attributes
    ----------
    spacing : float
        Metres between stations.
    max_length : float
        Stations cover at most this much of the path, metres (a longer path is replanned on the way).
    n_yaws : int
        Candidate headings per station, evenly around the circle.
    min_new : int
        A station turns away from the direction of travel only for at least this many new targets
        (of the sampled ones).
    ahead : float
        The camera looks away only where this much of the path ahead is known free, metres
        (more than the collision checker's ``unknown_horizon``).
    turn_margin : float
        Fraction of the yaw rate the schedule plans with (the follower's yaw control lags).
    """

    spacing: float = 1.0
    max_length: float = 20.0
    n_yaws: int = 16
    min_new: int = 30
    ahead: float = 2.5
    turn_margin: float = 0.8

    def __post_init__(self):
        if not (self.spacing > 0 and self.max_length > 0 and self.ahead >= 0 and 0 < self.turn_margin <= 1):
            raise PlanningError(f"LookConfig: spacing, max_length > 0, ahead >= 0, turn_margin in (0, 1], got {self}")
        if self.n_yaws < 1 or self.min_new < 0:
            raise PlanningError(f"LookConfig: n_yaws >= 1 and min_new >= 0, got {self.n_yaws}, {self.min_new}")


def stations(path: Path, spacing: float, max_length: float):
    """Stations along a path, every ``spacing`` metres up to ``max_length`` (short of its end).

    Returns
    -------
    s : (m,) float64
        Arc lengths, metres, in (0, length).
    points : (m, 3) float64
        Positions, metres.
    travel : (m,) float64
        Heading of the segment each station lies on, radians (the previous one for a vertical segment).
    """
    W = path.waypoints
    seg = np.diff(W, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = np.arange(spacing, min(cum[-1], max_length + 1e-9), spacing)
    s = s[s < cum[-1] - 1e-9]
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    L = cum[i + 1] - cum[i]
    t = np.where(L > 1e-12, (s - cum[i]) / np.maximum(L, 1e-12), 0.0)
    points = W[i] + t[:, None] * seg[i]
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    flat = np.hypot(seg[:, 0], seg[:, 1]) <= 1e-3
    for k in range(len(heading)):  # climbs keep the heading before them (or the goal's, at the start)
        if flat[k]:
            heading[k] = heading[k - 1] if k else float(path.yaws[-1])
    return s, points, heading[i]


def known_ahead(view, path: Path, s: np.ndarray, ahead: float, step: float = 0.25) -> np.ndarray:
    """(m,) bool: the path from each arc length ``s`` on for ``ahead`` metres crosses only free voxels."""
    P = path.densified(step)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    blocked = view.segments_blocked(P[:-1], P[1:], unknown_is_obstacle=True)
    bad = np.concatenate([[0], np.cumsum(blocked)])  # blocked segments before each point
    a = np.searchsorted(d, s, side="right") - 1
    b = np.searchsorted(d, np.minimum(s + ahead, d[-1]), side="left")
    return bad[np.clip(b, 0, len(d) - 1)] - bad[np.clip(a, 0, len(d) - 1)] == 0


def look_schedule(path: Path, yaw0: float, v: float, yaw_rate: float, view, targets, config: LookConfig | None = None):
    """The camera's headings along ``path``, as ``Path.look`` takes them, or None (no station).

    Parameters
    ----------
    path : Path
        The path the drone is about to fly (its last yaw: the goal's heading).
    yaw0 : float
        The drone's heading now, radians.
    v, yaw_rate : float
        The follower's cruise speed (m/s) and yaw rate (rad/s).
    view : MapSnapshot
        The map the path was planned in.
    targets : GainTargets
        The ``gain`` policy's visible-gain targets, with a free bit set
        (:func:`~geoexplore.planning.gain_targets.gain_targets`).
    """
    from geoexplore.mapping.gain_cells import sweep_yaws

    cfg = config or LookConfig()
    s, P, travel = stations(path, cfg.spacing, cfg.max_length)
    if len(s) == 0:
        return None
    w = cfg.turn_margin * yaw_rate
    max_turn = w * np.diff(np.concatenate([[0.0], s])) / v
    budget = w * (path.length - s) / v
    free = known_ahead(view, path, s, cfg.ahead)
    yaws = np.linspace(-np.pi, np.pi, cfg.n_yaws, endpoint=False)
    goal_yaw = float(path.yaws[-1])
    out = sweep_yaws(np.ascontiguousarray(P), np.ascontiguousarray(travel), free, max_turn, budget, float(yaw0),
                     np.ascontiguousarray(path.waypoints[-1]), goal_yaw, yaws, int(cfg.min_new), *targets.binned,
                     targets.cell, *targets.tail, targets.bits)
    return s, out
