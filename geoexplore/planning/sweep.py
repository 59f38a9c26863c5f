"""The opening sweep of ``gain``: climb to a vantage height while turning, then a full turn there.

Why: the front camera sees 51 degrees vertically, so from the take-off height (0.8 m) the upper half
of a room is in view only near the far walls, and a policy that flies low leaves the space under the
ceiling for last (in the room the top 0.8 m held 12 of the 23 % still unknown at 12 s). A turn at
60 % of Ω's height sees floor to ceiling beyond a few metres in every direction at once.

Measured (docs/benchmarks/explore.md, session 18; oracle mode, room seeds 0-89, 150 s): the median
time to 90 % coverage fell from 14.1 to 12.1 s (mean 14.4 -> 12.9 s; median ratio against
``nearest`` 1.42 -> 1.62), testworld seeds 0-5 were unchanged (mean 337 -> 336 s). Since session 20's
in-flight rules no room run with it has touched an obstacle (seeds 0-149; session 18 had 3 of 90).
It stays off by default because its climb goes into unknown space above the start (Safety, below),
and because in testworld it now costs time: seeds 0-7 had a median t90 of 358 s with it, 328 s without
(session 22).

It is a sequence of velocity commands (the loop then asks the planner every step): yaw at the full
rate, and climb (or descend) toward the vantage height. The sweep ends one full turn (``2 pi / yaw
rate``) after the drone came within ``tolerance`` of that height or its climb was blocked, on a
bumper contact, or after ``2 |climb| / vz_max + 2 pi / yaw rate + 2 s`` in any case.

Safety: the forward camera never sees the column straight above the drone (nor does a take-off,
which climbs the same way). The climb stops below any voxel the map knows as occupied within the
body radius, and Ω's ceiling is kept a body radius away; unknown space above the start is climbed
into, as at take-off. Worlds with overhangs above the start should leave the sweep off
(``PolicyConfig.opening_sweep``; ``ExploreConfig.oracle_opening_sweep``).
"""

import math
from dataclasses import dataclass, field

import numpy as np

from geoexplore.messages import VelocityCommand

#: Look ahead of the climb for known obstacles, metres (1 s at the drone's 1 m/s climb rate).
_CLIMB_LOOKAHEAD = 1.0
#: Proportional gain of the climb toward the vantage height, 1/s (saturates at ``vz_max``): full rate
#: until a third of a metre short, damped enough (0.5) for the drone's 0.3 s velocity lag.
_CLIMB_GAIN = 3.0


@dataclass
class OpeningSweep:
    """State of one opening sweep (one per planner; it runs once).

    Parameters
    ----------
    height_fraction : float
        Vantage height as a fraction of Ω's height, from its floor (0.6).
    vz_max : float
        Climb rate, m/s.
    yaw_rate : float
        Turn rate, rad/s (positive: left).
    body_radius : float
        Clearance kept to known obstacles and to Ω's ceiling and floor, metres.
    tolerance : float
        The climb is done within this of the vantage height, metres.
    """

    height_fraction: float
    vz_max: float
    yaw_rate: float
    body_radius: float
    tolerance: float = 0.1
    # state, set by command(): the first stamp, when the drone reached the vantage height (or its climb
    # was blocked), the vantage height, the latest end, and whether the sweep is over
    t0: float | None = field(default=None, init=False)
    t_level: float | None = field(default=None, init=False)
    target_z: float = field(default=0.0, init=False)
    deadline: float = field(default=0.0, init=False)
    done: bool = field(default=False, init=False)

    def command(self, snapshot) -> VelocityCommand | None:
        """The next command of the sweep, or None once it is over (then the policy plans paths).

        Parameters
        ----------
        snapshot : PlannerSnapshot
            Uses its ``stamp`` (s), ``position`` (m), ``omega``, ``map`` and ``colliding``.
        """
        if self.done:
            return None
        z = float(snapshot.position[2])
        if self.t0 is None:
            lo, hi = float(snapshot.omega.lo[2]), float(snapshot.omega.hi[2])
            want = lo + self.height_fraction * (hi - lo)
            self.target_z = float(np.clip(want, lo + self.body_radius, hi - self.body_radius))
            self.t0 = float(snapshot.stamp)
            self.deadline = self.t0 + 2.0 * abs(self.target_z - z) / self.vz_max + self.turn_s + 2.0
        t = float(snapshot.stamp)
        vz = self._climb_rate(snapshot, z)
        if vz is None and self.t_level is None:
            self.t_level = t
        turned = self.t_level is not None and t - self.t_level >= self.turn_s
        if snapshot.colliding or turned or t >= self.deadline:
            self.done = True
            return None
        return VelocityCommand(vz=vz or 0.0, yaw_rate=self.yaw_rate)

    @property
    def turn_s(self) -> float:
        """Seconds of one full turn."""
        return 2.0 * math.pi / abs(self.yaw_rate)

    def _climb_rate(self, snapshot, z: float) -> float | None:
        """Climb rate toward the vantage height, m/s; None once there or when a known obstacle blocks."""
        err = self.target_z - z
        if abs(err) <= self.tolerance:
            return None
        step = math.copysign(min(abs(err), _CLIMB_LOOKAHEAD), err)
        # the body's path over the next second of climb, every 0.1 m: no known obstacle within its radius
        zs = z + np.linspace(0.0, step, max(2, int(abs(step) / 0.1) + 1))
        probe = np.column_stack([np.full(zs.size, snapshot.position[0]), np.full(zs.size, snapshot.position[1]), zs])
        clear = snapshot.map.distance_to_obstacle(probe, unknown_is_obstacle=False,
                                                  max_distance=self.body_radius + 0.05)
        if np.any(clear <= self.body_radius):
            return None
        return float(np.clip(_CLIMB_GAIN * err, -self.vz_max, self.vz_max))
