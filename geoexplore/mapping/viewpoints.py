"""Viewpoints for a frontier cluster, in the spirit of FUEL (Zhou et al. 2021, sec. IV-B).

Candidates are sampled on cylinders around the cluster's centroid; a candidate is
kept when it lies in known free space inside Ω with ``clearance`` to the nearest
obstacle voxel. Its yaw faces the centroid. Its gain is the number of the cluster's
unknown voxels (the unknown 6-neighbours of its frontier voxels) that project into
the camera image, within ``max_range``, with a line of sight through free space
(pinhole projection without lens distortion: a frustum test, not a render).
"""

from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import MappingError
from geoexplore.geometry import ARDRONE_FRONT, PinholeCamera
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.mapping.parallel import cuts, interleaved, n_parts, run_parts


@dataclass(frozen=True)
class Viewpoint:
    """A safe drone position with a yaw facing a frontier cluster.

    Attributes
    ----------
    position : (3,) float64
        Body origin in the world, metres.
    yaw : float
        Heading about world z, radians (body x towards the cluster).
    gain : int
        Unknown voxels of the cluster visible from here (information gain).
    """

    position: np.ndarray = field(repr=False)
    yaw: float
    gain: int

    def __post_init__(self):
        p = np.array(self.position, dtype=np.float64).reshape(3)
        p.flags.writeable = False
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "yaw", float(self.yaw))
        object.__setattr__(self, "gain", int(self.gain))

    @classmethod
    def _many(cls, positions: np.ndarray, yaws, gains) -> tuple:
        """Viewpoints from (k, 3) float64 positions (copied once, read-only), without a copy per row."""
        P = np.array(positions, dtype=np.float64).reshape(-1, 3)
        P.flags.writeable = False
        out = []
        for p, yaw, gain in zip(P, yaws, gains):
            v = object.__new__(cls)
            object.__setattr__(v, "position", p)
            object.__setattr__(v, "yaw", float(yaw))
            object.__setattr__(v, "gain", int(gain))
            out.append(v)
        return tuple(out)

    def T_world_body(self) -> np.ndarray:
        """(4, 4) pose with zero roll and pitch."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.position
        return T


@dataclass(frozen=True)
class ViewpointConfig:
    """Sampling and acceptance of viewpoints.

    Attributes
    ----------
    radii : tuple of float
        Horizontal distances from the centroid, metres.
    n_angles : int
        Candidates per circle.
    heights : tuple of float
        Vertical offsets from the centroid, metres.
    clearance : float
        Minimum distance to any obstacle voxel (the drone radius plus margin), metres.
    unknown_is_obstacle : bool
        Unknown voxels count as obstacles for the clearance (safe default).
    max_range : float
        Farthest unknown voxel that counts as seen, metres (depth of the useful frustum).
    min_gain : int
        Viewpoints seeing fewer unknown voxels are dropped.
    max_viewpoints : int
        Best viewpoints kept per cluster (by gain, descending).
    max_targets : int
        Unknown voxels sampled per cluster for the gain (evenly spread).
    """

    radii: tuple = (1.0, 1.8, 2.6)
    n_angles: int = 16
    heights: tuple = (0.0, -0.4, 0.4)
    clearance: float = 0.4
    unknown_is_obstacle: bool = True
    max_range: float = 5.0
    min_gain: int = 1
    max_viewpoints: int = 5
    max_targets: int = 64

    def __post_init__(self):
        if not self.radii or min(self.radii) <= 0:
            raise MappingError(f"viewpoint radii must be positive, got {self.radii}")
        if self.n_angles < 1 or self.max_viewpoints < 1 or self.max_targets < 1:
            raise MappingError("n_angles, max_viewpoints and max_targets must be >= 1")
        if self.clearance < 0 or self.max_range <= 0:
            raise MappingError(f"need clearance >= 0 and max_range > 0, got {self.clearance}, {self.max_range}")


def cluster_unknown_neighbours(view, keys: np.ndarray) -> np.ndarray:
    """(u, 3) int64 unique unknown 6-neighbours inside the domain of the voxels ``keys`` (k, 3)."""
    from geoexplore.mapping.frontier_kernels import lin_to_keys, unknown_neighbours

    K = np.ascontiguousarray(keys, dtype=np.int64)
    lin = np.unique(unknown_neighbours(K, view._kmin, view._kmax, view._nb, view._tkeys, view._tvals, view._blocks))
    return lin_to_keys(lin, view._kmin, view._kmax)


def candidate_positions(centroid: np.ndarray, config: ViewpointConfig) -> np.ndarray:
    """(c, 3) candidate positions on cylinders around ``centroid``, deterministic order."""
    ang = np.arange(config.n_angles) * (2.0 * np.pi / config.n_angles)
    r = np.asarray(config.radii, float)
    h = np.asarray(config.heights, float)
    R, A, H = np.meshgrid(r, ang, h, indexing="ij")
    off = np.stack([R * np.cos(A), R * np.sin(A), H], axis=-1).reshape(-1, 3)
    return centroid + off


def viewpoints_for_cluster(view, keys, config: ViewpointConfig | None = None, camera: PinholeCamera | None = None,
                           T_body_cam: np.ndarray | None = None) -> tuple:
    """Best viewpoints for one frontier cluster.

    Parameters
    ----------
    view : OccupancyMap or MapSnapshot
    keys : (k, 3) int64
        Global keys of the cluster's frontier voxels.
    config : ViewpointConfig
    camera : PinholeCamera
        Defaults to the AR.Drone front camera.
    T_body_cam : (4, 4) float64
        Camera mount; defaults to ``geoexplore.geometry.transforms.T_BODY_CAM``.

    Returns
    -------
    tuple of Viewpoint, best gain first (empty when no candidate is safe and sees anything).
    """
    return viewpoints_for_clusters(view, [keys], config, camera, T_body_cam)[0]


# what a row of each split kernel costs, µs (testworld replan bench; mapping.parallel.n_parts)
_CLUSTER_TARGETS_US = 120.0
_FRUSTUM_US = 0.6
_SELECT_US = 80.0

_NO_BITS = np.zeros(0, np.uint8)
_NO_BITS.flags.writeable = False


def _bits_or_empty(view) -> np.ndarray:
    """The view's free bit set, or an empty read-only array (a domain too big: walk the block hash)."""
    bits = view.free_bit_set()
    return _NO_BITS if bits is None else bits


def _cluster_targets(all_keys: np.ndarray, offsets: np.ndarray, max_targets: int, view):
    """:func:`~geoexplore.mapping.frontier_kernels.cluster_targets` with the clusters split over the
    kernel threads in contiguous runs of about equal voxel counts (the same arrays as one call)."""
    from geoexplore.mapping import frontier_kernels as fk

    args = (max_targets, view._kmin, view._kmax, view._nb, view._tkeys, view._tvals, view._blocks)
    b = cuts(np.diff(offsets), n_parts(offsets.shape[0] - 1, _CLUSTER_TARGETS_US))
    parts = run_parts(fk.cluster_targets, [(all_keys[offsets[a]:offsets[c]], offsets[a:c + 1] - offsets[a], *args)
                                           for a, c in zip(b[:-1], b[1:]) if c > a])
    if len(parts) == 1:
        return parts[0]
    base = np.cumsum([0] + [p[1][-1] for p in parts[:-1]])
    t_off = np.concatenate([[0]] + [p[1][1:] + s for p, s in zip(parts, base)]).astype(np.int64)
    return np.concatenate([p[0] for p in parts]), t_off


def viewpoints_for_clusters(view, keys_list, config: ViewpointConfig | None = None,
                            camera: PinholeCamera | None = None, T_body_cam: np.ndarray | None = None) -> list:
    """:func:`viewpoints_for_cluster` for many clusters at once (one pass of each kernel).

    Every candidate that is inside Ω and in known free space gets an upper bound of
    its gain (its targets inside the frustum, no line of sight). Per cluster the
    candidates are then evaluated best bound first (clearance, then the exact gain by
    ray casting) until the best ``max_viewpoints`` are certain: the result is the
    same as evaluating every candidate, at a fraction of the ray casts.

    Returns a list with one tuple of Viewpoint per cluster, in the order given.
    """
    from geoexplore.mapping import frontier_kernels as fk

    cfg = config or ViewpointConfig()
    cam = camera or ARDRONE_FRONT
    Tbc = T_BODY_CAM if T_body_cam is None else np.asarray(T_body_cam, float)
    out = [()] * len(keys_list)
    res = view.resolution
    keys_list = [np.asarray(k, dtype=np.int64).reshape(-1, 3) for k in keys_list]
    if not keys_list:
        return out
    sizes = np.array([k.shape[0] for k in keys_list], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    all_keys = np.ascontiguousarray(np.concatenate(keys_list))
    tk, t_off = _cluster_targets(all_keys, offsets, int(cfg.max_targets), view)
    # clusters without an unknown neighbour have no viewpoint
    live = np.flatnonzero(np.diff(t_off) > 0)
    if live.size == 0:
        return out
    t_off = np.concatenate([[0], t_off[live + 1]]).astype(np.int64)
    targets = np.ascontiguousarray((tk + 0.5) * res)
    centroids = np.add.reduceat((all_keys + 0.5) * res, offsets[live], axis=0) / sizes[live, None]
    base = candidate_positions(np.zeros(3), cfg)
    cand = (centroids[:, None, :] + base[None, :, :]).reshape(-1, 3)
    owner = np.repeat(np.arange(live.size), base.shape[0])
    margin = min(cfg.clearance, 0.49 * float(view.domain.size.min()))
    lo = view._kmin * res + margin
    hi = (view._kmax + 1) * res - margin
    keep = np.all((cand >= lo) & (cand <= hi), axis=1)
    cand, owner = cand[keep], owner[keep]
    keep = view.state_at(cand) == 0 if cand.shape[0] else np.zeros(0, bool)
    cand, owner = np.ascontiguousarray(cand[keep]), owner[keep]
    if cand.shape[0] == 0:
        return out
    yaw = np.arctan2(centroids[owner, 1] - cand[:, 1], centroids[owner, 0] - cand[:, 0])
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], dtype=np.float64)
    R_bc = np.ascontiguousarray(Tbc[:3, :3])
    t_bc = np.ascontiguousarray(Tbc[:3, 3])
    t_lo = np.ascontiguousarray(t_off[owner])
    t_hi = np.ascontiguousarray(t_off[owner + 1])
    bound = interleaved(fk.frustum_counts, (cand, yaw, t_lo, t_hi), (targets, R_bc, t_bc, intr, float(cfg.max_range)),
                        _FRUSTUM_US)
    near = np.linalg.norm(cand - centroids[owner], axis=1)
    idx = np.arange(cand.shape[0])
    by_bound = np.lexsort((idx, near, -bound, owner))
    group_start = np.searchsorted(owner[by_bound], np.arange(live.size + 1), side="left").astype(np.int64)
    if cfg.clearance > 0:
        off, lb = view._offsets(cfg.clearance)
    else:
        off, lb = np.zeros((0, 3), np.int64), np.zeros(0)
    tail = (bound, cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, float(cfg.max_range), res, view._kmin,
            view._kmax, view._nb, view._tkeys, view._tvals, view._blocks, _bits_or_empty(view), off, lb,
            bool(cfg.unknown_is_obstacle), float(cfg.clearance), int(cfg.max_viewpoints), int(cfg.min_gain))
    # clusters are independent: contiguous runs of them per thread, each part's gains -1 outside its clusters
    b = cuts(np.diff(group_start), n_parts(live.size, _SELECT_US))
    gain = np.maximum.reduce(run_parts(fk.select_viewpoints, [(by_bound, group_start[a:c + 1], *tail)
                                                              for a, c in zip(b[:-1], b[1:]) if c > a]))
    # per cluster: best gain first; ties nearer to the centroid, then sampling order (deterministic)
    order = np.lexsort((idx, near, -gain, owner))
    order = order[gain[order] >= max(cfg.min_gain, 0)]
    own_sorted = owner[order]
    starts = np.searchsorted(own_sorted, np.arange(live.size), side="left")
    ends = np.searchsorted(own_sorted, np.arange(live.size), side="right")
    for j, ci in enumerate(live.tolist()):
        sel = order[starts[j]:min(ends[j], starts[j] + cfg.max_viewpoints)]
        out[ci] = Viewpoint._many(cand[sel], yaw[sel], gain[sel])
    return out
