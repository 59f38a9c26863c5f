"""Fit a foreign trajectory (e.g. a real EuRoC flight) into a world's free space.

The fit is a similarity ``p' = s R_z(psi) p + t`` (scale, heading, shift; no
tilt, so "up" stays up). It searches the largest scale not above
``max_scale`` for which some heading (multiples of 45°) and shift keep every
point of the path inside Ω and at least ``clearance`` metres of free space
from the drone body's surface, then verifies the winner with a swept bumper
along the whole trajectory. Candidate shifts are tried nearest-first to the
preferred placement: centred in Ω horizontally, at the file's own mean height.
"""

import logging
import math
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import Sim3, Trajectory
from geoexplore.sim.collision import (
    DEFAULT_BODY,
    BodyShape,
    Bumper,
    CollisionWorld,
    collision_world_for,
    first_collision,
)
from geoexplore.sim.patterns import level_poses, with_velocity_heading

log = logging.getLogger(__name__)

HEADINGS = ("file", "velocity")
_YAWS_DEG = (0, 90, 180, 270, 45, 135, 225, 315)


@dataclass(frozen=True)
class FitResult:
    """A fitted trajectory and the similarity that placed it.

    Attributes
    ----------
    trajectory : Trajectory
        Body poses ``T_world_body`` in the world (same stamps as the input).
    transform : Sim3
        ``p_world = s R p_file + t`` applied to the positions (R about z only).
    min_clearance : float
        Smallest free distance between the body surface and the world along the checked path, m.
    """

    trajectory: Trajectory
    transform: Sim3
    min_clearance: float

    def as_dict(self) -> dict:
        return {"scale": self.transform.s, "yaw_deg": math.degrees(math.atan2(self.transform.R[1, 0],
                                                                              self.transform.R[0, 0])),
                "translation": [float(v) for v in self.transform.t], "min_clearance_m": self.min_clearance}


def _rz(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _arc_samples(P: np.ndarray, spacing: float, cap: int = 2000) -> np.ndarray:
    """Points along the polyline P (n, 3) every ``spacing`` metres (at most ``cap``, always the ends)."""
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    S = np.concatenate([[0.0], np.cumsum(seg)])
    if S[-1] <= 0:
        return P[:1].copy()
    m = int(min(cap, max(2, math.ceil(S[-1] / spacing) + 1)))
    s = np.linspace(0.0, S[-1], m)
    return np.column_stack([np.interp(s, S, P[:, k]) for k in range(3)])


def apply_heading(traj: Trajectory, heading: str) -> Trajectory:
    """``"file"`` keeps the orientations; ``"velocity"`` makes them level, yaw along travel."""
    if heading not in HEADINGS:
        raise SimError(f"heading must be one of {', '.join(HEADINGS)}, got {heading!r}")
    return traj if heading == "file" else with_velocity_heading(traj)


def fit_trajectory(traj: Trajectory, world, clearance: float = 0.4, heading: str = "file",
                   body: BodyShape = DEFAULT_BODY, max_scale: float = 1.0,
                   collision: CollisionWorld | None = None) -> FitResult:
    """Move, turn and (down)scale ``traj`` into the free space of ``world``.

    Parameters
    ----------
    traj : Trajectory
        Body poses in the file's frame; positions in metres.
    world
        A :class:`~geoexplore.sim.world.World` (``.name``, ``.omega``, ``.mesh``).
    clearance : float
        Free space kept between the body surface and the world, m.
    heading : str
        ``"file"``: orientations turned with the fit; ``"velocity"``: level, yaw along travel.
    body : BodyShape
        The drone body (its radius adds to the clearance).
    max_scale : float
        Largest scale allowed (1 keeps the metric size when it fits).
    collision : CollisionWorld, optional
        Reused if given.

    Raises
    ------
    SimError
        The trajectory cannot be placed collision-free at any tried scale.
    """
    if len(traj) < 2:
        raise SimError(f"trajectory has {len(traj)} poses; fitting needs at least 2")
    if heading not in HEADINGS:
        raise SimError(f"heading must be one of {', '.join(HEADINGS)}, got {heading!r}")
    if not (math.isfinite(clearance) and clearance >= 0):
        raise SimError(f"clearance must be >= 0, got {clearance}")
    cw = collision if collision is not None else collision_world_for(world)
    fat_r = body.half_span + clearance
    fat = Bumper(cw, BodyShape(fat_r))
    spacing = 0.25 * fat_r
    # the path between samples is within spacing/2 of one, so free samples at this radius imply a free sweep
    coarse = Bumper(cw, BodyShape(fat_r + 0.5 * spacing))
    omega = world.omega
    margin = fat_r + 0.01
    avail = omega.size - 2 * margin
    if np.any(avail <= 0):
        raise SimError(f"world {world.name!r}: Ω {omega.as_dict()} is too small for clearance {clearance} m")
    P = traj.positions_xyz
    Q = _arc_samples(P, spacing=spacing)
    # check the samples in a fixed shuffled order: a colliding candidate then fails after few checks
    Q = Q[np.random.default_rng(0).permutation(len(Q))]
    pref_z = float(P[:, 2].mean())

    yaw_info = []
    for deg in _YAWS_DEG:
        Qr = Q @ _rz(deg).T
        Pr = P @ _rz(deg).T  # the box of every pose, not just of the samples
        box = (Pr.min(axis=0), Pr.max(axis=0))
        ext = box[1] - box[0]
        with np.errstate(divide="ignore"):
            s_axis = np.where(ext > 1e-9, avail / np.maximum(ext, 1e-300), np.inf)
        yaw_info.append((deg, Qr, box, min(max_scale, float(s_axis.min()))))
    s_top = max(info[3] for info in yaw_info)
    if not math.isfinite(s_top):
        s_top = max_scale
    scales = [s_top * 0.9 ** k for k in range(16)]
    tried = 0
    for s in scales:
        for deg, Qr, box, s_ok in yaw_info:
            if s > s_ok * (1 + 1e-9):
                continue
            lo = omega.lo_array + margin - s * box[0]
            hi = omega.hi_array - margin - s * box[1]
            for t in _shift_candidates(lo, hi, s, box, omega, pref_z, float(Qr[:, 2].mean())):
                tried += 1
                if not _points_free(coarse, s * Qr + t):
                    continue
                R = _rz(deg)
                out = _place(traj, s, R, t, heading)
                hit = first_collision(fat, out.poses_se3, out.timestamps)
                if hit is not None or not np.all(omega.contains(out.positions_xyz, margin=body.radius)):
                    continue
                sub = out.positions_xyz[:: max(1, len(out) // 300)]
                min_clear = float(cw.clearance(sub).min() - body.half_span)
                log.info("fitted %d poses: scale %.3f, yaw %d deg, shift %s (%d candidates, clearance %.2f m)",
                         len(traj), s, deg, np.round(t, 2).tolist(), tried, min_clear)
                return FitResult(out, Sim3(s, R, t), min_clear)
    raise SimError(f"cannot fit the trajectory ({traj.path_length:.1f} m path) into the free space of world "
                   f"{world.name!r} with clearance {clearance} m (tried scales {scales[0]:.2f} down to "
                   f"{scales[-1]:.2f}, {tried} placements)")


def _shift_candidates(lo, hi, s, box, omega, pref_z, mean_z, n_xy=5, n_z=4):
    """Shifts t with the scaled path's box inside [lo, hi], nearest-first to the preferred one."""
    if np.any(hi < lo - 1e-9):
        return []
    hi = np.maximum(hi, lo)
    c_path = 0.5 * (box[0] + box[1]) * s
    pref = np.array([omega.center[0] - c_path[0], omega.center[1] - c_path[1], pref_z - s * mean_z])
    pref = np.clip(pref, lo, hi)
    axes = [np.unique(np.concatenate([np.linspace(lo[i], hi[i], n), [pref[i]]])) for i, n in
            enumerate((n_xy, n_xy, n_z))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return grid[np.argsort(np.linalg.norm(grid - pref, axis=1), kind="stable")]


def _points_free(fat: Bumper, pts: np.ndarray) -> bool:
    for p in pts:
        if fat._contact_at(p, 0.0):
            return False
    return True


def _place(traj: Trajectory, s: float, R: np.ndarray, t: np.ndarray, heading: str) -> Trajectory:
    pos = s * traj.positions_xyz @ R.T + t
    if heading == "velocity":
        return with_velocity_heading(Trajectory(traj.timestamps, level_poses(pos, np.zeros(len(pos)))))
    T = np.array(traj.poses_se3)
    T[:, :3, :3] = R @ T[:, :3, :3]
    T[:, :3, 3] = pos
    return Trajectory(traj.timestamps, T)
