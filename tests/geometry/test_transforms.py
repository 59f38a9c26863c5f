import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeometryError
from geoexplore.geometry import (
    Sim3,
    compose,
    invert,
    make_T,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rotation_angle,
    transform_points,
)
from geoexplore.geometry.transforms import T_BODY_CAM, wxyz_to_xyzw, xyzw_to_wxyz

seeds = st.integers(0, 2**32 - 1)


def random_T(rng):
    return make_T(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3) * 5)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_quaternion_matrix_round_trip(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q_back = matrix_to_quat_xyzw(quat_xyzw_to_matrix(q))
    # q and -q are the same rotation; the canonical sign has w >= 0
    assert np.allclose(q_back, q if q[3] >= 0 else -q, atol=1e-12)
    assert np.allclose(wxyz_to_xyzw(xyzw_to_wxyz(q)), q)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_invert_compose_is_identity(seed):
    rng = np.random.default_rng(seed)
    T = random_T(rng)
    assert np.allclose(compose(T, invert(T)), np.eye(4), atol=1e-12)
    stack = np.stack([random_T(rng) for _ in range(4)])
    assert np.allclose(invert(stack) @ stack, np.eye(4), atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_sim3_apply_compose_inverse(seed):
    rng = np.random.default_rng(seed)
    a = Sim3(float(rng.uniform(0.1, 10)), Rotation.random(random_state=seed % (1 << 31)).as_matrix(),
             rng.normal(size=3))
    b = Sim3(float(rng.uniform(0.1, 10)), Rotation.random(random_state=(seed + 1) % (1 << 31)).as_matrix(),
             rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    assert np.allclose((a @ b).apply(p), a.apply(b.apply(p)))
    assert np.allclose(a.inverse().apply(a.apply(p)), p)
    assert np.allclose(Sim3.from_matrix(a.matrix()).matrix(), a.matrix())
    # apply_pose keeps SE(3) and moves the position like a point
    T = random_T(rng)
    Tp = a.apply_pose(T)
    assert np.allclose(Tp[:3, :3] @ Tp[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.allclose(Tp[:3, 3], a.apply(T[None, :3, 3])[0])


def test_transform_points_and_shape_errors():
    T = make_T(np.eye(3), [1.0, 2.0, 3.0])
    assert np.allclose(transform_points(T, np.zeros((2, 3))), [[1, 2, 3], [1, 2, 3]])
    with pytest.raises(GeometryError, match=r"points must be \(n, 3\), got \(5, 2\)"):
        transform_points(T, np.zeros((5, 2)))
    with pytest.raises(GeometryError, match="scale"):
        Sim3(-1.0, np.eye(3), np.zeros(3))
    with pytest.raises(GeometryError, match="zero norm"):
        quat_xyzw_to_matrix([0, 0, 0, 0])


def test_rotation_angle_and_camera_mount():
    R = Rotation.from_rotvec([0, 0, 0.3]).as_matrix()
    assert np.isclose(rotation_angle(R), 0.3)
    # camera z looks along body x, camera x along body -y (right), camera y along body -z (down)
    R_bc = T_BODY_CAM[:3, :3]
    assert np.allclose(R_bc @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(R_bc @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(R_bc @ [0, 1, 0], [0, 0, -1])


def test_quaternion_conversions_agree_with_scipy_including_half_turns():
    rng = np.random.default_rng(7)
    rots = Rotation.random(500, random_state=7)
    half_turns = Rotation.from_rotvec(rng.normal(size=(50, 3)) * 0 + np.pi * np.eye(3)[rng.integers(0, 3, 50)])
    for r in (rots, half_turns):
        q_ref = r.as_quat()
        q_ref[q_ref[:, 3] < 0] *= -1
        R = r.as_matrix()
        assert np.allclose(quat_xyzw_to_matrix(r.as_quat()), R, atol=1e-12)
        q = matrix_to_quat_xyzw(R)
        assert np.allclose(quat_xyzw_to_matrix(q), R, atol=1e-12)
        assert np.allclose(rotation_angle(R), r.magnitude(), atol=1e-9)
    assert np.allclose(matrix_to_quat_xyzw(rots.as_matrix()), np.where(
        rots.as_quat()[:, 3:] < 0, -rots.as_quat(), rots.as_quat()), atol=1e-12)
