import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeometryError
from geoexplore.geometry import Sim3, umeyama


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 20.0), st.integers(3, 200))
def test_recovers_random_sim3_exactly(seed, scale, n):
    rng = np.random.default_rng(seed)
    truth = Sim3(scale, Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 10)
    src = rng.normal(size=(n, 3)) * rng.uniform(0.5, 5, size=3)
    est = umeyama(src, truth.apply(src))
    assert np.isclose(est.s, truth.s, rtol=1e-8)
    assert np.allclose(est.R, truth.R, atol=1e-8)
    assert np.allclose(est.t, truth.t, atol=1e-7 * max(1.0, scale))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_recovers_sim3_from_noisy_copy(seed):
    rng = np.random.default_rng(seed)
    truth = Sim3(float(rng.uniform(0.2, 5)), Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3))
    src = rng.uniform(-5, 5, size=(500, 3))
    dst = truth.apply(src) + rng.normal(scale=0.01, size=(500, 3))
    est = umeyama(src, dst)
    assert abs(est.s / truth.s - 1) < 5e-3
    angle = np.linalg.norm(Rotation.from_matrix(est.R @ truth.R.T).as_rotvec())
    assert angle < np.radians(0.2)


def test_reflection_case_gives_a_rotation():
    # a mirrored copy: the best orthogonal matrix is a reflection; Umeyama must return det +1
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    dst = src * np.array([1.0, 1.0, -1.0])
    est = umeyama(src, dst)
    assert np.isclose(np.linalg.det(est.R), 1.0)


def test_rigid_mode_keeps_scale_one():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    est = umeyama(src, 3.0 * src, with_scale=False)
    assert est.s == 1.0


def test_aligned_point_is_s_R_x_plus_t():
    # the thesis writes s R x - t; the correct map adds t
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    dst = 2.0 * src + np.array([5.0, 0, 0])
    est = umeyama(src, dst)
    assert np.allclose(est.t, [5, 0, 0])
    assert np.allclose(est.apply(src), dst)


@pytest.mark.parametrize(
    "src, message",
    [
        (np.zeros((2, 3)), "at least 3"),
        (np.zeros((10, 3)), "zero variance"),
        (np.outer(np.arange(10.0), [1.0, 2.0, 3.0]), "collinear"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 0, 0]]), "non-finite"),
    ],
)
def test_degenerate_input_raises(src, message):
    with pytest.raises(GeometryError, match=message):
        umeyama(src, src)


def test_shape_mismatch_raises():
    with pytest.raises(GeometryError, match="same shape"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))
