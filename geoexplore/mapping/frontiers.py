"""Frontiers: free voxels inside Ω next to unknown voxels inside Ω, clustered, updated per scan.

A voxel's frontier status depends only on its own state and its six face
neighbours', so after a scan only the changed voxels and their 6-neighbours are
re-tested (Yamauchi 1997's definition; incremental as in FUEL, Zhou et al. 2021).
Clusters are the 26-connected components of the frontier voxels within the cells
of a coarse grid (``FrontierConfig.max_cluster_extent``), so a cluster is never
wider than a cell. After an update only the components that lost a voxel or touch
a new frontier voxel are re-labelled, every other cluster keeps its id and its
viewpoints; the cost is bounded by the touched cells, not by Ω or by the frontier.
The result equals a full recomputation (tested).
"""

import logging
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import MappingError
from geoexplore.mapping import frontier_kernels as fk
from geoexplore.mapping.viewpoints import ViewpointConfig, viewpoints_for_clusters

log = logging.getLogger(__name__)

_MAX_LABEL = 2**31 - 2**24  # labels live in int32 label blocks

@dataclass(frozen=True)
class FrontierConfig:
    """Frontier extraction.

    Attributes
    ----------
    min_cluster_size : int
        Smaller 26-connected components are not reported (they stay tracked).
    max_cluster_extent : float
        Clusters are the 26-connected components of the frontier voxels *within the
        cells of a grid this wide* (metres, aligned with the domain's lowest key),
        so no cluster is wider and each has viewpoints that see it (FUEL splits
        large clusters too), and an update re-clusters only the touched cells.
    compute_viewpoints : bool
        Attach viewpoints to every reported cluster.
    """

    min_cluster_size: int = 8
    max_cluster_extent: float = 2.5
    compute_viewpoints: bool = True

    def __post_init__(self):
        if self.min_cluster_size < 1:
            raise MappingError(f"min_cluster_size must be >= 1, got {self.min_cluster_size}")


@dataclass(frozen=True)
class Frontier:
    """One frontier cluster.

    Attributes
    ----------
    id : int
        Stable while the cluster is unchanged; a changed cluster gets a new id.
    keys : (k, 3) int64
        Global voxel keys, sorted.
    voxels : (k, 3) float64
        Voxel centres, metres.
    centroid : (3,) float64
    viewpoints : tuple of Viewpoint
        Best first (empty when none is safe or sees anything).
    """

    id: int
    keys: np.ndarray = field(repr=False)
    voxels: np.ndarray = field(repr=False)
    centroid: np.ndarray
    viewpoints: tuple = ()

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])


@dataclass(frozen=True)
class FrontierUpdate:
    """What :meth:`FrontierTracker.update` changed."""

    added: tuple
    removed: tuple
    n_candidates: int
    n_frontier_voxels: int
    full: bool


def _ro(a):
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


def _map_arrays(view):
    return view._kmin, view._kmax, view._nb, view._tkeys, view._tvals, view._blocks


def is_frontier(view, keys) -> np.ndarray:
    """(n,) bool: voxel is free, inside the domain, and has an unknown 6-neighbour inside the domain."""
    K = np.ascontiguousarray(np.asarray(keys, dtype=np.int64).reshape(-1, 3))
    return fk.frontier_test(K, *_map_arrays(view))


def frontier_keys_full(view) -> np.ndarray:
    """(n, 3) int64 every frontier voxel, by testing all free voxels (reference for the incremental path)."""
    free = view.free_keys()
    return free[is_frontier(view, free)]


class FrontierTracker:
    """Frontier clusters of one :class:`OccupancyMap`, maintained incrementally.

    Call :meth:`update` after every ``insert_scan`` (it reads ``m.last_scan``), or
    pass the concatenated ``changed_keys`` of several scans. When scans were missed
    or the map was cleared, it recomputes from scratch and says so in the result.

    Parameters
    ----------
    config : FrontierConfig
    viewpoint_config : ViewpointConfig
    camera : PinholeCamera, optional
        For the viewpoints' gain (default: the AR.Drone front camera).
    T_body_cam : (4, 4) float64, optional
        Camera mount (default: ``T_BODY_CAM``).
    """

    def __init__(self, config: FrontierConfig | None = None, viewpoint_config: ViewpointConfig | None = None,
                 camera=None, T_body_cam=None):
        self.config = config or FrontierConfig()
        self.viewpoint_config = viewpoint_config or ViewpointConfig()
        self.camera = camera
        self.T_body_cam = T_body_cam
        self._geom = None
        self._reset()

    def _reset(self):
        # the frontier set as a block-sparse label grid (see frontier_kernels); sized in _attach
        self._bidx = np.full(1, -1, np.int32)
        self._lab = np.full((0, fk.BLOCK_VOXELS), fk.NONE, np.int32)
        self._fmask = np.zeros(0, np.uint64)
        self._bcount = np.zeros(0, np.int32)
        self._fstack = np.zeros(0, np.int64)
        self._meta = np.zeros(3, np.int64)  # frontier voxels, blocks ever used, free blocks
        self._comps: dict[int, np.ndarray] = {}  # component label -> sorted linear keys
        self._clusters: dict[int, Frontier] = {}
        self._next_label = 0
        self._seen_scan = 0
        self._pending: set = set()
        self._view = None

    # --------------------------------------------------------------- access
    @property
    def frontiers(self) -> tuple:
        """Reported clusters (pieces of components with ≥ min_cluster_size voxels), by id.

        Viewpoints are computed here, on first access of a new cluster, against the
        map last passed to :meth:`update` (clusters born and gone between two reads
        never cost a viewpoint search).
        """
        self._fill_viewpoints()
        return tuple(self._clusters[i] for i in sorted(self._clusters))

    def get(self, frontier_id: int) -> Frontier | None:
        self._fill_viewpoints()
        return self._clusters.get(frontier_id)

    def _fill_viewpoints(self):
        if not self._pending or self._view is None:
            return
        ids = [fid for fid in sorted(self._pending) if fid in self._clusters]
        vps = viewpoints_for_clusters(self._view, [self._clusters[fid].keys for fid in ids], self.viewpoint_config,
                                      self.camera, self.T_body_cam)
        for fid, v in zip(ids, vps):
            f = self._clusters[fid]
            self._clusters[fid] = Frontier(f.id, f.keys, f.voxels, f.centroid, v)
        self._pending.clear()

    @property
    def n_frontier_voxels(self) -> int:
        return int(self._meta[0])

    @property
    def n_clusters(self) -> int:
        """Number of frontier clusters (of at least the minimum size) at the last update."""
        return len(self._clusters)

    def _lin_to_keys(self, lin):
        return fk.lin_to_keys(np.ascontiguousarray(lin, np.int64), np.asarray(self._geom[1], np.int64),
                              np.asarray(self._geom[2], np.int64))

    def frontier_keys(self) -> np.ndarray:
        """(n, 3) int64 every frontier voxel (small components included), sorted by linear key."""
        if not self._comps:
            return np.zeros((0, 3), np.int64)
        return self._lin_to_keys(np.sort(np.concatenate(list(self._comps.values()))))

    def components(self) -> list:
        """All 26-connected components (small ones included) as sorted arrays of linear keys."""
        return [self._comps[c] for c in sorted(self._comps)]

    # --------------------------------------------------------------- update
    def _attach(self, m) -> bool:
        geom = (m.resolution, tuple(int(v) for v in m.key_min), tuple(int(v) for v in m.key_max), m.epoch)
        if geom != self._geom:
            self._geom = geom
            self._reset()
            self._bidx = np.full(int(np.prod(fk.grid_shape(m.key_min, m.key_max))), -1, np.int32)
            self._reserve(256)
            self._cell = max(1, int(round(self.config.max_cluster_extent / m.resolution)))
            return True
        return False

    def _reserve(self, extra: int):
        """Make room for ``extra`` more label blocks (doubling)."""
        cap = self._lab.shape[0]
        free = cap - int(self._meta[1]) + int(self._meta[2])
        if free >= extra:
            return
        new_cap = max(cap, 256)
        while new_cap - cap + free < extra:
            new_cap *= 2
        lab = np.full((new_cap, fk.BLOCK_VOXELS), fk.NONE, np.int32)
        lab[:cap] = self._lab
        fmask = np.zeros(new_cap, np.uint64)
        fmask[:cap] = self._fmask
        bcount = np.zeros(new_cap, np.int32)
        bcount[:cap] = self._bcount
        fstack = np.zeros(new_cap, np.int64)
        fstack[:cap] = self._fstack
        self._lab, self._fmask, self._bcount, self._fstack = lab, fmask, bcount, fstack

    def _grid(self):
        return self._bidx, self._lab, self._fmask, self._bcount, self._fstack, self._meta

    def recompute(self, m) -> FrontierUpdate:
        """Full recomputation over the map's known voxels (not over Ω)."""
        removed = tuple(sorted(self._clusters))
        self._geom = None
        self._attach(m)
        self._view = m
        keys = frontier_keys_full(m)
        kmin = m.key_min
        n = m.key_max - kmin + 1
        r = keys - kmin
        lin = np.sort(r[:, 0] + n[0] * (r[:, 1] + n[1] * r[:, 2]))
        b = r >> fk.BLOCK_SHIFT
        nbx, nby, _ = fk.grid_shape(m._kmin, m._kmax)
        self._reserve(int(np.unique(b[:, 0] + nbx * (b[:, 1] + nby * b[:, 2])).size))
        fk.grid_insert(lin, m._kmin, m._kmax, *self._grid())
        added = self._relabel(m, lin)
        self._seen_scan = m.scan_count
        return FrontierUpdate(tuple(added), removed, int(lin.size), self.n_frontier_voxels, True)

    def update(self, m, changed_keys=None) -> FrontierUpdate:
        """Update after a scan: re-test only the changed voxels and their 6-neighbours.

        Parameters
        ----------
        m : OccupancyMap or MapSnapshot
        changed_keys : (k, 3) int64, optional
            Voxels whose state changed since the previous update; default
            ``m.last_scan.changed_keys`` (valid when exactly one scan was inserted since).
        """
        self._view = m
        if self._attach(m) or self._next_label > _MAX_LABEL:
            return self.recompute(m)
        if changed_keys is None:
            if m.scan_count == self._seen_scan:
                return FrontierUpdate((), (), 0, self.n_frontier_voxels, False)
            if m.scan_count != self._seen_scan + 1:
                log.debug("frontier update: %d scans since the last one, recomputing", m.scan_count - self._seen_scan)
                return self.recompute(m)
            changed_keys = m.last_scan.changed_keys
        self._seen_scan = m.scan_count
        ck = np.ascontiguousarray(np.asarray(changed_keys, np.int64).reshape(-1, 3))
        if ck.shape[0] == 0:
            return FrontierUpdate((), (), 0, self.n_frontier_voxels, False)
        kmin, kmax = m._kmin, m._kmax
        parts, first, n_tested = [], 0, 0
        while True:
            out = fk.frontier_delta(ck, first, *_map_arrays(m), *self._grid())
            parts.append(out[:3])
            n_tested += int(out[3])
            first = int(out[4])
            if first >= ck.shape[0]:
                break
            self._reserve(max(256, self._lab.shape[0]))
        added, removed, rlab = (np.concatenate([p[i] for p in parts]) for i in range(3))
        if added.size == 0 and removed.size == 0:
            return FrontierUpdate((), (), int(n_tested), self.n_frontier_voxels, False)
        # components that lost a voxel or touch a new frontier voxel are re-labelled
        affected = set(np.unique(rlab).tolist())
        if added.size:
            affected.update(np.unique(fk.neighbour_labels(added, kmin, kmax, self._bidx, self._lab,
                                                          self._cell)).tolist())
        seeds = [added] + [self._comps[c] for c in sorted(affected) if c in self._comps]
        removed_ids = self._drop_components(affected)
        new_ids = self._relabel(m, np.concatenate(seeds))
        return FrontierUpdate(tuple(new_ids), tuple(removed_ids), int(n_tested), self.n_frontier_voxels, False)

    def _drop_components(self, labels) -> list:
        removed = []
        for c in labels:
            self._comps.pop(c, None)
            if self._clusters.pop(c, None) is not None:
                removed.append(c)
            self._pending.discard(c)
        return sorted(removed)

    def _relabel(self, m, seeds: np.ndarray) -> list:
        """Label the components reachable from ``seeds``; build the reported clusters. Returns new ids."""
        first = self._next_label
        if first > _MAX_LABEL:
            raise MappingError("frontier labels exhausted; call recompute()")  # int32 labels in the grid
        lins, offsets, olds = fk.relabel_components(np.ascontiguousarray(seeds, np.int64), m._kmin, m._kmax,
                                                    self._bidx, self._lab, self._fmask, first,
                                                    max(1, self.n_frontier_voxels),
                                                    self._cell)
        # safety net: a component reached that was not marked affected is dropped too (the BFS meets the old
        # labels in long runs: drop the repeats before the sort)
        runs = olds[np.flatnonzero(np.diff(olds, prepend=-3))]
        stray = [c for c in np.unique(runs[runs >= 0]).tolist() if c in self._comps]
        if stray:
            log.warning("frontier relabel reached %d components not marked affected", len(stray))
            self._drop_components(stray)
        nc = offsets.size - 1
        self._next_label = first + nc
        if nc == 0:
            return []
        # every component's keys sorted at once: sort by (component, linear key)
        sizes = np.diff(offsets)
        span = int(np.prod(m._kmax - m._kmin + 1))
        comb = np.sort(np.repeat(np.arange(nc, dtype=np.int64), sizes) * span + lins)
        lins = comb - np.repeat(np.arange(nc, dtype=np.int64), sizes) * span
        big = np.flatnonzero(sizes >= self.config.min_cluster_size)
        if big.size:
            blin = lins if big.size == nc else lins[np.repeat(sizes >= self.config.min_cluster_size, sizes)]
            bsz = sizes[big]
            bstart = np.concatenate([[0], np.cumsum(bsz)])
            keys = _ro(self._lin_to_keys(blin))
            voxels = _ro(m.centers_of(keys))
            centroids = np.add.reduceat(voxels, bstart[:-1], axis=0) / bsz[:, None]
        added = []
        j = 0
        for c in range(nc):
            label = first + c
            self._comps[label] = lins[offsets[c]:offsets[c + 1]].copy()
            if sizes[c] >= self.config.min_cluster_size:
                # a reported cluster is its component (id = label, stable while unchanged); copies, so a
                # long-lived cluster does not keep this batch's arrays alive
                s0, s1 = bstart[j], bstart[j + 1]
                self._clusters[label] = Frontier(label, _ro(keys[s0:s1].copy()), _ro(voxels[s0:s1].copy()),
                                                 _ro(centroids[j].copy()), ())
                if self.config.compute_viewpoints:
                    self._pending.add(label)
                added.append(label)
                j += 1
        return added

    def _make_frontier(self, m, cid: int, keys: np.ndarray) -> Frontier:
        voxels = m.centers_of(keys)
        if self.config.compute_viewpoints:
            self._pending.add(cid)
        return Frontier(cid, _ro(keys), _ro(voxels), _ro(voxels.mean(axis=0)), ())

    def refresh_viewpoints(self, m, only_unsafe: bool = True) -> int:
        """Re-check cached viewpoints against the current map; recompute clusters whose best one is unsafe.

        Returns the number of clusters whose viewpoints were recomputed.
        """
        cfg = self.viewpoint_config
        n = 0
        for cid, f in list(self._clusters.items()):
            if only_unsafe and f.viewpoints:
                P = np.array([v.position for v in f.viewpoints])
                ok = m.state_at(P) == 0
                if cfg.clearance > 0:
                    ok &= m.distance_to_obstacle(P, cfg.unknown_is_obstacle, cfg.clearance) \
                        >= cfg.clearance
                if ok.all():
                    continue
            self._clusters[cid] = self._make_frontier(m, cid, f.keys)
            n += 1
        self._view = m
        self._fill_viewpoints()
        return n


def warmup() -> None:
    """Compile (or load from numba's on-disk cache) every mapping kernel on a tiny map.

    The first use of each kernel otherwise pays this inside the caller's loop. Both
    argument flavours are warmed: the live map (writable arrays) and a
    :class:`MapSnapshot` (read-only arrays, a separate numba specialisation).
    """
    from geoexplore.mapping.occupancy import OccupancyMap

    g = np.linspace(-0.5, 0.5, 5)
    pts = np.stack(np.meshgrid([0.8], g, g, indexing="ij"), -1).reshape(-1, 3)
    vcfg = ViewpointConfig(radii=(0.3,), n_angles=8, heights=(0.0,), clearance=0.1, unknown_is_obstacle=False,
                           max_range=2.0)
    for snapshot in (False, True):
        m = OccupancyMap(0.1, ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)))
        ft = FrontierTracker(FrontierConfig(min_cluster_size=1), vcfg)
        m.insert_scan(pts, [-0.5, 0.0, 0.0], max_range=1.0)
        ft.update(m.snapshot() if snapshot else m)  # first contact: the full recomputation
        _ = ft.frontiers
        m.insert_scan(pts, [-0.5, 0.1, 0.0], max_range=5.0)
        view = m.snapshot() if snapshot else m
        ft.update(view)  # the incremental path
        _ = ft.frontiers
        ft.refresh_viewpoints(view, only_unsafe=False)
        view.state_at(pts)
        view.distance_to_obstacle(pts, unknown_is_obstacle=True, max_distance=0.3)
        view.segments_blocked(pts, pts[::-1])
        view.occupied_centers()
