"""The look schedule: headings on the way to a viewpoint that see unexplored space beside the path."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.geometry import ARDRONE_FRONT
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping.frontiers import FrontierTracker
from geoexplore.planning.follower import FollowerConfig, PathFollower
from geoexplore.planning.look import LookConfig, known_ahead, look_schedule, stations
from geoexplore.planning.policies import GainPlanner, PolicyConfig
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
from geoexplore.planning.snapshot import Path, PlannerSnapshot, wrap_angle


def _snapshot(m, position, yaw=0.0):
    ft = FrontierTracker()
    ft.update(m)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = position
    return PlannerSnapshot(0.0, T, m.snapshot(), ROOM, frontiers=ft.frontiers)


@pytest.fixture(scope="module")
def corridor():
    """The room scanned along its west side: a path north along x = 1 has the rest of the room,
    partly unknown, to its right."""
    m = scanned_map(room_boxes(wall=False), [(1.0, 1.0, 1.5), (1.0, 4.0, 1.5), (1.0, 7.0, 1.5)], n_rays=6000)
    return m


@pytest.fixture(scope="module")
def corridor_targets(corridor):
    snap = _snapshot(corridor, (1.0, 1.0, 1.5), yaw=np.pi / 2)
    return snap, _targets(GainPlanner(PolicyConfig()), snap)


def _path_north(yaw_goal=np.pi / 2):
    W = np.array([[1.0, 1.0, 1.5], [1.0, 7.0, 1.5]])
    return Path(W, np.array([np.pi / 2, yaw_goal]))


def _targets(planner, snap):
    t = planner._gain_targets(snap)
    assert t is not None and t.bits is not None
    return t


def test_stations_lie_on_the_path_every_spacing():
    W = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [3.0, 0.0, 3.0], [3.0, 4.0, 3.0]])
    p = Path(W, np.zeros(4))
    s, P, travel = stations(p, 1.0, 20.0)
    np.testing.assert_allclose(s, np.arange(1.0, 9.0))
    np.testing.assert_allclose(P[2], [3.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(P[3], [3.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(travel[:4], 0.0, atol=1e-12)  # the climb keeps the heading before it
    np.testing.assert_allclose(travel[4:], np.pi / 2)
    assert len(stations(p, 1.0, 2.5)[0]) == 2


def test_the_camera_turns_toward_the_unexplored_side(corridor):
    """Flying north along the known west strip, the stations look east (into the unknown), not ahead."""
    snap = _snapshot(corridor, (1.0, 1.0, 1.5), yaw=np.pi / 2)
    g = GainPlanner(PolicyConfig())
    path = _path_north()
    s, yaw = look_schedule(path, np.pi / 2, 1.5, np.radians(100), snap.map, _targets(g, snap))
    assert len(s) == 5
    off = wrap_angle(yaw - np.pi / 2)
    assert (off < -np.radians(20)).sum() >= 3, np.degrees(yaw)  # to the right of travel: east


def test_headings_keep_the_turn_limits_and_arrive_facing_the_goal(corridor):
    snap = _snapshot(corridor, (1.0, 1.0, 1.5), yaw=np.pi / 2)
    g = GainPlanner(PolicyConfig())
    path = _path_north(yaw_goal=np.pi)  # the goal's heading faces west
    v, w = 1.5, np.radians(100)
    cfg = LookConfig()
    s, yaw = look_schedule(path, np.pi / 2, v, w, snap.map, _targets(g, snap), cfg)
    prev = np.concatenate([[np.pi / 2], yaw[:-1]])
    step = cfg.turn_margin * w * np.diff(np.concatenate([[0.0], s])) / v
    assert np.all(np.abs(wrap_angle(yaw - prev)) <= step + 1e-9)
    budget = cfg.turn_margin * w * (path.length - s) / v
    assert np.all(np.abs(wrap_angle(yaw - np.pi)) <= budget + 1e-9)


def test_no_look_away_where_the_path_ahead_is_unknown(corridor):
    """East across the unknown interior: the camera must see where the drone goes."""
    snap = _snapshot(corridor, (1.0, 4.0, 1.5))
    W = np.array([[1.0, 4.0, 1.5], [7.0, 4.0, 1.5]])
    path = Path(W, np.zeros(2))
    s, _, _ = stations(path, 1.0, 20.0)
    free = known_ahead(snap.map, path, s, 2.5)
    assert not free.any()
    g = GainPlanner(PolicyConfig())
    s, yaw = look_schedule(path, 0.0, 1.5, np.radians(100), snap.map, _targets(g, snap))
    np.testing.assert_allclose(wrap_angle(yaw), 0.0, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(yaw0=st.floats(-np.pi, np.pi), goal=st.floats(-np.pi, np.pi), w=st.floats(0.3, 2.0),
       n_yaws=st.integers(1, 24), spacing=st.floats(0.3, 2.0))
def test_limits_hold_for_any_start_and_goal_heading(corridor_targets, yaw0, goal, w, n_yaws, spacing):
    """Whatever the drone faces now and the goal asks for, where arrival facing the goal is possible
    at all, every station's turn stays within what the drone turns between stations and within
    reach of the goal's heading."""
    snap, targets = corridor_targets
    path = _path_north(yaw_goal=goal)
    v = 1.5
    cfg = LookConfig(spacing=spacing, n_yaws=n_yaws)
    s, yaw = look_schedule(path, yaw0, v, w, snap.map, targets, cfg)
    ds = np.diff(np.concatenate([[0.0], s]))
    prev = np.concatenate([[yaw0], yaw[:-1]])
    budget = cfg.turn_margin * w * (path.length - s) / v
    step = cfg.turn_margin * w * ds / v
    reachable = abs(wrap_angle(yaw0 - goal)) <= cfg.turn_margin * w * path.length / v
    turn_ok = np.abs(wrap_angle(yaw - prev)) <= step + 1e-9
    if reachable:
        assert np.all(turn_ok)
        assert np.all(np.abs(wrap_angle(yaw - goal)) <= budget + 1e-9)
    assert np.all(np.isfinite(yaw)) and np.all((yaw >= -np.pi) & (yaw < np.pi))


def test_the_policy_gives_look_schedules_only_when_asked(corridor_targets):
    snap, _ = corridor_targets
    plain = GainPlanner(PolicyConfig()).plan(snap)
    looking = GainPlanner(PolicyConfig(look_along=True)).plan(snap)
    assert isinstance(plain, Path) and plain.look is None
    np.testing.assert_array_equal(plain.waypoints, looking.waypoints)  # the same goal and path
    path = _path_north()
    assert GainPlanner(PolicyConfig())._look(snap, path) is None
    s, yaw = GainPlanner(PolicyConfig(look_along=True))._look(snap, path)
    assert len(s) == len(yaw) == 5


def test_path_rejects_a_bad_look():
    W = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]])
    with pytest.raises(PlanningError, match="look"):
        Path(W, np.zeros(2), look=(np.array([1.0, 0.5]), np.zeros(2)))
    with pytest.raises(PlanningError, match="look"):
        Path(W, np.zeros(2), look=(np.array([1.0]), np.zeros(2)))
    with pytest.raises(PlanningError, match="look"):
        Path(W, np.zeros(2), look=(np.array([1.0]), np.array([np.nan])))
    with pytest.raises(PlanningError, match="look"):
        Path(W, np.zeros(2), look=(np.array([1.0]), np.zeros(1), np.zeros(1)))


def _first_yaw_rate(look_along, look):
    f = PathFollower(FollowerConfig.without_slam(look_along=look_along))
    W = np.array([[0.0, 0.0, 1.0], [6.0, 0.0, 1.0]])
    f.set_path(Path(W, np.zeros(2), look=look))
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 1.0)
    return f.command(0.0, T, colliding=False).yaw_rate


def test_the_follower_faces_the_schedule_only_with_look_along():
    look = (np.array([1.0, 2.0, 3.0]), np.full(3, np.pi / 2))
    assert _first_yaw_rate(True, look) > 0.5  # turns left toward +90 degrees
    assert abs(_first_yaw_rate(False, look)) < 1e-9  # faces travel (east): no turn
    assert abs(_first_yaw_rate(True, None)) < 1e-9


def test_sweep_counts_a_target_once():
    """Two stations at one place: the second finds nothing new where the first looked."""
    from geoexplore.mapping.gain_cells import bin_targets_xy, sweep_yaws

    m = scanned_map(room_boxes(wall=False), [(4.0, 4.0, 2.0)], n_rays=6000)
    view = m.snapshot()
    rng = np.random.default_rng(0)
    P = np.ascontiguousarray(np.c_[rng.uniform(5.5, 6.5, (200, 2)) * [1, 0] + [0, 4.0], np.full(200, 2.0)])
    P[:, 1] += rng.uniform(-0.5, 0.5, 200)
    cam = ARDRONE_FRONT
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height])
    res = float(view.resolution)
    tail = (np.ascontiguousarray(T_BODY_CAM[:3, :3]), np.ascontiguousarray(T_BODY_CAM[:3, 3]), intr, 5.0, res,
            1.0 / res, view._kmin, view._kmax)
    st_ = np.array([[4.0, 4.0, 2.0], [4.0, 4.1, 2.0]])
    out = sweep_yaws(st_, np.full(2, np.pi / 2), np.ones(2, bool), np.full(2, 10.0), np.full(2, 10.0), np.pi / 2,
                     np.array([4.0, 7.0, 2.0]), np.pi / 2, np.linspace(-np.pi, np.pi, 16, endpoint=False), 4,
                     *bin_targets_xy(P, 1.0), 1.0, *tail, view.free_bit_set())
    assert abs(wrap_angle(out[0])) < np.radians(25)  # the first looks east, at the targets
    assert abs(wrap_angle(out[1] - np.pi / 2)) < 1e-9  # the second: nothing new, so along travel (north)
