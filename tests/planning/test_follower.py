"""PathFollower in a tiny kinematic integration (VelocityCommand semantics, written here: no sim import)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.geometry.transforms import make_T, yaw_matrix
from geoexplore.planning.follower import DroneResponse, FollowerConfig, FollowerMode, PathFollower, rollout
from geoexplore.planning.snapshot import Path, TrackingStatus

DT = 0.05


def pose(p, yaw):
    return make_T(yaw_matrix(yaw), p)


def integrate(p, yaw, cmd, dt=DT):
    """Body-frame (vx, vy, vz, yaw_rate) applied for dt: x forward, y left, z up; yaw about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    v = np.array([c * cmd.vx - s * cmd.vy, s * cmd.vx + c * cmd.vy, cmd.vz])
    return p + dt * v, yaw + dt * cmd.yaw_rate, v


def fly(follower, p, yaw, steps, flags=lambda k, p: (False, TrackingStatus.OK)):
    log = []
    for k in range(steps):
        colliding, tracking = flags(k, p)
        cmd = follower.command(k * DT, pose(p, yaw), colliding=colliding, tracking=tracking)
        p, yaw, v = integrate(p, yaw, cmd)
        log.append((p.copy(), yaw, cmd, v))
        if follower.done and follower.mode == FollowerMode.IDLE and k > 0 and not colliding:
            break
    return p, yaw, log


def assert_within_limits(cfg, cmd):
    assert np.hypot(cmd.vx, cmd.vy) <= cfg.v_max + 1e-9
    assert abs(cmd.vz) <= cfg.vz_max + 1e-9
    speed = np.sqrt(cmd.vx**2 + cmd.vy**2 + cmd.vz**2)
    assert abs(cmd.yaw_rate) <= min(cfg.yaw_rate_max, cfg.yaw_rate_hover + cfg.yaw_per_speed * speed) + 1e-9


def test_reaches_the_goal_and_yaws_toward_travel():
    cfg = FollowerConfig()
    f = PathFollower(cfg)
    W = np.array([[0, 0, 1.0], [4, 0, 1.0], [4, 3, 2.0]])
    f.set_path(Path(W, [0.0, np.pi / 2, np.pi / 2]))
    p, yaw, log = fly(f, np.array([0.0, 0.0, 1.0]), -np.pi / 2, 800)  # starts facing away from travel
    assert f.done and np.linalg.norm(p - W[-1]) <= cfg.goal_tolerance + 0.05
    assert f.needs_replan
    assert abs((yaw - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi) < 0.35  # arrives facing the goal yaw
    for _, _, cmd, _ in log:
        assert_within_limits(cfg, cmd)
    # it turned while translating, never in place: every turning step moves
    speeds = np.array([np.linalg.norm(v) for *_, v in log])
    rates = np.array([abs(c.yaw_rate) for _, _, c, _ in log])
    assert np.all(speeds[rates > cfg.yaw_rate_hover + 1e-9] > 0.05)
    # the path is followed: no point strays far from the polyline
    pts = np.array([q for q, *_ in log])
    dist = np.min([np.linalg.norm(np.cross(pts - a, (b - a) / np.linalg.norm(b - a)), axis=1)
                   for a, b in zip(W[:-1], W[1:])], axis=0)
    assert dist.max() < 0.15  # corners are not cut (the carrot never passes a vertex)


def test_collision_stops_then_backs_off_along_the_last_motion():
    cfg = FollowerConfig()
    f = PathFollower(cfg)
    f.set_path(Path(np.array([[0, 0, 1.0], [6, 0, 1.0]]), [0.0, 0.0]))
    p, yaw, _ = fly(f, np.array([0.0, 0.0, 1.0]), 0.0, 60)  # flying +x
    hit_at = p.copy()
    cmd = f.command(100.0, pose(p, yaw), colliding=True)
    assert (cmd.vx, cmd.vy, cmd.vz) == (0.0, 0.0, 0.0) and f.mode == FollowerMode.BACKOFF
    t = 100.0
    for _ in range(200):
        t += DT
        cmd = f.command(t, pose(p, yaw), colliding=np.linalg.norm(p - hit_at) < 0.1)
        assert_within_limits(cfg, cmd)
        p, yaw, v = integrate(p, yaw, cmd)
        if f.mode != FollowerMode.BACKOFF:
            break
        assert v[0] <= 1e-9  # reversing: back along -x
    assert f.mode == FollowerMode.IDLE and f.needs_replan and f.done
    assert hit_at[0] - p[0] >= cfg.backoff_distance - 0.05


def test_lost_tracking_slows_and_retraces_until_relocalised():
    cfg = FollowerConfig()
    f = PathFollower(cfg)
    f.set_path(Path(np.array([[0, 0, 1.0], [3, 0, 1.0], [3, 3, 1.0]]), [0.0, np.pi / 2, np.pi / 2]))
    p, yaw, log = fly(f, np.array([0.0, 0.0, 1.0]), 0.0, 110)
    assert p[1] > 0.3  # past the corner
    lost_at = p.copy()
    t = 200.0
    speeds = []
    for _ in range(60):
        t += DT
        cmd = f.command(t, pose(p, yaw), tracking=TrackingStatus.LOST)
        assert_within_limits(cfg, cmd)
        p, yaw, v = integrate(p, yaw, cmd)
        speeds.append(np.linalg.norm(v))
    assert f.mode == FollowerMode.RETRACE
    assert max(speeds) <= cfg.lost_speed + 1e-9
    assert p[1] < lost_at[1] - 0.3  # went back along where it came from
    cmd = f.command(t + DT, pose(p, yaw), tracking=TrackingStatus.OK)
    assert f.mode == FollowerMode.IDLE and f.needs_replan


def test_bad_inputs():
    with pytest.raises(PlanningError, match="cruise_speed"):
        FollowerConfig(cruise_speed=2.0, v_max=1.5)
    f = PathFollower()
    with pytest.raises(PlanningError):
        f.set_path(np.zeros((2, 3)))
    f.command(1.0, np.eye(4))
    with pytest.raises(PlanningError, match="back in time"):
        f.command(0.5, np.eye(4))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.3, 3)), min_size=2, max_size=5),
       st.floats(-np.pi, np.pi), st.lists(st.sampled_from(["ok", "lost", "bump"]), min_size=30, max_size=30),
       st.floats(0.3, 1.5))
def test_commands_never_exceed_the_limits(waypoints, yaw0, events, cruise):
    cfg = FollowerConfig(cruise_speed=min(cruise, 1.5))
    f = PathFollower(cfg)
    W = np.array(waypoints)
    f.set_path(Path(W, np.zeros(len(W))))
    p, yaw = W[0] + 0.1, yaw0
    prev = None
    for k in range(120):
        e = events[k % len(events)] if k > 20 else "ok"
        cmd = f.command(k * DT, pose(p, yaw), colliding=e == "bump",
                        tracking=TrackingStatus.LOST if e == "lost" else TrackingStatus.OK)
        assert_within_limits(cfg, cmd)
        p, yaw, v = integrate(p, yaw, cmd)
        if prev is not None and e == "ok" and f.mode == FollowerMode.FOLLOW:
            assert np.linalg.norm(v - prev) <= cfg.a_max * DT + 1e-6 or np.linalg.norm(v) < 1e-12
        prev = v


def test_without_slam_takes_the_drone_limits_and_slam_keeps_its_own():
    from geoexplore.sim.drone import DroneConfig

    drone = DroneConfig(max_yaw_rate=1.2, max_speed=1.4, max_vertical_speed=0.8, max_accel=3.0)
    cfg = FollowerConfig.without_slam(drone)
    assert (cfg.yaw_rate_max, cfg.yaw_rate_hover, cfg.v_max, cfg.cruise_speed, cfg.vz_max, cfg.a_max) == (
        1.2, 1.2, 1.4, 1.4, 0.8, 3.0)
    assert cfg.turn_speed_floor == 1.0 and cfg.early_goal_yaw and not cfg.slam_safe
    assert FollowerConfig.without_slam(drone, cruise_speed=1.0).cruise_speed == 1.0
    slam = FollowerConfig()  # what slam mode flies by: unchanged SLAM-safe limits
    assert slam.slam_safe and (slam.yaw_rate_hover, slam.yaw_per_speed, slam.cruise_speed) == (0.15, 0.8, 1.0)
    assert slam.turn_speed_floor == 0.3 and not slam.early_goal_yaw
    with pytest.raises(PlanningError, match="turn_speed_floor"):
        FollowerConfig(turn_speed_floor=0.0)


def _drone_log(cfg, W, v0):
    """Fly ``W`` (offsets from where the drone is once at ``v0``) with the simulator's drone (first-order
    lag, acceleration limit); (n, 3) positions relative to that start."""
    from geoexplore.messages import VelocityCommand
    from geoexplore.sim.drone import Drone, DroneState

    drone = Drone()
    drone.set_pose(pose(W[0], float(np.arctan2(v0[1], v0[0]))), DroneState.FLYING)
    f = PathFollower(cfg)
    for _ in range(30):  # get up to speed along v0 first
        yaw = drone.yaw
        c, s = np.cos(yaw), np.sin(yaw)
        drone.step(VelocityCommand(vx=c * v0[0] + s * v0[1], vy=-s * v0[0] + c * v0[1]), DT)
    p0 = drone.position
    f.set_path(Path(p0 + W, np.zeros(len(W))))
    out = []
    for k in range(200):
        drone.step(f.command(k * DT, drone.T_world_body), DT)
        out.append(drone.position - p0)
        if f.done:
            break
    return np.array(out)


def test_without_slam_nearly_stops_where_the_path_turns_back():
    # a path planned in flight: on 0.6 m to the motion lead, then back the other way
    W = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [-2.0, 0.3, 0.0]])
    fast = FollowerConfig.without_slam()
    assert fast.reverse_speed == 0.15 and FollowerConfig().reverse_speed is None
    old = FollowerConfig.without_slam(reverse_speed=None)
    x_new, x_old = (_drone_log(c, W, np.array([1.5, 0.0, 0.0]))[:, 0].max() for c in (fast, old))
    assert x_new < x_old - 0.03  # it comes less far toward the reversing vertex (0.49 against 0.54 m)
    with pytest.raises(PlanningError, match="reverse_speed"):
        FollowerConfig(reverse_speed=0.0)


def test_the_rollout_predicts_the_simulated_drone():
    from geoexplore.messages import VelocityCommand
    from geoexplore.sim.drone import Drone, DroneState

    cfg, v0 = FollowerConfig.without_slam(), np.array([1.5, 0.0, 0.0])
    drone = Drone()
    drone.set_pose(make_T(np.eye(3), [0.0, 0.0, 1.5]), DroneState.FLYING)
    for _ in range(30):  # at full speed along x
        drone.step(VelocityCommand(vx=1.5), DT)
    p0 = drone.position
    path = Path(p0 + np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.6, -2.0, 0.3]]), np.zeros(3))  # a 90° turn
    predicted = rollout(cfg, path, p0, drone.velocity_world, drone.yaw, commanded=v0, stamp=3.0)
    f = PathFollower(cfg)
    f.set_path(path)
    f.prime(3.0 - DT, v0)
    flown = [p0]
    for k in range(len(predicted) - 1):
        drone.step(f.command(3.0 + k * DT, drone.T_world_body), DT)
        flown.append(drone.position)
    assert len(predicted) == 31  # 1.5 s
    np.testing.assert_allclose(predicted, np.array(flown), atol=0.02)  # 1.3 cm at most
    assert predicted[:, 0].max() - p0[0] > 0.8  # 0.2 m and more past the vertex: the corner it cuts
    with pytest.raises(PlanningError, match="lag_s"):
        DroneResponse(lag_s=0.0)
    with pytest.raises(PlanningError, match="finite"):
        PathFollower(cfg).prime(0.0, (np.nan, 0.0, 0.0))


def _time_to_goal(cfg, yaw0, goal_yaw):
    f = PathFollower(cfg)
    W = np.array([[0, 0, 1.0], [5, 0, 1.0]])
    f.set_path(Path(W, [0.0, goal_yaw]))
    p, yaw, log = fly(f, W[0].copy(), yaw0, 2000)
    assert f.done and np.linalg.norm(p - W[-1]) <= cfg.goal_tolerance + 0.05
    for _, _, cmd, _ in log:
        assert_within_limits(cfg, cmd)
    return len(log) * DT, yaw, log


def test_without_slam_turns_in_flight_and_arrives_facing_the_goal_sooner():
    # starts facing away from the path, the goal faces sideways: the SLAM-safe follower turns slowly
    # at low speed and only in the last metre; the drone-limit one turns at full rate while it flies
    fast = FollowerConfig.without_slam()
    t_fast, yaw_fast, log = _time_to_goal(fast, np.pi, np.pi / 2)
    t_slow, yaw_slow, _ = _time_to_goal(FollowerConfig(), np.pi, np.pi / 2)
    assert abs(float(np.angle(np.exp(1j * (yaw_fast - np.pi / 2))))) < 0.1  # faces the goal on arrival
    assert t_fast < 0.6 * t_slow
    # the turn to the goal's yaw began more than yaw_blend_distance before the end, in flight
    x_turn = next(p[0] for p, y, c, v in log if p[0] > 1.0 and c.yaw_rate > 0.2)
    assert x_turn < 5.0 - fast.yaw_blend_distance - 0.5
    # and it never slowed down to turn once at cruise speed
    speeds = np.array([np.linalg.norm(v) for *_, v in log])
    cruise = speeds >= 0.99 * fast.cruise_speed
    first, last = np.argmax(cruise), len(cruise) - 1 - np.argmax(cruise[::-1])
    assert cruise[first:last].mean() > 0.9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.3, 3)), min_size=2, max_size=5),
       st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi))
def test_without_slam_commands_stay_within_the_drone_limits(waypoints, yaw0, goal_yaw):
    from geoexplore.sim.drone import DroneConfig

    drone = DroneConfig()
    cfg = FollowerConfig.without_slam(drone)
    f = PathFollower(cfg)
    W = np.array(waypoints)
    f.set_path(Path(W, np.r_[np.zeros(len(W) - 1), goal_yaw]))
    p, yaw = W[0] + 0.1, yaw0
    for k in range(150):
        cmd = f.command(k * DT, pose(p, yaw))
        assert abs(cmd.yaw_rate) <= drone.max_yaw_rate + 1e-9
        assert np.hypot(cmd.vx, cmd.vy) <= drone.max_speed + 1e-9 and abs(cmd.vz) <= drone.max_vertical_speed + 1e-9
        p, yaw, _ = integrate(p, yaw, cmd)
