"""A stamped trajectory of rigid poses as an immutable value type."""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.transforms import make_T, matrix_to_quat_xyzw, quat_xyzw_to_matrix


@dataclass(frozen=True)
class Trajectory:
    """Stamped poses ``T_world_body`` (or ``T_world_cam``; the name says which).

    Attributes
    ----------
    timestamps : (n,) float64
        Seconds. Not required to be sorted here; readers and evaluators check.
    poses_se3 : (n, 4, 4) float64
        ``T_world_x`` for each stamp.
    """

    timestamps: np.ndarray
    poses_se3: np.ndarray

    def __post_init__(self):
        t = np.ascontiguousarray(self.timestamps, dtype=np.float64).reshape(-1)
        P = np.ascontiguousarray(self.poses_se3, dtype=np.float64)
        if P.ndim != 3 or P.shape[1:] != (4, 4):
            raise GeometryError(f"poses_se3 must be (n, 4, 4), got {P.shape}")
        if P.shape[0] != t.shape[0]:
            raise GeometryError(f"timestamps ({t.shape[0]}) and poses_se3 ({P.shape[0]}) differ in length")
        t.flags.writeable = False
        P.flags.writeable = False
        object.__setattr__(self, "timestamps", t)
        object.__setattr__(self, "poses_se3", P)

    @staticmethod
    def from_tum_arrays(timestamps, positions_xyz, orientations_quat_xyzw) -> "Trajectory":
        """From (n,) stamps, (n, 3) positions and (n, 4) quaternions in x, y, z, w order."""
        return Trajectory(timestamps, make_T(quat_xyzw_to_matrix(orientations_quat_xyzw), positions_xyz))

    @staticmethod
    def from_positions(timestamps, positions_xyz) -> "Trajectory":
        """Identity orientations; for metrics that use the translation part only."""
        p = np.asarray(positions_xyz, dtype=np.float64)
        return Trajectory(timestamps, make_T(np.broadcast_to(np.eye(3), (len(p), 3, 3)), p))

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def positions_xyz(self) -> np.ndarray:
        """(n, 3) float64 positions, metres."""
        return self.poses_se3[:, :3, 3]

    @property
    def orientations_quat_xyzw(self) -> np.ndarray:
        """(n, 4) float64 unit quaternions in x, y, z, w order (w >= 0)."""
        return matrix_to_quat_xyzw(self.poses_se3[:, :3, :3])

    @property
    def path_length(self) -> float:
        """Sum of distances between consecutive positions, metres."""
        p = self.positions_xyz
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    def subset(self, index) -> "Trajectory":
        """A new trajectory with the poses at ``index`` (array of ints or bool mask)."""
        return Trajectory(self.timestamps[index], self.poses_se3[index])

    def transformed(self, T_new_world) -> "Trajectory":
        """Left-multiply every pose by a rigid (4, 4) transform."""
        return Trajectory(self.timestamps, np.asarray(T_new_world, dtype=np.float64) @ self.poses_se3)
