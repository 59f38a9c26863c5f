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


def twice_median(a: np.ndarray) -> np.ndarray:
    """Twice ``np.median(a, axis=-1)``, exactly: the sum of the two middle values (or twice the middle one).

    For integer ``a`` it stays in integers, so it orders and ties as the median does; for floats,
    halving it gives ``np.median``'s value bit for bit. One ``np.partition``: inside a SLAM run
    ``np.median``'s own overhead was ~0.1 ms per call, several times the partition's.

    Parameters
    ----------
    a : (..., k) integer or float array, k >= 1

    Returns
    -------
    (...,) array of ``a``'s dtype
    """
    k = a.shape[-1]
    h = k // 2
    if k % 2:
        return 2 * np.partition(a, h, axis=-1)[..., h]
    p = np.partition(a, (h - 1, h), axis=-1)
    return p[..., h - 1] + p[..., h]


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

    Notes
    -----
    The five geometry attributes are properties: assigning one marks the point's row of its
    map's :class:`PointTable` stale, so the map's bulk arrays never disagree with the object.
    Assign new arrays; do not modify them in place (the table would not see it).
    """

    __slots__ = ("id", "_xyz", "_descriptor", "_normal", "_min_distance", "_max_distance", "observations",
                 "visible", "found", "first_kf", "bad", "ref_kf", "_table")

    def __init__(self, pid: int, xyz, descriptor, first_kf: int):
        self._fill(pid, np.asarray(xyz, np.float64).reshape(3).copy(), np.asarray(descriptor, np.uint8).copy(),
                   np.zeros(3), first_kf)

    @classmethod
    def _owned(cls, pid: int, xyz: np.ndarray, descriptor: np.ndarray, normal: np.ndarray, first_kf: int):
        """A point from arrays it may keep as they are ((3,) float64, (32,) uint8, (3,) float64)."""
        mp = cls.__new__(cls)
        mp._fill(pid, xyz, descriptor, normal, first_kf)
        return mp

    def _fill(self, pid, xyz, descriptor, normal, first_kf) -> None:
        self.id = pid
        self._table = None
        self._xyz = xyz
        self._descriptor = descriptor
        self._normal = normal
        self._min_distance = 0.0
        self._max_distance = np.inf
        self.observations: dict[int, int] = {}
        self.visible = 1
        self.found = 1
        self.first_kf = first_kf
        self.ref_kf = first_kf
        self.bad = False

    def _stale(self) -> None:
        t = self._table
        if t is not None and self.id < len(t.valid):
            t.valid[self.id] = False

    @property
    def xyz(self) -> np.ndarray:
        return self._xyz

    @xyz.setter
    def xyz(self, value) -> None:
        self._xyz = value
        self._stale()

    @property
    def descriptor(self) -> np.ndarray:
        return self._descriptor

    @descriptor.setter
    def descriptor(self, value) -> None:
        self._descriptor = value
        self._stale()

    @property
    def normal(self) -> np.ndarray:
        return self._normal

    @normal.setter
    def normal(self, value) -> None:
        self._normal = value
        self._stale()

    @property
    def min_distance(self) -> float:
        return self._min_distance

    @min_distance.setter
    def min_distance(self, value) -> None:
        self._min_distance = value
        self._stale()

    @property
    def max_distance(self) -> float:
        return self._max_distance

    @max_distance.setter
    def max_distance(self, value) -> None:
        self._max_distance = value
        self._stale()

    @property
    def found_ratio(self) -> float:
        return self.found / max(self.visible, 1)


class PointTable:
    """The map points' geometry as arrays indexed by point id, refreshed lazily from the objects.

    Tracking reads the same few thousand local points every frame while the map changes only
    at keyframes: gathering their attributes by fancy indexing here instead of from thousands
    of small per-point arrays is what makes the projection searches cheap. A row is refilled
    from its :class:`MapPoint` when the point's attributes were assigned since (the property
    setters clear ``valid``) or when the point was never read, so points put into
    ``Map.points`` by hand (``map_io``) are picked up too.

    Attributes
    ----------
    xyz, normal : (cap, 3) float64
    descriptor : (cap, 32) uint8
    max_distance, min_distance : (cap,) float64
    valid : (cap,) bool
        Row ``i`` holds point ``i``'s current values.
    """

    FIELDS = ("xyz", "descriptor", "normal", "max_distance", "min_distance")

    def __init__(self):
        self.xyz = np.zeros((0, 3))
        self.descriptor = np.zeros((0, 32), np.uint8)
        self.normal = np.zeros((0, 3))
        self.max_distance = np.zeros(0)
        self.min_distance = np.zeros(0)
        self.valid = np.zeros(0, bool)

    def _grow(self, n: int) -> None:
        cap = max(n, 2 * len(self.valid), 1024)
        for name in self.FIELDS:
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)
        valid = np.zeros(cap, bool)
        valid[: len(self.valid)] = self.valid
        self.valid = valid

    def refresh(self, ids: np.ndarray, points: dict) -> None:
        """Make the rows of ``ids`` (points present in ``points``) current."""
        if len(ids) == 0:
            return
        if int(ids.max()) >= len(self.valid):
            self._grow(int(ids.max()) + 1)
        stale = ids[~self.valid[ids]]
        if len(stale) == 0:
            return
        stale = np.unique(stale)
        pts = list(map(points.__getitem__, stale.tolist()))
        n = len(pts)
        for mp in pts:
            mp._table = self
        self.xyz[stale] = np.concatenate([mp._xyz for mp in pts]).reshape(n, 3)
        self.descriptor[stale] = np.concatenate([mp._descriptor for mp in pts]).reshape(n, 32)
        self.normal[stale] = np.concatenate([mp._normal for mp in pts]).reshape(n, 3)
        self.max_distance[stale] = np.fromiter([mp._max_distance for mp in pts], np.float64, n)
        self.min_distance[stale] = np.fromiter([mp._min_distance for mp in pts], np.float64, n)
        self.valid[stale] = True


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
        self.table = PointTable()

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

    def add_points(self, xyz, kf: Keyframe, kp, other: Keyframe, kp_other) -> list:
        """Points triangulated between two keyframes, at keypoints that have none: their ids, ascending.

        The same as :meth:`add_point` at ``kf``'s keypoint ``kp[i]`` and :meth:`add_observation` at
        ``other``'s ``kp_other[i]``, point by point, without the per-point array copies.

        Parameters
        ----------
        xyz : (n, 3) float
        kp, kp_other : (n,) int
            Distinct keypoints of ``kf`` and of ``other`` without a map point.
        """
        kp = np.asarray(kp, np.int64).reshape(-1)
        kp_other = np.asarray(kp_other, np.int64).reshape(-1)
        n = len(kp)
        if n == 0:
            return []
        if (kf.point_ids[kp] >= 0).any() or (other.point_ids[kp_other] >= 0).any():
            raise ValueError("add_points: a keypoint already has a map point")
        xyz = np.array(np.asarray(xyz, np.float64).reshape(n, 3))  # owned: each point keeps a row
        desc = kf.features.descriptors[kp]  # fancy indexing: a copy
        normal = np.zeros((n, 3))
        ids = list(range(self._next_pt, self._next_pt + n))
        self._next_pt += n
        pts = self.points
        a, b = kf.id, other.id
        for pid, x, d, nrm, i, j in zip(ids, xyz, desc, normal, kp.tolist(), kp_other.tolist()):
            mp = MapPoint._owned(pid, x, d, nrm, a)
            mp.observations[a] = i
            mp.observations[b] = j
            pts[pid] = mp
        kf.point_ids[kp] = ids
        other.point_ids[kp_other] = ids
        return ids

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

    def gather(self, ids, *fields: str) -> list:
        """Arrays of point attributes by id, in the order of ``ids`` (all must be in ``points``).

        ``fields`` among ``"xyz"`` (n, 3) float64, ``"descriptor"`` (n, 32) uint8, ``"normal"``
        (n, 3) float64, ``"max_distance"`` and ``"min_distance"`` (n,) float64: copies of the
        objects' values, read from the :class:`PointTable`.
        """
        ids = np.asarray(ids, np.int64).reshape(-1)
        t = self.table
        t.refresh(ids, self.points)
        return [getattr(t, name)[ids] for name in fields]

    def _observation_arrays(self, pts: list):
        """Flat observations of ``pts`` whose keyframe exists, point by point in dict order.

        Returns
        -------
        owner : (m,) intp
            Index into ``pts``.
        kid, kp : (m,) int64
            Keyframe id and keypoint index.
        """
        kfs = self.keyframes
        obs = [mp.observations for mp in pts]
        counts = np.fromiter(map(len, obs), np.intp, len(obs))
        total = int(counts.sum())
        kid = np.fromiter(chain.from_iterable(obs), np.int64, total)
        kp = np.fromiter(chain.from_iterable(map(dict.values, obs)), np.int64, total)
        owner = np.repeat(np.arange(len(pts)), counts)
        if total and len(kfs) and int(kid.max()) >= 0:
            present = np.zeros(max(int(kid.max()), max(kfs)) + 1, bool)
            present[list(kfs)] = True
            keep = present[kid]
        else:
            keep = np.zeros(total, bool)
        if not keep.all():
            owner, kid, kp = owner[keep], kid[keep], kp[keep]
        return owner, kid, kp

    def keypoint_values(self, kid: np.ndarray, kp: np.ndarray, **out: np.ndarray) -> None:
        """Fill each ``out[name][i]`` with ``keyframes[kid[i]].features.<name>[kp[i]]``, one gather per keyframe.

        For observation arrays (:meth:`_observation_arrays`): ``out`` maps an :class:`OrbFeatures`
        field (``"levels"``, ``"uv_un"``, ``"descriptors"``, ...) to an array (or a view) with one
        row per observation, which is written in place.
        """
        kfs = self.keyframes
        for k in np.unique(kid).tolist():
            sel = kid == k
            f = kfs[k].features
            for name, arr in out.items():
                arr[sel] = getattr(f, name)[kp[sel]]

    def _centers_by_id(self) -> np.ndarray:
        """(max id + 1, 3) camera centres indexed by keyframe id (rows of absent ids are zero)."""
        kfs = self.keyframes
        C = np.zeros((max(kfs, default=-1) + 1, 3))
        for k, kf in kfs.items():
            C[k] = kf._center
        return C

    def has_points(self, ids) -> np.ndarray:
        """(n,) bool: which of the point ids ``ids`` are still in the map."""
        ids = np.asarray(ids).reshape(-1)
        return np.fromiter(map(self.points.__contains__, ids.tolist()), bool, len(ids))

    def set_positions(self, ids, xyz) -> None:
        """Move many points at once (a bundle adjustment's write-back); ids not in the map are skipped.

        The same as assigning ``points[i].xyz`` one by one, but the table's rows are written
        with the new positions instead of being marked stale, so the next :meth:`gather` does not
        refill them from the objects one by one.

        Parameters
        ----------
        ids : (n,) int
        xyz : (n, 3) float
        """
        ids = np.asarray(ids, np.int64).reshape(-1)
        pts = self.points
        keep = self.has_points(ids)
        ids = ids[keep]
        xyz = np.array(np.asarray(xyz, np.float64).reshape(-1, 3)[keep])  # owned: the objects keep rows of it
        for p, row in zip(ids.tolist(), xyz):
            pts[p]._xyz = row
        t = self.table
        inside = ids < len(t.valid)
        t.xyz[ids[inside]] = xyz[inside]  # a stale or unread row is refilled from its object anyway

    def update_points_geometry(self, ids) -> None:
        """Vectorised normal and scale-invariance range of many points (after a bundle adjustment).

        The same arithmetic as :meth:`update_point`, in one pass over the observations: the
        normal is the normalised sum of the unit directions from the observing centres, the
        range comes from the distance to the reference keyframe and its keypoint's level.
        """
        pts = [self.points[i] for i in ids if i in self.points]
        if pts:
            self._update_geometry(pts, np.fromiter([mp.id for mp in pts], np.int64, len(pts)),
                                  *self._observation_arrays(pts))

    def _update_geometry(self, pts: list, pid: np.ndarray, owner, kid, kp) -> None:
        """:meth:`update_points_geometry` of ``pts`` (ids ``pid``) from their :meth:`_observation_arrays`."""
        if len(owner) == 0:
            return
        C = self._centers_by_id()
        (xyz,) = self.gather(pid, "xyz")
        dirs = xyz[owner] - C[kid]
        dirs /= np.maximum(np.sqrt((dirs * dirs).sum(1)), 1e-12)[:, None]
        acc = np.zeros((len(pts), 3))
        np.add.at(acc, owner, dirs)
        acc /= np.maximum(np.sqrt((acc * acc).sum(1)), 1e-12)[:, None]
        # the reference keyframe's observation: a point whose reference no longer sees it keeps its range
        ref = np.fromiter([mp.ref_kf for mp in pts], np.int64, len(pts))
        ref_obs = ref[owner] == kid
        has_ref = np.zeros(len(pts), bool)
        has_ref[owner[ref_obs]] = True
        ref_kp = np.zeros(len(pts), np.int64)
        ref_kp[owner[ref_obs]] = kp[ref_obs]
        lv = np.zeros(len(pts), np.int64)
        lv_ref = np.zeros(int(has_ref.sum()), np.int64)
        self.keypoint_values(ref[has_ref], ref_kp[has_ref], levels=lv_ref)
        lv[has_ref] = lv_ref
        sf_pow = np.array([self.scale_factor**level for level in range(max(self.n_levels, int(lv.max()) + 1))])
        d = xyz - C[np.where(has_ref, ref, 0)]
        dmax = np.sqrt((d * d).sum(1)) * sf_pow[lv]
        dmin = dmax / self.scale_factor ** (self.n_levels - 1)
        hr = has_ref.tolist()
        dmax_l, dmin_l = dmax.tolist(), dmin.tolist()
        for n, mp in enumerate(pts):
            mp._normal = acc[n]
            if hr[n]:
                mp._max_distance = dmax_l[n]
                mp._min_distance = dmin_l[n]
            mp._table = self.table
        # the table's rows take the new values directly (the objects were written behind the setters)
        t = self.table
        t.refresh(pid, self.points)
        t.normal[pid] = acc
        t.max_distance[pid[has_ref]] = dmax[has_ref]
        t.min_distance[pid[has_ref]] = dmin[has_ref]

    def update_points(self, ids) -> None:
        """:meth:`update_point` for many points at once (vectorised descriptors and geometry).

        The distinctive descriptor is the observation with the least median Hamming
        distance to the point's other observations (ORB-SLAM ``ComputeDistinctiveDescriptors``);
        the distances are computed per observation count k, one (n_k, k, k) array each.
        """
        pts = [self.points[i] for i in ids if i in self.points]
        if not pts:
            return
        pid = np.fromiter([mp.id for mp in pts], np.int64, len(pts))
        owner, kid, kp = self._observation_arrays(pts)
        self._update_geometry(pts, pid, owner, kid, kp)
        # the observations' descriptors, fetched one keyframe at a time
        flat = np.empty((len(owner), 32), np.uint8)
        self.keypoint_values(kid, kp, descriptors=flat)
        counts = np.bincount(owner, minlength=len(pts))
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        chosen = np.zeros(len(pts), np.int64)
        # one exact (n_k, k, k) Hamming block per observation count k: no padding, no NaN medians
        for k in np.unique(counts).tolist():
            if k <= 2:
                continue  # ORB-SLAM keeps the first with fewer than 3 observations
            sel = np.flatnonzero(counts == k)
            D = flat[start[sel][:, None] + np.arange(k)]  # (n_k, k, 32)
            words = D.view(np.uint64)  # (n_k, k, 4)
            H = np.bitwise_count(words[:, :, None, :] ^ words[:, None, :, :]).sum(-1)
            chosen[sel] = np.argmin(twice_median(H), axis=1)
        has = counts > 0
        rows = (start + chosen)[has]
        desc = flat[rows]
        sel_pts = np.flatnonzero(has).tolist()
        for r, j in enumerate(sel_pts):
            pts[j]._descriptor = desc[r].copy()
        t = self.table
        t.refresh(pid, self.points)
        t.descriptor[pid[has]] = desc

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
