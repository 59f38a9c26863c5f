"""Validation at public boundaries: coerce to float64, check shape, name the argument."""

import numpy as np

from geoexplore.errors import GeometryError


def as_points(points, name: str = "points", dim: int = 3, allow_empty: bool = False) -> np.ndarray:
    """Return ``points`` as a C-contiguous (n, dim) float64 array or raise naming ``name``.

    Raises
    ------
    GeometryError
        If the shape is not (n, dim), a value is not finite, or the array is empty
        and ``allow_empty`` is False.
    """
    arr = np.ascontiguousarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise GeometryError(f"{name} must be (n, {dim}), got {tuple(arr.shape)}")
    if not allow_empty and arr.shape[0] == 0:
        raise GeometryError(f"{name} is empty")
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise GeometryError(f"{name} has a non-finite value at row {bad}")
    return arr


def as_matrix(m, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``m`` as a float64 array of exactly ``shape`` with finite values."""
    arr = np.asarray(m, dtype=np.float64)
    if arr.shape != shape:
        raise GeometryError(f"{name} must be {shape}, got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise GeometryError(f"{name} has non-finite values")
    return arr


def as_stamps(stamps, name: str = "timestamps") -> np.ndarray:
    """Return ``stamps`` as a finite (n,) float64 array."""
    arr = np.ascontiguousarray(stamps, dtype=np.float64)
    if arr.ndim != 1:
        raise GeometryError(f"{name} must be (n,), got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise GeometryError(f"{name} has a non-finite value at index {int(np.flatnonzero(~np.isfinite(arr))[0])}")
    return arr
