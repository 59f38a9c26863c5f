"""Ground truth of a world: inside tests, surface samples and the voxel occupancy grid over Ω.

Voxel keys follow OctoMap: a point ``p`` lies in the voxel with integer key
``floor(p / resolution)`` per axis, so voxel boundaries sit at integer
multiples of the resolution. A voxel is *occupied* when some point of a closed
solid has its key; solids count inside, not only on their surface.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import Cuboid
from geoexplore.geometry.checks import as_points
from geoexplore.sim.spec import Box, Cylinder, Roof

# relative slack when a coordinate lands on a voxel boundary up to rounding (4.0 / 0.1 = 40.000000000000001)
_KEY_EPS = 1e-9


def voxel_keys(points, resolution: float) -> np.ndarray:
    """OctoMap-style integer keys ``floor(p / resolution)`` of (n, 3) points, (n, 3) int64."""
    P = as_points(points, "points", allow_empty=True)
    return np.floor(P / resolution + _KEY_EPS).astype(np.int64)


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A boolean voxel grid over Ω.

    Attributes
    ----------
    origin : (3,) float64
        Minimum corner of voxel ``[0, 0, 0]``, metres (an integer multiple of ``resolution``).
    resolution : float
        Voxel edge, metres.
    occupied : (nx, ny, nz) bool, read-only
        True where a solid is.
    """

    origin: np.ndarray
    resolution: float
    occupied: np.ndarray

    @property
    def shape(self) -> tuple:
        return self.occupied.shape

    @property
    def key_origin(self) -> np.ndarray:
        """(3,) int64 OctoMap key of voxel ``[0, 0, 0]``."""
        return np.rint(self.origin / self.resolution).astype(np.int64)

    @property
    def n_occupied(self) -> int:
        return int(np.count_nonzero(self.occupied))

    @property
    def occupied_fraction(self) -> float:
        return self.n_occupied / self.occupied.size

    def index_of(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Grid indices (n, 3) int64 of (n, 3) points and an (n,) bool mask of those inside the grid."""
        idx = voxel_keys(points, self.resolution) - self.key_origin
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        return idx, inside

    def occupied_at(self, points) -> np.ndarray:
        """(n,) bool: the voxel containing each point is occupied (False outside the grid)."""
        idx, inside = self.index_of(points)
        out = np.zeros(len(idx), bool)
        i = idx[inside]
        out[inside] = self.occupied[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def centers(self, mask=None) -> np.ndarray:
        """(m, 3) centres of the voxels where ``mask`` (default: ``occupied``) is True, metres."""
        m = self.occupied if mask is None else np.asarray(mask, bool)
        return (np.argwhere(m) + 0.5) * self.resolution + self.origin


def grid_keys(omega: Cuboid, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Key range ``[k_lo, k_hi)`` (two (3,) int64) of the voxels that cover Ω."""
    res = float(resolution)
    if not np.isfinite(res) or res <= 0:
        raise SimError(f"resolution must be a finite number > 0, got {resolution!r}")
    k_lo = np.floor(omega.lo_array / res + _KEY_EPS).astype(np.int64)
    k_hi = np.ceil(omega.hi_array / res - _KEY_EPS).astype(np.int64)
    if np.prod((k_hi - k_lo).astype(float)) > 2e9:
        raise SimError(f"resolution {res} m gives more than 2e9 voxels over Ω; use a coarser one")
    return k_lo, k_hi


def roof_planes(roof: Roof) -> np.ndarray:
    """(5, 4) outward face planes ``[n, d]`` (``n·p <= d`` inside) of a gable-roof prism, world frame."""
    L, W, H = roof.size
    c, s = np.cos(roof.yaw), np.sin(roof.yaw)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    k = np.hypot(H, W / 2)
    normals = [ex, -ex, -ez, (H * ey + (W / 2) * ez) / k, (-H * ey + (W / 2) * ez) / k]
    base = np.asarray(roof.center, float)
    # plane offsets through known points: the end caps, the bottom, and the ridge for both slopes
    points = [base + ex * L / 2, base - ex * L / 2, base, base + ez * H, base + ez * H]
    return np.array([np.r_[n, np.dot(n, p)] for n, p in zip(normals, points)])


def _box_local(box: Box, P: np.ndarray) -> np.ndarray:
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    d = P - np.asarray(box.center)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def inside_primitive(solid, P: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(n,) bool: points deeper than ``margin`` inside one solid (negative margin grows it)."""
    if isinstance(solid, Box):
        loc = _box_local(solid, P)
        return np.all(np.abs(loc) <= np.asarray(solid.size) / 2 - margin, axis=1)
    if isinstance(solid, Roof):
        pl = roof_planes(solid)
        return np.all(P @ pl[:, :3].T <= pl[:, 3] - margin, axis=1)
    if isinstance(solid, Cylinder):
        b = np.asarray(solid.base)
        dz = P[:, 2] - b[2]
        frac = np.clip(dz / solid.height, 0.0, 1.0)
        r = solid.radius + (solid.r_top - solid.radius) * frac
        rho = np.hypot(P[:, 0] - b[0], P[:, 1] - b[1])
        return (dz >= margin) & (dz <= solid.height - margin) & (rho <= r - margin)
    # a watertight trimesh (a loaded mesh object); margin is ignored
    return mesh_contains(solid, P)


# three irrational, non-coplanar directions: a ray grazing an edge in one of them rarely does in the others
_PARITY_DIRS = np.array([[0.4395064455, 0.6175986299, 0.6522315667],
                         [-0.7071067812, 0.3090169944, -0.6360098981],
                         [0.1986693308, -0.8660254038, 0.4588314677]])


def mesh_contains(mesh, P: np.ndarray) -> np.ndarray:
    """(n,) bool: points inside a watertight mesh, by a majority vote of three ray-parity tests.

    trimesh's ``contains`` casts one ray per point, and a ray through a shared
    edge (a box centre seen along a face diagonal) counts the crossing twice;
    the vote makes that harmless.
    """
    P = np.asarray(P, np.float64)
    if len(P) == 0:
        return np.zeros(0, bool)
    lo, hi = mesh.bounds
    cand = np.flatnonzero(np.all((P >= lo) & (P <= hi), axis=1))
    out = np.zeros(len(P), bool)
    if len(cand) == 0:
        return out
    votes = np.zeros(len(cand), np.int64)
    for d in _PARITY_DIRS:
        d = d / np.linalg.norm(d)
        tri, ray = mesh.ray.intersects_id(P[cand], np.broadcast_to(d, (len(cand), 3)), multiple_hits=True)
        counts = np.bincount(np.asarray(ray, np.int64), minlength=len(cand))
        votes += counts % 2
    out[cand] = votes >= 2
    return out


def _box_voxels(box: Box, k_lo, k_hi, res, out) -> None:
    c = np.asarray(box.center)
    half = np.asarray(box.size) / 2
    cs, sn = abs(np.cos(box.yaw)), abs(np.sin(box.yaw))
    ext = np.array([cs * half[0] + sn * half[1], sn * half[0] + cs * half[1], half[2]])
    a, b = c - ext, c + ext
    # keys of the closed interval [a, b]: floor(a/res) .. floor(b/res)  (OctoMap convention)
    ka = np.maximum(np.floor(a / res + _KEY_EPS).astype(np.int64), k_lo)
    kb = np.minimum(np.floor(b / res + _KEY_EPS).astype(np.int64), k_hi - 1)
    if np.any(kb < ka):
        return
    sl = tuple(slice(ka[i] - k_lo[i], kb[i] - k_lo[i] + 1) for i in range(3))
    aligned = min(sn, cs) < 1e-12
    if aligned:
        out[sl] = True
        return
    # rotated about z: separating-axis test of each voxel square against the rotated rectangle
    h = res / 2
    xs = (np.arange(ka[0], kb[0] + 1) + 0.5) * res - c[0]
    ys = (np.arange(ka[1], kb[1] + 1) + 0.5) * res - c[1]
    dx, dy = np.meshgrid(xs, ys, indexing="ij")
    cth, sth = np.cos(box.yaw), np.sin(box.yaw)
    proj = h * (cs + sn)
    hit = (np.abs(cth * dx + sth * dy) <= half[0] + proj) & (np.abs(-sth * dx + cth * dy) <= half[1] + proj)
    out[sl] |= hit[:, :, None]


def _cylinder_voxels(cyl: Cylinder, k_lo, k_hi, res, out) -> None:
    b = np.asarray(cyl.base)
    rmax = max(cyl.radius, cyl.r_top)
    a = np.array([b[0] - rmax, b[1] - rmax, b[2]])
    e = np.array([b[0] + rmax, b[1] + rmax, b[2] + cyl.height])
    ka = np.maximum(np.floor(a / res + _KEY_EPS).astype(np.int64), k_lo)
    kb = np.minimum(np.floor(e / res + _KEY_EPS).astype(np.int64), k_hi - 1)
    if np.any(kb < ka):
        return
    h = res / 2
    xs = (np.arange(ka[0], kb[0] + 1) + 0.5) * res - b[0]
    ys = (np.arange(ka[1], kb[1] + 1) + 0.5) * res - b[1]
    dx, dy = np.meshgrid(xs, ys, indexing="ij")
    # squared distance from the axis to the nearest point of each voxel's square
    d2 = np.maximum(np.abs(dx) - h, 0.0) ** 2 + np.maximum(np.abs(dy) - h, 0.0) ** 2
    for kz in range(ka[2], kb[2] + 1):
        z0 = max(kz * res, b[2]) - b[2]
        z1 = min((kz + 1) * res, b[2] + cyl.height) - b[2]
        r = max(cyl.radius + (cyl.r_top - cyl.radius) * z / cyl.height for z in (z0, z1))
        out[ka[0] - k_lo[0] : kb[0] - k_lo[0] + 1, ka[1] - k_lo[1] : kb[1] - k_lo[1] + 1, kz - k_lo[2]] |= d2 <= r * r


def _convex_voxels(planes: np.ndarray, lo: np.ndarray, hi: np.ndarray, k_lo, k_hi, res, out) -> None:
    """Voxels a convex polytope ``{p: n·p <= d}`` with bounding box [lo, hi] touches.

    Separating-axis test on the polytope's face normals and the grid axes: exact except that
    edge-edge axes are skipped, so a voxel just off an edge may count (conservative).
    """
    ka = np.maximum(np.floor(lo / res + _KEY_EPS).astype(np.int64), k_lo)
    kb = np.minimum(np.floor(hi / res + _KEY_EPS).astype(np.int64), k_hi - 1)
    if np.any(kb < ka):
        return
    g = np.stack(np.meshgrid(*[(np.arange(ka[i], kb[i] + 1) + 0.5) * res for i in range(3)], indexing="ij"), -1)
    h = res / 2
    hit = np.ones(g.shape[:3], bool)
    for n0, n1, n2, d in planes:
        hit &= g @ np.array([n0, n1, n2]) - d <= h * (abs(n0) + abs(n1) + abs(n2))
    sl = tuple(slice(ka[i] - k_lo[i], kb[i] - k_lo[i] + 1) for i in range(3))
    out[sl] |= hit


def _roof_voxels(roof: Roof, k_lo, k_hi, res, out) -> None:
    L, W, H = roof.size
    c, s = abs(np.cos(roof.yaw)), abs(np.sin(roof.yaw))
    ext = np.array([c * L / 2 + s * W / 2, s * L / 2 + c * W / 2])
    base = np.asarray(roof.center, float)
    lo = np.r_[base[:2] - ext, base[2]]
    hi = np.r_[base[:2] + ext, base[2] + H]
    _convex_voxels(roof_planes(roof), lo, hi, k_lo, k_hi, res, out)


def _mesh_voxels(mesh, k_lo, k_hi, res, out, seed: int = 0) -> None:
    """Voxels a mesh object touches (dense surface samples) plus, when watertight, those whose centre it contains."""
    shape = np.array(out.shape)
    area = float(mesh.area)
    n = int(min(5_000_000, max(10_000, 16 * area / (res * res))))
    pts = sample_faces(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.ones(len(mesh.faces), bool), n, seed)
    idx = voxel_keys(pts, res) - k_lo
    ok = np.all((idx >= 0) & (idx < shape), axis=1)
    idx = idx[ok]
    out[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    if mesh.is_watertight:
        lo = np.maximum(np.floor(mesh.bounds[0] / res).astype(np.int64), k_lo)
        hi = np.minimum(np.floor(mesh.bounds[1] / res).astype(np.int64), k_hi - 1)
        if np.all(hi >= lo):
            g = np.stack(np.meshgrid(*[np.arange(lo[i], hi[i] + 1) for i in range(3)], indexing="ij"), -1)
            g = g.reshape(-1, 3)
            inside = mesh_contains(mesh, (g + 0.5) * res)
            g = g[inside] - k_lo
            out[g[:, 0], g[:, 1], g[:, 2]] = True


def occupancy_grid(solids, omega: Cuboid, resolution: float) -> OccupancyGrid:
    """Voxelise solids over Ω (see the module docstring for the key convention).

    Parameters
    ----------
    solids : sequence of Box, Roof, Cylinder or watertight trimesh.Trimesh
    omega : Cuboid
    resolution : float
        Voxel edge, metres.
    """
    res = float(resolution)
    k_lo, k_hi = grid_keys(omega, res)
    out = np.zeros(tuple(int(v) for v in (k_hi - k_lo)), bool)
    for s in solids:
        if isinstance(s, Box):
            _box_voxels(s, k_lo, k_hi, res, out)
        elif isinstance(s, Cylinder):
            _cylinder_voxels(s, k_lo, k_hi, res, out)
        elif isinstance(s, Roof):
            _roof_voxels(s, k_lo, k_hi, res, out)
        else:
            _mesh_voxels(s, k_lo, k_hi, res, out)
    out.flags.writeable = False
    return OccupancyGrid(k_lo.astype(np.float64) * res, res, out)


def sample_faces(vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray, n: int, seed,
                 return_faces: bool = False):
    """Area-uniform samples on the faces where ``face_mask`` is True.

    Returns
    -------
    points : (n, 3) float64, metres
    face_index : (n,) int64
        Index into ``faces`` of each sample's face (only with ``return_faces``).
    """
    rng = np.random.default_rng(seed)
    tri = vertices[faces[face_mask]]
    if len(tri) == 0:
        raise SimError("no surface to sample")
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    which = rng.choice(len(tri), size=n, p=areas / areas.sum())
    # uniform barycentric coordinates by the square-root trick (Osada et al. 2002, eq. 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    t = tri[which]
    pts = (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]
    if return_faces:
        return pts, np.flatnonzero(face_mask)[which]
    return pts
