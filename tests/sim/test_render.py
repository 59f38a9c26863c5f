"""Renderers: exact pinhole projection, GL/ray agreement, depth vs ground truth, lifecycle, fallback."""

import json
import logging

import numpy as np
import pytest

from geoexplore.errors import SimError
from geoexplore.geometry import ARDRONE_FRONT, EUROC_CAM0, Cuboid, invert, make_T, transform_points
from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix
from geoexplore.sim import load_world, make_renderer
from geoexplore.sim.render_gl import GLRenderer
from geoexplore.sim.render_ray import RayRenderer
from geoexplore.sim.renderer import RenderedFrame, Renderer, camera_profile


@pytest.fixture(scope="module")
def gl_of():
    """``gl_of(name)``: a GL renderer of a built-in world, shared by the tests of this module."""
    made = {}

    def get(name):
        if name not in made:
            made[name] = make_renderer(load_world(name), ARDRONE_FRONT, backend="gl")
        return made[name]

    yield get
    for r in made.values():
        r.close()


@pytest.fixture(scope="module")
def room_gl(gl_of):
    return gl_of("room")


@pytest.fixture(scope="module")
def room(room_gl):
    return room_gl.world


def cam_at(x, y, z, yaw):
    return make_T(yaw_matrix(yaw), [x, y, z]) @ T_BODY_CAM


def test_frame_types_and_protocol(room, room_gl):
    assert isinstance(room_gl, Renderer)
    f = room_gl.render(room.start_pose @ T_BODY_CAM)
    assert isinstance(f, RenderedFrame)
    assert f.grey.shape == (360, 640) and f.grey.dtype == np.uint8
    assert f.depth.shape == (360, 640) and f.depth.dtype == np.float32
    assert (f.depth > 0).all()  # a closed room: every pixel sees a surface
    assert f.depth.max() < 12.0
    assert f.grey.std() > 20  # textured, not flat


def test_sky_has_zero_depth(gl_of):
    f = gl_of("testworld").render(cam_at(-22, -2, 1.0, 0.0))
    top = f.depth[:20]
    assert (top == 0).mean() > 0.5 and f.grey[:20].mean() > 60  # textured sky, no depth
    assert (f.depth[-20:] > 0).all()  # the ground below the horizon


@pytest.fixture(scope="module")
def wall_world(tmp_path_factory):
    """A single slanted wall (yaw 0.35) 4 m in front of the start, no sky: analytic depth per pixel."""
    spec = {
        "name": "wall",
        "omega": {"lo": [-2, -6, -3], "hi": [3, 6, 3]},
        "start": {"position": [0, 0, 0], "yaw": 0.0},
        "sky": None,
        "objects": [{"type": "box", "center": [4.5, 0.3, 0.2], "size": [1.0, 3.0, 2.0], "yaw": 0.35,
                     "texture": "poster"}],
    }
    p = tmp_path_factory.mktemp("wall") / "wall.json"
    p.write_text(json.dumps(spec))
    return load_world(p)


def _analytic_wall(world, camera, T_world_cam):
    """Depth and coverage of the wall's camera-facing face at every pixel centre (OpenCV convention)."""
    box = world.solids[0]
    R = yaw_matrix(box.yaw)
    n = -R[:, 0]  # the face towards the camera
    c = np.asarray(box.center) + n * box.size[0] / 2
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    rays_c = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    rays_w = rays_c @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    Z = ((c - o) @ n) / (rays_w @ n)
    p = o + Z[..., None] * rays_w
    local = (p - c) @ R
    covered = (np.abs(local[..., 1]) <= box.size[1] / 2) & (np.abs(local[..., 2]) <= box.size[2] / 2)
    # distance of each pixel centre's hit to the face border, in pixels (to skip exact-edge pixels)
    margin_m = np.minimum(box.size[1] / 2 - np.abs(local[..., 1]), box.size[2] / 2 - np.abs(local[..., 2]))
    return Z, covered, np.abs(margin_m) * camera.fx / Z


@pytest.mark.parametrize("backend", ["gl", "ray"])
@pytest.mark.parametrize("camera", [ARDRONE_FRONT, EUROC_CAM0.undistorted()], ids=["ardrone", "euroc"])
def test_projection_matches_K_at_pixel_centres(wall_world, backend, camera):
    T = cam_at(0.0, 0.0, 0.0, 0.05) @ make_T(np.eye(3), [0.01, -0.02, 0.0])
    with make_renderer(wall_world, camera, backend=backend) as r:
        f = r.render(T)
    Z, covered, edge_px = _analytic_wall(wall_world, camera, T)
    clear = edge_px > 0.02  # pixel centres not within 1/50 px of the face border
    got = f.depth > 0
    assert np.array_equal(got[clear], covered[clear])
    inner = covered & (edge_px > 1.5)
    assert inner.sum() > 10000
    assert np.allclose(f.depth[inner], Z[inner], rtol=2e-5)


def _silhouette_mask(*depths):
    """Pixels within one pixel of a depth discontinuity (or of a sky/surface border) in any image."""
    from scipy.ndimage import binary_dilation

    edge = np.zeros(depths[0].shape, bool)
    for d in depths:
        d = d.astype(np.float64)
        dz = np.zeros_like(edge)
        for ax in (0, 1):
            g = np.abs(np.diff(d, axis=ax))
            rel = g / np.maximum(np.minimum(np.delete(d, -1, ax), np.delete(d, 0, ax)), 1e-6)
            jump = (rel > 0.03) | ((np.delete(d, -1, ax) == 0) != (np.delete(d, 0, ax) == 0))
            if ax == 0:
                dz[:-1] |= jump
                dz[1:] |= jump
            else:
                dz[:, :-1] |= jump
                dz[:, 1:] |= jump
        edge |= dz
    return binary_dilation(edge, iterations=1)


@pytest.mark.parametrize("name, pose", [("room", (0.5, -0.5, 1.3, 0.6)), ("testworld", (-15, 2, 3.0, -0.4)),
                                        ("maze", (-6.0, -6.0, 1.2, 0.0))])
def test_gl_and_ray_renderers_agree(gl_of, name, pose):
    g = gl_of(name)
    T = cam_at(*pose)
    with make_renderer(g.world, backend="ray") as r:
        assert isinstance(g, GLRenderer) and isinstance(r, RayRenderer)
        fg, fr = g.render(T), r.render(T)
    edge = _silhouette_mask(fg.depth, fr.depth)
    assert edge.mean() < 0.08
    ok = ~edge
    dg = np.abs(fg.grey.astype(int) - fr.grey.astype(int))[ok]
    assert np.percentile(dg, 99) <= 3 and dg.mean() < 1.0
    assert np.array_equal(fg.depth[ok] > 0, fr.depth[ok] > 0)
    both = ok & (fg.depth > 0)
    rel = np.abs(fg.depth[both] - fr.depth[both]) / fg.depth[both]
    # the odd pixel on a 2 cm kerb (a step too small for the silhouette mask) may hit the other face
    assert np.median(rel) < 1e-6 and (rel > 1e-4).mean() < 1e-3


@pytest.mark.parametrize("name, pose", [("room", (-0.5, 0.0, 1.0, 0.4)), ("testworld", (-20, -8, 4.0, 0.5))])
def test_ground_truth_points_land_on_the_depth_image(gl_of, name, pose):
    r = gl_of(name)
    w, cam = r.world, r.camera
    T = cam_at(*pose)
    f = r.render(T)
    P = transform_points(invert(T), w.ground_truth_cloud(40000, seed=1))
    uv, front = cam.project(P)
    ok = front & (P[:, 2] > 0.1) & cam.in_image(uv, margin=1.0)
    ij = np.rint(uv[ok]).astype(int)
    Z = P[ok, 2]
    D = f.depth[ij[:, 1], ij[:, 0]].astype(float)
    from scipy.ndimage import maximum_filter, minimum_filter

    # a ground-truth point never lands where the image shows only sky (3x3: silhouettes round either way)
    assert (maximum_filter(f.depth, size=3)[ij[:, 1], ij[:, 0]] > 0).all()

    visible = np.abs(Z - D) < 0.02 * Z
    # nearer than every rendered surface around its pixel: impossible (the 3x3 window absorbs
    # silhouettes, where rounding to the nearest pixel lands a thin rung's point on the wall behind)
    D_min = minimum_filter(f.depth, size=3)[ij[:, 1], ij[:, 0]]
    in_front = Z < D_min * 0.98
    assert visible.sum() > 1000
    assert in_front.mean() < 0.002


def test_renderer_lifecycle(room):
    T = room.start_pose @ T_BODY_CAM
    frames = []
    for _ in range(3):  # several contexts one after the other in one process
        r = make_renderer(room, backend="gl")
        frames.append(r.render(T).grey)
        r.close()
        r.close()  # idempotent
        with pytest.raises(SimError, match="closed"):
            r.render(T)
    assert all(np.array_equal(frames[0], f) for f in frames[1:])  # deterministic
    # two renderers of different worlds alive at once, used interleaved: each keeps its own context
    maze = load_world("maze")  # (and the module's shared renderers are alive as well)
    Tm = maze.start_pose @ T_BODY_CAM
    a, b = make_renderer(room, backend="gl"), make_renderer(maze, backend="gl")
    try:
        ref_b = b.render(Tm).grey
        for _ in range(2):
            assert np.array_equal(a.render(T).grey, frames[0])
            assert np.array_equal(b.render(Tm).grey, ref_b)
    finally:
        a.close()
        b.close()
    assert not np.array_equal(ref_b, frames[0])


def test_bad_input(room, room_gl):
    with pytest.raises(SimError, match="backend"):
        make_renderer(room, backend="vulkan")
    with pytest.raises(SimError, match="unknown camera"):
        make_renderer(room, "gopro")
    with pytest.raises(SimError, match=r"\(4, 4\)"):
        room_gl.render(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(SimError, match="orthonormal"):
        room_gl.render(bad)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(SimError, match="non-finite"):
        room_gl.render(nan)


def test_camera_profiles(room):
    assert camera_profile("ardrone") == ARDRONE_FRONT
    eu = camera_profile("euroc")
    assert (eu.width, eu.height, eu.fx, eu.cy) == (752, 480, 458.654, 248.375) and not eu.distorted
    with make_renderer(room, "euroc", backend="gl") as r:
        assert r.render(room.start_pose @ T_BODY_CAM).grey.shape == (480, 752)


def test_auto_falls_back_to_ray_caster_with_a_warning(room, monkeypatch, caplog):
    import moderngl

    def no_gl(*a, **k):
        raise Exception("cannot create an EGL display")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_gl)
    with caplog.at_level(logging.WARNING, logger="geoexplore.sim.renderer"):
        r = make_renderer(room, backend="auto")
    assert isinstance(r, RayRenderer)
    assert any("falling back" in rec.message and "EGL" in rec.message for rec in caplog.records)
    assert r.render(room.start_pose @ T_BODY_CAM).grey.std() > 20
    r.close()
    with pytest.raises(SimError, match="no GL context"):
        make_renderer(room, backend="gl")


def test_texture_filtering_is_stable_under_subpixel_motion(gl_of):
    """Mipmapped textures barely change when the camera moves a tenth of a pixel; point sampling flickers."""
    trilinear = gl_of("testworld")
    w = trilinear.world
    c, s = np.cos(0.35), np.sin(0.35)
    # looking 20 degrees down over the ground from 6 m: 15-30 m away, textures minified 10-20x
    T0 = cam_at(-25.0, 0.0, 6.0, 0.0) @ make_T(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), [0, 0, 0])
    T1 = T0 @ make_T(np.eye(3), [0.1 * 15.0 / ARDRONE_FRONT.fx, 0, 0])  # 0.1 pixel at 15 m

    def change(r):
        a, b = r.render(T0).grey.astype(int), r.render(T1).grey.astype(int)
        return np.abs(a - b).mean()

    with make_renderer(w, backend="gl", texture_filter="nearest") as pt:
        filtered, point_sampled = change(trilinear), change(pt)
    assert filtered < 0.5
    assert point_sampled > 3 * filtered


def test_open_mesh_is_rendered_from_both_sides(tmp_path):
    """A mesh that is not closed disables back-face culling: a lone quad shows from behind too."""
    import trimesh

    quad = trimesh.Trimesh([[3, -2, 0], [3, 2, 0], [3, 2, 3], [3, -2, 3]], [[0, 1, 2], [0, 2, 3]], process=False)
    path = tmp_path / "quad.ply"
    quad.export(path)
    w = load_world(path, omega=Cuboid((-2, -5, 0), (8, 5, 3)), start_pose=make_T(np.eye(3), [0, 0, 1.5]))
    assert not w.surfaces.closed
    with make_renderer(w, backend="gl") as r:
        front = r.render(cam_at(0, 0, 1.5, 0.0))
        back = r.render(cam_at(6, 0, 1.5, np.pi))
    for f in (front, back):
        assert np.isclose(f.depth[180, 320], 3.0, rtol=1e-4)
    assert load_world("room").surfaces.closed
