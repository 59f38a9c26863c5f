"""ORB extractor: budgets, spread, orientation, undistortion, plain-OpenCV option, empty images, kernels."""

import pickle
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import SlamError
from geoexplore.geometry import EUROC_CAM0
from geoexplore.slam import _orb_kernels as orb_kernels
from geoexplore.slam.config import OrbConfig
from geoexplore.slam.orb import OrbExtractor, _disc_offsets, _even_select, intensity_centroid_angles, level_budgets

cv2 = pytest.importorskip("cv2")


def textured(w=640, h=360, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8)).astype(np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_level_budgets_geometric_and_sum():
    b = level_budgets(1000, 1.2, 8)
    assert b.sum() == 1000
    ratios = b[1:-1] / b[:-2]
    assert np.allclose(ratios, 1 / 1.2, atol=0.02)


def test_extractor_budget_levels_and_border():
    img = textured()
    f = OrbExtractor(OrbConfig())(img)
    assert 950 <= len(f) <= 1000
    assert f.descriptors.shape == (len(f), 32) and f.descriptors.dtype == np.uint8
    counts = np.bincount(f.levels, minlength=8)
    assert (counts > 0).all()  # every octave contributes
    assert counts[0] > counts[7]
    assert f.uv[:, 0].min() >= 15 and f.uv[:, 0].max() <= 640 - 15
    assert np.array_equal(f.uv, f.uv_un)  # no camera -> no undistortion


def test_even_spread_beats_plain_opencv():
    """ORB-SLAM's distribution covers more of the image than cv2.ORB's best-score selection."""
    img = textured(seed=3)
    img[:, :320] = cv2.GaussianBlur(img[:, :320], (0, 0), 4)  # weak texture on the left half

    def coverage(f):
        lv0 = f.uv[f.levels == 0]
        cells = set(map(tuple, (lv0 // 40).astype(int).tolist()))
        return len(cells)

    ours = OrbExtractor(OrbConfig())(img)
    plain = OrbExtractor(OrbConfig(method="opencv"))(img)
    assert coverage(ours) > coverage(plain)
    assert (ours.uv[:, 0] < 320).sum() > (plain.uv[:, 0] < 320).sum()


def test_orientation_of_a_gradient_patch():
    img = np.tile(np.arange(64, dtype=np.uint8) * 3, (64, 1))  # brighter to the right -> angle 0
    a = intensity_centroid_angles(img, np.array([[32, 32]]))
    assert min(a[0], 360 - a[0]) < 1.0
    a90 = intensity_centroid_angles(np.ascontiguousarray(img.T), np.array([[32, 32]]))  # brighter downwards
    assert abs(a90[0] - 90.0) < 1.0


def test_rotation_invariant_descriptors():
    img = textured(480, 480, seed=5)
    ex = OrbExtractor(OrbConfig(n_features=800))
    f1, f2 = ex(img), ex(cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE))
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    good = 0
    for m in bf.match(f1.descriptors, f2.descriptors):
        x, y = f1.uv[m.queryIdx]
        x2, y2 = f2.uv[m.trainIdx]
        good += abs(x2 - (479 - y)) < 3 and abs(y2 - x) < 3
    assert good > 0.5 * len(f1)


def test_keypoints_undistorted_with_camera():
    # EuRoC cam0's radial-tangential distortion (EUROC_CAM0 itself carries none)
    cam = replace(EUROC_CAM0, dist=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)).scaled(640 / 752)
    f = OrbExtractor(OrbConfig(), cam)(textured(cam.width, cam.height))
    assert not np.allclose(f.uv, f.uv_un)
    assert np.allclose(f.uv_un, cam.undistort_pixels(f.uv))


@pytest.mark.parametrize("value", [0, 255])
def test_flat_images_give_no_features(value):
    f = OrbExtractor()(np.full((360, 640), value, np.uint8))
    assert len(f) == 0 and f.descriptors.shape == (0, 32)


def test_bad_input():
    with pytest.raises(SlamError):
        OrbExtractor(OrbConfig(method="sift"))
    with pytest.raises(SlamError):
        OrbExtractor()(np.zeros((4, 4, 4, 4), np.uint8))


def test_real_image_budget(shared_data):
    img = cv2.imread(str(sorted((shared_data / "euroc_v101_static/mav0/cam0/data").glob("*.png"))[0]), 0)
    f = OrbExtractor(OrbConfig(), EUROC_CAM0)(img)
    assert len(f) > 900


# --- the numba kernels, pinned bit for bit against OpenCV and straightforward numpy versions ---------------------

def fast_opencv(img, t):
    """cv2's FAST (non-maximum suppression on): (n, 2) int pixels in its order, (n,) responses."""
    kps = cv2.FastFeatureDetector_create(t, True).detect(img)
    if not kps:
        return np.zeros((0, 2), int), np.zeros(0)
    return cv2.KeyPoint_convert(kps).astype(int), np.array([k.response for k in kps])


def detect_level_opencv(limg, border, n_want, t_hi=20, t_lo=7, cs=30):
    """The extractor's FAST step written with cv2.FastFeatureDetector, as ORB-SLAM runs it.

    FAST ``t_hi`` on the crop; FAST ``t_lo`` on each empty cell's crop (3 px margin) when at most
    ``max(4, cells // 4)`` are empty, else once on the crop, keeping empty cells' corners (every k-th
    beyond ``8 n_want``). Returns crop pixels (n, 2) and scores (n,) in that order.
    """
    inner = limg[border:-border, border:-border]
    h, w = inner.shape
    ncx, ncy = -(-w // cs), -(-h // cs)
    xy, sc = fast_opencv(inner, t_hi)
    occupied = np.zeros(ncx * ncy, bool)
    occupied[(xy[:, 1] // cs) * ncx + xy[:, 0] // cs] = True
    parts = [(xy, sc)]
    empty = np.flatnonzero(~occupied)
    if 0 < len(empty) <= max(4, len(occupied) // 4):
        for c in empty:
            x0, y0 = (c % ncx) * cs, (c // ncx) * cs
            xa, ya = max(x0 - 3, 0), max(y0 - 3, 0)
            p, s = fast_opencv(inner[ya : y0 + cs + 3, xa : x0 + cs + 3], t_lo)
            p = p + (xa, ya)
            keep = (p[:, 0] >= x0) & (p[:, 0] < x0 + cs) & (p[:, 1] >= y0) & (p[:, 1] < y0 + cs)
            parts.append((p[keep], s[keep]))
    elif len(empty):
        p, s = fast_opencv(inner, t_lo)
        keep = np.flatnonzero(~occupied[(p[:, 1] // cs) * ncx + p[:, 0] // cs])
        if len(keep) > 8 * n_want:
            keep = keep[:: -(-len(keep) // (8 * n_want))]
        parts.append((p[keep], s[keep]))
    return np.concatenate([p for p, _ in parts]).astype(float), np.concatenate([s for _, s in parts]), len(empty)


def even_select_reference(xy, score, n_keep, width, height):
    """Round-robin selection by lexsort: rank in cell by (score desc, index), keep the first by (rank, score, index)."""
    n = len(score)
    if n <= n_keep:
        return np.arange(n)
    cell = max(np.sqrt(width * height / max(n_keep, 1)), 4.0)
    nx = int(np.ceil(width / cell))
    cid = (xy[:, 1] // cell).astype(np.int64) * nx + (xy[:, 0] // cell).astype(np.int64)
    idx = np.arange(n)
    order = np.lexsort((idx, -score, cid))
    rank = np.zeros(n, np.int64)
    for j in range(1, n):
        if cid[order[j]] == cid[order[j - 1]]:
            rank[order[j]] = rank[order[j - 1]] + 1
    return np.sort(np.lexsort((idx, -score, rank))[:n_keep])


def centroid_angles_reference(image, xy, radius=15):
    """Intensity centroid by a float32 gather over the disc and two mat-vecs (the numpy version)."""
    dx, dy = _disc_offsets(radius)
    vals = image[xy[:, 1, None] + dy[None], xy[:, 0, None] + dx[None]].astype(np.float32)
    m10, m01 = vals @ dx.astype(np.float32), vals @ dy.astype(np.float32)
    return np.degrees(np.arctan2(m01, m10)) % 360.0


def real_frames(shared_data, n=3):
    paths = sorted((shared_data / "euroc_v101_static/mav0/cam0/data").glob("*.png"))
    return [cv2.imread(str(p), 0) for p in paths[:: max(len(paths) // n, 1)][:n]]


@pytest.mark.parametrize("t", [0, 1, 7, 20, 60])
def test_fast_score_map_gives_opencv_corners(t):
    """Corners at t = the score map's strict 8-neighbour peaks >= max(t, 1): same pixels, order, responses as cv2."""
    img = textured(200, 120, seed=t)
    img = cv2.add(img, np.random.default_rng(t).integers(0, 30, img.shape, dtype=np.uint8))
    margin = 5
    S = orb_kernels.fast_score_map(img, margin, t).astype(int)
    core = S[1:-1, 1:-1]
    peak = core >= max(t, 1)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                peak &= core > S[1 + dr : S.shape[0] - 1 + dr, 1 + dc : S.shape[1] - 1 + dc]
    rows, cols = np.nonzero(peak)
    xy, resp = fast_opencv(img[margin:-margin, margin:-margin], t)
    assert len(xy) >= 5  # not vacuous (threshold 60 leaves few)
    assert np.array_equal(np.c_[cols, rows] + 3, xy)
    assert np.array_equal(core[rows, cols], resp)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(7, 60), w=st.integers(7, 60), t=st.integers(0, 80),
       blur=st.booleans())
def test_fast_score_map_property(seed, h, w, t, blur):
    img = np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)
    if blur:
        img = cv2.GaussianBlur(img, (3, 3), 0)
    S = orb_kernels.fast_score_map(img, 0, t)
    pad = np.zeros((S.shape[0] + 2, S.shape[1] + 2), np.int64)
    pad[1:-1, 1:-1] = S
    core = pad[2:-2, 2:-2]
    peak = core >= max(t, 1)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                peak &= core > pad[2 + dr : pad.shape[0] - 2 + dr, 2 + dc : pad.shape[1] - 2 + dc]
    rows, cols = np.nonzero(peak)
    xy, resp = fast_opencv(img, t)
    assert np.array_equal(np.c_[cols, rows].reshape(-1, 2) + 3, xy.reshape(-1, 2))
    assert np.array_equal(core[rows, cols], resp)


def _low_contrast(img, factor):
    return (128 + (img.astype(float) - 128) * factor).astype(np.uint8)


@pytest.mark.parametrize("case", ["textured", "few_empty", "many_empty", "many_empty_subsampled"])
def test_level_corners_match_opencv_cells(case):
    """The numba FAST step equals the cv2 FAST step with its cell fallback, on each of its three branches."""
    img = textured(400, 260, seed=11)
    n_want = 150
    if case == "textured":  # speckle, so that every cell has a FAST-20 corner
        img = cv2.add(img, np.random.default_rng(1).integers(0, 80, img.shape, dtype=np.uint8))
    elif case == "few_empty":
        img[100:160, 150:240] = _low_contrast(img[100:160, 150:240], 0.12)
    elif case.startswith("many_empty"):
        img[:, 60:] = _low_contrast(img[:, 60:], 0.12)
        n_want = 5 if case.endswith("subsampled") else 400
    border = 16
    ref_xy, ref_s, n_empty = detect_level_opencv(img, border, n_want)
    cells = -(-(400 - 2 * border) // 30) * -(-(260 - 2 * border) // 30)
    expect = {"textured": n_empty == 0, "few_empty": 0 < n_empty <= max(4, cells // 4)}.get(case, n_empty > cells // 4)
    assert expect, (case, n_empty, cells)
    S = orb_kernels.fast_score_map(img, border, 7)
    xy, s = orb_kernels.level_corners(S, 400 - 2 * border, 260 - 2 * border, 30, 20, 7, n_want)
    assert np.array_equal(xy, ref_xy) and np.array_equal(s, ref_s)


def test_level_corners_match_opencv_on_real_frames(shared_data):
    ex = OrbExtractor(OrbConfig())
    for img in real_frames(shared_data, 2):
        for lvl, limg in enumerate(ex.pyramid(img)):
            ref_xy, ref_s, _ = detect_level_opencv(limg, 16, int(ex.budgets[lvl]))
            h, w = limg.shape
            xy, s = orb_kernels.level_corners(orb_kernels.fast_score_map(limg, 16, 7), w - 32, h - 32, 30, 20, 7,
                                              int(ex.budgets[lvl]))
            assert np.array_equal(xy, ref_xy) and np.array_equal(s, ref_s)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400), frac=st.floats(0.01, 1.0), integral=st.booleans(),
       width=st.integers(10, 700), height=st.integers(10, 500), ties=st.integers(1, 300))
def test_even_select_matches_lexsort_reference(seed, n, frac, integral, width, height, ties):
    rng = np.random.default_rng(seed)
    n_keep = max(int(n * frac), 1)
    xy = rng.random((n, 2)) * (width, height) - rng.integers(0, 2) * 20.0  # sometimes partly negative
    if integral:  # FAST-like: integer pixels and integer scores with many ties
        xy = np.floor(xy)
        score = rng.integers(7, 7 + ties, n).astype(float)
    else:
        score = np.round(rng.normal(0, 1, n), rng.integers(0, 4))  # rounded floats: ties again
    got = _even_select(xy, score, n_keep, width, height)
    assert np.array_equal(got, even_select_reference(xy, score, n_keep, width, height))
    assert len(got) == min(n, n_keep)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300), smooth=st.booleans(), extreme=st.booleans())
def test_centroid_angles_match_float32_reference(seed, n, smooth, extreme):
    """Integer moments then float32 atan2 give the float32 mat-vec's angles bit for bit."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (90, 120), dtype=np.uint8)
    if smooth:
        img = cv2.GaussianBlur(img, (0, 0), 3)
    if extreme:  # largest |m10|: saturated on one side of each keypoint column
        img = np.where(np.arange(120)[None] % 40 >= 20, 255, 0).astype(np.uint8) * np.ones((90, 1), np.uint8)
    xy = np.c_[rng.integers(15, 120 - 15, n), rng.integers(15, 90 - 15, n)]
    got = intensity_centroid_angles(img, xy)
    ref = centroid_angles_reference(img, xy)
    assert got.dtype == ref.dtype and np.array_equal(got, ref)


def test_extractor_matches_opencv_numpy_pipeline(shared_data):
    """The whole extractor against the same steps written with cv2 FAST, lexsort and the float32 centroid."""
    ex = OrbExtractor(OrbConfig(), EUROC_CAM0)
    brief = cv2.ORB_create(nfeatures=1000, scaleFactor=1.2, nlevels=1, edgeThreshold=19, patchSize=31)
    for img in [textured(seed=2), *real_frames(shared_data, 2)]:
        f = ex(img)
        uv, lv, ang, resp, desc = [], [], [], [], []
        for lvl, limg in enumerate(ex.pyramid(img)):
            n_want = int(ex.budgets[lvl])
            h, w = limg.shape
            xy, s, _ = detect_level_opencv(limg, 16, n_want)
            sel = even_select_reference(xy, s, n_want, w - 32, h - 32)
            xy, s = xy[sel] + 16, s[sel]
            a = centroid_angles_reference(limg, xy.astype(int))
            kps = [cv2.KeyPoint(float(x), float(y), 31.0, float(t)) for (x, y), t in zip(xy, a)]
            _, d = brief.compute(limg, kps)
            uv.append((xy + 0.5) * (img.shape[1] / w, img.shape[0] / h) - 0.5)
            lv.append(np.full(len(xy), lvl, np.int32))
            ang.append(a)
            resp.append(s)
            desc.append(d)
        for got, want in [(f.uv, uv), (f.levels, lv), (f.angles, ang), (f.responses, resp), (f.descriptors, desc)]:
            want = np.concatenate(want)
            assert got.dtype == want.dtype and np.array_equal(got, want)


def test_extractor_pickles_and_rebuilds():
    cam = replace(EUROC_CAM0, dist=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)).scaled(640 / 752)
    ex = OrbExtractor(OrbConfig(n_features=500), cam)
    clone = pickle.loads(pickle.dumps(ex))
    assert clone.config == ex.config and clone.camera == ex.camera
    img = textured(cam.width, cam.height, seed=4)
    a, b = ex(img), clone(img)
    for name in ("uv", "uv_un", "levels", "angles", "responses", "descriptors"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
