"""ORB extractor: budgets, spread, orientation, undistortion, plain-OpenCV option, empty images."""

from dataclasses import replace

import numpy as np
import pytest

from geoexplore.errors import SlamError
from geoexplore.geometry import EUROC_CAM0
from geoexplore.slam.config import OrbConfig
from geoexplore.slam.orb import OrbExtractor, intensity_centroid_angles, level_budgets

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
