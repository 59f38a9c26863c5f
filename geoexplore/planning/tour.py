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


def _held_karp(D: np.ndarray) -> np.ndarray:
    """Exact open tour from node 0 over nodes 1..n (n small): dynamic programming over subsets."""
    n = D.shape[0] - 1
    full = 1 << n
    dp = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, dtype=np.int64)
    for j in range(n):
        dp[1 << j, j] = D[0, j + 1]
    C = D[1:, 1:]
    # masks in increasing order: every subset comes after its subsets
    for mask in range(1, full):
        if mask & (mask - 1) == 0:
            continue
        for j in range(n):
            bit = 1 << j
            if not mask & bit:
                continue
            prev = mask ^ bit
            cand = dp[prev] + C[:, j]
            i = int(np.argmin(cand))  # first minimum: ties by index
            dp[mask, j], parent[mask, j] = cand[i], i
    last = int(np.argmin(dp[full - 1]))
    order, mask = [], full - 1
    while last >= 0:
        order.append(last)
        nxt = int(parent[mask, last])
        mask ^= 1 << last
        last = nxt
    return np.array(order[::-1], dtype=np.int64)


def _nearest_neighbour(D: np.ndarray) -> np.ndarray:
    n = D.shape[0] - 1
    left = np.ones(n + 1, dtype=bool)
    left[0] = False
    cur, out = 0, []
    for _ in range(n):
        row = np.where(left, D[cur], np.inf)
        cur = int(np.argmin(row))
        left[cur] = False
        out.append(cur)
    return np.array(out, dtype=np.int64)


def _improve(D: np.ndarray, nodes: np.ndarray, max_passes: int = 50) -> np.ndarray:
    """2-opt (segment reversal, asymmetric costs) and Or-opt (move a run of 1-3 nodes) on an open
    path that starts at node 0, until no move shortens it by more than a tolerance."""
    t = np.concatenate([[0], nodes])
    m = len(t)
    eps = 1e-9
    for _ in range(max_passes):
        improved = False
        # --- 2-opt: reverse t[i..k]; with asymmetric costs the reversed run's inner edges change too
        fwd = D[t[:-1], t[1:]]  # fwd[q] = cost t[q] -> t[q+1]
        bwd = D[t[1:], t[:-1]]  # bwd[q] = cost t[q+1] -> t[q]
        cf = np.concatenate([[0.0], np.cumsum(fwd)])
        cb = np.concatenate([[0.0], np.cumsum(bwd)])
        best = (eps, None)
        for i in range(1, m - 1):
            k = np.arange(i + 1, m)
            inner_old = cf[k] - cf[i]
            inner_new = cb[k] - cb[i]
            a = t[i - 1]
            old = D[a, t[i]] + inner_old
            new = D[a, t[k]] + inner_new
            has_next = k < m - 1
            nxt = t[np.minimum(k + 1, m - 1)]
            old = old + np.where(has_next, D[t[k], nxt], 0.0)
            new = new + np.where(has_next, D[t[i], nxt], 0.0)
            gain = old - new
            j = int(np.argmax(gain))
            if gain[j] > best[0]:
                best = (float(gain[j]), (i, int(k[j])))
        if best[1] is not None:
            i, k = best[1]
            t[i:k + 1] = t[i:k + 1][::-1]
            improved = True
        # --- Or-opt: move the run t[i..i+L-1] between two other consecutive nodes, keeping its direction
        for L in (1, 2, 3):
            if L >= m - 1:
                break
            done = False
            for i in range(1, m - L + 1):
                run = t[i:i + L]
                prev, after = t[i - 1], (t[i + L] if i + L < m else None)
                removed = D[prev, run[0]] + (D[run[-1], after] - D[prev, after] if after is not None else 0.0)
                rest = np.concatenate([t[:i], t[i + L:]])
                # insert after rest[q] (q = 0..len(rest)-1), before rest[q+1] when there is one
                a = rest
                b = np.concatenate([rest[1:], [-1]])
                ins = D[a, run[0]] + np.where(b >= 0, D[run[-1], np.maximum(b, 0)] - D[a, np.maximum(b, 0)], 0.0)
                ins[i - 1] = np.inf  # the original place
                q = int(np.argmin(ins))
                if removed - ins[q] > eps:
                    t = np.concatenate([rest[:q + 1], run, rest[q + 1:]])
                    improved = done = True
                    break
            if done:
                break
        if not improved:
            break
    return t[1:]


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
    D = np.asarray(D, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1] or D.shape[0] < 1:
        raise PlanningError(f"D must be a square (n + 1, n + 1) matrix, got {D.shape}")
    if not np.isfinite(D).all() or (D < 0).any():
        raise PlanningError("D must hold finite costs >= 0")
    n = D.shape[0] - 1
    if n <= 1:
        return np.arange(n, dtype=np.int64)
    if n <= exact_max:
        return _held_karp(D)  # already 0-based viewpoint indices
    return _improve(D, _nearest_neighbour(D)).astype(np.int64) - 1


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
