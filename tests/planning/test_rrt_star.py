"""OMPL RRT* adapter: goes around a wall, valid at 0.1 m, deterministic, explicit failures."""

import subprocess
import sys
import textwrap
from pathlib import Path as FilePath

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.planning.collision import CollisionChecker, CollisionConfig
from geoexplore.planning.rrt_star import RRTStarConfig, plan_path, travel_yaws
from geoexplore.planning.scenes import ROOM
from geoexplore.planning.snapshot import Path, PlanFailure

EXACT = RRTStarConfig()  # no wall-clock cap (the default): bit-exact
START, GOAL = np.array([1.5, 1.5, 1.0]), np.array([6.5, 1.5, 1.0])


@pytest.fixture(scope="module")
def checker(room_map):
    return CollisionChecker(ROOM).update(room_map.snapshot(), START)


def assert_valid_path(c, path, start, goal, tol):
    assert isinstance(path, Path) and bool(path)
    W = path.waypoints
    np.testing.assert_allclose(W[0], start)
    assert np.linalg.norm(W[-1] - goal) <= tol + 1e-9
    dense = path.densified(0.1)
    assert ROOM.contains(dense, margin=c.config.radius - 1e-9).all()
    assert c.are_states_valid(dense).all()
    assert all(c.is_motion_valid(a, b) for a, b in zip(W[:-1], W[1:]))
    assert path.yaws.shape == (len(W),)


def test_wall_between_start_and_goal_rrt_goes_around(checker):
    assert not checker.is_motion_valid(START, GOAL)  # the wall at x = 4 blocks y < 6
    path = plan_path(checker, START, GOAL, goal_yaw=0.5, config=EXACT, seed=3)
    assert_valid_path(checker, path, START, GOAL, EXACT.goal_tolerance)
    assert path.info["method"] == "rrt*"
    assert path.length > np.linalg.norm(GOAL - START) + 4.0  # around the end of the wall at y = 6
    assert np.max(path.waypoints[:, 1]) > 6.0 + checker.config.radius - 0.05
    assert path.yaws[-1] == 0.5


def test_straight_line_when_free(checker):
    a, b = np.array([1.5, 1.5, 1.0]), np.array([2.5, 5.0, 2.0])
    path = plan_path(checker, a, b, config=EXACT, seed=1)
    assert path.info["method"] == "straight" and len(path.waypoints) == 2


def test_same_seed_same_path_other_seed_other_path(checker):
    p1 = plan_path(checker, START, GOAL, config=EXACT, seed=11)
    p2 = plan_path(checker, START, GOAL, config=EXACT, seed=11)
    p3 = plan_path(checker, START, GOAL, config=EXACT, seed=12)
    np.testing.assert_array_equal(p1.waypoints, p2.waypoints)
    assert p1.waypoints.shape != p3.waypoints.shape or not np.array_equal(p1.waypoints, p3.waypoints)


def test_failures_are_falsy_with_a_reason(checker):
    inside_wall = plan_path(checker, START, (4.0, 2.0, 1.0), config=EXACT, seed=1)
    assert isinstance(inside_wall, PlanFailure) and not inside_wall and "collision" in inside_wall.reason
    outside = plan_path(checker, START, (9.0, 2.0, 1.0), config=EXACT, seed=1)
    assert not outside and "outside" in outside.reason
    with pytest.raises(PlanningError):
        RRTStarConfig(max_iterations=0)


def test_unreachable_goal_fails_after_the_budget(room_map):
    # strict unknown space: a goal in a known-free pocket that no known-free corridor reaches
    from geoexplore.mapping.occupancy import OccupancyMap

    m = OccupancyMap(0.1, ROOM)
    m.insert_scan(np.array([[1.5, 1.5, 2.5]]), START, max_range=10.0)  # a thin known-free ray
    m.insert_scan(np.array([[6.5, 6.5, 2.5]]), np.array([6.5, 6.5, 1.0]), max_range=10.0)
    c = CollisionChecker(ROOM, CollisionConfig(unknown_horizon=None, unknown_clearance=0.0)).update(m, START)
    assert c.is_state_valid((6.5, 6.5, 1.5))
    r = plan_path(c, START, (6.5, 6.5, 1.5), config=RRTStarConfig(time_budget_s=None, max_iterations=300), seed=1)
    assert isinstance(r, PlanFailure) and "no path" in r.reason


def test_start_inside_inflated_obstacle_escapes(checker):
    start = np.array([3.85 - 0.15, 3.0, 1.5])  # 0.15 m from the wall face: inside the inflation
    assert not checker.is_state_valid(start)
    path = plan_path(checker, start, (1.5, 3.0, 1.5), config=EXACT, seed=2)
    assert path and path.info["start_escape"]
    np.testing.assert_allclose(path.waypoints[0], start)
    assert checker.is_path_valid(path.waypoints[1:])


def test_a_valid_lead_is_the_first_leg_and_rrt_plans_from_it(checker):
    lead = START + np.array([0.0, 0.6, 0.0])  # the drone flies +y at 1.5 m/s: where it is 0.4 s on
    path = plan_path(checker, START, GOAL, config=EXACT, seed=3, lead=lead)
    assert_valid_path(checker, path, START, GOAL, EXACT.goal_tolerance)
    assert path.info["lead"] and not path.info["start_escape"]
    np.testing.assert_allclose(path.waypoints[1], lead)
    without = plan_path(checker, lead, GOAL, config=EXACT, seed=3)
    np.testing.assert_array_equal(path.waypoints[1:], without.waypoints)  # RRT* ran from the lead


def test_a_lead_too_near_an_obstacle_falls_back_to_the_half_way_point(checker):
    a, lead = np.array([3.0, 3.0, 1.5]), np.array([3.7, 3.0, 1.5])  # the wall's face is at x = 3.85
    assert not checker.is_motion_valid(a, lead) and checker.is_motion_valid(a, (a + lead) / 2)
    path = plan_path(checker, a, (1.5, 3.0, 1.5), config=EXACT, seed=2, lead=lead)
    assert path.info["lead"]
    np.testing.assert_allclose(path.waypoints[1], (a + lead) / 2)
    assert checker.is_path_valid(path.waypoints)


def test_a_lead_through_an_obstacle_is_ignored(checker):
    a = np.array([3.4, 3.0, 1.5])
    lead = np.array([4.3, 3.0, 1.5])  # across the wall at x = 4
    assert checker.is_state_valid(a) and not checker.is_motion_valid(a, lead)
    path = plan_path(checker, a, (1.5, 3.0, 1.5), config=EXACT, seed=2, lead=lead)
    assert path and not path.info["lead"]
    assert len(path.waypoints) == 2 and path.info["method"] == "straight"
    nan = plan_path(checker, a, (1.5, 3.0, 1.5), config=EXACT, seed=2, lead=(np.nan, 0.0, 0.0))
    assert nan and not nan.info["lead"]


@settings(max_examples=12, deadline=None)
@given(st.tuples(st.floats(0.4, 7.6), st.floats(0.4, 7.6), st.floats(0.4, 3.6)),
       st.tuples(st.floats(0.4, 7.6), st.floats(0.4, 7.6), st.floats(0.4, 3.6)),
       st.integers(1, 10_000))
def test_every_returned_path_is_valid(room_map, a, b, seed):
    a, b = np.array(a), np.array(b)
    c = CollisionChecker(ROOM).update(room_map.snapshot(), a)
    if not c.is_state_valid(a):
        return
    cfg = RRTStarConfig(time_budget_s=None, max_iterations=1500)
    path = plan_path(c, a, b, config=cfg, seed=seed)
    if not path:
        assert isinstance(path, PlanFailure) and path.reason
        return
    assert_valid_path(c, path, a, b, cfg.goal_tolerance)
    again = plan_path(c, a, b, config=cfg, seed=seed)
    np.testing.assert_array_equal(path.waypoints, again.waypoints)


def test_travel_yaws_follow_the_segments():
    W = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 2.0]])
    y = travel_yaws(W, final_yaw=None)
    np.testing.assert_allclose(y, [0.0, np.pi / 2, np.pi / 2, np.pi / 2])
    assert travel_yaws(W, final_yaw=1.0)[-1] == 1.0


def test_plans_in_a_fresh_interpreter_and_exits_cleanly():
    """No nanobind leak report or crash at exit (OMPL objects never outlive plan_path)."""
    code = textwrap.dedent("""
        import numpy as np
        from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
        from geoexplore.planning.collision import CollisionChecker
        from geoexplore.planning.rrt_star import plan_path, RRTStarConfig
        m = scanned_map(room_boxes(), [(1.5, 1.5, 1.0), (6.5, 1.5, 1.0), (4.0, 7.0, 1.5)], n_rays=3000)
        c = CollisionChecker(ROOM).update(m, (1.5, 1.5, 1.0))
        p = plan_path(c, (1.5, 1.5, 1.0), (6.5, 1.5, 1.0), config=RRTStarConfig(time_budget_s=None), seed=1)
        print("ok", bool(p))
    """)
    repo = FilePath(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=repo)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout
    assert "leak" not in out.stderr.lower(), out.stderr
