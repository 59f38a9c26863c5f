"""numba kernels behind :class:`~geoexplore.slam.orb.OrbExtractor` (same output as the OpenCV/numpy steps).

Each kernel reproduces, bit for bit, a step that the extractor used to do with OpenCV
objects or small numpy operations (tests/slam/test_orb.py pins every kernel against the
straightforward version):

- :func:`fast_score_map`: OpenCV's FAST-9/16 corner score for every pixel of a level.
  ``cv2.FastFeatureDetector`` gives the same scores, but one Python ``KeyPoint`` per corner
  (some 10^4 per frame at threshold 7), which cost more than the detection itself.
- :func:`level_corners`: non-maximum suppression and ORB-SLAM's per-cell threshold fallback
  on that score map, in FAST's row-major order.
- :func:`even_select`: the round-robin spatial selection (cell, then rank in cell).
- :func:`centroid_moments`: the intensity-centroid moments ``m10, m01`` as exact integers.

:func:`level_keypoints` chains them for one pyramid level.
"""

import numpy as np
from numba import njit


@njit(inline="always")
def _subsat(a, b):
    """``max(a - b, 0)`` for uint8 (the form LLVM turns into a saturating vector subtraction)."""
    return np.uint8(max(a, b) - b)


@njit(inline="always")
def _best_run9(c0, c1, c2, c3, c4, c5, c6, c7,
               c8, c9, c10, c11, c12, c13, c14, c15):
    """``max_k min(c_k, ..., c_(k+8))`` over the 16 circular runs of 9 (indices mod 16)."""
    # minima of runs of 2, 4 and 8 by doubling, then each run of 8 with the 9th element
    r2_0, r2_1, r2_2, r2_3 = min(c0, c1), min(c1, c2), min(c2, c3), min(c3, c4)
    r2_4, r2_5, r2_6, r2_7 = min(c4, c5), min(c5, c6), min(c6, c7), min(c7, c8)
    r2_8, r2_9, r2_10, r2_11 = min(c8, c9), min(c9, c10), min(c10, c11), min(c11, c12)
    r2_12, r2_13, r2_14, r2_15 = min(c12, c13), min(c13, c14), min(c14, c15), min(c15, c0)
    r4_0, r4_1, r4_2, r4_3 = min(r2_0, r2_2), min(r2_1, r2_3), min(r2_2, r2_4), min(r2_3, r2_5)
    r4_4, r4_5, r4_6, r4_7 = min(r2_4, r2_6), min(r2_5, r2_7), min(r2_6, r2_8), min(r2_7, r2_9)
    r4_8, r4_9, r4_10, r4_11 = min(r2_8, r2_10), min(r2_9, r2_11), min(r2_10, r2_12), min(r2_11, r2_13)
    r4_12, r4_13, r4_14, r4_15 = min(r2_12, r2_14), min(r2_13, r2_15), min(r2_14, r2_0), min(r2_15, r2_1)
    r8_0, r8_1, r8_2, r8_3 = min(r4_0, r4_4), min(r4_1, r4_5), min(r4_2, r4_6), min(r4_3, r4_7)
    r8_4, r8_5, r8_6, r8_7 = min(r4_4, r4_8), min(r4_5, r4_9), min(r4_6, r4_10), min(r4_7, r4_11)
    r8_8, r8_9, r8_10, r8_11 = min(r4_8, r4_12), min(r4_9, r4_13), min(r4_10, r4_14), min(r4_11, r4_15)
    r8_12, r8_13, r8_14, r8_15 = min(r4_12, r4_0), min(r4_13, r4_1), min(r4_14, r4_2), min(r4_15, r4_3)
    return max(min(r8_0, c8), min(r8_1, c9), min(r8_2, c10), min(r8_3, c11), min(r8_4, c12),
               min(r8_5, c13), min(r8_6, c14), min(r8_7, c15), min(r8_8, c0), min(r8_9, c1),
               min(r8_10, c2), min(r8_11, c3), min(r8_12, c4), min(r8_13, c5), min(r8_14, c6), min(r8_15, c7))


@njit(cache=True, nogil=True)
def fast_score_map(img, margin, threshold):
    """FAST-9/16 scores of the pixels of ``img[margin:-margin, margin:-margin]`` that FAST tests.

    OpenCV's score (``cornerScore<16>``) of a corner is ``max(A, B) - 1``, where ``A`` (``B``) is
    the largest ``m`` such that 9 consecutive ring pixels are all at least ``m`` darker
    (brighter) than the centre; the pixel is a corner at threshold ``t`` iff ``max(A, B) > t``,
    i.e. iff its score is ``>= t``. So one map at the lowest threshold serves every higher one.
    Branch-free uint8 code, so that LLVM vectorises the inner loop 32 pixels wide.

    Parameters
    ----------
    img : (h, w) uint8
    margin : int
        Border left out, as if FAST ran on the crop ``img[margin:h-margin, margin:w-margin]``;
        FAST itself skips 3 more pixels (its ring's radius).
    threshold : int
        0..255; pixels that are not corners at it get 0.

    Returns
    -------
    (h - 2 margin - 4, w - 2 margin - 4) uint8
        The scores with a 1-pixel frame of zeros: entry ``[i + 1, j + 1]`` is pixel
        ``(x, y) = (margin + 3 + j, margin + 3 + i)``.
    """
    h, w = img.shape
    x0, x1, y0, y1 = margin + 3, w - margin - 3, margin + 3, h - margin - 3
    nw, nh = max(x1 - x0, 0), max(y1 - y0, 0)
    out = np.zeros((nh + 2, nw + 2), np.uint8)
    thr = np.uint8(threshold)
    for y in range(y0, y1):
        # row views from x0 - 3, so every index below is x + (0..6): no negative-index wraparound
        # test in the loop, which would keep LLVM from vectorising it
        xs = x0 - 3
        rm3, rm2, rm1, r0 = img[y - 3, xs:], img[y - 2, xs:], img[y - 1, xs:], img[y, xs:]
        rp1, rp2, rp3 = img[y + 1, xs:], img[y + 2, xs:], img[y + 3, xs:]
        o = out[y - y0 + 1, 1:]
        for x in range(nw):
            v = r0[x + 3]
            # the 16 pixels of the radius-3 Bresenham ring, clockwise from straight up
            p0, p1, p2, p3 = rm3[x + 3], rm3[x + 4], rm2[x + 5], rm1[x + 6]
            p4, p5, p6, p7 = r0[x + 6], rp1[x + 6], rp2[x + 5], rp3[x + 4]
            p8, p9, p10, p11 = rp3[x + 3], rp3[x + 2], rp2[x + 1], rp1[x + 0]
            p12, p13, p14, p15 = r0[x + 0], rm1[x + 0], rm2[x + 1], rm3[x + 2]
            u0, u1, u2, u3 = _subsat(v, p0), _subsat(v, p1), _subsat(v, p2), _subsat(v, p3)
            u4, u5, u6, u7 = _subsat(v, p4), _subsat(v, p5), _subsat(v, p6), _subsat(v, p7)
            u8, u9, u10, u11 = _subsat(v, p8), _subsat(v, p9), _subsat(v, p10), _subsat(v, p11)
            u12, u13, u14, u15 = _subsat(v, p12), _subsat(v, p13), _subsat(v, p14), _subsat(v, p15)
            w0, w1, w2, w3 = _subsat(p0, v), _subsat(p1, v), _subsat(p2, v), _subsat(p3, v)
            w4, w5, w6, w7 = _subsat(p4, v), _subsat(p5, v), _subsat(p6, v), _subsat(p7, v)
            w8, w9, w10, w11 = _subsat(p8, v), _subsat(p9, v), _subsat(p10, v), _subsat(p11, v)
            w12, w13, w14, w15 = _subsat(p12, v), _subsat(p13, v), _subsat(p14, v), _subsat(p15, v)
            s = max(_best_run9(u0, u1, u2, u3, u4, u5, u6, u7, u8, u9, u10, u11, u12, u13, u14, u15),
                    _best_run9(w0, w1, w2, w3, w4, w5, w6, w7, w8, w9, w10, w11, w12, w13, w14, w15))
            o[x] = np.uint8(s - 1) if s > thr else np.uint8(0)
    return out


@njit(cache=True, nogil=True)
def _peak(S, r, c, s, r0, r1, c0, c1):
    """``s > S[q]`` for the 8 neighbours ``q`` of ``(r, c)`` inside rows ``[r0, r1)``, cols ``[c0, c1)``."""
    for dr in range(-1, 2):
        rr = r + dr
        if rr < r0 or rr >= r1:
            continue
        for dc in range(-1, 2):
            cc = c + dc
            if (dr != 0 or dc != 0) and c0 <= cc < c1 and S[rr, cc] >= s:
                return False
    return True


@njit(cache=True, nogil=True)
def level_corners(S, width, height, cell, t_hi, t_lo, n_want):
    """FAST corners of one level: at ``t_hi``, and at ``t_lo`` in the cells where ``t_hi`` finds none.

    The same corners, in the same order, as ``cv2.FastFeatureDetector`` (non-maximum
    suppression on) run the way ORB-SLAM does: on the whole crop at ``t_hi``; then, if at most
    ``max(4, cells // 4)`` cells are empty, on each empty cell's crop (3-pixel margin) at
    ``t_lo``, whose suppression sees only that cell; else once on the whole crop at ``t_lo``,
    keeping the corners of empty cells, and every k-th of them when there are more than
    ``8 n_want``.

    Parameters
    ----------
    S : (height - 4, width - 4) uint8
        :func:`fast_score_map` of the crop at a threshold ``<= min(t_hi, t_lo)``.
    width, height : int
        Crop size, pixels.
    cell : int
        Cell edge, pixels.
    t_hi, t_lo : int
        FAST thresholds.
    n_want : int
        The level's keypoint budget.

    Returns
    -------
    xy : (n, 2) float64
        Corner pixels in crop coordinates: ``t_hi`` corners first, row-major, then the
        fallback corners (cell by cell, each row-major, or row-major over the crop).
    score : (n,) float64
        FAST scores.
    """
    nr, nc = S.shape
    ncx, ncy = (width + cell - 1) // cell, (height + cell - 1) // cell
    occupied = np.zeros(ncx * ncy, np.bool_)
    cap = max((nr // 2 + 1) * (nc // 2 + 1), 1)  # strict 8-neighbour peaks are never adjacent
    px = np.empty(cap, np.int64)
    py = np.empty(cap, np.int64)
    ps = np.empty(cap, np.uint8)
    thi, tlo = np.uint8(max(t_hi, 1)), np.uint8(max(t_lo, 1))  # a score-0 corner never beats its neighbours' 0
    # the score where a pixel beats its 8 neighbours (the zero frame stands for the pixels FAST does
    # not test), else 0: a branch-free loop that vectorises, so the scans below branch on few pixels
    n_words = (nc + 7) // 8  # rows padded to whole 8-byte words, so the scans can skip empty words
    peak = np.zeros((nr, 8 * n_words), np.uint8)
    words = peak.view(np.uint64)
    for r in range(1, nr - 1):
        up, mid, down, o = S[r - 1], S[r], S[r + 1], peak[r, 1:]
        for c in range(nc - 2):
            s = mid[c + 1]
            m = max(max(up[c], up[c + 1], up[c + 2]), max(mid[c], mid[c + 2]), max(down[c], down[c + 1], down[c + 2]))
            o[c] = s if s > m else np.uint8(0)
    # cell index of each score-map row and column (no integer division per corner)
    row_cell = np.empty(nr, np.int64)
    col_cell = np.zeros(8 * n_words, np.int64)
    for r in range(nr):
        row_cell[r] = ((r + 2) // cell) * ncx
    for c in range(nc):
        col_cell[c] = (c + 2) // cell
    n = 0
    for r in range(1, nr - 1):
        row = peak[r]
        for k in range(n_words):
            if words[r, k] == 0:
                continue
            for c in range(8 * k, 8 * k + 8):  # the padding and the frame are 0
                if row[c] >= thi:
                    px[n], py[n], ps[n] = c + 2, r + 2, row[c]
                    n += 1
                    occupied[row_cell[r] + col_cell[c]] = True
    n_cells = ncx * ncy
    n_empty = n_cells - int(occupied.sum())
    if 0 < n_empty <= max(4, n_cells // 4):
        for k in range(n_cells):
            if occupied[k]:
                continue
            # the pixels FAST tests in the cell's crop, in score-map rows/cols
            xa, xb = max((k % ncx) * cell, 3) - 2, min((k % ncx) * cell + cell, width - 3) - 2
            ya, yb = max((k // ncx) * cell, 3) - 2, min((k // ncx) * cell + cell, height - 3) - 2
            for r in range(ya, yb):
                for c in range(xa, xb):
                    s = S[r, c]
                    if s < tlo:
                        continue
                    # inside the cell a peak is a peak of the whole crop; on its rim a larger
                    # neighbour across the rim does not count
                    if ya < r < yb - 1 and xa < c < xb - 1:
                        if peak[r, c] == 0:
                            continue
                    elif not _peak(S, r, c, s, ya, yb, xa, xb):
                        continue
                    px[n], py[n], ps[n] = c + 2, r + 2, s
                    n += 1
    elif n_empty > 0:
        m0 = n
        for r in range(1, nr - 1):
            row = peak[r]
            for k in range(n_words):
                if words[r, k] == 0:
                    continue
                for c in range(8 * k, 8 * k + 8):
                    if row[c] >= tlo and not occupied[row_cell[r] + col_cell[c]]:
                        px[n], py[n], ps[n] = c + 2, r + 2, row[c]
                        n += 1
        if n - m0 > 8 * n_want:
            step = (n - m0 + 8 * n_want - 1) // (8 * n_want)
            j = m0
            for i in range(m0, n, step):
                px[j], py[j], ps[j] = px[i], py[i], ps[i]
                j += 1
            n = j
    xy = np.empty((n, 2))
    score = np.empty(n)
    for i in range(n):
        xy[i, 0], xy[i, 1], score[i] = px[i], py[i], ps[i]
    return xy, score


@njit(inline="always")
def _floor_div(a, b):
    """``int(a // b)`` as numpy computes it (the exact floor of the quotient), without its fmod.

    When ``a / b`` rounds to a non-integer, its floor is already exact; only an integral
    rounded quotient can hide a true quotient just below it.
    """
    t = a / b
    q = np.floor(t)
    return int(a // b) if q == t else int(q)


@njit(cache=True, nogil=True)
def _counting_order(keys, n_keys, order_in):
    """Stable counting sort of ``order_in`` by ``keys[order_in]`` (keys in ``[0, n_keys)``)."""
    count = np.zeros(n_keys + 1, np.int64)
    for i in order_in:
        count[keys[i] + 1] += 1
    for k in range(n_keys):
        count[k + 1] += count[k]
    out = np.empty_like(order_in)
    for i in order_in:
        out[count[keys[i]]] = i
        count[keys[i]] += 1
    return out


@njit(cache=True, nogil=True)
def integer_ranks(score):
    """``top - score`` as int64 when all scores are integers spanning < 10^6 (FAST's are), else ``(0,)``.

    Any integer key that orders like ``-score`` serves :func:`even_select`.
    """
    top, bottom = score.max(), score.min()
    if not top - bottom < 1e6:
        return np.zeros(0, np.int64)
    out = np.empty(len(score), np.int64)
    for i in range(len(score)):
        if score[i] != np.floor(score[i]):
            return np.zeros(0, np.int64)
        out[i] = int(top - score[i])
    return out


@njit(cache=True, nogil=True)
def even_select(xy, srank, n_keep, cell, nx):
    """Indices (ascending) of ``n_keep`` keypoints: best of each cell first, then second best, ...

    Keypoints are ranked within their grid cell by score (ties by index), and the selection
    takes the first ``n_keep`` by (rank, score, index): the result of the two stable sorts of
    the round-robin selection, here with counting sorts.

    Parameters
    ----------
    xy : (n, 2) float64
        Positions, pixels.
    srank : (n,) int64
        ``>= 0``, ordered like the negated scores (0 = best).
    n_keep : int
        ``< n``.
    cell : float
        Grid cell edge, pixels.
    nx : int
        Cells per grid row.

    Returns
    -------
    (n_keep,) int64
    """
    n = len(srank)
    cid = np.empty(n, np.int64)
    for i in range(n):
        cid[i] = _floor_div(xy[i, 1], cell) * nx + _floor_div(xy[i, 0], cell)
    by_s = _counting_order(srank, int(srank.max()) + 1, np.arange(n))  # (score, index)
    c_lo = cid.min()  # counting sort keys from 0 (only negative positions make this nonzero)
    for i in range(n):
        cid[i] -= c_lo
    by_cs = _counting_order(cid, int(cid.max()) + 1, by_s)  # (cell, score, index)
    rank = np.empty(n, np.int64)
    for j in range(n):
        i = by_cs[j]
        rank[i] = rank[by_cs[j - 1]] + 1 if j > 0 and cid[by_cs[j - 1]] == cid[i] else 0
    per_rank = np.zeros(n + 1, np.int64)
    for i in range(n):
        per_rank[rank[i]] += 1
    r_cut, taken = 0, 0  # all ranks < r_cut are kept, and the best (n_keep - taken) of rank r_cut
    while taken + per_rank[r_cut] < n_keep:
        taken += per_rank[r_cut]
        r_cut += 1
    keep = np.zeros(n, np.bool_)
    for i in range(n):
        keep[i] = rank[i] < r_cut
    for i in by_s:
        if taken == n_keep:
            break
        if rank[i] == r_cut:
            keep[i] = True
            taken += 1
    return np.flatnonzero(keep)


@njit(cache=True, nogil=True)
def centroid_moments(img, xs, ys, umax):
    """Exact integer moments ``m10 = sum dx I``, ``m01 = sum dy I`` over a disc around each pixel.

    Rows ``+dy`` and ``-dy`` are summed together: ``dx (I+ + I-)`` for m10, ``I+ - I-`` for m01.

    Parameters
    ----------
    img : (h, w) uint8
    xs, ys : (n,) int64
        Centres, at least ``len(umax) // 2`` pixels from the border.
    umax : (2 r + 1,) int64
        Half-width of the disc's row ``dy = i - r`` (symmetric: ``umax[r + j] == umax[r - j]``).

    Returns
    -------
    m10, m01 : (n,) int64
    """
    n = len(xs)
    r = len(umax) // 2
    m10 = np.empty(n, np.int64)
    m01 = np.empty(n, np.int64)
    for i in range(n):
        x, y = xs[i], ys[i]
        u = umax[r]
        mid = img[y, x - u : x + u + 1]
        a10, a01 = 0, 0
        for k in range(2 * u + 1):
            a10 += (k - u) * np.int32(mid[k])
        for j in range(1, r + 1):
            u = umax[r + j]
            up, down = img[y - j, x - u : x + u + 1], img[y + j, x - u : x + u + 1]
            sx, sd = np.int32(0), np.int32(0)
            for k in range(2 * u + 1):
                a, b = np.int32(up[k]), np.int32(down[k])
                sx += np.int32(k - u) * (a + b)
                sd += b - a
            a10 += sx
            a01 += j * sd
        m10[i], m01[i] = a10, a01
    return m10, m01


@njit(cache=True, nogil=True)
def level_keypoints(img, border, cell, t_hi, t_lo, n_want, umax):
    """One level's keypoints: FAST with the cell fallback, the even selection, the centroid moments.

    The extractor's per-level chain in one call (:func:`fast_score_map`, :func:`level_corners`,
    :func:`even_select` with its grid of about ``n_want`` cells, :func:`centroid_moments`).

    Parameters
    ----------
    img : (h, w) uint8
        Level image.
    border : int
        Detection margin (FAST then keeps 3 more pixels off).
    cell, t_hi, t_lo, n_want : int
        Fallback cell edge (pixels), FAST thresholds (0..255), keypoint budget (> 0).
    umax : (2 r + 1,) int64
        Disc of the intensity centroid (:func:`centroid_moments`).

    Returns
    -------
    xy : (n, 2) float64
        Level pixels, ``n <= n_want``, in detection order.
    score : (n,) float64
        FAST scores.
    m10, m01 : (n,) int64
        Intensity-centroid moments.
    """
    h, w = img.shape
    width, height = w - 2 * border, h - 2 * border
    xy, score = level_corners(fast_score_map(img, border, min(t_hi, t_lo)), width, height, cell, t_hi, t_lo,
                              n_want)
    if len(score) > n_want:
        grid = max(np.sqrt(width * height / max(n_want, 1)), 4.0)
        sel = even_select(xy, integer_ranks(score), n_want, grid, int(np.ceil(width / grid)))  # FAST scores: ints
        xy, score = xy[sel], score[sel]
    xy = xy + border
    xs, ys = np.empty(len(score), np.int64), np.empty(len(score), np.int64)
    for i in range(len(score)):
        xs[i], ys[i] = int(xy[i, 0]), int(xy[i, 1])
    m10, m01 = centroid_moments(img, xs, ys, umax)
    return xy, score, m10, m01
