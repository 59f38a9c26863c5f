"""Loop closing for monocular maps (ORB-SLAM ``LoopClosing``): detect, Sim(3), fuse, pose graph, global BA.

For every new keyframe (after local mapping), :meth:`LoopCloser.process`:

1. **Detection.** Loop candidates from the keyframe database
   (:meth:`~geoexplore.slam.bow.KeyframeDatabase.detect_loop_candidates`): keyframes
   not covisible with the current one whose BoW score beats the lowest score of the
   current keyframe's covisible neighbours, grouped by covisibility. A candidate is
   accepted only when its group is *consistent* with groups of
   ``consistency`` (3) consecutive keyframes (:class:`LoopDetector`).
2. **Sim(3).** Guided BoW matching of map points between the current and the
   candidate keyframe (>= 20 matches), RANSAC Sim(3) refined on the reprojections
   (:func:`~geoexplore.slam.sim3_solver.loop_sim3`),
   then the candidate's neighbourhood points are projected into the current keyframe
   with the Sim(3); the loop is accepted with >= 40 matched points.
3. **Correction and fusion.** The current keyframe and its covisible neighbours get
   the corrected Sim(3) (propagated through their relative poses); their points are
   moved with it; the loop points replace the duplicated current points
   (``Map.replace_point``), also in the neighbours (SearchAndFuse).
4. **Essential graph.** :func:`~geoexplore.slam.backend.pose_graph_sim3` over the
   spanning tree, covisibility edges with >= 100 shared points, previous loop edges
   and the new loop connections; every map point follows its reference keyframe.
5. **Global BA** (:mod:`~geoexplore.slam.global_ba`), optional. By default it is solved beside
   tracking (ORB-SLAM runs it in a thread) and applied ``LoopConfig.global_ba_lag`` frames later
   (at least 40, more for a bigger map) by :meth:`LoopCloser.tick`, or earlier by
   :meth:`LoopCloser.sync`; keyframes and points made meanwhile move with their spanning-tree
   parent and reference keyframe. With ``global_ba_lag_frames=0`` it runs at the loop.

The map is the one of :mod:`geoexplore.slam.map`; the loop closer keeps its own
state (database, consistency groups, loop edges) and changes the map only through
the map's methods and by setting keyframe poses and point positions.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import SlamError
from geoexplore.geometry import Sim3
from geoexplore.geometry.transforms import invert
from geoexplore.slam import backend, global_ba
from geoexplore.slam.ba_worker import BundleAdjustRunner
from geoexplore.slam.bow import KeyframeDatabase, Vocabulary, match_by_bow
from geoexplore.slam.config import LoopConfig
from geoexplore.slam.sim3_solver import loop_sim3

__all__ = ["LoopCloser", "LoopConfig", "LoopDetector", "LoopResult"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopResult:
    """What :meth:`LoopCloser.process` did with one keyframe; truthy when a loop was closed.

    Attributes
    ----------
    closed : bool
    kf_id, loop_kf_id : int
        The current and the matched keyframe (-1 when none).
    S_cur_loop : Sim3 or None
        Maps points in the loop keyframe's camera frame into the current one's.
    n_matches : int
        Loop map points matched in the current keyframe.
    reason : str
    timings_ms : dict
        Per stage: detection, sim3, correction, pose_graph, global_ba.
    """

    closed: bool
    kf_id: int = -1
    loop_kf_id: int = -1
    S_cur_loop: Sim3 | None = None
    n_matches: int = 0
    reason: str = ""
    timings_ms: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.closed)


class LoopDetector:
    """Covisibility-consistency of loop candidates over consecutive keyframes (ORB-SLAM ``DetectLoop``)."""

    def __init__(self, consistency: int = 3):
        self.consistency = int(consistency)
        self.groups: list[tuple[frozenset, int]] = []

    def reset(self) -> None:
        self.groups = []

    def update(self, candidate_groups: dict[int, set]) -> list[int]:
        """Feed this keyframe's candidates ``{candidate id: its group (itself + covisible ids)}``.

        Returns
        -------
        list[int]
            Candidates whose group continues a chain of at least ``consistency`` consistent groups.
        """
        current: list[tuple[frozenset, int]] = []
        used = [False] * len(self.groups)
        enough = []
        for cand, group in candidate_groups.items():
            group = frozenset(group) | {cand}
            consistent_somewhere = False
            added = False
            for gi, (prev, n_prev) in enumerate(self.groups):
                if group & prev:
                    consistent_somewhere = True
                    n = n_prev + 1
                    if not used[gi]:
                        current.append((group, n))
                        used[gi] = True
                    if n >= self.consistency and not added:
                        enough.append(cand)
                        added = True
            if not consistent_somewhere:
                current.append((group, 0))
        self.groups = current
        return enough


@dataclass
class _PendingGBA:
    """A global BA solving beside tracking: what :meth:`LoopCloser.tick` needs to land it."""

    future: object
    loop_kf: int  # the keyframe that closed the loop (or merged the maps)
    lag: int  # frames from the loop to its landing
    observations: int
    age: int = 0  # frames tracked since the loop


def _update_geometry(m) -> None:
    """Normals and scale-invariance ranges of all points, vectorised when the map offers it."""
    if hasattr(m, "update_points_geometry"):
        m.update_points_geometry(list(m.points))
    else:
        for mp in list(m.points.values()):
            m.update_point(mp)


def _project_sim(S_cw: Sim3, xyz, K):
    pc = S_cw.apply(xyz)
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    uv = np.column_stack([K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2],
                          K[1, 1] * pc[:, 1] / zs + K[1, 2]])
    return uv, z


class LoopCloser:
    """Place recognition and loop correction on a :class:`geoexplore.slam.map.Map`.

    Parameters
    ----------
    map_ : Map
    K : (3, 3)
        Camera matrix of the undistorted keypoints.
    config : LoopConfig, optional
    vocabulary : Vocabulary, optional
        Default: the vocabulary shipped with geoexplore.
    parent_of : callable(kf_id) -> int or None, optional
        Spanning-tree parent of a keyframe (the system's); default: the older
        covisible keyframe sharing the most points.
    gba_runner : BundleAdjustRunner, optional
        Where a deferred global BA (``config.global_ba_lag_frames`` > 0) is solved; default:
        in this process, when it is applied.
    """

    def __init__(self, map_, K, config: LoopConfig | None = None, vocabulary: Vocabulary | None = None,
                 parent_of: Callable[[int], int | None] | None = None, gba_runner: BundleAdjustRunner | None = None):
        self.map = map_
        self.gba_runner = gba_runner if gba_runner is not None else BundleAdjustRunner(
            worker=False, pool="global", solver=global_ba.solve, inline_at_result=True)
        self._pending_gba: _PendingGBA | None = None
        self.gbas_landed = 0  # deferred GBAs applied so far (the system re-caches its keyframe poses after one)
        self.last_gba: dict = {}  # what the last applied GBA did (counts, ms)
        self.K = np.asarray(K, np.float64)
        self.config = config = config if config is not None else LoopConfig()
        self.database = KeyframeDatabase(vocabulary if vocabulary is not None else Vocabulary.load())
        self.detector = LoopDetector(config.consistency)
        self.parent_of = parent_of
        self.loop_edges: set[tuple[int, int]] = set()
        self.loops = 0
        self._last_loop_kf = -(10**9)
        # called before a loop is corrected: the system applies a deferred local BA there, so the
        # correction starts from the map as local mapping left it
        self.settle_map: Callable[[], None] | None = None

    # --- database upkeep -----------------------------------------------------------------------
    def _sync(self) -> None:
        """Forget keyframes the map has culled."""
        for kid in self.database.ids():
            if kid not in self.map.keyframes:
                self.database.erase(kid)
        self.loop_edges = {e for e in self.loop_edges if e[0] in self.map.keyframes and e[1] in self.map.keyframes}

    def _covisible_ids(self, kid, n=None):
        kf = self.map.keyframes.get(kid)
        return [k.id for k in self.map.covisible(kf, n)] if kf is not None else []

    def _points_of(self, kf):
        pids = kf.point_ids
        valid = pids >= 0
        if valid.any():
            valid[valid] = self.map.has_points(pids[valid])
        return valid, pids

    # --- main entry --------------------------------------------------------------------------------
    def process(self, kf) -> LoopResult:
        """Detect and close a loop at keyframe ``kf`` (already processed by local mapping), then index it."""
        cfg = self.config
        t0 = time.perf_counter()
        self._sync()
        if kf.id not in self.map.keyframes:
            return LoopResult(False, kf.id, reason="keyframe was culled")
        bow, fv = self.database.vocabulary.transform(kf.features.descriptors)
        timings = {}
        try:
            if len(self.map.keyframes) < cfg.min_keyframes or kf.id < self._last_loop_kf + cfg.min_keyframes:
                self.detector.reset()
                return LoopResult(False, kf.id, reason="too few keyframes since the start or the last loop")
            connected = self._covisible_ids(kf.id)
            # the lowest score against the covisible keyframes sets the bar for loop candidates
            scores = [self.database.bow(c).score(bow) for c in connected if c in self.database]
            min_score = min(scores) if scores else 0.0
            cands = self.database.detect_loop_candidates(kf.id, bow, connected, min_score,
                                                         lambda k: self._covisible_ids(k, 10))
            groups = {c: set(self._covisible_ids(c)) for c in cands}
            if not cands:
                self.detector.reset()
            consistent = self.detector.update(groups) if cands else []
            timings["detection"] = 1e3 * (time.perf_counter() - t0)
            if not consistent:
                return LoopResult(False, kf.id, reason=f"{len(cands)} candidates, none consistent",
                                  timings_ms=timings)
            # a GBA still in flight lands first: the loop is verified and corrected on the map it made
            # (ORB-SLAM aborts it instead, which depends on the clock)
            self.sync()
            t1 = time.perf_counter()
            try:
                found = self._compute_sim3(kf, fv, consistent)
            except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:  # never end the run on a loop
                log.warning("keyframe %d: loop verification failed: %s", kf.id, exc, exc_info=True)
                return LoopResult(False, kf.id, reason=f"loop verification failed: {exc}", timings_ms=timings)
            timings["sim3"] = 1e3 * (time.perf_counter() - t1)
            if found is None:
                return LoopResult(False, kf.id, reason="no candidate passed the Sim(3) checks", timings_ms=timings)
            loop_kf, S_cl, matches = found
            if self.settle_map is not None:
                self.settle_map()
            try:
                timings.update(self.correct_loop(kf, loop_kf, S_cl, matches))
            except (ValueError, RuntimeError, KeyError, np.linalg.LinAlgError) as exc:
                # a failed correction leaves the map partly corrected; tracking goes on against it
                log.warning("keyframe %d: loop correction failed: %s", kf.id, exc, exc_info=True)
                return LoopResult(False, kf.id, loop_kf.id, S_cl, len(matches), f"loop correction failed: {exc}",
                                  timings)
            self.loops += 1
            self._last_loop_kf = kf.id
            self.detector.reset()
            log.info("loop closed: keyframe %d <-> %d (scale %.3f, %d matches)", kf.id, loop_kf.id, S_cl.s,
                     len(matches))
            return LoopResult(True, kf.id, loop_kf.id, S_cl, len(matches), "ok", timings)
        finally:
            self.database.add(kf.id, bow, fv)

    # --- 2. Sim(3) ------------------------------------------------------------------------------
    def _compute_sim3(self, kf, fv, candidates):
        cfg, m, K = self.config, self.map, self.K
        valid1, pids1 = self._points_of(kf)
        T1 = kf.T_cam_world
        for rank, cid in enumerate(candidates):
            cand = m.keyframes.get(cid)
            if cand is None:
                continue
            fv2 = self.database.feature_vector(cid)
            if fv2 is None:
                _, fv2 = self.database.vocabulary.transform(cand.features.descriptors)
            valid2, pids2 = self._points_of(cand)
            i1, i2 = match_by_bow(fv, kf.features.descriptors, fv2, cand.features.descriptors, max_dist=50,
                                  ratio=0.75, valid1=valid1, valid2=valid2)
            if len(i1) < cfg.min_bow_matches:
                continue
            X1 = np.array([m.points[p].xyz for p in pids1[i1].tolist()])
            X2 = np.array([m.points[p].xyz for p in pids2[i2].tolist()])
            T2 = cand.T_cam_world
            P1 = X1 @ T1[:3, :3].T + T1[:3, 3]
            P2 = X2 @ T2[:3, :3].T + T2[:3, 3]
            f1, f2 = kf.features, cand.features
            # RANSAC, then refined on the reprojections over all the BoW matches (ORB-SLAM's OptimizeSim3):
            # the RANSAC refit weighs the points' depths, a monocular map's worst coordinate
            res = loop_sim3(P1, P2, f1.uv_un[i1], f2.uv_un[i2], f1.levels[i1], f2.levels[i2], K,
                            rng=cfg.seed + kf.id * 1000 + rank, min_inliers=cfg.min_sim3_inliers,
                            scale_factor=f1.scale_factor)
            if not res:
                continue
            S_cl = res.S12  # loop camera -> current camera
            S_cw = S_cl @ backend.sim3_from_T(T2)
            matches = self._match_loop_points(kf, cand, S_cw)
            # the inliers are matches too (ORB-SLAM keeps them in mvpCurrentMatchedPoints)
            for a, b in zip(i1[res.inlier_mask].tolist(), pids2[i2[res.inlier_mask]].tolist()):
                matches.setdefault(a, b)
            if len(matches) >= cfg.min_total_matches:
                return cand, S_cl, matches
            log.debug("loop candidate %d: %d matches after projection (< %d)", cid, len(matches),
                      cfg.min_total_matches)
        return None

    def _loop_group_points(self, loop_kf):
        group = [loop_kf] + self.map.covisible(loop_kf)
        seen = {}
        for g in group:
            for p in g.point_ids[g.point_ids >= 0].tolist():
                if p in self.map.points:
                    seen.setdefault(p, None)
        return list(seen)

    def _match_loop_points(self, kf, loop_kf, S_cw: Sim3, radius: float = 10.0) -> dict:
        """Keypoint index of ``kf`` -> loop map point id, by projecting the loop group's points with ``S_cw``."""
        from geoexplore.slam.matching import search_by_projection

        m, K = self.map, self.K
        cand = self._loop_group_points(loop_kf)
        if not cand:
            return {}
        xyz, desc, normal, dmax, dmin = m.point_arrays(cand)
        uv, z = _project_sim(S_cw, xyz, K)
        # distance in the current keyframe's (drifted) scale, to predict the level
        center = S_cw.inverse().t
        po = xyz - center
        dist = np.linalg.norm(po, axis=1)
        vis = (z > 0) & (dist >= 0.8 * dmin) & (dist <= 1.2 * dmax) & ((po * normal).sum(1) >= 0.5 * dist)
        vi = np.flatnonzero(vis)
        if len(vi) == 0:
            return {}
        f = kf.features
        lv = m.predict_levels(dist[vi], dmax[vi])
        q, c = search_by_projection(uv[vi], desc[vi], lv, f.uv_un, f.descriptors, f.levels,
                                    radius * f.scale_factor ** lv, max_dist=50, ratio=1.0, level_window=(-1, 1))
        return {int(cc): cand[vi[qq]] for qq, cc in zip(q.tolist(), c.tolist())}

    # --- 3.-5. correction ----------------------------------------------------------------------------
    def _parent(self, kid):
        if self.parent_of is not None:
            p = self.parent_of(kid)
            if p is not None and p in self.map.keyframes and p != kid:
                return p
        kf = self.map.keyframes[kid]
        older = [(c, k) for k, c in kf.connections.items() if k < kid and k in self.map.keyframes]
        return max(older)[1] if older else None

    def essential_edges(self) -> list[tuple[int, int]]:
        """Spanning tree + covisibility >= essential_min_weight + previous loop edges."""
        edges = set()
        for kid, kf in self.map.keyframes.items():
            p = self._parent(kid)
            if p is not None:
                edges.add((min(p, kid), max(p, kid)))
            for other, w in kf.connections.items():
                if w >= self.config.essential_min_weight and other in self.map.keyframes:
                    edges.add((min(kid, other), max(kid, other)))
        edges |= self.loop_edges
        return sorted(edges)

    def correct_loop(self, kf, loop_kf, S_cl: Sim3, matches: dict) -> dict:
        """Correct the map for a loop between ``kf`` and ``loop_kf`` (steps 3-5); returns stage times (ms)."""
        m, cfg = self.map, self.config
        t0 = time.perf_counter()
        for k in [kf] + m.covisible(kf):
            m.update_connections(k)
        before = {kid: k.T_cam_world.copy() for kid, k in m.keyframes.items()}
        group = [kf] + m.covisible(kf)
        group_ids = {g.id for g in group}
        S_cw = S_cl @ backend.sim3_from_T(loop_kf.T_cam_world)
        T_wc = invert(kf.T_cam_world)
        corrected = {}
        for g in group:
            S_gc = backend.sim3_from_T(g.T_cam_world @ T_wc)  # rigid, from the uncorrected poses
            corrected[g.id] = S_gc @ S_cw
        # move the group's points with their keyframe's correction (each point once)
        moved: dict[int, int] = {}  # point id -> the keyframe whose correction moved it
        for g in group:
            S_old = backend.sim3_from_T(before[g.id])
            M = corrected[g.id].inverse() @ S_old
            for p in g.point_ids[g.point_ids >= 0].tolist():
                if p in moved or p not in m.points:
                    continue
                mp = m.points[p]
                mp.xyz = M.apply(mp.xyz[None])[0]
                moved[p] = g.id
        for g in group:
            g.T_cam_world = backend.T_from_sim3(corrected[g.id])
        # fuse: the loop points replace the current keyframe's duplicates
        for idx, lp in matches.items():
            if lp not in m.points:
                continue
            cur = kf.point_ids[idx]
            if cur >= 0 and cur in m.points:
                if cur != lp:
                    m.replace_point(m.points[cur], m.points[lp])
            else:
                m.add_observation(m.points[lp], kf, idx)
                m.update_point(m.points[lp])
        self._search_and_fuse(group, loop_kf, corrected)
        # new links between the corrected group and the rest: the loop edges of the pose graph
        prev_nb = {g.id: set(g.connections) for g in group}
        new_edges = set()
        for g in group:
            if g.id not in m.keyframes:
                continue
            m.update_connections(g)
            for other in g.connections:
                if other not in prev_nb[g.id] and other not in group_ids:
                    new_edges.add((min(g.id, other), max(g.id, other)))
        new_edges.add((min(kf.id, loop_kf.id), max(kf.id, loop_kf.id)))
        t1 = time.perf_counter()
        edges = [e for e in self.essential_edges() if e not in new_edges]
        live = {kid: before[kid] for kid in m.keyframes}
        corr_live = {kid: S for kid, S in corrected.items() if kid in m.keyframes}
        pg = backend.pose_graph_sim3(live, edges, sorted(new_edges), corr_live, fixed_kf_ids={loop_kf.id},
                                     iterations=cfg.pose_graph_iterations)
        self.loop_edges |= new_edges
        if pg.ok:
            init = {kid: corr_live.get(kid, backend.sim3_from_T(T)) for kid, T in live.items()}
            by_ref: dict[int, list[int]] = {}
            for p, mp in m.points.items():
                # a point follows the keyframe that last moved it (ORB-SLAM mnCorrectedReference), else its reference
                r = moved.get(p)
                if r is None or r not in m.keyframes:
                    r = mp.ref_kf if mp.ref_kf in m.keyframes else next((k for k in mp.observations
                                                                          if k in m.keyframes), None)
                if r is not None and r in pg.S_cw:
                    by_ref.setdefault(r, []).append(p)
            for r, pids in by_ref.items():
                M = pg.S_cw[r].inverse() @ init[r]
                X = M.apply(np.array([m.points[p].xyz for p in pids]))
                for p, x in zip(pids, X):
                    m.points[p].xyz = x
            for kid, T in pg.kf_poses.items():
                m.keyframes[kid].T_cam_world = T
        else:
            log.warning("loop %d-%d: pose graph failed (%s); keeping the local correction", kf.id, loop_kf.id,
                        pg.reason)
        t2 = time.perf_counter()
        out = {"correction": 1e3 * (t1 - t0), "pose_graph": 1e3 * (t2 - t1)}
        if cfg.global_ba_beside_tracking:
            out["global_ba"] = self.submit_global_ba(kf.id)
        elif cfg.global_ba:
            out["global_ba"] = self.global_bundle_adjust(update_points=False)
        t3 = time.perf_counter()
        _update_geometry(m)  # normals and scale ranges after the moves (descriptors do not change)
        out["update_points"] = 1e3 * (time.perf_counter() - t3)
        return out

    def _search_and_fuse(self, group, loop_kf, corrected) -> int:
        """Project the loop group's points into every corrected keyframe and fuse duplicates."""
        from geoexplore.slam.matching import search_by_projection

        m, K = self.map, self.K
        cand = self._loop_group_points(loop_kf)
        # the candidates' arrays are gathered once and refreshed where a fusion changes a point: gathering
        # them again per keyframe cost ~70 ms of the loop's frame (orbit, 18 keyframes, ~2000 points)
        arrays = list(m.point_arrays(cand))
        row = {p: i for i, p in enumerate(cand)}
        fused = 0
        for g in group:
            if g.id not in m.keyframes:
                continue
            sel = [i for i, p in enumerate(cand) if p in m.points and g.id not in m.points[p].observations]
            if not sel:
                continue
            pts = [cand[i] for i in sel]
            xyz, desc, normal, dmax, dmin = (a[sel] for a in arrays)
            S = corrected[g.id]
            uv, z = _project_sim(S, xyz, K)
            center = S.inverse().t
            po = xyz - center
            dist = np.linalg.norm(po, axis=1)
            vis = (z > 0) & (dist >= 0.8 * dmin) & (dist <= 1.2 * dmax)
            vi = np.flatnonzero(vis)
            if len(vi) == 0:
                continue
            f = g.features
            lv = m.predict_levels(dist[vi], dmax[vi])
            q, c = search_by_projection(uv[vi], desc[vi], lv, f.uv_un, f.descriptors, f.levels,
                                        4.0 * f.scale_factor ** lv, max_dist=50, ratio=1.0)
            changed = []
            for qq, cc in zip(q.tolist(), c.tolist()):
                lp = pts[vi[qq]]
                if lp not in m.points or g.id in m.points[lp].observations:
                    continue
                cur = g.point_ids[cc]
                if cur >= 0 and cur in m.points:
                    if cur != lp:
                        m.replace_point(m.points[cur], m.points[lp])
                        fused += 1
                        changed.append(lp)
                else:
                    m.add_observation(m.points[lp], g, cc)
                    m.update_point(m.points[lp])
                    fused += 1
                    changed.append(lp)
            for lp in changed:  # update_point set its descriptor, normal and distances; its position stays
                if lp not in m.points:  # fused into another since
                    continue
                mp, i = m.points[lp], row[lp]
                arrays[1][i], arrays[2][i], arrays[3][i], arrays[4][i] = (mp.descriptor, mp.normal,
                                                                          mp.max_distance, mp.min_distance)
        return fused

    # --- 5. global BA, now or beside tracking ------------------------------------------------------
    def global_bundle_adjust(self, update_points: bool = True) -> float:
        """Global BA over the whole map, now; writes the result back, erases outlier observations; returns ms."""
        t0 = time.perf_counter()
        problem = global_ba.build_problem(self.map, self.K, self.config.global_ba_iterations)
        if problem is None:
            return 0.0
        self._apply_gba(global_ba.solve(problem), update_points)
        return 1e3 * (time.perf_counter() - t0)

    def submit_global_ba(self, loop_kf_id: int, problem=None) -> float:
        """Start the global BA of the loop at keyframe ``loop_kf_id`` beside tracking; returns ms spent here.

        :meth:`tick` applies it ``config.global_ba_lag(observations)`` frames later (:meth:`sync` sooner).

        Parameters
        ----------
        problem : global_ba.GlobalBAProblem, optional
            Built by the caller (a map merge's, :func:`geoexplore.slam.atlas.global_ba_problem`); default:
            this map's, as at a loop. It must be built from the map as it is now.
        """
        t0 = time.perf_counter()
        if problem is not None and self._pending_gba is not None:
            raise SlamError("submit_global_ba: a global BA is in flight; sync() before building the next problem")
        self.sync()  # one GBA at a time (the next loop's sync already landed the previous one)
        if problem is None:
            problem = global_ba.build_problem(self.map, self.K, self.config.global_ba_iterations)
        if problem is not None:
            n_obs = len(problem.observations)
            self._pending_gba = _PendingGBA(self.gba_runner.submit(problem), int(loop_kf_id),
                                            max(1, self.config.global_ba_lag(n_obs)), n_obs)
        return 1e3 * (time.perf_counter() - t0)

    @property
    def busy(self) -> bool:
        """A deferred global BA has not landed yet."""
        return self._pending_gba is not None

    def tick(self, local_ba_busy: bool = False) -> bool:
        """One more frame is about to be tracked: apply the GBA once it is its lag old (``LoopConfig.global_ba_lag``).

        Parameters
        ----------
        local_ba_busy : bool
            A local BA is in flight (``LocalMapper.busy``). The GBA then waits for the first frame
            without one (at most ``ba_lag_frames`` later, when that BA lands by itself) rather than
            wait for that BA's solve here; after its lag again it lands anyway.

        Returns
        -------
        bool
            True when a GBA was applied (the map moved).
        """
        if self._pending_gba is None:
            return False
        self._pending_gba.age += 1
        age, lag = self._pending_gba.age, self._pending_gba.lag
        if age >= lag and (not local_ba_busy or age >= 2 * lag):
            return self.sync()
        return False

    def sync(self) -> bool:
        """Apply the global BA in flight, if any (waits for it); True when one was applied.

        Call it wherever the map must be final: before another loop, a merge, a save, or at the
        end of a run. The local BA in flight lands first (``settle_map``), as ORB-SLAM stops local
        mapping before it writes the GBA back.
        """
        if self._pending_gba is None:
            return False
        t0 = time.perf_counter()
        pending, self._pending_gba = self._pending_gba, None
        if self.settle_map is not None:
            self.settle_map()
        t1 = time.perf_counter()
        sol = self.gba_runner.result(pending.future)
        t2 = time.perf_counter()
        applied = self._apply_gba(sol, update_points=True)
        self.gbas_landed += int(applied)
        self.last_gba.update(loop_kf=pending.loop_kf, frames=pending.age, lag_frames=pending.lag,
                             observations=pending.observations, settle_ms=1e3 * (t1 - t0),
                             wait_ms=1e3 * (t2 - t1), apply_ms=1e3 * (time.perf_counter() - t2), solve_ms=sol.time_ms)
        return applied

    def _apply_gba(self, sol, update_points: bool) -> bool:
        """Write a GBA solution into the map (what was made meanwhile follows, see :mod:`global_ba`)."""
        if not sol.ok:
            log.warning("global BA failed (%s); the map keeps the pose-graph correction", sol.reason)
            self.last_gba = {"ok": False, "reason": sol.reason}
            return False
        t0 = time.perf_counter()
        self.last_gba = {"ok": True, **global_ba.apply_solution(self.map, sol, self._parent, self.K)}
        t1 = time.perf_counter()
        if update_points:
            _update_geometry(self.map)
        self.last_gba.update(write_ms=1e3 * (t1 - t0), geometry_ms=1e3 * (time.perf_counter() - t1))
        return True
