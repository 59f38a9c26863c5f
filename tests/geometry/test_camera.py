import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import GeometryError
from geoexplore.geometry import ARDRONE_FRONT, PinholeCamera

# EuRoC V1 cam0: the large k1 that must not be ignored
EUROC = PinholeCamera(
    752, 480, 458.654, 457.296, 367.215, 248.375, (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_project_unproject_round_trip_with_distortion(seed):
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(0, 751, 200), rng.uniform(0, 479, 200)], axis=1)
    depth = rng.uniform(0.5, 20, 200)
    pts = EUROC.unproject(uv, depth)
    uv_back, in_front = EUROC.project(pts)
    assert in_front.all()
    assert np.max(np.abs(uv_back - uv)) < 1e-6


def test_undistortion_matters_at_the_corner():
    corner = np.array([[5.0, 5.0]])
    und = EUROC.undistort_pixels(corner)
    # k1 = -0.283 moves the corner by tens of pixels outward
    assert np.linalg.norm(und - corner) > 30
    # and is consistent with the forward model
    xy = (und - [EUROC.cx, EUROC.cy]) / [EUROC.fx, EUROC.fy]
    xd = EUROC.distort_normalized(xy)
    assert np.allclose(xd * [EUROC.fx, EUROC.fy] + [EUROC.cx, EUROC.cy], corner, atol=1e-8)


def test_matches_opencv_projection():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-2, 2, 100), rng.uniform(-1, 1, 100), rng.uniform(1, 5, 100)])
    ours, _ = EUROC.project(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), EUROC.K, np.array(EUROC.dist))
    assert np.allclose(ours, ref.reshape(-1, 2), atol=1e-6)
    und = EUROC.undistort_pixels(ours)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    ref_und = cv2.undistortPoints(ours.reshape(-1, 1, 2), EUROC.K, np.array(EUROC.dist), None, None, EUROC.K, crit)
    assert np.allclose(und, ref_und.reshape(-1, 2), atol=1e-4)


def test_points_behind_the_camera_are_flagged():
    uv, front = ARDRONE_FRONT.project(np.array([[0.0, 0, -1], [0, 0, 2]]))
    assert front.tolist() == [False, True]
    assert np.isnan(uv[0]).all() and np.allclose(uv[1], [320.5, 180.5])


def test_bad_calibration_raises():
    with pytest.raises(GeometryError, match="4 or 5 coefficients"):
        PinholeCamera(640, 480, 500, 500, 320, 240, (0.1, 0.2, 0.3))
    with pytest.raises(GeometryError, match="fx"):
        PinholeCamera(640, 480, -1, 500, 320, 240)
    with pytest.raises(GeometryError, match=r"K must be \(3, 3\)"):
        PinholeCamera.from_K(np.eye(2), 640, 480)


def test_scaled_keeps_pixel_centre_convention():
    half = ARDRONE_FRONT.scaled(0.5)
    assert (half.width, half.height) == (320, 180)
    assert np.isclose(half.cx, (320.5 + 0.5) * 0.5 - 0.5)
