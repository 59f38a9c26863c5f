"""Built-in patterns and trajectory fitting: inside Ω, collision-free, with the promised clearance."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import SimError
from geoexplore.geometry import Cuboid, Trajectory
from geoexplore.sim.collision import BodyShape, Bumper, CollisionWorld, first_collision, level_pose
from geoexplore.sim.fit import fit_trajectory
from geoexplore.sim.patterns import PATTERNS, PatternConfig, level_poses, pattern_trajectory, resample, velocity_yaw


def box_room(pillar=True):
    """A closed 8 x 8 x 4 m room (inward normals) with an optional 0.4 m pillar at (-1.5, -1.2)."""
    room = trimesh.creation.box(extents=(8, 8, 4))
    room.apply_translation((0, 0, 2))
    room.invert()
    parts = [room]
    if pillar:
        p = trimesh.creation.cylinder(radius=0.2, height=4, sections=24)
        p.apply_translation((-1.5, -1.2, 2))
        parts.append(p)
    mesh = trimesh.util.concatenate(parts)
    return SimpleNamespace(name="boxroom", mesh=mesh, omega=Cuboid((-4, -4, 0), (4, 4, 4)),
                           start_pose=level_pose((-0.5, 0.0, 1.0), 0.0))


@pytest.fixture(scope="module")
def room():
    w = box_room()
    return w, CollisionWorld(w.mesh)


@pytest.mark.parametrize("name", PATTERNS)
def test_pattern_inside_omega_and_free(room, name):
    world, cw = room
    cfg = PatternConfig(speed=0.6, duration_s=12.0, rate_hz=50.0, clearance=0.3)
    tr = pattern_trajectory(name, world, cfg, collision=cw)
    assert len(tr) == 601 and tr.timestamps[-1] == pytest.approx(12.0)
    assert world.omega.contains(tr.positions_xyz, margin=cfg.body.radius).all()
    # the promised clearance: a body fattened by it never touches the world along the path
    assert first_collision(Bumper(cw, BodyShape(cfg.body.radius + cfg.clearance - 1e-3)), tr.poses_se3) is None
    # constant speed along the path, level attitude
    v = np.linalg.norm(np.diff(tr.positions_xyz, axis=0), axis=1) * cfg.rate_hz
    assert np.median(v) == pytest.approx(cfg.speed, rel=0.05)
    np.testing.assert_allclose(tr.poses_se3[:, 2, :3], [[0, 0, 1]] * len(tr), atol=1e-12)
    if name == "orbit":  # heading towards the centre: body x is normal to the motion and points inward
        fwd = tr.poses_se3[1:-1, :2, 0]
        P = tr.positions_xyz[:, :2]
        vel = P[2:] - P[:-2]
        acc = P[2:] - 2 * P[1:-1] + P[:-2]
        assert np.abs(np.einsum("ij,ij->i", fwd, vel / np.linalg.norm(vel, axis=1)[:, None])).max() < 1e-3
        inward = np.einsum("ij,ij->i", fwd, acc)
        assert (inward > -1e-9).all() and inward.mean() > 0


def test_pattern_does_not_fit():
    w = box_room()
    w.omega = Cuboid((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5))
    with pytest.raises(SimError, match="too small"):
        pattern_trajectory("orbit", w, PatternConfig(clearance=0.4))
    with pytest.raises(SimError, match="unknown pattern"):
        pattern_trajectory("spiral", box_room())


def test_resample_slerp_and_velocity_yaw():
    t = np.array([0.0, 1.0])
    tr = Trajectory(t, level_poses(np.array([[0, 0, 0], [2, 0, 0.0]]), np.array([0.0, math.pi / 2])))
    mid = resample(tr, [0.5])
    np.testing.assert_allclose(mid.positions_xyz[0], [1, 0, 0])
    assert math.atan2(mid.poses_se3[0, 1, 0], mid.poses_se3[0, 0, 0]) == pytest.approx(math.pi / 4)
    tt = np.linspace(0, 10, 501)
    pos = np.column_stack([np.cos(tt), np.sin(tt), np.zeros_like(tt)])
    yaw = velocity_yaw(tt, pos, smooth_s=0.0, max_rate_deg_s=None)  # this circle turns at 57 deg/s
    np.testing.assert_allclose(np.unwrap(yaw)[5:-5], (tt + math.pi / 2)[5:-5], atol=1e-3)
    slow = velocity_yaw(tt, pos, smooth_s=0.0, max_rate_deg_s=90.0)  # under the cap: unchanged
    np.testing.assert_allclose(slow, yaw, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), cap=st.floats(10.0, 120.0))
def test_velocity_yaw_never_turns_faster_than_the_cap(seed, cap):
    # a slow random walk (EuRoC V1_01-like wobble) turns its velocity direction at hundreds of deg/s
    rng = np.random.default_rng(seed)
    t = np.arange(400) / 20.0
    pos = np.cumsum(rng.normal(0.0, 0.02, (400, 3)), axis=0)
    for smooth in (0.0, 0.5):
        yaw = velocity_yaw(t, pos, smooth_s=smooth, max_rate_deg_s=cap)
        assert np.all(np.abs(np.diff(yaw)) / np.diff(t) <= math.radians(cap) * (1 + 1e-9))
    with pytest.raises(SimError, match="max_rate_deg_s"):
        velocity_yaw(t, pos, max_rate_deg_s=0.0)


def _helix(n=600, radius=4.0):
    t = np.linspace(0, 30, n)
    pos = np.column_stack([radius * np.cos(t / 5), 1.5 * radius * np.sin(t / 5), 1.2 + 0.4 * np.sin(t)])
    # orientations in a foreign frame (EuRoC's IMU frame is rotated about x and y): a fixed tilt
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [0.3, -1.2, 0.0]).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pos
    return Trajectory(t + 1e9, T)


@pytest.mark.parametrize("heading", ["file", "velocity"])
def test_fit_trajectory_into_room(room, heading):
    world, cw = room
    tr = _helix()
    res = fit_trajectory(tr, world, clearance=0.3, heading=heading, collision=cw)
    out = res.trajectory
    np.testing.assert_array_equal(out.timestamps, tr.timestamps)
    assert res.transform.s < 1.0  # 8 x 12 m of helix had to shrink into the 8 x 8 m room
    assert world.omega.contains(out.positions_xyz, margin=0.25).all()
    assert first_collision(Bumper(cw, BodyShape(0.25 + 0.3 - 1e-3)), out.poses_se3) is None
    assert res.min_clearance >= 0.3 - 0.02
    # positions are the similarity of the input's
    np.testing.assert_allclose(res.transform.apply(tr.positions_xyz), out.positions_xyz, atol=1e-9)
    if heading == "file":  # relative rotations unchanged: the fit only turns about z
        rel_in = tr.poses_se3[0, :3, :3].T @ tr.poses_se3[-1, :3, :3]
        rel_out = out.poses_se3[0, :3, :3].T @ out.poses_se3[-1, :3, :3]
        np.testing.assert_allclose(rel_in, rel_out, atol=1e-9)
    else:
        np.testing.assert_allclose(out.poses_se3[:, 2, :3], [[0, 0, 1]] * len(out), atol=1e-12)
        fwd = out.poses_se3[:, :2, 0]
        v = np.gradient(out.positions_xyz[:, :2], out.timestamps, axis=0)
        cosang = np.einsum("ij,ij->i", fwd, v) / np.linalg.norm(v, axis=1)
        assert np.median(cosang) > 0.99


def test_fit_impossible_says_so():
    # Ω filled by a solid block: there is no free space at all
    block = trimesh.creation.box(extents=(8, 8, 4))
    block.apply_translation((0, 0, 2))
    w = SimpleNamespace(name="solid", mesh=block, omega=Cuboid((-4, -4, 0), (4, 4, 4)),
                        start_pose=level_pose((0, 0, 1), 0.0))
    with pytest.raises(SimError, match="cannot fit"):
        fit_trajectory(_helix(200), w, clearance=0.3)
    with pytest.raises(SimError, match="at least 2"):
        fit_trajectory(_helix(200).subset([0]), w)


@pytest.mark.shared_data
def test_fit_real_euroc_into_room(shared_data, room):
    from geoexplore.io import read_trajectory

    world, cw = room
    tr = read_trajectory(shared_data / "euroc_trajectories" / "V1_01_easy.txt", "tum")
    res = fit_trajectory(tr, world, clearance=0.3, heading="velocity", collision=cw)
    assert world.omega.contains(res.trajectory.positions_xyz, margin=0.25).all()
    assert first_collision(Bumper(cw, BodyShape(0.25)), res.trajectory.poses_se3[::5]) is None


@pytest.mark.parametrize("world_name", ["room", pytest.param("testworld", marks=pytest.mark.slow),
                                        pytest.param("maze", marks=pytest.mark.slow)])
def test_patterns_in_builtin_worlds(world_name):
    """Every pattern that fits a built-in world stays in Ω and clear of it; one that cannot fit says so."""
    from geoexplore.sim.collision import collision_world_for
    from geoexplore.sim.world import load_world

    world = load_world(world_name)
    cw = collision_world_for(world)
    cfg = PatternConfig(duration_s=8.0, rate_hz=50.0)
    made = 0
    for name in PATTERNS:
        try:
            tr = pattern_trajectory(name, world, cfg, collision=cw)
        except SimError as exc:
            assert "does not fit" in str(exc)
            continue
        made += 1
        assert world.omega.contains(tr.positions_xyz, margin=cfg.body.radius).all()
        assert first_collision(Bumper(cw, BodyShape(cfg.body.radius + cfg.clearance - 1e-3)), tr.poses_se3) is None
    assert made >= 1


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(-3.5, 3.5), st.floats(-3.5, 3.5), st.floats(0.3, 2.0)), min_size=1, max_size=6),
       st.sampled_from(["file", "velocity"]))
def test_fit_never_returns_a_colliding_trajectory(boxes, heading):
    """Invariant over random clutter: the fit is free with its clearance and inside Ω, or it says it cannot fit."""
    parts = [box_room(pillar=False).mesh]
    for x, y, s in boxes:
        b = trimesh.creation.box(extents=(s, s, 2 * s))
        b.apply_translation((x, y, s))
        parts.append(b)
    w = box_room(pillar=False)
    w.mesh = trimesh.util.concatenate(parts)
    cw = CollisionWorld(w.mesh)
    try:
        res = fit_trajectory(_helix(300, radius=2.0), w, clearance=0.2, heading=heading, collision=cw)
    except SimError as exc:
        assert "cannot fit" in str(exc)
        return
    out = res.trajectory
    assert w.omega.contains(out.positions_xyz, margin=0.25).all()
    assert first_collision(Bumper(cw, BodyShape(0.25 + 0.2 - 1e-3)), out.poses_se3) is None
