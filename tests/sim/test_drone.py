"""The kinematic drone: state machine, first-order response, limits, bumper, navdata dead reckoning."""

import math

import numpy as np
import pytest
import trimesh

from geoexplore.errors import SimError
from geoexplore.messages import DroneState, VelocityCommand
from geoexplore.sim.collision import CollisionWorld, level_pose
from geoexplore.sim.drone import Drone, DroneConfig


@pytest.fixture(scope="module")
def world():
    """Ground z = 0 and a closed 2 m cube centred at (5, 0, 1)."""
    ground = trimesh.Trimesh([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], [[0, 1, 2], [0, 2, 3]])
    cube = trimesh.creation.box(extents=(2, 2, 2))
    cube.apply_translation((5, 0, 1))
    return CollisionWorld(trimesh.util.concatenate([ground, cube]))


def run(drone, cmd, seconds, dt=0.01):
    for _ in range(round(seconds / dt)):
        drone.step(cmd, dt)


def test_state_machine_takeoff_fly_hover_land(world):
    d = Drone(DroneConfig(), world, level_pose((0, 0, 0.26), 0.0))
    assert d.state is DroneState.LANDED and abs(d.altitude() - 0.01) < 1e-6
    run(d, VelocityCommand(1.0, 0, 0, 0), 1.0)  # landed: commands ignored
    np.testing.assert_allclose(d.position, [0, 0, 0.26])
    d.takeoff()
    assert d.state is DroneState.TAKING_OFF
    run(d, VelocityCommand(1.0, 0, 0, 0), 0.5)  # taking off: commands ignored too
    assert d.state is DroneState.TAKING_OFF and d.position[0] == 0.0 and d.position[2] > 0.4
    run(d, VelocityCommand(), 5.0)
    assert d.state is DroneState.HOVERING
    assert abs(d.altitude() - d.config.takeoff_altitude) < 0.03 and abs(d.position[0]) < 1e-9
    d.step(VelocityCommand(0.5, 0, 0, 0), 0.01)
    assert d.state is DroneState.FLYING
    run(d, VelocityCommand(0.5, 0, 0, 0), 1.0)
    run(d, VelocityCommand(), 3.0)
    assert d.state is DroneState.HOVERING
    d.land()
    assert d.state is DroneState.LANDING
    run(d, VelocityCommand(), 5.0)
    assert d.state is DroneState.LANDED and not d.colliding
    assert 0.25 <= d.position[2] < 0.27 and d.altitude() < 0.02
    assert d.navdata().state is DroneState.LANDED


def test_first_order_response_and_limits():
    cfg = DroneConfig()
    d = Drone(cfg, None, level_pose((0, 0, 2), 0.0))
    assert d.state is DroneState.HOVERING
    run(d, VelocityCommand(0.5, 0, 0, 0), cfg.tau_s, dt=0.001)  # 0.5/0.3 m/s² stays under max_accel
    assert abs(d.velocity_world[0] - 0.5 * (1 - math.exp(-1))) < 1e-6
    d2 = Drone(cfg, None, level_pose((0, 0, 2), 0.0))
    d2.step(VelocityCommand(1.5, 0, 0, 0), 0.01)  # 1.5/0.3 = 5 m/s² > 4: acceleration-limited
    assert abs(d2.velocity_world[0] - cfg.max_accel * 0.01) < 1e-9
    run(d2, VelocityCommand(5.0, 5.0, 3.0, 0.0), 5.0)
    assert abs(np.linalg.norm(d2.velocity_world) - cfg.max_speed) < 1e-3
    run(d2, VelocityCommand(0, 0, 0, 10.0), 2.0)
    y0 = d2.yaw
    d2.step(VelocityCommand(0, 0, 0, 10.0), 0.01)
    turned = (d2.yaw - y0 + math.pi) % (2 * math.pi) - math.pi
    assert abs(turned - cfg.max_yaw_rate * 0.01) < 1e-6


def test_body_frame_command_follows_heading():
    d = Drone(DroneConfig(), None, level_pose((0, 0, 2), math.pi / 2))  # facing world +y
    run(d, VelocityCommand(1.0, 0.0, 0.0, 0.0), 3.0)
    v = d.velocity_world
    assert v[1] > 0.99 and abs(v[0]) < 1e-9
    np.testing.assert_allclose(d.velocity_body, [v[1], 0, 0], atol=1e-9)
    assert abs(d.navdata().vx_mm_s - 1000 * v[1]) < 1e-6


def test_large_dt_matches_small_steps():
    cmd = VelocityCommand(1.0, 0.3, 0.2, 0.5)
    a = Drone(DroneConfig(), None, level_pose((0, 0, 2), 0.0))
    b = Drone(DroneConfig(), None, level_pose((0, 0, 2), 0.0))
    a.step(cmd, 2.0)
    run(b, cmd, 2.0, dt=0.02)
    np.testing.assert_allclose(a.position, b.position, atol=1e-9)
    assert a.stamp == pytest.approx(2.0)


@pytest.mark.parametrize("dt", [0.01, 0.5, 3.0])
def test_bumper_stops_before_cube(world, dt):
    d = Drone(DroneConfig(), world, level_pose((0, 0, 1), 0.0))
    for _ in range(round(8 / dt)):
        d.step(VelocityCommand(1.5, 0, 0, 0), dt)
        assert d.position[0] < 4.0 - 0.25 + 1e-9  # never into the cube (face x = 4)
    assert d.colliding and np.linalg.norm(d.velocity_world) == 0.0
    assert d.position[0] > 4.0 - 0.25 - 0.02  # stopped at the last free pose, close to contact
    run(d, VelocityCommand(-0.5, 0, 0, 0), 0.5)
    assert not d.colliding and d.position[0] < 3.7


def test_drone_inside_solid_is_colliding_and_stuck(world):
    d = Drone(DroneConfig(), world, level_pose((5.0, 0.0, 1.0), 0.0), state=DroneState.HOVERING)
    assert d.colliding
    run(d, VelocityCommand(1.0, 0, 0, 0), 1.0)
    assert d.colliding
    np.testing.assert_allclose(d.position, [5.0, 0.0, 1.0])


@pytest.mark.parametrize("every", [1, 5])
def test_navdata_integrates_to_true_path(every):
    """Dead reckoning: rotate navdata's body velocities (mm/s) by its yaw and integrate (trapezoid)."""
    dt = 0.01
    d = Drone(DroneConfig(), None, level_pose((1, 2, 2), 0.3))
    rng = np.random.default_rng(0)
    nav = [d.navdata()]
    truth = [d.position]
    cmd = VelocityCommand()
    for k in range(1500):
        if k % 100 == 0:
            cmd = VelocityCommand(*rng.uniform(-1, 1, 3), rng.uniform(-1.5, 1.5))
        d.step(cmd, dt)
        if (k + 1) % every == 0:
            nav.append(d.navdata())
            truth.append(d.position)
    truth = np.array(truth)
    v_world = []
    for n in nav:
        c, s = math.cos(n.yaw), math.sin(n.yaw)
        vb = np.array([n.vx_mm_s, n.vy_mm_s, n.vz_mm_s]) / 1000.0
        v_world.append([c * vb[0] - s * vb[1], s * vb[0] + c * vb[1], vb[2]])
    v_world = np.array(v_world)
    t = np.array([n.stamp for n in nav])
    est = truth[0] + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (v_world[1:] + v_world[:-1])
                                                              * np.diff(t)[:, None], axis=0)])
    err = np.linalg.norm(est - truth, axis=1).max()
    path = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
    assert path > 5.0
    assert err < (1e-6 if every == 1 else 0.01 * path)


def test_pose_and_navdata_stamps():
    d = Drone(DroneConfig(), None, level_pose((0, 0, 2), 0.0), stamp=10.0)
    d.step(VelocityCommand(0.5), 0.25)
    ps = d.pose()
    assert ps.stamp == pytest.approx(10.25) and d.navdata().stamp == pytest.approx(10.25)
    np.testing.assert_allclose(ps.T_world_body[:3, :3], np.eye(3), atol=1e-12)


def test_bad_input():
    with pytest.raises(SimError, match="tau_s"):
        DroneConfig(tau_s=0.0)
    d = Drone(DroneConfig(), None, level_pose((0, 0, 2), 0.0))
    with pytest.raises(SimError, match="dt"):
        d.step(VelocityCommand(), -1.0)
    with pytest.raises(SimError, match="non-finite"):
        d.step(VelocityCommand(float("nan")), 0.1)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-2, 2), st.floats(-3, 3),
                          st.sampled_from([0.001, 0.01, 0.1, 0.7, 2.5])), min_size=1, max_size=12))
def test_never_ends_a_step_in_contact(world, cmds):
    """Invariant: whatever the commands and time steps, the body never rests in contact or inside the cube."""
    from geoexplore.sim.collision import Bumper

    d = Drone(DroneConfig(), world, level_pose((3.0, 0.3, 1.0), 0.0))
    probe = Bumper(world)
    for vx, vy, vz, r, dt in cmds:
        d.step(VelocityCommand(vx, vy, vz, r), dt)
        assert not probe.contact(d.T_world_body)
        assert not world.inside_solid(d.position[None])[0]
