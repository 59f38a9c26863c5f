"""Relocalisation after tracking is lost (ORB-SLAM ``Tracking::Relocalization``).

1. Candidate keyframes by place recognition: the frame's bag of words against the
   keyframe database, grouped by covisibility
   (:meth:`~geoexplore.slam.bow.KeyframeDatabase.detect_relocalization_candidates`).
2. For each candidate, guided BoW matching of the frame's descriptors to the
   candidate's keypoints that have a map point (ratio 0.75); candidates with
   fewer than 15 matches are discarded.
3. EPnP inside RANSAC (``cv2.solvePnPRansac``) on those 2-D–3-D matches, then
   the pose-only optimisation of the back end (:func:`~geoexplore.slam.backend.optimize_pose`).
4. With 10–49 inliers, the candidate's map points are projected with that pose and
   matched in a 10 px window (then 3 px), and the pose is optimised again.
5. Accepted at >= 50 inliers (ORB-SLAM's threshold).

The map is read, never modified: it is any object with ORB-SLAM's map shape as in
:mod:`geoexplore.slam.map` (``keyframes[id].features / .point_ids / .T_cam_world``,
``points[id].xyz / .descriptor``, ``covisible(kf, n)``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from geoexplore.slam import backend
from geoexplore.slam.bow import KeyframeDatabase, match_by_bow
from geoexplore.slam.seeding import pnp_ransac

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RelocResult:
    """Result of :func:`relocalize`; falsy when no candidate reached ``min_inliers``.

    Attributes
    ----------
    T_cam_world : (4, 4) float64
        Recovered pose (identity when nothing was found).
    kf_id : int
        The candidate keyframe that relocalised the frame (-1 on failure).
    point_ids : (n,) int64
        Map point matched to each frame keypoint after the last pose optimisation (-1: none or outlier).
    n_inliers : int
    ok : bool
    reason : str
    candidates : tuple[int, ...]
        Keyframes proposed by place recognition, in order.
    """

    T_cam_world: np.ndarray
    kf_id: int
    point_ids: np.ndarray
    n_inliers: int
    ok: bool
    reason: str = "ok"
    candidates: tuple = ()

    def __bool__(self) -> bool:
        return bool(self.ok)


def _covisible_ids(map_):
    def covisible(kf_id):
        kf = map_.keyframes.get(kf_id)
        return [k.id for k in map_.covisible(kf, 10)] if kf is not None else []

    return covisible


def _kf_points(map_, kf):
    """Keypoint mask of ``kf`` with a live map point, and the point ids."""
    pids = kf.point_ids
    valid = pids >= 0
    if valid.any():
        valid[valid] = np.fromiter((p in map_.points for p in pids[valid].tolist()), bool, int(valid.sum()))
    return valid, pids


def _project(T, xyz, K):
    pc = xyz @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    uv = np.column_stack([K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs
                          + K[1, 2]])
    return uv, z


def _search_more(features, T, pids_frame, map_, kf, K, radius, max_dist=100):
    """Project the candidate's points not yet matched into the frame; return extra (frame idx, point id)."""
    from geoexplore.slam.matching import search_by_projection

    valid, pids = _kf_points(map_, kf)
    have = set(pids_frame[pids_frame >= 0].tolist())
    cand = [p for p in dict.fromkeys(pids[valid].tolist()) if p not in have]
    if not cand:
        return np.zeros(0, np.intp), np.zeros(0, np.int64)
    xyz = np.array([map_.points[p].xyz for p in cand])
    desc = np.array([map_.points[p].descriptor for p in cand])
    uv, z = _project(T, xyz, K)
    # predicted level of a point: the level it had in the candidate keyframe
    lvl_of = {int(p): int(kf.features.levels[i]) for i, p in enumerate(pids.tolist()) if p >= 0}
    lv = np.array([lvl_of.get(p, 0) for p in cand])
    vis = np.flatnonzero(z > 0)
    if len(vis) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.int64)
    f = features
    taken = pids_frame >= 0
    q, c = search_by_projection(uv[vis], desc[vis], lv[vis], f.uv_un, f.descriptors, f.levels,
                                radius * f.scale_factor ** lv[vis], max_dist=max_dist, ratio=0.9,
                                level_window=(-1, 1), frame_taken=taken)
    return c, np.array([cand[vis[i]] for i in q.tolist()], np.int64)


def relocalize(features, map_, database: KeyframeDatabase, K, seed: int = 0, min_inliers: int = 50,
               max_candidates: int = 10, pnp_reproj_px: float = 4.0, bow=None, fv=None) -> RelocResult:
    """Relocalise a frame in ``map_`` (see the module docstring for the steps).

    Parameters
    ----------
    features : OrbFeatures
        The lost frame's features (``uv_un``, ``levels``, ``descriptors``).
    map_ : Map
    database : KeyframeDatabase
        Holds the map's keyframes (with feature vectors, see :meth:`KeyframeDatabase.add_descriptors`).
    K : (3, 3)
    seed : int
        Orders the matches the PnP RANSAC sees (:mod:`geoexplore.slam.seeding`).
    min_inliers : int
        Acceptance threshold (ORB-SLAM: 50).
    max_candidates : int
        At most this many place-recognition candidates are tried.
    pnp_reproj_px : float
        RANSAC inlier threshold of the PnP, pixels.
    bow, fv : BowVector, FeatureVector, optional
        The frame's vectors, when already computed.

    Returns
    -------
    RelocResult
    """
    n = len(features)
    none = np.full(n, -1, np.int64)
    if n < 15 or len(database) == 0:
        return RelocResult(np.eye(4), -1, none, 0, False, f"{n} features, {len(database)} keyframes in the database")
    if bow is None or fv is None:
        bow, fv = database.vocabulary.transform(features.descriptors)
    cands = [k for k in database.detect_relocalization_candidates(bow, _covisible_ids(map_)) if k in map_.keyframes]
    cands = cands[:max_candidates]
    if not cands:
        return RelocResult(np.eye(4), -1, none, 0, False, "no place-recognition candidate")
    best = (0, None, None, -1)
    for kf_id in cands:
        kf = map_.keyframes[kf_id]
        kfv = database.feature_vector(kf_id)
        if kfv is None:
            _, kfv = database.vocabulary.transform(kf.features.descriptors)
        valid, pids = _kf_points(map_, kf)
        i_fr, i_kf = match_by_bow(fv, features.descriptors, kfv, kf.features.descriptors, max_dist=50, ratio=0.75,
                                  valid2=valid)
        if len(i_fr) < 15:
            continue
        pid = pids[i_kf]
        xyz = np.array([map_.points[p].xyz for p in pid.tolist()])
        T = pnp_ransac(xyz, features.uv_un[i_fr], K, seed, reproj_px=pnp_reproj_px)
        if T is None:
            continue
        frame_pids = none.copy()
        frame_pids[i_fr] = pid
        T, frame_pids, n_in = _optimise(features, frame_pids, map_, K, T)
        if n_in < 10:
            continue
        for radius in (10.0, 3.0):  # ORB-SLAM: a wide then a narrow projection search
            if n_in >= min_inliers:
                break
            extra_f, extra_p = _search_more(features, T, frame_pids, map_, kf, K, radius)
            if n_in + len(extra_f) < min_inliers and radius == 10.0 and n_in < 30:
                break
            if len(extra_f):
                frame_pids[extra_f] = extra_p
                T, frame_pids, n_in = _optimise(features, frame_pids, map_, K, T)
        if n_in >= min_inliers:
            log.info("relocalised against keyframe %d with %d inliers", kf_id, n_in)
            return RelocResult(T, kf_id, frame_pids, n_in, True, "ok", tuple(cands))
        if n_in > best[0]:
            best = (n_in, T, frame_pids, kf_id)
    if best[1] is None:
        return RelocResult(np.eye(4), -1, none, 0, False, f"no PnP solution among {len(cands)} candidates",
                           tuple(cands))
    return RelocResult(best[1], best[3], best[2], best[0], False,
                       f"best candidate {best[3]} has {best[0]} inliers (< {min_inliers})", tuple(cands))


def _optimise(features, frame_pids, map_, K, T):
    """optimize_pose over the matched keypoints; outliers are unmatched afterwards."""
    idx = np.flatnonzero(frame_pids >= 0)
    xyz = np.array([map_.points[p].xyz for p in frame_pids[idx].tolist()])
    res = backend.optimize_pose(T, xyz, features.uv_un[idx], features.levels[idx], K)
    out = frame_pids.copy()
    out[idx[~res.inlier_mask]] = -1
    T_new = res.T_cam_world if res.n_inliers >= 10 else T
    return T_new, out, int(res.n_inliers)
