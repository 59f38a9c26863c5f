"""OMPL RRT* in R^3 within Ω: the only module that imports ompl (2.0, nanobind bindings).

Pitfalls of the nanobind bindings that shape this module:

* every OMPL object is created inside :func:`plan_path` and dropped when it returns; objects at
  module scope make nanobind report leaks at interpreter exit, so even the MotionValidator
  subclass is defined per call;
* ``SimpleSetup.setup()`` runs only after the start and goal are set (it segfaults otherwise);
* states come from ``space.allocState()``;
* determinism: ``ompl.util.RNG.setSeed`` reseeds the generator that seeds every RNG OMPL
  creates afterwards (planner, sampler, simplifier), so calling it right before building
  the problem makes a plan a pure function of (map, start, goal, config, seed). OMPL logs an
  error when the seed is set after the first RNG exists; the seed is still applied, so that
  message is muted. A wall-clock budget breaks this determinism only when it is the limit
  that ends the search (``max_iterations`` is the deterministic one).

Motion checking is ours: a Python ``MotionValidator`` calls
:meth:`CollisionChecker.is_motion_valid`, which tests states 0.1 m apart (one call per
motion instead of one per state). The state validity checking resolution is also set
explicitly to 0.1 m / extent, so OMPL code paths that interpolate on their own (e.g. the path
simplifier's repair) use 0.1 m and not OMPL's default of 1 % of the extent (0.86 m in Ω).
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import PlanningError
from geoexplore.planning.collision import CollisionChecker
from geoexplore.planning.snapshot import Path, PlanFailure

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RRTStarConfig:
    """RRT* budget and tuning.

    Attributes
    ----------
    max_iterations : int
        RRT* iterations at most.
    max_motion_checks : int
        Motion checks at most: the budget that bounds the time (each is one collision query of
        a tree edge) while staying deterministic, unlike a wall-clock budget.
    time_budget_s : float or None
        Optional wall-clock cap on the RRT* search, seconds. None (default) keeps a seeded run
        bit-exact; with a cap the result depends on the machine's speed whenever the cap is
        what ends the search.
    early_exit_factor : float
        Stop as soon as a solution costs at most this factor times the straight-line distance.
    refine_iterations : int
        Iterations spent improving the first solution at most (then stop; a wall between start
        and goal makes the straight-line factor unreachable).
    range_m : float
        Longest tree extension, metres.
    goal_tolerance : float
        A state this close to the goal reaches it, metres.
    goal_bias : float
        Probability of sampling the goal.
    informed : bool
        Informed sampling (Gammell et al.) once a first solution exists.
    simplify : bool
        Shortcut and smooth the solution with OMPL's PathSimplifier (one deterministic pass).
    straight_line_first : bool
        Return the straight segment when it is valid, without running RRT* (it is optimal).
    start_escape_m : float
        When the start lies in an inflated obstacle, step out to the nearest valid state within
        this distance and plan from there (0 = fail instead).
    """

    max_iterations: int = 3000
    max_motion_checks: int = 600
    time_budget_s: float | None = None
    early_exit_factor: float = 1.2
    refine_iterations: int = 50
    range_m: float = 2.5
    goal_tolerance: float = 0.05
    goal_bias: float = 0.1
    informed: bool = True
    simplify: bool = True
    straight_line_first: bool = True
    start_escape_m: float = 0.6

    def __post_init__(self):
        if self.max_iterations < 1 or self.max_motion_checks < 1:
            raise PlanningError(f"max_iterations and max_motion_checks must be >= 1, got {self.max_iterations}, "
                                f"{self.max_motion_checks}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise PlanningError(f"time_budget_s must be > 0 or None, got {self.time_budget_s}")
        if self.refine_iterations < 0:
            raise PlanningError(f"refine_iterations must be >= 0, got {self.refine_iterations}")
        if not self.early_exit_factor >= 1.0:
            raise PlanningError(f"early_exit_factor must be >= 1, got {self.early_exit_factor}")
        if not self.range_m > 0 or not self.goal_tolerance > 0:
            raise PlanningError("range_m and goal_tolerance must be > 0")
        if not 0.0 <= self.goal_bias <= 1.0:
            raise PlanningError(f"goal_bias must be in [0, 1], got {self.goal_bias}")


def travel_yaws(waypoints: np.ndarray, final_yaw: float | None = None) -> np.ndarray:
    """(k,) heading of each segment's horizontal direction; the last one is ``final_yaw`` if given.

    Segments with almost no horizontal extent (climbs) keep the previous heading.
    """
    d = np.diff(waypoints, axis=0)
    yaws = np.zeros(len(waypoints))
    prev = None
    for i, (dx, dy, _) in enumerate(d):
        if np.hypot(dx, dy) > 1e-3:
            prev = float(np.arctan2(dy, dx))
        yaws[i] = prev if prev is not None else (final_yaw if final_yaw is not None else 0.0)
    # leading climbs take the first real heading
    first = next((float(np.arctan2(dy, dx)) for dx, dy, _ in d if np.hypot(dx, dy) > 1e-3), None)
    if first is not None:
        for i in range(len(d)):
            if np.hypot(d[i, 0], d[i, 1]) > 1e-3:
                break
            yaws[i] = first
    yaws[-1] = final_yaw if final_yaw is not None else yaws[-2]
    return yaws


@contextlib.contextmanager
def _ompl_log_level(ou, level):
    prev = ou.getLogLevel()
    ou.setLogLevel(level)
    try:
        yield
    finally:
        ou.setLogLevel(prev)


def reachable_lead(checker: CollisionChecker, start, lead) -> np.ndarray | None:
    """(3,) the point a path planned in flight starts its search from, or None.

    ``lead`` (3,) when the straight motion from ``start`` (3,) to it is valid, else the half-way
    point when that motion is (part of the drift the drone cannot avoid is still better planned
    for), else None. Metres, world frame; ``checker`` must be bound.
    """
    start = np.asarray(start, dtype=np.float64).reshape(3)
    lead = np.asarray(lead, dtype=np.float64).reshape(3)
    if not np.isfinite(lead).all():
        return None
    for q in (lead, 0.5 * (start + lead)):
        if checker.is_motion_valid(start, q):
            return q
    return None


def plan_path(checker: CollisionChecker, start, goal, *, goal_yaw: float | None = None,
              config: RRTStarConfig | None = None, seed: int = 1, frontier_id: int | None = None,
              lead=None) -> Path | PlanFailure:
    """Plan a collision-free path from ``start`` to ``goal`` with OMPL's RRT* (checker must be bound).

    Parameters
    ----------
    checker : CollisionChecker
        Bound to the current map and drone position (:meth:`CollisionChecker.update`).
    start, goal : (3,) float64
        Body centre positions in the world frame, metres.
    goal_yaw : float, optional
        Heading wanted at the goal, radians (default: the last segment's heading).
    config : RRTStarConfig
    seed : int
        Seeds OMPL's RNG (a value > 0); same inputs and seed give the same path.
    frontier_id : int, optional
        Recorded in the returned path.
    lead : (3,) float64, optional
        Where a moving drone will be shortly (see ``PolicyConfig.motion_lead``), metres. When the
        straight motion from ``start`` to it is valid, the path begins with that segment and RRT*
        plans from ``lead``: a drone in flight cannot turn onto a path that starts where it is.
        When that motion is not valid the half-way point is tried; ignored when neither is valid,
        or when ``start`` is in collision.

    Returns
    -------
    Path or PlanFailure
        A path whose every motion passes ``checker.is_motion_valid`` (0.1 m resolution), starting at
        ``start`` and ending within ``goal_tolerance`` of ``goal``; or a falsy failure with the reason.
    """
    cfg = config or RRTStarConfig()
    t0 = time.perf_counter()
    start = np.asarray(start, dtype=np.float64).reshape(3)
    goal = np.asarray(goal, dtype=np.float64).reshape(3)
    if not (np.isfinite(start).all() and np.isfinite(goal).all()):
        return PlanFailure("start or goal is not finite")
    inner = checker.inner
    if not inner.contains(goal[None])[0]:
        return PlanFailure(f"goal {np.round(goal, 3).tolist()} is outside Ω shrunk by the body radius")
    if not checker.is_state_valid(goal):
        return PlanFailure(f"goal {np.round(goal, 3).tolist()} is in collision or unknown space")
    prefix = [start]
    origin = start
    info = {"start_escape": False, "lead": False}
    if not checker.is_state_valid(start):
        esc = checker.nearest_valid(start, cfg.start_escape_m) if cfg.start_escape_m > 0 else None
        if esc is None:
            return PlanFailure(f"start {np.round(start, 3).tolist()} is in collision and no free state is near")
        origin, info["start_escape"] = esc, True
    elif lead is not None:
        q = reachable_lead(checker, start, lead)
        if q is not None:
            origin, info["lead"] = q, True

    def finish(W: np.ndarray, how: str) -> Path:
        W = np.vstack([prefix, W]) if origin is not start else W
        info.update(method=how, plan_time_s=time.perf_counter() - t0)
        return Path(W, travel_yaws(W, goal_yaw), frontier_id=frontier_id, info=info)

    if np.linalg.norm(goal - origin) <= cfg.goal_tolerance:
        return finish(np.vstack([origin, goal]), "trivial")
    if cfg.straight_line_first and checker.is_motion_valid(origin, goal):
        return finish(np.vstack([origin, goal]), "straight")
    W = _rrt_star(checker, origin, goal, cfg, seed)
    if isinstance(W, PlanFailure):
        return W
    return finish(W, "rrt*")


def _rrt_star(checker: CollisionChecker, start: np.ndarray, goal: np.ndarray, cfg: RRTStarConfig,
              seed: int) -> np.ndarray | PlanFailure:
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    if seed <= 0:
        raise PlanningError(f"OMPL seeds must be > 0, got {seed}")

    class _MotionValidator(ob.MotionValidator):
        # one Python call per motion; the checker tests states 0.1 m apart, vectorised
        def __init__(self, si):
            super().__init__(si)

        def checkMotion(self, s1, s2):
            count[2] += 1
            return checker.is_motion_valid((s1[0], s1[1], s1[2]), (s2[0], s2[1], s2[2]))

    count = [0, None, 0]  # iterations, iteration of the first solution, motion checks

    with _ompl_log_level(ou, ou.LOG_NONE):
        ou.RNG.setSeed(int(seed))
    # LOG_ERROR, not LOG_WARN: the simplifier warns that a path "may slightly touch on an invalid
    # region" on the console; every returned path is re-checked at 0.1 m below, so the warning is noise
    with _ompl_log_level(ou, ou.LOG_ERROR):
        space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for i in range(3):
            bounds.setLow(i, float(checker.inner.lo[i]))
            bounds.setHigh(i, float(checker.inner.hi[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(lambda s: checker.is_state_valid((s[0], s[1], s[2])))
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(checker.config.check_resolution / space.getMaximumExtent())
        validator = _MotionValidator(si)
        si.setMotionValidator(validator)
        s_start, s_goal = space.allocState(), space.allocState()
        for i in range(3):
            s_start[i] = float(start[i])
            s_goal[i] = float(goal[i])
        ss.setStartAndGoalStates(s_start, s_goal, cfg.goal_tolerance)
        obj = ob.PathLengthOptimizationObjective(si)
        ss.setOptimizationObjective(obj)
        planner = og.RRTstar(si)
        planner.setRange(cfg.range_m)
        planner.setGoalBias(cfg.goal_bias)
        if cfg.informed:
            planner.setInformedSampling(True)
        ss.setPlanner(planner)
        ss.setup()  # after start and goal: setup() before them segfaults

        target = cfg.early_exit_factor * float(np.linalg.norm(goal - start))
        deadline = None if cfg.time_budget_s is None else time.perf_counter() + cfg.time_budget_s
        def stop() -> bool:
            count[0] += 1
            if count[0] > cfg.max_iterations or count[2] >= cfg.max_motion_checks:
                return True
            if deadline is not None and time.perf_counter() > deadline:
                return True
            cost = planner.bestCost().value()
            if cost == float("inf"):
                return False
            if count[1] is None:
                count[1] = count[0]
            return cost <= target or count[0] - count[1] >= cfg.refine_iterations

        status = ss.solve(ob.PlannerTerminationCondition(stop))
        if not ss.haveExactSolutionPath():
            reason = f"RRT* found no path from {np.round(start, 2).tolist()} to {np.round(goal, 2).tolist()} " \
                     f"({status.asString()}, {planner.numIterations()} iterations, {count[2]} motion checks)"
            return PlanFailure(reason)
        path = ss.getSolutionPath()
        raw = _states(path)
        if cfg.simplify:
            og.PathSimplifier(si).simplify(path, 0.0, True)  # zero time, at least once: one deterministic pass
        W = _states(path)
        log.debug("RRT*: %d iterations, %d -> %d states", planner.numIterations(), len(raw), len(W))
    if not checker.is_path_valid(W):  # the simplifier's repair is only as good as its sampling: verify
        W = raw if checker.is_path_valid(raw) else None
    if W is None:
        return PlanFailure("RRT* returned a path that fails the 0.1 m motion check")
    return W


def _states(path) -> np.ndarray:
    return np.array([[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())], dtype=np.float64)
