"""Synthetic depth-camera scans of a box room, for tests and benchmarks (numpy only).

A room is an axis-aligned hollow box with solid boxes inside. A scan casts
rays through a random subset of a pinhole camera's pixels and returns the first
hit of each (slab method), like a depth camera.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.geometry import ARDRONE_FRONT, PinholeCamera
from geoexplore.geometry.transforms import T_BODY_CAM


@dataclass(frozen=True)
class BoxRoom:
    """Room interior ``[lo, hi]`` and solid boxes ``(m, 2, 3)`` (lo, hi rows), metres."""

    lo: np.ndarray
    hi: np.ndarray
    boxes: np.ndarray


def random_room(rng: np.random.Generator, size=(12.0, 10.0, 3.0), n_boxes: int = 12) -> BoxRoom:
    """A room ``[0, size]`` with ``n_boxes`` random boxes standing on the floor."""
    size = np.asarray(size, float)
    lo = rng.uniform([0.5, 0.5, 0.0], [size[0] - 1.5, size[1] - 1.5, 0.0], (n_boxes, 3))
    ext = rng.uniform([0.3, 0.3, 0.4], [1.5, 1.5, size[2] * 0.9], (n_boxes, 3))
    hi = np.minimum(lo + ext, size)
    return BoxRoom(np.zeros(3), size, np.stack([lo, hi], axis=1))


def _ray_box_enter(o, d, lo, hi):
    """Entry distance (n,) of rays into box [lo, hi] (inf when missed or behind)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def _ray_box_exit(o, d, lo, hi):
    """Exit distance (n,) of rays starting inside box [lo, hi]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    return np.nanmin(np.maximum(t1, t2), axis=1)


def depth_scan(room: BoxRoom, T_world_cam: np.ndarray, n_points: int, rng: np.random.Generator,
               camera: PinholeCamera | None = None, noise: float = 0.0) -> np.ndarray:
    """(n, 3) world points: first hits of ``n_points`` random pixel rays (no range limit).

    Parameters
    ----------
    room : BoxRoom
    T_world_cam : (4, 4) float64
        Camera pose (OpenCV camera frame).
    n_points : int
    rng : numpy Generator
    camera : PinholeCamera
        Default: the AR.Drone front camera (640×360).
    noise : float
        Standard deviation of range noise, metres.
    """
    cam = camera or ARDRONE_FRONT
    u = rng.uniform(-0.5, cam.width - 0.5, n_points)
    v = rng.uniform(-0.5, cam.height - 0.5, n_points)
    dc = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(n_points)], axis=1)
    dw = dc @ T_world_cam[:3, :3].T
    dw /= np.linalg.norm(dw, axis=1, keepdims=True)
    o = np.broadcast_to(T_world_cam[:3, 3], dw.shape)
    t = _ray_box_exit(o, dw, room.lo, room.hi)
    for b in room.boxes:
        t = np.minimum(t, _ray_box_enter(o, dw, b[0], b[1]))
    if noise > 0:
        t = t + rng.normal(0.0, noise, t.shape)
    return o + dw * t[:, None]


def free_poses(room: BoxRoom, n: int, rng: np.random.Generator, height=(0.8, 2.2), margin: float = 0.5):
    """``n`` camera poses T_world_cam (n, 4, 4) at random free positions with random yaw (body level)."""
    out = []
    while len(out) < n:
        p = rng.uniform(room.lo + margin, room.hi - margin)
        p[2] = rng.uniform(*height)
        if any(np.all(p > b[0] - margin) and np.all(p < b[1] + margin) for b in room.boxes):
            continue
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        Twb = np.eye(4)
        Twb[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        Twb[:3, 3] = p
        out.append(Twb @ T_BODY_CAM)
    return np.array(out)
