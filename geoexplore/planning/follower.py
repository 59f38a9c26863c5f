"""Path follower: a :class:`~geoexplore.planning.snapshot.Path` in, body-frame velocity commands out.

Pure pursuit on the path's arc length (the lookahead point never passes the next vertex, so
corners of the collision-checked path are not cut, and the drone slows into sharp turns), with
three rules that come from monocular SLAM and
the bumper rather than from control theory:

* **Yaw follows travel, and only while travelling.** The camera looks along body x, so the
  follower turns it toward the direction of travel (toward the goal's yaw in the last
  ``yaw_blend_distance``). Monocular SLAM needs translation and loses track on pure rotation,
  so the yaw rate allowed grows with the commanded speed,
  ``|yaw_rate| <= yaw_rate_hover + yaw_per_speed * |v|``, and a large heading error slows the
  drone down but never stops it: it turns while it moves, never in place for long.
* **On ``colliding``** it stops for one step, then backs off along the reverse of its last
  motion for ``backoff_distance`` and asks for a replan.
* **On tracking ``LOST``** it slows to ``lost_speed`` and retraces its recent path backwards,
  facing the way it faced there, so the camera sees again what SLAM last tracked, until
  tracking is back (then it asks for a replan: the pose may have jumped on relocalisation).

Commands are within the limits of :class:`FollowerConfig` (speed, climb rate, yaw rate,
acceleration). Without SLAM (the exploration loop's oracle mode) the SLAM rules are not needed:
:meth:`FollowerConfig.without_slam` takes the drone's own limits (full yaw rate at any speed,
full speed) and turns toward the goal's yaw while flying, in time to face it on arrival.
Linear velocities are expressed in the body frame through the heading only: the drone levels
itself, as the AR.Drone's ``/cmd_vel`` assumes.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import PlanningError
from geoexplore.geometry.checks import as_matrix
from geoexplore.messages import VelocityCommand
from geoexplore.planning.snapshot import Path, TrackingStatus, wrap_angle, yaw_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FollowerConfig:
    """Limits and gains of the path follower (metres, seconds, radians).

    Attributes
    ----------
    v_max : float
        Horizontal speed limit, m/s (the simulator's drone: 1.5).
    vz_max : float
        Climb/descent rate limit, m/s.
    yaw_rate_max : float
        Yaw rate limit, rad/s.
    a_max : float
        Largest change of the commanded linear velocity per second, m/s².
    cruise_speed : float
        Speed along the path, m/s (<= v_max).
    lookahead : float
        Pure-pursuit lookahead along the path, metres (never past the next vertex).
    corner_radius : float
        Within this distance of a vertex the carrot moves on to the next segment, metres.
    goal_tolerance : float
        The path is done when the drone is this close to its last waypoint, metres.
    speed_gain : float
        Speed per metre left near the goal (1/s): the approach slows down linearly.
    yaw_gain : float
        Yaw rate per radian of heading error, 1/s.
    yaw_per_speed : float
        Extra yaw rate allowed per m/s of translation, rad/m.
    yaw_rate_hover : float
        Yaw rate allowed without translation, rad/s (small: SLAM dies on rotation in place).
    yaw_blend_distance : float
        In the last metres of a path the goal's yaw replaces the direction of travel.
    backoff_distance, backoff_speed : float
        How far and how fast to reverse after a collision.
    lost_speed : float
        Speed while retracing with SLAM lost, m/s.
    retrace_max : float
        Retrace at most this far back, metres (then hover and wait).
    history_spacing : float
        Spacing of the remembered positions, metres.
    history_length : int
        Remembered positions (for retracing).
    turn_speed_floor : float
        Speed factor at a heading error of pi (in (0, 1]): the speed is scaled by
        ``max(turn_speed_floor, 0.5 + 0.5 cos(err))``; 1 = never slow down to turn.
    early_goal_yaw : bool
        Turn toward the goal's yaw as soon as the time left on the path (at the commanded speed)
        is no longer than the turn takes at ``yaw_rate_max`` (plus ``yaw_lead_s``), instead of only
        in the last ``yaw_blend_distance``: the drone yaws while it flies and arrives facing the
        goal. Once started, the goal's yaw is kept to the end of the path.
    yaw_lead_s : float
        ``early_goal_yaw``: seconds of margin on the turn (the yaw response's lag), s; ``look_along``:
        how far ahead, in seconds of flight, the heading of the path's look schedule is taken.
    look_along : bool
        Face the headings of the path's ``look`` schedule (when it has one) instead of the direction
        of travel, until the turn to the goal's yaw: the camera sees unexplored space on the way.
        Only without SLAM: monocular SLAM wants the camera along the motion.
    reverse_speed : float or None
        Speed into a vertex where the path turns back (by more than 90°), m/s. None: the usual
        corner speed ``max(0.3, cruise_speed (0.5 + 0.5 cos turn))``. With its velocity lag the
        drone carries about ``speed * tau`` past a vertex, all of it across a reversing path; a
        path planned in flight often reverses at its motion lead (``PolicyConfig.motion_lead``).
        ``without_slam`` sets 0.15 (5 cm with the simulator's 0.3 s lag).
    """

    v_max: float = 1.5
    vz_max: float = 0.7
    yaw_rate_max: float = 1.0
    a_max: float = 2.0
    cruise_speed: float = 1.0
    lookahead: float = 0.6
    corner_radius: float = 0.15
    goal_tolerance: float = 0.15
    speed_gain: float = 1.0
    yaw_gain: float = 1.5
    yaw_per_speed: float = 0.8
    yaw_rate_hover: float = 0.15
    yaw_blend_distance: float = 1.0
    backoff_distance: float = 0.5
    backoff_speed: float = 0.3
    lost_speed: float = 0.3
    retrace_max: float = 5.0
    history_spacing: float = 0.1
    history_length: int = 300
    turn_speed_floor: float = 0.3
    early_goal_yaw: bool = False
    yaw_lead_s: float = 0.5
    look_along: bool = False
    reverse_speed: float | None = None

    @classmethod
    def without_slam(cls, drone=None, **overrides) -> FollowerConfig:
        """The follower for a drone that flies by a true pose (no monocular SLAM to protect).

        The drone's own limits replace the SLAM-protecting ones: yaw rate up to the drone's
        ``max_yaw_rate`` at any speed (also in place), cruise at its ``max_speed``, commands that
        change as fast as its ``max_accel`` (at 1.5 m/s the default 2 m/s² carried the drone
        0.3 m off a new path into the room's pillar), no slowing down to turn, the turn to the
        goal's yaw started in flight (``early_goal_yaw``), and a near stop where the path turns
        back (``reverse_speed`` 0.15 m/s).

        Parameters
        ----------
        drone : DroneConfig, optional
            The simulated drone's limits (default :class:`~geoexplore.sim.drone.DroneConfig`).
        **overrides
            Any other field of :class:`FollowerConfig`.
        """
        if drone is None:
            from geoexplore.sim.drone import DroneConfig

            drone = DroneConfig()
        w, v = float(drone.max_yaw_rate), float(drone.max_speed)
        kw = {"yaw_rate_max": w, "yaw_rate_hover": w, "v_max": v, "cruise_speed": v,
              "vz_max": float(drone.max_vertical_speed),
              "a_max": float(drone.max_accel), "turn_speed_floor": 1.0,
              "early_goal_yaw": True, "reverse_speed": 0.15}
        kw.update(overrides)
        return cls(**kw)

    @property
    def slam_safe(self) -> bool:
        """True when turning is limited by speed as monocular SLAM needs (the default)."""
        return self.yaw_rate_hover < self.yaw_rate_max

    def __post_init__(self):
        for name in ("v_max", "vz_max", "yaw_rate_max", "a_max", "cruise_speed", "lookahead", "goal_tolerance",
                     "speed_gain", "yaw_gain", "backoff_speed", "lost_speed", "history_spacing"):
            if not getattr(self, name) > 0:
                raise PlanningError(f"FollowerConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.cruise_speed > self.v_max:
            raise PlanningError(f"cruise_speed {self.cruise_speed} exceeds v_max {self.v_max}")
        if self.history_length < 2:
            raise PlanningError(f"history_length must be >= 2, got {self.history_length}")
        if not 0.0 < self.turn_speed_floor <= 1.0:
            raise PlanningError(f"turn_speed_floor must be in (0, 1], got {self.turn_speed_floor}")
        if not (self.yaw_rate_hover >= 0 and self.yaw_per_speed >= 0 and self.yaw_lead_s >= 0):
            raise PlanningError("yaw_rate_hover, yaw_per_speed and yaw_lead_s must be >= 0")
        if self.reverse_speed is not None and not self.reverse_speed > 0:
            raise PlanningError(f"FollowerConfig.reverse_speed must be > 0 or None, got {self.reverse_speed}")


class FollowerMode(enum.Enum):
    IDLE = "idle"
    FOLLOW = "follow"
    BACKOFF = "backoff"
    RETRACE = "retrace"


class PathFollower:
    """Turns a path into :class:`~geoexplore.messages.VelocityCommand` s, one per control step.

    Parameters
    ----------
    config : FollowerConfig
    """

    def __init__(self, config: FollowerConfig | None = None):
        self.config = config or FollowerConfig()
        self.mode = FollowerMode.IDLE
        self.path: Path | None = None
        self.needs_replan = False  # set after a back-off, a retrace, or reaching the goal
        self._s = 0.0  # arc length reached along the path
        self._cum = np.zeros(1)
        self._history: deque = deque(maxlen=self.config.history_length)  # (x, y, z, yaw) while tracking
        self._last_cmd_world = np.zeros(3)
        self._last_stamp: float | None = None
        self._backoff_from = None
        self._backoff_dir = None
        self._retrace: list | None = None
        self._retraced = 0.0
        self._was_colliding = False
        self._goal_yaw_on = False  # early_goal_yaw: the turn to the goal's yaw has started on this path

    # ----------------------------------------------------------------- path
    def set_path(self, path: Path) -> None:
        """Follow ``path`` from its start (replaces the current one)."""
        if not isinstance(path, Path):
            raise PlanningError(f"set_path needs a Path, got {type(path).__name__}")
        self.path = path
        seg = np.linalg.norm(np.diff(path.waypoints, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._s = 0.0
        self._goal_yaw_on = False
        self.needs_replan = False
        if self.mode in (FollowerMode.IDLE, FollowerMode.FOLLOW):
            self.mode = FollowerMode.FOLLOW

    def prime(self, stamp: float, commanded_velocity) -> None:
        """Continue from a command already given at ``stamp``: the next command's acceleration
        limit starts from ``commanded_velocity`` (3,), m/s, in the frame of the poses (see
        :func:`rollout`)."""
        u = np.asarray(commanded_velocity, dtype=np.float64).reshape(3)
        if not np.isfinite(u).all() or not math.isfinite(stamp):
            raise PlanningError(f"prime needs a finite stamp and velocity, got {stamp}, {u.tolist()}")
        self._last_stamp, self._last_cmd_world = float(stamp), u.copy()

    def clear(self) -> None:
        """Drop the path and hover."""
        self.path = None
        if self.mode == FollowerMode.FOLLOW:
            self.mode = FollowerMode.IDLE

    @property
    def done(self) -> bool:
        """True when there is no path to follow (reached, dropped or never set)."""
        return self.path is None

    @property
    def remaining(self) -> float:
        """Arc length left on the current path, metres (0 without a path)."""
        return 0.0 if self.path is None else float(self._cum[-1] - self._s)

    # ----------------------------------------------------------------- control
    def command(self, stamp: float, T_world_body, colliding: bool = False,
                tracking: TrackingStatus = TrackingStatus.OK) -> VelocityCommand:
        """The velocity command for this step.

        Parameters
        ----------
        stamp : float
            Seconds (simulated clock); successive calls must not go back in time.
        T_world_body : (4, 4) float64
            The drone's current pose estimate.
        colliding : bool
            The bumper.
        tracking : TrackingStatus
            SLAM state; ``LOST`` triggers the retrace.
        """
        T = as_matrix(T_world_body, (4, 4), "T_world_body")
        p, yaw = T[:3, 3].copy(), yaw_of(T)
        dt = None if self._last_stamp is None else float(stamp) - self._last_stamp
        if dt is not None and dt < 0:
            raise PlanningError(f"stamp went back in time: {stamp} after {self._last_stamp}")
        self._last_stamp = float(stamp)
        lost = TrackingStatus(tracking) == TrackingStatus.LOST

        if colliding and not self._was_colliding:
            self._was_colliding = True
            self._start_backoff(p, yaw)
            return self._emit(np.zeros(3), 0.0, yaw, dt=None)  # stop now, reverse from the next step
        self._was_colliding = bool(colliding)

        if self.mode == FollowerMode.BACKOFF:
            v = self._backoff(p, colliding)
            return self._emit(v, 0.0, yaw, dt)
        if lost:
            if self.mode != FollowerMode.RETRACE:
                self._start_retrace(p)
            v, w = self._retrace_step(p, yaw)
            return self._emit(v, w, yaw, dt)
        if self.mode == FollowerMode.RETRACE:  # tracking is back
            log.debug("tracking recovered after retracing %.2f m", self._retraced)
            self.mode, self._retrace = FollowerMode.IDLE, None
            self.path, self.needs_replan = None, True

        self._remember(p, yaw)
        if self.mode != FollowerMode.FOLLOW or self.path is None:
            return self._emit(np.zeros(3), 0.0, yaw, dt)
        v, w = self._pursue(p, yaw)
        return self._emit(v, w, yaw, dt)

    def _remember(self, p, yaw):
        h = self._history
        if not h or np.linalg.norm(p - np.asarray(h[-1][:3])) >= self.config.history_spacing:
            h.append((float(p[0]), float(p[1]), float(p[2]), float(yaw)))

    def _pursue(self, p: np.ndarray, yaw: float):
        cfg, W, cum = self.config, self.path.waypoints, self._cum
        # advance the arc-length parameter to the projection of p (monotone: never go back)
        i0 = int(np.searchsorted(cum, self._s, side="right") - 1)
        best_s, best_d = self._s, np.inf
        for i in range(max(0, i0), len(W) - 1):
            a, b = W[i], W[i + 1]
            L = cum[i + 1] - cum[i]
            t = 0.0 if L < 1e-9 else float(np.clip((p - a) @ (b - a) / (L * L), 0.0, 1.0))
            d = float(np.linalg.norm(a + t * (b - a) - p))
            if d < best_d - 1e-9:
                best_d, best_s = d, cum[i] + t * L
            if cum[i] > self._s + 2.0 * cfg.lookahead + best_d:
                break
        self._s = max(self._s, best_s)
        goal = W[-1]
        left = float(cum[-1] - self._s)
        to_goal = goal - p
        if np.linalg.norm(to_goal) <= cfg.goal_tolerance:
            self.path, self.mode, self.needs_replan = None, FollowerMode.IDLE, True
            return np.zeros(3), 0.0
        # the carrot never passes the next vertex: cutting a corner of a collision-checked path can
        # touch the obstacle the corner goes around; near the vertex it moves on to the next segment
        iv = int(np.searchsorted(cum, self._s + 1e-9, side="right"))
        while iv < len(W) - 1 and np.linalg.norm(W[iv] - p) < cfg.corner_radius:
            self._s = max(self._s, float(cum[iv]))
            iv += 1
        iv = min(iv, len(W) - 1)
        target = self._point_at(min(self._s + cfg.lookahead, cum[iv]))
        d = target - p
        dist = float(np.linalg.norm(d))
        direction = d / dist if dist > 1e-9 else to_goal / np.linalg.norm(to_goal)
        speed = min(cfg.cruise_speed, cfg.speed_gain * (left + np.linalg.norm(to_goal)) * 0.5 + 0.05)
        if iv < len(W) - 1:  # slow into a sharp turn, so the first-order drone does not swing wide
            a, b = W[iv] - W[iv - 1], W[iv + 1] - W[iv]
            cos_turn = float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
            if np.linalg.norm(W[iv] - p) < 2.0 * cfg.lookahead:
                if cos_turn < 0 and cfg.reverse_speed is not None:
                    speed = min(speed, cfg.reverse_speed)
                else:
                    speed = min(speed, max(0.3, cfg.cruise_speed * (0.5 + 0.5 * cos_turn)))
        # desired heading: along travel, the goal's yaw near the end
        goal_yaw = float(self.path.yaws[-1])
        if cfg.early_goal_yaw and not self._goal_yaw_on:
            # start the turn when the flight left is no longer than the turn (the drone yaws as it flies)
            turn_s = abs(float(wrap_angle(goal_yaw - yaw))) / cfg.yaw_rate_max + cfg.yaw_lead_s
            self._goal_yaw_on = left <= speed * turn_s
        look = self.path.look if cfg.look_along else None
        if left <= cfg.yaw_blend_distance or self._goal_yaw_on:
            yaw_des = goal_yaw
        elif look is not None and len(look[0]) and self._s + speed * cfg.yaw_lead_s <= look[0][-1]:
            # the heading of the next station of the look schedule (taken a little ahead: the yaw lags)
            yaw_des = float(look[1][int(np.searchsorted(look[0], self._s + speed * cfg.yaw_lead_s))])
        elif np.hypot(direction[0], direction[1]) > 0.3:
            yaw_des = float(np.arctan2(direction[1], direction[0]))
        else:
            yaw_des = yaw  # climbing almost vertically: keep heading
        err = float(wrap_angle(yaw_des - yaw))
        speed *= max(cfg.turn_speed_floor, 0.5 + 0.5 * np.cos(err))  # slow down to turn, never stop to turn
        v = speed * direction
        w = cfg.yaw_gain * err
        return v, w

    def _point_at(self, s: float) -> np.ndarray:
        W, cum = self.path.waypoints, self._cum
        i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(W) - 2))
        L = cum[i + 1] - cum[i]
        t = 0.0 if L < 1e-9 else (s - cum[i]) / L
        return W[i] + np.clip(t, 0.0, 1.0) * (W[i + 1] - W[i])

    def _start_backoff(self, p, yaw):
        cfg = self.config
        back = None
        for q in reversed(self._history):  # reverse along the last motion: toward where we came from
            d = np.asarray(q[:3]) - p
            if np.linalg.norm(d) >= 0.2:
                back = d / np.linalg.norm(d)
                break
        if back is None:
            back = -np.array([np.cos(yaw), np.sin(yaw), 0.0])  # no history: reverse along body x
        self._backoff_from, self._backoff_dir = p.copy(), back
        self.mode, self.path, self.needs_replan = FollowerMode.BACKOFF, None, False
        log.debug("collision at %s: backing off %.2f m", np.round(p, 2), cfg.backoff_distance)

    def _backoff(self, p, colliding: bool) -> np.ndarray:
        cfg = self.config
        if np.linalg.norm(p - self._backoff_from) >= cfg.backoff_distance and not colliding:
            self.mode, self.needs_replan = FollowerMode.IDLE, True
            return np.zeros(3)
        return cfg.backoff_speed * self._backoff_dir

    def _start_retrace(self, p):
        self._retrace = list(self._history)
        self._retraced = 0.0
        self._retrace_from = p.copy()
        self.mode, self.path, self.needs_replan = FollowerMode.RETRACE, None, False

    def _retrace_step(self, p, yaw):
        cfg = self.config
        pts = self._retrace
        while pts and np.linalg.norm(np.asarray(pts[-1][:3]) - p) < max(cfg.history_spacing, 0.05):
            pts.pop()
        self._retraced = max(self._retraced, float(np.linalg.norm(p - self._retrace_from)))
        if not pts or self._retraced >= cfg.retrace_max:
            return np.zeros(3), 0.0  # nothing left to retrace: hover and wait for relocalisation
        q = np.asarray(pts[-1])
        d = q[:3] - p
        v = cfg.lost_speed * d / max(np.linalg.norm(d), 1e-9)
        w = cfg.yaw_gain * float(wrap_angle(q[3] - yaw))  # face where the camera faced then
        return v, w

    def _emit(self, v_world: np.ndarray, yaw_rate: float, yaw: float, dt) -> VelocityCommand:
        cfg = self.config
        v = np.array(v_world, dtype=np.float64)
        if dt is not None and dt > 0:  # acceleration limit on the commanded velocity
            dv = v - self._last_cmd_world
            n = np.linalg.norm(dv)
            if n > cfg.a_max * dt:
                v = self._last_cmd_world + dv * (cfg.a_max * dt / n)
        h = np.hypot(v[0], v[1])
        if h > cfg.v_max:
            v[:2] *= cfg.v_max / h
        v[2] = float(np.clip(v[2], -cfg.vz_max, cfg.vz_max))
        self._last_cmd_world = v
        speed = float(np.linalg.norm(v))
        w_lim = min(cfg.yaw_rate_max, cfg.yaw_rate_hover + cfg.yaw_per_speed * speed)
        w = float(np.clip(yaw_rate, -w_lim, w_lim))
        c, s = np.cos(yaw), np.sin(yaw)
        # world -> body through the heading (the drone levels itself)
        return VelocityCommand(vx=float(c * v[0] + s * v[1]), vy=float(-s * v[0] + c * v[1]), vz=float(v[2]),
                               yaw_rate=w)


@dataclass(frozen=True)
class DroneResponse:
    """How a drone answers a velocity command, as :func:`rollout` models it.

    Attributes
    ----------
    lag_s : float
        First-order lag of the velocity behind its command, seconds (the simulator's AR.Drone 0.3).
    max_accel : float
        Largest acceleration, m/s² (the simulator's 4.0).
    """

    lag_s: float = 0.3
    max_accel: float = 4.0

    def __post_init__(self):
        for name in ("lag_s", "max_accel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise PlanningError(f"DroneResponse.{name} must be finite and > 0, got {v}")


def rollout(config: FollowerConfig, path: Path, position, velocity, yaw: float, *, commanded=None,
            stamp: float = 0.0, horizon_s: float = 1.5, dt: float = 0.05,
            response: DroneResponse | None = None) -> np.ndarray:
    """Where a drone goes in the next ``horizon_s`` seconds when a new :class:`PathFollower` of
    ``config`` flies it along ``path``.

    The drone starts at ``position`` (3,), metres, with ``velocity`` (3,), m/s, heading ``yaw``
    rad, and the follower continues from the last command ``commanded`` (3,), m/s (default: the
    velocity). Each ``dt`` the follower's command is answered by ``response`` (the simulator's
    drone model without its bumper). A planner uses it to see the corner a drone in flight would
    cut on a new path: the lead puts the path's start where the drone will be, but not its first
    turn where the drone can make it.

    Returns
    -------
    (k, 3) float64
        The positions from ``position`` on, ``dt`` apart; fewer when the path is done sooner.
    """
    r = response or DroneResponse()
    p = np.array(position, dtype=np.float64).reshape(3)
    v = np.array(velocity, dtype=np.float64).reshape(3)
    f = PathFollower(config)
    f.set_path(path)
    f.prime(stamp - dt, v if commanded is None else commanded)
    k = 1.0 - math.exp(-dt / r.lag_s)
    dv_max = r.max_accel * dt
    T = np.eye(4)
    out = [p]
    for i in range(int(round(horizon_s / dt))):
        c, s = math.cos(yaw), math.sin(yaw)
        T[:2, :2] = ((c, -s), (s, c))
        T[:3, 3] = p
        cmd = f.command(stamp + i * dt, T)
        dv = (cmd.linear_world(yaw) - v) * k
        n = float(np.linalg.norm(dv))
        if n > dv_max:
            dv *= dv_max / n
        p = p + (v + 0.5 * dv) * dt
        v = v + dv
        yaw += cmd.yaw_rate * dt  # the yaw's own lag (0.15 s) moves the heading, not the path
        out.append(p)
        if f.done:
            break
    return np.array(out)
