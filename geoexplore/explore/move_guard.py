"""A check in the map for the moves slam mode flies without a planned path.

The initialisation's closed square is flown blind: at the start, again after SLAM starts a new map,
and while the planner has no path. Its legs are velocity commands that go sideways into space the
front camera has not seen. In the room (slam mode, seed 9) a leg of it, flown while RRT* found no
path out of the seen wedge, put the drone onto a ladder rail that the planner already held as
landmark voxels 0.25 m from it.

:class:`MoveGuard` tests what is left of the leg (plus a stopping distance) against the voxels the
map holds occupied and the planner's landmark voxels, with a body a little wider than the drone's.
Unknown space does not stop a leg: slam mode's sparse map hardly ever knows the space 0.9 m ahead
as free, and a fallback refused there makes no keyframes and ends the run ``stuck`` (session 23's
camera-turning fallback, room seed 1). A blocked leg is flown the other way, away from the obstacle;
when that is blocked too, the drone holds still. A leg that is not blocked is flown unchanged, so a
run whose square never comes near an obstacle is the same run as without the guard.
"""

from __future__ import annotations

import numpy as np

from geoexplore.messages import VelocityCommand
from geoexplore.planning.collision import CollisionChecker, CollisionConfig
from geoexplore.planning.snapshot import yaw_of


class MoveGuard:
    """Checks a velocity command's remaining leg against the map's obstacles.

    Parameters
    ----------
    omega : Cuboid
        The constraint cuboid Ω; a leg must keep the body inside it.
    radius : float
        Body radius the leg must clear obstacles by, metres.
    stop_m : float
        Metres the checked leg reaches past its end: the drone's stopping distance at the leg's speed.
    """

    def __init__(self, omega, radius: float, stop_m: float = 0.3):
        self.checker = CollisionChecker(omega, CollisionConfig(radius=radius, unknown_is_obstacle=False))
        self.stop_m = float(stop_m)
        self._n_obstacles = 0
        self.reversed_steps = 0  # steps flown the other way
        self.held_steps = 0  # steps held still

    def command(self, cmd: VelocityCommand, T_world_body: np.ndarray, leg_left_s: float, map_view,
                obstacles=None) -> VelocityCommand:
        """``cmd`` when its leg is clear, else the reversed command when that one is, else a hover.

        Parameters
        ----------
        cmd : VelocityCommand
            Body-frame command of the leg (m/s); its yaw rate is kept.
        T_world_body : (4, 4) float64
            The drone's estimated pose, world frame.
        leg_left_s : float
            Seconds the leg still lasts.
        map_view : OccupancyMap or MapSnapshot
        obstacles : sequence of (3,) int voxel keys, or None
            Voxels that stay obstacles whatever the map says (the loop's landmark voxels); the
            sequence only grows, so the rows beyond those already added are the new ones.
        """
        T = np.asarray(T_world_body, dtype=np.float64)
        v = cmd.linear_world(yaw_of(T))
        speed = float(np.linalg.norm(v))
        if speed < 1e-9:
            return cmd
        p = T[:3, 3]
        self.checker.update(map_view, p, map_version=getattr(map_view, "scan_count", None))
        if obstacles is not None and len(obstacles) > self._n_obstacles:
            self.checker.add_obstacles(np.asarray(obstacles[self._n_obstacles:], dtype=np.int64).reshape(-1, 3))
            self._n_obstacles = len(obstacles)
        if not self.checker.is_state_valid(p):
            # already within the radius of an obstacle (or of Ω's side): no leg from here is valid,
            # and holding still would not bring the drone out; fly it as commanded
            return cmd
        reach = v / speed * (speed * max(leg_left_s, 0.0) + self.stop_m)
        if self.checker.is_motion_valid(p, p + reach):
            return cmd
        if self.checker.is_motion_valid(p, p - reach):
            self.reversed_steps += 1
            return VelocityCommand(vx=-cmd.vx, vy=-cmd.vy, vz=-cmd.vz, yaw_rate=cmd.yaw_rate)
        self.held_steps += 1
        return VelocityCommand(yaw_rate=cmd.yaw_rate)
