"""The thesis' reward R(a, s): n new points, -15 on tracking loss, -30 on collision, summed per run."""

import pytest

from geoexplore.errors import PlanningError
from geoexplore.planning.reward import RewardConfig, RewardTracker, step_reward


def test_step_reward_is_the_thesis_formula():
    assert step_reward(120, False, False) == 120.0
    assert step_reward(0, True, False) == -15.0
    assert step_reward(10, False, True) == -20.0
    assert step_reward(5, True, True) == 5 - 15 - 30
    assert step_reward(3, True, False, RewardConfig(per_new_point=0.5, tracking_lost=-1.0)) == 0.5
    with pytest.raises(PlanningError):
        step_reward(-1, False, False)


def test_tracker_counts_events_on_rising_edges():
    rt = RewardTracker()
    flags = [(100, False, False), (0, True, False), (0, True, False), (50, False, False),
             (0, False, True), (0, False, True), (0, False, False), (0, False, True)]
    rewards = [rt.step(n, lost, col) for n, lost, col in flags]
    assert rewards == [100, -15, 0, 50, -30, 0, 0, -30]
    assert rt.total == sum(rewards) == 75
    d = rt.as_dict()
    assert d["tracking_lost_events"] == 1 and d["collision_events"] == 2 and d["explored"] == 150
    assert d["steps"] == len(flags)
