"""numba kernel behind :class:`~geoexplore.planning.collision.CollisionChecker`'s cheap tests.

RRT* asks for hundreds of motion checks per plan; with numpy each costs some ten small array
operations (tens of µs). This kernel does the cheap, exact-or-conservative part in one call:
sample the segment every ``step`` metres, test Ω, the unknown-space rule on a dense local
window of map states, and the conservative near-obstacle grid, and report the span of samples
that fcl still has to test.
"""

import numpy as np
from numba import njit

INVALID = 0
VALID = 1
NEEDS_FCL = 2


@njit(cache=True)
def prefilter_segment(p, q, step, lo, hi, near, near_key_lo, cell_voxels,
                      unk, unk_key_lo, inv_res, use_unknown, unknown_everywhere, drone, r2, h2, probes, rp2):
    """Cheap tests of the samples along p -> q (both ends included, at most ``step`` apart).

    Parameters
    ----------
    p, q : (3,) float64
        Segment ends, metres.
    step : float
        Sample spacing, metres.
    lo, hi : (3,) float64
        Bounds every sample must lie in (Ω shrunk by the body radius).
    near : (nx, ny, nz) bool
        True where a body centre may touch an occupied voxel; cell [0, 0, 0] starts at voxel key
        ``near_key_lo``, each cell spans ``cell_voxels`` voxels per axis.
    unk : (ux, uy, uz) bool
        True where the map is unknown, over voxel keys ``unk_key_lo`` ..; keys outside count as unknown.
    inv_res : float
        1 / map resolution.
    use_unknown, unknown_everywhere : bool
        Apply the unknown rule; everywhere or only within sqrt(h2) of ``drone``.
    drone : (3,) float64
    r2, h2 : float
        Squared body radius (the drone's own ball is free) and squared unknown horizon.
    probes : (m, 3) float64
        Offsets from the body centre whose voxels must all be known (row 0 is the centre itself).
    rp2 : float
        Squared radius around the drone inside which the probes other than the centre are not
        tested (a forward camera cannot see beside and above its own position).

    Returns
    -------
    status : int
        INVALID, VALID, or NEEDS_FCL (then samples first..last need the exact test).
    first, last : int
        Span of samples in near cells.
    n : int
        Number of samples.
    """
    d0, d1, d2 = q[0] - p[0], q[1] - p[1], q[2] - p[2]
    length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    n = max(1, int(np.ceil(length / step))) + 1
    for a in range(3):  # Ω is convex: the two ends decide
        if p[a] < lo[a] or p[a] > hi[a] or q[a] < lo[a] or q[a] > hi[a]:
            return INVALID, 0, 0, n
    first, last = -1, -1
    nx, ny, nz = near.shape
    ux, uy, uz = unk.shape
    for i in range(n):
        t = i / (n - 1)
        x, y, z = p[0] + t * d0, p[1] + t * d1, p[2] + t * d2
        if use_unknown:
            e0, e1, e2 = x - drone[0], y - drone[1], z - drone[2]
            dd = e0 * e0 + e1 * e1 + e2 * e2
            if dd > r2 and (unknown_everywhere or dd <= h2):
                for j in range(probes.shape[0]):
                    px, py, pz = x + probes[j, 0], y + probes[j, 1], z + probes[j, 2]
                    e0, e1, e2 = px - drone[0], py - drone[1], pz - drone[2]
                    if j > 0 and e0 * e0 + e1 * e1 + e2 * e2 <= rp2:
                        continue  # next to the drone: unobservable by its camera, and it is there
                    kx = int(np.floor(px * inv_res)) - unk_key_lo[0]
                    ky = int(np.floor(py * inv_res)) - unk_key_lo[1]
                    kz = int(np.floor(pz * inv_res)) - unk_key_lo[2]
                    if kx < 0 or ky < 0 or kz < 0 or kx >= ux or ky >= uy or kz >= uz:
                        return INVALID, 0, 0, n
                    if unk[kx, ky, kz]:
                        return INVALID, 0, 0, n
        cx = min(max((int(np.floor(x * inv_res)) - near_key_lo[0]) // cell_voxels, 0), nx - 1)
        cy = min(max((int(np.floor(y * inv_res)) - near_key_lo[1]) // cell_voxels, 0), ny - 1)
        cz = min(max((int(np.floor(z * inv_res)) - near_key_lo[2]) // cell_voxels, 0), nz - 1)
        if near[cx, cy, cz]:
            if first < 0:
                first = i
            last = i
    if first < 0:
        return VALID, 0, 0, n
    return NEEDS_FCL, first, last, n


@njit(cache=True)
def mark_near(near, near_key_lo, cell_voxels, keys, radius_voxels):
    """Mark the cells a body centre can be in while touching one of the voxels ``keys`` (k, 3).

    A body of radius r (``radius_voxels`` = r / res) at a point of cell C touches voxel u only if
    the gap between C's box and u's box is at most r (Euclidean, per-axis gaps), so exactly those
    cells are marked: conservative for every point of the cell, and no wider than that.
    """
    m = cell_voxels
    nx, ny, nz = near.shape
    reach = int(np.ceil(radius_voxels)) + 1
    r2 = radius_voxels * radius_voxels
    for t in range(keys.shape[0]):
        u0 = keys[t, 0] - near_key_lo[0]
        u1 = keys[t, 1] - near_key_lo[1]
        u2 = keys[t, 2] - near_key_lo[2]
        a0, b0 = max((u0 - reach) // m, 0), min((u0 + reach) // m, nx - 1)
        a1, b1 = max((u1 - reach) // m, 0), min((u1 + reach) // m, ny - 1)
        a2, b2 = max((u2 - reach) // m, 0), min((u2 + reach) // m, nz - 1)
        for c0 in range(a0, b0 + 1):
            g0 = max(0, u0 - (c0 * m + m), c0 * m - (u0 + 1))
            for c1 in range(a1, b1 + 1):
                g1 = max(0, u1 - (c1 * m + m), c1 * m - (u1 + 1))
                for c2 in range(a2, b2 + 1):
                    g2 = max(0, u2 - (c2 * m + m), c2 * m - (u2 + 1))
                    if g0 * g0 + g1 * g1 + g2 * g2 <= r2:
                        near[c0, c1, c2] = True
