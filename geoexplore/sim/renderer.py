"""The camera renderer plug point: a small Protocol, the frame it returns, and a factory.

Two backends implement it: :class:`geoexplore.sim.render_gl.GLRenderer`
(moderngl, headless EGL; fast) and :class:`geoexplore.sim.render_ray.RayRenderer`
(trimesh + embree ray casting; the fallback). Both project with exactly the
camera's K, OpenCV pixel-centre convention (pixel (u, v)'s centre at integer
coordinates), no distortion, and shade with the same textures, so their images
agree except at silhouette edges.
"""

import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import ARDRONE_FRONT, EUROC_CAM0, PinholeCamera

log = logging.getLogger(__name__)

#: Camera profiles by name (the EuRoC one without its distortion: the renderer is a pure pinhole).
CAMERAS = {"ardrone": ARDRONE_FRONT, "euroc": EUROC_CAM0.undistorted()}


def camera_profile(name: str) -> PinholeCamera:
    """The named camera profile (``ardrone`` or ``euroc``); SimError for another name."""
    if name not in CAMERAS:
        raise SimError(f"unknown camera {name!r} (valid: {', '.join(sorted(CAMERAS))})")
    return CAMERAS[name]


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered view.

    Attributes
    ----------
    grey : (h, w) uint8
        Intensity image.
    depth : (h, w) float32
        Metric z-depth (along the optical axis) in metres; 0 where no surface (sky, nothing).
    """

    grey: np.ndarray
    depth: np.ndarray


@runtime_checkable
class Renderer(Protocol):
    """What a camera renderer offers."""

    camera: PinholeCamera

    def render(self, T_world_cam) -> RenderedFrame:
        """Render the view of a camera at ``T_world_cam`` (4, 4), OpenCV camera frame."""
        ...

    def close(self) -> None:
        """Release the backend's resources; the renderer cannot render afterwards."""
        ...


def check_pose(T_world_cam) -> np.ndarray:
    """Validate a (4, 4) finite rigid transform and return it as float64."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4):
        raise SimError(f"T_world_cam must be (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise SimError("T_world_cam has non-finite entries")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise SimError("T_world_cam rotation is not orthonormal with det +1")
    return T


def make_renderer(world, camera: PinholeCamera | None = None, backend: str = "auto", **kwargs) -> Renderer:
    """Make a renderer of ``world`` for ``camera`` (default: the AR.Drone front camera).

    Parameters
    ----------
    world : World
    camera : PinholeCamera or str, optional
        Intrinsics (distortion is ignored with a warning) or a profile name, ``ardrone`` / ``euroc``.
    backend : {"auto", "gl", "ray"}
        ``auto`` tries GL and falls back to the ray caster with a logged warning
        when no GL context can be made.
    **kwargs
        Passed to the backend (e.g. ``anisotropy`` for GL).
    """
    if camera is None:
        camera = ARDRONE_FRONT
    elif isinstance(camera, str):
        camera = camera_profile(camera)
    if not isinstance(camera, PinholeCamera):
        raise SimError(f"camera must be a PinholeCamera or a profile name, got {type(camera).__name__}")
    if camera.distorted:
        log.warning("renderer ignores the camera's distortion coefficients (renders an ideal pinhole)")
        camera = camera.undistorted()
    if backend not in ("auto", "gl", "ray"):
        raise SimError(f"backend must be auto, gl or ray, got {backend!r}")
    if backend in ("auto", "gl"):
        from geoexplore.sim.render_gl import GLRenderer, GLUnavailableError

        try:
            return GLRenderer(world, camera, **kwargs)
        except GLUnavailableError as exc:
            if backend == "gl":
                raise SimError(f"no GL context: {exc}") from None
            log.warning("no GL context (%s); falling back to the embree ray caster (slower)", exc)
    from geoexplore.sim.render_ray import RayRenderer

    return RayRenderer(world, camera)
