"""Built-in flight patterns (orbit, lawnmower, figure8) and trajectory resampling.

Each pattern is a closed-form curve flown at constant speed, sized to the
largest version that stays inside the world's Ω and keeps ``clearance`` metres
of free space around the drone body (checked with the swept bumper of
:mod:`geoexplore.sim.collision`, fattened by the clearance).
"""

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import Trajectory
from geoexplore.geometry.checks import as_stamps
from geoexplore.sim.collision import BodyShape, Bumper, CollisionWorld, collision_world_for, first_collision

log = logging.getLogger(__name__)

PATTERNS = ("orbit", "lawnmower", "figure8")


@dataclass(frozen=True)
class PatternConfig:
    """How a built-in pattern is flown.

    Attributes
    ----------
    speed : float
        Speed along the path, m/s.
    duration_s : float or None
        Length of the trajectory, s; None flies the pattern once.
    rate_hz : float
        Sample rate of the returned poses, Hz.
    clearance : float
        Free space kept between the body surface and the world, m.
    height : float or None
        Flight height, m; None: the world's start height.
    size : float or None
        Orbit radius / figure-8 half-length / lawnmower half-width, m; None: the largest that fits.
    body : BodyShape
        Drone body used for the clearance check.
    """

    speed: float = 0.6
    duration_s: float | None = None
    rate_hz: float = 200.0
    clearance: float = 0.4
    height: float | None = None
    size: float | None = None
    body: BodyShape = field(default_factory=BodyShape)

    def __post_init__(self):
        for name in ("speed", "rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SimError(f"pattern {name} must be > 0, got {v}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise SimError(f"pattern duration must be > 0, got {self.duration_s}")
        if not (math.isfinite(self.clearance) and self.clearance >= 0):
            raise SimError(f"pattern clearance must be >= 0, got {self.clearance}")


# -- resampling and heading -------------------------------------------------
def resample(traj: Trajectory, stamps) -> Trajectory:
    """Poses at ``stamps``: positions interpolated linearly, rotations by slerp.

    Parameters
    ----------
    traj : Trajectory
        Sorted stamps, at least 2 poses.
    stamps : (m,) float64
        Inside ``[traj.timestamps[0], traj.timestamps[-1]]`` (clipped to it).
    """
    from scipy.spatial.transform import Rotation, Slerp

    t = traj.timestamps
    s = np.clip(as_stamps(stamps, "stamps"), t[0], t[-1])
    if len(t) < 2:
        raise SimError("resample needs a trajectory with at least 2 poses")
    P = traj.positions_xyz
    pos = np.column_stack([np.interp(s, t, P[:, k]) for k in range(3)])
    R = Slerp(t, Rotation.from_matrix(traj.poses_se3[:, :3, :3]))(s).as_matrix()
    out = np.zeros((len(s), 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = pos
    out[:, 3, 3] = 1.0
    return Trajectory(s, out)


def level_poses(positions, yaw) -> np.ndarray:
    """(n, 4, 4) level poses from (n, 3) positions and (n,) headings."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros((len(yaw), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, :3, 3] = positions
    return T


def velocity_yaw(stamps, positions, smooth_s: float = 0.5, min_speed: float = 0.05,
                 max_rate_deg_s: float | None = 45.0) -> np.ndarray:
    """(n,) heading along the horizontal direction of travel, unwrapped, rate-limited and smoothed.

    Where the horizontal speed is below ``min_speed`` (hovering, vertical moves) the
    last heading is held, so the yaw never spins on noise. The heading then follows the
    direction of travel at most ``max_rate_deg_s`` (None: unlimited): a slow, wobbly flight
    such as EuRoC V1_01 turns its velocity direction at up to 340 deg/s, which no pilot flies
    and which leaves a monocular camera rotating almost in place (the real V1_01 flight's
    99th percentile is 67 deg/s). ``smooth_s`` is the standard deviation of a Gaussian
    smoothing of the result, seconds.
    """
    from scipy.ndimage import gaussian_filter1d

    t = np.asarray(stamps, dtype=np.float64)
    P = np.asarray(positions, dtype=np.float64)
    if len(t) < 2:
        return np.zeros(len(t))
    v = np.gradient(P[:, :2], t, axis=0)
    speed = np.linalg.norm(v, axis=1)
    ok = speed >= min_speed
    if not ok.any():
        return np.zeros(len(t))
    yaw = np.arctan2(v[:, 1], v[:, 0])
    idx = np.where(ok, np.arange(len(t)), -1)
    idx = np.maximum.accumulate(idx)  # hold the last good heading ...
    idx[idx < 0] = np.flatnonzero(ok)[0]  # ... and the first one before any motion
    yaw = np.unwrap(yaw[idx])
    if max_rate_deg_s is not None:
        if not (max_rate_deg_s > 0):
            raise SimError(f"max_rate_deg_s must be > 0, got {max_rate_deg_s!r}")
        yaw = _rate_limited(t, yaw, math.radians(max_rate_deg_s))
    dt = float(np.median(np.diff(t)))
    if smooth_s > 0 and dt > 0:
        yaw = gaussian_filter1d(yaw, smooth_s / dt, mode="nearest")
    return yaw


def _rate_limited(t: np.ndarray, target: np.ndarray, max_rate: float) -> np.ndarray:
    """Follow the unwrapped ``target`` (n,) from its first value, turning at most ``max_rate`` rad/s."""
    out = np.empty_like(target)
    out[0] = target[0]
    step = np.diff(t) * max_rate
    for i in range(1, len(target)):  # a recursion: each step depends on the last output
        out[i] = out[i - 1] + min(max(target[i] - out[i - 1], -step[i - 1]), step[i - 1])
    return out


def with_velocity_heading(traj: Trajectory, smooth_s: float = 0.5, max_rate_deg_s: float | None = 45.0) -> Trajectory:
    """The same positions with level attitude and yaw along the direction of travel (see :func:`velocity_yaw`)."""
    yaw = velocity_yaw(traj.timestamps, traj.positions_xyz, smooth_s, max_rate_deg_s=max_rate_deg_s)
    return Trajectory(traj.timestamps, level_poses(traj.positions_xyz, yaw))


# -- curve sampling ---------------------------------------------------------
def _constant_speed(dense, closed: bool, speed: float, duration: float | None, rate: float):
    """Sample a dense polyline (m, 3) at constant speed; returns stamps (n,), positions (n, 3), s (n,)."""
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    S = np.concatenate([[0.0], np.cumsum(seg)])
    L = S[-1]
    if L <= 0:
        raise SimError("pattern has zero length")
    T = L / speed if duration is None else duration
    n = max(2, int(math.floor(T * rate + 1e-9)) + 1)
    t = np.arange(n) / rate
    s = speed * t
    if closed:
        s = np.mod(s, L)
    else:  # fly back and forth along an open path
        s = np.mod(s, 2 * L)
        s = np.where(s > L, 2 * L - s, s)
    pos = np.column_stack([np.interp(s, S, dense[:, k]) for k in range(3)])
    return t, pos, s


def _orbit_curve(center, radius, z, theta0, m=720):
    th = theta0 + np.linspace(0, 2 * np.pi, m + 1)
    return np.column_stack([center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), np.full(m + 1, z)])


def _figure8_curve(center, a, z, m=720):
    th = np.linspace(0, 2 * np.pi, m + 1)
    # a lemniscate of Gerono with a gentle climb and descent for vertical parallax
    return np.column_stack([center[0] + a * np.sin(th), center[1] + 0.5 * a * np.sin(2 * th),
                            z + 0.15 * np.sin(th)])


def _lawnmower_curve(center, half_x, half_y, z, rows):
    """(dense polyline, its corners): the sweep between corners checks each straight leg exactly."""
    ys = np.linspace(center[1] - half_y, center[1] + half_y, rows)
    pts = []
    for i, y in enumerate(ys):
        xs = (center[0] - half_x, center[0] + half_x) if i % 2 == 0 else (center[0] + half_x, center[0] - half_x)
        pts += [(xs[0], y, z), (xs[1], y, z)]
    pts = np.array(pts)
    # densify so constant-speed sampling and the sweep see every leg
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(2, int(np.linalg.norm(b - a) / 0.05))
        out.append(a + (b - a) * np.linspace(0, 1, k + 1)[1:, None])
    return np.vstack([np.atleast_2d(o) for o in out]), pts


# -- the patterns -----------------------------------------------------------
def pattern_trajectory(name: str, world, config: PatternConfig = PatternConfig(),
                       collision: CollisionWorld | None = None) -> Trajectory:
    """A built-in pattern as stamped body poses ``T_world_body`` (stamps from 0 s).

    Parameters
    ----------
    name : str
        ``"orbit"`` (heading towards the orbit centre), ``"lawnmower"`` or
        ``"figure8"`` (heading along the direction of travel).
    world
        A :class:`~geoexplore.sim.world.World` (uses ``.omega``, ``.start_pose``, ``.mesh``).
    config : PatternConfig
    collision : CollisionWorld, optional
        Reused if given (building one for a large mesh takes a moment).

    Raises
    ------
    SimError
        Unknown pattern, or no size of it fits the world's free space.
    """
    if name not in PATTERNS:
        raise SimError(f"unknown pattern {name!r}; choose one of {', '.join(PATTERNS)}")
    cw = collision if collision is not None else collision_world_for(world)
    fat = Bumper(cw, BodyShape(config.body.radius + config.clearance))
    omega = world.omega
    margin = config.body.radius + config.clearance
    inner_lo = omega.lo_array + margin
    inner_hi = omega.hi_array - margin
    if np.any(inner_hi <= inner_lo):
        raise SimError(f"world {world.name!r}: Ω {omega.as_dict()} is too small for clearance {config.clearance} m")
    start = np.asarray(world.start_pose, dtype=np.float64)[:3, 3]
    z = float(np.clip(config.height if config.height is not None else start[2], inner_lo[2], inner_hi[2]))
    heights = [z] + [h for h in np.arange(z + 0.5, inner_hi[2] + 1e-9, 0.5)]
    half = 0.5 * (inner_hi - inner_lo)
    centers = _candidate_centers(omega.center, half)

    def fits(dense, corners=None):
        inside = np.all((dense >= omega.lo_array + config.body.radius) & (dense <= omega.hi_array
                                                                          - config.body.radius), axis=1)
        if not inside.all():
            return False
        # smooth curves: a chord of 1/400 of the loop stays within millimetres of the arc
        sub = dense[:: max(1, len(dense) // 400)] if corners is None else corners
        if corners is None and not np.array_equal(sub[-1], dense[-1]):
            sub = np.vstack([sub, dense[-1:]])
        return first_collision(fat, level_poses(sub, np.zeros(len(sub)))) is None

    if name == "orbit":
        s_max = float(min(half[0], half[1]))
    elif name == "figure8":
        s_max = float(min(half[0], 2 * half[1]))
    else:
        s_max = 1.0  # a fraction of Ω's footprint
    for size, zz in _search_order(_size_ladder(config.size, s_max), heights):
        for c in centers:
            corners = None
            if name == "orbit":
                if np.any(np.abs(c[:2] - omega.center[:2]) + size > half[:2] + 1e-9):
                    continue
                theta0 = math.atan2(start[1] - c[1], start[0] - c[0])
                dense = _orbit_curve(c, size, zz, theta0)
            elif name == "figure8":
                if np.any(np.abs(c[:2] - omega.center[:2]) + (size, 0.5 * size) > half[:2] + 1e-9):
                    continue
                dense = _figure8_curve(c, size, zz)
            else:
                hx, hy = size * half[0], size * half[1]
                if np.any(np.abs(c[:2] - omega.center[:2]) + (hx, hy) > half[:2] + 1e-9):
                    continue
                rows = int(np.clip(math.ceil(2 * hy / 2.0) + 1, 2, 8))
                dense, corners = _lawnmower_curve(c, hx, hy, zz, rows)
            if not fits(dense, corners if name == "lawnmower" else None):
                continue
            closed = name != "lawnmower"
            t, pos, _ = _constant_speed(dense, closed, config.speed, config.duration_s, config.rate_hz)
            if name == "orbit":
                yaw = np.unwrap(np.arctan2(c[1] - pos[:, 1], c[0] - pos[:, 0]))
            else:
                yaw = velocity_yaw(t, pos, smooth_s=0.3 if closed else 0.4)
            log.info("%s: centre %s, size %.2f, height %.2f m", name, np.round(c[:2], 2), size, zz)
            return Trajectory(t, level_poses(pos, yaw))
    raise SimError(f"pattern {name!r} does not fit the free space of world {world.name!r} "
                   f"with clearance {config.clearance} m (try a smaller --clearance or another pattern)")


def _candidate_centers(center, half, n=5):
    """Ω's centre first, then a grid over Ω's middle half ordered by distance from the centre."""
    gx = center[0] + np.linspace(-0.5, 0.5, n) * half[0]
    gy = center[1] + np.linspace(-0.5, 0.5, n) * half[1]
    grid = np.array([(x, y, center[2]) for x in gx for y in gy])
    order = np.argsort(np.linalg.norm(grid[:, :2] - center[:2], axis=1), kind="stable")
    return grid[order]


def _size_ladder(fixed, s_max):
    """Sizes to try, largest first: the fixed size only, or 0.85^k of the maximum down to about 4 %."""
    if fixed is not None:
        return [min(float(fixed), s_max)]
    return [s_max * 0.85 ** k for k in range(20)]


def _search_order(sizes, heights):
    """(size, height) pairs: every size at heights within 1.5 m of the first, then the other heights."""
    near = [h for h in heights if h <= heights[0] + 1.5 + 1e-9]
    far = [h for h in heights if h > heights[0] + 1.5 + 1e-9]
    return [(s, h) for s in sizes for h in near] + [(s, h) for s in sizes for h in far]
