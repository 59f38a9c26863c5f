"""The constraint cuboid Ω: an axis-aligned box that bounds the world, the map and the planner."""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.checks import as_points


@dataclass(frozen=True)
class Cuboid:
    """Axis-aligned box ``[lo, hi]`` in world coordinates, metres.

    The thesis' default is Ω = [−30, 30] × [−30, 30] × [0, 15] (its text says
    z ∈ [−30, 30], but its walls stand at z = 0 and z = 15).
    """

    lo: tuple
    hi: tuple

    def __post_init__(self):
        lo = tuple(float(v) for v in np.ravel(self.lo))
        hi = tuple(float(v) for v in np.ravel(self.hi))
        if len(lo) != 3 or len(hi) != 3:
            raise GeometryError(f"cuboid bounds must be 3-vectors, got {len(lo)} and {len(hi)} values")
        if not all(np.isfinite(lo + hi)):
            raise GeometryError("cuboid bounds must be finite")
        if not all(h > l for l, h in zip(lo, hi)):
            raise GeometryError(f"cuboid must have lo < hi on every axis, got lo={lo} hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @staticmethod
    def thesis_default() -> "Cuboid":
        return Cuboid((-30.0, -30.0, 0.0), (30.0, 30.0, 15.0))

    @property
    def lo_array(self) -> np.ndarray:
        return np.array(self.lo)

    @property
    def hi_array(self) -> np.ndarray:
        return np.array(self.hi)

    @property
    def size(self) -> np.ndarray:
        """(3,) edge lengths, metres."""
        return self.hi_array - self.lo_array

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.hi_array + self.lo_array)

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def contains(self, points, margin: float = 0.0) -> np.ndarray:
        """(n,) bool: inside ``[lo + margin, hi - margin]`` (boundaries included)."""
        P = as_points(points, "points", allow_empty=True)
        return np.all((P >= self.lo_array + margin) & (P <= self.hi_array - margin), axis=1)

    def shrunk(self, margin: float) -> "Cuboid":
        return Cuboid(self.lo_array + margin, self.hi_array - margin)

    def as_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi)}
