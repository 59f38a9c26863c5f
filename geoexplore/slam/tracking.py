"""Frame-to-map tracking (ORB-SLAM ``Tracking``): motion model, reference keyframe, local map.

Functions take the map and the frame explicitly; the only state is in :class:`Frame`
(the current image's features and matches) and in the system that calls them.
Pose optimisation is the GTSAM back end's :func:`geoexplore.slam.backend.optimize_pose`.
"""

import itertools
import logging
import operator
from collections import Counter
from dataclasses import dataclass

import numpy as np

from geoexplore.slam import backend
from geoexplore.slam.config import TrackingConfig
from geoexplore.slam.map import Keyframe, Map
from geoexplore.slam.matching import TH_HIGH, TH_LOW, match_masked, rotation_consistent, search_by_projection
from geoexplore.slam.orb import OrbFeatures
from geoexplore.slam.seeding import pnp_ransac

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImageBounds:
    """Bounds of the undistorted image, pixels (ORB-SLAM ``ComputeImageBounds``)."""

    min_x: float
    max_x: float
    min_y: float
    max_y: float

    @staticmethod
    def of(camera) -> "ImageBounds":
        w, h = camera.width, camera.height
        if not camera.distorted:
            return ImageBounds(0.0, w - 1.0, 0.0, h - 1.0)
        t = np.linspace(0, 1, 50)
        border = np.concatenate([np.c_[t * (w - 1), np.zeros_like(t)], np.c_[t * (w - 1), np.full_like(t, h - 1)],
                                 np.c_[np.zeros_like(t), t * (h - 1)], np.c_[np.full_like(t, w - 1), t * (h - 1)]])
        u = camera.undistort_pixels(border)
        return ImageBounds(float(u[:, 0].min()), float(u[:, 0].max()), float(u[:, 1].min()), float(u[:, 1].max()))

    def contains(self, uv: np.ndarray) -> np.ndarray:
        return ((uv[:, 0] >= self.min_x) & (uv[:, 0] <= self.max_x)
                & (uv[:, 1] >= self.min_y) & (uv[:, 1] <= self.max_y))


class Frame:
    """The image being tracked: features, pose estimate and map point matches.

    Attributes
    ----------
    timestamp : float
    features : OrbFeatures
    T_cam_world : (4, 4) float64 or None
    point_ids : (n,) int64
        Matched map point per keypoint, -1 where none.
    outlier : (n,) bool
        Matches rejected by the last pose optimisation.
    """

    def __init__(self, timestamp: float, features: OrbFeatures):
        self.timestamp = float(timestamp)
        self.features = features
        self.T_cam_world = None
        self.point_ids = np.full(len(features), -1, np.int64)
        self.outlier = np.zeros(len(features), bool)

    @property
    def tree(self):
        """KD-tree of the undistorted keypoints (:attr:`OrbFeatures.tree`)."""
        return self.features.tree

    def matched(self) -> np.ndarray:
        """Keypoint indices with a map point (inliers or not)."""
        return np.flatnonzero(self.point_ids >= 0)

    def n_inliers(self) -> int:
        return int(((self.point_ids >= 0) & ~self.outlier).sum())


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (SVD projection of the rotation); composed poses drift off SO(3)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def project(T_cam_world: np.ndarray, xyz: np.ndarray, K: np.ndarray):
    """Undistorted pixels (n, 2) and depths (n,) of world points."""
    pc = xyz @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    uv = np.c_[K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]]
    return uv, z


_XYZ = operator.attrgetter("xyz")
_DESC = operator.attrgetter("descriptor")
_NORMAL = operator.attrgetter("normal")
_DMAX = operator.attrgetter("max_distance")
_DMIN = operator.attrgetter("min_distance")


def gather_points(points: list, *fields: str):
    """Arrays of map point attributes, in the order of ``points`` (a list of MapPoint).

    ``fields`` are among ``"xyz"`` (n, 3), ``"descriptor"`` (n, 32) uint8, ``"normal"`` (n, 3),
    ``"max_distance"`` and ``"min_distance"`` (n,). One ``np.concatenate`` of the per-point arrays
    is faster than ``np.array`` of a list of them, and callers fetch only what a test still needs
    (the frustum test needs the positions of every candidate, the descriptors only of the visible).
    """
    n = len(points)
    out = []
    for name in fields:
        if name in ("xyz", "normal"):
            get = _XYZ if name == "xyz" else _NORMAL
            out.append(np.concatenate(list(map(get, points))).reshape(n, 3) if n else np.zeros((0, 3)))
        elif name == "descriptor":
            out.append(np.concatenate(list(map(_DESC, points))).reshape(n, 32) if n else np.zeros((0, 32), np.uint8))
        else:
            out.append(np.fromiter(map(_DMAX if name == "max_distance" else _DMIN, points), np.float64, n))
    return out


def optimize_frame_pose(frame: Frame, map_: Map, K: np.ndarray, T_init: np.ndarray, cfg: TrackingConfig,
                        min_inliers: int = 10, rounds: int | None = None):
    """Pose-only optimisation of ``frame`` over its matches; marks outliers and drops them.

    Returns
    -------
    backend.PoseOptResult
    """
    idx = frame.matched()
    pids = frame.point_ids[idx]
    keep = map_.has_points(pids)
    frame.point_ids[idx[~keep]] = -1
    idx, pids = idx[keep], pids[keep]
    if len(idx) < min_inliers:
        return backend.PoseOptResult(T_init, np.zeros(len(idx), bool), 0, False, f"{len(idx)} matches")
    (xyz,) = map_.gather(pids, "xyz")
    f = frame.features
    T_init = orthonormalized(np.asarray(T_init, np.float64))
    rounds = cfg.pose_rounds if rounds is None else rounds
    res = backend.optimize_pose(T_init, xyz, f.uv_un[idx], f.levels[idx], K, rounds=rounds, chi2=cfg.chi2,
                                scale_factor=f.scale_factor, min_inliers=min_inliers)
    frame.outlier[:] = False
    if res.ok:
        frame.T_cam_world = res.T_cam_world
        # ORB-SLAM discards outlier matches after each pose optimisation in tracking
        frame.point_ids[idx[~res.inlier_mask]] = -1
    return res


def track_with_motion_model(frame: Frame, last: Frame, velocity: np.ndarray, map_: Map, K, bounds: ImageBounds,
                            cfg: TrackingConfig):
    """Project the last frame's points with the constant-velocity prediction and optimise.

    Returns
    -------
    backend.PoseOptResult
        Falsy when fewer than 20 matches (after widening the window) or 10 inliers remain.
    """
    T_pred = velocity @ last.T_cam_world
    idx = np.flatnonzero((last.point_ids >= 0) & ~last.outlier)
    pids = last.point_ids[idx]
    alive = map_.has_points(pids)
    idx, pids = idx[alive], pids[alive]
    if len(pids) < cfg.min_motion_matches:
        return backend.PoseOptResult(T_pred, np.zeros(0, bool), 0, False, "too few points in the last frame")
    xyz, desc = map_.gather(pids, "xyz", "descriptor")
    uv, z = project(T_pred, xyz, K)
    vis = (z > 0) & bounds.contains(uv)
    lv = last.features.levels[idx]
    f = frame.features
    scale = f.scale_factor ** lv
    n_match = 0
    for mult in (1.0, 2.0):  # ORB-SLAM widens the window to 2 th when < 20 matches
        frame.point_ids[:] = -1
        q, c = search_by_projection(uv[vis], desc[vis], lv[vis], f.uv_un, f.descriptors, f.levels,
                                    cfg.motion_search_radius * mult * scale[vis], tree=frame.tree, max_dist=TH_HIGH,
                                    ratio=0.9, level_window=(-1, 1), angles=(last.features.angles[idx][vis], f.angles))
        frame.point_ids[c] = pids[vis][q]
        n_match = len(q)
        if n_match >= cfg.min_motion_matches:
            break
    if n_match < cfg.min_motion_matches:
        return backend.PoseOptResult(T_pred, np.zeros(0, bool), 0, False, f"{n_match} motion-model matches")
    return optimize_frame_pose(frame, map_, K, T_pred, cfg, rounds=cfg.motion_pose_rounds)


def track_reference_keyframe(frame: Frame, ref: Keyframe, map_: Map, K, T_init, cfg: TrackingConfig,
                             ratio: float = 0.7, min_matches: int = 15):
    """Descriptor matching against the reference keyframe's map points, then pose optimisation.

    ORB-SLAM matches by bag of words here; a masked brute-force search over the keyframe's
    keypoints that carry map points gives the same matches (slower, but it only runs when
    the motion model fails).
    """
    kidx = np.flatnonzero(ref.point_ids >= 0)
    kidx = kidx[np.array([p in map_.points for p in ref.point_ids[kidx].tolist()], bool)] if len(kidx) else kidx
    f = frame.features
    frame.point_ids[:] = -1
    if len(kidx) < min_matches or len(f) < 2:
        return backend.PoseOptResult(T_init, np.zeros(0, bool), 0, False, "reference keyframe has too few points")
    i_kf, i_fr, _ = match_masked(ref.features.descriptors[kidx], f.descriptors, None, max_dist=TH_LOW, ratio=ratio)
    if len(i_kf):
        rc = rotation_consistent(ref.features.angles[kidx][i_kf], f.angles[i_fr])
        i_kf, i_fr = i_kf[rc], i_fr[rc]
    if len(i_kf) < min_matches:
        return backend.PoseOptResult(T_init, np.zeros(0, bool), 0, False, f"{len(i_kf)} reference-keyframe matches")
    frame.point_ids[i_fr] = ref.point_ids[kidx][i_kf]
    return optimize_frame_pose(frame, map_, K, T_init, cfg)


def local_keyframes(frame: Frame, map_: Map, max_kfs: int) -> tuple[list, Keyframe | None]:
    """Keyframes sharing points with the frame, plus their best neighbours (ORB-SLAM ``UpdateLocalKeyFrames``).

    Returns
    -------
    kfs : list of Keyframe
    reference : Keyframe or None
        The keyframe sharing most points (the new reference keyframe).
    """
    pts = map_.points
    # Counter over the chained observation dicts counts in C (the order is fixed by the sort below)
    counts = Counter(itertools.chain.from_iterable(
        pts[p].observations for p in frame.point_ids[frame.point_ids >= 0].tolist() if p in pts))
    if not counts:
        return [], None
    ordered = sorted(counts, key=lambda k: (-counts[k], -k))
    ref = map_.keyframes.get(ordered[0])
    chosen = [k for k in ordered if k in map_.keyframes][:max_kfs]
    seen = set(chosen)
    for k in list(chosen):
        if len(seen) >= max_kfs:
            break
        for nb in map_.covisible(map_.keyframes[k], 10):
            if nb.id not in seen:
                seen.add(nb.id)
                chosen.append(nb.id)
                break
    return [map_.keyframes[k] for k in chosen], ref


def search_local_points(frame: Frame, kfs: list, map_: Map, K, bounds: ImageBounds, th: float = 1.0) -> int:
    """Project the local map's points into the frame and match the unmatched ones (``SearchLocalPoints``).

    Frustum test as ORB-SLAM ``isInFrustum``: in front, inside the image, distance inside the
    point's scale-invariance range and viewing angle within 60 degrees of its mean normal.
    Increments ``visible`` of every point that passes the test.

    Returns
    -------
    int
        New matches.
    """
    if not kfs or frame.T_cam_world is None:
        return 0
    # the keyframes' points in first-seen order, without the frame's own matches
    allp = np.concatenate([kf.point_ids for kf in kfs])
    allp = allp[allp >= 0]
    _, first = np.unique(allp, return_index=True)
    ordered = allp[np.sort(first)]
    ordered = ordered[~np.isin(ordered, frame.point_ids[frame.point_ids >= 0])]
    pts = map_.points
    cand = ordered[map_.has_points(ordered)]
    if len(cand) == 0:
        return 0
    # frustum test in two stages: in front and inside the image from the positions alone, then the
    # distance range and viewing angle on those (ORB-SLAM isInFrustum)
    (xyz,) = map_.gather(cand, "xyz")
    T = frame.T_cam_world
    uv, z = project(T, xyz, K)
    inside = np.flatnonzero((z > 0) & bounds.contains(uv))
    if len(inside) == 0:
        return 0
    normal, dmax, dmin = map_.gather(cand[inside], "normal", "max_distance", "min_distance")
    center = -T[:3, :3].T @ T[:3, 3]
    po = xyz[inside] - center
    dist = np.linalg.norm(po, axis=1)
    view_cos = (po * normal).sum(1) / np.maximum(dist, 1e-12)
    ok = (dist >= 0.8 * dmin) & (dist <= 1.2 * dmax) & (view_cos >= 0.5)
    if not ok.any():
        return 0
    vi = inside[ok]
    for mp in map(pts.__getitem__, cand[vi].tolist()):
        mp.visible += 1
    dist, dmax, view_cos = dist[ok], dmax[ok], view_cos[ok]
    (desc_vi,) = map_.gather(cand[vi], "descriptor")
    lv = map_.predict_levels(dist, dmax)
    f = frame.features
    r = np.where(view_cos > 0.998, 2.5, 4.0) * th * f.scale_factor ** lv
    taken_kp = frame.point_ids >= 0
    q, c = search_by_projection(uv[vi], desc_vi, lv, f.uv_un, f.descriptors, f.levels, r, tree=frame.tree,
                                max_dist=TH_HIGH, ratio=0.8, level_window=(-1, 0), frame_taken=taken_kp)
    frame.point_ids[c] = cand[vi[q]]
    return int(len(q))


def track_local_map(frame: Frame, map_: Map, K, bounds: ImageBounds, cfg: TrackingConfig, th: float = 1.0):
    """Local-map search and a second pose optimisation; updates ``found`` of inlier points.

    Returns
    -------
    result : backend.PoseOptResult
    reference : Keyframe or None
    """
    kfs, ref = local_keyframes(frame, map_, cfg.local_keyframes)
    search_local_points(frame, kfs, map_, K, bounds, th)
    res = optimize_frame_pose(frame, map_, K, frame.T_cam_world, cfg)
    if res.ok:
        for p in frame.point_ids[frame.point_ids >= 0].tolist():
            mp = map_.points.get(p)
            if mp is not None:
                mp.found += 1
    return res, ref


def need_new_keyframe(frame: Frame, ref: Keyframe, map_: Map, n_inliers: int, frames_since_kf: int,
                      cfg: TrackingConfig, mapping_busy: bool = False) -> bool:
    """ORB-SLAM's monocular keyframe decision (``NeedNewKeyFrame``).

    A keyframe when the frame tracks fewer than ``kf_ratio`` of the reference keyframe's
    points (seen by >= 2 or 3 keyframes) while still tracking more than ``min_inliers_kf``;
    ``max_frames_between_kf`` forces one, ``min_frames_between_kf`` limits the rate
    unless ``mapping_busy`` (ORB-SLAM: local mapping is not idle; here, a deferred local BA has
    not landed yet) and the frame still tracks ``busy_kf_ratio`` of the reference's points.
    """
    if ref is None:
        return False
    n_min_obs = 3 if len(map_.keyframes) > 2 else 2
    n_ref = ref.n_tracked(map_, n_min_obs)
    c1a = frames_since_kf >= cfg.max_frames_between_kf
    urgent = n_inliers < cfg.busy_kf_ratio * n_ref
    c1b = frames_since_kf >= cfg.min_frames_between_kf and (not mapping_busy or urgent)
    c2 = (n_inliers < cfg.kf_ratio * n_ref) and n_inliers > cfg.min_inliers_kf
    return bool((c1a or c1b) and c2)


def relocalize(frame: Frame, candidates: list, map_: Map, K, cfg: TrackingConfig, seed: int = 0,
               min_inliers: int = 50):
    """Relocalise against candidate keyframes: descriptor matches, PnP RANSAC, pose optimisation.

    Returns
    -------
    result : backend.PoseOptResult
        Falsy unless some candidate gives >= ``min_inliers`` inliers (ORB-SLAM: 50).
    keyframe : Keyframe or None
    """
    f = frame.features
    best = backend.PoseOptResult(np.eye(4), np.zeros(0, bool), 0, False, "no candidate")
    for kf in candidates:
        kidx = np.flatnonzero(kf.point_ids >= 0)
        kidx = kidx[np.array([p in map_.points for p in kf.point_ids[kidx].tolist()], bool)] if len(kidx) else kidx
        if len(kidx) < 15 or len(f) < 15:
            continue
        i_kf, i_fr, _ = match_masked(kf.features.descriptors[kidx], f.descriptors, None, max_dist=TH_LOW, ratio=0.75)
        if len(i_kf) < 15:
            continue
        pids = kf.point_ids[kidx][i_kf]
        xyz = np.array([map_.points[p].xyz for p in pids.tolist()])
        T = pnp_ransac(xyz, f.uv_un[i_fr], K, seed, reproj_px=5.991 ** 0.5 * 2)
        if T is None:
            continue
        frame.point_ids[:] = -1
        frame.point_ids[i_fr] = pids
        res = optimize_frame_pose(frame, map_, K, T, cfg)
        if res.ok and res.n_inliers >= min_inliers:
            return res, kf
        if res.n_inliers > best.n_inliers:
            best = res
    frame.point_ids[:] = -1
    return backend.PoseOptResult(best.T_cam_world, best.inlier_mask, best.n_inliers, False,
                                 f"best candidate {best.n_inliers} inliers (< {min_inliers})"), None
