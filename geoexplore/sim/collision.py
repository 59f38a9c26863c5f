"""The drone's bumper: fcl contact between the drone body and the world mesh.

The world mesh becomes one fcl ``BVHModel`` (built once). fcl reports contact
between the body and the triangles, but a body resting wholly *inside* a solid
touches no triangle, so closed solids (watertight connected components with
outward normals) also get an inside test by ray parity (trimesh ``contains``),
prefiltered by each solid's axis-aligned box so it costs nothing in free space.

Moves are swept: a step is split into sub-steps no longer than half the body
radius. Two free sub-step poses then cannot straddle a surface, because the
centre would have to travel more than twice the radius between them
(the distance to a set is 1-Lipschitz), so the body never tunnels through a
thin wall at any speed or time step.
"""

import logging
import math
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import SimError, require
from geoexplore.geometry.checks import as_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BodyShape:
    """The drone body for collision checks.

    Attributes
    ----------
    radius : float
        Sphere radius, or the capsule's radius, metres (default 0.25).
    kind : str
        ``"sphere"`` or ``"capsule"``.
    length : float
        Capsule segment length along body y (the rotor span), metres; 0 for a sphere.
    """

    radius: float = 0.25
    kind: str = "sphere"
    length: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise SimError(f"body radius must be > 0, got {self.radius}")
        if self.kind not in ("sphere", "capsule"):
            raise SimError(f"body kind must be 'sphere' or 'capsule', got {self.kind!r}")
        if not (math.isfinite(self.length) and self.length >= 0):
            raise SimError(f"capsule length must be >= 0, got {self.length}")
        if self.kind == "sphere" and self.length != 0.0:
            raise SimError("a sphere body has no length; use kind='capsule'")

    @property
    def half_span(self) -> float:
        """Largest distance of the body surface from the body origin, metres."""
        return self.radius + 0.5 * self.length


#: The default drone body: a sphere of radius 0.25 m.
DEFAULT_BODY = BodyShape()

# fcl's capsule axis is its local z; ours is body y (x: -90 deg turns z into y).
_R_BODY_CAPSULE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Sweep:
    """Result of a swept move.

    Attributes
    ----------
    T_world_body : (4, 4) float64
        The last free pose on the way (the target itself when ``hit`` is False).
    hit : bool
        True when the body touched the world (or was inside a solid) on the way.
    fraction : float
        Part of the move that was completed, in [0, 1].
    """

    T_world_body: np.ndarray
    hit: bool
    fraction: float


class _Solid:
    """A closed solid: convex ones test inside by their face planes (microseconds), others by ray parity."""

    def __init__(self, mesh):
        self.mesh = mesh
        self.lo, self.hi = np.array(mesh.bounds[0]), np.array(mesh.bounds[1])
        self.planes = None
        if mesh.is_convex:
            n = np.asarray(mesh.face_normals, dtype=np.float64)
            d = np.einsum("ij,ij->i", n, np.asarray(mesh.triangles_center, dtype=np.float64))
            nd = np.unique(np.round(np.column_stack([n, d]), 9), axis=0)  # one row per face plane
            self.planes = (nd[:, :3].copy(), nd[:, 3].copy())

    def contains(self, P: np.ndarray) -> np.ndarray:
        """(n,) bool for (n, 3) points (a point on the surface counts as inside for convex solids)."""
        if self.planes is not None:
            N, d = self.planes
            return np.all(P @ N.T <= d + 1e-12, axis=1)
        return np.asarray(self.mesh.contains(P), dtype=bool)


class CollisionWorld:
    """A static world mesh prepared for contact, inside, distance and height queries.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        World mesh in the world frame (z up), metres.
    """

    def __init__(self, mesh):
        fcl = require("fcl", "python-fcl")
        trimesh = require("trimesh", "trimesh")
        vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
        if faces.ndim != 2 or faces.shape[0] == 0:
            raise SimError("world mesh has no triangles")
        self._fcl = fcl
        self.mesh = mesh
        self.bounds = np.array([vertices.min(axis=0), vertices.max(axis=0)])
        bvh = fcl.BVHModel()
        bvh.beginModel(len(vertices), len(faces))
        bvh.addSubModel(vertices, faces)
        bvh.endModel()
        self._world_obj = fcl.CollisionObject(bvh, fcl.Transform())
        self._request = fcl.CollisionRequest()
        self._dist_request = fcl.DistanceRequest()
        self._probe = fcl.CollisionObject(fcl.Sphere(1e-4), fcl.Transform())
        self._solids, self._solid_lo, self._solid_hi = self._closed_solids(trimesh, mesh)
        self._cells, self._cell_origin, self._cell_size = self._solid_cells()
        self._ray_mesh = None
        log.debug("collision world: %d triangles, %d closed solids", len(faces), len(self._solids))

    @staticmethod
    def _closed_solids(trimesh, mesh):
        """Watertight components with positive volume (outward normals): the ones with an inside.

        The mesh is rebuilt from its raw triangles so texture seams (duplicated
        vertices with different UVs) do not break a box into loose faces.
        """
        tris = np.asarray(mesh.triangles, dtype=np.float64)
        raw = trimesh.Trimesh(
            vertices=tris.reshape(-1, 3), faces=np.arange(len(tris) * 3).reshape(-1, 3), process=True
        )
        solids = []
        for comp in raw.split(only_watertight=True):
            # an enclosure (a closed room with inward normals) has negative volume: no inside to test
            if comp.is_watertight and comp.volume > 1e-9:
                solids.append(_Solid(comp))
        if not solids:
            return [], np.zeros((0, 3)), np.zeros((0, 3))
        lo = np.array([s.lo for s in solids])
        hi = np.array([s.hi for s in solids])
        return solids, lo, hi

    def _solid_cells(self, max_cells: int = 200_000):
        """Hash grid cell -> solids whose box meets it: the inside test's prefilter costs one dict look-up."""
        if not self._solids:
            return {}, np.zeros(3), 1.0
        lo, hi = self._solid_lo.min(axis=0), self._solid_hi.max(axis=0)
        vol = float(np.prod(np.maximum(hi - lo, 1e-3)))
        h = max(0.5, (vol / max_cells) ** (1.0 / 3.0))
        cells: dict = {}
        for j, (a, b) in enumerate(zip(self._solid_lo, self._solid_hi)):
            ka = np.floor((a - lo) / h).astype(int)
            kb = np.floor((b - lo) / h).astype(int)
            for i in range(ka[0], kb[0] + 1):
                for k in range(ka[1], kb[1] + 1):
                    for m in range(ka[2], kb[2] + 1):
                        cells.setdefault((i, k, m), []).append(j)
        return cells, lo, h

    @property
    def n_solids(self) -> int:
        """Number of closed solids that get the inside test."""
        return len(self._solids)

    # -- primitive queries -------------------------------------------------
    def make_body(self, shape: BodyShape):
        """A fresh fcl object for ``shape`` (owned by the caller, e.g. a :class:`Bumper`)."""
        fcl = self._fcl
        geom = fcl.Sphere(shape.radius) if shape.kind == "sphere" else fcl.Capsule(shape.radius, shape.length)
        return fcl.CollisionObject(geom, fcl.Transform())

    def touches(self, body_obj) -> bool:
        """fcl contact between a placed body object and the world triangles."""
        return bool(self._fcl.collide(body_obj, self._world_obj, self._request, self._fcl.CollisionResult()))

    def inside_solid(self, points) -> np.ndarray:
        """(n,) bool: the point lies inside a closed solid of the world.

        Parameters
        ----------
        points : (n, 3) float64
        """
        P = as_points(points, "points", allow_empty=True)
        out = np.zeros(len(P), dtype=bool)
        if not self._solids or len(P) == 0:
            return out
        in_box = np.all((P[:, None, :] >= self._solid_lo[None]) & (P[:, None, :] <= self._solid_hi[None]), axis=2)
        for j in np.flatnonzero(in_box.any(axis=0)):
            idx = np.flatnonzero(in_box[:, j] & ~out)
            if len(idx):
                out[idx] = self._solids[j].contains(P[idx])
        return out

    def _inside_one(self, p) -> bool:
        """Fast single-point inside test: the solids' boxes first, then only the solids whose box holds p."""
        if not self._cells:
            return False
        o, h = self._cell_origin, self._cell_size
        cand = self._cells.get((math.floor((p[0] - o[0]) / h), math.floor((p[1] - o[1]) / h),
                                math.floor((p[2] - o[2]) / h)))
        if not cand:
            return False
        q = np.asarray(p, dtype=np.float64).reshape(1, 3)
        for j in cand:
            s = self._solids[j]
            if np.all(q[0] >= s.lo) and np.all(q[0] <= s.hi) and s.contains(q)[0]:
                return True
        return False

    def clearance(self, points) -> np.ndarray:
        """(n,) float64 distance from each point to the nearest world surface, metres; 0 inside a solid.

        Uses fcl's exact distance, which costs up to about a millisecond per point on large meshes:
        meant for validating a path of hundreds of points, not for the inner loop.
        """
        P = as_points(points, "points", allow_empty=True)
        out = np.empty(len(P))
        fcl = self._fcl
        for i, p in enumerate(P):
            self._probe.setTranslation(p)
            d = fcl.distance(self._probe, self._world_obj, self._dist_request, fcl.DistanceResult())
            out[i] = max(0.0, d + 1e-4) if d > 1e-9 else 0.0
        out[self.inside_solid(P)] = 0.0
        return out

    def height_above(self, point) -> float:
        """Distance straight down from ``point`` to the first surface below, metres (inf if none)."""
        if self._ray_mesh is None:
            trimesh = require("trimesh", "trimesh")
            self._ray_mesh = trimesh.Trimesh(self.mesh.vertices, self.mesh.faces, process=False)
            self._ray_normals = np.array(self._ray_mesh.face_normals)
            self._ray_v0 = np.array(self._ray_mesh.triangles[:, 0])
        p = np.asarray(point, dtype=np.float64).reshape(1, 3)
        tri = int(self._ray_mesh.ray.intersects_first(p, np.array([[0.0, 0.0, -1.0]]))[0])
        if tri < 0:
            return math.inf
        # the hit's height from the triangle's plane n . (x - v0) = 0 (n_z != 0: a vertical ray hit it)
        n = self._ray_normals[tri]
        v0 = self._ray_v0[tri]
        if abs(n[2]) < 1e-12:
            return 0.0
        z = v0[2] - (n[0] * (p[0, 0] - v0[0]) + n[1] * (p[0, 1] - v0[1])) / n[2]
        return float(p[0, 2] - z)


class Bumper:
    """The drone's contact sensor: a body shape placed in a :class:`CollisionWorld`.

    Holds the fcl body object (mutable state), so one bumper per drone.
    """

    def __init__(self, world: CollisionWorld, shape: BodyShape = DEFAULT_BODY):
        self.world = world
        self.shape = shape
        self._body = world.make_body(shape)
        self._sphere = shape.kind == "sphere"
        self._fcl = world._fcl
        # the longest sub-step that cannot skip a surface (module docstring)
        self.max_substep = 0.5 * shape.radius

    def _place(self, p, yaw: float) -> None:
        if self._sphere:
            self._body.setTranslation(p)
        else:
            c, s = math.cos(yaw), math.sin(yaw)
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _R_BODY_CAPSULE
            self._body.setTransform(self._fcl.Transform(R, p))

    def _contact_at(self, p, yaw: float) -> bool:
        self._place(p, yaw)
        return self.world.touches(self._body) or self.world._inside_one(p)

    def contact(self, T_world_body) -> bool:
        """True when the body at ``T_world_body`` touches the world or sits inside a solid."""
        T = np.asarray(T_world_body, dtype=np.float64)
        return self._contact_at(T[:3, 3].copy(), math.atan2(T[1, 0], T[0, 0]))

    def contact_many(self, poses) -> np.ndarray:
        """(n,) bool contact for a stack of (n, 4, 4) poses (no sweeping between them)."""
        return np.array([self.contact(T) for T in np.asarray(poses, dtype=np.float64)], dtype=bool)

    def sweep_xyz_yaw(self, p0, yaw0: float, p1, yaw1: float, tolerance: float = 0.005, start_free: bool = False):
        """Move the body from (p0, yaw0) to (p1, yaw1) in sub-steps; stop at the last free pose.

        Parameters
        ----------
        p0, p1 : (3,) float64
            Start and end positions, metres. A start inside a solid counts as contact at once.
        yaw0, yaw1 : float
            Headings, radians; ``yaw1 - yaw0`` is the turn taken (not wrapped).
        tolerance : float
            The colliding sub-step is bisected until the stop is this close to the contact, metres.
        start_free : bool
            The caller knows the start is free (the end of a free move): skip its inside test.

        Returns
        -------
        p : (3,) float64, yaw : float, hit : bool, fraction : float

        Notes
        -----
        Sub-steps test fcl contact only; the inside-solid test runs on the start and the end
        pose. That suffices: from a free start the body cannot get inside a closed solid
        without touching its surface on a sub-step (module docstring).
        """
        d = p1 - p0
        dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        travel = dist if self._sphere else dist + abs(yaw1 - yaw0) * 0.5 * self.shape.length
        n = max(1, math.ceil(travel / self.max_substep))
        world = self.world
        if not start_free and world._inside_one(p0):
            return p0, yaw0, True, 0.0
        free = 0.0
        for k in range(1, n + 1):
            f = k / n
            self._place(p0 + f * d, yaw0 + f * (yaw1 - yaw0))
            if world.touches(self._body) or (k == n and world._inside_one(p1)):
                lo, hi = free, f
                while (hi - lo) * travel > tolerance:
                    mid = 0.5 * (lo + hi)
                    if self._contact_at(p0 + mid * d, yaw0 + mid * (yaw1 - yaw0)):
                        hi = mid
                    else:
                        lo = mid
                return p0 + lo * d, yaw0 + lo * (yaw1 - yaw0), True, lo
            free = f
        return p1, yaw1, False, 1.0

    def sweep(self, T_from, T_to) -> Sweep:
        """Swept move between two level poses (yaw taken from each, the short way round)."""
        A = np.asarray(T_from, dtype=np.float64)
        B = np.asarray(T_to, dtype=np.float64)
        y0 = math.atan2(A[1, 0], A[0, 0])
        y1 = math.atan2(B[1, 0], B[0, 0])
        y1 = y0 + (y1 - y0 + math.pi) % (2 * math.pi) - math.pi
        p, yaw, hit, frac = self.sweep_xyz_yaw(A[:3, 3].copy(), y0, B[:3, 3].copy(), y1)
        return Sweep(level_pose(p, yaw), hit, frac)


def level_pose(p, yaw: float) -> np.ndarray:
    """(4, 4) T_world_body with roll = pitch = 0, heading ``yaw`` about world z, origin ``p``."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[:3, 3] = p
    return T


def first_collision(bumper: Bumper, poses, stamps=None):
    """Sweep the body along a pose sequence; the first contact, or None when the path is free.

    Parameters
    ----------
    bumper : Bumper
    poses : (n, 4, 4) float64
    stamps : (n,) float64, optional

    Returns
    -------
    None, or (index, stamp, position (3,)) of the first contact: ``index`` is the pose
    at the end of the segment that collided (0 when the first pose is already in contact).
    """
    P = np.asarray(poses, dtype=np.float64)
    if len(P) == 0:
        return None
    if bumper.contact(P[0]):
        return 0, None if stamps is None else float(stamps[0]), P[0, :3, 3].copy()
    for i in range(1, len(P)):
        s = bumper.sweep(P[i - 1], P[i])
        if s.hit:
            t = None
            if stamps is not None:
                t = float(stamps[i - 1] + s.fraction * (stamps[i] - stamps[i - 1]))
            return i, t, s.T_world_body[:3, 3].copy()
    return None


def collision_world_for(world) -> CollisionWorld:
    """The :class:`CollisionWorld` of a :class:`~geoexplore.sim.world.World` (its mesh without the sky)."""
    return CollisionWorld(getattr(world, "solid_mesh", world.mesh))
