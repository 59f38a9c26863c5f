"""Library use of the exploration loop with a planner of your own.

Run: python examples/explore_box.py [SIM_SECONDS]

The planner below is a user-written class that satisfies the ``Planner`` protocol (a
``name`` and ``plan(snapshot)``): it flies to the best viewpoint of the *largest* frontier
cluster, planning with the shipped collision checker and OMPL RRT*. It is registered under
a name, so ``--policy``-style lookups (``make_planner("largest")``) find it too.
"""

import sys

import numpy as np

from geoexplore.explore import ExploreConfig, run_exploration
from geoexplore.planning.collision import CollisionChecker
from geoexplore.planning.policies import make_planner, register_planner
from geoexplore.planning.rrt_star import RRTStarConfig, plan_path
from geoexplore.planning.snapshot import PlanFailure
from geoexplore.sim import load_world


class LargestFrontier:
    """Go to the biggest frontier cluster; keep the path until its goal is reached or the frontier is gone."""

    name = "largest"

    def __init__(self, seed: int = 1):
        self.seed, self.path, self.checker = seed, None, None

    def plan(self, snap):
        if self.checker is None:
            self.checker = CollisionChecker(snap.omega)
        self.checker.update(snap.map, snap.position, map_version=snap.map_version)
        alive = {f.id for f in snap.frontiers}
        if (self.path is not None and self.path.frontier_id in alive and not snap.colliding
                and np.linalg.norm(self.path.goal - snap.position) > 0.3):
            return self.path  # the same object: keep following
        for f in sorted(snap.frontiers, key=lambda f: -f.size):
            for vp in f.viewpoints[:1]:
                self.seed += 1
                path = plan_path(self.checker, snap.position, vp.position, goal_yaw=vp.yaw, frontier_id=f.id,
                                 config=RRTStarConfig(time_budget_s=None), seed=self.seed)
                if path:
                    self.path = path
                    return path
        self.path = None
        return PlanFailure("no frontier viewpoint reachable")


def main(sim_seconds: float = 40.0) -> None:
    register_planner("largest", lambda config: LargestFrontier(), overwrite=True)
    world = load_world("room")
    config = ExploreConfig(world="room", mode="oracle", max_time_s=sim_seconds, seed=1)
    report = run_exploration(config, planner=make_planner("largest"), world=world)
    d = report.data
    print(f"{d['policy']}: {d['terminated']} after {d['sim_time_s']:.0f} s, coverage {100 * d['coverage']:.1f} %, "
          f"collisions {d['collisions']}, flown {d['path_length_m']:.1f} m, reward {d['reward']:.0f}")
    t90 = d["time_to_coverage_s"]["0.9"]
    print("90 % coverage " + (f"after {t90:.0f} s" if t90 is not None else "not reached"))


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 40.0)
