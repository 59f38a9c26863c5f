"""FUEL's global tour (geoexplore.planning.tour) and the ``gain`` policy built on it."""

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.mapping.frontiers import Frontier, FrontierTracker
from geoexplore.mapping.viewpoints import Viewpoint
from geoexplore.planning.policies import GainPlanner, PolicyConfig, make_planner
from geoexplore.planning.rrt_star import RRTStarConfig
from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map
from geoexplore.planning.snapshot import Path, PlannerSnapshot
from geoexplore.planning.tour import (
    _nearest_neighbour,
    leg_times,
    refine_viewpoints,
    solve_open_tour,
    tour_costs,
    tour_length,
)

CFG = PolicyConfig(rrt=RRTStarConfig(time_budget_s=None))


def pose(p, yaw=0.0):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def instance(seed, n, heading):
    rng = np.random.default_rng(seed)
    P = rng.uniform(0.0, 10.0, (n, 3))
    Y = rng.uniform(-np.pi, np.pi, n)
    start = rng.uniform(0.0, 10.0, 3)
    return tour_costs(start, float(rng.uniform(-np.pi, np.pi)), P, Y, 1.5, 1.0, consistency=0.3,
                      travel_heading=heading)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 30), heading=st.booleans())
def test_the_tour_visits_every_cluster_once_deterministically_and_beats_greedy(seed, n, heading):
    D = instance(seed, n, heading)
    order = solve_open_tour(D)
    assert sorted(order.tolist()) == list(range(n))  # every cluster exactly once
    np.testing.assert_array_equal(order, solve_open_tour(D.copy()))  # deterministic
    if n >= 1:
        greedy = _nearest_neighbour(D) - 1
        assert tour_length(D, order) <= tour_length(D, greedy) + 1e-9


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), heading=st.booleans())
def test_small_tours_are_optimal(seed, n, heading):
    D = instance(seed, n, heading)
    best = min(tour_length(D, p) for p in itertools.permutations(range(n)))
    assert tour_length(D, solve_open_tour(D)) == pytest.approx(best)
    # the heuristic is never worse than greedy on the same instance either
    heur = solve_open_tour(D, exact_max=0)
    assert sorted(heur.tolist()) == list(range(n))
    assert tour_length(D, heur) <= tour_length(D, _nearest_neighbour(D) - 1) + 1e-9


def test_leg_times_and_costs():
    p0, p1 = np.zeros((1, 3)), np.array([[3.0, 0.0, 0.0]])
    # FUEL: the slower of translation and rotation
    assert leg_times(p0, [0.0], p1, [np.pi / 2], 1.5, 1.0)[0, 0] == pytest.approx(2.0)
    assert leg_times(p0, [0.0], p1, [np.pi], 1.5, 1.0)[0, 0] == pytest.approx(np.pi)
    # heading along the travel: turn to the bearing (0), fly, turn to the viewpoint's yaw
    assert leg_times(p0, [np.pi / 2], p1, [np.pi / 2], 1.5, 1.0, True)[0, 0] == pytest.approx(2.0 + np.pi)
    D = tour_costs(np.zeros(3), 0.0, np.array([[3.0, 0, 0], [0, 3.0, 0]]), [0.0, 0.0], consistency=1.0)
    assert D.shape == (3, 3) and (D[:, 0] == 0).all() and (np.diag(D) == 0).all()
    assert D[0, 2] == pytest.approx(2.0 + np.pi / 2)  # 3 m at 1.5 m/s plus the turn away from the heading
    with pytest.raises(PlanningError, match="positions"):
        tour_costs(np.zeros(3), 0.0, np.zeros((2, 2)), [0.0, 0.0])
    with pytest.raises(PlanningError, match="square"):
        solve_open_tour(np.zeros((2, 3)))
    with pytest.raises(PlanningError, match="finite"):
        solve_open_tour(np.full((3, 3), np.nan))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sizes=st.lists(st.integers(1, 4), min_size=1, max_size=3),
       with_end=st.booleans())
def test_refinement_finds_the_cheapest_chain(seed, sizes, with_end):
    rng = np.random.default_rng(seed)
    layers = [(rng.uniform(0, 8, (k, 3)), rng.uniform(-np.pi, np.pi, k)) for k in sizes]
    start, yaw0 = rng.uniform(0, 8, 3), 0.3
    end = (rng.uniform(0, 8, 3), 1.0) if with_end else None
    pick = refine_viewpoints(start, yaw0, layers, 1.5, 1.0, end, travel_heading=True)

    def chain(ix):
        P = [start] + [layers[i][0][j] for i, j in enumerate(ix)]
        Y = [yaw0] + [layers[i][1][j] for i, j in enumerate(ix)]
        if end is not None:
            P.append(end[0])
            Y.append(end[1])
        return sum(leg_times(P[i][None], [Y[i]], P[i + 1][None], [Y[i + 1]], 1.5, 1.0, True)[0, 0]
                   for i in range(len(P) - 1))

    best = min(chain(ix) for ix in itertools.product(*[range(k) for k in sizes]))
    assert chain(pick) == pytest.approx(best)


def frontier(fid, vp_positions, size=1, yaw=0.0):
    """A hand-made cluster of ``size`` voxels beside its first viewpoint (+x), viewpoints facing +x."""
    vps = tuple(Viewpoint(np.asarray(p, float), yaw, 10) for p in vp_positions)
    c = np.asarray(vp_positions[0], float) + (0.5, 0, 0)
    keys = np.floor(c / 0.1).astype(np.int64)[None] + np.arange(size)[:, None] * np.array([[0, 0, 1]])
    return Frontier(fid, keys, (keys + 0.5) * 0.1, c, vps)


@pytest.fixture(scope="module")
def open_room():
    origins = [(1.5, 1.5, 1.0), (6.5, 6.5, 2.0), (6.5, 1.5, 1.0), (1.5, 6.5, 2.0), (4.0, 4.0, 3.0)]
    return scanned_map(room_boxes(wall=False), origins, n_rays=12000)


def snap(m, p, frontiers, yaw=0.0):
    return PlannerSnapshot(0.0, pose(p, yaw), m.snapshot(), ROOM, frontiers=frontiers)


def test_gain_flies_the_first_leg_of_the_tour_and_commits_to_it(open_room):
    """Three clusters along a line: the tour from the drone starts with the nearest, even though
    the others are as valuable (cluster gains, so the hand-made viewpoints' gains count)."""
    cfg = dataclasses.replace(CFG, gain_model="cluster", min_gain_fraction=0.0, commit_fraction=0.5)
    fs = (frontier(1, [(6.5, 1.5, 1.0)], 10), frontier(2, [(2.5, 1.5, 1.0)], 10),
          frontier(3, [(4.5, 1.5, 1.0)], 10))
    planner = make_planner("gain", cfg)
    r = planner.plan(snap(open_room, (1.5, 1.5, 1.0), fs))
    assert isinstance(r, Path) and r.frontier_id == 2 and r.info["tour_rank"] == 0
    assert r.info["tour_clusters"] == 3
    # the target shrank to 6 of its 10 voxels (new id, same place): still committed
    shrunk = (fs[0], frontier(20, [(2.45, 1.5, 1.0)], 6), fs[2])
    assert planner.plan(snap(open_room, (1.8, 1.5, 1.0), shrunk)) is r
    # below half of it left: done, a new tour is planned (a new path)
    mostly_gone = (fs[0], frontier(21, [(2.45, 1.5, 1.0)], 4), fs[2])
    r2 = planner.plan(snap(open_room, (1.8, 1.5, 1.0), mostly_gone))
    assert r2 is not r
    # same input, same answer (seeded RRT*, deterministic tour)
    a = make_planner("gain", cfg).plan(snap(open_room, (1.5, 1.5, 1.0), fs))
    np.testing.assert_array_equal(a.waypoints, r.waypoints)


def test_small_clusters_wait_while_big_ones_exist(open_room):
    cfg = dataclasses.replace(CFG, gain_model="cluster", min_gain_fraction=0.3)
    near_small = frontier(1, [(2.5, 1.5, 1.0)], 1)
    far_big = frontier(2, [(6.5, 6.5, 1.0)], 640)  # gain 10 scaled by 640 / 64
    r = make_planner("gain", cfg).plan(snap(open_room, (1.5, 1.5, 1.0), (near_small, far_big)))
    assert r.frontier_id == 2 and r.info["gain"] == pytest.approx(100.0)
    r = make_planner("gain", dataclasses.replace(cfg, min_gain_fraction=0.0)).plan(
        snap(open_room, (1.5, 1.5, 1.0), (near_small, far_big)))
    assert r.frontier_id == 1  # without the filter the tour takes the near one on its way


def test_visible_gain_counts_what_the_camera_sees():
    """On a real map and real frontiers: a viewpoint turned away from the unexplored space sees
    (almost) nothing of it, the same viewpoint facing it sees much."""
    m = scanned_map(room_boxes(), [(1.5, 1.5, 1.0)], n_rays=3000)
    ft = FrontierTracker()
    ft.update(m)
    s = PlannerSnapshot(0.0, pose((1.5, 1.5, 1.0)), m.snapshot(), ROOM, frontiers=ft.frontiers)
    g = GainPlanner(CFG)
    cands = g.candidates(s)
    assert len(cands) > 0 and (cands.gain >= 0).all()
    i = int(np.argmax(cands.gain))
    turned = dataclasses.replace(cands, yaw=cands.yaw + np.pi)
    assert g.visible_gains(s, turned)[i] < 0.5 * cands.gain[i]
    r = g.plan(s)
    assert isinstance(r, Path) and g.checker.is_path_valid(r.waypoints)


def test_policy_config_rejects_bad_tour_settings():
    for kw in ({"gain_model": "volume"}, {"refine_clusters": 0}, {"commit_fraction": 1.5},
               {"min_gain_fraction": -0.1}, {"consistency": -1.0}, {"visible_targets": 0}):
        with pytest.raises(PlanningError):
            PolicyConfig(**kw)
