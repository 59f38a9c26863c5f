"""Visible gain of many viewpoints over one target set, with the targets binned in xy cells.

:func:`~geoexplore.mapping.raycast.view_gains` tests every (viewpoint, target) pair. For
the planner's visible gain (hundreds of viewpoints, thousands of targets spread over a
60 m Ω) most pairs are out of range or behind the camera, and the projection test was a
third of the kernel's time. Here the targets are sorted into square xy columns once
(:func:`bin_targets_xy`), and each viewpoint visits only the columns that cut its range
circle and, for a level camera, its horizontal field of view; the surviving pairs get the
same tests as before (projection, the backward blocked proof, the exact walk on the free
bit set), so the counts are identical (``tests/planning/test_gain_kernels.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from geoexplore.mapping.parallel import interleaved
from geoexplore.mapping.raycast import camera_at, in_view, sight_free_bits

# Slack of the column culls, metres (and pixel-metres for the wedge): far above the rounding of the
# exact tests (~1e-12 here), far below a column, so no pair the exact tests accept is ever skipped.
_SLACK = 1e-6
_WEDGE_SLACK = 1e-3
# what one viewpoint's count costs, µs (testworld replan bench; mapping.parallel.n_parts)
_GAIN_ROW_US = 20.0


def bin_targets_xy(targets: np.ndarray, cell: float):
    """Sort targets into square xy columns of side ``cell`` metres.

    Parameters
    ----------
    targets : (m, 3) float64
        World points, metres (m >= 1).
    cell : float
        Column side, metres (> 0).

    Returns
    -------
    sorted : (m, 3) float64
        The targets by column (row-major in y, then x; stable within a column).
    start : (ny * nx + 1,) int64
        Column ``iy * nx + ix`` holds ``sorted[start[c]:start[c + 1]]``.
    origin : (2,) float64
        xy of the grid's lower corner, metres.
    shape : (2,) int64
        (nx, ny).
    """
    P = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if P.shape[0] == 0 or not cell > 0:
        raise ValueError(f"bin_targets_xy: need targets and a positive cell, got {P.shape[0]} targets, cell {cell}")
    origin = P[:, :2].min(axis=0)
    shape = ((P[:, :2].max(axis=0) - origin) // cell).astype(np.int64) + 1
    ix = np.minimum(((P[:, 0] - origin[0]) // cell).astype(np.int64), shape[0] - 1)
    iy = np.minimum(((P[:, 1] - origin[1]) // cell).astype(np.int64), shape[1] - 1)
    col = iy * shape[0] + ix
    order = np.argsort(col, kind="stable")
    start = np.searchsorted(col[order], np.arange(int(shape[0] * shape[1]) + 1)).astype(np.int64)
    return np.ascontiguousarray(P[order]), start, origin.astype(np.float64), shape


@njit(cache=True, inline="always")
def _outside_wedge(xlo, ylo, cell, ox, oy, rwc, intr):
    """True when the whole column [xlo, xlo + cell] x [ylo, ylo + cell] lies beyond the image's left
    or right edge, for a camera whose x and z axes are horizontal (so u depends on x and y only).

    A half-plane through the camera centre is convex: four corners beyond it by the slack put every
    point of the column beyond it, where ``in_view`` fails (u < -0.5 or u > width - 0.5, with
    the depth > 0 that both inequalities imply when multiplied out).
    """
    fx, cx, w = intr[0], intr[2], intr[4]
    n_left = 0
    n_right = 0
    for q in range(4):
        qx = xlo + (q & 1) * cell - ox
        qy = ylo + (q >> 1) * cell - oy
        pcx = rwc[0, 0] * qx + rwc[1, 0] * qy
        pcz = rwc[0, 2] * qx + rwc[1, 2] * qy
        if fx * pcx + (cx + 0.5) * pcz < -_WEDGE_SLACK:
            n_left += 1
        if fx * pcx - (w - 0.5 - cx) * pcz > _WEDGE_SLACK:
            n_right += 1
    return n_left == 4 or n_right == 4


@njit(cache=True, inline="always")
def _view_count(ox, oy, oz, rwc, level, targets, start, origin, nx, ny, cell, intr, max_range, r2max, res, inv_res,
                k0, k1, k2, R0, R1, R2, bits, seen, mark):
    """Targets one camera (centre ``o``, R_wc ``rwc``) sees; with a non-empty ``seen`` (bool, one per
    target) only those not seen yet count, and ``mark`` sets the ones it sees."""
    use_seen = seen.shape[0] > 0
    g = 0
    iy0 = max(0, np.int64(np.floor((oy - max_range - _SLACK - origin[1]) / cell)))
    iy1 = min(ny - 1, np.int64(np.floor((oy + max_range + _SLACK - origin[1]) / cell)))
    for iy in range(iy0, iy1 + 1):
        ylo = origin[1] + iy * cell
        # the range circle's chord over this row, from the row's nearest y
        dy = 0.0 if ylo <= oy <= ylo + cell else min(abs(ylo - oy), abs(ylo + cell - oy))
        dy = max(0.0, dy - _SLACK)
        h2 = r2max - dy * dy
        if h2 < 0.0:
            continue
        h = np.sqrt(h2) + _SLACK
        ix0 = max(0, np.int64(np.floor((ox - h - origin[0]) / cell)))
        ix1 = min(nx - 1, np.int64(np.floor((ox + h - origin[0]) / cell)))
        for ix in range(ix0, ix1 + 1):
            c = iy * nx + ix
            if start[c] == start[c + 1]:
                continue
            if level and _outside_wedge(origin[0] + ix * cell, ylo, cell, ox, oy, rwc, intr):
                continue
            for j in range(start[c], start[c + 1]):
                if use_seen and seen[j]:
                    continue
                tx, ty, tz = targets[j, 0], targets[j, 1], targets[j, 2]
                if not in_view(tx - ox, ty - oy, tz - oz, rwc, r2max, 1e-9, intr, 0.0):
                    continue
                if sight_free_bits(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits):
                    g += 1
                    if mark:
                        seen[j] = True
    return g


def view_gains_cells(cand, yaw, targets, start, origin, shape, cell, R_bc, t_bc, intr, max_range, res, inv_res,
                     kmin, kmax, bits):
    """(c,) int64: for each viewpoint, the binned targets it sees (``view_gains``' count over all of them).

    The viewpoints are split over the kernel threads (:mod:`geoexplore.mapping.parallel`);
    each count is the serial kernel's.

    Parameters
    ----------
    cand : (c, 3) float64
        Body positions, metres; ``yaw`` (c,) their headings, radians.
    targets, start, origin, shape, cell
        :func:`bin_targets_xy`'s output and its cell, metres.
    R_bc, t_bc : (3, 3), (3,) float64
        Camera mount; the wedge cull applies when its x and z axes are horizontal.
    intr : (6,) float64
        fx, fy, cx, cy, width, height.
    max_range : float
        Metres. ``res``, ``inv_res``, ``kmin``, ``kmax``, ``bits``: the map's voxel size and
        domain, and :func:`~geoexplore.mapping.raycast.free_bits`.
    """
    return interleaved(_view_gains_cells, (cand, yaw), (targets, start, origin, shape, cell, R_bc, t_bc, intr,
                                                       max_range, res, inv_res, kmin, kmax, bits), _GAIN_ROW_US)


@njit(cache=True, nogil=True)
def _view_gains_cells(cand, yaw, targets, start, origin, shape, cell, R_bc, t_bc, intr, max_range, res, inv_res,
                      kmin, kmax, bits):
    """:func:`view_gains_cells` over one part of the viewpoints (releases the GIL)."""
    nc = cand.shape[0]
    out = np.zeros(nc, np.int64)
    r2max = max_range * max_range
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    R0, R1, R2 = kmax[0] - k0, kmax[1] - k1, kmax[2] - k2
    level = R_bc[2, 0] == 0.0 and R_bc[2, 2] == 0.0
    rwc = np.empty((3, 3))
    no_seen = np.zeros(0, np.bool_)
    for i in range(nc):
        ox, oy, oz = camera_at(cand[i, 0], cand[i, 1], cand[i, 2], yaw[i], R_bc, t_bc, rwc)
        out[i] = _view_count(ox, oy, oz, rwc, level, targets, start, origin, shape[0], shape[1], cell, intr,
                             max_range, r2max, res, inv_res, k0, k1, k2, R0, R1, R2, bits, no_seen, False)
    return out


@njit(cache=True)
def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def _toward(prev, travel, goal_yaw, max_turn, budget):
    """The heading within ``max_turn`` of ``prev`` and ``budget`` of ``goal_yaw`` closest to ``travel``
    (radians; on a grid of 1/720 of the turn); the turn toward the goal when no heading keeps both."""
    best, best_d = _wrap(prev + min(max(_wrap(goal_yaw - prev), -max_turn), max_turn)), 10.0
    span = min(max_turn, np.pi)
    for k in range(721):
        y = _wrap(prev - span + 2.0 * span * k / 720.0)
        if abs(_wrap(y - goal_yaw)) > budget:
            continue
        d = abs(_wrap(y - travel))
        if d < best_d:
            best, best_d = y, d
    return best


@njit(cache=True)
def sweep_yaws(stations, travel, free_look, max_turn, budget, yaw0, goal, goal_yaw, yaws, min_new, targets, start,
               origin, shape, cell, R_bc, t_bc, intr, max_range, res, inv_res, kmin, kmax, bits):
    """(m,) float64: a heading for each station along a path, greedily the one that sees most targets
    no earlier station (and not the goal's view) sees.

    Station ``i`` may turn at most ``max_turn[i]`` rad from station ``i - 1`` (``yaw0`` before the
    first) and must stay within ``budget[i]`` rad of ``goal_yaw`` (so the goal's heading is still
    reached on arrival). A station with ``free_look[i]`` False, or whose best candidate of ``yaws``
    sees fewer than ``min_new`` new targets, turns toward ``travel[i]`` (the direction of flight)
    as far as both limits allow. When the goal's heading is out of reach from ``yaw0`` at all,
    the stations turn toward it as fast as allowed.

    Parameters
    ----------
    stations : (m, 3) float64
        Body positions along the path, metres, in flight order.
    travel, max_turn, budget : (m,) float64
        Radians. ``free_look`` : (m,) bool.
    goal : (3,) float64, goal_yaw : float
        The path's end and heading; the targets its camera sees count as seen from the start.
    yaws : (n,) float64
        Candidate headings, radians.
    targets ... bits
        As :func:`view_gains_cells`.
    """
    m = stations.shape[0]
    out = np.empty(m)
    r2max = max_range * max_range
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    R0, R1, R2 = kmax[0] - k0, kmax[1] - k1, kmax[2] - k2
    level = R_bc[2, 0] == 0.0 and R_bc[2, 2] == 0.0
    nx, ny = shape[0], shape[1]
    rwc = np.empty((3, 3))
    seen = np.zeros(targets.shape[0], np.bool_)
    ox, oy, oz = camera_at(goal[0], goal[1], goal[2], goal_yaw, R_bc, t_bc, rwc)
    _view_count(ox, oy, oz, rwc, level, targets, start, origin, nx, ny, cell, intr, max_range, r2max, res, inv_res,
                k0, k1, k2, R0, R1, R2, bits, seen, True)
    prev = yaw0
    for i in range(m):
        best, best_g = 0.0, -1
        if free_look[i]:
            for c in range(yaws.shape[0]):
                y = yaws[c]
                if abs(_wrap(y - prev)) > max_turn[i] or abs(_wrap(y - goal_yaw)) > budget[i]:
                    continue
                ox, oy, oz = camera_at(stations[i, 0], stations[i, 1], stations[i, 2], y, R_bc, t_bc, rwc)
                g = _view_count(ox, oy, oz, rwc, level, targets, start, origin, nx, ny, cell, intr, max_range, r2max,
                                res, inv_res, k0, k1, k2, R0, R1, R2, bits, seen, False)
                # ties: the heading closer to the direction of flight
                if g > best_g or (g == best_g and abs(_wrap(y - travel[i])) < abs(_wrap(best - travel[i]))):
                    best, best_g = y, g
        if best_g < min_new:
            best = _toward(prev, travel[i], goal_yaw, max_turn[i], budget[i])
        out[i] = best
        ox, oy, oz = camera_at(stations[i, 0], stations[i, 1], stations[i, 2], best, R_bc, t_bc, rwc)
        _view_count(ox, oy, oz, rwc, level, targets, start, origin, nx, ny, cell, intr, max_range, r2max, res,
                    inv_res, k0, k1, k2, R0, R1, R2, bits, seen, True)
        prev = best
    return out
