"""A kinematic AR.Drone: flight states, first-order velocity response, bumper.

The model stands in for tum_simulator's AR.Drone in Gazebo. Input is the
thesis' Twist on /cmd_vel (:class:`~geoexplore.messages.VelocityCommand`, body
frame); outputs are navdata (body-frame velocities in mm/s, altitude, yaw,
state) and the true pose, both stamped by the simulated clock.

Dynamics (per sub-step of length h, world frame):

* target velocity ``v* = R_z(yaw) · clip(v_cmd)`` (speed limited to ``max_speed``),
* first-order response ``v' = (v* − v) / tau``, integrated exactly over h:
  ``Δv = (v* − v)(1 − exp(−h / tau))``, then limited to ``max_accel · h``,
* position by the trapezoid rule ``p += (v + Δv / 2) h`` (exact for the constant
  acceleration ``Δv / h``), heading likewise with the yaw-rate response.

Attitude is level (roll = pitch = 0): a kinematic model does not tilt to accelerate.
"""

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry.checks import as_matrix
from geoexplore.messages import DroneState, Navdata, PoseStamped, VelocityCommand
from geoexplore.sim.collision import BodyShape, Bumper, CollisionWorld, level_pose

log = logging.getLogger(__name__)

_FLIGHT = (DroneState.HOVERING, DroneState.FLYING)


@dataclass(frozen=True)
class DroneConfig:
    """Kinematic limits and manoeuvre settings of the simulated drone.

    Attributes
    ----------
    tau_s : float
        Time constant of the first-order velocity response, s.
    yaw_tau_s : float
        Time constant of the yaw-rate response, s.
    max_speed : float
        Limit on the commanded linear speed (norm), m/s.
    max_vertical_speed : float
        Limit on the commanded vertical speed, m/s.
    max_accel : float
        Limit on the linear acceleration (norm), m/s².
    max_yaw_rate : float
        Limit on the commanded yaw rate, rad/s.
    takeoff_altitude : float
        Height of the body's underside above the surface below after take-off, m.
    takeoff_speed, landing_speed : float
        Vertical speeds of the automatic manoeuvres, m/s.
    hover_speed : float
        Below this speed, with a zero command, the state is HOVERING rather than FLYING, m/s.
    max_substep_s : float
        Longest dynamics sub-step, s; a longer ``dt`` is split.
    ground_z : float
        Ground height used for altitude when there is no world (or nothing below), m.
    body : BodyShape
        Collision body (default sphere of radius 0.25 m).
    """

    tau_s: float = 0.3
    yaw_tau_s: float = 0.15
    max_speed: float = 1.5
    max_vertical_speed: float = 1.0
    max_accel: float = 4.0
    max_yaw_rate: float = math.radians(100.0)
    takeoff_altitude: float = 0.8
    takeoff_speed: float = 0.7
    landing_speed: float = 0.5
    hover_speed: float = 0.02
    max_substep_s: float = 0.02
    ground_z: float = 0.0
    body: BodyShape = field(default_factory=BodyShape)

    def __post_init__(self):
        for name in ("tau_s", "yaw_tau_s", "max_speed", "max_vertical_speed", "max_accel", "max_yaw_rate",
                     "takeoff_speed", "landing_speed", "max_substep_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SimError(f"DroneConfig.{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.takeoff_altitude) and self.takeoff_altitude > 0):
            raise SimError(f"DroneConfig.takeoff_altitude must be > 0, got {self.takeoff_altitude}")


class Drone:
    """The simulated drone: state machine, kinematics, bumper and simulated clock.

    Parameters
    ----------
    config : DroneConfig
    world : CollisionWorld, optional
        The world to collide with and to measure altitude against; without it the
        drone flies in free space above the plane ``z = config.ground_z``.
    T_world_body : (4, 4) float64, optional
        Initial pose (level; only its heading is kept). Default: identity.
    state : DroneState, optional
        Initial state; default LANDED when the body's underside is within 5 cm of
        the surface below, else HOVERING.
    stamp : float
        Initial simulated time, s.
    """

    def __init__(self, config: DroneConfig = DroneConfig(), world: CollisionWorld | None = None,
                 T_world_body=None, state: DroneState | None = None, stamp: float = 0.0):
        self.config = config
        self.world = world
        self.bumper = Bumper(world, config.body) if world is not None else None
        self._stamp = float(stamp)
        self._p = np.zeros(3)
        self._yaw = 0.0
        self._v = np.zeros(3)
        self._yaw_rate = 0.0
        self._colliding = False
        self._target_z = None
        self.set_pose(np.eye(4) if T_world_body is None else T_world_body, state)

    @classmethod
    def in_world(cls, world, config: DroneConfig = DroneConfig(), state: DroneState | None = None,
                 collision: CollisionWorld | None = None) -> "Drone":
        """A drone at ``world.start_pose`` colliding with ``world`` (its mesh without the sky)."""
        from geoexplore.sim.collision import collision_world_for

        cw = collision if collision is not None else collision_world_for(world)
        return cls(config, cw, world.start_pose, state)

    # -- state ------------------------------------------------------------
    def set_pose(self, T_world_body, state: DroneState | None = None) -> None:
        """Teleport to a level pose at rest (velocities zeroed); checks contact there."""
        T = as_matrix(T_world_body, (4, 4), "T_world_body")
        self._p = T[:3, 3].copy()
        self._yaw = math.atan2(T[1, 0], T[0, 0])
        self._v = np.zeros(3)
        self._yaw_rate = 0.0
        self._target_z = None
        if state is None:
            state = DroneState.LANDED if self.altitude() < 0.05 else DroneState.HOVERING
        self._state = state
        self._colliding = self.bumper is not None and self.bumper.contact(self.T_world_body)
        if self._colliding:
            log.warning("drone placed in contact with the world at %s", np.round(self._p, 3).tolist())

    @property
    def state(self) -> DroneState:
        return self._state

    @property
    def stamp(self) -> float:
        """Simulated clock, s."""
        return self._stamp

    @property
    def colliding(self) -> bool:
        """True when the last step ended in contact (the bumper's /colliding)."""
        return self._colliding

    @property
    def position(self) -> np.ndarray:
        """(3,) float64 body origin in the world, m."""
        return self._p.copy()

    @property
    def yaw(self) -> float:
        """Heading about world z, rad, in [−π, π)."""
        return (self._yaw + math.pi) % (2 * math.pi) - math.pi

    @property
    def velocity_world(self) -> np.ndarray:
        """(3,) float64 velocity in the world frame, m/s."""
        return self._v.copy()

    @property
    def velocity_body(self) -> np.ndarray:
        """(3,) float64 velocity in the body frame, m/s."""
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        vx, vy, vz = self._v
        return np.array([c * vx + s * vy, -s * vx + c * vy, vz])

    @property
    def T_world_body(self) -> np.ndarray:
        """(4, 4) float64 true level pose."""
        return level_pose(self._p, self._yaw)

    def pose(self) -> PoseStamped:
        """The true pose, stamped (Gazebo's model_states had no stamps)."""
        return PoseStamped(self._stamp, self.T_world_body)

    def _ground_below(self, p) -> float:
        if self.world is not None:
            h = self.world.height_above(p)
            if math.isfinite(h):
                return float(p[2] - h)
        return self.config.ground_z

    def altitude(self) -> float:
        """Height of the body's underside above the surface below, m (the ultrasound altimeter)."""
        return float(self._p[2] - self._ground_below(self._p) - self.config.body.radius)

    def navdata(self) -> Navdata:
        """/ardrone/navdata: body-frame velocity in mm/s, altitude, yaw and state, stamped."""
        vb = self.velocity_body * 1000.0
        return Navdata(self._stamp, float(vb[0]), float(vb[1]), float(vb[2]), self.altitude(), self.yaw, self._state)

    # -- manoeuvres -------------------------------------------------------
    def takeoff(self) -> None:
        """Start the automatic take-off (only from LANDED; ignored otherwise, like the AR.Drone)."""
        if self._state is not DroneState.LANDED:
            log.debug("takeoff ignored in state %s", self._state.value)
            return
        ground = self._ground_below(self._p)
        self._target_z = ground + self.config.body.radius + self.config.takeoff_altitude
        self._state = DroneState.TAKING_OFF

    def land(self) -> None:
        """Start the automatic landing (from any airborne state)."""
        if self._state in (DroneState.LANDED, DroneState.LANDING):
            return
        self._target_z = None
        self._state = DroneState.LANDING

    # -- dynamics ---------------------------------------------------------
    def _targets(self, cmd: VelocityCommand):
        """World-frame target velocity and target yaw rate for the current state."""
        cfg = self.config
        st = self._state
        if st in _FLIGHT:
            vx, vy, vz = float(cmd.vx), float(cmd.vy), float(cmd.vz)
            if not all(math.isfinite(v) for v in (vx, vy, vz, cmd.yaw_rate)):
                raise SimError(f"velocity command has non-finite values: {cmd}")
            vz = max(-cfg.max_vertical_speed, min(cfg.max_vertical_speed, vz))
            n = math.sqrt(vx * vx + vy * vy + vz * vz)
            if n > cfg.max_speed:
                k = cfg.max_speed / n
                vx, vy, vz = vx * k, vy * k, vz * k
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            r = max(-cfg.max_yaw_rate, min(cfg.max_yaw_rate, float(cmd.yaw_rate)))
            return np.array([c * vx - s * vy, s * vx + c * vy, vz]), r
        if st is DroneState.TAKING_OFF:
            # proportional approach to the take-off height, capped at the take-off speed; the gain
            # 1/(4 tau) makes height error + first-order lag critically damped (e'' + e'/tau + e/(4 tau^2) = 0)
            vz = min(cfg.takeoff_speed, max(-cfg.takeoff_speed, (self._target_z - self._p[2]) / (4.0 * cfg.tau_s)))
            return np.array([0.0, 0.0, vz]), 0.0
        if st is DroneState.LANDING:
            return np.array([0.0, 0.0, -cfg.landing_speed]), 0.0
        return None, 0.0  # LANDED

    def step(self, cmd: VelocityCommand, dt: float) -> bool:
        """Advance the simulated clock by ``dt`` seconds under command ``cmd``.

        Commands are ignored while landed, taking off or landing. On contact the
        drone stops at its last free pose with zero velocity.

        Returns
        -------
        bool
            ``colliding`` after the step.
        """
        dt = float(dt)
        if not (math.isfinite(dt) and dt >= 0):
            raise SimError(f"dt must be finite and >= 0, got {dt}")
        cfg = self.config
        n = max(1, math.ceil(dt / cfg.max_substep_s - 1e-9))
        h = dt / n
        hit_any = False
        for _ in range(n):
            hit_any |= self._substep(cmd, h, cfg)
        self._stamp += dt
        # a drone left in contact (e.g. placed inside a solid) keeps reporting it
        self._colliding = hit_any or (self._colliding and self.bumper is not None
                                      and self.bumper.contact(self.T_world_body))
        return self._colliding

    def _substep(self, cmd, h, cfg) -> bool:
        v_target, r_target = self._targets(cmd)
        if v_target is None or h == 0.0:
            return False
        # plain floats: this runs >10k times per second and numpy's per-call cost dominates 3-vectors
        k = 1.0 - math.exp(-h / cfg.tau_s)
        vx, vy, vz = float(self._v[0]), float(self._v[1]), float(self._v[2])
        dvx, dvy, dvz = (float(v_target[0]) - vx) * k, (float(v_target[1]) - vy) * k, (float(v_target[2]) - vz) * k
        ndv = math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz)
        if ndv > cfg.max_accel * h:
            c = cfg.max_accel * h / ndv
            dvx, dvy, dvz = dvx * c, dvy * c, dvz * c
        dr = (r_target - self._yaw_rate) * (1.0 - math.exp(-h / cfg.yaw_tau_s))
        p0 = self._p
        p1 = np.array([p0[0] + (vx + 0.5 * dvx) * h, p0[1] + (vy + 0.5 * dvy) * h, p0[2] + (vz + 0.5 * dvz) * h])
        yaw1 = self._yaw + (self._yaw_rate + 0.5 * dr) * h
        self._v = np.array([vx + dvx, vy + dvy, vz + dvz])
        self._yaw_rate += dr
        hit = False
        landing = self._state is DroneState.LANDING
        if self.bumper is not None:
            p1, yaw1, hit, _ = self.bumper.sweep_xyz_yaw(self._p, self._yaw, p1, yaw1, start_free=not self._colliding)
        elif landing:
            floor = cfg.ground_z + cfg.body.radius
            if p1[2] <= floor:
                p1 = np.array([p1[0], p1[1], floor])
                hit = True
        self._p = p1
        self._yaw = yaw1
        if landing and hit:
            # touchdown: landing means descending until the body rests on something
            self._state = DroneState.LANDED
            self._v = np.zeros(3)
            self._yaw_rate = 0.0
            return False
        if hit:
            self._v = np.zeros(3)
            self._yaw_rate = 0.0
        st = self._state
        if st is DroneState.TAKING_OFF and (
                hit or (self._target_z - self._p[2] < 0.02 and abs(self._v[2]) < 0.05)):
            self._state = DroneState.HOVERING
        elif st in _FLIGHT:
            moving = (cmd.vx, cmd.vy, cmd.vz, cmd.yaw_rate) != (0.0, 0.0, 0.0, 0.0)
            v = self._v
            speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            self._state = DroneState.FLYING if moving or speed > cfg.hover_speed else DroneState.HOVERING
        return hit
