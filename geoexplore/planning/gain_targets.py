"""The targets of the ``gain`` policy's visible gain: the surface of the unexplored space.

The unknown 6-neighbours inside Ω of the frontier voxels, sampled evenly in key order, with
everything the gain kernels (:mod:`geoexplore.mapping.gain_cells`,
:func:`geoexplore.mapping.raycast.view_gains`) need beside them. One set per planner snapshot
serves both the viewpoints' gains and the look schedule (:mod:`geoexplore.planning.look`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoexplore.planning.snapshot import PlannerSnapshot


@dataclass(frozen=True)
class GainTargets:
    """Attributes
    ----------
    points : (m, 3) float64
        The sampled targets (voxel centres), metres.
    scale : float
        How many targets each sampled one stands for.
    tail : tuple
        The kernels' camera mount (R_bc, t_bc), intrinsics, range (metres) and map domain arguments.
    bits : ndarray or None
        The map's free bit set; None for a domain too big for one (then only ``view_gains`` applies).
    cell : float
        Side of the xy columns of ``binned``, metres.
    binned : tuple or None
        :func:`~geoexplore.mapping.gain_cells.bin_targets_xy` of ``points`` (with ``bits``).
    """

    points: np.ndarray
    scale: float
    tail: tuple
    bits: np.ndarray | None
    cell: float
    binned: tuple | None


def view_range_for(snapshot: PlannerSnapshot, view_range: float | None) -> float:
    """Sensor depth of the gain, metres: ``view_range``, or a quarter of Ω's larger horizontal side
    within [5, 10] m (the viewpoint layer's range in the built-in worlds: 5 m indoors, 10 m in a 60 m Ω)."""
    if view_range is not None:
        return float(view_range)
    return float(np.clip(0.25 * max(snapshot.omega.size[0], snapshot.omega.size[1]), 5.0, 10.0))


def gain_targets(snapshot: PlannerSnapshot, max_targets: int, view_range: float | None = None,
                 camera=None) -> GainTargets | None:
    """The visible gain's targets of a snapshot, or None when it has no frontier or no unknown neighbour.

    Parameters
    ----------
    max_targets : int
        Targets sampled at most (``PolicyConfig.visible_targets``).
    view_range : float or None
        Metres (:func:`view_range_for`).
    camera : PinholeCamera or None
        The drone's camera (None: the AR.Drone front camera), mounted as ``T_BODY_CAM``.
    """
    from geoexplore.geometry import ARDRONE_FRONT
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.mapping import frontier_kernels as fk
    from geoexplore.mapping.gain_cells import bin_targets_xy

    view = snapshot.map
    keys = [np.asarray(f.keys, dtype=np.int64).reshape(-1, 3) for f in snapshot.frontiers]
    if not keys:
        return None
    # Only a sample of ``max_targets`` targets is ray cast, so a sample of the frontier voxels
    # (4x that many, evenly in key order) is expanded; the target count is scaled back to all of them.
    K = np.concatenate(keys)
    n_all = len(K)
    if n_all > 4 * max_targets:
        # one copy of every key and a gather beat slicing each of hundreds of frontiers (0.4 against 2.9 ms)
        K = K[np.linspace(0, n_all - 1, 4 * max_targets).round().astype(np.int64)]
    res = float(view.resolution)
    lo = np.asarray(snapshot.omega.lo, dtype=np.float64)
    hi = np.asarray(snapshot.omega.hi, dtype=np.float64)
    # the distinct unknown neighbours inside Ω in (x, y, z) order: one kernel, then a sort of their codes
    shape = view._kmax - view._kmin + 1
    bits = view.free_bit_set()  # None for a domain too big for dense bit sets
    small = bits is not None
    seen = np.zeros((int(np.prod(shape)) + 7) >> 3 if small else 0, np.uint8)
    code = fk.unknown_face_neighbours(np.ascontiguousarray(K), lo, hi, res, view._kmin, view._kmax, view._nb,
                                      view._tkeys, view._tvals, view._blocks, seen)
    code = np.sort(code) if small else np.unique(code)
    if len(code) == 0:
        return None
    nyz = int(shape[1] * shape[2])
    nb = np.stack([code // nyz, (code // int(shape[2])) % int(shape[1]), code % int(shape[2])], axis=1)
    nb += view._kmin
    total = len(nb) * (n_all / len(K))
    if len(nb) > max_targets:
        nb = nb[np.linspace(0, len(nb) - 1, max_targets).round().astype(np.int64)]
    P = np.ascontiguousarray((nb + 0.5) * res)
    cam = camera or ARDRONE_FRONT
    intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], dtype=np.float64)
    rng_m = view_range_for(snapshot, view_range)
    tail = (np.ascontiguousarray(T_BODY_CAM[:3, :3]), np.ascontiguousarray(T_BODY_CAM[:3, 3]), intr, rng_m, res,
            1.0 / res, view._kmin, view._kmax)
    # with the bit set, one bit per voxel of the domain: every walk step is a byte read instead of a block
    # hash; the targets in xy columns of a fifth of the range: each viewpoint visits those it can see
    cell = max(4.0 * res, 0.2 * rng_m)
    return GainTargets(P, total / len(P), tail, bits, cell, bin_targets_xy(P, cell) if small else None)
