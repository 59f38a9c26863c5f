"""CollisionChecker: fcl against an independent distance computation, unknown-space rule, incremental updates."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import PlanningError
from geoexplore.geometry.cuboid import Cuboid
from geoexplore.mapping.occupancy import OccupancyMap
from geoexplore.planning.collision import CollisionChecker, CollisionConfig
from geoexplore.planning.scenes import ROOM, cast, fibonacci_dirs, room_boxes, scanned_map

R = 0.25


def one_voxel_map(center=(2.05, 2.05, 2.05)):
    """A map whose only occupied voxel is the one holding ``center``; the ray to it is free."""
    m = OccupancyMap(0.1, ROOM)
    m.insert_scan(np.array([center]), np.array([1.0, 1.0, 1.0]), max_range=10.0)
    return m


def test_bad_config_and_unbound_use():
    with pytest.raises(PlanningError, match="radius"):
        CollisionConfig(radius=0.0)
    with pytest.raises(PlanningError, match="too small"):
        CollisionChecker(Cuboid((0, 0, 0), (0.4, 5, 5)))
    c = CollisionChecker(ROOM)
    with pytest.raises(PlanningError, match="update"):
        c.is_state_valid((1, 1, 1))


def test_sphere_against_one_voxel_is_exact():
    m = one_voxel_map()
    c = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0))
    # the voxel spans [2.0, 2.1]^3: a body centre must stay more than R from that box
    assert not c.is_state_valid((2.05, 2.05, 2.05))
    assert not c.is_state_valid((2.1 + R - 0.01, 2.05, 2.05))
    assert c.is_state_valid((2.1 + R + 0.01, 2.05, 2.05))
    # diagonal from the box corner: Euclidean, not a cube
    d = (R + 0.01) / np.sqrt(3)
    assert c.is_state_valid((2.1 + d, 2.1 + d, 2.1 + d))
    d = (R - 0.01) / np.sqrt(3)
    assert not c.is_state_valid((2.1 + d, 2.1 + d, 2.1 + d))


def test_bounds_keep_the_whole_body_inside_omega():
    m = one_voxel_map()
    c = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0))
    assert c.is_state_valid((R + 0.01, 4, 2))
    assert not c.is_state_valid((R - 0.01, 4, 2))
    assert not c.is_state_valid((4, 4, 4.0 - R + 0.01))
    assert not c.is_motion_valid((1, 1, 1), (9, 1, 1))


def test_motion_through_a_voxel_is_invalid_and_around_it_valid():
    m = one_voxel_map()
    c = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0))
    assert not c.is_motion_valid((1.0, 2.05, 2.05), (3.0, 2.05, 2.05))
    assert c.is_motion_valid((1.0, 2.05, 2.5), (3.0, 2.05, 2.5))
    # both ends free, the voxel between two 0.1 m samples still blocks (the sweep is tested)
    assert not c.is_motion_valid((2.05, 1.0, 2.05), (2.05, 3.0, 2.05))


def test_a_path_clear_at_the_bare_radius_but_not_with_the_margin():
    m = one_voxel_map()  # the voxel spans [2.0, 2.1]^3
    wide = CollisionChecker(ROOM, CollisionConfig(radius=R + 0.1)).update(m, (1.0, 1.0, 1.0))
    past = [(1.0, 2.05, 2.4), (3.0, 2.05, 2.4)]  # 0.3 m above the voxel's top face
    assert not wide.is_path_valid(past)
    assert wide.is_path_clear(past, R) and not wide.is_path_clear(past, 0.31)
    assert not wide.is_path_clear([(1.0, 2.05, 2.05), (3.0, 2.05, 2.05)], R)  # through it
    assert not wide.is_path_clear([(2.05, 2.05, 2.3), (2.05, 2.05, 2.3)], R)  # a point at 0.2 m
    assert not wide.is_path_clear([(1.0, 1.0, 1.0), (1.0, 1.0, 3.9)], R)  # out of Ω at the top
    for bad in (0.0, R + 0.2):
        with pytest.raises(PlanningError, match="radius"):
            wide.is_path_clear(past, bad)


def test_unknown_space_rule():
    m = one_voxel_map()  # known free only along the ray from (1,1,1) to the voxel
    drone = np.array([1.0, 1.0, 1.0])
    near_unknown = drone + (0.0, 0.0, 0.8)
    far_unknown = np.array([6.0, 6.0, 2.0])
    on_ray = drone + 0.5 * (np.array([2.05, 2.05, 2.05]) - drone)
    assert m.state_at(near_unknown[None])[0] == -1 and m.state_at(on_ray[None])[0] == 0

    # the body centre rule alone (unknown_clearance=0)
    c = CollisionChecker(ROOM, CollisionConfig(unknown_horizon=2.0, unknown_clearance=0.0)).update(m, drone)
    assert c.is_state_valid(drone)  # the drone's own ball is free although unknown around it
    assert not c.is_state_valid(near_unknown)
    assert c.is_state_valid(on_ray)
    assert c.is_state_valid(far_unknown)  # optimistic beyond the horizon
    assert not c.is_motion_valid(drone, near_unknown)

    strict = CollisionChecker(ROOM, CollisionConfig(unknown_horizon=None, unknown_clearance=0.0)).update(m, drone)
    assert not strict.is_state_valid(far_unknown)
    assert strict.is_state_valid(on_ray)

    # the default also wants the body's surface known: a one-voxel-wide free ray is not enough
    default = CollisionChecker(ROOM).update(m, drone)
    assert not default.is_state_valid(on_ray) and default.is_state_valid(drone)
    assert default.is_state_valid(far_unknown)

    lax = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, drone)
    assert lax.is_state_valid(near_unknown) and lax.is_motion_valid(drone, near_unknown)


@pytest.fixture(scope="module")
def lax_checker(room_map):
    return CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(room_map.snapshot(), (1.5, 1.5, 1))


@pytest.fixture(scope="module")
def safe_checker(room_map):
    return CollisionChecker(ROOM).update(room_map.snapshot(), (1.5, 1.5, 1.0))


@settings(max_examples=150, deadline=None)
@given(st.tuples(st.floats(0.3, 7.7), st.floats(0.3, 7.7), st.floats(0.3, 3.7)))
def test_fcl_agrees_with_the_maps_distance_field(room_map, lax_checker, p):
    """fcl (sphere vs OcTree) against mapping's independent exact voxel-box distance."""
    p = np.array(p)
    c = lax_checker
    d = room_map.distance_to_obstacle(p[None], unknown_is_obstacle=False, max_distance=1.0)[0]
    if abs(d - R) < 1e-3:
        return  # a tie at the inflated surface
    assert c.is_state_valid(p) == (d > R)


def test_a_body_in_well_observed_space_is_valid_with_the_default_clearance(safe_checker):
    assert safe_checker.is_state_valid((1.5, 1.5, 1.0))
    assert safe_checker.is_motion_valid((1.5, 1.5, 1.0), (2.5, 2.5, 1.5))


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.floats(0.3, 7.7), st.floats(0.3, 7.7), st.floats(0.3, 3.7)),
       st.tuples(st.floats(0.3, 7.7), st.floats(0.3, 7.7), st.floats(0.3, 3.7)))
def test_a_valid_motion_has_only_valid_states(room_map, safe_checker, p, q):
    c = safe_checker
    if c.is_motion_valid(p, q):
        S = c.motion_samples(p, q)
        assert np.all(np.linalg.norm(np.diff(S, axis=0), axis=1) <= 0.1 + 1e-9)
        assert c.are_states_valid(S).all()
    else:  # invalid: some sample is invalid, or the body sweeps an occupied voxel between samples
        S = c.motion_samples(p, q)
        if c.are_states_valid(S).all():
            d = room_map.distance_to_obstacle(np.linspace(p, q, 20 * len(S)), max_distance=1.0)
            assert d.min() <= R + 1e-3


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.floats(0.3, 7.7), st.floats(0.3, 7.7), st.floats(0.3, 3.7)),
       st.tuples(st.floats(0.3, 7.7), st.floats(0.3, 7.7), st.floats(0.3, 3.7)), st.floats(0.05, 1.0))
def test_a_valid_path_is_clear_for_any_smaller_body(room_map, safe_checker, p, q, shrink):
    c = safe_checker
    r = R * shrink
    if c.is_path_valid([p, q]):
        assert c.is_path_clear([p, q], r)
    if c.is_path_clear([p, q], r):  # clear for a body is clear for a smaller one, and fcl is exact
        assert c.is_path_clear([p, q], 0.5 * r)
        d = room_map.distance_to_obstacle(np.linspace(p, q, 200), unknown_is_obstacle=False, max_distance=1.0)
        assert d.min() > r - 0.01


def test_incremental_update_equals_a_fresh_checker():
    boxes = room_boxes(wall=False)
    m = scanned_map(boxes, [(2.0, 2.0, 1.5)], n_rays=4000)
    rng = np.random.default_rng(0)
    inc = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m.snapshot(), (2, 2, 1.5))
    # a box appears in the room (new occupied voxels), then a second scan frees some voxels
    boxes2 = boxes + [((3.0, 3.0, 0.0), (3.6, 3.6, 1.2))]
    m.insert_scan(cast((5.0, 5.0, 1.0), fibonacci_dirs(4000), boxes2), np.array([5.0, 5.0, 1.0]))
    for _ in range(3):  # repeated misses clear occupied voxels on the rays (log-odds)
        m.insert_scan(cast((2.0, 6.0, 2.0), fibonacci_dirs(3000), boxes), np.array([2.0, 6.0, 2.0]))
    inc.update(m.snapshot(), (2, 2, 1.5))
    assert inc.stats["added"] > 0
    fresh = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m.snapshot(), (2, 2, 1.5))
    P = rng.uniform((0.3, 0.3, 0.3), (7.7, 7.7, 3.7), (400, 3))
    np.testing.assert_array_equal(inc.are_states_valid(P), fresh.are_states_valid(P))
    assert not fresh.is_state_valid((3.3, 3.3, 0.6))


def test_nearest_valid_steps_out_of_an_inflated_voxel():
    m = one_voxel_map()
    c = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0))
    p = np.array([2.1 + 0.15, 2.05, 2.05])
    assert not c.is_state_valid(p)
    q = c.nearest_valid(p, 0.6)
    assert q is not None and c.is_state_valid(q) and np.linalg.norm(q - p) <= 0.6 + 1e-9


def test_delta_updates_from_last_scan_match_a_full_read():
    """With the live map and consecutive versions, only each scan's changed voxels are applied."""
    boxes = room_boxes()
    m = OccupancyMap(0.1, ROOM)
    cfg = CollisionConfig(unknown_is_obstacle=False)
    inc = CollisionChecker(ROOM, cfg)
    origins = [(1.5, 1.5, 1.0), (6.5, 1.5, 1.0), (2.0, 6.5, 2.0), (1.6, 1.5, 1.1), (6.0, 6.5, 1.0)]
    for o in origins:
        m.insert_scan(cast(o, fibonacci_dirs(2500), boxes), np.array(o))
        inc.update(m, o, map_version=m.scan_count)
    fresh = CollisionChecker(ROOM, cfg).update(m.snapshot(), origins[-1])
    np.testing.assert_array_equal(inc._keys, fresh._keys)
    P = np.random.default_rng(1).uniform((0.3, 0.3, 0.3), (7.7, 7.7, 3.7), (300, 3))
    np.testing.assert_array_equal(inc.are_states_valid(P), fresh.are_states_valid(P))


def test_a_drone_can_leave_a_fresh_start_seen_by_one_forward_camera_scan():
    """The surface probes beside and above the drone are never visible to its forward camera."""
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.mapping.synthetic import BoxRoom, depth_scan

    room = BoxRoom(np.zeros(3), np.array([8.0, 8.0, 4.0]), np.zeros((0, 2, 3)))
    T_wb = np.eye(4)
    T_wb[:3, 3] = (1.0, 4.0, 1.5)  # facing +x
    T_wc = T_wb @ T_BODY_CAM
    m = OccupancyMap(0.1, ROOM)
    m.insert_scan(depth_scan(room, T_wc, 20000, np.random.default_rng(0)), T_wc[:3, 3], max_range=10.0)
    c = CollisionChecker(ROOM).update(m, T_wb[:3, 3])
    assert c.is_motion_valid(T_wb[:3, 3], (2.5, 4.0, 1.5))  # straight ahead, in view
    assert not c.is_motion_valid(T_wb[:3, 3], (1.0, 2.5, 1.5))  # sideways: never observed


def test_log_updates_every_few_scans_match_a_full_read():
    """Snapshots several scans apart (the exploration loop's case), and a map cleared in between."""
    from geoexplore.planning.collision import _pack_chunked

    boxes = room_boxes()
    m = OccupancyMap(0.1, ROOM)
    cfg = CollisionConfig(unknown_is_obstacle=False)
    inc = CollisionChecker(ROOM, cfg)
    rng = np.random.default_rng(3)
    origins = [(1.5, 1.5, 1.0), (6.5, 1.5, 1.0), (2.0, 6.5, 2.0), (1.6, 1.5, 1.1), (6.0, 6.5, 1.0), (4.0, 4.0, 2.5),
               (3.0, 2.0, 1.5), (5.5, 5.0, 2.0)]
    P = rng.uniform((0.3, 0.3, 0.3), (7.7, 7.7, 3.7), (300, 3))
    for step, o in enumerate(origins):
        # noisy scans, so voxels also turn free again between the updates
        pts = cast(o, fibonacci_dirs(1500), boxes) + rng.normal(0, 0.05, (1500, 3))
        m.insert_scan(pts, np.array(o))
        if step == 5:
            m.clear()
            m.insert_scan(pts, np.array(o))
        if step % 3 == 2 or step == len(origins) - 1:
            inc.update(m.snapshot(), o, map_version=m.scan_count)
            fresh = CollisionChecker(ROOM, cfg).update(m.snapshot(), o)
            np.testing.assert_array_equal(inc._keys, fresh._keys)
            np.testing.assert_array_equal(inc._keys, np.sort(_pack_chunked(m.occupied_keys())))
            np.testing.assert_array_equal(inc.are_states_valid(P), fresh.are_states_valid(P))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(*[st.integers(-(1 << 15), (1 << 15) - 1)] * 3), min_size=1, max_size=40))
def test_chunked_keys_round_trip_and_group_by_chunk(idx):
    from geoexplore.planning.collision import _CHUNK_BITS, _chunk_of, _pack_chunked, _unpack_chunked

    K = np.array(idx, dtype=np.int64)
    keys = _pack_chunked(K)
    np.testing.assert_array_equal(_unpack_chunked(keys), K)
    # sorted keys: by chunk (x, y, z), then by voxel (x, y, z): the order of the tuples (chunk, voxel)
    ref = sorted(range(len(K)), key=lambda i: (tuple(K[i] >> _CHUNK_BITS), tuple(K[i])))
    assert np.array_equal(np.sort(keys), keys[ref])
    assert len(np.unique(_chunk_of(keys))) == len({tuple(c) for c in (K >> _CHUNK_BITS).tolist()})


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), full_resync=st.booleans())
def test_added_obstacles_stay_when_the_map_clears_them(seed, full_resync):
    """Sticky voxels block like occupied ones, and neither a scan's delta nor a full re-read frees them."""
    rng = np.random.default_rng(seed)
    m = one_voxel_map()
    c = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0), m.scan_count)
    sticky = rng.integers((15, 15, 10), (70, 70, 35), (int(rng.integers(1, 6)), 3))
    assert c.add_obstacles(sticky) == len(np.unique(sticky, axis=0))
    assert c.add_obstacles(sticky) == 0  # already there
    centres = (sticky + 0.5) * 0.1
    assert not c.are_states_valid(centres).any()
    # rays through the sticky voxels and through the one occupied voxel, ending beyond their range
    # (OctoMap's rule: clear up to the range, mark nothing): the map frees them all
    origin = np.array([0.5, 0.5, 0.5])
    for end in np.vstack([centres, [[2.05, 2.05, 2.05]]]):
        d = float(np.linalg.norm(end - origin))
        for _ in range(6):
            m.insert_scan((origin + (end - origin) * (d + 2.0) / d)[None], origin, max_range=d + 1.0)
    assert m.count_occupied() == 0 and (m.state_at(centres) == 0).all()
    version = None if full_resync else m.scan_count
    c.update(m, (1.0, 1.0, 1.0), version)
    assert not c.are_states_valid(centres).any()
    fresh = CollisionChecker(ROOM, CollisionConfig(unknown_is_obstacle=False)).update(m, (1.0, 1.0, 1.0))
    assert fresh.are_states_valid(centres).all()
