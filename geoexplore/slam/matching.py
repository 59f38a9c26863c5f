"""Descriptor matching for the ORB front end (ORB-SLAM ``ORBmatcher`` thresholds).

All functions work on arrays and return index pairs ``(i, j)`` as two (m,) intp arrays.
Hamming distances come from OpenCV's brute-force matcher (full searches), from
``numpy.bitwise_count`` on 64-bit words, or from the numba kernels in :mod:`geoexplore.slam._kernels`
(window search, triangulation search), which return exactly the matches of the tree / masked-matcher
code they replaced, ties included (tests/slam/test_kernels.py pins them against it).
"""

import numpy as np

# ORBmatcher: TH_HIGH for projection searches, TH_LOW for initialisation and triangulation.
TH_HIGH = 100
TH_LOW = 50
HISTO_LENGTH = 30
# grid cell of the projection-search kernel, pixels (search radii are 3-60 px)
_CELL_PX = 16.0


def hamming_pairs(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance of two (n, 32) uint8 descriptor arrays, (n,) int."""
    a = np.ascontiguousarray(d1).view(np.uint64)
    b = np.ascontiguousarray(d2).view(np.uint64)
    return np.bitwise_count(a ^ b).sum(axis=1, dtype=np.int64)


def hamming_matrix(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """(n1, n2) int Hamming distances (numpy; meant for small sets such as a point's observations)."""
    a = np.ascontiguousarray(d1).view(np.uint64)
    b = np.ascontiguousarray(d2).view(np.uint64)
    return np.bitwise_count(a[:, None, :] ^ b[None, :, :]).sum(axis=-1, dtype=np.int64)


def rotation_consistent(angles1: np.ndarray, angles2: np.ndarray) -> np.ndarray:
    """(m,) bool: keep matches whose orientation change falls in the three most frequent bins.

    ORB-SLAM's ``ComputeThreeMaxima``: a 30-bin histogram of ``angle1 - angle2``; the second
    and third bins only count when they hold at least 10 % of the first's votes.
    """
    m = len(angles1)
    if m == 0:
        return np.zeros(0, bool)
    rot = (np.asarray(angles1) - np.asarray(angles2)) % 360.0
    bins = np.minimum((rot * HISTO_LENGTH / 360.0).astype(np.int64), HISTO_LENGTH - 1)
    counts = np.bincount(bins, minlength=HISTO_LENGTH)
    order = np.argsort(-counts, kind="stable")[:3]
    top = counts[order[0]]
    keep_bins = [order[0]] + [b for b in order[1:] if counts[b] >= 0.1 * top and counts[b] > 0]
    return np.isin(bins, keep_bins)


def _order_by(major: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """``np.lexsort((dist, major))``: by ``major``, then ``dist``, ties in input order.

    Hamming distances are integers in [0, 256]: then one stable argsort of ``major * 257 + dist``
    gives the same order at a third of lexsort's cost.
    """
    if len(dist) and np.all(dist == np.floor(dist)) and dist.min() >= 0 and dist.max() <= 256:
        key = np.asarray(major, np.int64) * 257 + dist.astype(np.int64)
        return np.argsort(key, kind="stable")
    return np.lexsort((dist, major))


def _unique_targets(qi, ti, d):
    """Keep one match per target index: the one with the smallest distance."""
    if len(qi) == 0:
        return qi, ti, d
    order = _order_by(ti, d)
    ti_s = ti[order]
    first = np.r_[True, ti_s[1:] != ti_s[:-1]]
    keep = np.sort(order[first])
    return qi[keep], ti[keep], d[keep]


def search_by_projection(proj_uv, proj_desc, proj_level, frame_uv, frame_desc, frame_levels, radius,
                         tree=None, max_dist=TH_HIGH, ratio=0.9, level_window=(-1, 1), frame_taken=None,
                         angles=None):
    """Match projected map points to frame keypoints inside a window around each projection.

    Parameters
    ----------
    proj_uv : (n, 2) float64
        Projections of the map points, undistorted pixels.
    proj_desc : (n, 32) uint8
        Map point descriptors.
    proj_level : (n,) int
        Predicted pyramid level of each point.
    frame_uv, frame_desc, frame_levels : (m, 2), (m, 32), (m,)
        Undistorted keypoints of the frame.
    radius : float or (n,) float
        Search radius, pixels.
    tree : scipy.spatial.cKDTree, optional
        Tree over ``frame_uv`` (built when missing).
    max_dist : int
        Largest accepted Hamming distance.
    ratio : float
        Best must be below ``ratio`` times the second best (when both are on the same level).
    level_window : (int, int)
        Accepted keypoint levels relative to ``proj_level``.
    frame_taken : (m,) bool, optional
        Keypoints already matched, skipped.
    angles : ((n,) float, (m,) float), optional
        Keypoint angles for the rotation-consistency check.

    Returns
    -------
    qi, fi : (k,) intp
        Map point index and frame keypoint index of each match, unique in ``fi``.
    """
    n = len(proj_uv)
    m = len(frame_uv)
    if n == 0 or m == 0:
        e = np.zeros(0, np.intp)
        return e, e.copy()
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(frame_uv)
    from geoexplore.slam import _kernels

    # ties between equal Hamming distances go to the keypoint listed first by the tree's
    # query_ball_point, i.e. the earlier one in tree.indices (see _kernels)
    rank = np.empty(m, np.int64)
    rank[tree.indices] = np.arange(m)
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)))
    taken = np.zeros(m, bool) if frame_taken is None else np.ascontiguousarray(frame_taken, bool)
    bq, bc = _kernels.projection_search(
        np.ascontiguousarray(proj_uv, np.float64), _words(proj_desc), np.ascontiguousarray(proj_level, np.int64), r,
        np.ascontiguousarray(frame_uv, np.float64), _words(frame_desc), np.ascontiguousarray(frame_levels, np.int64),
        rank, taken, int(level_window[0]), int(level_window[1]), float(max_dist), float(ratio), _CELL_PX)
    if angles is not None and len(bq):
        rc = rotation_consistent(angles[0][bq], angles[1][bc])
        bq, bc = bq[rc], bc[rc]
    return bq.astype(np.intp), bc.astype(np.intp)


def _words(desc: np.ndarray) -> np.ndarray:
    """(n, 32) uint8 descriptors as (n, 4) uint64 words."""
    return np.ascontiguousarray(desc, np.uint8).reshape(-1, 32).view(np.uint64)


def match_masked(desc1, desc2, mask=None, max_dist=TH_LOW, ratio=0.9):
    """Nearest-neighbour descriptor matching with a ratio test, optionally restricted by a mask.

    Parameters
    ----------
    desc1, desc2 : (n1, 32), (n2, 32) uint8
    mask : (n1, n2) bool, optional
        Allowed pairs.

    Returns
    -------
    i1, i2 : (k,) intp
        Matches, unique in ``i2`` (the closer one wins).
    dist : (k,) float64
        Hamming distances.
    """
    import cv2

    e = np.zeros(0, np.intp)
    if len(desc1) == 0 or len(desc2) < 2:
        return e, e.copy(), np.zeros(0)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    m8 = None if mask is None else np.ascontiguousarray(mask, dtype=np.uint8)
    knn = bf.knnMatch(desc1, desc2, k=2, mask=m8) if m8 is not None else bf.knnMatch(desc1, desc2, k=2)
    i1, i2, dd = [], [], []
    for pair in knn:
        if not pair:
            continue
        b = pair[0]
        if b.distance > max_dist:
            continue
        if len(pair) > 1 and b.distance > ratio * pair[1].distance:
            continue
        i1.append(b.queryIdx)
        i2.append(b.trainIdx)
        dd.append(b.distance)
    if not i1:
        return e, e.copy(), np.zeros(0)
    return _unique_targets(np.array(i1, np.intp), np.array(i2, np.intp), np.array(dd, np.float64))


def search_for_initialization(f1, f2, window=100.0, max_dist=TH_LOW, ratio=0.9, max_level=None,
                              check_orientation=True):
    """Matches between two frames for monocular initialisation (ORB-SLAM ``SearchForInitialization``).

    Each keypoint of ``f1`` is matched to keypoints of ``f2`` on the same level within
    ``window`` pixels; ratio 0.9, Hamming <= 50, then the rotation-consistency check.

    Parameters
    ----------
    f1, f2 : OrbFeatures
    window : float or None
        Search radius, pixels (None: the whole image).
    max_level : int, optional
        Only keypoints up to this level (ORB-SLAM uses level 0 with a doubled budget).

    Returns
    -------
    i1, i2 : (k,) intp
    """
    e = np.zeros(0, np.intp)
    if len(f1) == 0 or len(f2) == 0:
        return e, e.copy()
    out1, out2 = [], []
    # one masked search per pyramid level keeps the masks small (same-level matches only)
    for lvl in np.unique(f1.levels).tolist():
        if max_level is not None and lvl > max_level:
            continue
        a = np.flatnonzero(f1.levels == lvl)
        b = np.flatnonzero(f2.levels == lvl)
        if len(a) == 0 or len(b) < 2:
            continue
        mask = None
        if window is not None:
            pa, pb = f1.uv_un[a], f2.uv_un[b]
            d2 = (pa**2).sum(1)[:, None] + (pb**2).sum(1)[None, :] - 2.0 * pa @ pb.T
            mask = d2 < window * window
        i1, i2, _ = match_masked(f1.descriptors[a], f2.descriptors[b], mask, max_dist=max_dist, ratio=ratio)
        out1.append(a[i1])
        out2.append(b[i2])
    if not out1:
        return e, e.copy()
    i1, i2 = np.concatenate(out1), np.concatenate(out2)
    if check_orientation and len(i1):
        rc = rotation_consistent(f1.angles[i1], f2.angles[i2])
        i1, i2 = i1[rc], i2[rc]
    return i1, i2


def epipolar_distance_sq(F21, uv1, uv2):
    """(n1, n2) squared distance of each ``uv2`` to the epipolar line ``F21 @ [uv1, 1]``, pixels squared."""
    x1 = np.c_[uv1, np.ones(len(uv1))]
    lines = x1 @ F21.T  # (n1, 3): a, b, c
    num = lines[:, None, 0] * uv2[None, :, 0] + lines[:, None, 1] * uv2[None, :, 1] + lines[:, None, 2]
    den = lines[:, 0] ** 2 + lines[:, 1] ** 2
    return num**2 / np.maximum(den, 1e-12)[:, None]


def search_for_triangulation(f1, f2, free1, free2, F21, epipole2=None, scale_factor=1.2, max_dist=TH_LOW,
                             ratio=0.6, check_orientation=True):
    """Matches between unmatched keypoints of two keyframes, checked against the epipolar line.

    ORB-SLAM ``SearchForTriangulation``: Hamming <= 50, ratio 0.6, the match must lie within
    ``sqrt(3.84) sigma`` of the epipolar line (sigma = scale of its level), and far enough
    from the epipole (a point there has no parallax).

    Parameters
    ----------
    f1, f2 : OrbFeatures
    free1, free2 : (n1,), (n2,) bool
        Keypoints without a map point.
    F21 : (3, 3)
        Fundamental matrix mapping pixels of image 1 to epipolar lines in image 2.
    epipole2 : (2,) float, optional
        Projection of camera 1's centre into image 2.

    Returns
    -------
    i1, i2 : (k,) intp
        Indices into ``f1`` and ``f2``.
    """
    a = np.flatnonzero(free1)
    b = np.flatnonzero(free2)
    e = np.zeros(0, np.intp)
    if len(a) == 0 or len(b) < 2:
        return e, e.copy()
    from geoexplore.slam import _kernels

    sig2 = (scale_factor ** (2 * f2.levels[b])).astype(np.float64)
    x1 = np.c_[f1.uv_un[a], np.ones(len(a))]
    lines = x1 @ F21.T  # (n1, 3): a, b, c, as in epipolar_distance_sq
    if epipole2 is not None:
        de = ((f2.uv_un[b] - np.asarray(epipole2)[None]) ** 2).sum(1)
        epi_ok = de >= 100.0 * scale_factor ** f2.levels[b]  # ORB-SLAM: dist^2 < 100 * scale rejected
    else:
        epi_ok = np.ones(len(b), bool)
    # the epipolar, level and epipole masks and the k=2 masked matcher in one pass (same matches)
    i1, i2 = _kernels.triangulation_search(
        np.ascontiguousarray(lines, np.float64), np.ascontiguousarray(f2.uv_un[b], np.float64), 3.84 * sig2,
        f1.levels[a].astype(np.int64), f2.levels[b].astype(np.int64), epi_ok, _words(f1.descriptors[a]),
        _words(f2.descriptors[b]), float(max_dist), float(ratio))
    i1, i2 = a[i1], b[i2]
    if check_orientation and len(i1):
        rc = rotation_consistent(f1.angles[i1], f2.angles[i2])
        i1, i2 = i1[rc], i2[rc]
    return i1, i2
