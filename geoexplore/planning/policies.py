"""Goal selection: the :class:`Planner` protocol, its factory, and the three shipped policies.

A planner takes an immutable :class:`~geoexplore.planning.snapshot.PlannerSnapshot` and returns
a :class:`~geoexplore.planning.snapshot.Path`, a :class:`~geoexplore.messages.VelocityCommand`,
or a falsy :class:`~geoexplore.planning.snapshot.PlanFailure`. Users bring their own with
:func:`register_planner` (see docs/planning.md)::

    class Hover:
        name = "hover"
        def plan(self, snapshot):
            return VelocityCommand.hover()

    register_planner("hover", lambda config: Hover())
    planner = make_planner("hover")

Shipped policies (all frontier policies share :class:`FrontierPlanner`'s replanning rule:
keep the current path while it stays valid and its frontier exists, otherwise choose again;
when RRT* finds no path to a candidate, try the next one):

``gain``
    FUEL's global tour (Zhou et al. 2021): when a new goal is needed, order all frontier clusters
    worth visiting along the shortest open tour from the drone (:mod:`geoexplore.planning.tour`;
    one viewpoint each, leg times from distance and yaw changes), refine the viewpoints of the
    first few clusters jointly, fly to the first one, and keep that target until most of its
    frontier is gone. A viewpoint's gain is the frontier surface of the unexplored space its
    camera sees (``gain_model="visible"``). ``PolicyConfig(global_tour=False)`` gives the first
    release's greedy rule, ``score = gain / (path_length / v_max + |Δyaw| / yaw_rate_max)``,
    ranked by the optimistic score with the straight-line distance and searched branch and
    bound with RRT*.
``nearest``
    Yamauchi (1997): fly to the nearest frontier (its nearest viewpoint).
``random``
    A seeded random walk through space valid for the collision checker; the floor.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from geoexplore.errors import PlanningError
from geoexplore.messages import VelocityCommand
from geoexplore.planning.collision import CollisionChecker, CollisionConfig
from geoexplore.planning.snapshot import Path, PlanFailure, PlannerSnapshot, wrap_angle
from geoexplore.planning.sweep import OpeningSweep

log = logging.getLogger(__name__)

PlanResult = Path | VelocityCommand | PlanFailure


@runtime_checkable
class Planner(Protocol):
    """What the exploration loop needs from a planner."""

    name: str

    def plan(self, snapshot: PlannerSnapshot) -> PlanResult:
        """Decide what to do next from ``snapshot``.

        Returning the same :class:`Path` object as last time means "keep following it".
        """
        ...


@dataclass(frozen=True)
class PolicyConfig:
    """Configuration shared by the shipped policies.

    Attributes
    ----------
    collision : CollisionConfig
    rrt : RRTStarConfig or None
        None = :class:`~geoexplore.planning.rrt_star.RRTStarConfig` defaults (kept lazy so
        this module does not import the OMPL adapter).
    seed : int
        Base seed; the k-th RRT* run of a planner uses ``seed + k`` (> 0), the random walk
        a numpy Generator seeded with ``seed``.
    v_max, yaw_rate_max : float
        The drone's limits used in the FUEL cost (m/s, rad/s).
    max_candidates : int
        RRT* runs per replan at most.
    viewpoints_per_frontier : int
        Best viewpoints of each frontier considered (by gain).
    goal_reached : float
        The current path's goal counts as reached within this distance, metres.
    frontier_match : float
        A frontier with another id but a centroid this close to the target's counts as the same.
    max_visits : int
        A goal region (``goal_reached`` * 3 radius) reached this many times is not chosen again
        (frontiers that cannot be cleared from their viewpoints).
    random_step : (float, float)
        Step length range of the random walk, metres.
    min_time_cost : float
        ``gain``: floor of the time cost, seconds, so that viewpoints next to the drone do not win
        on their tiny cost alone.
    switch_factor : float or None
        ``gain``: while following a path, switch to another viewpoint when its optimistic score is
        more than this factor above the current target's (None: keep the target until it is
        reached, gone or blocked).
    tour_frontiers : int
        ``gain`` with ``global_tour=False``: when > 0, order the this many most promising
        frontiers along a short open tour (greedy + 2-opt) and fly to the first reachable one of
        it; 0 ranks by the gain/time ratio alone.
    global_tour : bool
        ``gain``: FUEL's global tour (default). Every replan that needs a new goal orders all
        frontier clusters along the shortest open tour from the drone (one viewpoint each, leg
        times ``max(distance / v_max, |Δyaw| / yaw_rate_max)``, see
        :mod:`geoexplore.planning.tour`), refines the viewpoints of its first
        ``refine_clusters`` clusters, and flies to the first reachable one. False: the greedy
        gain/time ranking of the first release (``min_time_cost``, ``switch_factor``,
        ``tour_frontiers`` apply).
    refine_clusters : int
        ``gain``: clusters at the head of the tour whose viewpoints are chosen jointly (FUEL's
        local refinement), >= 1.
    consistency : float
        ``gain``: FUEL's motion-consistency weight, seconds per radian between the drone's
        heading and the direction to the first viewpoint of the tour.
    travel_heading : bool
        ``gain``: tour legs cost the time of a drone that turns towards its direction of travel
        and back to the viewpoint's yaw (what the path follower does), instead of FUEL's
        ``max(distance / v_max, |Δyaw| / yaw_rate_max)``.
    tour_yaw_rate : float or None
        ``gain``: yaw rate of the tour's leg times, rad/s (None: ``yaw_rate_max``). The follower
        turns slower than its limit at low speed.
    commit_fraction : float
        ``gain``: the drone keeps its target cluster while at least this fraction of the cluster's
        frontier voxels is still there (same id, or clusters within ``frontier_match`` of its
        centroid); below it the target counts as done and the tour is planned again, so a
        cluster is neither left half-way nor chased for its last few voxels.
    min_gain_fraction : float
        ``gain``: clusters whose best (uncapped) gain is below this fraction of the best
        cluster's are left out of the tour while bigger ones exist (they stay for later).
    gain_targets : int
        The viewpoint gain's sample cap (``ViewpointConfig.max_targets``): a cluster of ``s``
        frontier voxels above it has its viewpoint gains scaled by ``s / gain_targets`` so that
        big clusters are not all worth the same (``gain_model="cluster"``).
    gain_model : {"visible", "cluster"}
        ``gain``: what a viewpoint is worth. ``visible`` (default): the unknown voxels next to
        *any* frontier (the surface of the unexplored space) that its camera sees within
        ``view_range`` with a free line of sight, so a view into a large unexplored region is
        worth more than one into a nook. ``cluster``: the viewpoint layer's gain on its own
        cluster, uncapped by ``gain_targets``.
    visible_targets : int
        ``visible``: frontier-adjacent unknown voxels sampled as targets at most (evenly in key order).
    view_range : float or None
        ``visible``: sensor depth of the gain, metres (None: a quarter of Ω's larger horizontal
        side within [5, 10] m, which is the viewpoint layer's range the exploration loop uses in
        the built-in worlds: 5 m in the room, 10 m in testworld).
    camera : PinholeCamera or None
        ``visible``: the drone's camera (None: the AR.Drone front camera, mounted as ``T_BODY_CAM``).
    look_along : bool
        ``gain`` (tour mode): give each path a look schedule (``Path.look``,
        :mod:`geoexplore.planning.look`): headings on the way that see unexplored space beside
        the path. For a follower without SLAM to protect (``FollowerConfig.look_along``).
    look : LookConfig or None
        ``look_along``'s stations and limits (None: the defaults).
    path_margin : float
        The frontier policies' collision checker grows the body radius by this much, metres
        (``gain`` in its greedy mode, ``global_tour=False``, keeps the bare radius of the first
        release). Paths sweep along walls and past thin structures (the room's ladder) that the
        map holds only in part; the margin keeps them off those.
    motion_lead : float
        Seconds. A path planned while the drone moves faster than ``lead_min_speed`` begins with
        the straight segment to where the drone will be this long on at its current velocity
        (``PlannerSnapshot.velocity``), or half of it, when that segment is valid, and RRT* plans
        from there (``plan_path(lead=...)``): with its velocity lag and acceleration limit the
        drone drifts 0.3-0.6 m before it turns onto a path that starts where it is. When neither
        is valid and the current path ahead still is (with ``path_margin``, or failing that with the
        bare body radius), that path is kept. 0 turns it off.
    lead_min_speed : float
        Below this speed, m/s, paths start at the drone.
    rollout : FollowerConfig or None
        The follower that flies the paths. When set, a path planned in flight (above
        ``lead_min_speed``) is first flown ahead for ``rollout_s`` in a model of the drone
        (:func:`~geoexplore.planning.follower.rollout` with ``response``), and a path on which
        that flight comes within the bare body radius of an occupied voxel is not taken: the next
        candidate is tried, then the current path is kept while it clears the bare radius, else
        the plan fails and the drone stops. The lead puts a new path's start where the drone will
        be, but its first turn can still be one the drone cuts at speed. The loop sets it for the
        oracle's drone-limit follower; None (the default) plans without it.
    response : DroneResponse or None
        ``rollout``'s drone model (None: :class:`~geoexplore.planning.follower.DroneResponse`,
        the simulator's AR.Drone).
    rollout_s : float
        Seconds flown ahead by ``rollout`` (1.5: a drone at 1.5 m/s stops within about 0.75 s).
    opening_sweep : bool
        ``gain``: before its first path, climb to ``sweep_height`` of Ω's height while turning at
        ``yaw_rate_max``, then turn once more in full there (:mod:`geoexplore.planning.sweep`). Off
        by default: turning in place costs monocular SLAM its track; in oracle mode with the
        drone-limit follower ``ExploreConfig.oracle_opening_sweep`` turns it on.
    sweep_height : float
        The sweep's vantage height, as a fraction of Ω's height from its floor (0.6).
    vz_max : float
        The sweep's climb rate, m/s (the loop sets the follower's).
    """

    collision: CollisionConfig = field(default_factory=CollisionConfig)
    rrt: object | None = None
    seed: int = 1
    v_max: float = 1.5
    yaw_rate_max: float = 1.0
    max_candidates: int = 6
    viewpoints_per_frontier: int = 5
    goal_reached: float = 0.3
    frontier_match: float = 1.0
    max_visits: int = 2
    random_step: tuple = (0.5, 2.5)
    min_time_cost: float = 1.0
    switch_factor: float | None = None
    tour_frontiers: int = 0
    global_tour: bool = True
    refine_clusters: int = 3
    consistency: float = 0.0
    travel_heading: bool = True
    tour_yaw_rate: float | None = None
    commit_fraction: float = 0.3
    min_gain_fraction: float = 0.3
    gain_targets: int = 64
    gain_model: str = "visible"
    visible_targets: int = 3000
    view_range: float | None = None
    camera: object | None = None
    path_margin: float = 0.1
    motion_lead: float = 0.4
    lead_min_speed: float = 0.3
    rollout: object | None = None
    response: object | None = None
    rollout_s: float = 1.5
    look_along: bool = False
    look: object | None = None
    opening_sweep: bool = False
    sweep_height: float = 0.6
    vz_max: float = 0.7

    def __post_init__(self):
        if self.seed <= 0:
            raise PlanningError(f"seed must be > 0 (OMPL rejects 0), got {self.seed}")
        if self.max_candidates < 1 or self.viewpoints_per_frontier < 1:
            raise PlanningError("max_candidates and viewpoints_per_frontier must be >= 1")
        if not (self.v_max > 0 and self.yaw_rate_max > 0):
            raise PlanningError("v_max and yaw_rate_max must be > 0")
        if self.refine_clusters < 1 or self.gain_targets < 1:
            raise PlanningError("refine_clusters and gain_targets must be >= 1")
        if not (0.0 <= self.commit_fraction <= 1.0 and 0.0 <= self.min_gain_fraction <= 1.0):
            raise PlanningError("commit_fraction and min_gain_fraction must be in [0, 1]")
        if not (0.0 <= self.sweep_height <= 1.0 and self.vz_max > 0):
            raise PlanningError(f"sweep_height must be in [0, 1] and vz_max > 0, got {self.sweep_height}, "
                                f"{self.vz_max}")
        if self.gain_model not in ("visible", "cluster"):
            raise PlanningError(f"gain_model must be 'visible' or 'cluster', got {self.gain_model!r}")
        for name in ("path_margin", "motion_lead", "lead_min_speed", "rollout_s"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise PlanningError(f"{name} must be finite and >= 0, got {v}")
        if self.visible_targets < 1:
            raise PlanningError(f"visible_targets must be >= 1, got {self.visible_targets}")
        if self.consistency < 0:
            raise PlanningError(f"consistency must be >= 0, got {self.consistency}")


@dataclass(frozen=True)
class CandidateSet:
    """All frontier viewpoints considered in one replan, as parallel arrays (n rows)."""

    frontier_id: np.ndarray  # (n,) int64
    centroid: np.ndarray  # (n, 3) the frontier's centroid
    position: np.ndarray  # (n, 3) viewpoint positions, metres
    yaw: np.ndarray  # (n,) radians
    gain: np.ndarray  # (n,) unknown voxels visible

    def __len__(self) -> int:
        return int(self.frontier_id.shape[0])

    def subset(self, mask) -> CandidateSet:
        return CandidateSet(self.frontier_id[mask], self.centroid[mask], self.position[mask], self.yaw[mask],
                            self.gain[mask])


@dataclass(frozen=True)
class Candidate:
    """A frontier viewpoint considered as a goal."""

    frontier_id: int
    centroid: np.ndarray
    position: np.ndarray
    yaw: float
    gain: float
    key: float  # ranking key, larger is better


def _frontier_rows(f, k: int) -> tuple:
    """Candidate rows of frontier ``f``: its best ``k`` viewpoints by gain (stable), as the
    :class:`CandidateSet` arrays (frontier id, centroid, position, yaw, gain)."""
    vps = f.viewpoints
    if len(vps) > k:
        vps = sorted(vps, key=lambda v: -float(v.gain))[:k]
    n = len(vps)
    return (np.full(n, int(f.id), dtype=np.int64),
            np.repeat(np.asarray(f.centroid, dtype=np.float64).reshape(1, 3), n, axis=0),
            np.array([v.position for v in vps], dtype=np.float64).reshape(-1, 3),
            np.array([float(v.yaw) for v in vps], dtype=np.float64),
            np.array([float(v.gain) for v in vps], dtype=np.float64))


class FrontierPlanner:
    """Shared machinery of the frontier policies: checker cache, replanning rule, RRT* fallback.

    Subclasses implement :meth:`score` (one number per candidate viewpoint, larger is better)
    and may override :meth:`choose`.
    """

    name = "frontier"

    def __init__(self, config: PolicyConfig | None = None):
        self.config = config or PolicyConfig()
        self.checker: CollisionChecker | None = None
        self.current: Path | None = None
        self._target_centroid: np.ndarray | None = None
        self._runs = 0
        self._skipped = 0  # goals the body does not fit at, skipped by the last choice (see _fitting)
        self._visits: list[list] = []  # [position, count] of reached goals
        self._invalidated = False
        # frontier id -> (the Frontier, k, its candidate rows) of the last candidates() call: a frontier object
        # that is unchanged since (the tracker keeps it until the cluster changes) reuses its rows
        self._rows_cache: dict[int, tuple] = {}

    def invalidate(self) -> None:
        """Drop the current path: the next :meth:`plan` chooses a new goal (e.g. after a back-off).

        The path is kept until then, so that :meth:`plan` can still tell whether its goal was
        reached (goals reached ``max_visits`` times are not chosen again).
        """
        self._invalidated = True

    def forget_visits(self) -> int:
        """Forget the goal regions reached ``max_visits`` times, so that their viewpoints are candidates again.

        The exploration loop calls it when no frontier has been reachable for ``stuck_after_s``, before it
        ends the run as ``stuck``. In slam mode a viewpoint reached twice often still faces its frontier (the
        sparse points clear little), and the excluded regions can take every candidate: room seed 15 of a
        session 26 variant held 9 such regions and 2 of its 60 viewpoints at 60 s, and ended ``stuck`` at 14.6 %.

        Returns
        -------
        int: the number of regions forgotten (0: none was excluded, and forgetting changes nothing).
        """
        n = sum(1 for _, count in self._visits if count >= self.config.max_visits)
        self._visits = [v for v in self._visits if v[1] < self.config.max_visits]
        return n

    def _check_reached(self, snapshot: PlannerSnapshot) -> None:
        """Count a visit when the drone is at the current goal, and drop an invalidated path."""
        cur = self.current
        if cur is not None and np.linalg.norm(cur.goal - snapshot.position) <= self.config.goal_reached:
            self._note_visit(cur.goal)
            self.current = None
        if self._invalidated:
            self.current, self._invalidated = None, False

    # -------------------------------------------------------------- helpers
    def _rrt_config(self):
        if self.config.rrt is not None:
            return self.config.rrt
        from geoexplore.planning.rrt_star import RRTStarConfig

        return RRTStarConfig()

    def bind(self, snapshot: PlannerSnapshot) -> CollisionChecker:
        """The collision checker, created for Ω on first use and synced with the snapshot's map."""
        if self.checker is None or self.checker.omega != snapshot.omega:
            self.checker = CollisionChecker(snapshot.omega, self.collision_config())
        version = snapshot.map_version or getattr(snapshot.map, "scan_count", None)
        self.checker.update(snapshot.map, snapshot.position, map_version=version)
        if len(snapshot.obstacles):
            res = float(snapshot.map.resolution)
            self.checker.add_obstacles(np.floor(snapshot.obstacles / res).astype(np.int64))
        return self.checker

    def collision_config(self) -> CollisionConfig:
        """``PolicyConfig.collision`` with the body radius grown by ``path_margin``."""
        c = self.config.collision
        if self.config.path_margin <= 0:
            return c
        return dataclasses.replace(c, radius=c.radius + self.config.path_margin)

    def lead_point(self, snapshot: PlannerSnapshot) -> np.ndarray | None:
        """(3,) where the drone will be ``motion_lead`` seconds on, metres; None when it is slower
        than ``lead_min_speed`` or the lead is off.

        The velocity is the larger of the measured and the commanded one: a drone speeding up
        lags its command by its velocity lag, and the distance it carries past a new path's start
        is set by the speed it is heading for (it measured 0.55 m/s under a 1.5 m/s command and
        reached 1.1 m/s 0.2 m on, beside a pillar).
        """
        cfg = self.config
        v, u = snapshot.velocity, snapshot.commanded_velocity
        if float(np.linalg.norm(u)) > float(np.linalg.norm(v)):
            v = u
        if cfg.motion_lead <= 0 or float(np.linalg.norm(v)) <= cfg.lead_min_speed:
            return None
        return snapshot.position + cfg.motion_lead * v

    def plan_to(self, checker, start, goal, goal_yaw=None, frontier_id=None, lead=None,
                snapshot: PlannerSnapshot | None = None) -> Path | PlanFailure:
        """RRT* from ``start`` (through ``lead`` first when given, see :meth:`lead_point`) to
        ``goal`` with this planner's next seed. With a lead and the ``snapshot`` it was taken
        from, a path the drone would not fly clear (``PolicyConfig.rollout``) is a failure."""
        from geoexplore.planning.rrt_star import plan_path

        self._runs += 1
        path = plan_path(checker, start, goal, goal_yaw=goal_yaw, config=self._rrt_config(),
                         seed=self.config.seed + self._runs, frontier_id=frontier_id, lead=lead)
        if path and lead is not None and snapshot is not None and not self._flies_clear(snapshot, checker, path):
            return PlanFailure("the drone would cut the path's first turn at its speed (PolicyConfig.rollout)")
        return path

    def _flies_clear(self, snapshot: PlannerSnapshot, checker: CollisionChecker, path: Path) -> bool:
        """True unless ``PolicyConfig.rollout`` is set and the drone, flying ``path`` from the
        snapshot's state in its response model, comes within the bare body radius of an obstacle."""
        cfg = self.config
        if cfg.rollout is None or cfg.rollout_s <= 0:
            return True
        from geoexplore.planning.follower import rollout

        flown = rollout(cfg.rollout, path, snapshot.position, snapshot.velocity, snapshot.yaw,
                        commanded=snapshot.commanded_velocity, stamp=snapshot.stamp, horizon_s=cfg.rollout_s,
                        response=cfg.response)
        return checker.is_path_clear(flown, cfg.collision.radius)

    def _clear_ahead(self, snapshot: PlannerSnapshot, checker: CollisionChecker, path: Path,
                     bare_only: bool = False) -> bool:
        """True when ``path`` ahead of the drone is valid (unless ``bare_only``) or clears the bare
        body radius (:meth:`CollisionChecker.is_path_clear`): the path margin is for what the map
        holds only in part, and a drone in flight flies wider than it on a new turn."""
        rest = self._remaining(snapshot.position, path)
        if rest is None:
            return False
        if not bare_only and checker.is_path_valid(rest):
            return True
        bare = self.config.collision.radius
        # without a margin is_path_valid has already decided (it is the stricter test)
        return (bare_only or bare < checker.config.radius) and checker.is_path_clear(rest, bare)

    def _choose_or_keep(self, choose: Callable, snapshot: PlannerSnapshot, checker: CollisionChecker) -> PlanResult:
        """``choose(snapshot, checker)`` a new path; when it fails in flight with
        ``PolicyConfig.rollout`` set, keep the current path while it clears the bare body radius
        ahead, else report the failure (the loop then stops the drone)."""
        old = self.current
        res = choose(snapshot, checker)
        if res or old is None or self.config.rollout is None or self.lead_point(snapshot) is None:
            return res
        if self._clear_ahead(snapshot, checker, old, bare_only=True):
            self.current = old
            return old
        return res

    def _frontier_alive(self, snapshot: PlannerSnapshot) -> bool:
        fid = self.current.frontier_id
        if fid is None:
            return True
        for f in snapshot.frontiers:
            if f.id == fid:
                return True
        c = self._target_centroid
        return c is not None and any(np.linalg.norm(np.asarray(f.centroid) - c) <= self.config.frontier_match
                                     for f in snapshot.frontiers)

    def _remaining(self, p: np.ndarray, path: Path | None = None) -> np.ndarray | None:
        """Waypoints still ahead of ``p`` on ``path`` (default the current one), starting at
        ``p``; None when reached."""
        W = (self.current if path is None else path).waypoints
        if np.linalg.norm(W[-1] - p) <= self.config.goal_reached:
            return None
        seg = W[1:] - W[:-1]
        L2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", p - W[:-1], seg) / L2, 0.0, 1.0)
        d = np.linalg.norm(W[:-1] + t[:, None] * seg - p, axis=1)
        i = int(np.argmin(d))
        return np.vstack([p, W[i + 1:]])

    def _still_good(self, snapshot: PlannerSnapshot, checker: CollisionChecker) -> bool:
        if self.current is None:
            return False
        if snapshot.colliding:
            return False
        rest = self._remaining(snapshot.position)
        if rest is None:
            return False
        if not self._frontier_alive(snapshot):
            log.debug("replan: frontier %s disappeared", self.current.frontier_id)
            return False
        # the first leg starts at the drone, whose own ball is always free; the rest must still be valid
        if not checker.is_path_valid(rest):
            log.debug("replan: path turned invalid")
            return False
        return True

    def _cannot_turn(self, snapshot: PlannerSnapshot, checker: CollisionChecker) -> bool:
        """True when the drone flies too fast to turn onto a new path here: no motion lead is
        valid (:func:`~geoexplore.planning.rrt_star.reachable_lead`), while the current path ahead
        still is, with the path margin or at least with the bare body radius. It then keeps that
        path (whose frontier may be gone) instead of a new one that starts with a turn its momentum
        would carry it wide of."""
        lead = self.lead_point(snapshot)
        if lead is None or self.current is None or snapshot.colliding:
            return False
        from geoexplore.planning.rrt_star import reachable_lead

        if reachable_lead(checker, snapshot.position, lead) is not None:
            return False
        return self._clear_ahead(snapshot, checker, self.current)

    def _note_visit(self, p):
        r = 3 * self.config.goal_reached
        for v in self._visits:
            if np.linalg.norm(v[0] - p) <= r:
                v[1] += 1
                return
        self._visits.append([np.asarray(p, dtype=np.float64), 1])

    def candidates(self, snapshot: PlannerSnapshot) -> CandidateSet:
        """Viewpoints of all frontiers (the best ``viewpoints_per_frontier`` of each), as arrays."""
        k = self.config.viewpoints_per_frontier
        cache, new_cache, parts = self._rows_cache, {}, []
        for f in snapshot.frontiers:
            hit = cache.get(int(f.id))
            if hit is not None and hit[0] is f and hit[1] == k:
                rows = hit[2]
            else:
                rows = _frontier_rows(f, k)
            new_cache[int(f.id)] = (f, k, rows)
            if len(rows[0]):
                parts.append(rows)
        self._rows_cache = new_cache
        if parts:
            cs = CandidateSet(*(np.concatenate([r[i] for r in parts]) for i in range(5)))
        else:
            cs = CandidateSet(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
        if self._visits and len(cs):
            r = 3 * self.config.goal_reached
            keep = np.ones(len(cs), dtype=bool)
            for v, count in self._visits:
                if count >= self.config.max_visits:
                    keep &= np.linalg.norm(cs.position - v, axis=1) > r
            cs = cs.subset(keep)
        return cs

    # -------------------------------------------------------------- policy
    def score(self, snapshot: PlannerSnapshot, cands: CandidateSet) -> np.ndarray:
        """(n,) ranking score of each candidate, larger is better (subclasses implement this)."""
        raise NotImplementedError

    def rank(self, snapshot: PlannerSnapshot, cands: CandidateSet) -> list[Candidate]:
        """Every candidate, best first (ties keep the frontier order: deterministic). :meth:`choose` tries
        them in this order, skipping goals the body does not fit at, up to ``max_candidates`` RRT* runs."""
        key = np.asarray(self.score(snapshot, cands), dtype=np.float64)
        order = np.argsort(-key, kind="stable")
        return [Candidate(int(cands.frontier_id[i]), cands.centroid[i], cands.position[i], float(cands.yaw[i]),
                          float(cands.gain[i]), float(key[i])) for i in order]

    def choose(self, snapshot: PlannerSnapshot, checker: CollisionChecker, ranked: list[Candidate]) -> PlanResult:
        """First candidate RRT* reaches (in rank order), trying at most ``max_candidates``."""
        tried = 0
        last = None
        lead = self.lead_point(snapshot)
        self._skipped = 0
        for c in self._fitting(checker, ranked, lambda c: c.position):
            if tried >= self.config.max_candidates:
                break
            tried += 1
            path = self.plan_to(checker, snapshot.position, c.position, c.yaw, c.frontier_id, lead=lead,
                                snapshot=snapshot)
            if path:
                self._target_centroid = c.centroid
                return path
            last = path
        return PlanFailure(f"no reachable frontier: {tried} best candidate viewpoints tried"
                           + (f", last: {last.reason}" if last is not None else "") + self._skipped_note())

    def _fitting(self, checker: CollisionChecker, items, position: Callable):
        """Lazily, in order, the ``items`` whose goal ``position(item)`` (3,) the planner's body fits at
        (``checker.is_state_valid``); the others are counted in ``self._skipped``.

        The viewpoint layer keeps a viewpoint ``ViewpointConfig.clearance`` from obstacles and unknown space
        (0.4 m; in slam mode since session 26 the planner's 0.5 m body plus half a voxel's diagonal), but it
        does not see the landmark obstacles, and the body may be grown by ``path_margin`` beyond it; RRT*
        refuses such a goal before it samples anything. Counted against ``max_candidates``, the same
        few refused goals failed every replan while reachable ones waited further down the list (room,
        slam mode, seed 13: stuck at 12 % coverage after 43 s; seed 15: 40 s without a plan).
        """
        for item in items:
            if checker.is_state_valid(position(item)):
                yield item
            else:
                self._skipped += 1

    def _skipped_note(self) -> str:
        n = self._skipped
        return f"; {n} viewpoints skipped, in collision or unknown space for the planner's body" if n else ""

    def plan(self, snapshot: PlannerSnapshot) -> PlanResult:
        checker = self.bind(snapshot)
        self._check_reached(snapshot)
        if self._still_good(snapshot, checker) or self._cannot_turn(snapshot, checker):
            return self.current
        return self._choose_or_keep(self._choose_new, snapshot, checker)

    def _choose_new(self, snapshot: PlannerSnapshot, checker: CollisionChecker) -> PlanResult:
        self.current = None
        cands = self.candidates(snapshot)
        if len(cands) == 0:
            return PlanFailure("no frontier left" if not snapshot.frontiers else "no frontier viewpoint left")
        result = self.choose(snapshot, checker, self.rank(snapshot, cands))
        if isinstance(result, Path):
            self.current = result
        return result


def open_tour(start: np.ndarray, points: np.ndarray, cost_scale: float = 1.0) -> np.ndarray:
    """Order of ``points`` (n, 3) for a short open tour from ``start`` (3,): greedy, then 2-opt.

    Euclidean lengths (times ``cost_scale``); the tour does not return. A cheap stand-in for the
    ATSP that FUEL solves over its frontier clusters.
    """
    n = len(points)
    if n <= 1:
        return np.arange(n)
    P = np.vstack([start[None], points])
    D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2) * cost_scale
    order, left = [0], set(range(1, n + 1))
    while left:  # nearest neighbour
        last = order[-1]
        nxt = min(left, key=lambda j: (D[last, j], j))
        order.append(nxt)
        left.remove(nxt)
    tour = np.array(order)
    improved = True
    while improved:  # 2-opt on the open path (node 0 = the drone stays first)
        improved = False
        for i in range(1, n):
            a, b = tour[i - 1], tour[i]
            for k in range(i + 1, n + 1):
                c = tour[k]
                d = tour[k + 1] if k < n else None
                old = D[a, b] + (D[c, d] if d is not None else 0.0)
                new = D[a, c] + (D[b, d] if d is not None else 0.0)
                if new < old - 1e-9:
                    tour[i:k + 1] = tour[i:k + 1][::-1]
                    improved = True
                    a, b = tour[i - 1], tour[i]
    return tour[1:] - 1


class GainPlanner(FrontierPlanner):
    """FUEL's global tour over the frontier clusters (default), or the greedy gain per time-to-reach
    of the first release (``global_tour=False``); see the module docstring and docs/planning.md."""

    name = "gain"

    def _time_cost(self, snapshot: PlannerSnapshot, length, yaw):
        """Lower bound of the time to reach a viewpoint, seconds: length / v_max + |Δyaw| / yaw_rate_max."""
        cfg = self.config
        dyaw = np.abs(wrap_angle(np.asarray(yaw) - snapshot.yaw))
        # floored: a viewpoint next to the drone must not win on its tiny cost alone (stop-and-go hops)
        return np.maximum(np.asarray(length) / cfg.v_max + dyaw / cfg.yaw_rate_max, cfg.min_time_cost)

    def __init__(self, config: PolicyConfig | None = None):
        super().__init__(config)
        self._target_size = 0
        self._targets_cache = None  # (snapshot, targets): the visible gain's targets of the last snapshot
        cfg = self.config
        self._sweep = None
        if cfg.opening_sweep:
            self._sweep = OpeningSweep(cfg.sweep_height, cfg.vz_max, cfg.yaw_rate_max,
                                       self.collision_config().radius)

    def collision_config(self) -> CollisionConfig:
        """As :meth:`FrontierPlanner.collision_config`; the greedy mode keeps the bare radius."""
        if not self.config.global_tour:
            return self.config.collision
        return super().collision_config()

    def plan(self, snapshot: PlannerSnapshot) -> PlanResult:
        if self._sweep is not None:
            cmd = self._sweep.command(snapshot)
            if cmd is not None:
                return cmd
            self._sweep = None
        checker = self.bind(snapshot)
        self._check_reached(snapshot)
        keep = self._still_good(snapshot, checker)
        if not keep and self._cannot_turn(snapshot, checker):
            return self.current
        if self.config.global_tour:
            return self.current if keep else self._choose_or_keep(self._choose_tour, snapshot, checker)
        if not keep:
            return self._choose_new(snapshot, checker)
        factor = self.config.switch_factor
        cands = self.candidates(snapshot) if factor is not None else ()
        if len(cands) == 0:
            return self.current
        # switch targets when another viewpoint now promises clearly more gain per second (FUEL replans
        # its tour continuously; a greedy policy that sticks to a stale goal wastes flight time)
        rest = self._remaining(snapshot.position)
        left = float(np.linalg.norm(np.diff(rest, axis=0), axis=1).sum())
        current = self.current.info.get("gain", 0.0) / float(self._time_cost(snapshot, left, self.current.yaws[-1]))
        if float(np.max(self.score(snapshot, cands))) <= factor * current:
            return self.current
        return self._choose_new(snapshot, checker)

    # -------------------------------------------------------------- FUEL's global tour
    def _frontier_alive(self, snapshot: PlannerSnapshot) -> bool:
        """Tour mode: the target lives while ``commit_fraction`` of its frontier voxels remain."""
        if not self.config.global_tour:
            return super()._frontier_alive(snapshot)
        fid = self.current.frontier_id
        if fid is None or any(f.id == fid for f in snapshot.frontiers):
            return True
        c = self._target_centroid
        if c is None:
            return False
        left = sum(f.size for f in snapshot.frontiers
                   if np.linalg.norm(np.asarray(f.centroid) - c) <= self.config.frontier_match)
        return left > 0 and left >= self.config.commit_fraction * self._target_size

    def candidates(self, snapshot: PlannerSnapshot) -> CandidateSet:
        """As :meth:`FrontierPlanner.candidates`, with this policy's gains: the visible gain
        (``gain_model="visible"``, :meth:`visible_gains`), or the viewpoint layer's gain scaled by
        its cluster's size over the layer's target sample (``gain_targets``) when the cluster is
        bigger than that (``gain_model="cluster"``; the layer counts at most that many targets)."""
        cs = super().candidates(snapshot)
        if not len(cs):
            return cs
        if self.config.gain_model == "visible":
            return CandidateSet(cs.frontier_id, cs.centroid, cs.position, cs.yaw, self.visible_gains(snapshot, cs))
        sizes = {int(f.id): f.size for f in snapshot.frontiers}
        s = np.array([sizes.get(int(i), 0) for i in cs.frontier_id], dtype=np.float64)
        return CandidateSet(cs.frontier_id, cs.centroid, cs.position, cs.yaw,
                            cs.gain * np.maximum(1.0, s / self.config.gain_targets))

    def visible_gains(self, snapshot: PlannerSnapshot, cands: CandidateSet) -> np.ndarray:
        """(n,) unknown voxels next to any frontier that each candidate viewpoint sees (``gain_model="visible"``).

        The targets are the unknown 6-neighbours inside Ω of every frontier voxel (at most
        ``visible_targets``, evenly in key order, the count scaled back to all of them); a target
        counts when it projects into the camera image within ``view_range`` and the ray to it
        passes free voxels only (the viewpoint layer's walk, ``mapping.raycast``).
        """
        from geoexplore.mapping import raycast as rc
        from geoexplore.mapping.gain_cells import view_gains_cells

        if len(cands) == 0:
            return np.zeros(0)
        t = self._gain_targets(snapshot)
        if t is None:
            return np.zeros(len(cands))
        pos = np.ascontiguousarray(cands.position, dtype=np.float64)
        yaw = np.ascontiguousarray(cands.yaw, dtype=np.float64)
        view = snapshot.map
        if t.bits is not None:
            g = view_gains_cells(pos, yaw, *t.binned, t.cell, *t.tail, t.bits)
        else:
            n = len(cands)
            g = rc.view_gains(pos, yaw, np.zeros(n, dtype=np.int64), np.full(n, len(t.points), dtype=np.int64),
                              t.points, *t.tail, view._nb, view._tkeys, view._tvals, view._blocks)
        return g.astype(np.float64) * t.scale

    def _gain_targets(self, snapshot: PlannerSnapshot):
        """:func:`~geoexplore.planning.gain_targets.gain_targets` of this snapshot (built once per snapshot)."""
        cached = self._targets_cache
        if cached is None or cached[0] is not snapshot:
            from geoexplore.planning.gain_targets import gain_targets

            cfg = self.config
            cached = self._targets_cache = (snapshot, gain_targets(snapshot, cfg.visible_targets, cfg.view_range,
                                                                   cfg.camera))
        return cached[1]

    def tour(self, snapshot: PlannerSnapshot, cands: CandidateSet) -> list[list[int]]:
        """Clusters in FUEL's tour order, each as candidate rows to try (the refined viewpoint first).

        Returns
        -------
        list of lists of int: rows of ``cands``; one inner list per cluster, in visiting order.
        """
        from geoexplore.planning.tour import refine_viewpoints, solve_open_tour, tour_costs

        cfg = self.config
        gain = cands.gain
        # clusters in the order of their first candidate (deterministic), rows best gain first (ties by row)
        _, first, inv = np.unique(cands.frontier_id, return_index=True, return_inverse=True)
        rank = np.empty(len(first), dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))
        by = np.lexsort((np.arange(len(gain)), -gain, rank[inv]))
        rows = np.split(by, np.cumsum(np.bincount(rank[inv], minlength=len(first)))[:-1])
        best = np.array([gain[r[0]] for r in rows])
        keep = np.flatnonzero(best >= cfg.min_gain_fraction * best.max())
        rows = [rows[i] for i in keep]
        rep = np.array([r[0] for r in rows])  # each cluster's best-gain viewpoint stands for it in the tour
        p0, yaw0 = snapshot.position, snapshot.yaw
        w = cfg.tour_yaw_rate or cfg.yaw_rate_max
        D = tour_costs(p0, yaw0, cands.position[rep], cands.yaw[rep], cfg.v_max, w, cfg.consistency,
                       cfg.travel_heading)
        order = solve_open_tour(D)
        head = order[: cfg.refine_clusters]
        layers = [(cands.position[rows[c]], cands.yaw[rows[c]]) for c in head]
        end = None
        if len(order) > len(head):
            nxt = rep[order[len(head)]]
            end = (cands.position[nxt], cands.yaw[nxt])
        pick = refine_viewpoints(p0, yaw0, layers, cfg.v_max, w, end, cfg.consistency, cfg.travel_heading)
        out = []
        for k, c in enumerate(order):
            r = list(rows[c])
            if k < len(pick):
                r.insert(0, r.pop(pick[k]))
            out.append(r)
        return out

    def _choose_tour(self, snapshot: PlannerSnapshot, checker: CollisionChecker) -> PlanResult:
        """The first reachable viewpoint along the tour (at most two per cluster, ``max_candidates`` RRT* runs).

        The tour is built over the viewpoints the planner's body fits at only. Skipped after the tour, refused
        viewpoints left clusters out of it (those under ``min_gain_fraction`` of the best gain) that were
        reachable, and the replan failed with every tour viewpoint refused (room, slam mode, seed 13 with
        session 25's near landmarks: the tour held 1 of 43 viewpoints, refused, on every replan for 34 s).
        """
        self.current = None
        cands = self.candidates(snapshot)
        if len(cands) == 0:
            return PlanFailure("no frontier left" if not snapshot.frontiers else "no frontier viewpoint left")
        self._skipped = 0
        cands = cands.subset(np.fromiter(self._fitting(checker, range(len(cands)), lambda i: cands.position[i]),
                                         dtype=np.int64))
        if len(cands) == 0:
            return PlanFailure("no reachable frontier: no viewpoint left" + self._skipped_note())
        clusters = self.tour(snapshot, cands)
        gain = cands.gain
        sizes = {int(f.id): f.size for f in snapshot.frontiers}
        tried, last = 0, None
        lead = self.lead_point(snapshot)
        for k, rows in enumerate(clusters):
            if tried >= self.config.max_candidates:
                break
            for i in rows[:2]:
                if tried >= self.config.max_candidates:
                    break
                tried += 1
                fid = int(cands.frontier_id[i])
                path = self.plan_to(checker, snapshot.position, cands.position[i], float(cands.yaw[i]), fid,
                                    lead=lead, snapshot=snapshot)
                if not path:
                    last = path
                    continue
                self._target_centroid = cands.centroid[i]
                self._target_size = sizes.get(fid, 0)
                t = float(self._time_cost(snapshot, path.length, cands.yaw[i]))
                self.current = Path(path.waypoints, path.yaws, fid,
                                    info={**path.info, "gain": float(gain[i]), "score": float(gain[i]) / t,
                                          "tour_rank": k, "tour_clusters": len(clusters)},
                                    look=self._look(snapshot, path))
                return self.current
        return PlanFailure(f"no reachable frontier: {tried} viewpoints along the tour tried"
                           + (f", last: {last.reason}" if last is not None else "") + self._skipped_note())

    def _look(self, snapshot: PlannerSnapshot, path: Path):
        """``look_along``: the path's look schedule (:func:`~geoexplore.planning.look.look_schedule`), or None."""
        cfg = self.config
        if not cfg.look_along:
            return None
        t = self._gain_targets(snapshot)
        if t is None or t.bits is None:
            return None
        from geoexplore.planning.look import look_schedule

        return look_schedule(path, snapshot.yaw, cfg.v_max, cfg.tour_yaw_rate or cfg.yaw_rate_max, snapshot.map, t,
                             cfg.look)

    def score(self, snapshot, cands):
        # optimistic: the straight-line distance is a lower bound of the path length
        ratio = cands.gain / self._time_cost(snapshot, np.linalg.norm(cands.position - snapshot.position, axis=1),
                                             cands.yaw)
        n = self.config.tour_frontiers
        if not n:
            return ratio
        # FUEL's order: visit the frontiers along a short tour through each one's best viewpoint, so
        # none is left behind to be fetched later; within the first frontier, the best viewpoint wins
        fids = np.unique(cands.frontier_id)
        best = np.array([np.flatnonzero(cands.frontier_id == f)[np.argmax(ratio[cands.frontier_id == f])]
                         for f in fids])
        best = best[np.argsort(-ratio[best], kind="stable")][:n]  # the tour visits the n most promising
        tour = best[open_tour(snapshot.position, cands.position[best], 1.0 / self.config.v_max)]
        key = ratio / (ratio.max() + 1.0) - len(tour) - 1.0  # outside the tour: after it, by ratio
        key[tour] = -np.arange(len(tour), dtype=np.float64)  # tour order first
        return key

    def choose(self, snapshot, checker, ranked):
        if self.config.tour_frontiers:
            result = super().choose(snapshot, checker, ranked)
            if isinstance(result, Path):
                c = next(c for c in ranked if c.frontier_id == result.frontier_id)
                result = Path(result.waypoints, result.yaws, result.frontier_id, info={**result.info, "gain": c.gain,
                              "score": float(c.gain / self._time_cost(snapshot, result.length, c.yaw))})
            return result
        best, best_score, tried, last = None, -np.inf, 0, None
        lead = self.lead_point(snapshot)
        self._skipped = 0
        for c in self._fitting(checker, ranked, lambda c: c.position):
            if tried >= self.config.max_candidates:
                break
            if best is not None and best_score >= c.key:
                break  # optimistic bound of every remaining candidate is below the best planned score
            tried += 1
            path = self.plan_to(checker, snapshot.position, c.position, c.yaw, c.frontier_id, lead=lead,
                                snapshot=snapshot)
            if not path:
                last = path
                continue
            score = float(c.gain / self._time_cost(snapshot, path.length, c.yaw))
            if score > best_score:
                best, best_score, best_c = path, score, c
        if best is None:
            return PlanFailure(f"no reachable frontier: {tried} best candidate viewpoints tried"
                               + (f", last: {last.reason}" if last is not None else "") + self._skipped_note())
        self._target_centroid = best_c.centroid
        return Path(best.waypoints, best.yaws, best.frontier_id,
                    info={**best.info, "score": best_score, "gain": best_c.gain})


class NearestPlanner(FrontierPlanner):
    """Yamauchi's classic frontier exploration: the nearest frontier first."""

    name = "nearest"

    def score(self, snapshot, cands):
        return -np.linalg.norm(cands.position - snapshot.position, axis=1)


class RandomWalkPlanner(FrontierPlanner):
    """A seeded random walk: straight hops in random directions through valid space (the floor)."""

    name = "random"

    def __init__(self, config: PolicyConfig | None = None):
        super().__init__(config)
        self.rng = np.random.default_rng(self.config.seed)

    def plan(self, snapshot: PlannerSnapshot) -> PlanResult:
        checker = self.bind(snapshot)
        self._check_reached(snapshot)
        if self._still_good(snapshot, checker):
            return self.current
        self.current = None
        p = snapshot.position
        lo, hi = self.config.random_step
        for _ in range(50):
            d = self.rng.normal(size=3)
            d[2] *= 0.3  # mostly horizontal, as the camera looks that way
            d /= np.linalg.norm(d)
            q = p + self.rng.uniform(lo, hi) * d
            if checker.is_state_valid(q) and checker.is_motion_valid(p, q):
                yaw = float(np.arctan2(d[1], d[0]))
                self.current = Path(np.vstack([p, q]), [yaw, yaw], info={"method": "random"})
                return self.current
        return PlanFailure("random walk: no valid step in 50 draws")


_REGISTRY: dict[str, Callable[[object], Planner]] = {}


def register_planner(name: str, factory: Callable[[object], Planner], overwrite: bool = False) -> None:
    """Make ``make_planner(name, config)`` call ``factory(config)``.

    Parameters
    ----------
    name : str
        Policy name, as given to ``geoexplore explore --policy``.
    factory : callable
        ``factory(config) -> Planner``; ``config`` is whatever the caller passes (None by default).
    overwrite : bool
        Replace an existing registration instead of raising.
    """
    if not isinstance(name, str) or not name:
        raise PlanningError(f"planner name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise PlanningError(f"planner factory for {name!r} is not callable")
    if name in _REGISTRY and not overwrite:
        raise PlanningError(f"planner {name!r} is already registered (pass overwrite=True to replace it)")
    _REGISTRY[name] = factory


def available_planners() -> list[str]:
    """Names accepted by :func:`make_planner`, sorted."""
    return sorted(_REGISTRY)


def make_planner(name: str, config=None) -> Planner:
    """A new planner instance by policy name (``gain``, ``nearest``, ``random`` or a registered one)."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise PlanningError(f"unknown planner {name!r}; available: {', '.join(available_planners())}") from None
    planner = factory(config)
    if not isinstance(planner, Planner):
        raise PlanningError(f"planner factory {name!r} returned {type(planner).__name__}, which has no plan()/name")
    return planner


register_planner("gain", lambda config: GainPlanner(config))
register_planner("nearest", lambda config: NearestPlanner(config))
register_planner("random", lambda config: RandomWalkPlanner(config))
