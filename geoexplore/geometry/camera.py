"""Pinhole camera with OpenCV's radial-tangential (plumb-bob) distortion.

Camera frame is OpenCV's: x right, y down, z forward. Pixel centres are at
integer coordinates (OpenCV convention). Distortion coefficients are
``(k1, k2, p1, p2[, k3])``, as in EuRoC's ``sensor.yaml`` and OpenCV.
"""

from dataclasses import dataclass, field, replace

import numpy as np

from geoexplore.errors import GeometryError
from geoexplore.geometry.checks import as_points


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics and distortion of a pinhole camera.

    Attributes
    ----------
    width, height : int
        Image size, pixels.
    fx, fy, cx, cy : float
        Focal lengths and principal point, pixels.
    dist : tuple of float
        ``(k1, k2, p1, p2, k3)``; shorter tuples are padded with zeros.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self):
        d = tuple(float(v) for v in self.dist)
        if len(d) not in (0, 4, 5):
            raise GeometryError(f"dist must have 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {len(d)}")
        d = (d + (0.0,) * 5)[:5]
        object.__setattr__(self, "dist", d)
        for name in ("fx", "fy"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise GeometryError(f"{name} must be finite and > 0, got {v}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise GeometryError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @staticmethod
    def from_K(K, width: int, height: int, dist=()) -> "PinholeCamera":
        """From a (3, 3) intrinsic matrix."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise GeometryError(f"K must be (3, 3), got {K.shape}")
        return PinholeCamera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(dist))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return any(v != 0.0 for v in self.dist)

    def undistorted(self) -> "PinholeCamera":
        """The same intrinsics without distortion (for undistorted keypoints)."""
        return replace(self, dist=(0.0,) * 5)

    def scaled(self, factor: float) -> "PinholeCamera":
        """Intrinsics for an image resized by ``factor`` (OpenCV pixel-centre convention)."""
        f = float(factor)
        if not f > 0:
            raise GeometryError(f"factor must be > 0, got {factor}")
        w, h = max(1, round(self.width * f)), max(1, round(self.height * f))
        sx, sy = w / self.width, h / self.height
        return PinholeCamera(
            w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist
        )

    # --- normalised-plane distortion -------------------------------------------------
    def distort_normalized(self, xy) -> np.ndarray:
        """Apply distortion to (n, 2) normalised coordinates ``(X/Z, Y/Z)``."""
        xy = np.asarray(xy, dtype=np.float64)
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xy_d, iterations: int = 20) -> np.ndarray:
        """Invert :meth:`distort_normalized` by Gauss-Newton on each point.

        Newton converges where OpenCV's plain fixed-point iteration is slow,
        which matters at EuRoC's image corners (k1 = -0.283).
        """
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if not self.distorted:
            return xy_d.copy()
        k1, k2, p1, p2, k3 = self.dist
        xy = xy_d.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            res = self.distort_normalized(xy) - xy_d
            # Jacobian of the distortion map
            j11 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            dx = (j22 * res[:, 0] - j12 * res[:, 1]) / det
            dy = (-j21 * res[:, 0] + j11 * res[:, 1]) / det
            xy = xy - np.stack([dx, dy], axis=1)
            if np.max(np.abs(res)) < 1e-14:
                break
        return xy

    # --- pixels ----------------------------------------------------------------------
    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project (n, 3) camera-frame points to distorted pixels.

        Returns
        -------
        uv : (n, 2) float64
            Pixel coordinates (NaN where the point is not in front of the camera).
        in_front : (n,) bool
            ``Z > 0``.
        """
        P = as_points(points_cam, "points_cam", allow_empty=True)
        z = P[:, 2]
        in_front = z > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = P[:, :2] / z[:, None]
        xy[~in_front] = np.nan
        xy = self.distort_normalized(xy)
        uv = np.empty_like(xy)
        uv[:, 0] = self.fx * xy[:, 0] + self.cx
        uv[:, 1] = self.fy * xy[:, 1] + self.cy
        return uv, in_front

    def undistort_pixels(self, uv) -> np.ndarray:
        """Distorted (n, 2) pixels to the pixels an undistorted camera with the same K would see."""
        uv = as_points(uv, "uv", dim=2, allow_empty=True)
        xy = self.undistort_normalized(np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], 1))
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def unproject(self, uv, depth=None) -> np.ndarray:
        """Distorted (n, 2) pixels to camera-frame points.

        With ``depth`` (n,) metres along z, returns (n, 3) points; without it,
        returns (n, 3) rays with z = 1.
        """
        uv = as_points(uv, "uv", dim=2, allow_empty=True)
        xy = self.undistort_normalized(np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], 1))
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        if depth is None:
            return rays
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        if d.shape[0] != rays.shape[0]:
            raise GeometryError(f"depth must be ({rays.shape[0]},), got {d.shape}")
        return rays * d[:, None]

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """(n,) bool: pixel inside the image with ``margin`` pixels to spare."""
        uv = np.asarray(uv, dtype=np.float64)
        return (
            (uv[:, 0] >= -0.5 + margin)
            & (uv[:, 0] <= self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin)
            & (uv[:, 1] <= self.height - 0.5 - margin)
        )


# The thesis' AR.Drone 2 front camera and the EuRoC cam0 profile (issue 3).
ARDRONE_FRONT = PinholeCamera(640, 360, 374.6706070969281, 374.6706070969281, 320.5, 180.5)
EUROC_CAM0 = PinholeCamera(752, 480, 458.654, 457.296, 367.215, 248.375)
