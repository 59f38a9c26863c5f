"""The thesis' reward R(a, s) for an exploration step, and its sum over a run.

Bialas (2020) defines the reward of taking action a in state s as the number n of newly
explored points, minus 15 when SLAM tracking is lost and minus 30 on a collision:

    R(a, s) = n - 15 * [tracking lost] - 30 * [collision]

Losses and collisions are counted as *events* (the step at which they start), so a drone
resting against a wall for ten steps is penalised once, as the thesis' per-action reward is.
"""

from __future__ import annotations

from dataclasses import dataclass

from geoexplore.errors import PlanningError


@dataclass(frozen=True)
class RewardConfig:
    """Weights of R(a, s); the defaults are the thesis' values."""

    per_new_point: float = 1.0
    tracking_lost: float = -15.0
    collision: float = -30.0


def step_reward(n_new: int, lost: bool, collided: bool, config: RewardConfig | None = None) -> float:
    """R(a, s) for one action: ``n_new`` newly explored points (or voxels), a loss event, a collision event."""
    cfg = config or RewardConfig()
    if n_new < 0:
        raise PlanningError(f"n_new must be >= 0, got {n_new}")
    return cfg.per_new_point * n_new + (cfg.tracking_lost if lost else 0.0) + (cfg.collision if collided else 0.0)


class RewardTracker:
    """Sums R(a, s) over a run, counting loss and collision events on their rising edges.

    Examples
    --------
    >>> rt = RewardTracker()
    >>> rt.step(n_new=120, tracking_lost=False, colliding=False)
    120.0
    >>> rt.step(n_new=0, tracking_lost=True, colliding=False)
    -15.0
    """

    def __init__(self, config: RewardConfig | None = None):
        self.config = config or RewardConfig()
        self.total = 0.0
        self.steps = 0
        self.explored = 0
        self.lost_events = 0
        self.collision_events = 0
        self._was_lost = False
        self._was_colliding = False

    def step(self, n_new: int, tracking_lost: bool, colliding: bool) -> float:
        """Add one step: ``n_new`` newly explored points and the current lost/colliding flags; returns R."""
        lost_event = bool(tracking_lost) and not self._was_lost
        collision_event = bool(colliding) and not self._was_colliding
        self._was_lost, self._was_colliding = bool(tracking_lost), bool(colliding)
        r = step_reward(int(n_new), lost_event, collision_event, self.config)
        self.total += r
        self.steps += 1
        self.explored += int(n_new)
        self.lost_events += lost_event
        self.collision_events += collision_event
        return r

    def as_dict(self) -> dict:
        return {"reward": self.total, "steps": self.steps, "explored": self.explored,
                "tracking_lost_events": self.lost_events, "collision_events": self.collision_events}
