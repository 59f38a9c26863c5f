"""Worlds: a textured triangle mesh, the constraint cuboid Ω, a start pose and the ground truth.

A :class:`World` is built from a world spec (:mod:`geoexplore.sim.spec`): a
built-in name, a JSON/YAML spec file, or a mesh file trimesh loads. Every face
carries a texture *material* and an affine map from world coordinates to
texture coordinates in metres, so both renderers texture the same surface
point identically (GL per vertex, the ray caster per hit point).
"""

import dataclasses
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import Cuboid, make_T
from geoexplore.geometry.checks import as_points
from geoexplore.geometry.transforms import yaw_matrix
from geoexplore.sim import ground_truth as gt
from geoexplore.sim.spec import Box, Cylinder, MeshObject, Plane, Roof, Sky, WorldSpec, load_spec_file, parse_spec

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
SPEC_SUFFIXES = (".json", ".yaml", ".yml")
#: Direction towards the (fixed, infinitely distant) light used for face shading, world frame.
LIGHT_DIR = np.array([0.4, 0.25, 0.88]) / np.linalg.norm([0.4, 0.25, 0.88])
#: Minimum free distance around the start position, metres.
START_CLEARANCE = 0.5


@dataclass(frozen=True)
class WorldInfo:
    """What ``geoexplore sim worlds`` lists: name, description and Ω."""

    name: str
    description: str
    omega: Cuboid


@dataclass(frozen=True, eq=False)
class Surfaces:
    """Per-face appearance shared by the renderers.

    Attributes
    ----------
    materials : tuple of (str, int)
        ``(texture name, seed)`` of each material; the index is the texture layer.
    face_material : (F,) int32
        Material index of each face.
    face_uv : (F, 2, 4) float64
        Affine map world → texture coordinates in tiles: ``uv = M[:, :3] @ p + M[:, 3]``
        (one tile covers :func:`geoexplore.sim.textures.tile_metres` of the face's texture).
    face_shade : (F,) float32
        Lambertian factor of each face under :data:`LIGHT_DIR` (1 for the sky).
    face_is_sky : (F,) bool
        Sky faces: rendered with depth 0 and left out of the ground truth.
    face_object : (F,) int32
        Index of the spec object each face belongs to (the sky box is ``len(objects)``).
    closed : bool
        Every face belongs to a closed, outward-oriented solid or to the inward-facing sky box,
        so back faces are never visible and a renderer may cull them.
    """

    materials: tuple
    face_material: np.ndarray
    face_uv: np.ndarray
    face_shade: np.ndarray
    face_is_sky: np.ndarray
    face_object: np.ndarray
    closed: bool = False


@dataclass(frozen=True, eq=False)
class World:
    """An immutable simulated world (z up, metres).

    Attributes
    ----------
    name : str
    mesh : trimesh.Trimesh
        The whole world (ground, walls, objects, sky); do not modify it.
    omega : Cuboid
        The constraint cuboid Ω.
    start_pose : (4, 4) float64
        ``T_world_body`` of the start, inside Ω with :data:`START_CLEARANCE` free around it.
    surfaces : Surfaces
        Per-face texture data for the renderers.
    solids : tuple
        The solid primitives (:class:`Box`, :class:`Roof`, :class:`Cylinder`, or watertight trimesh meshes):
        occupied inside, used by :meth:`inside_solid` and the occupancy grid.
    air : Cuboid
        Where a camera can be: the sky box, or for a closed world (no sky) the bounding box
        of its objects. Surfaces facing out of it are never seen and are left out of the
        ground-truth cloud.
    """

    name: str
    mesh: object
    omega: Cuboid
    start_pose: np.ndarray
    surfaces: Surfaces
    solids: tuple
    air: Cuboid
    description: str = ""
    source: str = ""
    _texture_cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def start_position(self) -> np.ndarray:
        return self.start_pose[:3, 3].copy()

    @cached_property
    def solid_mesh(self):
        """The world mesh without the sky faces (for collision checks and sampling), trimesh.Trimesh."""
        import trimesh

        keep = ~self.surfaces.face_is_sky
        m = trimesh.Trimesh(self.mesh.vertices, self.mesh.faces[keep], process=False)
        m.remove_unreferenced_vertices()
        return m

    def inside_solid(self, points, margin: float = 0.0) -> np.ndarray:
        """(n,) bool: points inside any solid, deeper than ``margin`` metres (negative grows the solids)."""
        P = as_points(points, "points", allow_empty=True)
        out = np.zeros(len(P), bool)
        for s in self.solids:
            if len(P):
                out |= gt.inside_primitive(s, P, margin)
        return out

    def ground_truth_cloud(self, n: int, seed=0) -> np.ndarray:
        """Sample ``n`` points uniformly by area on the visible world surface (no sky).

        A sample is kept only when the point 1 mm outside it along its face
        normal is free air: inside :attr:`air` and in no solid. That drops the
        parts of faces buried in other solids (a floor under a wall) and faces
        looking out of the world (the outside of the room's walls), so every
        point is on a surface a camera can see.

        Parameters
        ----------
        n : int
            Number of points.
        seed : int or numpy.random.Generator

        Returns
        -------
        (n, 3) float64, metres
        """
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise SimError(f"n must be a positive integer, got {n!r}")
        n = int(n)
        rng = np.random.default_rng(seed)
        V, F = np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces)
        mask = ~self.surfaces.face_is_sky
        normals = np.asarray(self.mesh.face_normals)
        out, have, drawn, kept = [], 0, 0, 0
        for _ in range(30):
            # draw enough for the rest at the acceptance rate seen so far
            rate = max(kept / drawn, 0.05) if drawn else 0.5
            m = int(min(max(1.2 * (n - have) / rate, 1024), 20_000_000))
            pts, fi = gt.sample_faces(V, F, mask, m, rng, return_faces=True)
            probe = pts + 1e-3 * normals[fi]
            ok = self.air.contains(probe) & ~self.inside_solid(probe)
            drawn += m
            kept += int(ok.sum())
            pts = pts[ok][: n - have]
            out.append(pts)
            have += len(pts)
            if have >= n:
                break
        if have < n:
            raise SimError(f"world {self.name}: could not sample {n} visible surface points")
        return np.concatenate(out)[:n]

    def ground_truth_occupancy(self, resolution: float) -> gt.OccupancyGrid:
        """Voxel occupancy over Ω at ``resolution`` metres (solids occupied inside; OctoMap keys)."""
        return gt.occupancy_grid(self.solids, self.omega, resolution)

    def texture_stack(self, size: int | None = None) -> np.ndarray:
        """(n_materials, s, s) uint8 texture layers, in material order (cached)."""
        from geoexplore.sim.textures import TEXTURE_SIZE, make_texture

        s = TEXTURE_SIZE if size is None else int(size)
        if s not in self._texture_cache:
            stack = np.stack([make_texture(name, seed, s) for name, seed in self.surfaces.materials])
            stack.flags.writeable = False
            self._texture_cache[s] = stack
        return self._texture_cache[s]

    def info_dict(self) -> dict:
        """A JSON-ready description (name, source, Ω, start pose, sizes), e.g. for ``world.json``."""
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "omega": self.omega.as_dict(),
            "start_pose_T_world_body": self.start_pose.tolist(),
            "n_faces": int(len(self.mesh.faces)),
            "bounds": np.asarray(self.solid_mesh.bounds).tolist(),
            "materials": [list(m) for m in self.surfaces.materials],
        }


# --------------------------------------------------------------------------- mesh building
class _MeshBuilder:
    """Accumulates vertices, faces and per-face texture maps primitive by primitive."""

    def __init__(self):
        self.V, self.F, self.UV, self.mat, self.sky, self.obj = [], [], [], [], [], []
        self.n = 0
        self.materials: dict = {}

    def material(self, texture: str, seed: int) -> int:
        return self.materials.setdefault((texture, int(seed)), len(self.materials))

    def add(self, V, F, UV, material: int, sky: bool = False):
        """Append one primitive; ``UV`` maps world to texture metres, stored as tiles of its texture."""
        from geoexplore.sim.textures import tile_metres

        texture = next(k for k, v in self.materials.items() if v == material)[0]
        self.V.append(np.asarray(V, float))
        self.F.append(np.asarray(F, np.int64) + self.n)
        self.UV.append(np.asarray(UV, float) / tile_metres(texture))
        self.mat.append(np.full(len(F), material, np.int32))
        self.sky.append(np.full(len(F), sky, bool))
        self.obj.append(np.full(len(F), len(self.obj), np.int32))
        self.n += len(V)


# corner c = ix + 2 iy + 4 iz; quads listed counter-clockwise seen from outside (outward normals)
_BOX_QUADS = ((1, 3, 7, 5), (0, 4, 6, 2), (2, 6, 7, 3), (0, 1, 5, 4), (4, 5, 7, 6), (0, 2, 3, 1))
_BOX_AXES = ((1, 2), (1, 2), (0, 2), (0, 2), (0, 1), (0, 1))  # (u, v) local axes of each quad


def _uv_map(u_axis, v_axis, origin_uv=(0.0, 0.0), anchor=None) -> np.ndarray:
    """(2, 4) affine map p -> (u·(p - anchor), v·(p - anchor)) + origin_uv."""
    anchor = np.zeros(3) if anchor is None else np.asarray(anchor, float)
    M = np.zeros((2, 4))
    M[0, :3], M[1, :3] = u_axis, v_axis
    M[0, 3] = origin_uv[0] - np.dot(u_axis, anchor)
    M[1, 3] = origin_uv[1] - np.dot(v_axis, anchor)
    return M


def _uv_offset(seed: int) -> np.ndarray:
    """A per-object texture offset (metres), so objects sharing a texture do not look alike."""
    return np.random.default_rng([int(seed), 77]).uniform(0.0, 100.0, size=2)


def _box_mesh(box: Box, inward: bool = False):
    R = yaw_matrix(box.yaw)
    half = np.asarray(box.size) / 2
    signs = np.array([[(c >> k) & 1 for k in range(3)] for c in range(8)]) * 2 - 1
    V = np.asarray(box.center) + (signs * half) @ R.T
    F, UV = [], []
    off = _uv_offset(box.seed)
    for quad, (ua, va) in zip(_BOX_QUADS, _BOX_AXES):
        a, b, c, d = quad
        tris = [(a, b, c), (a, c, d)] if not inward else [(a, c, b), (a, d, c)]
        M = _uv_map(R[:, ua], R[:, va], off)
        F += tris
        UV += [M, M]
    return V, F, UV


def _roof_mesh(roof: Roof):
    """Triangular prism: vertices 0-2 at the -x end (left eave, right eave, ridge), 3-5 at the +x end."""
    L, W, H = roof.size
    R = yaw_matrix(roof.yaw)
    local = np.array([[-L / 2, -W / 2, 0], [-L / 2, W / 2, 0], [-L / 2, 0, H],
                      [L / 2, -W / 2, 0], [L / 2, W / 2, 0], [L / 2, 0, H]])
    V = np.asarray(roof.center) + local @ R.T
    off = _uv_offset(roof.seed)
    ex, ey, ez = R[:, 0], R[:, 1], np.array([0.0, 0.0, 1.0])
    k = np.hypot(H, W / 2)
    up_left = (W / 2 * ey + H * ez) / k  # up the slope on the -y side
    up_right = (-W / 2 * ey + H * ez) / k
    faces = [  # (triangles, u axis, v axis); outward winding fixed below
        ([(0, 2, 1)], ey, ez), ([(3, 4, 5)], ey, ez),
        ([(0, 3, 5), (0, 5, 2)], ex, up_left), ([(1, 2, 5), (1, 5, 4)], ex, up_right),
        ([(0, 1, 4), (0, 4, 3)], ex, ey),
    ]
    centroid = V.mean(axis=0)
    F, UV = [], []
    for tris, u, v in faces:
        M = _uv_map(u, v, off)
        for a, b, c in tris:
            n = np.cross(V[b] - V[a], V[c] - V[a])
            F.append((a, b, c) if np.dot(n, (V[a] + V[b] + V[c]) / 3 - centroid) > 0 else (a, c, b))
            UV.append(M)
    return V, F, UV


def _cylinder_mesh(cyl: Cylinder):
    S = cyl.segments
    th = 2 * np.pi * np.arange(S) / S
    b = np.asarray(cyl.base, float)
    ring = np.stack([np.cos(th), np.sin(th), np.zeros(S)], 1)
    bottom = b + cyl.radius * ring
    apex = cyl.r_top < 1e-9
    top = b + np.array([0, 0, cyl.height]) + (0.0 if apex else cyl.r_top) * ring
    if apex:
        top = top[:1]
    V = np.concatenate([bottom, top, [b, b + [0, 0, cyl.height]]])
    it = (lambda k: S) if apex else (lambda k: S + k % S)
    cb, ct = len(V) - 2, len(V) - 1
    F, UV = [], []
    off = _uv_offset(cyl.seed)
    chord = 2 * cyl.radius * np.sin(np.pi / S)
    for k in range(S):
        k1 = (k + 1) % S
        u = bottom[k1] - bottom[k]
        u /= np.linalg.norm(u)
        mid_top = (top[0] if apex else (top[k] + top[k1]) / 2) - (bottom[k] + bottom[k1]) / 2
        v = mid_top - np.dot(mid_top, u) * u
        v /= np.linalg.norm(v)
        M = _uv_map(u, v, (off[0] + k * chord, off[1] + b[2]), anchor=bottom[k])
        tris = [(k, k1, it(k1))] if apex else [(k, k1, it(k1)), (k, it(k1), it(k))]
        F += tris
        UV += [M] * len(tris)
    Mc = _uv_map(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), off)
    for k in range(S):
        k1 = (k + 1) % S
        F.append((cb, k1, k))
        UV.append(Mc)
        if not apex:
            F.append((ct, it(k), it(k1)))
            UV.append(Mc)
    return V, F, UV


def _load_mesh_file(path, scale=1.0, translation=(0.0, 0.0, 0.0)):
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise SimError(f"{p}: mesh file not found")
    try:
        m = trimesh.load(str(p), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on a bad file
        raise SimError(f"{p}: cannot load as a mesh: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")\
            from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise SimError(f"{p}: no triangles in the file")
    V = np.asarray(m.vertices, float) * scale + np.asarray(translation)
    if not np.isfinite(V).all():
        raise SimError(f"{p}: vertices are not finite")
    return trimesh.Trimesh(V, np.asarray(m.faces), process=True)


def _mesh_uv(mesh, seed):
    """Per-face planar maps on the dominant normal axis (box-style projection of an arbitrary mesh)."""
    n = np.abs(np.asarray(mesh.face_normals))
    dom = np.argmax(n, axis=1)
    off = _uv_offset(seed)
    e = np.eye(3)
    maps = {0: _uv_map(e[1], e[2], off), 1: _uv_map(e[0], e[2], off), 2: _uv_map(e[0], e[1], off)}
    return [maps[int(d)] for d in dom]


def _objects_bounds(spec_objects, meshes) -> np.ndarray:
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for o in spec_objects:
        if isinstance(o, Plane):
            o = o.as_box()
        if isinstance(o, Box):
            r = np.linalg.norm(np.asarray(o.size)[:2]) / 2
            c, s = np.asarray(o.center), np.asarray(o.size)
            lo = np.minimum(lo, c - [r, r, s[2] / 2])
            hi = np.maximum(hi, c + [r, r, s[2] / 2])
        elif isinstance(o, Roof):
            r = np.linalg.norm(np.asarray(o.size)[:2]) / 2
            c, s = np.asarray(o.center), np.asarray(o.size)
            lo = np.minimum(lo, c - [r, r, 0])
            hi = np.maximum(hi, c + [r, r, s[2]])
        elif isinstance(o, Cylinder):
            b, r = np.asarray(o.base), max(o.radius, o.r_top)
            lo = np.minimum(lo, b - [r, r, 0])
            hi = np.maximum(hi, b + [r, r, o.height])
    for m in meshes:
        lo = np.minimum(lo, m.bounds[0])
        hi = np.maximum(hi, m.bounds[1])
    return np.stack([lo, hi])


def build_world(spec: WorldSpec, omega: Cuboid | None = None, start_pose=None) -> World:
    """Build a :class:`World` from a parsed spec; ``omega`` / ``start_pose`` override the spec's."""
    import trimesh

    mb = _MeshBuilder()
    solids, meshes = [], []
    closed = True  # every face on a closed, outward-oriented surface (see Surfaces.closed)
    for o in spec.objects:
        if isinstance(o, Plane):
            o = o.as_box()
        mat = mb.material(o.texture, spec.seed)
        if isinstance(o, Box):
            V, F, UV = _box_mesh(o)
            solids.append(o)
        elif isinstance(o, Roof):
            V, F, UV = _roof_mesh(o)
            solids.append(o)
        elif isinstance(o, Cylinder):
            V, F, UV = _cylinder_mesh(o)
            solids.append(o)
        elif isinstance(o, MeshObject):
            m = _load_mesh_file(o.file, o.scale, o.translation)
            meshes.append(m)
            V, F, UV = np.asarray(m.vertices), np.asarray(m.faces), _mesh_uv(m, o.seed)
            # each closed connected component is a solid of its own: a parity test over the union
            # miscounts where two components touch (a box standing on a ground slab)
            parts = m.split(only_watertight=False) if len(m.faces) < 2_000_000 else [m]
            shut = [c for c in parts if c.is_watertight and c.is_winding_consistent and c.volume > 0]
            solids += shut
            if len(shut) < len(parts):
                closed = False
                log.info("%s: %d of %d mesh components are not closed; they occupy only their surface",
                         o.file, len(parts) - len(shut), len(parts))
        else:  # pragma: no cover - parse_spec only makes the types above
            raise SimError(f"unsupported object {o!r}")
        mb.add(V, F, UV, mat)
    bounds = _objects_bounds(spec.objects, meshes)
    if omega is None:
        if spec.omega_lo is not None:
            omega = Cuboid(spec.omega_lo, spec.omega_hi)
        else:
            lo, hi = bounds[0].copy(), bounds[1].copy()
            hi[2] = max(hi[2], lo[2] + 2 * START_CLEARANCE + 0.5)
            omega = Cuboid(lo, hi)
    elif not isinstance(omega, Cuboid):
        try:
            omega = Cuboid(*omega)
        except Exception as exc:
            raise SimError(f"omega: expected a Cuboid or (lo, hi), got {omega!r}") from exc
    allV = np.concatenate(mb.V)
    # a closed world's camera space: the objects' exact bounding box (the outer side of the room's
    # walls faces out of it); an open world's is its sky box
    air = Cuboid(allV.min(axis=0), allV.max(axis=0)) if np.all(np.ptp(allV, axis=0) > 0) else omega
    if spec.sky is not None:
        sky: Sky = spec.sky
        ext = np.maximum(np.abs(bounds).max(axis=0), np.abs(np.stack([omega.lo_array, omega.hi_array])).max(axis=0))
        half = sky.half_size if sky.half_size is not None else 2.0 * float(max(ext[0], ext[1])) + 20.0
        z0 = sky.z_min if sky.z_min is not None else float(min(bounds[0, 2], omega.lo[2])) - 20.0
        z1 = sky.z_max if sky.z_max is not None else float(max(bounds[1, 2], omega.hi[2])) + half
        box = Box((0.0, 0.0, (z0 + z1) / 2), (2 * half, 2 * half, z1 - z0), 0.0, sky.texture, sky.seed)
        V, F, UV = _box_mesh(box, inward=True)
        mb.add(V, F, UV, mb.material(sky.texture, spec.seed), sky=True)
        c, h = np.asarray(box.center), np.asarray(box.size) / 2
        air = Cuboid(c - h, c + h)
    V = np.concatenate(mb.V)
    F = np.concatenate(mb.F)
    mesh = trimesh.Trimesh(V, F, process=False)
    normals = np.asarray(mesh.face_normals)
    for arr in (mesh.vertices, mesh.faces):  # the world is immutable: a write raises instead of desyncing
        arr.flags.writeable = False
    face_sky = np.concatenate(mb.sky)
    shade = (0.62 + 0.38 * np.clip(normals @ LIGHT_DIR, 0.0, 1.0)).astype(np.float32)
    shade[face_sky] = 1.0
    face_uv = np.stack([m for uvs in mb.UV for m in uvs]) if mb.UV else np.zeros((0, 2, 4))
    arrays = [np.concatenate(mb.mat), face_uv, shade, face_sky, np.concatenate(mb.obj)]
    for a in arrays:
        a.flags.writeable = False
    materials = tuple(sorted(mb.materials, key=mb.materials.get))
    surfaces = Surfaces(materials, *arrays, closed=closed)
    world = World(spec.name, mesh, omega, np.eye(4), surfaces, tuple(solids), air, spec.description, spec.source)
    if start_pose is None and spec.start_position is not None:
        start_pose = make_T(yaw_matrix(spec.start_yaw), spec.start_position)
    if start_pose is None:
        start_pose = _find_start(world)
    start_pose = np.array(start_pose, dtype=np.float64)
    if start_pose.shape != (4, 4):
        raise SimError(f"start pose must be (4, 4), got {start_pose.shape}")
    _check_start(world, start_pose)
    start_pose.flags.writeable = False
    object.__setattr__(world, "start_pose", start_pose)
    return world


def clearance(world: World, points) -> np.ndarray:
    """(n,) distance from each point to the nearest non-sky surface, metres (0 inside a solid)."""
    import trimesh

    P = np.atleast_2d(np.asarray(points, float))
    _, d, _ = trimesh.proximity.closest_point(world.solid_mesh, P)
    d = np.asarray(d, float)
    d[world.inside_solid(P)] = 0.0
    return d


def _check_start(world: World, T) -> None:
    p = T[:3, 3]
    fmt = ", ".join(f"{v:.3g}" for v in p)
    if not world.omega.contains(p[None])[0]:
        raise SimError(f"world {world.name}: start position ({fmt}) is outside Ω {world.omega.as_dict()}")
    c = float(clearance(world, p[None])[0])
    if c < START_CLEARANCE:
        raise SimError(f"world {world.name}: start position ({fmt}) has only {c:.2f} m clearance "
                       f"(needs {START_CLEARANCE} m)")


def _find_start(world: World) -> np.ndarray:
    """A start for a spec or mesh without one: the free point nearest Ω's centre, 1 m above its floor."""
    om = world.omega
    inner = om.shrunk(START_CLEARANCE) if np.all(om.size > 2 * START_CLEARANCE + 1e-6) else None
    if inner is None:
        raise SimError(f"world {world.name}: Ω {om.as_dict()} is too small for a start with "
                       f"{START_CLEARANCE} m clearance")
    axes = [np.linspace(inner.lo[i], inner.hi[i], 9) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pref = np.array([om.center[0], om.center[1], min(om.lo[2] + 1.0, om.center[2])])
    g = g[np.argsort(np.linalg.norm(g - pref, axis=1))]
    for chunk in np.array_split(g, 8):
        ok = clearance(world, chunk) >= START_CLEARANCE
        if ok.any():
            return make_T(np.eye(3), chunk[np.argmax(ok)])
    raise SimError(f"world {world.name}: no start position with {START_CLEARANCE} m clearance found in Ω")


# --------------------------------------------------------------------------- loading
def list_worlds() -> list[WorldInfo]:
    """The built-in worlds, sorted by name."""
    from geoexplore.sim.builtin_worlds import BUILTIN

    out = []
    for name in sorted(BUILTIN):
        d = BUILTIN[name]()
        om = d["omega"]
        out.append(WorldInfo(name, d.get("description", ""), Cuboid(om["lo"], om["hi"])))
    return out


def load_world(name_or_path, omega=None, start_pose=None) -> World:
    """Load a built-in world by name, a JSON/YAML spec file, or a mesh file.

    Parameters
    ----------
    name_or_path : str or path
        ``testworld``, ``room``, ``maze``; a ``.json``/``.yaml``/``.yml`` spec; or
        a mesh trimesh loads (``.obj``, ``.ply``, ``.stl``, ``.glb``, ...).
    omega : Cuboid or (lo, hi), optional
        Overrides the world's Ω (required for a sensible mesh world; defaults to its bounds).
    start_pose : (4, 4), optional
        Overrides the start ``T_world_body``; otherwise the spec's, or the free point
        nearest Ω's centre 1 m above its floor.

    Raises
    ------
    SimError
        Unknown name (lists the valid ones), malformed spec (names the field),
        a mesh file that does not load, or a start outside Ω or too near geometry.
    """
    from geoexplore.sim.builtin_worlds import BUILTIN

    key = str(name_or_path)
    if key in BUILTIN:
        spec = parse_spec(BUILTIN[key](), source=key)
        return build_world(spec, omega, start_pose)
    path = Path(key)
    suffix = path.suffix.lower()
    if suffix in SPEC_SUFFIXES:
        if not path.is_file():
            raise SimError(f"{path}: world spec file not found")
        return build_world(load_spec_file(path), omega, start_pose)
    if suffix in MESH_SUFFIXES:
        if not path.is_file():
            raise SimError(f"{path}: mesh file not found")
        spec = parse_spec({"name": path.stem, "objects": [{"type": "mesh", "file": str(path.resolve())}]},
                          source=str(path))
        spec = dataclasses.replace(spec, source=str(path))
        return build_world(spec, omega, start_pose)
    valid = ", ".join(sorted(BUILTIN))
    raise SimError(f"unknown world {key!r} (valid: {valid}, or a {'/'.join(SPEC_SUFFIXES)} spec "
                   f"or {'/'.join(MESH_SUFFIXES)} mesh file)")
