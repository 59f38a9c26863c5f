"""The fallback renderer: one embree ray per pixel centre (trimesh + embreex), textured by a numba kernel.

It reproduces the GL renderer's image formation: the same per-face texture
maps, the same mip pyramid and trilinear filter, and the same level of detail
``λ = log2 max(|∂(s, t)/∂u|, |∂(s, t)/∂v|)`` (OpenGL 4.5 spec, eq. 8.7),
whose texture-coordinate derivatives are computed analytically per pixel
instead of from 2x2 quads. For a planar face with unit normal ``n`` hit at
depth ``Z`` along the ray ``d(u, v)`` (camera z component 1), the surface
point moves with the pixel as ``∂p/∂u = Z (∂d/∂u − d (n·∂d/∂u) / (n·d))``.
"""

import logging

import numpy as np
from numba import njit, prange

from geoexplore.errors import SimError
from geoexplore.geometry import PinholeCamera
from geoexplore.sim.renderer import RenderedFrame, check_pose
from geoexplore.sim.textures import mip_pyramid

log = logging.getLogger(__name__)


class TextureSampler:
    """Trilinear, mipmapped, repeat-wrapped sampling of a (layers, s, s) uint8 texture stack, as GL does it.

    The pyramid is stored flat: texel ``(level, layer, row, col)`` is at
    ``base[level] + (layer * n_level + row) * n_level + col`` with ``n_level = s >> level``.
    """

    def __init__(self, stack: np.ndarray):
        pyramids = [mip_pyramid(layer) for layer in stack]
        n_levels = len(pyramids[0])
        levels = [np.stack([p[L] for p in pyramids]) for L in range(n_levels)]
        self.size = stack.shape[1]
        self.sizes = np.array([lv.shape[1] for lv in levels], np.int64)
        self.base = np.cumsum([0] + [lv.size for lv in levels[:-1]]).astype(np.int64)
        self.data = np.concatenate([lv.ravel() for lv in levels])

    def sample(self, layer, s, t, lod):
        """Texel values (n,) float32 in 0..1 at texture coordinates (s, t) (tiles) and level of detail ``lod``."""
        out = np.empty(len(s), np.float32)
        _sample(self.data, self.base, self.sizes, np.asarray(layer, np.int64), np.asarray(s, np.float64),
                      np.asarray(t, np.float64), np.asarray(lod, np.float64), out)
        return out


@njit(cache=True, nogil=True, inline="always")
def _bilinear(data, base, sizes, level, layer, s, t):  # pragma: no cover - compiled
    """GL's LINEAR filter with REPEAT wrap on one mip level (texel centres at (i + 0.5) / n)."""
    n = sizes[level]
    x = s * n - 0.5
    y = t * n - 0.5
    x0f = np.floor(x)
    y0f = np.floor(y)
    fx = x - x0f
    fy = y - y0f
    x0 = int(x0f) % n
    y0 = int(y0f) % n
    x1 = (x0 + 1) % n
    y1 = (y0 + 1) % n
    b = base[level] + layer * n * n
    a00 = np.float64(data[b + y0 * n + x0])
    a01 = np.float64(data[b + y0 * n + x1])
    a10 = np.float64(data[b + y1 * n + x0])
    a11 = np.float64(data[b + y1 * n + x1])
    return ((a00 * (1 - fx) + a01 * fx) * (1 - fy) + (a10 * (1 - fx) + a11 * fx) * fy) / 255.0


@njit(cache=True, nogil=True, inline="always")
def _trilinear(data, base, sizes, layer, s, t, lod):  # pragma: no cover - compiled
    """GL's LINEAR_MIPMAP_LINEAR minification, LINEAR magnification (lod <= 0)."""
    max_level = sizes.shape[0] - 1
    if not np.isfinite(lod):
        lod = max_level
    if lod <= 0.0:
        return _bilinear(data, base, sizes, 0, layer, s, t)
    lam = min(lod, float(max_level))
    L = int(np.floor(lam))
    frac = lam - L
    v0 = _bilinear(data, base, sizes, L, layer, s, t)
    if L < max_level and frac > 0.0:
        v1 = _bilinear(data, base, sizes, L + 1, layer, s, t)
        v0 = v0 + (v1 - v0) * frac
    return v0


@njit(cache=True, nogil=True, parallel=True)
def _sample(data, base, sizes, layer, s, t, lod, out):  # pragma: no cover - compiled
    for i in prange(s.shape[0]):
        out[i] = _trilinear(data, base, sizes, layer[i], s[i], t[i], lod[i])


@njit(cache=True, nogil=True, parallel=True)
def _shade(tri, d, o, du_w, dv_w, normals, v0, uvmap, layers, shades, sky, data, base, sizes, size,
           grey, depth):  # pragma: no cover - compiled
    """Depth, texture coordinates, level of detail and grey of every pixel's first hit (module docstring)."""
    for i in prange(tri.shape[0]):
        f = tri[i]
        if f < 0:
            grey[i] = 0.0
            depth[i] = 0.0
            continue
        n0, n1, n2 = normals[f, 0], normals[f, 1], normals[f, 2]
        nd = n0 * d[i, 0] + n1 * d[i, 1] + n2 * d[i, 2]
        if abs(nd) < 1e-12:
            nd = 1e-12
        # ray parameter = z-depth, since the camera-frame ray has z = 1
        Z = (n0 * (v0[f, 0] - o[0]) + n1 * (v0[f, 1] - o[1]) + n2 * (v0[f, 2] - o[2])) / nd
        ndu = (n0 * du_w[0] + n1 * du_w[1] + n2 * du_w[2]) / nd
        ndv = (n0 * dv_w[0] + n1 * dv_w[1] + n2 * dv_w[2]) / nd
        u_tex = 0.0
        v_tex = 0.0
        rho_u = 0.0
        rho_v = 0.0
        for k in range(2):
            acc = uvmap[f, k, 3]
            gu = 0.0
            gv = 0.0
            for j in range(3):
                acc += uvmap[f, k, j] * (o[j] + Z * d[i, j])
                gu += uvmap[f, k, j] * Z * (du_w[j] - d[i, j] * ndu)  # d(uv)/du
                gv += uvmap[f, k, j] * Z * (dv_w[j] - d[i, j] * ndv)
            if k == 0:
                u_tex = acc
            else:
                v_tex = acc
            rho_u += gu * gu
            rho_v += gv * gv
        rho = np.sqrt(max(rho_u, rho_v)) * size
        lod = np.log2(rho) if rho > 0 else -1.0
        g = _trilinear(data, base, sizes, layers[f], u_tex, v_tex, lod) * shades[f]
        grey[i] = min(max(g, 0.0), 1.0)
        depth[i] = 0.0 if sky[f] else Z


class RayRenderer:
    """Embree ray-casting renderer of a world for one pinhole camera (the GL renderer's fallback)."""

    def __init__(self, world, camera: PinholeCamera):
        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        except ImportError as exc:  # embreex missing: trimesh's pure-python rays would take minutes per frame
            raise SimError(f"the ray-casting renderer needs embreex: pip install embreex ({exc})") from None
        self.camera = camera
        self.world = world
        self._rays = RayMeshIntersector(world.mesh)
        m = world.mesh
        self._normals = np.asarray(m.face_normals, np.float64)
        self._v0 = np.asarray(m.vertices, np.float64)[np.asarray(m.faces)[:, 0]]
        self._sampler = TextureSampler(world.texture_stack())
        s = world.surfaces
        self._uv = np.asarray(s.face_uv)
        self._layer = np.asarray(s.face_material, np.int64)
        self._shade = np.asarray(s.face_shade, np.float32)
        self._sky = np.asarray(s.face_is_sky)
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        # camera-frame rays through the pixel centres, z component 1 (so the ray parameter is the z-depth)
        self._d_cam = np.stack([(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy,
                                np.ones(u.size)], axis=1)
        self._open = True

    @property
    def closed(self) -> bool:
        return not self._open

    def render(self, T_world_cam) -> RenderedFrame:
        """Render grey + depth for a camera at ``T_world_cam`` (4, 4)."""
        if not self._open:
            raise SimError("renderer is closed")
        T = check_pose(T_world_cam)
        cam = self.camera
        R, o = T[:3, :3], T[:3, 3]
        d = self._d_cam @ R.T
        origins = np.broadcast_to(o, d.shape)
        tri = np.asarray(self._rays.intersects_first(origins, d), np.int64)
        n = cam.width * cam.height
        grey = np.empty(n, np.float64)
        depth = np.empty(n, np.float32)
        smp = self._sampler
        _shade(tri, d, o, R[:, 0] / cam.fx, R[:, 1] / cam.fy, self._normals, self._v0, self._uv,
                      self._layer, self._shade, self._sky, smp.data, smp.base, smp.sizes, float(smp.size),
                      grey, depth)
        grey8 = np.floor(grey * 255.0 + 0.5).astype(np.uint8)  # unorm conversion rounds to nearest
        return RenderedFrame(grey8.reshape(cam.height, cam.width), depth.reshape(cam.height, cam.width))

    def close(self) -> None:
        """Drop the embree scene (idempotent)."""
        self._open = False
        self._rays = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
