"""Planner protocol, factory and the gain / nearest / random policies on real maps and frontiers."""

import dataclasses

import numpy as np
import pytest

from geoexplore.errors import PlanningError
from geoexplore.mapping.frontiers import Frontier, FrontierTracker
from geoexplore.mapping.viewpoints import Viewpoint
from geoexplore.messages import VelocityCommand
from geoexplore.planning.follower import FollowerConfig, rollout
from geoexplore.planning.policies import (
    GainPlanner,
    Planner,
    PolicyConfig,
    available_planners,
    make_planner,
    register_planner,
)
from geoexplore.planning.rrt_star import RRTStarConfig
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
from geoexplore.planning.snapshot import Path, PlanFailure, PlannerSnapshot

CFG = PolicyConfig(rrt=RRTStarConfig(time_budget_s=None))
# the first release's greedy gain/time ranking on the viewpoint layer's own gains (still an option)
GREEDY = dataclasses.replace(CFG, global_tour=False, gain_model="cluster")
START = np.array([1.5, 1.5, 1.0])


def pose(p, yaw=0.0):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def frontier(fid, vp_positions, gains=None, yaw=0.0):
    """A hand-made frontier cluster with the given viewpoints (its voxels sit next to the first)."""
    gains = gains or [10] * len(vp_positions)
    vps = tuple(Viewpoint(np.asarray(p, float), yaw, g) for p, g in zip(vp_positions, gains))
    c = np.asarray(vp_positions[0], float) + (0.5, 0, 0)
    keys = np.floor(c / 0.1).astype(np.int64)[None]
    return Frontier(fid, keys, (keys + 0.5) * 0.1, c, vps)


def snap(m, p=START, frontiers=(), yaw=0.0, **kw):
    return PlannerSnapshot(0.0, pose(p, yaw), m.snapshot(), ROOM, frontiers=frontiers, **kw)


@pytest.fixture(scope="module")
def open_room():
    origins = [(1.5, 1.5, 1.0), (6.5, 6.5, 2.0), (6.5, 1.5, 1.0), (1.5, 6.5, 2.0), (4.0, 4.0, 3.0)]
    return scanned_map(room_boxes(wall=False), origins, n_rays=12000)


def test_registry_and_custom_planner():
    assert {"gain", "nearest", "random"} <= set(available_planners())
    with pytest.raises(PlanningError, match="available: .*gain"):
        make_planner("no-such-policy")

    class Hover:
        name = "hover-test"

        def plan(self, snapshot):
            return VelocityCommand.hover()

    register_planner("hover-test", lambda config: Hover(), overwrite=True)
    p = make_planner("hover-test")
    assert isinstance(p, Planner)
    assert p.plan(None) == VelocityCommand()
    with pytest.raises(PlanningError, match="already registered"):
        register_planner("hover-test", lambda config: Hover())
    register_planner("broken-test", lambda config: object(), overwrite=True)
    with pytest.raises(PlanningError, match="no plan"):
        make_planner("broken-test")
    with pytest.raises(PlanningError, match="seed"):
        PolicyConfig(seed=0)


def test_snapshot_is_immutable(open_room):
    s = snap(open_room, points=np.ones((4, 3)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.colliding = True
    with pytest.raises(ValueError):
        s.T_world_body[0, 3] = 5.0
    with pytest.raises(ValueError):
        s.points[0, 0] = 1.0
    np.testing.assert_allclose(s.position, START)
    with pytest.raises(PlanningError, match="Cuboid"):
        PlannerSnapshot(0.0, np.eye(4), open_room, omega=((0, 0, 0), (1, 1, 1)))


def test_no_frontiers_is_an_explicit_failure(open_room):
    r = make_planner("nearest", CFG).plan(snap(open_room))
    assert isinstance(r, PlanFailure) and not r and "no frontier" in r.reason


def test_nearest_tries_the_next_frontier_when_the_first_is_unplannable(room_map):
    fs = (frontier(1, [(3.95, 1.6, 1.0)]),  # nearest, but inside the wall: no path
          frontier(2, [(6.5, 1.5, 1.0)]),  # behind the wall: RRT* goes around
          frontier(3, [(1.5, 7.0, 3.0)]))
    planner = make_planner("nearest", CFG)
    r = planner.plan(snap(room_map, frontiers=fs))
    assert isinstance(r, Path) and r.frontier_id == 2
    np.testing.assert_allclose(r.goal, (6.5, 1.5, 1.0), atol=0.06)
    assert planner.checker.is_path_valid(r.waypoints)


@pytest.mark.parametrize("policy", ["gain", "nearest"])
def test_a_path_planned_in_flight_starts_with_the_motion_lead(open_room, policy):
    fs = (frontier(1, [(5.0, 1.5, 1.0)]),)
    v = np.array([0.0, 1.2, 0.0])  # flying +y while the goal lies +x
    planner = make_planner(policy, CFG)
    r = planner.plan(snap(open_room, frontiers=fs, velocity=v))
    assert isinstance(r, Path) and r.info["lead"]
    np.testing.assert_allclose(r.waypoints[0], START)
    np.testing.assert_allclose(r.waypoints[1], START + CFG.motion_lead * v)
    assert planner.checker.is_path_valid(r.waypoints)
    slow = make_planner(policy, CFG).plan(snap(open_room, frontiers=fs, velocity=v / 6))  # 0.2 m/s
    off = make_planner(policy, dataclasses.replace(CFG, motion_lead=0.0)).plan(snap(open_room, frontiers=fs,
                                                                                      velocity=v))
    for q in (slow, off):
        assert isinstance(q, Path) and not q.info["lead"] and len(q.waypoints) == 2


@pytest.mark.parametrize("policy", ["gain", "nearest"])
def test_a_drone_speeding_up_leads_by_its_command(open_room, policy):
    fs = (frontier(1, [(5.0, 1.5, 1.0)]),)
    measured, commanded = np.array([0.0, 0.2, 0.0]), np.array([0.0, 1.2, 0.0])  # still far below its command
    r = make_planner(policy, CFG).plan(snap(open_room, frontiers=fs, velocity=measured,
                                            commanded_velocity=commanded))
    assert isinstance(r, Path) and r.info["lead"]
    np.testing.assert_allclose(r.waypoints[1], START + CFG.motion_lead * commanded)
    # slowing down: the drone still moves at what it measures, and that leads
    q = make_planner(policy, CFG).plan(snap(open_room, frontiers=fs, velocity=commanded,
                                            commanded_velocity=measured))
    assert isinstance(q, Path)
    np.testing.assert_allclose(q.waypoints[1], START + CFG.motion_lead * commanded)


@pytest.mark.parametrize("policy", ["gain", "nearest"])
def test_a_drone_too_fast_to_turn_keeps_its_valid_path(room_map, policy):
    p = np.array([3.2, 3.0, 1.5])  # 0.65 m before the wall's face at x = 3.85
    first = (frontier(1, [(3.2, 1.2, 1.5)]),)
    later = (frontier(2, [(1.5, 5.0, 1.5)]),)  # the first target is gone: a new goal is due
    fast = np.array([1.5, 0.0, 0.0])  # toward the wall: neither 0.6 m nor 0.3 m ahead is valid
    planner = make_planner(policy, CFG)
    path = planner.plan(snap(room_map, p, first))
    assert isinstance(path, Path) and path.frontier_id == 1
    assert planner.plan(snap(room_map, p, later, velocity=fast)) is path
    new = make_planner(policy, CFG)
    np.testing.assert_array_equal(new.plan(snap(room_map, p, first)).waypoints, path.waypoints)
    r = new.plan(snap(room_map, p, later, velocity=fast / 5))  # slow enough to turn: the new goal
    assert isinstance(r, Path) and r.frontier_id == 2


@pytest.mark.parametrize("policy", ["gain", "nearest"])
def test_a_drone_too_fast_to_turn_keeps_a_path_clear_by_its_bare_radius(room_map, policy):
    p = np.array([3.2, 3.0, 1.5])
    fast = np.array([1.5, 0.0, 0.0])  # toward the wall: no lead is valid
    later = (frontier(2, [(1.5, 5.0, 1.5)]),)  # the first target is gone
    for beside, kept in ((3.55, True), (3.35, False)):  # a voxel 0.30 / 0.10 m beside the path
        planner = make_planner(policy, CFG)
        path = planner.plan(snap(room_map, p, (frontier(1, [(3.2, 1.2, 1.5)]),)))
        np.testing.assert_allclose(path.waypoints[:, 0], 3.2)  # straight down -y
        seen = (beside, 2.05, 1.55)  # a new obstacle voxel, within the 0.1 m margin of the path
        r = planner.plan(snap(room_map, p, later, velocity=fast, obstacles=[seen]))
        assert planner.checker.is_path_clear(path.waypoints, CFG.collision.radius) is kept
        assert (r is path) is kept


@pytest.mark.parametrize("policy", ["gain", "nearest"])
def test_a_new_path_whose_first_turn_the_drone_would_cut_is_not_taken(room_map, policy):
    p, v = np.array([2.9, 3.0, 1.5]), np.array([1.5, 0.0, 0.0])  # at full speed, 0.95 m before the wall's face
    flown = dataclasses.replace(CFG, rollout=FollowerConfig.without_slam())
    fs = (frontier(1, [(3.2, 1.2, 1.5)]),)
    planner = make_planner(policy, CFG)
    plain = planner.plan(snap(room_map, p, fs, velocity=v, commanded_velocity=v))
    assert isinstance(plain, Path) and plain.info["lead"]  # the half lead, then a 90° turn 0.65 m off the wall
    flight = rollout(flown.rollout, plain, p, v, 0.0)
    assert flight[:, 0].max() > 3.5 and not planner.checker.is_path_clear(flight, CFG.collision.radius)
    r = make_planner(policy, flown).plan(snap(room_map, p, fs, velocity=v, commanded_velocity=v))
    assert isinstance(r, PlanFailure) and "first turn" in r.reason
    slow = make_planner(policy, flown).plan(snap(room_map, p, fs, velocity=v / 6, commanded_velocity=v / 6))
    assert isinstance(slow, Path)
    # with a current path whose frontier has gone, and no new one it can fly, it keeps the current one
    planner = make_planner(policy, flown)
    old = planner.plan(snap(room_map, p, (frontier(2, [(1.5, 1.5, 1.5)]),)))
    assert isinstance(old, Path)
    assert planner.plan(snap(room_map, p, fs, velocity=v, commanded_velocity=v)) is old
    with pytest.raises(PlanningError, match="rollout_s"):
        PolicyConfig(rollout_s=float("nan"))


def test_the_frontier_policies_plan_with_the_path_margin():
    assert make_planner("nearest", CFG).collision_config().radius == pytest.approx(
        CFG.collision.radius + CFG.path_margin)
    assert make_planner("gain", GREEDY).collision_config().radius == CFG.collision.radius  # the first release's
    for bad in ({"motion_lead": -0.1}, {"lead_min_speed": float("nan")}, {"path_margin": float("inf")}):
        with pytest.raises(PlanningError, match=next(iter(bad))):
            PolicyConfig(**bad)
    m = scanned_map(room_boxes(), [(1.5, 1.5, 1.0)], n_rays=200)
    with pytest.raises(PlanningError, match="^velocity"):
        snap(m, velocity=(np.nan, 0, 0))
    with pytest.raises(PlanningError, match="^commanded_velocity"):
        snap(m, commanded_velocity=(0.0, 1.0))


def test_gain_weighs_gain_against_time(open_room):
    near_small = frontier(1, [(2.5, 1.5, 1.0)], gains=[5])
    far_big = frontier(2, [(6.5, 6.5, 1.0)], gains=[400])
    far_small = frontier(3, [(6.5, 1.5, 1.0)], gains=[5])
    planner = make_planner("gain", GREEDY)
    r = planner.plan(snap(open_room, frontiers=(near_small, far_big, far_small)))
    assert r.frontier_id == 2  # 400 / (7.1 m / 1.5 m/s) beats 5 / (1 m / 1.5 m/s)
    # the score is the FUEL ratio with the planned path length
    expected = 400 / (r.length / CFG.v_max + 0.0 / CFG.yaw_rate_max)
    assert r.info["score"] == pytest.approx(expected)
    r2 = make_planner("gain", GREEDY).plan(snap(open_room, frontiers=(near_small, far_small)))
    assert r2.frontier_id == 1


def test_yaw_change_costs_time(open_room):
    ahead = frontier(1, [(3.5, 1.5, 1.0)], gains=[20], yaw=0.0)
    behind = frontier(2, [(3.5, 1.5, 1.0)], gains=[20], yaw=np.pi)
    g = GainPlanner(GREEDY)
    s = snap(open_room, yaw=0.0, frontiers=(behind, ahead))
    ranked = g.rank(s, g.candidates(s))
    assert ranked[0].frontier_id == 1 and ranked[0].key > ranked[1].key


def test_keeps_the_path_while_valid_and_replans_when_it_is_not(open_room, room_map):
    fs = (frontier(7, [(6.5, 1.5, 1.0)]),)
    planner = make_planner("nearest", CFG)
    first = planner.plan(snap(open_room, frontiers=fs))
    assert first.info["method"] == "straight"
    assert planner.plan(snap(open_room, p=(2.0, 1.5, 1.0), frontiers=fs)) is first  # still valid: kept
    # a wall now stands across it (the map with the wall): replanned around it
    second = planner.plan(snap(room_map, p=(2.0, 1.5, 1.0), frontiers=fs))
    assert second is not first and second.info["method"] == "rrt*"
    # the frontier disappears (no frontier with its id or near its centroid): replanned elsewhere
    other = (frontier(8, [(1.5, 6.5, 2.0)]),)
    third = planner.plan(snap(room_map, p=(2.0, 1.5, 1.0), frontiers=other))
    assert third.frontier_id == 8
    # colliding: never keep the path
    assert planner.plan(snap(room_map, p=(2.0, 1.5, 1.0), frontiers=other, colliding=True)) is not third


def test_a_frontier_with_a_new_id_near_the_old_centroid_counts_as_the_same(open_room):
    planner = make_planner("nearest", CFG)
    first = planner.plan(snap(open_room, frontiers=(frontier(1, [(6.5, 1.5, 1.0)]),)))
    renamed = (frontier(99, [(6.4, 1.6, 1.0)]),)  # the cluster shrank and got a new id
    assert planner.plan(snap(open_room, p=(2.0, 1.5, 1.0), frontiers=renamed)) is first


def test_with_real_frontiers_and_viewpoints():
    m = scanned_map(room_boxes(), [(1.5, 1.5, 1.0)], n_rays=3000)
    ft = FrontierTracker()
    ft.update(m)
    fs = ft.frontiers
    assert len(fs) > 0
    for name in ("gain", "nearest"):
        planner = make_planner(name, CFG)
        r = planner.plan(snap(m, frontiers=fs))
        assert isinstance(r, Path), r
        target = [f for f in fs if f.id == r.frontier_id][0]
        assert any(np.linalg.norm(v.position - r.goal) <= 0.06 for v in target.viewpoints)
        assert planner.checker.is_path_valid(r.waypoints)


def test_random_walk_is_seeded_and_valid(open_room):
    a = make_planner("random", PolicyConfig(seed=5)).plan(snap(open_room))
    b = make_planner("random", PolicyConfig(seed=5)).plan(snap(open_room))
    c = make_planner("random", PolicyConfig(seed=6)).plan(snap(open_room))
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert not np.array_equal(a.waypoints, c.waypoints)
    planner = make_planner("random", PolicyConfig(seed=5))
    r = planner.plan(snap(open_room))
    assert planner.checker.is_path_valid(r.waypoints) and r.frontier_id is None


def test_the_documented_custom_planner_works(room_map):
    """The example of docs/planning.md: a user planner reusing FrontierPlanner's checker and RRT*."""
    from geoexplore.planning import FrontierPlanner

    class LargestFrontier:
        name = "largest"

        def __init__(self, config=None):
            self.helper = FrontierPlanner(config or PolicyConfig())

        def plan(self, snapshot):
            if not snapshot.frontiers:
                return VelocityCommand(vx=0.2, yaw_rate=0.2)
            checker = self.helper.bind(snapshot)
            f = max(snapshot.frontiers, key=lambda f: f.size)
            for vp in f.viewpoints:
                path = self.helper.plan_to(checker, snapshot.position, vp.position, vp.yaw, f.id)
                if path:
                    return path
            return PlanFailure(f"largest frontier {f.id} is unreachable")

    register_planner("largest-test", lambda config: LargestFrontier(config), overwrite=True)
    planner = make_planner("largest-test", CFG)
    assert planner.plan(snap(room_map)) == VelocityCommand(vx=0.2, yaw_rate=0.2)
    r = planner.plan(snap(room_map, frontiers=(frontier(4, [(6.5, 1.5, 1.0)]),)))
    assert isinstance(r, Path) and r.frontier_id == 4


def test_a_goal_reached_twice_is_not_chosen_again(open_room):
    """A frontier that its viewpoint cannot clear must not trap the drone (invalidate after each arrival)."""
    stubborn = frontier(1, [(2.5, 1.5, 1.0)])
    other = frontier(2, [(5.5, 5.5, 2.0)])
    planner = make_planner("nearest", CFG)
    at = np.array([2.5, 1.5, 1.0])
    assert planner.plan(snap(open_room, frontiers=(stubborn, other))).frontier_id == 1
    for _ in range(2):  # arrives, the frontier is still there, the loop asks for a new goal
        planner.invalidate()
        r = planner.plan(snap(open_room, p=at, frontiers=(stubborn, other)))
    assert r.frontier_id == 2


def test_gain_options_switch_and_tour(open_room):
    import dataclasses as dc

    small = frontier(1, [(3.5, 1.5, 1.0)], gains=[5])
    big = frontier(2, [(2.0, 4.0, 1.0)], gains=[500])
    switching = make_planner("gain", dc.replace(GREEDY, switch_factor=2.0))
    first = switching.plan(snap(open_room, frontiers=(small,)))
    assert first.frontier_id == 1
    assert switching.plan(snap(open_room, frontiers=(small,))) is first  # nothing better: kept
    assert switching.plan(snap(open_room, frontiers=(small, big))).frontier_id == 2  # 100x the gain: switch
    keeping = make_planner("gain", GREEDY)  # default: keep the target while it is valid and alive
    first = keeping.plan(snap(open_room, frontiers=(small,)))
    assert keeping.plan(snap(open_room, frontiers=(small, big))) is first

    fs = (frontier(1, [(6.5, 1.5, 1.0)]), frontier(2, [(2.5, 1.5, 1.0)]), frontier(3, [(4.5, 1.5, 1.0)]))
    touring = make_planner("gain", dc.replace(GREEDY, tour_frontiers=10))
    r = touring.plan(snap(open_room, frontiers=fs))
    assert r.frontier_id == 2 and "score" in r.info  # the tour from the drone visits x = 2.5 first


def test_open_tour_is_a_short_permutation():
    from geoexplore.planning.policies import open_tour

    rng = np.random.default_rng(0)
    P = rng.uniform(0, 10, (25, 3))
    order = open_tour(np.zeros(3), P)
    assert sorted(order.tolist()) == list(range(25))

    def length(o):
        return np.linalg.norm(np.diff(np.vstack([np.zeros(3), P[o]]), axis=0), axis=1).sum()

    assert length(order) <= length(np.argsort(np.linalg.norm(P, axis=1)))


def test_candidate_rows_reused_across_replans_equal_fresh_ones():
    """The per-frontier row cache: unchanged Frontier objects reuse their rows, changed ones are rebuilt."""
    from geoexplore.planning.scenes import cast, fibonacci_dirs

    boxes = room_boxes()
    m = scanned_map(boxes, [(1.5, 1.5, 1.0)], n_rays=3000)
    ft = FrontierTracker()
    ft.update(m)
    cached = make_planner("nearest", CFG)
    for o in [(2.0, 1.5, 1.0), (2.5, 2.0, 1.2), (2.5, 2.0, 1.2)]:
        fs = ft.frontiers
        a = cached.candidates(snap(m, frontiers=fs))
        b = make_planner("nearest", CFG).candidates(snap(m, frontiers=fs))
        assert len(a) > 0
        for name in ("frontier_id", "centroid", "position", "yaw", "gain"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        # the old per-viewpoint loop, as the reference
        k = CFG.viewpoints_per_frontier
        ref = [(f.id, v.position, v.yaw, v.gain) for f in fs for v in sorted(f.viewpoints, key=lambda v: -v.gain)[:k]]
        assert [int(i) for i in a.frontier_id] == [r[0] for r in ref]
        np.testing.assert_array_equal(a.position, np.array([r[1] for r in ref]).reshape(-1, 3))
        m.insert_scan(cast(o, fibonacci_dirs(3000), boxes), np.array(o))
        ft.update(m)
    assert cached._rows_cache.keys() == {int(f.id) for f in fs}


@pytest.mark.parametrize("policy, config", [("nearest", CFG), ("gain", CFG), ("gain", GREEDY)],
                         ids=["nearest", "gain-tour", "gain-greedy"])
def test_goals_the_planners_body_does_not_fit_at_do_not_use_up_the_rrt_budget(room_map, policy, config):
    # more wall-bound viewpoints than max_candidates (6), nearer than the one reachable viewpoint: each is
    # refused without an RRT* run, so the search goes on to the reachable one instead of failing every replan
    walled = tuple(frontier(i, [(3.95, y, 1.0)]) for i, y in enumerate((0.8, 1.2, 1.6, 2.0, 2.4, 2.8, 3.2), 1))
    reachable = frontier(8, [(1.5, 7.0, 3.0)])
    planner = make_planner(policy, config)
    r = planner.plan(snap(room_map, frontiers=walled + (reachable,)))
    assert isinstance(r, Path) and r.frontier_id == 8
    assert planner.checker.is_path_valid(r.waypoints)
    failed = make_planner(policy, config).plan(snap(room_map, frontiers=walled))
    assert isinstance(failed, PlanFailure) and "7 viewpoints skipped" in failed.reason


@pytest.mark.parametrize("policy, config", [("nearest", CFG), ("gain", CFG)], ids=["nearest", "gain-tour"])
def test_forgotten_visits_make_their_goals_candidates_again(room_map, policy, config):
    goal = frontier(1, [(1.5, 7.0, 3.0)])
    planner = make_planner(policy, config)
    for _ in range(config.max_visits):  # reached twice, its frontier still there: set aside
        planner._note_visit(np.array([1.5, 7.0, 3.0]))
    failed = planner.plan(snap(room_map, frontiers=(goal,)))
    assert isinstance(failed, PlanFailure) and "no frontier viewpoint left" in failed.reason
    assert planner.forget_visits() == 1 and planner.forget_visits() == 0
    r = planner.plan(snap(room_map, frontiers=(goal,)))
    assert isinstance(r, Path) and r.frontier_id == 1


def test_the_tour_is_built_over_the_goals_the_planners_body_fits_at(room_map):
    # the refused goal promises ten times the gain of the reachable one: left in the tour, it would push the
    # reachable cluster under min_gain_fraction (0.3) of the best and out of the tour, and the replan would fail
    tour_on_given_gains = dataclasses.replace(CFG, gain_model="cluster")
    walled = frontier(1, [(3.95, 1.2, 1.0)], gains=[100])
    reachable = frontier(2, [(1.5, 7.0, 3.0)], gains=[10])
    planner = make_planner("gain", tour_on_given_gains)
    r = planner.plan(snap(room_map, frontiers=(walled, reachable)))
    assert isinstance(r, Path) and r.frontier_id == 2
    failed = make_planner("gain", tour_on_given_gains).plan(snap(room_map, frontiers=(walled,)))
    assert isinstance(failed, PlanFailure) and "1 viewpoints skipped" in failed.reason
