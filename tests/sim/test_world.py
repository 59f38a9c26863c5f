"""Worlds: built-ins, specs, mesh files, start validation, ground-truth cloud and occupancy."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import SimError
from geoexplore.geometry import Cuboid
from geoexplore.sim import list_worlds, load_world
from geoexplore.sim.ground_truth import voxel_keys
from geoexplore.sim.world import START_CLEARANCE, clearance

BUILTIN = ["testworld", "room", "maze"]


@pytest.fixture(scope="module", params=BUILTIN)
def world(request):
    return load_world(request.param)


def test_list_worlds_names_and_sizes():
    infos = {i.name: i for i in list_worlds()}
    assert set(BUILTIN) <= set(infos)
    assert np.allclose(infos["testworld"].omega.size, [60, 60, 15])
    assert np.allclose(infos["room"].omega.size, [8, 8, 4])
    assert all(i.description for i in infos.values())


def test_builtin_world_is_consistent(world):
    F = len(world.mesh.faces)
    s = world.surfaces
    assert F > 100
    assert s.face_material.shape == (F,) and s.face_uv.shape == (F, 2, 4)
    assert s.face_shade.shape == (F,) and s.face_is_sky.shape == (F,)
    assert s.face_material.max() < len(s.materials)
    p = world.start_pose[:3, 3]
    assert world.omega.contains(p[None])[0]
    assert clearance(world, p[None])[0] >= START_CLEARANCE
    assert not world.inside_solid(p[None])[0]
    # the start pose is a proper rigid transform
    R = world.start_pose[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_world_is_immutable(world):
    with pytest.raises(dataclasses.FrozenInstanceError):
        world.name = "x"
    with pytest.raises(ValueError):
        world.start_pose[0, 3] = 5.0
    with pytest.raises(ValueError):
        world.surfaces.face_material[0] = 1
    with pytest.raises(ValueError):
        world.mesh.vertices[0, 0] = 1.0


def test_room_ladder_has_separate_rungs():
    w = load_world("room")
    # a vertical line through the ladder between the rails crosses rung, gap, rung...
    z = np.linspace(0.2, 2.8, 600)
    pts = np.stack([np.full_like(z, 3.2), np.zeros_like(z), z], 1)
    inside = w.inside_solid(pts)
    changes = np.count_nonzero(np.diff(inside.astype(int)) == 1)
    assert changes >= 8


def test_room_is_closed_and_open_worlds_have_sky():
    assert not load_world("room").surfaces.face_is_sky.any()
    for name in ("testworld", "maze"):
        assert load_world(name).surfaces.face_is_sky.any()


def test_unknown_world_lists_valid_names():
    with pytest.raises(SimError, match="unknown world 'moon'.*maze, room, testworld"):
        load_world("moon")


def test_omega_not_containing_start():
    with pytest.raises(SimError, match="outside Ω"):
        load_world("room", omega=Cuboid((1, 1, 0), (4, 4, 4)))


def test_omega_override_is_used():
    om = Cuboid((-3, -3, 0), (3, 3, 3))
    assert load_world("room", omega=om).omega == om


def _spec(**over):
    d = {
        "name": "unit",
        "omega": {"lo": [-5, -5, 0], "hi": [5, 5, 3]},
        "start": {"position": [0, 0, 1], "yaw": 0.0},
        "objects": [
            {"type": "plane", "z": 0, "lo": [-10, -10], "hi": [10, 10], "texture": "grass"},
            {"type": "box", "center": [3, 0, 1], "size": [1, 2, 2], "texture": "brick"},
            {"type": "cylinder", "base": [-3, 0, 0], "height": 2.5, "radius": 0.4, "texture": "bark"},
        ],
    }
    d.update(over)
    return d


def test_json_and_yaml_spec_load(tmp_path):
    import yaml

    j = tmp_path / "w.json"
    j.write_text(json.dumps(_spec()))
    y = tmp_path / "w.yaml"
    y.write_text(yaml.safe_dump(_spec()))
    wj, wy = load_world(j), load_world(y)
    assert wj.name == wy.name == "unit"
    assert np.array_equal(wj.mesh.faces, wy.mesh.faces)
    assert wj.surfaces.face_is_sky.any()  # a sky box by default


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["objects"][1].pop("size"), r"objects\[1\]\.size"),
        (lambda d: d["objects"][1].update(size=[1, -2, 2]), r"objects\[1\]\.size"),
        (lambda d: d["objects"][2].update(radius="wide"), r"objects\[2\]\.radius"),
        (lambda d: d["objects"][0].update(texture="lava"), r"objects\[0\]\.texture.*valid: asphalt"),
        (lambda d: d["objects"][0].update(type="sphere"), r"objects\[0\]\.type"),
        (lambda d: d["objects"][1].update(colour=3), r"objects\[1\]\.colour"),
        (lambda d: d.update(omega={"lo": [0, 0, 0]}), r"omega"),
        (lambda d: d.update(start={"position": [0, 0]}), r"start\.position"),
        (lambda d: d.update(objects=[]), r"objects"),
        (lambda d: d.update(gravity=9.8), r"gravity"),
    ],
)
def test_malformed_spec_names_the_field(tmp_path, mutate, field):
    d = _spec()
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SimError, match=field) as ei:
        load_world(p)
    assert "bad.json" in str(ei.value) and "\n" not in str(ei.value)


def test_invalid_json_syntax(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{"objects": [')
    with pytest.raises(SimError, match="broken.json: not valid JSON"):
        load_world(p)


def test_start_too_close_to_geometry(tmp_path):
    p = tmp_path / "w.json"
    p.write_text(json.dumps(_spec(start={"position": [2.3, 0, 1]})))
    with pytest.raises(SimError, match="clearance"):
        load_world(p)


def test_mesh_file_world(tmp_path):
    box = trimesh.creation.box(extents=(2, 2, 2))
    box.apply_translation((3, 0, 1))
    ground = trimesh.creation.box(extents=(20, 20, 0.2))
    ground.apply_translation((0, 0, -0.1))
    path = tmp_path / "scene.obj"
    trimesh.util.concatenate([ground, box]).export(path)
    w = load_world(path, omega=Cuboid((-5, -5, 0), (5, 5, 4)))
    p = w.start_pose[:3, 3]
    assert w.omega.contains(p[None])[0] and clearance(w, p[None])[0] >= START_CLEARANCE
    assert w.inside_solid(np.array([[3.0, 0.0, 1.0]]))[0]
    assert w.surfaces.face_is_sky.any()


def test_mesh_file_that_does_not_load(tmp_path):
    p = tmp_path / "junk.stl"
    p.write_bytes(b"\x00\x01 this is not an stl file at all")
    with pytest.raises(SimError, match="junk.stl"):
        load_world(p)
    with pytest.raises(SimError, match="not found"):
        load_world(tmp_path / "missing.obj")


def test_ground_truth_cloud_on_visible_surfaces(world):
    pts = world.ground_truth_cloud(5000, seed=3)
    assert pts.shape == (5000, 3) and pts.dtype == np.float64
    assert np.array_equal(pts, world.ground_truth_cloud(5000, seed=3))
    assert not np.array_equal(pts, world.ground_truth_cloud(5000, seed=4))
    _, dist, tri = trimesh.proximity.closest_point(world.mesh, pts[:500])
    assert dist.max() < 1e-6
    assert not world.surfaces.face_is_sky[tri].any()
    # nothing buried: just outside each sample (along any direction) some free space exists
    assert world.air.contains(pts, margin=-1e-6).all()


def test_room_cloud_stays_inside_the_room():
    w = load_world("room")
    pts = w.ground_truth_cloud(3000, seed=0)
    assert w.omega.contains(pts, margin=-1e-6).all()


def test_occupancy_grid_geometry(world):
    res = 0.25
    g = world.ground_truth_occupancy(res)
    assert g.resolution == res and g.occupied.dtype == bool
    assert np.allclose(g.origin / res, np.round(g.origin / res))  # boundaries at integer multiples
    assert np.all(g.origin <= world.omega.lo_array + 1e-9)
    assert np.all(g.origin + np.array(g.shape) * res >= world.omega.hi_array - 1e-9)
    assert not g.occupied_at(world.start_pose[:3, 3][None])[0]
    assert 0 < g.occupied_fraction < 0.6
    with pytest.raises(ValueError):
        g.occupied[0, 0, 0] = True


def test_occupancy_counts_solids_inside():
    w = load_world("room")
    g = w.ground_truth_occupancy(0.1)
    # centre of the 0.6 m wooden box, well inside it
    assert g.occupied_at(np.array([[2.6, -2.7, 0.3]]))[0]
    # voxel-centre samples inside a solid are occupied
    centres = (np.argwhere(np.ones(g.shape, bool))[::7] + 0.5) * g.resolution + g.origin
    inside = w.inside_solid(centres)
    assert inside.any() and g.occupied_at(centres[inside]).all()


def test_occupancy_exact_for_axis_aligned_box(tmp_path):
    d = _spec(objects=[{"type": "box", "center": [1.05, 0.0, 1.0], "size": [0.5, 1.0, 0.8]}], sky=None,
              start={"position": [-2, 0, 1]})
    p = tmp_path / "one_box.json"
    p.write_text(json.dumps(d))
    w = load_world(p)
    g = w.ground_truth_occupancy(0.1)
    # the closed box [0.8, 1.3] x [-0.5, 0.5] x [0.6, 1.4]: OctoMap keys floor(x / 0.1)
    lo = voxel_keys(np.array([[0.8, -0.5, 0.6]]), 0.1)[0]
    hi = voxel_keys(np.array([[1.3, 0.5, 1.4]]), 0.1)[0]
    assert g.n_occupied == int(np.prod(hi - lo + 1))
    assert g.occupied_at(np.array([[0.8, -0.5, 0.6], [1.3, 0.5, 1.4]])).all()
    # the closed top face z = 1.4 has key 14 = [1.4, 1.5) (OctoMap's floor); key 15 and x key 7 are free
    assert not g.occupied_at(np.array([[0.79, 0.0, 1.0], [1.05, 0.0, 1.51], [1.05, 0.61, 1.0]])).any()


def test_occupancy_rotated_box_and_cylinder_volume(tmp_path):
    d = _spec(objects=[{"type": "box", "center": [2, 0, 1], "size": [1, 2, 1.5], "yaw": 0.6},
                       {"type": "cylinder", "base": [-2, 1, 0], "height": 2.0, "radius": 0.7}], sky=None)
    p = tmp_path / "w.json"
    p.write_text(json.dumps(d))
    g = load_world(p).ground_truth_occupancy(0.05)
    vol = g.n_occupied * 0.05**3
    exact = 1 * 2 * 1.5 + np.pi * 0.7**2 * 2.0
    # voxels touching a solid over-count by about half a voxel shell over the surface area
    assert exact < vol < exact * 1.2


def test_occupancy_bad_resolution(world):
    with pytest.raises(SimError, match="resolution"):
        world.ground_truth_occupancy(0.0)


def _one_box_world(tmp_path, center, size, yaw=0.0):
    d = {"name": "one", "sky": None, "omega": {"lo": [-3, -3, 0], "hi": [3, 3, 3]},
         "start": {"position": [-2.5, -2.5, 2.5]},
         "objects": [{"type": "box", "center": list(center), "size": list(size), "yaw": yaw}]}
    p = tmp_path / "one.json"
    p.write_text(json.dumps(d))
    return load_world(p)


@settings(max_examples=10, deadline=None)
@given(c=st.tuples(*[st.floats(-1.0, 1.0)] * 2, st.floats(0.8, 1.6)),
       s=st.tuples(*[st.floats(0.05, 1.2)] * 3),
       res=st.sampled_from([0.1, 0.2, 0.25]),
       yaw=st.floats(0.0, 1.5))
def test_occupancy_properties(tmp_path_factory, c, s, res, yaw):
    """Axis-aligned: exactly the OctoMap keys of the closed box. Rotated: contains every voxel centre inside it,
    and no voxel farther than half a voxel diagonal from it."""
    tmp = tmp_path_factory.mktemp("occ")
    w = _one_box_world(tmp, c, s)
    g = w.ground_truth_occupancy(res)
    lo = voxel_keys(np.array([np.subtract(c, np.divide(s, 2))]), res)[0]
    hi = voxel_keys(np.array([np.add(c, np.divide(s, 2))]), res)[0]
    assert g.n_occupied == int(np.prod(hi - lo + 1))
    wr = _one_box_world(tmp, c, s, yaw)
    gr = wr.ground_truth_occupancy(res)
    every = gr.centers(np.ones(gr.shape, bool))
    inside = wr.inside_solid(every)
    occ = gr.occupied_at(every)
    assert occ[inside].all()
    # occupied voxels are near the box: their centre lies within the box grown by the half diagonal
    far = ~wr.inside_solid(every, margin=-res * np.sqrt(3) / 2 - 1e-9)
    assert not (occ & far).any()


def test_gable_roof_solid(tmp_path):
    d = _spec(objects=[{"type": "plane", "z": 0, "lo": [-5, -5], "hi": [5, 5]},
                       {"type": "box", "center": [2, 0, 1], "size": [3, 2, 2], "yaw": 0.4},
                       {"type": "roof", "center": [2, 0, 2], "size": [3.6, 2.6, 1.2], "yaw": 0.4}], sky=None,
              start={"position": [-3, -3, 1]})
    p = tmp_path / "roof.json"
    p.write_text(json.dumps(d))
    w = load_world(p)
    roof_faces = w.surfaces.face_object == 2
    roof = trimesh.Trimesh(w.mesh.vertices, w.mesh.faces[roof_faces])
    roof.remove_unreferenced_vertices()
    assert roof.is_watertight and roof.is_winding_consistent and roof.volume > 0  # closed, outward
    assert np.isclose(roof.volume, 3.6 * 2.6 * 1.2 / 2)
    P = np.random.default_rng(0).uniform(roof.bounds[0] - 0.2, roof.bounds[1] + 0.2, (5000, 3))
    from geoexplore.sim.ground_truth import inside_primitive

    assert np.array_equal(inside_primitive(w.solids[2], P), roof.contains(P))
    g = w.ground_truth_occupancy(0.1)
    centres = g.centers(np.ones(g.shape, bool))
    assert g.occupied_at(centres[w.inside_solid(centres)]).all()
    assert not (g.occupied_at(centres) & ~w.inside_solid(centres, margin=-0.1 * np.sqrt(3) / 2 - 1e-9)).any()
    # the ridge: 3.2 m high at the roof's centre line, not above
    assert w.inside_solid(np.array([[2.0, 0.0, 3.15]]))[0] and not w.inside_solid(np.array([[2.0, 0.0, 3.25]]))[0]


_junk = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=4),
                  st.lists(st.floats(-3, 3), max_size=4),
                  st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(["center", "size", "yaw", "texture", "seed", "type", "radius", "z", "lo", "file"]),
       value=_junk, which=st.integers(0, 2))
def test_malformed_specs_raise_simerror_naming_the_object(field, value, which):
    """Any junk value in any field either parses or raises one SimError line naming objects[i]."""
    from geoexplore.sim.spec import parse_spec

    d = _spec()
    d["objects"][which][field] = value
    try:
        parse_spec(d, source="fuzz.yaml")
    except SimError as exc:
        msg = str(exc)
        assert msg.startswith(f"fuzz.yaml: objects[{which}]") and "\n" not in msg


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(["omega", "start", "sky", "seed", "name", "objects", "description", 7]), value=_junk)
def test_malformed_top_level_raises_simerror(field, value):
    from geoexplore.sim.spec import parse_spec

    d = _spec()
    d[field] = value
    try:
        parse_spec(d, source="fuzz.yaml")
    except SimError as exc:
        assert str(exc).startswith("fuzz.yaml: ") and "\n" not in str(exc)
