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

    Non-unit quaternions are normalised; a zero quaternion raises. Pure numpy:
    importing scipy.spatial costs a third of a second at start-up, which the
    ``evaluate`` command's wall time cannot afford.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise GeometryError(f"quaternion must have 4 components, got shape {q.shape}")
    norms = np.linalg.norm(q, axis=-1)
    if np.any(norms < 1e-12) or not np.isfinite(q).all():
        raise GeometryError("quaternion has zero norm or non-finite values")
    x, y, z, w = np.moveaxis(q / norms[..., None], -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrices (…, 3, 3) to unit quaternions (…, 4), x, y, z, w, with w >= 0.

    Shepperd's method: branch on the largest of w², x², y², z² for stability.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise GeometryError(f"R must be (..., 3, 3), got {R.shape}")
    M = R.reshape(-1, 3, 3)
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    diag = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], tr], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((M.shape[0], 4))
    # case w largest
    i = k == 3
    s = np.sqrt(1.0 + tr[i]) * 2
    q[i] = np.stack([(M[i, 2, 1] - M[i, 1, 2]) / s, (M[i, 0, 2] - M[i, 2, 0]) / s,
                     (M[i, 1, 0] - M[i, 0, 1]) / s, 0.25 * s], axis=1)
    i = k == 0
    s = np.sqrt(1.0 + M[i, 0, 0] - M[i, 1, 1] - M[i, 2, 2]) * 2
    q[i] = np.stack([0.25 * s, (M[i, 0, 1] + M[i, 1, 0]) / s, (M[i, 0, 2] + M[i, 2, 0]) / s,
                     (M[i, 2, 1] - M[i, 1, 2]) / s], axis=1)
    i = k == 1
    s = np.sqrt(1.0 + M[i, 1, 1] - M[i, 0, 0] - M[i, 2, 2]) * 2
    q[i] = np.stack([(M[i, 0, 1] + M[i, 1, 0]) / s, 0.25 * s, (M[i, 1, 2] + M[i, 2, 1]) / s,
                     (M[i, 0, 2] - M[i, 2, 0]) / s], axis=1)
    i = k == 2
    s = np.sqrt(1.0 + M[i, 2, 2] - M[i, 0, 0] - M[i, 1, 1]) * 2
    q[i] = np.stack([(M[i, 0, 2] + M[i, 2, 0]) / s, (M[i, 1, 2] + M[i, 2, 1]) / s, 0.25 * s,
                     (M[i, 1, 0] - M[i, 0, 1]) / s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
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
    """Angle (radians) of rotation matrix/matrices (…, 3, 3), robust near 0 and pi.

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` keeps full precision at small
    angles, where ``arccos`` of the trace loses half the digits.
    """
    R = np.asarray(R, dtype=np.float64)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return np.arctan2(0.5 * np.linalg.norm(v, axis=-1), 0.5 * (tr - 1.0))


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
