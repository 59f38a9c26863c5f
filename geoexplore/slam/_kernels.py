"""numba kernels behind the descriptor searches of :mod:`geoexplore.slam.matching`.

Each kernel returns exactly what the numpy/OpenCV path it replaces returned, ties included:

* :func:`projection_search` replaces ``cKDTree.query_ball_point`` + Hamming + best-two +
  one-match-per-keypoint. ``query_ball_point(..., return_sorted=False)`` lists the keypoints
  within ``r`` (squared distance ``dx*dx + dy*dy <= r*r``) in the order of ``tree.indices``
  (a depth-first walk whose leaves hold the points in that order); the stable sort by distance
  that followed therefore broke Hamming ties by that order. Here a uniform grid finds the
  same keypoints and ``rank`` (the position of each keypoint in ``tree.indices``) breaks ties.
* :func:`triangulation_search` replaces the dense epipolar mask + ``cv2.BFMatcher.knnMatch(k=2,
  mask)``: OpenCV's ``batchDistance`` keeps the two nearest allowed train descriptors with
  strict comparisons, so ties go to the lower train index, as here.

Floating-point expressions are written in the same order as the numpy code they replace
(numba does not contract ``a * b + c`` into an FMA without ``fastmath``), so thresholds
decide identically.
"""

import numpy as np
from numba import njit

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)


@njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return (x * _H01) >> np.uint64(56)


@njit(cache=True, inline="always")
def _hamming(a, i, b, j):
    """Hamming distance of row ``i`` of ``a`` and row ``j`` of ``b``, (k, 4) uint64 words."""
    s = np.uint64(0)
    for w in range(a.shape[1]):
        s += _popcount(a[i, w] ^ b[j, w])
    return np.int64(s)


@njit(cache=True)
def _unique_targets(bq, bc, bd, n_targets):
    """Keep, per target, the match with the smallest distance (ties: the earliest)."""
    k = len(bq)
    best = np.full(n_targets, -1, np.int64)
    for t in range(k):
        c = bc[t]
        o = best[c]
        if o < 0 or bd[t] < bd[o]:
            best[c] = t
    keep = np.zeros(k, np.bool_)
    for c in range(n_targets):
        if best[c] >= 0:
            keep[best[c]] = True
    return bq[keep], bc[keep]


@njit(cache=True)
def projection_search(proj_uv, proj_words, proj_level, radius, frame_uv, frame_words, frame_levels, rank,
                      taken, level_lo, level_hi, max_dist, ratio, cell):
    """Window search of projected points among keypoints (see the module docstring).

    Parameters
    ----------
    proj_uv : (n, 2) float64
    proj_words : (n, 4) uint64
        Descriptors of the projected points.
    proj_level : (n,) int64
    radius : (n,) float64
        Search radius of each point, pixels.
    frame_uv : (m, 2) float64
    frame_words : (m, 4) uint64
    frame_levels : (m,) int64
    rank : (m,) int64
        Tie-break order of the keypoints (lower first).
    taken : (m,) bool
        Keypoints to skip.
    level_lo, level_hi : int
        Accepted keypoint levels, relative to ``proj_level``.
    max_dist : float
        Largest accepted Hamming distance.
    ratio : float
        Best must not exceed ``ratio`` times the second best.
    cell : float
        Grid cell size, pixels.

    Returns
    -------
    qi, fi : (k,) int64
        Matches in increasing ``qi``, unique in ``fi``.
    """
    n = proj_uv.shape[0]
    m = frame_uv.shape[0]
    minx = frame_uv[0, 0]
    miny = frame_uv[0, 1]
    maxx = minx
    maxy = miny
    for c in range(m):
        minx = min(minx, frame_uv[c, 0])
        maxx = max(maxx, frame_uv[c, 0])
        miny = min(miny, frame_uv[c, 1])
        maxy = max(maxy, frame_uv[c, 1])
    nx = int((maxx - minx) / cell) + 1
    ny = int((maxy - miny) / cell) + 1
    cell_of = np.empty(m, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for c in range(m):
        cx = min(int((frame_uv[c, 0] - minx) / cell), nx - 1)
        cy = min(int((frame_uv[c, 1] - miny) / cell), ny - 1)
        cell_of[c] = cy * nx + cx
        start[cell_of[c] + 1] += 1
    for g in range(nx * ny):
        start[g + 1] += start[g]
    fill = start[:-1].copy()
    order = np.empty(m, np.int64)
    for c in range(m):
        order[fill[cell_of[c]]] = c
        fill[cell_of[c]] += 1

    bq = np.empty(n, np.int64)
    bc = np.empty(n, np.int64)
    bd = np.empty(n, np.float64)
    k = 0
    for i in range(n):
        u = proj_uv[i, 0]
        v = proj_uv[i, 1]
        r = radius[i]
        r2 = r * r
        # the cell range is padded: the exact distance test below decides membership
        x0 = int(np.floor((u - r - 1e-3 - minx) / cell))
        x1 = int(np.floor((u + r + 1e-3 - minx) / cell))
        y0 = int(np.floor((v - r - 1e-3 - miny) / cell))
        y1 = int(np.floor((v + r + 1e-3 - miny) / cell))
        if x1 < 0 or y1 < 0 or x0 >= nx or y0 >= ny:
            continue
        x0 = max(x0, 0)
        y0 = max(y0, 0)
        x1 = min(x1, nx - 1)
        y1 = min(y1, ny - 1)
        lo = proj_level[i] + level_lo
        hi = proj_level[i] + level_hi
        b1 = np.inf
        b2 = np.inf
        best = -1
        for gy in range(y0, y1 + 1):
            for gx in range(x0, x1 + 1):
                g = gy * nx + gx
                for t in range(start[g], start[g + 1]):
                    c = order[t]
                    dx = frame_uv[c, 0] - u
                    dy = frame_uv[c, 1] - v
                    if dx * dx + dy * dy > r2:
                        continue
                    lvl = frame_levels[c]
                    if lvl < lo or lvl > hi or taken[c]:
                        continue
                    d = float(_hamming(proj_words, i, frame_words, c))
                    if d < b1:
                        b2 = b1
                        b1 = d
                        best = c
                    elif d == b1:
                        b2 = d
                        if rank[c] < rank[best]:
                            best = c
                    elif d < b2:
                        b2 = d
        if best < 0:
            continue
        if b1 <= max_dist and not (b1 > ratio * b2):
            bq[k] = i
            bc[k] = best
            bd[k] = b1
            k += 1
    return _unique_targets(bq[:k], bc[:k], bd[:k], m)


@njit(cache=True)
def triangulation_search(lines, uv2, thr2, level1, level2, epi_ok, words1, words2, max_dist, ratio):
    """Epipolar-constrained best-two Hamming search (see the module docstring).

    Parameters
    ----------
    lines : (n1, 3) float64
        Epipolar line ``(a, b, c)`` in image 2 of each keypoint of image 1.
    uv2 : (n2, 2) float64
    thr2 : (n2,) float64
        Largest squared distance to the line, pixels squared (exclusive).
    level1, level2 : (n1,), (n2,) int64
        Pyramid levels; pairs more than one level apart are skipped.
    epi_ok : (n2,) bool
        Keypoints far enough from the epipole.
    words1, words2 : (n1, 4), (n2, 4) uint64
    max_dist, ratio : float

    Returns
    -------
    i1, i2 : (k,) int64
        Matches in increasing ``i1``, unique in ``i2``.
    """
    n1 = lines.shape[0]
    n2 = uv2.shape[0]
    bq = np.empty(n1, np.int64)
    bc = np.empty(n1, np.int64)
    bd = np.empty(n1, np.float64)
    k = 0
    for i in range(n1):
        la = lines[i, 0]
        lb = lines[i, 1]
        lc = lines[i, 2]
        den = max(la * la + lb * lb, 1e-12)
        l1 = level1[i]
        b1 = np.inf
        b2 = np.inf
        best = -1
        for j in range(n2):
            if abs(l1 - level2[j]) > 1 or not epi_ok[j]:
                continue
            num = la * uv2[j, 0] + lb * uv2[j, 1] + lc
            if not (num * num / den < thr2[j]):
                continue
            d = float(_hamming(words1, i, words2, j))
            if d < b1:
                b2 = b1
                b1 = d
                best = j
            elif d < b2:
                b2 = d
        if best < 0:
            continue
        if b1 <= max_dist and not (b1 > ratio * b2):
            bq[k] = i
            bc[k] = best
            bd[k] = b1
            k += 1
    return _unique_targets(bq[:k], bc[:k], bd[:k], n2)


@njit(cache=True)
def bow_descend(words, node_words, children, levels, fv_depth):
    """Each descriptor's path down a vocabulary tree: the nearest child by Hamming at every level.

    Replaces the level-by-level numpy descent of :meth:`geoexplore.slam.bow.Vocabulary._descend`
    (the first of equally near children wins, as ``argmin`` picks it).

    Parameters
    ----------
    words : (n, 4) uint64
        The descriptors.
    node_words : (N, 4) uint64
        The tree's node descriptors.
    children : (N, k) int32
        Child node ids, -1 where a node has fewer (a leaf has none).
    levels, fv_depth : int

    Returns
    -------
    leaf : (n,) int64
        The leaf each descriptor reaches.
    at_depth : (n,) int64
        The node it passes at depth ``fv_depth`` (0 where it never gets there).
    """
    n = words.shape[0]
    k = children.shape[1]
    leaf = np.zeros(n, np.int64)
    at_depth = np.zeros(n, np.int64)
    for i in range(n):
        cur = 0
        at = 0
        for depth in range(1, levels + 1):
            if children[cur, 0] >= 0:
                best = -1
                best_d = np.int64(1) << 30
                for j in range(k):
                    c = children[cur, j]
                    if c < 0:
                        continue
                    d = _hamming(words, i, node_words, c)
                    if d < best_d:
                        best_d = d
                        best = c
                cur = best
            if depth == fv_depth:
                at = cur
        leaf[i] = cur
        at_depth[i] = at
    return leaf, at_depth


def warm_up() -> None:
    """Load the compiled kernels now (numba's first dispatch costs ~1 s of CPU once per process).

    The SLAM calls this when it builds its local mapper, so the cost is paid at start-up and not
    as a stall in the first tracked frame.
    """
    uv = np.zeros((2, 2))
    words = np.zeros((2, 4), np.uint64)
    lv = np.zeros(2, np.int64)
    for ro in (False, True):  # the searches pass both writeable and read-only radius arrays
        r = np.ones(2)
        r.flags.writeable = not ro
        projection_search(uv, words, lv, r, uv, words, lv, lv.copy(), np.zeros(2, np.bool_), -1, 1, 100.0, 0.9, 16.0)
    triangulation_search(np.zeros((2, 3)), uv, np.ones(2), lv, lv, np.ones(2, np.bool_), words, words, 50.0, 0.6)
    bow_descend(words, words, np.full((2, 2), -1, np.int32), 1, 1)
