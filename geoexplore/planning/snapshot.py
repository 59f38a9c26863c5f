"""The planner's immutable input and its results: :class:`PlannerSnapshot`, :class:`Path`, :class:`PlanFailure`.

A planner never sees the live occupancy map or the SLAM system. The loop hands it one
:class:`PlannerSnapshot` per replan: a frozen view of everything the thesis' flight path
planning node subscribed to (map points, pose, ``/colliding``) plus Ω, the frontiers and
the tracking state. The answer is a :class:`Path` (for the :class:`~geoexplore.planning.follower.PathFollower`),
a :class:`~geoexplore.messages.VelocityCommand` (sent as is), or a falsy :class:`PlanFailure`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geoexplore.errors import PlanningError
from geoexplore.geometry.checks import as_matrix, as_points
from geoexplore.geometry.cuboid import Cuboid


class TrackingStatus(enum.Enum):
    """What the SLAM front end says about its own pose estimate."""

    OK = "ok"
    LOST = "lost"
    NOT_INITIALIZED = "not_initialized"


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only copy, so a snapshot cannot be changed through an array it holds."""
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class PlannerSnapshot:
    """Everything a planner may look at, frozen at one instant of the simulated clock.

    Attributes
    ----------
    stamp : float
        Seconds, simulated clock.
    T_world_body : (4, 4) float64
        The drone's estimated pose (body x forward, z up) in the world frame.
    map : object
        A read-only view of the occupancy map, as returned by ``OccupancyMap.snapshot()``
        (``state_at``, ``occupied_centers``, ``free_centers``, ``distance_to_obstacle``,
        ``resolution``, ``bounds``). Planners must not modify it.
    omega : Cuboid
        The constraint cuboid Ω; no plan leaves it.
    frontiers : tuple of Frontier
        Current frontier clusters (``id``, ``centroid``, ``viewpoints``).
    points : (n, 3) float64
        The aligned SLAM map points in the world frame (may be empty).
    colliding : bool
        The bumper (thesis: ``/colliding``).
    tracking : TrackingStatus
        SLAM tracking state.
    map_version : int
        Increases whenever the map changed; lets planners cache derived structures.
    obstacles : (k, 3) float64
        World points whose voxels must be treated as obstacles even where the map says free
        (slam mode: well-observed SLAM landmarks, see ``ExploreConfig.landmark_obstacles``); may be empty.
    velocity : (3,) float64
        The drone's velocity in the world frame, m/s (the loop's: navdata's body velocity turned by
        the heading, no ground truth). Zeros when unknown.
    commanded_velocity : (3,) float64
        The linear velocity of the loop's last command, world frame, m/s (whatever sent it: the
        follower, a planner's command or the look-around).
        While the drone speeds up it lags this command, so where it will be is set by the command
        more than by ``velocity``. Zeros when unknown.
    """

    stamp: float
    T_world_body: np.ndarray
    map: Any
    omega: Cuboid
    frontiers: tuple = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colliding: bool = False
    tracking: TrackingStatus = TrackingStatus.OK
    map_version: int = 0
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    commanded_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "stamp", float(self.stamp))
        object.__setattr__(self, "T_world_body", _frozen(as_matrix(self.T_world_body, (4, 4), "T_world_body")))
        object.__setattr__(self, "points", _frozen(as_points(self.points, "points", allow_empty=True)))
        object.__setattr__(self, "obstacles", _frozen(as_points(self.obstacles, "obstacles", allow_empty=True)))
        object.__setattr__(self, "frontiers", tuple(self.frontiers))
        for name in ("velocity", "commanded_velocity"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise PlanningError(f"{name} must be (3,) finite m/s, got {np.round(v, 3).tolist()}")
            object.__setattr__(self, name, _frozen(v))
        if not isinstance(self.omega, Cuboid):
            raise PlanningError(f"omega must be a Cuboid, got {type(self.omega).__name__}")
        if not isinstance(self.tracking, TrackingStatus):
            object.__setattr__(self, "tracking", TrackingStatus(self.tracking))

    @property
    def position(self) -> np.ndarray:
        """(3,) the drone's position in the world, metres."""
        return self.T_world_body[:3, 3].copy()

    @property
    def yaw(self) -> float:
        """Heading of body x about world z, radians."""
        return yaw_of(self.T_world_body)


def yaw_of(T_world_body: np.ndarray) -> float:
    """Heading of body x about world z, radians, from a (4, 4) pose."""
    return float(np.arctan2(T_world_body[1, 0], T_world_body[0, 0]))


def wrap_angle(a):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Path:
    """A collision-checked path in the world frame.

    Attributes
    ----------
    waypoints : (k, 3) float64
        Positions, metres; ``waypoints[0]`` is the start, ``waypoints[-1]`` the goal. k >= 2.
    yaws : (k,) float64
        Desired heading at each waypoint, radians. The last one faces the target.
    frontier_id : int or None
        The frontier this path leads to (None for non-frontier paths such as random walks).
    info : dict
        Free-form diagnostics (planner name, planning time, score...). Not compared.
    look : (s, yaw) or None
        Where the camera should face on the way (a follower without SLAM to protect reads it):
        ``s`` (m,) arc lengths along the path, metres, increasing; ``yaw`` (m,) headings, radians,
        from each station on. None: face the direction of travel. Not compared.
    """

    waypoints: np.ndarray
    yaws: np.ndarray
    frontier_id: int | None = None
    info: dict = field(default_factory=dict, compare=False)
    look: tuple | None = field(default=None, compare=False)

    def __post_init__(self):
        W = as_points(self.waypoints, "waypoints")
        if len(W) < 2:
            raise PlanningError(f"a path needs at least 2 waypoints, got {len(W)}")
        Y = np.ascontiguousarray(self.yaws, dtype=np.float64).ravel()
        if Y.shape != (len(W),) or not np.isfinite(Y).all():
            raise PlanningError(f"yaws must be ({len(W)},) finite, got {Y.shape}")
        object.__setattr__(self, "waypoints", _frozen(W))
        object.__setattr__(self, "yaws", _frozen(Y))
        object.__setattr__(self, "info", dict(self.info))
        if self.look is not None:
            if not isinstance(self.look, (tuple, list)) or len(self.look) != 2:
                raise PlanningError(f"look must be a pair (s, yaw), got {type(self.look).__name__}")
            s_, y_ = (np.ascontiguousarray(a, dtype=np.float64).ravel() for a in self.look)
            if s_.shape != y_.shape or not (np.isfinite(s_).all() and np.isfinite(y_).all()) \
                    or (len(s_) > 1 and not (np.diff(s_) > 0).all()) or (len(s_) and s_[0] < 0):
                raise PlanningError(f"look must be (s, yaw) of equal length, finite, s >= 0 and increasing, "
                                    f"got shapes {s_.shape} and {y_.shape}")
            object.__setattr__(self, "look", (_frozen(s_), _frozen(y_)))

    def __bool__(self) -> bool:
        return True

    @property
    def start(self) -> np.ndarray:
        return self.waypoints[0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self.waypoints[-1].copy()

    @property
    def length(self) -> float:
        """Sum of segment lengths, metres."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())

    def densified(self, step: float) -> np.ndarray:
        """(m, 3) positions along the path at most ``step`` metres apart (waypoints included)."""
        if step <= 0:
            raise PlanningError(f"step must be > 0, got {step}")
        out = [self.waypoints[:1]]
        for a, b in zip(self.waypoints[:-1], self.waypoints[1:]):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
            out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
        return np.vstack(out)


@dataclass(frozen=True)
class PlanFailure:
    """Planning found nothing; falsy, with the reason (never None)."""

    reason: str

    def __bool__(self) -> bool:
        return False
