"""Local mapping (ORB-SLAM ``LocalMapping``), run when a keyframe is inserted.

Steps per keyframe: process it into the covisibility graph, cull recent map points,
triangulate new points against the best covisible keyframes, fuse duplicates in the
neighbours, local bundle adjustment in GTSAM (:func:`backend.local_bundle_adjust`), then
cull redundant keyframes.

With ``MappingConfig.ba_lag_frames`` the BA runs beside tracking (in the worker process of
:mod:`geoexplore.slam.ba_worker`) and its result is applied that many frames later, as
ORB-SLAM's local-mapping thread lets tracking go on against the map it is optimising.
Everything else stays synchronous.
"""

import logging
import time

import numpy as np

from geoexplore.slam import backend
from geoexplore.slam.ba_worker import BAProblem, BundleAdjustRunner
from geoexplore.slam.config import MappingConfig
from geoexplore.slam.initializer import triangulate
from geoexplore.slam.map import Keyframe, Map, twice_median
from geoexplore.slam.matching import TH_LOW, search_by_projection, search_for_triangulation

log = logging.getLogger(__name__)


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def fundamental_between(kf1: Keyframe, kf2: Keyframe, K: np.ndarray) -> np.ndarray:
    """F21 mapping pixels of ``kf1`` to epipolar lines in ``kf2`` (x2^T F21 x1 = 0)."""
    T21 = kf2.T_cam_world @ kf1.T_world_cam
    R, t = T21[:3, :3], T21[:3, 3]
    Kinv = np.linalg.inv(K)
    return Kinv.T @ _skew(t) @ R @ Kinv


class LocalMapper:
    """Holds the recent-point list; every call works on the map passed in at construction.

    Parameters
    ----------
    map_ : Map
    K : (3, 3)
        Undistorted camera matrix.
    config : MappingConfig
    local_ba : bool
    runner : BundleAdjustRunner, optional
        Where BA problems are solved (default: inline, in this process).
    """

    def __init__(self, map_: Map, K: np.ndarray, config: MappingConfig | None = None, local_ba: bool = True,
                 runner: BundleAdjustRunner | None = None):
        self.map = map_
        self.runner = runner if runner is not None else BundleAdjustRunner(worker=False)
        self._pending = None  # (future, point ids, local keyframe ids) of a deferred BA
        self.K = np.asarray(K, np.float64)
        self.cfg = config if config is not None else MappingConfig()
        self.local_ba = local_ba
        self.recent: list[int] = []
        self.touched: set[int] = set()  # points whose observations changed: statistics updated once per keyframe
        self.last_ba_ms = 0.0  # this keyframe's BA time in the tracking process (build, wait, apply)
        self.n_keyframes_seen = 0
        from geoexplore.slam import _kernels

        _kernels.warm_up()  # numba's one-time load at start-up, not in the first tracked frame

    # --- 1. insert ---------------------------------------------------------------------------
    def process_keyframe(self, kf: Keyframe) -> None:
        """Add the keyframe's observations to its points and update the covisibility graph."""
        m = self.map
        for idx in np.flatnonzero(kf.point_ids >= 0).tolist():
            mp = m.points.get(int(kf.point_ids[idx]))
            if mp is None:
                kf.point_ids[idx] = -1
                continue
            if kf.id not in mp.observations:
                m.add_observation(mp, kf, idx)
                self.touched.add(mp.id)
        m.update_connections(kf)

    def parallax_deg(self, pids: list) -> np.ndarray:
        """(n,) float64 degrees: the widest angle between a point's first observer's ray and the others'."""
        m = self.map
        out = np.zeros(len(pids))
        if not pids:
            return out
        pts = [m.points[p] for p in pids]
        owner, kid, _ = m._observation_arrays(pts)
        if len(owner) == 0:
            return out
        (xyz,) = m.gather(np.asarray(pids, np.int64), "xyz")
        C = np.array([m.keyframes[k].center for k in kid.tolist()]).reshape(-1, 3)
        rays = xyz[owner] - C
        rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
        # owner is sorted (point by point): the first ray of each point starts its run
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        first = np.repeat(starts, np.diff(np.r_[starts, len(owner)]))
        cos = np.clip((rays * rays[first]).sum(1), -1.0, 1.0)
        out[owner[starts]] = np.degrees(np.arccos(np.minimum.reduceat(cos, starts)))
        return out

    # --- 2. cull recent points ---------------------------------------------------------------
    def cull_points(self, kf: Keyframe) -> int:
        """ORB-SLAM ``MapPointCulling``: found/visible < 0.25, or <= 2 observers two keyframes later.

        With ``min_point_parallax_deg`` also points whose observers' rays still meet at a smaller angle
        two keyframes later.
        """
        m = self.map
        keep, culled = [], 0
        low_parallax: set[int] = set()
        if self.cfg.min_point_parallax_deg > 0:
            aged = [p for p in self.recent if p in m.points and kf.id - m.points[p].first_kf >= 2]
            par = self.parallax_deg(aged)
            low_parallax = {p for p, a in zip(aged, par.tolist()) if a < self.cfg.min_point_parallax_deg}
        for pid in self.recent:
            mp = m.points.get(pid)
            if mp is None:
                continue
            age = kf.id - mp.first_kf
            if (mp.found_ratio < self.cfg.min_found_ratio or (age >= 2 and len(mp.observations) <= 2)
                    or pid in low_parallax):
                m.erase_point(mp)
                culled += 1
            elif age < 3:
                keep.append(pid)
        self.recent = keep
        return culled

    # --- 3. triangulate ----------------------------------------------------------------------
    def create_points(self, kf: Keyframe) -> int:
        """Triangulate unmatched keypoints against the best covisible keyframes (``CreateNewMapPoints``)."""
        m, K = self.map, self.K
        f1 = kf.features
        sf = f1.scale_factor
        ratio_factor = 1.5 * sf
        P1 = K @ kf.T_cam_world[:3]
        O1 = kf.center
        # a keyframe that tracks few points (slow forward flight: little parallax anywhere) accepts
        # lower-parallax points rather than let the map starve; well-tracked keyframes keep ORB-SLAM's checks
        sparse = self._is_sparse(kf)
        neighbours = m.covisible(kf, self._n_neighbours(sparse))
        min_ratio = self.cfg.sparse_baseline_depth_ratio if sparse else self.cfg.min_baseline_depth_ratio
        max_cos = np.cos(np.radians(self.cfg.sparse_parallax_deg if sparse else self.cfg.min_parallax_deg))
        created = 0
        for nb in neighbours:
            f2 = nb.features
            baseline = np.linalg.norm(nb.center - O1)
            depths = self._median_depth(nb)
            if not np.isfinite(depths) or baseline / depths < min_ratio:
                log.debug("kf %d nb %d: baseline/depth %.4f, skipped", kf.id, nb.id, baseline / depths)
                continue  # too little baseline for this neighbour's scene depth
            F21 = fundamental_between(kf, nb, K)
            e2 = K @ (nb.T_cam_world[:3, :3] @ O1 + nb.T_cam_world[:3, 3])
            epi = e2[:2] / e2[2] if abs(e2[2]) > 1e-9 else None
            i1, i2 = search_for_triangulation(f1, f2, kf.point_ids < 0, nb.point_ids < 0, F21, epi, sf)
            if len(i1) == 0:
                continue
            P2 = K @ nb.T_cam_world[:3]
            X = triangulate(P1, P2, f1.uv_un[i1], f2.uv_un[i2])
            ok = np.isfinite(X).all(1)
            Xs = np.where(ok[:, None], X, 0.0)
            r1 = Xs - O1
            r2 = Xs - nb.center
            d1 = np.linalg.norm(r1, axis=1)
            d2 = np.linalg.norm(r2, axis=1)
            cos_par = (r1 * r2).sum(1) / np.maximum(d1 * d2, 1e-12)
            ok &= (cos_par > 0) & (cos_par < max_cos)
            for T, ff, ii in ((kf.T_cam_world, f1, i1), (nb.T_cam_world, f2, i2)):
                pc = Xs @ T[:3, :3].T + T[:3, 3]
                z = pc[:, 2]
                ok &= z > 0
                zs = np.where(z > 1e-9, z, 1e-9)
                u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
                v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
                e = (u - ff.uv_un[ii, 0]) ** 2 + (v - ff.uv_un[ii, 1]) ** 2
                ok &= e <= 5.991 * sf ** (2 * ff.levels[ii])
            # scale consistency: distance ratio must agree with the octave ratio
            ratio_dist = d2 / np.maximum(d1, 1e-12)
            ratio_oct = sf ** (f1.levels[i1] - f2.levels[i2]).astype(np.float64)
            ok &= ~((ratio_dist * ratio_factor < ratio_oct) | (ratio_dist > ratio_oct * ratio_factor))
            log.debug("kf %d nb %d: baseline/depth %.4f, %d matches, %d pass the checks", kf.id, nb.id,
                      baseline / depths, len(i1), int(ok.sum()))
            sel = np.flatnonzero(ok)
            a, b = i1[sel], i2[sel]
            # a keypoint an earlier neighbour gave a point is skipped (matches are one to one per neighbour)
            free = (kf.point_ids[a] < 0) & (nb.point_ids[b] < 0)
            ids = m.add_points(X[sel[free]], kf, a[free], nb, b[free])
            self.touched.update(ids)
            self.recent.extend(ids)
            created += len(ids)
        return created

    def _is_sparse(self, kf: Keyframe) -> bool:
        """A keyframe tracking fewer than ``sparse_keyframe_points`` map points (relaxed triangulation)."""
        return int((kf.point_ids >= 0).sum()) < self.cfg.sparse_keyframe_points

    def _n_neighbours(self, sparse: bool) -> int:
        return self.cfg.sparse_triangulation_neighbours if sparse else self.cfg.triangulation_neighbours

    def _median_depth(self, kf: Keyframe) -> float:
        ids = kf.point_ids[kf.point_ids >= 0]
        ids = ids[self.map.has_points(ids)]
        if len(ids) == 0:
            return float("nan")
        (xyz,) = self.map.gather(ids, "xyz")
        z = xyz @ kf.T_cam_world[2, :3] + kf.T_cam_world[2, 3]
        return float(twice_median(z) / 2)

    # --- 4. fuse duplicates ------------------------------------------------------------------
    def fuse(self, kf: Keyframe, neighbours: list) -> int:
        """Project the keyframe's points into ``neighbours`` and merge duplicates (``SearchInNeighbors``).

        ``neighbours`` are the keyframe's best covisible ones, taken before the fusion. The
        covisibility edges are left for the caller to recount (:meth:`reconnect`), before or after
        the BA's submission (:meth:`run`).
        """
        m, K = self.map, self.K
        fused = 0
        pids = [p for p in kf.point_ids[kf.point_ids >= 0].tolist() if p in m.points]
        for nb in neighbours:
            if not pids:
                break
            pts = m.points
            cand = [p for p in pids if p in pts and nb.id not in pts[p].observations]
            if not cand:
                continue
            cand_ids = np.array(cand, np.int64)
            (xyz,) = m.gather(cand_ids, "xyz")
            T = nb.T_cam_world
            pc = xyz @ T[:3, :3].T + T[:3, 3]
            z = pc[:, 2]
            zs = np.where(z > 1e-9, z, 1e-9)
            uv = np.c_[K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]]
            # in front first (positions only), then the distance range and viewing angle on those
            front = np.flatnonzero(z > 0)
            if len(front) == 0:
                continue
            normal, dmax, dmin = m.gather(cand_ids[front], "normal", "max_distance", "min_distance")
            po = xyz[front] - nb.center
            dist = np.linalg.norm(po, axis=1)
            ok = (dist >= 0.8 * dmin) & (dist <= 1.2 * dmax)
            ok &= (po * normal).sum(1) >= 0.5 * dist
            vi = front[ok]
            if len(vi) == 0:
                continue
            f = nb.features
            lv = m.predict_levels(dist[ok], dmax[ok])
            (desc_vi,) = m.gather(cand_ids[vi], "descriptor")
            q, c = search_by_projection(uv[vi], desc_vi, lv, f.uv_un, f.descriptors, f.levels,
                                        3.0 * f.scale_factor**lv, tree=f.tree, max_dist=TH_LOW, ratio=1.0,
                                        level_window=(-1, 1))
            # reprojection check at the keypoint's level (chi2 5.991), for all matches at once
            du = uv[vi[q]] - f.uv_un[c]
            near = (du * du).sum(1) <= 5.991 * f.scale_factor ** (2 * f.levels[c])
            for qq, cc in zip(q[near].tolist(), c[near].tolist()):
                mp = m.points.get(cand[vi[qq]])
                if mp is None:
                    continue
                other = nb.point_ids[cc]
                if other >= 0 and other in m.points:
                    o = m.points[other]
                    keep, drop = (o, mp) if len(o.observations) > len(mp.observations) else (mp, o)
                    m.replace_point(drop, keep, update=False)
                    self.touched.add(keep.id)
                else:
                    m.add_observation(mp, nb, cc)
                    self.touched.add(mp.id)
                fused += 1
        return fused

    def reconnect(self, kf: Keyframe, neighbours: list) -> None:
        """Recount the covisibility edges of the fused neighbours, then of ``kf`` (in that order)."""
        m = self.map
        for nb in neighbours:
            if nb.id in m.keyframes:
                m.update_connections(nb)
        m.update_connections(kf)

    # --- 5. local BA -------------------------------------------------------------------------
    def bundle_adjust(self, kf: Keyframe):
        """Local BA over the keyframe and its covisible window, the gauge fixed by the oldest ones.

        Applied at once, or (``ba_lag_frames`` > 0) submitted to the runner and applied by a
        later :meth:`tick` or :meth:`sync`. Returns the applied
        :class:`~geoexplore.slam.ba_worker.BASolution`, or None when there was nothing to
        optimise or the result is deferred.
        """
        t0 = time.perf_counter()
        built = self._ba_problem(kf)
        if built is None:
            return None
        problem, point_ids, local_ids = built
        fut = self.runner.submit(problem)
        self.last_ba_ms += 1e3 * (time.perf_counter() - t0)
        self._pending = (fut, point_ids, local_ids, kf.id)
        self._pending_age = 0
        return None if self.cfg.ba_lag_frames > 0 else self.sync()

    @property
    def busy(self) -> bool:
        """A deferred BA has not landed yet (tracking then inserts no keyframe but a forced one)."""
        return self._pending is not None

    def tick(self) -> None:
        """One more frame tracked: apply the BA in flight once it is ``ba_lag_frames`` frames old."""
        if self._pending is not None:
            self._pending_age += 1
            if self._pending_age >= self.cfg.ba_lag_frames:
                self.sync()

    def sync(self):
        """Apply the BA in flight, if any (waits for the worker); returns its solution or None.

        Call it wherever the map must be final: before a loop correction, a merge, a save, or
        at the end of a run.
        """
        if self._pending is None:
            return None
        t0 = time.perf_counter()
        fut, point_ids, local_ids, kf_id = self._pending
        self._pending = None
        sol = self.runner.result(fut)
        if sol.ok:
            self._apply_ba(sol, point_ids, local_ids)
            for k in sorted(self.map.keyframes):
                if k > kf_id:  # inserted while the BA ran: tracked against the map before it
                    self._repose(self.map.keyframes[k])
        else:
            log.debug("local BA failed: %s", sol.reason)
        self.last_ba_ms += 1e3 * (time.perf_counter() - t0)
        return sol

    def _repose(self, kf: Keyframe) -> None:
        """Re-optimise a keyframe tracked before the BA that just landed against the moved points.

        Without it the keyframe keeps a pose from the map as it was, and the points it triangulates
        against its BA-moved neighbours come out wrong: with the BA applied 4 frames late, maze's
        ATE went from 1.2 to 88 cm.
        """
        m = self.map
        idx = np.flatnonzero(kf.point_ids >= 0)
        idx = idx[m.has_points(kf.point_ids[idx])]
        if len(idx) < 15:
            return
        xyz = np.array([m.points[p].xyz for p in kf.point_ids[idx].tolist()], np.float64)
        res = backend.optimize_pose(kf.T_cam_world, xyz, kf.features.uv_un[idx], kf.features.levels[idx], self.K,
                                    scale_factor=m.scale_factor)
        if res.ok:
            kf.T_cam_world = res.T_cam_world

    def _ba_problem(self, kf: Keyframe):
        """The BA problem of keyframe ``kf``'s window: (BAProblem, point ids, local keyframe ids) or None."""
        m = self.map
        local = [kf] + m.covisible(kf, self.cfg.ba_window - 1)
        local_ids = {k.id for k in local}
        point_ids = set()
        for k in local:
            point_ids.update(p for p in k.point_ids[k.point_ids >= 0].tolist() if p in m.points)
        if self.cfg.ba_min_parallax_deg > 0 and point_ids:
            cand = sorted(point_ids)
            par = self.parallax_deg(cand)
            point_ids = {p for p, a in zip(cand, par.tolist()) if a >= self.cfg.ba_min_parallax_deg}
        if not point_ids:
            return None
        # every observation of the local points as flat arrays, in the order of the point set
        plist = list(point_ids)
        pids = np.asarray(plist, np.int64)
        owner, obs_kid, obs_kp = m._observation_arrays([m.points[p] for p in plist])
        outside = ~np.isin(obs_kid, np.fromiter(local_ids, np.int64, len(local_ids)))
        out_k, out_n = np.unique(obs_kid[outside], return_counts=True)
        fixed_counts = dict(zip(out_k.tolist(), out_n.tolist()))
        # ORB-SLAM fixes every keyframe outside the window that sees a local point; bounding their
        # number keeps the factor count (and the Python cost of building it) predictable.
        fixed_ids = sorted(fixed_counts, key=lambda k: (-fixed_counts[k], k))[: self.cfg.ba_window]
        if len(fixed_ids) < self.cfg.ba_fixed:
            # gauge from the oldest local keyframes when few keyframes lie outside the window
            for k in sorted(local_ids):
                if len(fixed_ids) >= self.cfg.ba_fixed:
                    break
                if k not in fixed_ids and k != kf.id:
                    fixed_ids.append(k)
        if 0 in local_ids and 0 not in fixed_ids:
            fixed_ids.append(0)  # the first keyframe defines the SLAM world frame
        all_ids = local_ids | set(fixed_ids)
        use = np.isin(obs_kid, np.fromiter(all_ids, np.int64, len(all_ids)))
        obs_kid, obs_kp = obs_kid[use], obs_kp[use]
        # rows (kf_id, pt_id, u, v, level), as the backend reads them (float64)
        obs = np.empty((len(obs_kid), 5))
        obs[:, 0] = obs_kid
        obs[:, 1] = pids[owner[use]]
        m.keypoint_values(obs_kid, obs_kp, uv_un=obs[:, 2:4], levels=obs[:, 4])
        kf_ids = np.array(sorted(all_ids), np.int64)
        problem = BAProblem(kf_ids, np.array([m.keyframes[k].T_cam_world for k in kf_ids.tolist()], np.float64),
                            tuple(fixed_ids), pids, m.gather(pids, "xyz")[0], obs, self.K,
                            int(self.cfg.ba_iterations))
        return problem, point_ids, local_ids

    def _apply_ba(self, sol, point_ids: set, local_ids: set) -> None:
        """Write a BA solution into the map; keyframes and points culled or fused meanwhile are skipped."""
        m = self.map
        for k, T in zip(sol.kf_ids.tolist(), sol.poses):
            if k in local_ids and k in m.keyframes:
                m.keyframes[k].T_cam_world = np.array(T, np.float64)
        m.set_positions(sol.pt_ids, sol.xyz)
        for kid, p in sol.outliers.tolist():
            mp = m.points.get(p)
            kf_o = m.keyframes.get(kid)
            if mp is not None and kf_o is not None and kid in mp.observations:
                m.erase_observation(mp, kf_o)
        m.update_points_geometry(point_ids)

    # --- 6. cull keyframes -------------------------------------------------------------------
    def cull_keyframes(self, kf: Keyframe) -> int:
        """Erase covisible keyframes whose points are 90 % seen by >= 3 others at the same or finer scale."""
        m = self.map
        culled = 0
        # ORB-SLAM checks every covisible keyframe; the local window is where new redundancy appears
        for nb in m.covisible(kf, self.cfg.ba_window):
            if nb.id == 0 or nb.id == kf.id:
                continue
            n_pts, n_red = self.redundancy(nb)
            if n_pts and n_red > self.cfg.kf_cull_redundancy * n_pts:
                m.erase_keyframe(nb)
                culled += 1
        return culled

    def redundancy(self, kf: Keyframe) -> tuple[int, int]:
        """(points of ``kf``, those seen by >= 3 other keyframes at the same, finer or next coarser level).

        ORB-SLAM's ``KeyFrameCulling`` count; only points with more than 3 observations (those of
        erased keyframes included) can be redundant.
        """
        m = self.map
        pts = m.points
        idx = np.flatnonzero(kf.point_ids >= 0)
        idx = idx[m.has_points(kf.point_ids[idx])]
        if len(idx) == 0:
            return 0, 0
        kf_pts = [pts[p] for p in kf.point_ids[idx].tolist()]
        many = np.fromiter(map(len, (mp.observations for mp in kf_pts)), np.intp, len(idx)) > 3
        owner, kid, kp = m._observation_arrays([mp for mp, y in zip(kf_pts, many.tolist()) if y])
        rows = np.flatnonzero(many)[owner]  # observation -> row of its point in idx
        lv = np.empty(len(kid), np.int64)
        m.keypoint_values(kid, kp, levels=lv)
        finer = (kid != kf.id) & (lv <= kf.features.levels[idx[rows]] + 1)
        return len(idx), int((np.bincount(rows[finer], minlength=len(idx)) >= 3).sum())

    def _flush_touched(self) -> None:
        self.map.update_points(sorted(self.touched))
        self.touched = set()

    def run(self, kf: Keyframe) -> dict:
        """All local-mapping steps for a new keyframe; returns counts and the BA time (ms)."""
        self.last_ba_ms = 0.0
        self.touched = set()
        self.sync()  # a forced keyframe (max_frames_between_kf) can arrive before the BA in flight landed
        self.process_keyframe(kf)
        culled = self.cull_points(kf)
        created = self.create_points(kf)
        self._flush_touched()
        neighbours = self.map.covisible(kf, self.cfg.triangulation_neighbours)
        fused = self.fuse(kf, neighbours)
        ba_ms = 0.0
        self.n_keyframes_seen += 1
        run_ba = (self.local_ba and len(self.map.keyframes) > 2
                  and self.n_keyframes_seen % max(self.cfg.ba_every, 1) == 0)
        # A deferred BA's problem reads positions, observations and kf's own edges, not the descriptors
        # and normals the flush updates nor the neighbours' edges, so it is submitted first and that
        # work overlaps the BA (which lands later, as before). kf's edges are recounted from its own
        # points alone, so counting them before the neighbours' and again after leaves the graph as
        # the neighbours-then-kf order does. An inline BA erases outliers, so it waits for both.
        deferred = run_ba and self.cfg.ba_lag_frames > 0
        if deferred:
            self.map.update_connections(kf)
        else:
            self.reconnect(kf, neighbours)
            self._flush_touched()
        if run_ba:
            self.bundle_adjust(kf)
            ba_ms = self.last_ba_ms
        if deferred:
            self.reconnect(kf, neighbours)
            self._flush_touched()
        kf_culled = self.cull_keyframes(kf) if len(self.map.keyframes) > 3 else 0
        return {"culled_points": culled, "created_points": created, "fused": fused, "ba_ms": ba_ms,
                "culled_keyframes": kf_culled}
