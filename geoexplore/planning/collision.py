"""Collision checking for the planner: the drone's body sphere against the occupancy map, with fcl.

The occupied voxels live in fcl OcTrees, one per chunk of 32³ voxels (3.2 m at 0.1 m),
built from OctoMap's binary node stream (:func:`geoexplore.mapping.octomap_bt.encode_tree`,
pruned, so a wall is a few large nodes). Testing the body sphere of radius r against the
occupied nodes is the same test as the centre point against the voxels inflated by r (their
Minkowski sum), so no inflated geometry is stored. The trees are kept between replans and
updated incrementally: :meth:`CollisionChecker.update` applies the occupancy changes the map
logged since the last update (or, without a log, diffs the map's occupied set against the
cached one) and rebuilds only the chunks whose voxels changed, lazily, when a query first
reaches them (a scan touches many chunks; a replan queries few). (One fcl box per voxel in a
broadphase manager was tried first: near walls the body's AABB overlaps dozens of boxes and
each pair costs a Python callback, about 75 µs per query against about 10 µs for an OcTree.)

A conservative "near an obstacle" grid over Ω (one cell per voxel; 2³ voxels in a very large Ω)
sits in front of fcl: a state whose cell is unmarked cannot touch any occupied voxel, so only
marked states pay for an fcl query. Cells are marked by every occupied voxel whose inflated box reaches them
and are never unmarked when a voxel is freed (stale marks cost time, not correctness) until the
grid is rebuilt after many removals.

Unknown space
-------------
With ``unknown_is_obstacle=True`` (the default), a body whose centre or surface (14 probe points
at ``unknown_clearance``, default the radius) lies in an *unknown* voxel is invalid when it lies
within ``unknown_horizon`` metres of the drone; beyond the horizon planning is
optimistic, because the path is replanned as soon as the camera has seen that space (see
:mod:`geoexplore.planning.policies`). ``unknown_horizon=None`` makes unknown space an obstacle
everywhere. The ball of radius ``radius`` around the drone's own position is always free:
the drone is in it. Near the drone, then, only space the map has observed as free is flown.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import PlanningError, require
from geoexplore.geometry.checks import as_points
from geoexplore.geometry.cuboid import Cuboid
from geoexplore.planning._kernels import NEEDS_FCL, VALID, mark_near, prefilter_segment

log = logging.getLogger(__name__)

_CHUNK_BITS = 5  # chunks of 2^5 = 32 voxels per axis
_OCTO_OFFSET = 1 << 15  # OctoMap keys are voxel indices + 2^15 (16-bit)
_MAX_WINDOW = 8_000_000  # voxels in the dense unknown-space window (8 MB of bools)
_MAX_NEAR_CELLS = 16_000_000  # beyond this the near-obstacle grid uses cells of 2³ voxels


@dataclass(frozen=True)
class CollisionConfig:
    """Collision checking parameters.

    Attributes
    ----------
    radius : float
        Radius of the drone's body sphere, metres (default 0.25, as the simulator's bumper).
    check_resolution : float
        Spacing of the states tested along a motion, metres (0.1 m, not OMPL's 1 % of the extent).
    unknown_is_obstacle : bool
        Treat unknown voxels as obstacles (within ``unknown_horizon`` of the drone).
    unknown_horizon : float or None
        Distance from the drone within which unknown space blocks, metres; None = everywhere.
    unknown_clearance : float
        Within the horizon, the voxels at the body centre and at 14 points on a sphere of this
        radius around it (the 6 axis and 8 diagonal directions) must all be known, metres.
        Default: the body radius. 0 tests the centre only (for very sparse monocular maps).
        Probe points within ``radius + unknown_clearance`` of the drone are exempt: its forward
        camera cannot see beside or above its own position.
    """

    radius: float = 0.25
    check_resolution: float = 0.1
    unknown_is_obstacle: bool = True
    unknown_horizon: float | None = 2.0
    unknown_clearance: float | None = None  # None: the body radius

    def __post_init__(self):
        if not self.radius > 0:
            raise PlanningError(f"radius must be > 0, got {self.radius}")
        if not self.check_resolution > 0:
            raise PlanningError(f"check_resolution must be > 0, got {self.check_resolution}")
        if self.unknown_clearance is not None and not self.unknown_clearance >= 0:
            raise PlanningError(f"unknown_clearance must be >= 0, got {self.unknown_clearance}")
        if self.unknown_horizon is not None and not self.unknown_horizon >= 0:
            raise PlanningError(f"unknown_horizon must be >= 0 or None, got {self.unknown_horizon}")


def _pack_chunked(idx: np.ndarray) -> np.ndarray:
    """(k, 3) voxel indices in [-2^15, 2^15) -> (k,) int64 keys ordered by chunk, then by (x, y, z) in the chunk.

    Bits: chunk x, y, z (11 each), then the index inside the chunk x, y, z (5 each). The sorted keys of
    the occupied voxels are so grouped by chunk: a chunk's voxels are one ``searchsorted`` range.
    """
    u = idx.astype(np.int64) + _OCTO_OFFSET
    c = u >> _CHUNK_BITS
    w = u & ((1 << _CHUNK_BITS) - 1)
    return ((c[:, 0] << 38) | (c[:, 1] << 27) | (c[:, 2] << 16)
            | (w[:, 0] << 10) | (w[:, 1] << 5) | w[:, 2])


def _unpack_chunked(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_pack_chunked`: (k,) int64 -> (k, 3) int64 voxel indices."""
    c11, w5 = (1 << 11) - 1, (1 << _CHUNK_BITS) - 1
    c = np.stack([(keys >> 38) & c11, (keys >> 27) & c11, (keys >> 16) & c11], axis=1)
    w = np.stack([(keys >> 10) & w5, (keys >> 5) & w5, keys & w5], axis=1)
    return (c << _CHUNK_BITS) + w - _OCTO_OFFSET


def _chunk_of(keys: np.ndarray) -> np.ndarray:
    """Chunk part of :func:`_pack_chunked` keys (a key's chunk is ``(key >> 15) << 15``)."""
    return keys >> 15


def _in_sorted(sorted_keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(m,) bool: each of ``q`` is in the sorted array ``sorted_keys``."""
    if sorted_keys.size == 0 or q.size == 0:
        return np.zeros(q.shape, bool)
    pos = np.minimum(np.searchsorted(sorted_keys, q), sorted_keys.size - 1)
    return sorted_keys[pos] == q


class CollisionChecker:
    """Validity of body positions and straight motions against a map snapshot.

    The checker holds the fcl structures (its evolving state) and is bound to one map view and
    drone position at a time by :meth:`update`; call it once per replan.

    Parameters
    ----------
    omega : Cuboid
        The constraint cuboid; the whole body sphere must stay inside it.
    config : CollisionConfig
    """

    def __init__(self, omega: Cuboid, config: CollisionConfig | None = None):
        self._fcl = require("fcl", "python-fcl")
        self.config = config or CollisionConfig()
        self.omega = omega
        self.inner = _shrunk_or_fail(omega, self.config.radius)
        self._lo = self.inner.lo_array
        self._hi = self.inner.hi_array
        self._lo_t, self._hi_t = self.inner.lo, self.inner.hi
        self._body = self._fcl.CollisionObject(self._fcl.Sphere(self.config.radius), self._fcl.Transform())
        self._request = self._fcl.CollisionRequest()
        # sorted _pack_chunked keys of the occupied voxels in the trees (grouped by chunk)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sticky = np.zeros(0, dtype=np.int64)  # sorted keys that stay obstacles whatever the map says
        self._chunks: dict[tuple, object] = {}  # chunk index -> fcl CollisionObject(OcTree)
        self._dirty: set = set()  # chunks whose voxels changed since their tree was built
        self._chunk_m = None  # chunk edge, metres
        self._resolution = None
        self._map = None
        self._map_version = None
        self._map_epoch = None
        self._drone = np.full(3, np.nan)
        self._near = None  # (nx, ny, nz) bool: cell may be within the radius of an occupied voxel
        self._stale = 0  # voxels freed since the grid was last rebuilt
        self.stats = {"added": 0, "removed": 0, "boxes": 0}
        rc = self.config.radius if self.config.unknown_clearance is None else self.config.unknown_clearance
        g = (-1.0, 1.0)
        dirs = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
        dirs += [(x / 3**0.5, y / 3**0.5, z / 3**0.5) for x in g for y in g for z in g]
        self._probes = np.vstack([np.zeros((1, 3)), rc * np.array(dirs)]) if rc > 0 else np.zeros((1, 3))
        # probes within radius + clearance of the drone are not tested: its forward camera never sees
        # beside or above its own position, so without this it could never leave a fresh start
        self._probe_exempt2 = (self.config.radius + rc) ** 2

    # ------------------------------------------------------------------ map binding
    def update(self, map_view, drone_position, map_version=None) -> CollisionChecker:
        """Bind to ``map_view`` and the drone's position; sync the fcl boxes with its occupied voxels.

        Parameters
        ----------
        map_view : object
            Occupancy map or its snapshot (``occupied_centers()``, ``state_at(points)``, ``resolution``).
        drone_position : (3,) float64
            Where the drone is now (centre of the unknown horizon), metres.
        map_version : int, optional
            A number that changes whenever the map changes (its scan count); when given and equal
            to the last one, nothing is re-read; when it is the map's scan count and the map logs its
            occupancy changes (``occupancy_changes``, an ``OccupancyMap`` or its snapshot) back to
            the last version, only those voxels are applied (else, for the next version, the
            ``last_scan`` change record; else the whole occupied set is diffed).
        """
        p = np.asarray(drone_position, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            raise PlanningError(f"drone_position must be finite, got {p}")
        self._drone = p
        prev = self._map_version
        epoch = getattr(map_view, "epoch", None)
        if epoch != self._map_epoch:
            prev = None  # the map was cleared: its change records do not lead from the cached set
        same = map_version is not None and map_version == prev
        self._map, self._map_version, self._map_epoch = map_view, map_version, epoch
        if same:
            self._bind_unknown()
            return self
        res = float(map_view.resolution)
        if self._resolution is None:
            self._resolution = res
            self._chunk_m = res * (1 << _CHUNK_BITS)
            # near-obstacle grid aligned with the voxel keys: one cell per voxel, or 2³ voxels in a large Ω
            self._near_lo = np.floor(self.omega.lo_array / res).astype(np.int64)
            span = np.floor(self.omega.hi_array / res).astype(np.int64) - self._near_lo + 1
            self._cell_voxels = 1 if float(np.prod(span.astype(np.float64))) <= _MAX_NEAR_CELLS else 2
            shape = -(-span // self._cell_voxels)
            self._near = np.zeros(tuple(int(v) for v in shape), dtype=bool)
        elif abs(res - self._resolution) > 1e-12:
            raise PlanningError(f"map resolution changed from {self._resolution} to {res}")
        last = getattr(map_view, "last_scan", None)
        log_ = None
        if (prev is not None and map_version is not None and hasattr(map_view, "occupancy_changes")
                and getattr(map_view, "scan_count", None) == map_version):
            log_ = map_view.occupancy_changes(prev)
        if log_ is not None:
            # the scans since the last update, from the map's log: apply their changes, do not re-read the map
            ck, occ = log_
            self._apply_changes(np.asarray(ck, dtype=np.int64).reshape(-1, 3), np.asarray(occ, dtype=bool))
        elif (prev is not None and map_version == prev + 1 and last is not None
                and getattr(last, "scan_index", None) == map_version):
            # exactly one scan since the last update: apply its changes instead of re-reading the map
            ck = np.asarray(last.changed_keys, dtype=np.int64).reshape(-1, 3)
            old, now = np.asarray(last.old_states), np.asarray(last.new_states)
            sel = (now == 1) | ((old == 1) & (now != 1))
            self._apply_changes(ck[sel], now[sel] == 1)
        elif hasattr(map_view, "occupied_keys"):  # integer keys: no rounding of centres
            self._sync_occupied(np.asarray(map_view.occupied_keys(), dtype=np.int64).reshape(-1, 3))
        else:
            idx = np.floor(np.asarray(map_view.occupied_centers(), dtype=np.float64).reshape(-1, 3) / res)
            self._sync_occupied(idx.astype(np.int64))
        self._bind_unknown()
        return self

    def add_obstacles(self, keys) -> int:
        """Voxels (k, 3) int that block from now on, whatever the map later says of them.

        For structure the map is known to lose: in slam mode, the voxels of well-observed SLAM
        landmarks (thin rails give few points, and free-space rays to the wall behind them clear
        their voxels). Keys already added are ignored; returns how many are new.
        """
        idx = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        if not len(idx):
            return 0
        if idx.min() < -_OCTO_OFFSET or idx.max() >= _OCTO_OFFSET:
            raise PlanningError("obstacle voxel index out of OctoMap's 16-bit key range")
        if self._resolution is None:
            raise PlanningError("add_obstacles needs a bound map: call update() first")
        ck = np.unique(_pack_chunked(idx))
        ck = ck[~_in_sorted(self._sticky, ck)]
        if len(ck):
            self._sticky = np.union1d(self._sticky, ck)
            new = ck[~_in_sorted(self._keys, ck)]
            if len(new):
                self._sync_occupied(gone=np.zeros(0, dtype=np.int64), new=new)
        return int(len(ck))

    def _apply_changes(self, keys: np.ndarray, occupied: np.ndarray) -> None:
        """Apply occupancy changes in order: voxel ``keys[i]`` (k, 3) became occupied (``occupied[i]``) or not.

        A voxel listed more than once ends with its last row's status.
        """
        if len(keys) and (keys.min() < -_OCTO_OFFSET or keys.max() >= _OCTO_OFFSET):
            raise PlanningError("occupied voxel index out of OctoMap's 16-bit key range")
        ck = _pack_chunked(keys)
        # the last row of each key: a stable sort keeps the scan order among equal keys
        order = np.argsort(ck, kind="stable")
        ck, occ = ck[order], occupied[order]
        last = np.ones(ck.size, bool)
        last[:-1] = ck[1:] != ck[:-1]
        ck, occ = ck[last], occ[last]
        have = _in_sorted(self._keys, ck)
        gone = ck[~occ & have]
        self._sync_occupied(gone=gone[~_in_sorted(self._sticky, gone)], new=ck[occ & ~have])

    def _sync_occupied(self, idx: np.ndarray | None = None, gone=None, new=None) -> None:
        """Make the chunk trees match the occupied voxel indices ``idx`` (k, 3) int64 (k = floor(x / res)),
        or remove the sorted keys ``gone`` from the cached set and add the sorted keys ``new``
        (:func:`_pack_chunked`; ``gone`` all cached, ``new`` none)."""
        if idx is not None:
            if len(idx) and (idx.min() < -_OCTO_OFFSET or idx.max() >= _OCTO_OFFSET):
                raise PlanningError(f"occupied voxel index out of OctoMap's 16-bit key range: "
                                    f"{idx.min()}..{idx.max()}")
            keys = np.sort(_pack_chunked(idx)) if len(idx) else np.zeros(0, dtype=np.int64)  # map keys are unique
            if len(self._sticky):
                keys = np.union1d(keys, self._sticky)
            gone = self._keys[~_in_sorted(keys, self._keys)]
            new = keys[~_in_sorted(self._keys, keys)]
        else:
            keys = self._keys
            if len(gone):
                keep = np.ones(keys.size, bool)
                keep[np.searchsorted(keys, gone)] = False
                keys = keys[keep]
            if len(new):
                keys = np.insert(keys, np.searchsorted(keys, new), new)  # stays sorted: new is sorted
        changed = np.concatenate([gone, new])
        if len(changed):
            for ck in np.unique(_chunk_of(changed)).tolist():
                cidx = tuple(int(v) for v in (_unpack_chunked(np.array([ck << 15]))[0] >> _CHUNK_BITS))
                self._chunks.pop(cidx, None)
                self._dirty.add(cidx)  # rebuilt when a query first reaches it
        self._keys = keys
        self._stale += len(gone)
        if self._stale > max(1000, len(keys) // 4):
            self._near[...] = False
            self._mark(_unpack_chunked(keys))
            self._stale = 0
        elif len(new):
            self._mark(_unpack_chunked(new))
        self.stats = {"added": int(len(new)), "removed": int(len(gone)), "occupied": int(len(keys)),
                      "chunks_built": len(self._chunks), "chunks_dirty": len(self._dirty)}

    def _mark(self, idx: np.ndarray) -> None:
        """Mark the near-obstacle cells of the occupied voxels ``idx`` (k, 3) (see :func:`mark_near`)."""
        if len(idx):
            mark_near(self._near, self._near_lo, self._cell_voxels, np.ascontiguousarray(idx, dtype=np.int64),
                      self.config.radius / self._resolution)

    def _bind_unknown(self) -> None:
        """Fetch the map's states around the drone as a dense bool grid (True = unknown) for the kernel."""
        cfg, res = self.config, self._resolution
        if not cfg.unknown_is_obstacle:
            self._unk, self._unk_lo = np.zeros((1, 1, 1), dtype=bool), np.zeros(3, dtype=np.int64)
            return
        if cfg.unknown_horizon is None:
            lo, hi = self.omega.lo_array, self.omega.hi_array
        else:
            m = cfg.unknown_horizon + float(np.abs(self._probes).max()) + res  # probes reach past the horizon
            lo = np.maximum(self._drone - m, self.omega.lo_array)
            hi = np.minimum(self._drone + m, self.omega.hi_array)
        klo = np.floor(lo / res).astype(np.int64)
        khi = np.floor(hi / res).astype(np.int64)
        shape = tuple(int(v) for v in np.maximum(khi - klo + 1, 1))
        if int(np.prod(shape)) > _MAX_WINDOW:
            raise PlanningError(f"unknown-space window of {shape} voxels is too large: set unknown_horizon "
                                f"(metres) instead of None for an Ω of {tuple(self.omega.size)} m")
        if hasattr(self._map, "dense_window"):
            klo, states = self._map.dense_window(lo, hi)
        else:
            g = [np.arange(klo[a], klo[a] + shape[a]) for a in range(3)]
            K = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
            states = np.asarray(self._map.state_at((K + 0.5) * res)).reshape(shape)
        self._unk = np.ascontiguousarray(np.asarray(states) == -1)
        self._unk_lo = np.asarray(klo, dtype=np.int64)

    def _prefilter(self, p: np.ndarray, q: np.ndarray):
        cfg = self.config
        h = cfg.unknown_horizon
        return prefilter_segment(p, q, cfg.check_resolution, self._lo, self._hi, self._near, self._near_lo,
                                 self._cell_voxels, self._unk, self._unk_lo, 1.0 / self._resolution,
                                 cfg.unknown_is_obstacle, h is None, self._drone, cfg.radius**2,
                                 0.0 if h is None else h * h, self._probes, self._probe_exempt2)

    # ------------------------------------------------------------------ fcl
    def _build_chunk(self, cidx: tuple):
        """The fcl OcTree of chunk ``cidx`` from the cached occupied keys (None when it has none)."""
        self._dirty.discard(cidx)
        first = int(_pack_chunked(np.array([cidx], dtype=np.int64) << _CHUNK_BITS)[0])  # its voxel (0, 0, 0)
        lo, hi = np.searchsorted(self._keys, first), np.searchsorted(self._keys, first + (1 << 15))
        if hi == lo:
            return None
        from geoexplore.mapping.octomap_bt import encode_tree

        members = _unpack_chunked(self._keys[lo:hi])
        _, data = encode_tree(members + _OCTO_OFFSET, np.ones(len(members), dtype=bool))
        # python-fcl converts the stream through vector<char>: it needs signed byte values
        tree = self._fcl.OcTree(self._resolution, np.frombuffer(data, dtype=np.int8).tolist())
        obj = self._fcl.CollisionObject(tree, self._fcl.Transform())
        self._chunks[cidx] = obj
        self.stats["chunk_builds"] = self.stats.get("chunk_builds", 0) + 1
        return obj

    def _chunks_near(self, lo, hi):
        h = self._chunk_m
        a = np.floor(np.asarray(lo) / h).astype(np.int64)
        b = np.floor(np.asarray(hi) / h).astype(np.int64)
        for i in range(a[0], b[0] + 1):
            for j in range(a[1], b[1] + 1):
                for k in range(a[2], b[2] + 1):
                    c = (i, j, k)
                    obj = self._chunks.get(c)
                    if obj is None and c in self._dirty:
                        obj = self._build_chunk(c)
                    if obj is not None:
                        yield obj

    def _collides(self, body, lo, hi) -> bool:
        for obj in self._chunks_near(lo, hi):
            if self._fcl.collide(body, obj, self._request, self._fcl.CollisionResult()):
                return True
        return False

    def _hits_occupied(self, p: np.ndarray, radius: float | None = None) -> bool:
        """fcl: does the body sphere (of ``radius``, default the configured one) at ``p`` (3,)
        touch an occupied voxel?"""
        if radius is None:
            r, body = self.config.radius, self._body
            body.setTranslation(p)
        else:
            r, body = radius, self._fcl.CollisionObject(self._fcl.Sphere(radius), self._fcl.Transform(p))
        return self._collides(body, p - r, p + r)

    def _sweep_hits_occupied(self, a: np.ndarray, b: np.ndarray, radius: float | None = None) -> bool:
        """fcl: does the body (of ``radius``, default the configured one) swept from ``a`` to ``b``
        (a capsule) touch an occupied voxel?"""
        d = b - a
        L = float(np.sqrt(d @ d))
        if L < 1e-9:
            return self._hits_occupied(a, radius)
        r = self.config.radius if radius is None else radius
        z = d / L
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.sqrt(x @ x)
        R = np.stack([x, np.cross(z, x), z], axis=1)  # capsule axis (local z) along the motion
        cap = self._fcl.CollisionObject(self._fcl.Capsule(r, L), self._fcl.Transform(R, 0.5 * (a + b)))
        return self._collides(cap, np.minimum(a, b) - r, np.maximum(a, b) + r)

    # ------------------------------------------------------------------ queries
    def _require_bound(self):
        if self._map is None:
            raise PlanningError("CollisionChecker.update(map, drone_position) must be called before queries")

    def is_state_valid(self, p) -> bool:
        """True when a body centred at ``p`` (3,) is inside Ω (shrunk by the radius), clear of every
        occupied voxel by the radius, and allowed by the unknown-space rule."""
        self._require_bound()
        p = np.array(p, dtype=np.float64).reshape(3)
        status = self._prefilter(p, p)[0]
        if status == NEEDS_FCL:
            return not self._hits_occupied(p)
        return status == VALID

    def are_states_valid(self, points) -> np.ndarray:
        """(n,) bool: :meth:`is_state_valid` of each row of ``points`` (n, 3)."""
        P = as_points(points, "points", allow_empty=True)
        return np.array([self.is_state_valid(p) for p in P], dtype=bool)

    def motion_samples(self, p, q) -> np.ndarray:
        """(m, 3) states along the segment p -> q, at most ``check_resolution`` apart, both ends included."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        q = np.asarray(q, dtype=np.float64).reshape(3)
        d = q - p
        n = max(1, int(np.ceil(np.sqrt(d @ d) / self.config.check_resolution)))
        return p + np.linspace(0.0, 1.0, n + 1)[:, None] * d

    def is_motion_valid(self, p, q) -> bool:
        """True when the body can move straight from ``p`` to ``q`` (3,).

        The states :meth:`motion_samples` gives (0.1 m apart) are tested against Ω and the unknown
        rule, and against the near-obstacle grid, in one numba pass. Where the grid cannot clear
        them, fcl tests the body *swept* over that span (a capsule), which is stricter than
        testing the samples: every sample of a valid motion is a valid state.
        """
        self._require_bound()
        p = np.array(p, dtype=np.float64).reshape(3)
        q = np.array(q, dtype=np.float64).reshape(3)
        status, first, last, n = self._prefilter(p, q)
        if status != NEEDS_FCL:
            return status == VALID
        d = q - p
        a = p + (first / (n - 1)) * d if n > 1 else p
        b = p + (last / (n - 1)) * d if n > 1 else p
        return not self._sweep_hits_occupied(a, b)

    def is_path_valid(self, waypoints) -> bool:
        """True when every segment of ``waypoints`` (k, 3) is a valid motion."""
        W = as_points(waypoints, "waypoints")
        return all(self.is_motion_valid(a, b) for a, b in zip(W[:-1], W[1:]))

    def is_path_clear(self, waypoints, radius: float) -> bool:
        """True when a body of ``radius`` metres (at most the configured one) swept along
        ``waypoints`` (k, 3) stays inside Ω and touches no occupied voxel.

        fcl alone, without the unknown-space rule: for a path the drone is already flying and
        cannot turn off, where the configured radius may hold a comfort margin on top of the body.
        """
        self._require_bound()
        W = as_points(waypoints, "waypoints")
        if not 0 < radius <= self.config.radius:
            raise PlanningError(f"radius must be in (0, {self.config.radius}], got {radius}")
        if not self.omega.contains(W, margin=radius).all():  # Ω is convex: the segments stay in too
            return False
        return not any(self._sweep_hits_occupied(a, b, radius) for a, b in zip(W[:-1], W[1:]))

    def nearest_valid(self, p, max_distance: float = 0.6) -> np.ndarray | None:
        """A valid state near ``p`` (3,) within ``max_distance`` (nearest first, deterministic), or None.

        Used to step a start that sits in an inflated obstacle (noisy map points next to the drone)
        out to free space; None when there is none.
        """
        p = np.asarray(p, dtype=np.float64).reshape(3)
        g = (-1, 0, 1)
        dirs = np.array([(x, y, z) for x in g for y in g for z in g if (x, y, z) != (0, 0, 0)], dtype=np.float64)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        step = self.config.check_resolution
        for r in np.arange(step, max_distance + 1e-9, step):
            cand = p + r * dirs
            ok = self.are_states_valid(cand)
            if ok.any():
                return cand[int(np.flatnonzero(ok)[0])]
        return None


def _shrunk_or_fail(omega: Cuboid, radius: float) -> Cuboid:
    if not isinstance(omega, Cuboid):
        raise PlanningError(f"omega must be a Cuboid, got {type(omega).__name__}")
    if np.any(omega.size <= 2 * radius):
        raise PlanningError(f"omega {omega.lo}..{omega.hi} is too small for a body of radius {radius}")
    return omega.shrunk(radius)
