"""Oracle perception: sparse points sampled from the rendered depth, at the true pose.

It replaces SLAM so the planner can be judged alone. Pixels are taken on a regular grid
with a stride of ``s`` pixels whose offset is drawn at random (seeded) per scan, so
successive scans fill each other's gaps. The stride is chosen so neighbouring rays are
about one voxel apart at the sensor range (``s = fx * resolution / max_range``): sparser
rays leave unobserved voxels between them far away, and every such gap is a frontier.
A pixel with depth is unprojected with the pinhole model
(``X_cam = depth * K^-1 (u, v, 1)``); a pixel without a surface (sky) becomes a ray of
length ``1.5 * max_range``, which the map treats as OctoMap treats a point beyond the
range: it clears free space up to ``max_range`` and marks nothing occupied.
"""

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One scan for the occupancy map.

    Attributes
    ----------
    points : (n, 3) float64
        End points in the world frame, metres.
    origin : (3,) float64
        Sensor origin (camera centre) in the world, metres.
    stamp : float
        Seconds, simulated clock.
    n_nan, n_outside : int
        Points dropped before the map saw them (non-finite; outside Ω).
    free_ends : (m, 3) float64
        Free-only rays from ``origin``: they clear space up to these points and mark nothing occupied.
    """

    points: np.ndarray = field(repr=False)
    origin: np.ndarray
    stamp: float
    n_nan: int = 0
    n_outside: int = 0
    free_ends: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)


def grid_stride(camera, resolution: float, max_range: float) -> int:
    """Pixel stride that puts neighbouring rays about one voxel apart at ``max_range``."""
    return int(max(1, np.floor(min(camera.fx, camera.fy) * resolution / max_range)))


def sample_depth_points(depth: np.ndarray, camera, T_world_cam: np.ndarray, stride: int, rng: np.random.Generator,
                        max_range: float) -> np.ndarray:
    """World points from a randomly offset pixel grid of a z-depth image.

    Parameters
    ----------
    depth : (h, w) float32
        Metric z-depth, 0 where there is no surface.
    camera : PinholeCamera
    T_world_cam : (4, 4) float64
    stride : int
        Grid spacing, pixels.
    rng : numpy.random.Generator
        Draws the grid offset.
    max_range : float
        No-surface pixels give points at ``1.5 * max_range`` along their ray, metres.

    Returns
    -------
    (n, 3) float64, with n = ceil(w / stride) * ceil(h / stride) (about)
    """
    h, w = depth.shape
    du, dv = rng.integers(0, stride, 2)
    uu, vv = np.meshgrid(np.arange(du, w, stride), np.arange(dv, h, stride))
    u, v = uu.ravel(), vv.ravel()
    n = u.size
    z = depth[v, u].astype(np.float64)
    x = (u - camera.cx) / camera.fx
    y = (v - camera.cy) / camera.fy
    rays = np.stack([x, y, np.ones(n)], axis=1)
    sky = ~(z > 0)
    pts = rays * z[:, None]
    if sky.any():
        r = rays[sky]
        pts[sky] = r / np.linalg.norm(r, axis=1, keepdims=True) * (1.5 * max_range)
    return pts @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


class OraclePerception:
    """Scans at a fixed rate from the rendered depth and the true pose.

    Parameters
    ----------
    camera : PinholeCamera
    stride : int
        Pixel grid spacing (:func:`grid_stride`).
    rate_hz : float
        Scans per simulated second.
    max_range : float
    seed : int
    """

    def __init__(self, camera, stride: int, rate_hz: float, max_range: float, seed: int):
        self.camera = camera
        self.stride = int(stride)
        self.period = 1.0 / float(rate_hz)
        self.max_range = float(max_range)
        self.rng = np.random.default_rng([int(seed), 7001])
        self._next = 0.0

    def due(self, stamp: float) -> bool:
        """True when a scan is due at ``stamp`` (a render is needed)."""
        return stamp + 1e-9 >= self._next

    def scan(self, stamp: float, depth: np.ndarray, T_world_cam: np.ndarray) -> Scan:
        """The scan at ``stamp`` from a rendered depth image; schedules the next one."""
        self._next = stamp + self.period
        pts = sample_depth_points(depth, self.camera, T_world_cam, self.stride, self.rng, self.max_range)
        return Scan(pts, T_world_cam[:3, 3].copy(), float(stamp))
