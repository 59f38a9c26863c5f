"""The opening sweep of ``gain``: climb to the vantage height while turning, stop under known obstacles."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.mapping.occupancy import OccupancyMap
from geoexplore.messages import VelocityCommand
from geoexplore.planning.policies import GainPlanner, PolicyConfig
from geoexplore.planning.rrt_star import RRTStarConfig
from geoexplore.planning.scenes import ROOM
from geoexplore.planning.snapshot import PlannerSnapshot
from geoexplore.planning.sweep import OpeningSweep

W = math.radians(100.0)  # the simulator's drone: 100 degrees per second
CFG = PolicyConfig(rrt=RRTStarConfig(time_budget_s=None), opening_sweep=True, yaw_rate_max=W, vz_max=1.0)


def snap(m, t, z, xy=(4.0, 4.0), colliding=False):
    T = np.eye(4)
    T[:3, 3] = (*xy, z)
    return PlannerSnapshot(t, T, m.snapshot(), ROOM, colliding=colliding)


def fly(sweep, m, z0=0.8, dt=0.05, t_end=20.0):
    """Integrate the sweep's commands (first-order climb) until it ends; returns (times, heights, yaw turned)."""
    t, z, turned, ts, zs = 0.0, z0, 0.0, [], []
    while t < t_end:
        cmd = sweep.command(snap(m, t, z))
        if cmd is None:
            break
        assert isinstance(cmd, VelocityCommand) and cmd.vx == cmd.vy == 0.0
        assert abs(cmd.vz) <= 1.0 + 1e-12 and cmd.yaw_rate == W
        z += cmd.vz * dt
        turned += cmd.yaw_rate * dt
        ts.append(t)
        zs.append(z)
        t += dt
    return np.array(ts), np.array(zs), turned


def test_the_sweep_climbs_to_the_vantage_height_and_turns_once_more_there():
    m = OccupancyMap(resolution=0.1, bounds=ROOM)
    sweep = OpeningSweep(0.6, 1.0, W, body_radius=0.35)
    ts, zs, turned = fly(sweep, m)
    assert sweep.target_z == pytest.approx(2.4)
    assert sweep.done and abs(zs[-1] - 2.4) <= sweep.tolerance
    # full rate most of the way (1.6 m at 1 m/s), then one full turn at the height, to the step
    assert sweep.t_level == pytest.approx(1.6, abs=0.3)
    assert ts[-1] + 0.05 - sweep.t_level == pytest.approx(2 * math.pi / W, abs=0.051)
    assert turned >= 2 * math.pi + W * (sweep.t_level - 0.1)


def test_a_known_obstacle_above_stops_the_climb_and_a_contact_ends_the_sweep():
    m = OccupancyMap(resolution=0.1, bounds=ROOM)
    # a shelf of occupied voxels at 1.6 m right above the drone, as a scan from below records it
    shelf = np.array([[x, y, 1.65] for x in np.arange(3.55, 4.5, 0.1) for y in np.arange(3.55, 4.5, 0.1)])
    m.insert_scan(shelf, np.array([4.0, 4.0, 0.5]))
    sweep = OpeningSweep(0.6, 1.0, W, body_radius=0.35)
    _, zs, turned = fly(sweep, m)
    assert zs.max() < 1.6 - 0.35 + 0.06  # stopped a body radius under the shelf (within one 0.05 s step)
    assert turned >= 2 * math.pi  # it still turns
    sweep2 = OpeningSweep(0.6, 1.0, W, body_radius=0.35)
    assert sweep2.command(snap(m, 0.0, 0.8)) is not None
    assert sweep2.command(snap(m, 0.1, 0.85, colliding=True)) is None and sweep2.done


@settings(max_examples=40, deadline=None)
@given(fraction=st.floats(0.0, 1.0), z0=st.floats(0.3, 3.7))
def test_the_vantage_height_stays_inside_omega_by_a_body_radius(fraction, z0):
    m = OccupancyMap(resolution=0.1, bounds=ROOM)
    sweep = OpeningSweep(fraction, 1.0, W, body_radius=0.35)
    cmd = sweep.command(snap(m, 0.0, z0))
    assert cmd is not None and 0.35 <= sweep.target_z <= 4.0 - 0.35
    assert sweep.deadline == pytest.approx(2 * abs(sweep.target_z - z0) + 2 * math.pi / W + 2.0)
    if abs(sweep.target_z - z0) > sweep.tolerance:
        assert np.sign(cmd.vz) == np.sign(sweep.target_z - z0)
    else:
        assert cmd.vz == 0.0 and sweep.t_level == 0.0  # already there: the turn starts at once


def test_gain_sweeps_first_then_plans_and_is_off_by_default(room_map):
    planner = GainPlanner(CFG)
    T = np.eye(4)
    T[:3, 3] = (1.5, 1.5, 1.0)
    first = planner.plan(PlannerSnapshot(10.0, T, room_map.snapshot(), ROOM))
    assert isinstance(first, VelocityCommand) and first.yaw_rate == W and first.vz > 0
    later = planner.plan(PlannerSnapshot(10.0 + 20.0, T, room_map.snapshot(), ROOM))
    assert not isinstance(later, VelocityCommand)  # a path or a failure: the sweep is over
    plain = GainPlanner(dataclasses.replace(CFG, opening_sweep=False))
    assert not isinstance(plain.plan(PlannerSnapshot(10.0, T, room_map.snapshot(), ROOM)), VelocityCommand)
    assert PolicyConfig().opening_sweep is False


@pytest.mark.parametrize("kw", [{"sweep_height": 1.2}, {"sweep_height": -0.1}, {"vz_max": 0.0}])
def test_bad_sweep_settings(kw):
    with pytest.raises(PlanningError, match="sweep_height"):
        PolicyConfig(**kw)
