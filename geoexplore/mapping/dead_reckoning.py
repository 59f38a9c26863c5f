"""The thesis' position-estimation node for real-life mode: dead reckoning from navdata.

The AR.Drone reports body-frame velocities in mm/s. They are rotated by the
attitude (the heading, yaw about world z; the body is level in steady flight)
into the world and integrated with the trapezoidal rule. The thesis' listing read
the x velocity from ``vz`` and integrated body velocities unrotated; both are fixed here.
Height comes from the altitude sensor when ``use_altitude`` (it does not drift).

The monocular scale comes from the thesis' initialisation protocol: take off,
then a short forward flight; :func:`scale_from_initial_flight` compares the
distance travelled in SLAM units with the dead-reckoned metres.
"""

from collections import deque
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import MappingError
from geoexplore.mapping.alignment import AlignmentFailure
from geoexplore.messages import Navdata


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DeadReckoning:
    """Integrates navdata into a world position.

    Parameters
    ----------
    start_position : (3,) float64
        World position at the first navdata sample, metres.
    use_altitude : bool
        Take z from ``altitude_m`` (plus ``ground_z``) instead of integrating vz.
    ground_z : float
        World height of the ground under the drone, metres.
    yaw_offset : float
        Added to the navdata yaw to get the world heading, radians.
    history : int
        Samples kept for :meth:`trajectory` (the oldest are dropped), so long runs stay bounded.
    """

    def __init__(self, start_position=(0.0, 0.0, 0.0), use_altitude: bool = True, ground_z: float = 0.0,
                 yaw_offset: float = 0.0, history: int = 100_000):
        p = np.asarray(start_position, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise MappingError(f"start_position must be a finite 3-vector, got {start_position}")
        self.use_altitude = bool(use_altitude)
        self.ground_z = float(ground_z)
        self.yaw_offset = float(yaw_offset)
        self._p = p.copy()
        self._last: tuple[float, np.ndarray] | None = None
        self._stamps: deque = deque(maxlen=max(1, int(history)))
        self._positions: deque = deque(maxlen=max(1, int(history)))

    @property
    def position(self) -> np.ndarray:
        return self._p.copy()

    def world_velocity(self, nav: Navdata) -> np.ndarray:
        """(3,) world velocity in m/s: R_z(yaw) · (vx, vy, vz) / 1000."""
        return _rz(nav.yaw + self.yaw_offset) @ nav.velocity_body

    def update(self, nav: Navdata) -> np.ndarray:
        """Integrate one navdata sample; returns the (3,) world position at ``nav.stamp``."""
        t = float(nav.stamp)
        v = self.world_velocity(nav)
        if not (np.isfinite(v).all() and np.isfinite(t)):
            raise MappingError(f"navdata at stamp {nav.stamp} has non-finite values")
        if self._last is not None:
            t0, v0 = self._last
            dt = t - t0
            if dt < 0:
                raise MappingError(f"navdata stamps must increase, got {t} after {t0}")
            self._p = self._p + 0.5 * (v0 + v) * dt  # trapezoidal rule
        self._last = (t, v)
        if self.use_altitude and np.isfinite(nav.altitude_m):
            self._p[2] = self.ground_z + float(nav.altitude_m)
        self._stamps.append(t)
        self._positions.append(self._p.copy())
        return self._p.copy()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (n,) and positions (n, 3) of the last ``history`` updates."""
        if not self._stamps:
            return np.zeros(0), np.zeros((0, 3))
        return np.array(self._stamps), np.array(self._positions)


@dataclass(frozen=True)
class ScaleEstimate:
    """Metres per SLAM unit from the initial flight.

    Attributes
    ----------
    scale : float
    reference_spread, slam_spread : float
        RMS distance of the positions from their mean (metres, SLAM units).
    n_pairs : int
    """

    scale: float
    reference_spread: float
    slam_spread: float
    n_pairs: int

    def __bool__(self) -> bool:
        return True


def scale_from_initial_flight(slam_positions, reference_positions, min_motion: float = 0.3):
    """Scale of monocular SLAM from the thesis' protocol (take off, short forward flight).

    The flight is nearly a straight line, so only the scale is observable (Umeyama's
    rotation would be degenerate): s = RMS spread of the reference positions / RMS
    spread of the SLAM positions, over time-matched samples.

    Parameters
    ----------
    slam_positions : (n, 3) float64
        SLAM positions (arbitrary scale) during the protocol.
    reference_positions : (n, 3) float64
        Dead-reckoned (or true) positions at the same stamps, metres.
    min_motion : float
        Minimum RMS spread of the reference positions, metres.

    Returns
    -------
    ScaleEstimate, or a falsy AlignmentFailure with the reason.
    """
    x = np.asarray(slam_positions, dtype=np.float64)
    y = np.asarray(reference_positions, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise MappingError(f"slam_positions and reference_positions must both be (n, 3), got {x.shape} and {y.shape}")
    ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
    x, y = x[ok], y[ok]
    n = int(x.shape[0])
    if n < 2:
        return AlignmentFailure(f"scale init: only {n} finite pairs", n_pairs=n)
    sy = float(np.sqrt(np.mean(np.sum((y - y.mean(axis=0)) ** 2, axis=1))))
    sx = float(np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1))))
    if sy < min_motion:
        return AlignmentFailure(f"scale init: too little motion ({sy:.3f} m < {min_motion} m)", n_pairs=n)
    if not sx > 1e-12:
        return AlignmentFailure("scale init: SLAM positions do not move", n_pairs=n)
    return ScaleEstimate(sy / sx, sy, sx, n)
