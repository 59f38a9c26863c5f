"""Sparse voxel occupancy map bounded by the constraint cuboid Ω, with OctoMap's semantics.

Semantics (OctoMap's ``insertPointCloud(..., discretize=False)``):

* log-odds hit ``logit(0.7) = 0.847``, miss ``logit(0.4) = -0.405``, clamped to
  ``[logit(0.1192), logit(0.971)] = [-2.0, 3.51]``; occupied means log-odds > 0;
* every voxel is updated at most once per scan, occupied wins over free;
* rays are traced by 3D DDA (Amanatides & Woo) from the origin to the end point,
  the end voxel excluded; a point farther than ``max_range`` clears free space up
  to ``max_range`` only and is not marked occupied;
* voxel ``k`` spans ``[k res, (k + 1) res)`` on each axis, ``k = floor(x / res)``,
  as OctoMap's keys do (they add an offset of 2^15).

The map's domain is Ω snapped to the voxel grid: the voxels whose centres lie in
Ω. End points outside it are dropped (counted in :class:`ScanResult`); rays are
clipped to it. Memory grows with the observed volume (8³ blocks of int16
log-odds allocated on demand), not with Ω.
"""

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import MappingError
from geoexplore.geometry import Cuboid
from geoexplore.mapping import raycast as rc

log = logging.getLogger(__name__)

PROB_HIT = 0.7
PROB_MISS = 0.4
CLAMP_MIN = 0.1192
CLAMP_MAX = 0.971

FREE = 0
OCCUPIED = 1
UNKNOWN_STATE = -1
OCCUPANCY_LOG_SCANS = 128  # scans whose occupied-status changes the map keeps (see occupancy_changes)


def _logit(p: float) -> float:
    # OctoMap stores these as float32
    return float(np.float32(np.log(p / (1.0 - p))))


@dataclass(frozen=True)
class OccupancyParams:
    """OctoMap's sensor model (probabilities); defaults are OctoMap's."""

    prob_hit: float = PROB_HIT
    prob_miss: float = PROB_MISS
    clamp_min: float = CLAMP_MIN
    clamp_max: float = CLAMP_MAX

    def __post_init__(self):
        if not (0.5 < self.prob_hit < 1.0 and 0.0 < self.prob_miss < 0.5):
            raise MappingError(f"need 0.5 < prob_hit < 1 and 0 < prob_miss < 0.5, got {self.prob_hit}, "
                               f"{self.prob_miss}")
        if not (0.0 < self.clamp_min < 0.5 < self.clamp_max < 1.0):
            raise MappingError(f"need 0 < clamp_min < 0.5 < clamp_max < 1, got {self.clamp_min}, {self.clamp_max}")

    def quantised(self) -> tuple[int, int, int, int]:
        """(hit, miss, lo, hi) as stored int16 units (log-odds × 4096)."""
        q = rc.LOGODDS_SCALE
        return (int(round(_logit(self.prob_hit) * q)), int(round(_logit(self.prob_miss) * q)),
                int(round(_logit(self.clamp_min) * q)), int(round(_logit(self.clamp_max) * q)))


@dataclass(frozen=True)
class ScanResult:
    """What one :meth:`OccupancyMap.insert_scan` did.

    Attributes
    ----------
    n_points : int
        Points passed in.
    n_nan : int
        Non-finite points dropped.
    n_outside : int
        End points outside the domain (Ω), dropped as obstacles (their rays still
        clear free space inside Ω unless ``clear_outside=False``).
    n_beyond_range : int
        Points farther than ``max_range``: free space cleared up to ``max_range`` only.
    n_occupied_hits : int
        Points whose end voxel was marked occupied.
    n_updated : int
        Voxels updated (each at most once per scan).
    changed_keys : (k, 3) int64
        Global keys of the voxels whose state (unknown / free / occupied) changed.
    old_states, new_states : (k,) int8
        Their states before and after (-1 unknown, 0 free, 1 occupied).
    scan_index : int
        Number of scans inserted so far, this one included.
    """

    n_points: int
    n_nan: int
    n_outside: int
    n_beyond_range: int
    n_occupied_hits: int
    n_updated: int
    changed_keys: np.ndarray = field(repr=False)
    old_states: np.ndarray = field(repr=False)
    new_states: np.ndarray = field(repr=False)
    scan_index: int = 0


def _readonly(a: np.ndarray) -> np.ndarray:
    a = a.view()
    a.flags.writeable = False
    return a


def _empty_result(n_points, n_nan, scan_index) -> ScanResult:
    e = _readonly(np.zeros((0, 3), np.int64))
    s = _readonly(np.zeros(0, np.int8))
    return ScanResult(n_points, n_nan, 0, 0, 0, 0, e, s, s, scan_index)


class _MapView:
    """Read-only queries shared by :class:`OccupancyMap` and :class:`MapSnapshot`."""

    # set by subclasses: resolution, domain, _kmin, _kmax, _nb, _tkeys, _tvals, _blocks, _bkeys, _nblk,
    # _n_occ, _n_free, _scan_index, _params
    _dist_offsets: dict

    @property
    def resolution(self) -> float:
        return self._res

    @property
    def bounds(self) -> Cuboid:
        """Ω as given."""
        return self._omega

    @property
    def domain(self) -> Cuboid:
        """Ω snapped to the voxel grid: the union of the voxels whose centres lie in Ω."""
        return Cuboid(self._kmin * self._res, (self._kmax + 1) * self._res)

    @property
    def key_min(self) -> np.ndarray:
        """(3,) int64 lowest voxel key of the domain."""
        return self._kmin.copy()

    @property
    def key_max(self) -> np.ndarray:
        """(3,) int64 highest voxel key of the domain (inclusive)."""
        return self._kmax.copy()

    _fbits_cache = None  # ((epoch, scan index), bits) of the last free_bit_set() of this view

    def free_bit_set(self) -> np.ndarray | None:
        """The known-free voxels as one bit per voxel of the domain (:func:`raycast.free_bits`).

        Built on first use after each scan and kept with the view (a snapshot taken at the
        same scan shares the map's), so the frontier layer's and the planner's line-of-sight
        walks read one set. None when the domain has more than ``raycast.MAX_BITSET_VOXELS``
        voxels: callers then walk the block hash.
        """
        key = (self._epoch, self._scan_index)
        c = self._fbits_cache
        if c is not None and c[0] == key:
            return c[1]
        n = np.prod((self._kmax - self._kmin + 1).astype(np.float64))
        if n > rc.MAX_BITSET_VOXELS:
            return None
        bits = _readonly(rc.free_bits(self._bkeys, self._nblk, self._blocks, self._kmin, self._kmax, self._nb))
        self._fbits_cache = (key, bits)
        return bits

    @property
    def scan_count(self) -> int:
        return self._scan_index

    @property
    def epoch(self) -> int:
        """Incremented by :meth:`OccupancyMap.clear`, so trackers know to start over."""
        return self._epoch

    @property
    def last_scan(self) -> ScanResult:
        """The :class:`ScanResult` of the latest insert (with the changed keys)."""
        return self._last

    @property
    def params(self) -> OccupancyParams:
        return self._params

    def occupancy_changes(self, since_scan: int):
        """The voxels whose occupied status changed in the scans after ``since_scan`` (up to this view's).

        Parameters
        ----------
        since_scan : int
            A scan count this map had in the same :attr:`epoch`.

        Returns
        -------
        (keys (k, 3) int64, occupied (k,) bool) or None
            Each scan's changes in scan order (a key may repeat: its last row is its
            status now); ``occupied`` is the status after that scan. None when the log
            (the last ``OCCUPANCY_LOG_SCANS`` scans of this epoch) does not reach back
            to ``since_scan``, or ``since_scan`` is ahead of this view.
        """
        since = int(since_scan)
        if since > self._scan_index:
            return None
        if since == self._scan_index:
            return np.zeros((0, 3), np.int64), np.zeros(0, bool)
        log_ = self._occ_log
        if not log_ or log_[0][0] > since + 1:
            return None
        parts = [e for e in log_ if e[0] > since]
        if len(parts) != self._scan_index - since:
            return None  # a gap (cannot happen while the log is appended to per scan)
        return np.concatenate([e[1] for e in parts]), np.concatenate([e[2] for e in parts])

    def count_occupied(self) -> int:
        """Number of occupied finest-resolution voxels."""
        return int(self._n_occ)

    def count_free(self) -> int:
        """Number of free (observed, not occupied) finest-resolution voxels."""
        return int(self._n_free)

    def count_known(self) -> int:
        return int(self._n_occ + self._n_free)

    # ------------------------------------------------------------------ keys
    def keys_of(self, points) -> np.ndarray:
        """(n, 3) int64 global voxel keys ``floor(x / res)`` of points (n, 3), metres."""
        P = _as_query_points(points)
        return rc.keys_of_points(P, 1.0 / self._res)

    def centers_of(self, keys) -> np.ndarray:
        """(n, 3) float64 centres of voxels with global keys (n, 3)."""
        K = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        return (K + 0.5) * self._res

    def in_domain(self, keys) -> np.ndarray:
        """(n,) bool: keys inside the domain (voxel centre in Ω)."""
        K = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        return np.all((K >= self._kmin) & (K <= self._kmax), axis=1)

    # --------------------------------------------------------------- queries
    def _values_at_keys(self, keys) -> np.ndarray:
        K = np.ascontiguousarray(np.asarray(keys, dtype=np.int64).reshape(-1, 3))
        return rc.values_at_keys(K, self._kmin, self._kmax, self._nb, self._tkeys, self._tvals, self._blocks)

    def state_at_keys(self, keys) -> np.ndarray:
        """(n,) int8 state of voxels by global key: -1 unknown, 0 free, 1 occupied."""
        v = self._values_at_keys(keys)
        out = np.where(v > 0, np.int8(OCCUPIED), np.int8(FREE)).astype(np.int8)
        out[v == rc.UNKNOWN] = UNKNOWN_STATE
        return out

    def state_at(self, points) -> np.ndarray:
        """(n,) int8 state at points (n, 3): -1 unknown (or outside the domain), 0 free, 1 occupied."""
        P = _as_query_points(points)
        return self.state_at_keys(rc.keys_of_points(P, 1.0 / self._res))

    def log_odds_at(self, points) -> np.ndarray:
        """(n,) float64 log-odds at points (n, 3); NaN where unknown or outside the domain."""
        P = _as_query_points(points)
        v = self._values_at_keys(rc.keys_of_points(P, 1.0 / self._res))
        out = v.astype(np.float64) / rc.LOGODDS_SCALE
        out[v == rc.UNKNOWN] = np.nan
        return out

    def _select(self, which: int) -> tuple[np.ndarray, np.ndarray]:
        return rc.select_voxels(self._bkeys, self._nblk, self._blocks, self._kmin, self._nb, which)

    def occupied_keys(self) -> np.ndarray:
        """(k, 3) int64 global keys of the occupied voxels (block order)."""
        return self._select(1)[0]

    def free_keys(self) -> np.ndarray:
        """(k, 3) int64 global keys of the free voxels (block order)."""
        return self._select(0)[0]

    def known_voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """Keys (k, 3) int64 and log-odds (k,) float64 of every observed voxel."""
        keys, vals = self._select(2)
        return keys, vals.astype(np.float64) / rc.LOGODDS_SCALE

    def occupied_centers(self) -> np.ndarray:
        """(k, 3) float64 centres of the occupied voxels, metres."""
        return self.centers_of(self.occupied_keys())

    def free_centers(self) -> np.ndarray:
        """(k, 3) float64 centres of the free voxels, metres."""
        return self.centers_of(self.free_keys())

    def _offsets(self, max_distance: float):
        r = float(max_distance)
        cached = self._dist_offsets.get(r)
        if cached is None:
            m = int(np.ceil(r / self._res)) + 1
            g = np.arange(-m, m + 1)
            off = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
            lb = self._res * np.linalg.norm(np.maximum(np.abs(off) - 1, 0), axis=1)
            keep = lb < r
            off, lb = off[keep], lb[keep]
            order = np.argsort(lb, kind="stable")
            cached = (np.ascontiguousarray(off[order]).astype(np.int64), np.ascontiguousarray(lb[order]))
            self._dist_offsets[r] = cached
        return cached

    def distance_to_obstacle(self, points, unknown_is_obstacle: bool = False, max_distance: float = 1.0) -> np.ndarray:
        """Euclidean distance from each point to the nearest obstacle voxel, capped at ``max_distance``.

        The distance is to the voxel's box (0 for a point inside an occupied voxel),
        so ``distance >= r`` means a sphere of radius r at the point touches no obstacle voxel.

        Parameters
        ----------
        points : (n, 3) float64, metres
        unknown_is_obstacle : bool
            Count unknown voxels (and everything outside the domain) as obstacles,
            the safe choice near the drone.
        max_distance : float
            Search radius, metres; points with no obstacle closer get ``max_distance``.

        Returns
        -------
        (n,) float64, metres
        """
        P = _as_query_points(points)
        if not max_distance > 0:
            raise MappingError(f"max_distance must be > 0, got {max_distance}")
        off, lb = self._offsets(max_distance)
        return rc.distance_kernel(P, off, lb, self._res, 1.0 / self._res, self._kmin, self._kmax, self._nb,
                                  self._tkeys, self._tvals, self._blocks, bool(unknown_is_obstacle),
                                  float(max_distance))

    def segments_blocked(self, starts, ends, unknown_is_obstacle: bool = False, skip_end: bool = False) -> np.ndarray:
        """(n,) bool: the voxel ray from each start (n, 3) to its end (n, 3) crosses an obstacle voxel."""
        S = _as_query_points(starts)
        E = _as_query_points(ends)
        if S.shape != E.shape:
            raise MappingError(f"starts and ends must have the same shape, got {S.shape} and {E.shape}")
        return rc.segment_first_hit(S, E, self._res, 1.0 / self._res, self._kmin, self._kmax, self._nb,
                                    self._tkeys, self._tvals, self._blocks, bool(unknown_is_obstacle),
                                    bool(skip_end))

    def dense_window(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """States of all voxels in the box [lo, hi] as a dense grid.

        Returns
        -------
        key_lo : (3,) int64
            Key of grid cell [0, 0, 0].
        states : (nx, ny, nz) int8
            -1 unknown (also outside the domain), 0 free, 1 occupied.
        """
        klo = np.floor(np.asarray(lo, float) / self._res).astype(np.int64)
        khi = np.floor(np.asarray(hi, float) / self._res).astype(np.int64)
        if np.any(khi < klo):
            raise MappingError(f"dense_window needs lo <= hi, got {lo} and {hi}")
        shape = tuple(int(v) for v in khi - klo + 1)
        if int(np.prod(shape)) > 200_000_000:
            raise MappingError(f"dense_window of {shape} voxels is too large")
        return klo, rc.dense_states(klo, np.array(shape, np.int64), self._kmin, self._kmax, self._nb, self._tkeys,
                                    self._tvals, self._blocks)

    def distance_grid(self, lo, hi, unknown_is_obstacle: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Euclidean distance transform (metres, between voxel centres) over the window [lo, hi].

        Returns ``(key_lo (3,), distances (nx, ny, nz) float64)``; obstacle voxels
        have 0. Uses scipy's exact EDT; cost grows with the window, not with Ω.
        """
        from scipy.ndimage import distance_transform_edt

        klo, st = self.dense_window(lo, hi)
        obstacle = (st == OCCUPIED) | ((st == UNKNOWN_STATE) if unknown_is_obstacle else False)
        if not obstacle.any():
            return klo, np.full(st.shape, np.inf)
        return klo, distance_transform_edt(~obstacle, sampling=self._res)

    # ---------------------------------------------------------------- memory
    @property
    def nbytes(self) -> int:
        """Bytes of the arrays the map holds (allocated capacity included; the free bit set once built)."""
        c = self._fbits_cache
        return int(self._blocks.nbytes + self._bkeys.nbytes + self._tkeys.nbytes + self._tvals.nbytes
                   + getattr(self, "_block_slot", np.zeros(0)).nbytes + (c[1].nbytes if c is not None else 0))

    @property
    def n_blocks(self) -> int:
        return int(self._nblk)

    # ---------------------------------------------------------------- export
    def write_ply(self, path) -> None:
        """Write the occupied voxel centres as a PLY point cloud."""
        from geoexplore.io import write_ply

        write_ply(path, self.occupied_centers())

    def write_bt(self, path) -> None:
        """Write the map as an OctoMap binary ``.bt`` file (max-likelihood, pruned), for octovis and ROS."""
        from geoexplore.mapping.octomap_bt import write_bt

        write_bt(path, self)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(resolution={self._res}, domain={self.domain.lo}..{self.domain.hi}, "
                f"occupied={self.count_occupied()}, free={self.count_free()}, scans={self._scan_index})")


def _as_query_points(points) -> np.ndarray:
    P = np.ascontiguousarray(points, dtype=np.float64)
    if P.ndim == 1 and P.shape[0] == 3:
        P = P.reshape(1, 3)
    if P.ndim != 2 or P.shape[1] != 3:
        raise MappingError(f"points must be (n, 3), got {tuple(P.shape)}")
    if not np.isfinite(P).all():
        raise MappingError("points must be finite")
    return P


class MapSnapshot(_MapView):
    """An immutable view of an :class:`OccupancyMap` at one scan, safe to hand to planners.

    It shares the map's arrays read-only; the map copies them before its next
    write (copy on write), so the snapshot never changes.
    """

    def __init__(self, m: "OccupancyMap"):
        self._res = m._res
        self._omega = m._omega
        self._kmin = _readonly(m._kmin)
        self._kmax = _readonly(m._kmax)
        self._nb = _readonly(m._nb)
        self._params = m._params
        self._tkeys = _readonly(m._tkeys)
        self._tvals = _readonly(m._tvals)
        self._blocks = _readonly(m._blocks)
        self._bkeys = _readonly(m._bkeys)
        self._nblk = m._nblk
        self._n_occ = m._n_occ
        self._n_free = m._n_free
        self._scan_index = m._scan_index
        self._epoch = m._epoch
        self._last = m._last
        self._occ_log = tuple(m._occ_log)  # entries are immutable; the tuple fixes their number
        self._dist_offsets = m._dist_offsets  # immutable cached tables, safe to share
        c = m._fbits_cache
        if c is not None and c[0] == (m._epoch, m._scan_index):
            self._fbits_cache = c  # read-only bits of this very map state

    def snapshot(self) -> "MapSnapshot":
        return self


class OccupancyMap(_MapView):
    """Sparse occupancy voxel map in Ω with OctoMap's update rule.

    Parameters
    ----------
    resolution : float
        Voxel edge, metres.
    bounds : Cuboid or ((xmin, ymin, zmin), (xmax, ymax, zmax))
        Ω, metres. The map covers the voxels whose centres lie in Ω.
    params : OccupancyParams
        Sensor model; OctoMap's defaults.
    initial_blocks : int
        Block capacity to start with (grown on demand).

    Examples
    --------
    >>> m = OccupancyMap(resolution=0.1, bounds=((-5, -5, 0), (5, 5, 3)))
    >>> r = m.insert_scan(points, origin, max_range=10.0)
    >>> m.count_occupied(), m.count_free(), m.nbytes
    """

    def __init__(self, resolution: float = 0.1, bounds=None, params: OccupancyParams | None = None,
                 initial_blocks: int = 1024):
        res = float(resolution)
        if not (np.isfinite(res) and res > 0):
            raise MappingError(f"resolution must be > 0, got {resolution}")
        if bounds is None:
            omega = Cuboid.thesis_default()
        elif isinstance(bounds, Cuboid):
            omega = bounds
        else:
            try:
                lo, hi = bounds
            except (TypeError, ValueError) as exc:
                raise MappingError(f"bounds must be (lo, hi) 3-vectors or a Cuboid, got {bounds!r}") from exc
            omega = Cuboid(lo, hi)
        self._res = res
        self._omega = omega
        # voxels whose centre (k + 0.5) res lies in [lo, hi]
        self._kmin = np.ceil(omega.lo_array / res - 0.5 - 1e-9).astype(np.int64)
        self._kmax = np.floor(omega.hi_array / res - 0.5 + 1e-9).astype(np.int64)
        if np.any(self._kmax < self._kmin):
            raise MappingError(f"bounds {omega.lo}..{omega.hi} hold no voxel centre at resolution {res}")
        self._nb = ((self._kmax - self._kmin) >> rc.BLOCK_BITS) + 1
        if float(np.prod(self._nb.astype(np.float64))) > 2.0**62:
            raise MappingError("bounds too large for 63-bit block keys")
        self._params = params or OccupancyParams()
        self._q = self._params.quantised()
        cap = max(16, int(initial_blocks))
        self._blocks = np.full((cap, rc.BLOCK_VOXELS), rc.UNKNOWN, dtype=np.int16)
        self._bkeys = np.full(cap, -1, dtype=np.int64)
        self._block_slot = np.full(cap, -1, dtype=np.int32)
        tcap = 1 << int(np.ceil(np.log2(2 * cap)))
        self._tkeys = np.full(tcap, -1, dtype=np.int64)
        self._tvals = np.full(tcap, -1, dtype=np.int32)
        self._nblk = 0
        self._n_occ = 0
        self._n_free = 0
        self._scan_index = 0
        self._epoch = 0
        self._shared = False
        self._dist_offsets = {}
        self._last: ScanResult = _empty_result(0, 0, 0)
        # (scan index, keys (k, 3), occupied after (k,)) of the voxels whose occupied status each scan changed,
        # for the last OCCUPANCY_LOG_SCANS scans of this epoch: lets a collision checker that last read the map
        # several scans ago apply only what changed (a few hundred voxels a scan) instead of re-reading the map
        self._occ_log: deque = deque(maxlen=OCCUPANCY_LOG_SCANS)

    # ---------------------------------------------------------------- state
    def snapshot(self) -> MapSnapshot:
        """An immutable read-only view of the map as it is now (O(1); copy on the next write)."""
        self._shared = True
        return MapSnapshot(self)

    def _unshare(self):
        if self._shared:
            self._blocks = self._blocks.copy()
            self._bkeys = self._bkeys.copy()
            self._tkeys = self._tkeys.copy()
            self._tvals = self._tvals.copy()
            self._shared = False

    def _grow_blocks(self, need: int):
        cap = self._blocks.shape[0]
        new_cap = max(int(cap * 1.5) + 16, need)
        blocks = np.full((new_cap, rc.BLOCK_VOXELS), rc.UNKNOWN, dtype=np.int16)
        blocks[: self._nblk] = self._blocks[: self._nblk]
        bkeys = np.full(new_cap, -1, dtype=np.int64)
        bkeys[: self._nblk] = self._bkeys[: self._nblk]
        slot = np.full(new_cap, -1, dtype=np.int32)
        slot[:cap] = self._block_slot
        self._blocks, self._bkeys, self._block_slot = blocks, bkeys, slot
        self._shared = False

    def _grow_table(self, need_blocks: int):
        tcap = self._tkeys.shape[0]
        while tcap < 2 * need_blocks:
            tcap *= 2
        tkeys = np.full(tcap, -1, dtype=np.int64)
        tvals = np.full(tcap, -1, dtype=np.int32)
        rc.rehash(self._bkeys, self._nblk, tkeys, tvals)
        self._tkeys, self._tvals = tkeys, tvals
        self._shared = False

    # --------------------------------------------------------------- insert
    def insert_scan(self, points, origin, max_range: float = -1.0, clear_outside: bool = True) -> ScanResult:
        """Integrate one scan: rays from ``origin`` to each point (OctoMap's insertPointCloud).

        Parameters
        ----------
        points : (n, 3) float64
            End points in the world frame, metres. Non-finite rows are dropped and counted.
        origin : (3,) float64
            Sensor origin, metres.
        max_range : float
            Rays longer than this only clear free space up to ``max_range`` and mark
            nothing occupied; ≤ 0 means unlimited (OctoMap's -1).
        clear_outside : bool
            End points outside the domain are never marked occupied; with True their
            rays still clear free space up to where they leave Ω, with False they are ignored.

        Returns
        -------
        ScanResult

        Notes
        -----
        Coordinates are rounded to float32 first, as OctoMap's ``point3d`` does, so
        points on voxel boundaries get OctoMap's keys (queries round the same way).
        """
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise MappingError(f"points must be (n, 3), got {tuple(P.shape)}")
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise MappingError(f"origin must be a finite 3-vector, got {np.asarray(origin).tolist()}")
        n_points = int(P.shape[0])
        finite = np.isfinite(P).all(axis=1)
        n_nan = int(n_points - np.count_nonzero(finite))
        if n_nan:
            P = P[finite]
        self._scan_index += 1
        if P.shape[0] == 0:
            self._last = _empty_result(n_points, n_nan, self._scan_index)
            self._log_occupancy(self._last)
            return self._last
        # OctoMap converts to float32 point3d; doing the same keeps keys identical on boundaries
        P = P.astype(np.float32).astype(np.float64)
        o = o.astype(np.float32).astype(np.float64)
        res = self._res
        inv = 1.0 / res
        # ranges and truncated ends in float32, as OctoMap's computeUpdate does with point3d
        P32 = P.astype(np.float32)
        o32 = o.astype(np.float32)
        d32 = P32 - o32
        L = np.sqrt((d32[:, 0] * d32[:, 0] + d32[:, 1] * d32[:, 1] + d32[:, 2] * d32[:, 2]).astype(np.float64))
        if max_range is not None and max_range > 0:
            beyond = L > max_range
        else:
            beyond = np.zeros(P.shape[0], bool)
        ends = P.copy()
        if beyond.any():
            unit = d32[beyond] / L[beyond, None].astype(np.float32)
            ends[beyond] = (o32 + unit * np.float32(max_range)).astype(np.float64)
        kend = np.floor(P * inv).astype(np.int64)  # P is float32-exact already
        inside = np.all((kend >= self._kmin) & (kend <= self._kmax), axis=1)
        outside = ~beyond & ~inside
        end_occ = ~beyond & inside
        keep = np.ones(P.shape[0], bool) if clear_outside else ~outside
        ends = ends[keep]
        end_occ = np.ascontiguousarray(end_occ[keep])
        starts = self._clip_starts(o, ends)
        if starts is None:
            ends = ends[:0]
            end_occ = end_occ[:0]
            starts = ends
        else:
            valid = np.isfinite(starts[:, 0])
            if not valid.all():
                # rays that never enter the domain (origin outside); their end points are outside too
                starts, ends, end_occ = starts[valid], ends[valid], end_occ[valid]
        ends = np.ascontiguousarray(ends)
        starts = np.ascontiguousarray(starts)
        self._trace_and_apply(starts, ends, end_occ)
        keys, old, new = self._gather()
        self._last = ScanResult(
            n_points=n_points, n_nan=n_nan, n_outside=int(np.count_nonzero(outside)),
            n_beyond_range=int(np.count_nonzero(beyond)), n_occupied_hits=int(np.count_nonzero(end_occ)),
            n_updated=self._n_upd, changed_keys=_readonly(keys), old_states=_readonly(old),
            new_states=_readonly(new), scan_index=self._scan_index)
        self._log_occupancy(self._last)
        return self._last

    def _log_occupancy(self, r: ScanResult) -> None:
        occ = (r.old_states == OCCUPIED) != (r.new_states == OCCUPIED)
        self._occ_log.append((r.scan_index, _readonly(np.ascontiguousarray(r.changed_keys[occ])),
                              _readonly(np.ascontiguousarray(r.new_states[occ] == OCCUPIED))))

    def _clip_starts(self, o: np.ndarray, ends: np.ndarray):
        """Ray starts: the origin, or (origin outside the domain) the entry point into it."""
        lo = self._kmin * self._res
        hi = (self._kmax + 1) * self._res
        if np.all(o >= lo) and np.all(o < hi):
            return np.broadcast_to(o, ends.shape).copy()
        # slab method on the segments o -> end; NaN rows never enter
        d = ends - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        tmin = np.where(d == 0, np.where((o >= lo) & (o < hi), -np.inf, np.inf), np.minimum(t1, t2))
        tmax = np.where(d == 0, np.where((o >= lo) & (o < hi), np.inf, -np.inf), np.maximum(t1, t2))
        t_in = np.maximum(tmin.max(axis=1), 0.0)
        t_out = np.minimum(tmax.min(axis=1), 1.0)
        ok = t_in < t_out
        # nudge a hair inside so the entry voxel is the domain's
        t_start = t_in + 1e-9 * np.maximum(1.0, t_out - t_in)
        starts = o + d * t_start[:, None]
        starts[~ok] = np.nan
        return starts

    def _trace_and_apply(self, starts, ends, end_occ):
        self._unshare()
        n = ends.shape[0]
        res = self._res
        if n:
            seg = ends - starts
            max_len = float(np.sqrt(np.einsum("ij,ij->i", seg, seg)).max())
        else:
            max_len = 0.0
        lvox = int(np.ceil(max_len / res)) + 2
        max_new = 3 * (lvox // rc.BLOCK + 2) + 2  # blocks one ray can enter
        scap = max(64, min(self._blocks.shape[0], 4 * max_new))
        flags = np.zeros((scap, rc.BLOCK_VOXELS), dtype=np.uint8)
        slot_block = np.empty(scap, dtype=np.int32)
        nslot = np.zeros(1, np.int64)
        nblk = np.array([self._nblk], np.int64)
        half = float(np.float32(res * 0.5))
        first = 0
        while True:
            first = rc.trace_scan(starts, ends, end_occ, first, res, 1.0 / res, half, self._kmin, self._kmax,
                                  self._nb, self._tkeys, self._tvals, self._bkeys, nblk, self._blocks,
                                  self._block_slot, slot_block, nslot, flags, max_new)
            self._nblk = int(nblk[0])
            if first >= n:
                break
            need = self._nblk + max_new
            if need > self._blocks.shape[0]:
                self._grow_blocks(need)
            if need > self._tkeys.shape[0] // 2:
                self._grow_table(need)
            if int(nslot[0]) + max_new > flags.shape[0]:
                new_s = max(2 * flags.shape[0], int(nslot[0]) + max_new)
                f2 = np.zeros((new_s, rc.BLOCK_VOXELS), dtype=np.uint8)
                f2[: flags.shape[0]] = flags
                s2 = np.empty(new_s, dtype=np.int32)
                s2[: slot_block.shape[0]] = slot_block
                flags, slot_block = f2, s2
        hit, miss, lo, hi = self._q
        n_upd, n_chg, d_occ, d_free = rc.apply_scan(self._blocks, self._block_slot, slot_block, int(nslot[0]),
                                                    flags, hit, miss, lo, hi)
        self._n_occ += int(d_occ)
        self._n_free += int(d_free)
        self._n_upd = int(n_upd)
        self._pending = (slot_block, int(nslot[0]), flags, int(n_chg))

    def _gather(self):
        slot_block, nslot, flags, n_chg = self._pending
        self._pending = None
        return rc.gather_changed(self._bkeys, slot_block, nslot, flags, n_chg, self._kmin, self._nb, self._blocks)

    def clear(self):
        """Forget everything (e.g. after the SLAM map was rebuilt)."""
        self._unshare()
        self._blocks[: self._nblk] = rc.UNKNOWN
        self._bkeys[:] = -1
        self._tkeys[:] = -1
        self._tvals[:] = -1
        self._block_slot[:] = -1
        self._nblk = 0
        self._n_occ = 0
        self._n_free = 0
        self._epoch += 1
        self._last = _empty_result(0, 0, self._scan_index)
        self._occ_log = deque(maxlen=OCCUPANCY_LOG_SCANS)
