"""The bumper against analytic boxes: contact, inside-solid, sweeping through thin walls."""

import math

import numpy as np
import pytest
import trimesh

from geoexplore.errors import SimError
from geoexplore.sim.collision import BodyShape, Bumper, CollisionWorld, first_collision, level_pose


def box_world(thin_wall_x=None):
    """Ground plane z=0 (open), a 2 m cube centred at (5, 0, 1), optionally a zero-thickness wall x = const."""
    ground = trimesh.Trimesh([[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], [[0, 1, 2], [0, 2, 3]])
    cube = trimesh.creation.box(extents=(2, 2, 2))
    cube.apply_translation((5, 0, 1))
    parts = [ground, cube]
    if thin_wall_x is not None:
        x = thin_wall_x
        parts.append(trimesh.Trimesh([[x, -5, 0], [x, 5, 0], [x, 5, 5], [x, -5, 5]], [[0, 1, 2], [0, 2, 3]]))
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="module")
def world():
    return CollisionWorld(box_world(thin_wall_x=-3.0))


def test_contact_matches_analytic_distance(world):
    bump = Bumper(world, BodyShape(radius=0.25))
    # distance from the cube face x=4 is 4 - x; contact iff that is < radius
    for x, expect in [(3.70, False), (3.76, True), (3.5, False), (4.0, True)]:
        assert bump.contact(level_pose((x, 0.0, 1.0), 0.0)) is expect, x
    # ground: z < radius touches
    assert bump.contact(level_pose((0, 0, 0.2), 0.0))
    assert not bump.contact(level_pose((0, 0, 0.3), 0.0))


def test_inside_solid_counts_as_collision(world):
    # the cube centre is 1 m from every face: fcl alone sees no triangle there
    centre = level_pose((5.0, 0.0, 1.0), 0.0)
    bump = Bumper(world, BodyShape(radius=0.25))
    bump._place(np.array([5.0, 0.0, 1.0]), 0.0)
    assert not world.touches(bump._body), "fcl should miss the inside case (that is why we test it)"
    assert bump.contact(centre)
    assert world.inside_solid([[5, 0, 1], [5, 0.5, 1.5], [7, 0, 1], [0, 0, 1]]).tolist() == [True, True, False, False]
    assert world.n_solids == 1  # the open ground plane and the thin wall have no inside


def test_clearance_is_exact_distance(world):
    d = world.clearance([[2.0, 0.0, 2.5], [5.0, 0.0, 3.0], [5.0, 0.0, 1.0]])
    np.testing.assert_allclose(d[:2], [math.hypot(2.0, 0.5), 1.0], atol=2e-3)
    assert d[2] == 0.0  # inside the cube


@pytest.mark.parametrize("dt", [0.05, 0.5, 5.0])
def test_sweep_never_tunnels_through_thin_wall(world, dt):
    bump = Bumper(world, BodyShape(radius=0.25))
    speed = 20.0  # far above the drone's limit: the sweep must hold regardless
    p0 = np.array([-1.0, 0.0, 1.0])
    p1 = p0 + np.array([-speed * dt, 0.0, 0.0])
    p, _, hit, frac = bump.sweep_xyz_yaw(p0, 0.0, p1, 0.0)
    if p1[0] > -3.0 + 0.25:
        assert not hit
    else:
        assert hit and 0 <= frac < 1
        assert p[0] > -3.0 + 0.25 - 1e-9  # stopped on the near side, not in contact
        assert p[0] < -3.0 + 0.25 + 0.05  # and close to the wall (bisection)
        assert not bump.contact(level_pose(p, 0.0))


def test_capsule_turning_into_wall():
    world = CollisionWorld(box_world())
    cap = Bumper(world, BodyShape(radius=0.1, kind="capsule", length=1.0))  # tips 0.6 m from centre along body y
    # facing +x, the span lies along world y; at x=3.5 the tips are 0.5 m from the cube face x=4
    assert not cap.contact(level_pose((3.5, 0.0, 1.0), 0.0))
    # turned by 90 deg, the span points at the cube and reaches x = 4.1
    assert cap.contact(level_pose((3.5, 0.0, 1.0), math.pi / 2))
    p, yaw, hit, frac = cap.sweep_xyz_yaw(np.array([3.5, 0.0, 1.0]), 0.0, np.array([3.5, 0.0, 1.0]), math.pi / 2)
    assert hit and 0 < yaw < math.pi / 2


def test_first_collision_reports_time_and_place(world):
    t = np.linspace(0, 4, 41)
    poses = np.array([level_pose((0.0 + 1.5 * ti, 0.0, 1.0), 0.0) for ti in t])  # hits the cube near x = 3.75
    hit = first_collision(Bumper(world), poses, t)
    assert hit is not None
    i, stamp, pos = hit
    assert abs(pos[0] - 3.75) < 0.02 and abs(stamp - 3.75 / 1.5) < 0.02
    assert first_collision(Bumper(world), poses[:20], t[:20]) is None


def test_bad_shapes():
    with pytest.raises(SimError, match="radius"):
        BodyShape(radius=0.0)
    with pytest.raises(SimError, match="kind"):
        BodyShape(kind="cube")
