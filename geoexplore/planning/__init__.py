"""geoexplore.planning: collision checking (fcl), OMPL RRT*, frontier goal selection, path following, reward.

Names are loaded on first use (``from geoexplore.planning import make_planner``), so importing
the package stays cheap: fcl, numba and OMPL load only with the modules that need them.
"""

from geoexplore._lazy import lazy_exports

_EXPORTS = {
    "PlannerSnapshot": "snapshot", "Path": "snapshot", "PlanFailure": "snapshot", "TrackingStatus": "snapshot",
    "CollisionChecker": "collision", "CollisionConfig": "collision",
    "RRTStarConfig": "rrt_star", "plan_path": "rrt_star",
    "Planner": "policies", "PolicyConfig": "policies", "make_planner": "policies",
    "register_planner": "policies", "available_planners": "policies", "FrontierPlanner": "policies",
    "GainPlanner": "policies", "NearestPlanner": "policies", "RandomWalkPlanner": "policies",
    "PathFollower": "follower", "FollowerConfig": "follower", "FollowerMode": "follower", "DroneResponse": "follower",
    "rollout": "follower",
    "RewardTracker": "reward", "RewardConfig": "reward", "step_reward": "reward",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
