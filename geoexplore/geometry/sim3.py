"""Similarity transforms Sim(3) as an immutable value type."""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.checks import as_matrix, as_points


@dataclass(frozen=True)
class Sim3:
    """A similarity ``x -> s * R @ x + t`` (scale, rotation, translation).

    Attributes
    ----------
    s : float
        Scale, > 0.
    R : (3, 3) float64
        Rotation matrix (det +1).
    t : (3,) float64
        Translation, in the target frame's units (metres).
    """

    s: float
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        s = float(self.s)
        if not np.isfinite(s) or s <= 0:
            raise GeometryError(f"Sim3 scale must be finite and > 0, got {s}")
        R = as_matrix(self.R, (3, 3), "R").copy()
        t = as_matrix(np.ravel(self.t), (3,), "t").copy()
        R.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> "Sim3":
        return Sim3(1.0, np.eye(3), np.zeros(3))

    @staticmethod
    def from_matrix(M) -> "Sim3":
        """From a (4, 4) matrix ``[[sR, t], [0, 1]]``."""
        M = as_matrix(M, (4, 4), "M")
        A = M[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        if s <= 0:
            raise GeometryError("Sim3 matrix has a non-positive determinant")
        return Sim3(s, A / s, M[:3, 3])

    def matrix(self) -> np.ndarray:
        """The (4, 4) matrix ``[[sR, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def apply(self, points) -> np.ndarray:
        """Map (n, 3) points: ``s R p + t`` (the thesis writes ``- t``; that is an erratum)."""
        P = as_points(points, "points", allow_empty=True)
        return self.s * (P @ self.R.T) + self.t

    def apply_pose(self, T_a_b) -> np.ndarray:
        """Map rigid pose(s) (4, 4) or (n, 4, 4) from the source frame into the target frame.

        The rotation part is rotated by R, the position part is mapped by the
        similarity, so the result stays in SE(3) (scale acts on positions only).
        """
        T = np.asarray(T_a_b, dtype=np.float64)
        out = T.copy()
        out[..., :3, :3] = self.R @ T[..., :3, :3]
        out[..., :3, 3] = self.s * np.einsum("ij,...j->...i", self.R, T[..., :3, 3]) + self.t
        return out

    def inverse(self) -> "Sim3":
        Rt = self.R.T
        return Sim3(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def __matmul__(self, other: "Sim3") -> "Sim3":
        """Composition: ``(a @ b).apply(x) == a.apply(b.apply(x))``."""
        if not isinstance(other, Sim3):
            return NotImplemented
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)

    def as_dict(self) -> dict:
        """JSON-ready ``{"scale", "rotation" (3x3 list), "translation" (3 list)}``."""
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist()}
