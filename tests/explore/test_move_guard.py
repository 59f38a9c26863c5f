"""slam mode's unplanned square, checked in the map: a leg into an obstacle is reversed, else held."""

import math

import numpy as np
import pytest

from geoexplore.explore import ExploreConfig, Explorer
from geoexplore.explore.move_guard import MoveGuard
from geoexplore.messages import VelocityCommand
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
from geoexplore.sim.collision import level_pose


@pytest.fixture(scope="module")
def room_map():
    """The test room with its wall at x = 3.85-4.15 (y < 6), scanned from both sides."""
    return scanned_map(room_boxes(), [(1.5, 1.5, 1.0), (1.5, 5.0, 2.0), (6.5, 1.5, 1.0)], n_rays=20000)


def fly(guard, m, cmd, p, yaw, seconds, dt=0.05, obstacles=None):
    """Fly ``cmd`` for ``seconds`` (one leg) through the guard, kinematically; positions (n, 3)."""
    p, out = np.array(p, float), []
    for k in range(int(round(seconds / dt))):
        c = guard.command(cmd, level_pose(p, yaw), seconds - k * dt, m, obstacles)
        p = p + dt * c.linear_world(yaw)
        out.append(p.copy())
    return np.array(out)


def test_a_clear_leg_is_flown_unchanged(room_map):
    guard = MoveGuard(ROOM, radius=0.4)
    cmd = VelocityCommand(vx=0.0, vy=0.3, yaw_rate=0.1)
    assert guard.command(cmd, level_pose((2.0, 2.0, 1.5), 0.0), 2.0, room_map) is cmd
    assert guard.command(VelocityCommand(), level_pose((2.0, 2.0, 1.5), 0.0), 2.0, room_map) == VelocityCommand()
    assert (guard.reversed_steps, guard.held_steps) == (0, 0)


def test_a_leg_into_a_wall_is_flown_the_other_way_and_never_reaches_it(room_map):
    guard = MoveGuard(ROOM, radius=0.4)
    # heading +y, the wall at x = 3.85 lies to the right of a leg flown at -vy (body right)
    cmd = VelocityCommand(vy=-0.3)
    start = (2.9, 2.0, 1.5)
    c = guard.command(cmd, level_pose(start, math.pi / 2), 2.0, room_map)
    assert (c.vx, c.vy) == (0.0, pytest.approx(0.3))  # the leg would end 0.35 m from the wall: reversed
    P = fly(guard, room_map, cmd, start, math.pi / 2, 2.0)
    # as the leg runs out its check gets shorter, so the drone may turn back toward the wall: it always
    # keeps the radius plus the stopping distance clear (the wall's voxels start at x = 3.8)
    assert P[:, 0].max() + 0.4 + 0.3 <= 3.8 + 0.01
    assert P[:, 0].min() < start[0] - 0.15 and guard.reversed_steps > 0


def test_a_leg_blocked_both_ways_is_held():
    # a corridor 1.1 m wide: both sideways legs reach a wall within the stopping distance
    boxes = room_boxes(wall=False) + [((1.9, 0.0, 0.0), (2.1, 8.0, 4.0)), ((3.2, 0.0, 0.0), (3.4, 8.0, 4.0))]
    m = scanned_map(boxes, [(2.65, 2.0, 1.5), (2.65, 4.0, 1.5)], n_rays=20000)
    guard = MoveGuard(ROOM, radius=0.4)
    c = guard.command(VelocityCommand(vx=0.3, yaw_rate=0.2), level_pose((2.65, 3.0, 1.5), 0.0), 2.0, m)
    assert (c.vx, c.vy, c.vz, c.yaw_rate) == (0.0, 0.0, 0.0, 0.2)
    assert guard.held_steps == 1
    # along the corridor the leg is clear
    assert guard.command(VelocityCommand(vy=0.3), level_pose((2.65, 3.0, 1.5), 0.0), 2.0, m).vy == 0.3


def test_landmark_voxels_block_a_leg_the_map_has_cleared(room_map):
    guard = MoveGuard(ROOM, radius=0.4)
    cmd = VelocityCommand(vx=0.3)
    p = (2.0, 2.0, 1.5)
    assert guard.command(cmd, level_pose(p, 0.0), 2.0, room_map) is cmd  # free space ahead in the map
    rail = [(int(math.floor(x / 0.1)), 20, 15) for x in (2.8, 2.9)]  # landmark voxels 0.8 m ahead
    c = guard.command(cmd, level_pose(p, 0.0), 2.0, room_map, obstacles=rail)
    assert c.vx == pytest.approx(-0.3)
    # the list only grows: a later call with more keys adds the new ones, the old stay
    more = rail + [(50, 50, 30)]
    assert guard.command(cmd, level_pose(p, 0.0), 2.0, room_map, obstacles=more).vx == pytest.approx(-0.3)


@pytest.fixture(scope="module")
def room():
    from geoexplore.sim import load_world

    return load_world("room")


def test_the_explorers_fallback_square_is_guarded_by_the_landmarks(room):
    ex = Explorer(ExploreConfig(world="room", mode="slam", max_time_s=1.0), world=room)
    T = ex.drone.T_world_body
    ex._init_started = ex.stamp = 0.0
    # the square's first leg is +x at the init speed; a landmark on it turns it round
    assert ex._look_around(T).vx == pytest.approx(0.3)
    ahead = T[:3, 3] + np.array([0.7, 0.0, 0.0])
    for _ in range(ex.config.landmark_obstacles):  # seen by enough keyframe scans: a landmark voxel
        ex._count_landmarks(ahead[None])
    assert ex._look_around(T).vx == pytest.approx(-0.3)
    assert ex.move_guard.reversed_steps == 1


def test_oracle_mode_has_no_guard(room):
    assert Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=1.0), world=room).move_guard is None
