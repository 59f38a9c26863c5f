"""The thesis' transformation-and-constraint node: p' = s R p + t, bounded by Ω.

The thesis published ``/pointcloud_transformed`` and ``/pose_transformed`` and
surrounded Ω with 10,000 wall points per side; here Ω bounds the map directly,
so points outside it are dropped (and counted), as are non-finite SLAM points.
"""

from dataclasses import dataclass, field

import numpy as np

from geoexplore.errors import MappingError
from geoexplore.geometry import Cuboid, Sim3


@dataclass(frozen=True)
class ConstrainedPoints:
    """Map points in the world frame, inside Ω.

    Attributes
    ----------
    points : (k, 3) float64
        ``s R p + t`` of the kept input points, metres.
    index : (k,) int64
        Their rows in the input.
    n_input, n_nan, n_outside : int
        Input rows, non-finite rows dropped, rows outside Ω dropped.
    """

    points: np.ndarray = field(repr=False)
    index: np.ndarray = field(repr=False)
    n_input: int
    n_nan: int
    n_outside: int

    def __len__(self) -> int:
        return int(self.points.shape[0])


def transform_and_constrain(points, sim3: Sim3, omega: Cuboid | None = None, margin: float = 0.0) -> ConstrainedPoints:
    """Apply ``p' = s R p + t`` to SLAM map points and keep those inside Ω.

    Parameters
    ----------
    points : (n, 3) float64
        Points in the SLAM frame; non-finite rows are dropped and counted.
    sim3 : Sim3
        SLAM frame -> world (from the alignment stage).
    omega : Cuboid, optional
        Ω; None keeps every finite point.
    margin : float
        Keep only points at least this far inside Ω, metres.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise MappingError(f"points must be (n, 3), got {tuple(P.shape)}")
    finite = np.isfinite(P).all(axis=1)
    idx = np.flatnonzero(finite)
    W = sim3.apply(P[finite]) if idx.size else np.zeros((0, 3))
    n_outside = 0
    if omega is not None and idx.size:
        inside = omega.contains(W, margin=margin)
        n_outside = int(np.count_nonzero(~inside))
        W, idx = W[inside], idx[inside]
    W.flags.writeable = False
    idx.flags.writeable = False
    return ConstrainedPoints(W, idx, int(P.shape[0]), int(np.count_nonzero(~finite)), n_outside)


def transform_pose(T_slam_body, sim3: Sim3) -> np.ndarray:
    """World pose(s) of SLAM pose(s) (4, 4) or (n, 4, 4): rotation by R, position by s R p + t."""
    T = np.asarray(T_slam_body, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise MappingError(f"pose must be (4, 4) or (n, 4, 4), got {tuple(T.shape)}")
    if not np.isfinite(T).all():
        raise MappingError("pose has non-finite values")
    return sim3.apply_pose(T)
