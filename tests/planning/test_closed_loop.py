"""A small closed loop without the simulator: depth scans -> map -> frontiers -> planner -> follower -> kinematics.

Slow (about a minute): it checks that the planning layer explores a box room without touching
it, using mapping's synthetic depth camera and an inline kinematic drone (VelocityCommand
semantics), not geoexplore.sim.
"""

import numpy as np
import pytest

from geoexplore.geometry.cuboid import Cuboid
from geoexplore.geometry.transforms import T_BODY_CAM, make_T, yaw_matrix
from geoexplore.mapping.frontiers import FrontierTracker
from geoexplore.mapping.occupancy import OccupancyMap
from geoexplore.mapping.synthetic import depth_scan, random_room
from geoexplore.messages import VelocityCommand
from geoexplore.planning import FollowerMode, Path, PathFollower, PlannerSnapshot, PolicyConfig, make_planner

pytestmark = pytest.mark.slow


def pose(p, yaw):
    return make_T(yaw_matrix(yaw), p)


def explore(policy, t_end=60.0, size=(8.0, 8.0, 4.0), seed=1):
    rng = np.random.default_rng(7)
    room = random_room(rng, size=size, n_boxes=6)
    omega = Cuboid((0, 0, 0), size)
    m, ft = OccupancyMap(0.1, omega), FrontierTracker()
    planner, follower = make_planner(policy, PolicyConfig(seed=seed)), PathFollower()
    g = np.stack(np.meshgrid(*[np.arange(0.05, s, 0.1) for s in size], indexing="ij"), -1).reshape(-1, 3)
    inside = np.zeros(len(g), bool)
    for b in room.boxes:
        inside |= np.all((g >= b[0]) & (g <= b[1]), axis=1)
    free = g[~inside]

    def touches(q):  # the true world: body sphere against the boxes and the room's walls
        if np.any(q < 0.25) or np.any(q > np.asarray(size) - 0.25):
            return True
        return any(np.linalg.norm(np.maximum(np.maximum(b[0] - q, q - b[1]), 0)) < 0.25 for b in room.boxes)

    p = np.array([1.0, 1.0, 1.2])
    while touches(p) or any(np.all(p > b[0] - 0.6) and np.all(p < b[1] + 0.6) for b in room.boxes):
        p = rng.uniform((0.8, 0.8, 1.0), (size[0] - 0.8, size[1] - 0.8, 1.5))
    yaw, t, dt, k = 0.0, 0.0, 0.05, 0
    collisions, colliding, result, coverage = 0, False, None, []
    scan_rng = np.random.default_rng(seed)
    while t < t_end:
        if k % 10 == 0:  # a scan and a planner call every 0.5 s
            T_wc = pose(p, yaw) @ T_BODY_CAM
            m.insert_scan(depth_scan(room, T_wc, 2000, scan_rng), T_wc[:3, 3], max_range=10.0)
            ft.update(m)
            if follower.needs_replan:
                planner.invalidate()
            snap = PlannerSnapshot(t, pose(p, yaw), m.snapshot(), omega, frontiers=ft.frontiers,
                                   map_version=m.scan_count, colliding=colliding)
            result = planner.plan(snap)
            if isinstance(result, Path) and result is not follower.path:
                follower.set_path(result)
            coverage.append((t, float(np.mean(m.state_at(free) == 0))))
            if not result and not snap.frontiers:
                break
        cmd = follower.command(t, pose(p, yaw), colliding=colliding)
        if follower.done and follower.mode == FollowerMode.IDLE and not isinstance(result, Path):
            cmd = VelocityCommand(vx=0.2, yaw_rate=0.3)  # nothing planned: look around while moving
        c, s = np.cos(yaw), np.sin(yaw)
        q = p + dt * np.array([c * cmd.vx - s * cmd.vy, s * cmd.vx + c * cmd.vy, cmd.vz])
        if touches(q):
            collisions += not colliding
            colliding = True
        else:
            p, colliding = q, False
        yaw += dt * cmd.yaw_rate
        t += dt
        k += 1
    return np.array(coverage), collisions


def test_gain_explores_a_room_without_collisions():
    coverage, collisions = explore("gain")
    assert collisions == 0
    assert coverage[-1, 1] >= 0.85, coverage[-1]
