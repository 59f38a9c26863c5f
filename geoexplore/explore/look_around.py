"""What a drone under monocular SLAM does while the planner has no path: sweep the camera as it flies.

The planner fails when every frontier it tries lies beyond space the map does not know: in slam mode
the camera has seen only the wedge ahead, and unknown space near the drone is an obstacle for RRT*.
Turning in place would show the rest, but monocular tracking needs translation, and hovering makes
no keyframes, so the map would never change. :class:`SlamLookAround` therefore turns the camera slowly
while it flies short legs out along the heading and back: the camera turns onto new space and SLAM
gets the translation it needs. An outward leg is checked in the map first against the occupied
voxels (the planner's body), and is not flown where the map holds an obstacle on it: the drone hovers
and turns at the follower's hover rate instead, until the turned heading opens a leg. Unknown space
does not stop a leg: slam mode's sparse map hardly ever knows 0.9 m ahead as free, and legs refused
for it left the drone turning on the spot (room, seed 1: tracking lost, `stuck` at 7.9 %). The way
back is the leg just flown.

The loop used to fly the initialisation's square here, blind and without turning: its legs went
sideways into space the camera had not seen, the camera never turned to the frontiers, and in the
room (slam mode, seeds 9 and 15) the drone touched the ladder after 25–40 s of it.
"""

from __future__ import annotations

import math

import numpy as np

from geoexplore.messages import VelocityCommand


class SlamLookAround:
    """Legs out along the heading and back while turning, each outward leg checked first.

    Parameters
    ----------
    checker : CollisionChecker
        Checks an outward leg against the occupied voxels (bound to the map and the drone's position
        at the leg's start; its ``unknown_is_obstacle`` decides whether unknown space stops a leg too).
    speed : float
        Leg speed, m/s (the initialisation flight's).
    leg_s : float
        Seconds per leg.
    yaw_rate : float
        Turn rate while flying a leg, rad/s (within the follower's rate at ``speed``).
    hover_yaw_rate : float
        Turn rate while no outward leg is clear, rad/s (the follower's rate at hover).
    stop_m : float
        Metres the checked leg reaches past its end: the drone's stopping distance.
    """

    def __init__(self, checker, speed: float, leg_s: float, yaw_rate: float, hover_yaw_rate: float,
                 stop_m: float = 0.3):
        self.checker = checker
        self.speed = float(speed)
        self.leg_s = float(leg_s)
        self.yaw_rate = float(yaw_rate)
        self.hover_yaw_rate = float(hover_yaw_rate)
        self.stop_m = float(stop_m)
        self._leg = None  # (world direction (2,), end stamp, outward?) of the leg being flown
        self.legs_refused = 0

    def reset(self) -> None:
        """Forget the current leg (the planner has a path again)."""
        self._leg = None

    def command(self, t: float, T_world_body: np.ndarray, map_view) -> VelocityCommand:
        """The body-frame command at stamp ``t`` (s) for a drone at ``T_world_body`` (4, 4)."""
        T = np.asarray(T_world_body, dtype=np.float64)
        yaw = math.atan2(T[1, 0], T[0, 0])
        if self._leg is None or t >= self._leg[1] - 1e-9:
            self._leg = self._next_leg(t, T[:3, 3], yaw, map_view)
        d, _, _ = self._leg
        if d is None:
            return VelocityCommand(yaw_rate=self.hover_yaw_rate)
        # the leg is straight in the world, as it was checked: its direction in the turning body frame
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = self.speed * (c * d[0] + s * d[1]), self.speed * (-s * d[0] + c * d[1])
        return VelocityCommand(vx=vx, vy=vy, yaw_rate=self.yaw_rate)

    def _next_leg(self, t, p, yaw, map_view):
        prev = self._leg
        if prev is not None and prev[0] is not None and prev[2]:
            return (-prev[0], t + self.leg_s, False)  # back along the leg just flown
        d = np.array([math.cos(yaw), math.sin(yaw)])
        reach = self.speed * self.leg_s + self.stop_m
        q = p + reach * np.array([d[0], d[1], 0.0])
        self.checker.update(map_view, p)
        if self.checker.is_motion_valid(p, q):
            return (d, t + self.leg_s, True)
        self.legs_refused += 1
        return (None, t + self.leg_s, False)  # turn on the spot for a leg's time, then look again
