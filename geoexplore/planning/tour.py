"""Global tour over frontier clusters, after FUEL (Zhou et al. 2021, sec. V-B and V-C).

Two functions on arrays:

- :func:`tour_costs` builds the asymmetric cost matrix of an *open* tour that starts at the
  drone and visits one viewpoint per cluster: the time lower bound of FUEL's eq. 3,
  ``max(distance / v_max, |Δyaw| / yaw_rate_max)``, plus, for the legs that leave the drone,
  the motion-consistency term of eq. 4 (a turn away from the current heading costs extra).
  Returning to the start is free, which turns the open path into an asymmetric TSP.
- :func:`solve_open_tour` orders the viewpoints: exact (Held-Karp dynamic programming) for a few
  nodes, otherwise nearest neighbour followed by 2-opt and Or-opt moves until no move shortens
  the tour. Deterministic: ties are broken by index.

:func:`refine_viewpoints` is FUEL's local refinement: for the next few clusters of the tour it
chooses one viewpoint per cluster among several, minimising the time of the chain (a shortest
path through the layered graph of viewpoints).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from geoexplore.errors import PlanningError
from geoexplore.planning.snapshot import wrap_angle


def _check_xyz(a, name) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise PlanningError(f"{name} must be (n, 3), got {a.shape}")
    return a


def leg_times(p_from, yaw_from, p_to, yaw_to, v_max: float, yaw_rate_max: float,
              travel_heading: bool = False) -> np.ndarray:
    """Time to fly between every pair of poses, seconds: FUEL's lower bound (eq. 3) or, with
    ``travel_heading``, the cost of a drone that heads along its travel.

    Parameters
    ----------
    p_from : (a, 3) float64
    yaw_from : (a,) float64, radians
    p_to : (b, 3) float64
    yaw_to : (b,) float64, radians
    v_max, yaw_rate_max : float
        m/s and rad/s.
    travel_heading : bool
        False: ``max(|p_to - p_from| / v_max, |wrap(yaw_to - yaw_from)| / yaw_rate_max)``, yaw
        and translation at once (FUEL's quadrotor). True: the path follower turns the drone
        towards its direction of travel and slows down while it turns, so a leg costs
        ``|p_to - p_from| / v_max + (|wrap(b - yaw_from)| + |wrap(yaw_to - b)|) / yaw_rate_max``
        with ``b`` the horizontal bearing from ``p_from`` to ``p_to`` (legs shorter than 0.3 m
        horizontally, or vertical ones, turn once: ``|wrap(yaw_to - yaw_from)|``).

    Returns
    -------
    (a, b) float64
    """
    yaw_from = np.asarray(yaw_from, dtype=np.float64)
    yaw_to = np.asarray(yaw_to, dtype=np.float64)
    rel = p_to[None, :, :] - p_from[:, None, :]
    d = np.linalg.norm(rel, axis=2)
    dyaw = np.abs(wrap_angle(yaw_to[None, :] - yaw_from[:, None]))
    if not travel_heading:
        return np.maximum(d / v_max, dyaw / yaw_rate_max)
    b = np.arctan2(rel[..., 1], rel[..., 0])
    turns = np.abs(wrap_angle(b - yaw_from[:, None])) + np.abs(wrap_angle(yaw_to[None, :] - b))
    turns = np.where(np.hypot(rel[..., 0], rel[..., 1]) >= 0.3, turns, dyaw)
    return d / v_max + turns / yaw_rate_max


def tour_costs(start, start_yaw: float, positions, yaws, v_max: float = 1.5, yaw_rate_max: float = 1.0,
               consistency: float = 0.0, travel_heading: bool = False) -> np.ndarray:
    """Cost matrix of the open tour from ``start`` through ``positions``.

    Parameters
    ----------
    start : (3,) float64
        The drone, metres.
    start_yaw : float
        Its heading, radians.
    positions : (n, 3) float64
        One viewpoint per cluster, metres.
    yaws : (n,) float64
        Their headings, radians.
    v_max, yaw_rate_max : float
        Speed (m/s) and yaw rate (rad/s) limits.
    consistency : float
        Weight (seconds per radian) of FUEL's motion consistency: the angle between the
        drone's heading and the direction to the first viewpoint.
    travel_heading : bool
        Leg times of a drone that heads along its travel (see :func:`leg_times`).

    Returns
    -------
    (n + 1, n + 1) float64; node 0 is the drone, node i + 1 the i-th viewpoint. Column 0 is zero
    (the tour ends anywhere), the diagonal is zero.
    """
    P = _check_xyz(positions, "positions")
    start = np.asarray(start, dtype=np.float64).reshape(3)
    Y = np.asarray(yaws, dtype=np.float64).reshape(-1)
    if Y.shape[0] != P.shape[0]:
        raise PlanningError(f"yaws must be ({P.shape[0]},), got {Y.shape}")
    n = P.shape[0]
    D = np.zeros((n + 1, n + 1))
    allp = np.vstack([start[None], P])
    ally = np.concatenate([[float(start_yaw)], Y])
    D[:, 1:] = leg_times(allp, ally, P, Y, v_max, yaw_rate_max, travel_heading)
    if consistency > 0 and n:
        d = P - start
        h = np.linalg.norm(d[:, :2], axis=1)
        heading = np.arctan2(d[:, 1], d[:, 0])
        ang = np.where(h > 1e-6, np.abs(wrap_angle(heading - start_yaw)), 0.0)
        D[0, 1:] += consistency * ang
    D[:, 0] = 0.0
    np.fill_diagonal(D, 0.0)
    return D


def tour_length(D: np.ndarray, order) -> float:
    """Cost of the open tour 0 -> order[0] + 1 -> order[1] + 1 -> ... in the matrix ``D``."""
    nodes = np.concatenate([[0], np.asarray(order, dtype=np.int64) + 1])
    return float(D[nodes[:-1], nodes[1:]].sum())


@njit(cache=True)
def _held_karp(D: np.ndarray) -> np.ndarray:
    """Exact open tour from node 0 over nodes 1..n (n small): dynamic programming over subsets.

    Ties go to the lowest index (the first minimum), as ``np.argmin`` would.
    """
    n = D.shape[0] - 1
    full = 1 << n
    dp = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, dtype=np.int64)
    for j in range(n):
        dp[1 << j, j] = D[0, j + 1]
    # masks in increasing order: every subset comes after its subsets
    for mask in range(1, full):
        if mask & (mask - 1) == 0:
            continue
        for j in range(n):
            bit = 1 << j
            if not mask & bit:
                continue
            prev = mask ^ bit
            best, arg = dp[prev, 0] + D[1, j + 1], 0
            for i in range(1, n):
                c = dp[prev, i] + D[i + 1, j + 1]
                if c < best:
                    best, arg = c, i
            dp[mask, j], parent[mask, j] = best, arg
    last, best = 0, dp[full - 1, 0]
    for j in range(1, n):
        if dp[full - 1, j] < best:
            last, best = j, dp[full - 1, j]
    order = np.empty(n, dtype=np.int64)
    mask = full - 1
    q = n
    while last >= 0:
        q -= 1
        order[q] = last
        nxt = parent[mask, last]
        mask ^= 1 << last
        last = nxt
    return order


@njit(cache=True)
def _nearest_neighbour(D: np.ndarray) -> np.ndarray:
    """Greedy open tour from node 0: always the cheapest unvisited node next (ties: lowest index).

    Returns (n,) int64 node numbers 1..n of ``D`` in visiting order.
    """
    n = D.shape[0] - 1
    left = np.ones(n + 1, dtype=np.bool_)
    left[0] = False
    cur = 0
    out = np.empty(n, dtype=np.int64)
    for q in range(n):
        best, arg = np.inf, -1
        for j in range(1, n + 1):
            if left[j] and D[cur, j] < best:
                best, arg = D[cur, j], j
        cur = arg
        left[cur] = False
        out[q] = cur
    return out


@njit(cache=True)
def _improve(D: np.ndarray, nodes: np.ndarray, max_passes: int = 50) -> np.ndarray:
    """2-opt (segment reversal, asymmetric costs) and Or-opt (move a run of 1-3 nodes) on an open
    path that starts at node 0, until no move shortens it by more than a tolerance.

    Each pass applies the best 2-opt move, then the first improving Or-opt move (shortest runs
    first, earliest position, cheapest insertion, ties to the earliest). Compiled: the same moves
    in numpy cost ~0.3 s for 60 clusters.
    """
    m = nodes.shape[0] + 1
    t = np.empty(m, dtype=np.int64)
    t[0] = 0
    t[1:] = nodes
    eps = 1e-9
    cf = np.zeros(m)
    cb = np.zeros(m)
    rest = np.empty(m, dtype=np.int64)
    for _ in range(max_passes):
        improved = False
        # --- 2-opt: reverse t[i..k]; with asymmetric costs the reversed run's inner edges change too.
        # cf[q] / cb[q]: cost of t[0..q] walked forwards / backwards (prefix sums, left to right)
        for q in range(m - 1):
            cf[q + 1] = cf[q] + D[t[q], t[q + 1]]
            cb[q + 1] = cb[q] + D[t[q + 1], t[q]]
        best, bi, bk = eps, -1, -1
        for i in range(1, m - 1):
            a = t[i - 1]
            for k in range(i + 1, m):
                old = D[a, t[i]] + (cf[k] - cf[i])
                new = D[a, t[k]] + (cb[k] - cb[i])
                if k < m - 1:
                    old = old + D[t[k], t[k + 1]]
                    new = new + D[t[i], t[k + 1]]
                g = old - new
                if g > best:
                    best, bi, bk = g, i, k
        if bi >= 0:
            t[bi:bk + 1] = t[bi:bk + 1][::-1].copy()
            improved = True
        # --- Or-opt: move the run t[i..i+L-1] between two other consecutive nodes, keeping its direction
        for L in (1, 2, 3):
            if L >= m - 1:
                break
            done = False
            for i in range(1, m - L + 1):
                r0, r1 = t[i], t[i + L - 1]
                prev = t[i - 1]
                removed = D[prev, r0]
                if i + L < m:
                    after = t[i + L]
                    removed = removed + (D[r1, after] - D[prev, after])
                nr = m - L
                rest[:i] = t[:i]
                rest[i:nr] = t[i + L:]
                # insert after rest[q], before rest[q + 1] when there is one; q = i - 1 is the original place
                bq, bins = -1, np.inf
                for q in range(nr):
                    if q == i - 1:
                        continue
                    a = rest[q]
                    ins = D[a, r0]
                    if q + 1 < nr:
                        b = rest[q + 1]
                        ins = ins + (D[r1, b] - D[a, b])
                    if ins < bins:
                        bq, bins = q, ins
                if bq >= 0 and removed - bins > eps:
                    run = t[i:i + L].copy()
                    t[:bq + 1] = rest[:bq + 1]
                    t[bq + 1:bq + 1 + L] = run
                    t[bq + 1 + L:] = rest[bq + 1:nr]
                    improved = done = True
                    break
            if done:
                break
        if not improved:
            break
    return t[1:].copy()


def solve_open_tour(D, exact_max: int = 8) -> np.ndarray:
    """Order of the nodes 1..n of ``D`` for a short open tour from node 0.

    Parameters
    ----------
    D : (n + 1, n + 1) float64
        Asymmetric costs, node 0 the start (see :func:`tour_costs`).
    exact_max : int
        Up to this many nodes the tour is optimal (Held-Karp, O(2^n n^2)); beyond, nearest
        neighbour improved by 2-opt and Or-opt (never longer than the nearest-neighbour order).

    Returns
    -------
    (n,) int64 permutation of 0..n-1 (node i + 1 of ``D`` is i), the order of the visits.
    """
    D = np.ascontiguousarray(D, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1] or D.shape[0] < 1:
        raise PlanningError(f"D must be a square (n + 1, n + 1) matrix, got {D.shape}")
    if not np.isfinite(D).all() or (D < 0).any():
        raise PlanningError("D must hold finite costs >= 0")
    n = D.shape[0] - 1
    if n <= 1:
        return np.arange(n, dtype=np.int64)
    if n <= exact_max:
        return _held_karp(D)  # already 0-based viewpoint indices
    return _improve(D, _nearest_neighbour(D)) - 1


def refine_viewpoints(start, start_yaw: float, layers, v_max: float = 1.5, yaw_rate_max: float = 1.0,
                      end=None, consistency: float = 0.0, travel_heading: bool = False) -> list[int]:
    """One viewpoint per cluster for the first clusters of a tour, minimising the chain's time.

    Parameters
    ----------
    start : (3,) float64
    start_yaw : float
    layers : list of ((k_i, 3) positions, (k_i,) yaws)
        The candidate viewpoints of the next clusters, in tour order.
    end : ((3,) position, yaw) or None
        The viewpoint after the last layer (the rest of the tour), or None.
    consistency, travel_heading
        As in :func:`tour_costs`.

    Returns
    -------
    list of int: the chosen index within each layer.
    """
    if not layers:
        return []
    p0 = np.asarray(start, dtype=np.float64).reshape(1, 3)
    cost = tour_costs(p0[0], start_yaw, layers[0][0], layers[0][1], v_max, yaw_rate_max, consistency,
                      travel_heading)[0, 1:]
    back = []
    for (pa, ya), (pb, yb) in zip(layers[:-1], layers[1:]):
        T = cost[:, None] + leg_times(np.asarray(pa, float), ya, np.asarray(pb, float), yb, v_max, yaw_rate_max,
                                      travel_heading)
        arg = np.argmin(T, axis=0)
        back.append(arg)
        cost = T[arg, np.arange(T.shape[1])]
    if end is not None:
        pl, yl = layers[-1]
        cost = cost + leg_times(np.asarray(pl, float), yl, np.asarray(end[0], float).reshape(1, 3),
                                np.array([float(end[1])]), v_max, yaw_rate_max, travel_heading)[:, 0]
    j = int(np.argmin(cost))
    out = [j]
    for arg in reversed(back):
        j = int(arg[j])
        out.append(j)
    return out[::-1]
