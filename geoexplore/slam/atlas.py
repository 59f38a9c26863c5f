"""Several maps and their merging (ORB-SLAM3's Atlas; Campos et al. 2021, sec. VI).

When relocalisation keeps failing the system starts a new map and keeps the old one.
The :class:`Atlas` holds those retired maps with a BoW keyframe database each, and for
every new keyframe of the active map:

1. **Place recognition** (:meth:`Atlas.detect`). The keyframe's bag of words is queried
   in every retired map's database (ORB-SLAM's candidate filtering: common words,
   covisibility-accumulated score); for each of the best candidates, guided BoW matching
   between the two keyframes' map points, RANSAC Sim(3)
   (:func:`~geoexplore.slam.sim3_solver.loop_sim3`, refined on the reprojections), then the candidate's
   neighbourhood points are projected into the keyframe with that Sim(3)
   (>= ``min_total_matches``), and the Sim(3) must also project enough of them into one of
   the keyframe's best covisible keyframes (ORB-SLAM3 verifies a merge in the keyframe's
   covisible neighbours instead of waiting for three consecutive keyframes).
2. **Merge** (:func:`merge_maps`). The smaller map is transformed by the Sim(3) into the
   larger map's frame and moved into it (keyframes and points get new ids in the target);
   the seam's duplicated points are fused (the matches, then a projection search of the
   target's welding window into the source's); the covisibility graph is rebuilt around
   the seam.
3. **Welding BA** (:func:`~geoexplore.slam.backend.local_bundle_adjust`) over the welding
   window (the two matched keyframes and their covisible neighbours), with the target's
   side fixed so the target keeps its frame and scale.
4. **Essential graph** (:func:`~geoexplore.slam.backend.pose_graph_sim3`) over the merged
   map: spanning tree and strong covisibility edges measured before the welding BA, the
   seam edges measured after it, the welding window fixed (ORB-SLAM3 does the same); every
   point follows its reference keyframe. Then an optional global BA
   (:func:`~geoexplore.slam.backend.global_bundle_adjust`).

The Atlas changes maps only through :class:`~geoexplore.slam.map.Map`'s methods and by
setting keyframe poses and point positions. Bookkeeping that belongs to the caller
(trajectory records, the tracking state) is remapped with the id maps of
:class:`MergeResult` and :func:`transform_pose`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import SlamError
from geoexplore.geometry import Sim3
from geoexplore.slam import backend, global_ba
from geoexplore.slam.bow import KeyframeDatabase, Vocabulary, match_by_bow
from geoexplore.slam.map import Keyframe, Map
from geoexplore.slam.sim3_solver import loop_sim3

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AtlasConfig:
    """Merge detection and correction settings (ORB-SLAM3's values where it has them).

    Attributes
    ----------
    max_candidates : int
        Place-recognition candidates verified per retired map (ORB-SLAM3: 3).
    min_bow_matches : int
        BoW matches between the two keyframes' map points to try a Sim(3) (20).
    min_sim3_inliers : int
        Sim(3) RANSAC inliers (20).
    min_total_matches : int
        Candidate-neighbourhood points matched in the keyframe after the projection search (40).
    min_covisible_matches : int
        The same Sim(3) must match this many points in one of the keyframe's 2 best covisible
        keyframes (skipped when the keyframe has none).
    projection_radius_px : float
        Window of the projection searches, pixels at level 0 (times the level scale).
    welding_neighbours : int
        Covisible keyframes of each matched keyframe in the welding window.
    welding_ba_iterations : int
        LM iterations of the welding BA.
    essential_min_weight : int
        Covisibility edges kept in the essential graph (100 shared points).
    pose_graph_iterations : int
        LM iterations of the essential graph (20).
    global_ba : bool
        Run a global BA after the essential graph (``Atlas.merge(..., global_ba=False)`` leaves it to the
        caller, which the SLAM system does when its loops' GBAs run beside tracking).
    global_ba_iterations : int
    seed : int
        Seeds the Sim(3) RANSAC.
    """

    max_candidates: int = 3
    min_bow_matches: int = 20
    min_sim3_inliers: int = 20
    min_total_matches: int = 40
    min_covisible_matches: int = 20
    projection_radius_px: float = 10.0
    welding_neighbours: int = 10
    welding_ba_iterations: int = 10
    essential_min_weight: int = 100
    pose_graph_iterations: int = 20
    global_ba: bool = True
    global_ba_iterations: int = 3
    seed: int = 0


@dataclass(frozen=True)
class MergeCandidate:
    """A verified common place between the active map and a retired one; falsy when none was found.

    Attributes
    ----------
    ok : bool
    reason : str
    map_index : int
        Index of the retired map in :attr:`Atlas.maps` (-1 when none).
    kf_id : int
        The active map's keyframe.
    match_kf_id : int
        The retired map's keyframe that sees the same place (-1 when none).
    S_active_other : Sim3 or None
        Maps points of the retired map's world into the active map's world.
    matches : dict[int, int]
        Keypoint index in the active keyframe -> point id in the retired map.
    candidates : tuple[int, ...]
        Place-recognition candidates tried (retired-map keyframe ids).
    """

    ok: bool
    reason: str
    map_index: int = -1
    kf_id: int = -1
    match_kf_id: int = -1
    S_active_other: Sim3 | None = None
    matches: dict = field(default_factory=dict)
    candidates: tuple = ()

    def __bool__(self) -> bool:
        return bool(self.ok)

    @property
    def n_matches(self) -> int:
        return len(self.matches)


@dataclass(frozen=True)
class MergeResult:
    """What :func:`merge_maps` did; falsy on failure (the maps are then unchanged).

    Attributes
    ----------
    ok : bool
    reason : str
    map : Map or None
        The merged map (the target, changed in place).
    source_is_active : bool
        True when the active map was the smaller one and was moved into the retired map.
    S_target_source : Sim3 or None
        Maps the source map's world into the target's (the merged map's) world.
    kf_ids : dict[int, int]
        Source keyframe id -> its id in the merged map.
    point_ids : dict[int, int]
        Source point id -> the merged map's point (a fused duplicate maps to the point it was fused into).
    n_fused : int
        Duplicated points fused at the seam.
    seam_edges : tuple[tuple[int, int], ...]
        New covisibility edges between the two sides (merged-map ids).
    kf_corrections : dict[int, Sim3]
        ``S_cw`` correction of each merged keyframe by the welding BA, the essential graph and the global BA
        when it ran: its pose after the merge is ``T_from_sim3(S_after)`` where
        ``S_after = kf_corrections[k] @ S_before`` (identity for keyframes that did not move).
    gauge_kf : int
        The target's oldest keyframe, which the merge keeps fixed (the global BA's gauge, see
        :func:`global_ba_problem`); -1 on failure.
    global_ba_due : bool
        The merge wants its global BA but left it to the caller (``global_ba=False``): solve
        :func:`global_ba_problem` with ``gauge_kf``. False when it ran here or is disabled.
    timings_ms : dict
        transfer, fuse, welding_ba, pose_graph, global_ba.
    """

    ok: bool
    reason: str
    map: Map | None = None
    source_is_active: bool = False
    S_target_source: Sim3 | None = None
    kf_ids: dict = field(default_factory=dict)
    point_ids: dict = field(default_factory=dict)
    n_fused: int = 0
    seam_edges: tuple = ()
    kf_corrections: dict = field(default_factory=dict)
    gauge_kf: int = -1
    global_ba_due: bool = False
    timings_ms: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.ok)


# --- small geometry helpers ------------------------------------------------------------------------
def _sim(T_cam_world) -> Sim3:
    return backend.sim3_from_T(np.asarray(T_cam_world, np.float64))


def transform_pose(T_cam_world: np.ndarray, S_new_old: Sim3) -> np.ndarray:
    """A camera pose ``T_cam_world`` of the old world expressed in the new one (``X_new = S(X_old)``).

    The camera keeps its centre (mapped by ``S``) and its orientation relative to the mapped
    scene; the result is rigid: ``T_cam_new = [R_cw R^T, -R_cw R^T c_new]``.

    Parameters
    ----------
    T_cam_world : (4, 4) float64
    S_new_old : Sim3

    Returns
    -------
    (4, 4) float64
    """
    T = np.asarray(T_cam_world, np.float64)
    if T.shape != (4, 4):
        raise SlamError(f"T_cam_world must be (4, 4), got {T.shape}")
    R_cw = T[:3, :3]
    c_old = -R_cw.T @ T[:3, 3]
    c_new = S_new_old.apply(c_old[None])[0]
    R = R_cw @ S_new_old.R.T
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = -R @ c_new
    return out


def scale_relative_pose(T_a_b: np.ndarray, s: float) -> np.ndarray:
    """A rigid relative pose between two cameras after their world was scaled by ``s``."""
    out = np.array(T_a_b, np.float64, copy=True)
    out[:3, 3] *= float(s)
    return out


def _valid_points(map_: Map, kf: Keyframe):
    pids = kf.point_ids
    valid = pids >= 0
    if valid.any():
        valid[valid] = np.fromiter((p in map_.points for p in pids[valid].tolist()), bool, int(valid.sum()))
    return valid, pids


def _group_points(map_: Map, kf: Keyframe, n: int | None = None) -> list:
    seen: dict[int, None] = {}
    for g in [kf] + map_.covisible(kf, n):
        for p in g.point_ids[g.point_ids >= 0].tolist():
            if p in map_.points:
                seen.setdefault(p, None)
    return list(seen)


def _project_search(map_pts: Map, pids: list, S_cam_world: Sim3, kf: Keyframe, K, radius: float,
                    max_dist: int = 50) -> dict:
    """Keypoint index of ``kf`` -> point id, projecting ``pids`` of ``map_pts`` with ``S_cam_world``.

    Frustum test as the loop closer's: in front, inside the scale-invariance range (in the points' own
    scale) and within 60 degrees of the mean viewing direction.
    """
    from geoexplore.slam.matching import search_by_projection

    if not pids:
        return {}
    xyz, desc, normal, dmax, dmin = map_pts.point_arrays(pids)
    pc = S_cam_world.apply(xyz)
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    uv = np.column_stack([K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs
                          + K[1, 2]])
    center = S_cam_world.inverse().t
    po = xyz - center
    dist = np.linalg.norm(po, axis=1)
    vis = (z > 0) & (dist >= 0.8 * dmin) & (dist <= 1.2 * dmax) & ((po * normal).sum(1) >= 0.5 * dist)
    vi = np.flatnonzero(vis)
    if len(vi) == 0:
        return {}
    f = kf.features
    lv = map_pts.predict_levels(dist[vi], dmax[vi])
    q, c = search_by_projection(uv[vi], desc[vi], lv, f.uv_un, f.descriptors, f.levels,
                                radius * f.scale_factor ** lv, max_dist=max_dist, ratio=1.0, level_window=(-1, 1))
    return {int(cc): int(pids[vi[qq]]) for qq, cc in zip(q.tolist(), c.tolist())}


# --- 1. detection -----------------------------------------------------------------------------------
def find_common_place(kf: Keyframe, active: Map, other: Map, database: KeyframeDatabase, K,
                      config: AtlasConfig | None = None, bow=None, fv=None, map_index: int = 0) -> MergeCandidate:
    """Verify whether keyframe ``kf`` of ``active`` sees a place of the retired map ``other``.

    Parameters
    ----------
    kf : Keyframe
        A keyframe of ``active`` (after local mapping).
    active, other : Map
    database : KeyframeDatabase
        Indexes ``other``'s keyframes.
    K : (3, 3)
    config : AtlasConfig
    bow, fv : BowVector, FeatureVector, optional
        ``kf``'s vectors, when already computed.
    map_index : int
        Stored in the result.

    Returns
    -------
    MergeCandidate
    """
    cfg = config if config is not None else AtlasConfig()
    K = np.asarray(K, np.float64)
    if kf.id not in active.keyframes:
        return MergeCandidate(False, f"keyframe {kf.id} is not in the active map")
    if bow is None or fv is None:
        bow, fv = database.vocabulary.transform(kf.features.descriptors)

    def covisible(kid):
        k = other.keyframes.get(kid)
        return [c.id for c in other.covisible(k, 10)] if k is not None else []

    cands = [c for c in database.detect_relocalization_candidates(bow, covisible) if c in other.keyframes]
    cands = cands[:cfg.max_candidates]
    if not cands:
        return MergeCandidate(False, "no place-recognition candidate", map_index, kf.id)
    valid1, pids1 = _valid_points(active, kf)
    T1 = kf.T_cam_world
    best_reason = "no candidate passed the Sim(3) checks"
    for rank, cid in enumerate(cands):
        cand = other.keyframes[cid]
        fv2 = database.feature_vector(cid)
        if fv2 is None:
            _, fv2 = database.vocabulary.transform(cand.features.descriptors)
        valid2, pids2 = _valid_points(other, cand)
        i1, i2 = match_by_bow(fv, kf.features.descriptors, fv2, cand.features.descriptors, max_dist=50, ratio=0.75,
                              valid1=valid1, valid2=valid2)
        if len(i1) < cfg.min_bow_matches:
            best_reason = f"candidate {cid}: {len(i1)} BoW matches (< {cfg.min_bow_matches})"
            continue
        T2 = cand.T_cam_world
        X1 = np.array([active.points[p].xyz for p in pids1[i1].tolist()])
        X2 = np.array([other.points[p].xyz for p in pids2[i2].tolist()])
        P1 = X1 @ T1[:3, :3].T + T1[:3, 3]
        P2 = X2 @ T2[:3, :3].T + T2[:3, 3]
        f1, f2 = kf.features, cand.features
        res = loop_sim3(P1, P2, f1.uv_un[i1], f2.uv_un[i2], f1.levels[i1], f2.levels[i2], K,
                        rng=cfg.seed + kf.id * 1000 + rank, min_inliers=cfg.min_sim3_inliers,
                        scale_factor=f1.scale_factor)
        if not res:
            best_reason = f"candidate {cid}: Sim(3) {res.reason}"
            continue
        S_kf_otherworld = res.S12 @ _sim(T2)  # other world -> candidate camera -> keyframe camera
        group = _group_points(other, cand)
        matches = _project_search(other, group, S_kf_otherworld, kf, K, cfg.projection_radius_px)
        for a, b in zip(i1[res.inlier_mask].tolist(), pids2[i2[res.inlier_mask]].tolist()):
            matches.setdefault(int(a), int(b))
        if len(matches) < cfg.min_total_matches:
            best_reason = f"candidate {cid}: {len(matches)} matches after projection (< {cfg.min_total_matches})"
            continue
        S_active_other = _sim(kf.T_world_cam) @ S_kf_otherworld
        nbs = active.covisible(kf, 2)
        if nbs:
            n_cov = max(len(_project_search(other, group, _sim(nb.T_cam_world) @ S_active_other, nb, K,
                                            cfg.projection_radius_px)) for nb in nbs)
            if n_cov < cfg.min_covisible_matches:
                best_reason = (f"candidate {cid}: {n_cov} matches in the covisible keyframes "
                               f"(< {cfg.min_covisible_matches})")
                continue
        log.info("common place: active keyframe %d <-> map %d keyframe %d (scale %.3f, %d matches)", kf.id,
                 map_index, cid, S_active_other.s, len(matches))
        return MergeCandidate(True, "ok", map_index, kf.id, cid, S_active_other, matches, tuple(cands))
    return MergeCandidate(False, best_reason, map_index, kf.id, candidates=tuple(cands))


# --- 2.-4. merging ------------------------------------------------------------------------------------
def _transfer(target: Map, source: Map, S: Sim3) -> tuple[dict, dict]:
    """Copy ``source``'s keyframes and points into ``target``, mapped by ``S``; returns the id maps."""
    kf_ids: dict[int, int] = {}
    for kid in sorted(source.keyframes):
        k = source.keyframes[kid]
        nk = target.add_keyframe(k.timestamp, transform_pose(k.T_cam_world, S), k.features)
        kf_ids[kid] = nk.id
    pt_ids: dict[int, int] = {}
    for pid in sorted(source.points):
        mp = source.points[pid]
        obs = sorted((k, i) for k, i in mp.observations.items() if k in kf_ids)
        if not obs:
            continue
        first = target.keyframes[kf_ids[obs[0][0]]]
        np_ = target.add_point(S.apply(mp.xyz[None])[0], first, obs[0][1])
        for k, i in obs[1:]:
            target.add_observation(np_, target.keyframes[kf_ids[k]], i)
        np_.descriptor = mp.descriptor.copy()
        np_.normal = S.R @ mp.normal
        np_.min_distance = mp.min_distance * S.s
        np_.max_distance = mp.max_distance * S.s
        np_.visible, np_.found = mp.visible, mp.found
        np_.first_kf = kf_ids.get(mp.first_kf, first.id)
        np_.ref_kf = kf_ids.get(mp.ref_kf, first.id)
        pt_ids[pid] = np_.id
    for kid, nid in kf_ids.items():
        nk = target.keyframes[nid]
        nk.connections = {kf_ids[o]: w for o, w in source.keyframes[kid].connections.items() if o in kf_ids}
    return kf_ids, pt_ids


def _fuse_into(target: Map, kf: Keyframe, matches: dict) -> int:
    """Keypoint idx of ``kf`` -> target point: the target point replaces the keypoint's point (or observes it)."""
    fused = 0
    for idx, tp in matches.items():
        if tp not in target.points:
            continue
        keep = target.points[tp]
        if kf.id in keep.observations:
            continue
        cur = int(kf.point_ids[idx])
        if cur >= 0 and cur in target.points:
            if cur != tp:
                target.replace_point(target.points[cur], keep)
                fused += 1
        else:
            target.add_observation(keep, kf, idx)
            target.update_point(keep)
            fused += 1
    return fused


def spanning_parents(m: Map) -> dict:
    """Spanning tree: each keyframe id -> the older covisible keyframe sharing most points (roots omitted)."""
    out = {}
    for kid, kf in m.keyframes.items():
        older = [(c, k) for k, c in kf.connections.items() if k < kid and k in m.keyframes]
        if older:
            out[kid] = max(older)[1]
    return out


def _observations(m: Map, kf_ids, point_ids=None):
    obs = []
    for kid in kf_ids:
        kf = m.keyframes[kid]
        f = kf.features
        for i in np.flatnonzero(kf.point_ids >= 0).tolist():
            p = int(kf.point_ids[i])
            if p in m.points and (point_ids is None or p in point_ids):
                obs.append((kid, p, float(f.uv_un[i, 0]), float(f.uv_un[i, 1]), int(f.levels[i])))
    return obs


def merge_maps(target: Map, source: Map, S_target_source: Sim3, seam_target_kf: int, seam_source_kf: int,
               matches: dict, K, config: AtlasConfig | None = None, source_is_active: bool = False,
               global_ba: bool | None = None) -> MergeResult:
    """Move ``source`` into ``target`` with ``S_target_source``, fuse the seam and optimise (steps 2-4).

    Parameters
    ----------
    target, source : Map
        ``target`` is changed in place and becomes the merged map; ``source`` is left as it was.
    S_target_source : Sim3
        Maps source-world points into the target world.
    seam_target_kf, seam_source_kf : int
        The two keyframes that saw the common place (ids in their own maps).
    matches : dict[int, int]
        Keypoint index of the source seam keyframe -> target point id (its duplicate in the target).
    K : (3, 3)
    config : AtlasConfig
    source_is_active : bool
        Stored in the result for the caller's bookkeeping.
    global_ba : bool, optional
        Run the final global BA here (default ``config.global_ba``); False leaves it to the caller
        (:func:`global_ba_problem` gives the same problem).

    Returns
    -------
    MergeResult
    """
    cfg = config if config is not None else AtlasConfig()
    K = np.asarray(K, np.float64)
    if seam_target_kf not in target.keyframes:
        return MergeResult(False, f"seam keyframe {seam_target_kf} is not in the target map")
    if seam_source_kf not in source.keyframes:
        return MergeResult(False, f"seam keyframe {seam_source_kf} is not in the source map")
    if target is source:
        return MergeResult(False, "a map cannot be merged with itself")
    timings = {}
    t0 = time.perf_counter()
    target_ids = set(target.keyframes)
    kf_ids, pt_ids = _transfer(target, source, S_target_source)
    t1 = time.perf_counter()
    timings["transfer"] = 1e3 * (t1 - t0)

    # --- fuse the seam: the matches, then the target's welding window projected into the source's
    kf_s = target.keyframes[kf_ids[seam_source_kf]]
    kf_t = target.keyframes[seam_target_kf]
    n_fused = _fuse_into(target, kf_s, matches)
    win_t = [kf_t] + [k for k in target.covisible(kf_t, cfg.welding_neighbours) if k.id in target_ids]
    win_s = [kf_s] + [k for k in target.covisible(kf_s, cfg.welding_neighbours) if k.id not in target_ids]
    group_t = _group_points(target, kf_t, cfg.welding_neighbours)
    for g in win_s:
        g_matches = _project_search(target, [p for p in group_t if p in target.points], _sim(g.T_cam_world), g, K,
                                    4.0)
        n_fused += _fuse_into(target, g, g_matches)
    win_ids = {k.id for k in win_t} | {k.id for k in win_s}
    before_conn = {kid: set(target.keyframes[kid].connections) for kid in win_ids if kid in target.keyframes}
    for kid in sorted(win_ids):
        if kid in target.keyframes:
            target.update_connections(target.keyframes[kid])
    seam = set()
    for kid in win_ids:
        kf = target.keyframes.get(kid)
        if kf is None:
            continue
        for o in kf.connections:
            if (kid in target_ids) != (o in target_ids) and o not in before_conn.get(kid, ()):
                seam.add((min(kid, o), max(kid, o)))
    seam.add((min(kf_s.id, kf_t.id), max(kf_s.id, kf_t.id)))
    t2 = time.perf_counter()
    timings["fuse"] = 1e3 * (t2 - t1)
    log.info("merge: %d keyframes and %d points moved (scale %.3f), %d points fused, %d seam edges", len(kf_ids),
             len(pt_ids), S_target_source.s, n_fused, len(seam))

    # --- welding BA: the window and its points; the target side is fixed (it keeps the frame and scale)
    before = {kid: kf.T_cam_world.copy() for kid, kf in target.keyframes.items()}
    win_ids = {kid for kid in win_ids if kid in target.keyframes}
    win_pts = set()
    for kid in win_ids:
        kf = target.keyframes[kid]
        win_pts.update(p for p in kf.point_ids[kf.point_ids >= 0].tolist() if p in target.points)
    observers = set()
    for p in win_pts:
        observers.update(k for k in target.points[p].observations if k in target.keyframes)
    fixed = {k for k in observers if k in target_ids or k not in win_ids}
    obs = _observations(target, sorted(observers), win_pts)
    corrected = {}
    if obs and len(win_ids - fixed) > 0:
        res = backend.local_bundle_adjust({k: before[k] for k in observers}, fixed,
                                          {p: target.points[p].xyz for p in win_pts}, obs, K,
                                          iterations=cfg.welding_ba_iterations,
                                          scale_factor=kf_s.features.scale_factor)
        if res.ok:
            for kid, T in res.kf_poses.items():
                if kid not in fixed:
                    target.keyframes[kid].T_cam_world = T
            for p, x in res.point_xyz.items():
                if p in target.points:
                    target.points[p].xyz = np.asarray(x, np.float64)
            for kid, p in res.outlier_observations:
                if p in target.points and kid in target.keyframes:
                    target.erase_observation(target.points[p], target.keyframes[kid])
        else:
            log.warning("merge: welding BA failed (%s)", res.reason)
    for kid in win_ids:
        corrected[kid] = _sim(target.keyframes[kid].T_cam_world)
    t3 = time.perf_counter()
    timings["welding_ba"] = 1e3 * (t3 - t2)

    # --- essential graph over the merged map, the welding window fixed
    parents = spanning_parents(target)
    edges = set()
    for kid, kf in target.keyframes.items():
        p = parents.get(kid)
        if p is not None:
            edges.add((min(p, kid), max(p, kid)))
        for o, w in kf.connections.items():
            if w >= cfg.essential_min_weight and o in target.keyframes:
                edges.add((min(kid, o), max(kid, o)))
    edges -= seam
    live_before = {kid: before[kid] for kid in target.keyframes}
    pg = backend.pose_graph_sim3(live_before, sorted(edges), sorted(seam), corrected, fixed_kf_ids=win_ids,
                                 iterations=cfg.pose_graph_iterations)
    corrections = {}
    if pg.ok:
        by_ref: dict[int, list[int]] = {}
        for p, mp in target.points.items():
            if p in win_pts:
                continue  # moved by the welding BA already
            r = mp.ref_kf if mp.ref_kf in target.keyframes else next((k for k in mp.observations
                                                                      if k in target.keyframes), None)
            if r is not None and r in pg.S_cw and r not in win_ids:
                by_ref.setdefault(r, []).append(p)
        for r, pids in by_ref.items():
            M = pg.S_cw[r].inverse() @ _sim(before[r])
            X = M.apply(np.array([target.points[p].xyz for p in pids]))
            for p, x in zip(pids, X):
                target.points[p].xyz = x
        for kid, T in pg.kf_poses.items():
            if kid not in win_ids:
                target.keyframes[kid].T_cam_world = T
    else:
        log.warning("merge: essential graph failed (%s); keeping the welding BA only", pg.reason)
    t4 = time.perf_counter()
    timings["pose_graph"] = 1e3 * (t4 - t3)
    wanted = len(target.keyframes) > 2
    run_gba = wanted and (cfg.global_ba if global_ba is None else bool(global_ba))
    due = wanted and cfg.global_ba and global_ba is False
    if run_gba:
        timings["global_ba"] = _global_ba(target, K, cfg, fixed_id=min(target_ids))
    target.update_points_geometry(list(target.points))
    for kid, kf in target.keyframes.items():
        corrections[kid] = _sim(kf.T_cam_world) @ _sim(before[kid]).inverse()
    # a fused source point now lives on as the target point that replaced it
    final_pt = {}
    for sp, tp in pt_ids.items():
        if tp in target.points:
            final_pt[sp] = tp
    for idx, tp in matches.items():
        sp_kf = source.keyframes[seam_source_kf]
        sp = int(sp_kf.point_ids[idx])
        if sp >= 0 and tp in target.points:
            final_pt[sp] = tp
    return MergeResult(True, "ok", target, source_is_active, S_target_source, kf_ids, final_pt, n_fused,
                       tuple(sorted(seam)), corrections, min(target_ids), due, timings)


def global_ba_problem(m: Map, K, config: AtlasConfig | None, gauge_kf: int):
    """The merged map's global BA problem (:class:`global_ba.GlobalBAProblem`), or None when nothing is observed.

    The loop closer's problem with the keyframes in id order and ``gauge_kf`` (``MergeResult.gauge_kf``)
    fixed. :func:`merge_maps` solves it at once; the SLAM system hands it to its loop closer to solve
    beside tracking (``LoopCloser.submit_global_ba``).
    """
    cfg = config if config is not None else AtlasConfig()
    return global_ba.build_problem(m, K, cfg.global_ba_iterations, kf_order=sorted(m.keyframes), fixed_id=gauge_kf)


def _global_ba(m: Map, K, cfg: AtlasConfig, fixed_id: int) -> float:
    """The merged map's global BA, at once (the loop closer's write-back)."""
    t0 = time.perf_counter()
    problem = global_ba_problem(m, K, cfg, fixed_id)
    if problem is None:
        return 0.0
    sol = global_ba.solve(problem)
    if sol.ok:  # every keyframe is in the solution, so nothing follows a parent
        global_ba.apply_solution(m, sol, parent_of=lambda k: None)
    return 1e3 * (time.perf_counter() - t0)


# --- the Atlas ----------------------------------------------------------------------------------------
class Atlas:
    """Retired maps with their keyframe databases; detects and performs merges with the active map.

    Parameters
    ----------
    K : (3, 3)
        Camera matrix of the undistorted keypoints (the same for every map).
    vocabulary : Vocabulary, optional
        Default: the vocabulary shipped with geoexplore.
    config : AtlasConfig
    """

    def __init__(self, K, vocabulary: Vocabulary | None = None, config: AtlasConfig | None = None):
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3):
            raise SlamError(f"K must be (3, 3), got {K.shape}")
        self.K = K
        self.vocabulary = vocabulary if vocabulary is not None else Vocabulary.load()
        self.config = config if config is not None else AtlasConfig()
        self.maps: list[Map] = []
        self.databases: list[KeyframeDatabase] = []
        self.merges = 0

    def __len__(self) -> int:
        return len(self.maps)

    def add(self, map_: Map, database: KeyframeDatabase | None = None) -> int:
        """Retire ``map_`` (no longer tracked in) and index its keyframes; returns its index."""
        if not isinstance(map_, Map):
            raise SlamError(f"map_ must be a geoexplore.slam.map.Map, got {type(map_).__name__}")
        if any(m is map_ for m in self.maps):
            raise SlamError("map_ is already in the atlas")
        if database is None:
            database = KeyframeDatabase(self.vocabulary)
        for kid in database.ids():
            if kid not in map_.keyframes:
                database.erase(kid)
        for kid in sorted(map_.keyframes):
            if kid not in database:
                database.add_descriptors(kid, map_.keyframes[kid].features.descriptors)
        self.maps.append(map_)
        self.databases.append(database)
        return len(self.maps) - 1

    def remove(self, index: int) -> Map:
        """Take map ``index`` out of the atlas (e.g. when it becomes the active map again)."""
        if not 0 <= index < len(self.maps):
            raise SlamError(f"index must be in [0, {len(self.maps)}), got {index}")
        self.databases.pop(index)
        return self.maps.pop(index)

    def detect(self, kf: Keyframe, active: Map, bow=None, fv=None) -> MergeCandidate:
        """The first retired map (largest first) that shares a verified place with keyframe ``kf``."""
        if not self.maps:
            return MergeCandidate(False, "no retired map")
        if bow is None or fv is None:
            bow, fv = self.vocabulary.transform(kf.features.descriptors)
        order = sorted(range(len(self.maps)), key=lambda i: (-len(self.maps[i].keyframes), i))
        reasons = []
        for i in order:
            c = find_common_place(kf, active, self.maps[i], self.databases[i], self.K, self.config, bow, fv, i)
            if c:
                return c
            reasons.append(f"map {i}: {c.reason}")
        return MergeCandidate(False, "; ".join(reasons), kf_id=kf.id)

    def merge(self, active: Map, candidate: MergeCandidate, global_ba: bool | None = None) -> MergeResult:
        """Merge ``active`` and the candidate's retired map; the smaller one moves into the larger's frame.

        The retired map leaves the atlas; the merged map (``result.map``) is the new active map. When
        the active map was the smaller one (``result.source_is_active``), its keyframes and points have
        new ids (``result.kf_ids``, ``result.point_ids``) and ``result.S_target_source`` maps its world
        into the merged one; otherwise the retired map's ids changed and the active map kept its own.
        ``global_ba=False`` skips the final global BA (default: ``config.global_ba``; see :func:`merge_maps`).
        """
        if not candidate:
            return MergeResult(False, f"no merge candidate: {candidate.reason}")
        if not 0 <= candidate.map_index < len(self.maps):
            return MergeResult(False, f"map index {candidate.map_index} is not in the atlas")
        other = self.maps[candidate.map_index]
        if candidate.kf_id not in active.keyframes or candidate.match_kf_id not in other.keyframes:
            return MergeResult(False, "a seam keyframe was culled since detection")
        S_ao = candidate.S_active_other
        if len(active.keyframes) >= len(other.keyframes):
            # the retired map moves into the active map: matches are (active keypoint -> other point), so fuse
            # from the retired seam keyframe's side with matches found by projecting the active group into it
            kf_o = other.keyframes[candidate.match_kf_id]
            kf_a = active.keyframes[candidate.kf_id]
            group = _group_points(active, kf_a)
            m_rev = _project_search(active, group, _sim(kf_o.T_cam_world) @ S_ao.inverse(), kf_o, self.K,
                                    self.config.projection_radius_px)
            inv = {p: idx for idx, p in candidate.matches.items()}
            for p_other, idx_a in inv.items():
                i_o = other.points[p_other].observations.get(kf_o.id) if p_other in other.points else None
                pa = int(kf_a.point_ids[idx_a])
                if i_o is not None and pa >= 0 and pa in active.points:
                    m_rev.setdefault(int(i_o), pa)
            res = merge_maps(active, other, S_ao, kf_a.id, kf_o.id, m_rev, self.K, self.config,
                             source_is_active=False, global_ba=global_ba)
        else:
            res = merge_maps(other, active, S_ao.inverse(), candidate.match_kf_id, candidate.kf_id,
                             candidate.matches, self.K, self.config, source_is_active=True, global_ba=global_ba)
        if res:
            self.remove(candidate.map_index)
            self.merges += 1
        return res


def transform_records(records: list, map_of_source: int, map_of_target: int, result: MergeResult) -> list:
    """Remap per-frame records ``(timestamp, state, map_id, ref_kf_id, T_frame_ref or None)`` after a merge.

    Records of the source map move to ``map_of_target`` with their reference keyframe renumbered and
    their relative pose's translation scaled by the merge's scale (the relative rotation is unchanged;
    later keyframe corrections act through the reference keyframe's pose, as for any frame).
    """
    if not result:
        raise SlamError("transform_records needs a successful MergeResult")
    s = result.S_target_source.s
    out = []
    for rec in records:
        t, state, mid, ref, rel = rec
        if mid == map_of_source:
            ref_new = result.kf_ids.get(ref, -1) if ref is not None and ref >= 0 else -1
            rel_new = scale_relative_pose(rel, s) if rel is not None and ref_new >= 0 else None
            out.append((t, state, map_of_target, ref_new, rel_new))
        else:
            out.append(rec)
    return out
