"""Synthetic scenes with known ground truth for unit tests (after gtsam's ``visual_data_generator``).

Random 3-D points with random ORB-like descriptors are observed by a sequence of
cameras; each observation is the ideal projection plus Gaussian pixel noise, the
point's descriptor with a few bits flipped, and a pyramid level from its distance.
The result is an :class:`~geoexplore.slam.orb.OrbFeatures` per view, so matching,
initialisation and tracking can be tested without images.
"""

from dataclasses import dataclass

import numpy as np

from geoexplore.geometry.camera import ARDRONE_FRONT, PinholeCamera
from geoexplore.slam.orb import OrbFeatures

MOTIONS = ("forward", "sideways", "orbit", "static", "rotation")


@dataclass(frozen=True)
class SyntheticScene:
    """Points, descriptors and camera poses.

    Attributes
    ----------
    points_world : (n, 3) float64
    descriptors : (n, 32) uint8
    poses : (m, 4, 4) float64
        ``T_world_cam`` of each view (OpenCV camera frame; view 0 is the identity).
    camera : PinholeCamera
    """

    points_world: np.ndarray
    descriptors: np.ndarray
    poses: np.ndarray
    camera: PinholeCamera

    def T_cam_world(self, i: int) -> np.ndarray:
        return np.linalg.inv(self.poses[i])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def make_scene(n_points: int = 1500, n_views: int = 10, motion: str = "sideways", step: float = 0.05,
               depth=(2.0, 6.0), camera: PinholeCamera = ARDRONE_FRONT, seed=0) -> SyntheticScene:
    """A random scene in front of the first camera and a camera path through it.

    Parameters
    ----------
    n_points : int
    n_views : int
    motion : {"forward", "sideways", "orbit", "static", "rotation"}
        Camera motion per view: ``step`` metres along z or x, an orbit about the scene
        centre, no motion, or a pure rotation of ``step`` radians about the y axis.
    step : float
    depth : (float, float)
        Depth range of the points in view 0, metres.
    camera : PinholeCamera
    seed : int or numpy.random.Generator
    """
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    z = rng.uniform(depth[0], depth[1], n_points)
    # spread the points a little wider than the first view's frustum
    u = rng.uniform(-0.3 * camera.width, 1.3 * camera.width, n_points)
    v = rng.uniform(-0.3 * camera.height, 1.3 * camera.height, n_points)
    pts = np.c_[(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z]
    desc = rng.integers(0, 256, (n_points, 32), dtype=np.uint8)
    centre = np.array([0.0, 0.0, 0.5 * (depth[0] + depth[1])])
    poses = np.repeat(np.eye(4)[None], n_views, axis=0)
    for i in range(n_views):
        if motion == "forward":
            poses[i, 2, 3] = step * i
        elif motion == "sideways":
            poses[i, 0, 3] = step * i
        elif motion == "orbit":
            a = step * i / np.linalg.norm(centre)  # arc length step along a circle through the origin
            R = _rot_y(-a)
            poses[i, :3, :3] = R
            poses[i, :3, 3] = centre - R @ centre
        elif motion == "rotation":
            poses[i, :3, :3] = _rot_y(step * i)
    return SyntheticScene(pts, desc, poses, camera)


def observe(scene: SyntheticScene, i: int, noise_px: float = 0.5, flip_bits: int = 4, scale_factor: float = 1.2,
            n_levels: int = 8, outlier_fraction: float = 0.0, seed=0):
    """The features view ``i`` would extract.

    Returns
    -------
    features : OrbFeatures
        Undistorted keypoints (the scene camera has no distortion), shuffled.
    point_index : (k,) intp
        Index into ``scene.points_world`` of each keypoint (-1 for injected outliers).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    cam = scene.camera
    T = np.linalg.inv(scene.poses[i])
    pc = scene.points_world @ T[:3, :3].T + T[:3, 3]
    uv, front = cam.project(np.where(pc[:, 2:3] > 1e-6, pc, np.array([0.0, 0.0, -1.0])))
    ok = front & cam.in_image(np.nan_to_num(uv, nan=-1e9), margin=20)
    idx = np.flatnonzero(ok)
    uv = uv[idx] + rng.normal(0.0, noise_px, (len(idx), 2))
    dist = np.linalg.norm(pc[idx], axis=1)
    # level from distance so that the same point is seen one level coarser when 1.2x closer
    lv = np.clip(np.floor(np.log(np.maximum(6.0 / dist, 1.0)) / np.log(scale_factor)), 0, n_levels - 1).astype(np.int32)
    desc = scene.descriptors[idx].copy()
    for _ in range(flip_bits):
        byte = rng.integers(0, 32, len(idx))
        bit = rng.integers(0, 8, len(idx)).astype(np.uint8)
        desc[np.arange(len(idx)), byte] ^= (1 << bit).astype(np.uint8)
    n_out = int(round(outlier_fraction * len(idx)))
    if n_out:
        o_uv = np.c_[rng.uniform(20, cam.width - 20, n_out), rng.uniform(20, cam.height - 20, n_out)]
        uv = np.vstack([uv, o_uv])
        desc = np.vstack([desc, rng.integers(0, 256, (n_out, 32), dtype=np.uint8)])
        lv = np.r_[lv, np.zeros(n_out, np.int32)]
        idx = np.r_[idx, -np.ones(n_out, np.intp)]
    perm = rng.permutation(len(idx))
    uv, desc, lv, idx = uv[perm], desc[perm], lv[perm], idx[perm]
    feats = OrbFeatures(uv, uv.copy(), lv, np.zeros(len(idx)), np.ones(len(idx)), desc, scale_factor)
    return feats, idx.astype(np.intp)
