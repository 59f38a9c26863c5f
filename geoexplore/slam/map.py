"""The keyframe map: keyframes, map points and the covisibility graph, with one owner.

The :class:`Map` is mutated only by the SLAM system's stages, which run one after the
other in one thread (see docs/slam.md, "Concurrency"); everything handed out of the
system is an immutable snapshot (:class:`KeyframeSnapshot`, arrays copied and frozen).
"""

from collections import Counter
from dataclasses import dataclass
from itertools import chain

import numpy as np

from geoexplore.slam.matching import hamming_matrix
from geoexplore.slam.orb import OrbFeatures


class MapPoint:
    """A 3-D landmark and its observations.

    Attributes
    ----------
    id : int
    xyz : (3,) float64
        World position, metres (SLAM scale).
    descriptor : (32,) uint8
        The observation descriptor with the least median distance to the others (ORB-SLAM).
    normal : (3,) float64
        Mean viewing direction (unit).
    min_distance, max_distance : float
        Scale-invariance range (ORB-SLAM ``UpdateNormalAndDepth``).
    observations : dict[int, int]
        keyframe id -> keypoint index.
    visible, found : int
        Times predicted in view / times matched by tracking.
    first_kf : int
        Keyframe that created the point.
    """

    __slots__ = ("id", "xyz", "descriptor", "normal", "min_distance", "max_distance", "observations",
                 "visible", "found", "first_kf", "bad", "ref_kf")

    def __init__(self, pid: int, xyz, descriptor, first_kf: int):
        self.id = pid
        self.xyz = np.asarray(xyz, np.float64).reshape(3).copy()
        self.descriptor = np.asarray(descriptor, np.uint8).copy()
        self.normal = np.zeros(3)
        self.min_distance = 0.0
        self.max_distance = np.inf
        self.observations: dict[int, int] = {}
        self.visible = 1
        self.found = 1
        self.first_kf = first_kf
        self.ref_kf = first_kf
        self.bad = False

    @property
    def found_ratio(self) -> float:
        return self.found / max(self.visible, 1)


class Keyframe:
    """A keyframe: pose, features and the map point matched to each keypoint.

    Attributes
    ----------
    id : int
    timestamp : float
    T_cam_world : (4, 4) float64
    features : OrbFeatures
    point_ids : (n,) int64
        Map point id of each keypoint, -1 where none.
    connections : dict[int, int]
        Covisible keyframe id -> number of shared map points (edges at >= threshold).
    """

    def __init__(self, kid: int, timestamp: float, T_cam_world, features: OrbFeatures):
        self.id = kid
        self.timestamp = float(timestamp)
        self.T_cam_world = T_cam_world
        self.features = features
        self.point_ids = np.full(len(features), -1, np.int64)
        self.connections: dict[int, int] = {}
        self.bad = False

    @property
    def T_cam_world(self) -> np.ndarray:
        return self._T_cw

    @T_cam_world.setter
    def T_cam_world(self, T) -> None:
        # the inverse and the centre are read far more often than the pose is written
        T = np.array(T, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        Twc = np.eye(4)
        Twc[:3, :3] = R.T
        Twc[:3, 3] = -R.T @ t
        self._T_cw, self._T_wc, self._center = T, Twc, Twc[:3, 3].copy()

    @property
    def T_world_cam(self) -> np.ndarray:
        return self._T_wc

    @property
    def center(self) -> np.ndarray:
        """Camera centre in the world, (3,)."""
        return self._center

    def n_tracked(self, map_: "Map", min_obs: int = 1) -> int:
        """Keypoints whose map point is good and seen by at least ``min_obs`` keyframes."""
        ids = self.point_ids[self.point_ids >= 0]
        return sum(1 for i in ids.tolist() if i in map_.points and len(map_.points[i].observations) >= min_obs)


@dataclass(frozen=True)
class KeyframeSnapshot:
    """Immutable copy of a keyframe for consumers outside the SLAM (loop closing, plots, files)."""

    id: int
    timestamp: float
    T_world_cam: np.ndarray
    point_ids: np.ndarray
    covisible: tuple


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


class Map:
    """Keyframes, map points and the covisibility graph.

    Parameters
    ----------
    scale_factor : float
        ORB pyramid scale (for the scale-invariance range).
    n_levels : int
        Pyramid levels.
    covisibility_min_shared : int
        Edge threshold (15).
    """

    def __init__(self, scale_factor: float = 1.2, n_levels: int = 8, covisibility_min_shared: int = 15):
        self.keyframes: dict[int, Keyframe] = {}
        self.points: dict[int, MapPoint] = {}
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.min_shared = covisibility_min_shared
        self._next_kf = 0
        self._next_pt = 0

    # --- creation ----------------------------------------------------------------------------
    def add_keyframe(self, timestamp: float, T_cam_world, features: OrbFeatures) -> Keyframe:
        kf = Keyframe(self._next_kf, timestamp, T_cam_world, features)
        self._next_kf += 1
        self.keyframes[kf.id] = kf
        return kf

    def add_point(self, xyz, kf: Keyframe, kp_index: int) -> MapPoint:
        mp = MapPoint(self._next_pt, xyz, kf.features.descriptors[kp_index], kf.id)
        self._next_pt += 1
        self.points[mp.id] = mp
        self.add_observation(mp, kf, kp_index)
        return mp

    def add_observation(self, mp: MapPoint, kf: Keyframe, kp_index: int) -> None:
        if kf.id in mp.observations:
            return
        old = kf.point_ids[kp_index]
        if old >= 0 and old != mp.id and old in self.points:
            self.points[old].observations.pop(kf.id, None)
        mp.observations[kf.id] = int(kp_index)
        kf.point_ids[kp_index] = mp.id

    def erase_observation(self, mp: MapPoint, kf: Keyframe) -> None:
        idx = mp.observations.pop(kf.id, None)
        if idx is not None and kf.point_ids[idx] == mp.id:
            kf.point_ids[idx] = -1
        if len(mp.observations) <= 1:
            self.erase_point(mp)
        elif mp.ref_kf == kf.id:
            mp.ref_kf = min(mp.observations)

    def erase_point(self, mp: MapPoint) -> None:
        mp.bad = True
        for kid, idx in list(mp.observations.items()):
            kf = self.keyframes.get(kid)
            if kf is not None and kf.point_ids[idx] == mp.id:
                kf.point_ids[idx] = -1
        mp.observations.clear()
        self.points.pop(mp.id, None)

    def replace_point(self, old: MapPoint, new: MapPoint, update: bool = True) -> None:
        """Fuse ``old`` into ``new`` (ORB-SLAM ``MapPoint::Replace``)."""
        if old.id == new.id:
            return
        for kid, idx in list(old.observations.items()):
            kf = self.keyframes.get(kid)
            if kf is None:
                continue
            if kid in new.observations:
                kf.point_ids[idx] = -1
            else:
                new.observations[kid] = idx
                kf.point_ids[idx] = new.id
        new.visible += old.visible
        new.found += old.found
        old.observations.clear()
        old.bad = True
        self.points.pop(old.id, None)
        if update:
            self.update_point(new)

    def erase_keyframe(self, kf: Keyframe) -> None:
        kf.bad = True
        for pid in kf.point_ids[kf.point_ids >= 0].tolist():
            mp = self.points.get(pid)
            if mp is not None:
                self.erase_observation(mp, kf)
        for other in list(kf.connections):
            if other in self.keyframes:
                self.keyframes[other].connections.pop(kf.id, None)
        self.keyframes.pop(kf.id, None)

    # --- point statistics --------------------------------------------------------------------
    def update_point(self, mp: MapPoint, descriptor: bool = True) -> None:
        """Normal, scale-invariance range and (optionally) the distinctive descriptor (ORB-SLAM).

        ``descriptor=False`` after a bundle adjustment, where only the geometry changed.
        """
        kfs = self.keyframes
        obs = [(kfs[k], i) for k, i in mp.observations.items() if k in kfs]
        if not obs:
            return
        centers = np.array([kf._center for kf, _ in obs])
        dirs = mp.xyz - centers
        norms = np.sqrt((dirs * dirs).sum(1))
        mean = (dirs / np.maximum(norms, 1e-12)[:, None]).sum(0)
        mp.normal = mean / max(float(np.sqrt(mean @ mean)), 1e-12)
        ref = kfs.get(mp.ref_kf)
        if ref is None or ref.id not in mp.observations:
            ref = obs[0][0]
            mp.ref_kf = ref.id
        ridx = mp.observations[ref.id]
        d = mp.xyz - ref._center
        dist = float(np.sqrt(d @ d))
        mp.max_distance = dist * self.scale_factor ** int(ref.features.levels[ridx])
        mp.min_distance = mp.max_distance / self.scale_factor ** (self.n_levels - 1)
        if not descriptor:
            return
        if len(obs) > 2:
            descs = np.array([kf.features.descriptors[i] for kf, i in obs])
            D = hamming_matrix(descs, descs)
            mp.descriptor = descs[int(np.argmin(np.median(D, axis=1)))].copy()
        elif len(obs) == 1:
            mp.descriptor = obs[0][0].features.descriptors[obs[0][1]].copy()

    def update_points_geometry(self, ids) -> None:
        """Vectorised normal and scale-invariance range of many points (after a bundle adjustment)."""
        pts = [self.points[i] for i in ids if i in self.points]
        if not pts:
            return
        kfs = self.keyframes
        owner, centers = [], []
        for n, mp in enumerate(pts):
            for k in mp.observations:
                kf = kfs.get(k)
                if kf is not None:
                    owner.append(n)
                    centers.append(kf._center)
        if not owner:
            return
        owner = np.asarray(owner)
        xyz = np.array([mp.xyz for mp in pts])
        dirs = xyz[owner] - np.asarray(centers)
        dirs /= np.maximum(np.sqrt((dirs * dirs).sum(1)), 1e-12)[:, None]
        acc = np.zeros((len(pts), 3))
        np.add.at(acc, owner, dirs)
        acc /= np.maximum(np.sqrt((acc * acc).sum(1)), 1e-12)[:, None]
        for n, mp in enumerate(pts):
            mp.normal = acc[n]
            ref = kfs.get(mp.ref_kf)
            if ref is None or ref.id not in mp.observations:
                continue
            d = mp.xyz - ref._center
            level = int(ref.features.levels[mp.observations[ref.id]])
            mp.max_distance = float(np.sqrt(d @ d)) * self.scale_factor**level
            mp.min_distance = mp.max_distance / self.scale_factor ** (self.n_levels - 1)

    def update_points(self, ids) -> None:
        """:meth:`update_point` for many points at once (vectorised descriptors and geometry).

        The distinctive descriptor is the observation with the least median Hamming
        distance to the point's other observations (ORB-SLAM ``ComputeDistinctiveDescriptors``);
        the distances are computed per observation count k, one (n_k, k, k) array each.
        """
        pts = [self.points[i] for i in ids if i in self.points]
        if not pts:
            return
        self.update_points_geometry([p.id for p in pts])
        kfs = self.keyframes
        obs_desc = []
        for mp in pts:
            obs_desc.append([kfs[k].features.descriptors[i] for k, i in mp.observations.items() if k in kfs])
        counts = np.array([len(d) for d in obs_desc])
        # one exact (n_k, k, k) Hamming block per observation count k: no padding, no NaN medians
        for k in np.unique(counts).tolist():
            if k == 0:
                continue
            sel = np.flatnonzero(counts == k)
            D = np.array([obs_desc[j] for j in sel.tolist()], np.uint8).reshape(len(sel), k, 32)
            if k <= 2:
                best = np.zeros(len(sel), np.intp)  # ORB-SLAM keeps the first with fewer than 3 observations
            else:
                words = D.view(np.uint64)  # (n_k, k, 4)
                H = np.bitwise_count(words[:, :, None, :] ^ words[:, None, :, :]).sum(-1)
                best = np.argmin(np.median(H, axis=2), axis=1)
            for j, bj in zip(sel.tolist(), best.tolist()):
                pts[j].descriptor = obs_desc[j][bj].copy()

    def predict_levels(self, dist: np.ndarray, max_distance: np.ndarray) -> np.ndarray:
        """Pyramid level a point at ``dist`` should be seen at (ORB-SLAM ``PredictScale``)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            lv = np.ceil(np.log(max_distance / np.maximum(dist, 1e-12)) / np.log(self.scale_factor))
        lv = np.nan_to_num(lv, nan=0.0, posinf=self.n_levels - 1, neginf=0.0)
        return np.clip(lv, 0, self.n_levels - 1).astype(np.int64)

    # --- covisibility ------------------------------------------------------------------------
    def update_connections(self, kf: Keyframe) -> None:
        """Recount shared points and rebuild ``kf``'s edges (>= min_shared; the best one if none)."""
        pts = self.points
        # Counter keeps first-seen order, as the loop it replaced did (edge order decides ties downstream)
        counts = Counter(chain.from_iterable(pts[p].observations for p in kf.point_ids[kf.point_ids >= 0].tolist()
                                             if p in pts))
        counts.pop(kf.id, None)
        for other in list(kf.connections):
            if other in self.keyframes:
                self.keyframes[other].connections.pop(kf.id, None)
        kf.connections = {}
        if not counts:
            return
        edges = {k: c for k, c in counts.items() if c >= self.min_shared}
        if not edges:  # ORB-SLAM keeps the single best edge so the graph stays connected
            best = max(counts, key=lambda k: (counts[k], -k))
            edges = {best: counts[best]}
        for k, c in edges.items():
            if k in self.keyframes:
                kf.connections[k] = c
                self.keyframes[k].connections[kf.id] = c

    def covisible(self, kf: Keyframe, n: int | None = None) -> list:
        """Covisible keyframes, most shared points first (ties: newer first)."""
        ids = sorted(kf.connections, key=lambda k: (-kf.connections[k], -k))
        out = [self.keyframes[k] for k in ids if k in self.keyframes]
        return out if n is None else out[:n]

    # --- bulk arrays and snapshots -----------------------------------------------------------
    def point_arrays(self, ids) -> tuple:
        """(xyz (n, 3), descriptors (n, 32), normals (n, 3), max_distance (n,), min_distance (n,)) of ``ids``."""
        pts = [self.points[i] for i in ids]
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 32), np.uint8), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        n = len(pts)
        # one concatenate of the per-point arrays is ~35 % faster than np.array over a list of them
        return (np.concatenate([p.xyz for p in pts]).reshape(n, 3),
                np.concatenate([p.descriptor for p in pts]).reshape(n, 32),
                np.concatenate([p.normal for p in pts]).reshape(n, 3),
                np.array([p.max_distance for p in pts]), np.array([p.min_distance for p in pts]))

    def points_xyz(self) -> np.ndarray:
        """(n, 3) float64 positions of all map points (a copy)."""
        if not self.points:
            return np.zeros((0, 3))
        return np.array([self.points[i].xyz for i in sorted(self.points)])

    def snapshot(self, kf: Keyframe) -> KeyframeSnapshot:
        return KeyframeSnapshot(kf.id, kf.timestamp, _frozen(kf.T_world_cam), _frozen(kf.point_ids),
                                tuple(self.covisible(kf) and [k.id for k in self.covisible(kf)]))

    def keyframe_snapshots(self) -> list:
        return [self.snapshot(self.keyframes[k]) for k in sorted(self.keyframes)]
