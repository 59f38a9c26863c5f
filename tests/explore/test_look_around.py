"""The slam-mode fallback without a plan: legs out along the turning heading and back, checked in the map."""

import math

import numpy as np
import pytest

from geoexplore.explore.look_around import SlamLookAround
from geoexplore.planning.collision import CollisionChecker, CollisionConfig
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map


@pytest.fixture(scope="module")
def room_map():
    """The room with its wall at x = 4 (y < 6), scanned from both sides."""
    return scanned_map(room_boxes(), [(1.5, 1.5, 1.0), (1.5, 6.5, 2.0), (6.5, 1.5, 1.0), (2.0, 4.0, 3.0)],
                       n_rays=20000)


def pose(p, yaw):
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def fallback():
    checker = CollisionChecker(ROOM, CollisionConfig(radius=0.5, unknown_is_obstacle=False))
    return SlamLookAround(checker, speed=0.3, leg_s=2.0, yaw_rate=0.39, hover_yaw_rate=0.15)


def fly(look, m, p, yaw, seconds, dt=0.05):
    """Integrate the commands kinematically; returns the positions (n, 3) and yaws (n,)."""
    p, out, yaws = np.array(p, float), [], []
    for k in range(int(round(seconds / dt))):
        cmd = look.command(k * dt, pose(p, yaw), m)
        c, s = math.cos(yaw), math.sin(yaw)
        p = p + dt * np.array([c * cmd.vx - s * cmd.vy, s * cmd.vx + c * cmd.vy, cmd.vz])
        yaw += dt * cmd.yaw_rate
        out.append(p.copy())
        yaws.append(yaw)
    return np.array(out), np.array(yaws)


def test_in_open_space_it_flies_out_along_the_heading_and_back_while_turning(room_map):
    look = fallback()
    cmd = look.command(0.0, pose((1.5, 2.0, 1.0), 0.0), room_map)
    assert cmd.vx == pytest.approx(0.3) and cmd.vy == pytest.approx(0.0) and cmd.yaw_rate == pytest.approx(0.39)
    P, yaws = fly(look, room_map, (1.5, 2.0, 1.0), 0.0, 4.0)
    # a straight leg in the world although the body turns, then back along it to the start
    np.testing.assert_allclose(P[39, :2], (2.1, 2.0), atol=0.02)
    np.testing.assert_allclose(P[-1], (1.5, 2.0, 1.0), atol=0.02)
    assert yaws[-1] == pytest.approx(4.0 * 0.39)
    checker = CollisionChecker(ROOM, CollisionConfig(radius=0.25)).update(room_map, P[0])
    assert checker.is_path_valid(P)
    assert look.legs_refused == 0


def test_facing_a_wall_it_turns_on_the_spot_until_a_leg_is_clear(room_map):
    look = fallback()
    # 0.6 m in front of the wall at x = 3.85: the outward leg (0.9 m with the stop) would reach it
    cmd = look.command(0.0, pose((3.25, 2.0, 1.0), 0.0), room_map)
    assert (cmd.vx, cmd.vy) == (0.0, 0.0) and cmd.yaw_rate == pytest.approx(0.15)
    assert look.legs_refused == 1
    P, yaws = fly(look, room_map, (3.25, 2.0, 1.0), 0.0, 40.0)
    assert P[:, 0].max() < 3.85 - 0.25  # never into the wall
    moved = np.linalg.norm(np.diff(P, axis=0), axis=1).sum()
    assert moved > 1.0  # once turned away from the wall, it flies legs again
    look.reset()
    assert look.command(0.0, pose((3.25, 2.0, 1.0), math.pi), room_map).vx == pytest.approx(0.3)
