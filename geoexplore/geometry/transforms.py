"""SE(3) helpers on 4x4 float64 arrays and quaternion conversions.

Conventions
-----------
* ``T_a_b`` maps points in frame b to frame a: ``p_a = T_a_b @ p_b``.
* Quaternions are named by their component order in every function name.
  TUM files store ``qx qy qz qw`` (scalar last, ``xyzw``); evo's internal arrays
  are ``wxyz``. geoexplore's internal convention is **xyzw** (scipy's).
* All functions accept a single transform (4, 4) or a stack (n, 4, 4) where stated.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from geoexplore.errors import GeometryError


def make_T(R, t) -> np.ndarray:
    """Build a (4, 4) transform (or a stack (n, 4, 4)) from rotation(s) and translation(s).

    Parameters
    ----------
    R : (3, 3) or (n, 3, 3) float64
    t : (3,) or (n, 3) float64, metres
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3 or R.shape[:-2] != t.shape[:-1]:
        raise GeometryError(f"R must be (..., 3, 3) and t (..., 3) alike, got {R.shape} and {t.shape}")
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T) -> np.ndarray:
    """Invert a rigid transform (4, 4) or a stack (n, 4, 4) without a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts) -> np.ndarray:
    """Compose transforms left to right: ``compose(A, B, C) = A @ B @ C`` (broadcasts stacks)."""
    if not Ts:
        raise GeometryError("compose needs at least one transform")
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T, points) -> np.ndarray:
    """Apply a (4, 4) transform to (n, 3) points; returns (n, 3) float64."""
    T = np.asarray(T, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    if T.shape != (4, 4):
        raise GeometryError(f"T must be (4, 4), got {T.shape}")
    if P.ndim != 2 or P.shape[1] != 3:
        raise GeometryError(f"points must be (n, 3), got {P.shape}")
    return P @ T[:3, :3].T + T[:3, 3]


def to_Rt(T) -> tuple[np.ndarray, np.ndarray]:
    """Split (…, 4, 4) into rotation (…, 3, 3) and translation (…, 3) copies."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


def quat_xyzw_to_matrix(q) -> np.ndarray:
    """Quaternion(s) (…, 4) in x, y, z, w order to rotation matrices (…, 3, 3).

    Non-unit quaternions are normalised; a zero quaternion raises.
    """
    q = np.asarray(q, dtype=np.float64)
    norms = np.linalg.norm(q, axis=-1)
    if np.any(norms < 1e-12) or not np.isfinite(q).all():
        raise GeometryError("quaternion has zero norm or non-finite values")
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrices (…, 3, 3) to unit quaternions (…, 4), x, y, z, w, with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q[q[:, 3] < 0] *= -1.0  # one canonical sign, so round trips compare exactly
    return q.reshape(R.shape[:-2] + (4,))


def xyzw_to_wxyz(q) -> np.ndarray:
    """Reorder quaternion(s) from x, y, z, w to w, x, y, z."""
    q = np.asarray(q, dtype=np.float64)
    return q[..., [3, 0, 1, 2]]


def wxyz_to_xyzw(q) -> np.ndarray:
    """Reorder quaternion(s) from w, x, y, z to x, y, z, w."""
    q = np.asarray(q, dtype=np.float64)
    return q[..., [1, 2, 3, 0]]


def poses_from_tum(positions_xyz, orientations_quat_xyzw) -> np.ndarray:
    """Stack (n, 3) positions and (n, 4) xyzw quaternions into (n, 4, 4) poses."""
    return make_T(quat_xyzw_to_matrix(orientations_quat_xyzw), positions_xyz)


def rotation_angle(R) -> np.ndarray:
    """Angle (radians) of rotation matrix/matrices (…, 3, 3), robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    return np.linalg.norm(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec(), axis=-1).reshape(R.shape[:-2])


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about world z by ``yaw`` radians, (3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def skew(v) -> np.ndarray:
    """Skew-symmetric (3, 3) matrix of a 3-vector: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# The front camera on the drone: body x forward, y left, z up; camera x right, y down, z forward.
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BODY_CAM = make_T(R_BODY_CAM, np.zeros(3))
