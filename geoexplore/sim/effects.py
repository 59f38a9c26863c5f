"""Optional image degradations for harder sequences (off by default): exposure changes, motion blur, noise.

EuRoC's medium and difficult sequences are harder because of fast motion
(blur), changing exposure and sensor noise. :func:`apply_effects` reproduces
those on a rendered grey image with a seeded generator; :func:`render_motion_blurred`
renders true motion blur by averaging views along the camera's motion.

Presets: ``none`` (identity), ``medium``, ``difficult`` (see :data:`PRESETS`).
"""

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from geoexplore.errors import SimError


@dataclass(frozen=True)
class EffectsConfig:
    """Image effects; every default is off.

    Attributes
    ----------
    noise_sigma : float
        Std of additive Gaussian read noise, grey levels.
    shot_noise : float
        Photon (Poisson-like) noise: std ``shot_noise * sqrt(grey)``, grey levels.
    blur_px : float
        Length of a linear motion-blur streak, pixels (0 = none).
    blur_angle_deg : float or None
        Streak direction in the image, degrees from +u; None draws one per frame.
    exposure_sigma : float
        Std of the per-frame exposure change, stops (gain ``2**N(0, sigma)``).
    exposure_bias : float
        Constant exposure offset, stops.
    """

    noise_sigma: float = 0.0
    shot_noise: float = 0.0
    blur_px: float = 0.0
    blur_angle_deg: float | None = None
    exposure_sigma: float = 0.0
    exposure_bias: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "blur_angle_deg" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SimError(f"effects {f.name}: expected a finite number, got {v!r}")
            if f.name not in ("blur_angle_deg", "exposure_bias") and v < 0:
                raise SimError(f"effects {f.name}: must be >= 0, got {v!r}")

    @property
    def is_identity(self) -> bool:
        return self == EffectsConfig()


PRESETS = {
    "none": EffectsConfig(),
    "medium": EffectsConfig(noise_sigma=2.0, shot_noise=0.3, blur_px=2.0, exposure_sigma=0.15),
    "difficult": EffectsConfig(noise_sigma=4.0, shot_noise=0.6, blur_px=5.0, exposure_sigma=0.35, exposure_bias=-0.3),
}


def resolve_noise(noise) -> EffectsConfig:
    """An :class:`EffectsConfig` from a preset name, a ``{field: value}`` dict, a config, or None.

    A dict may start from a preset with ``{"preset": "medium", "blur_px": 4}``.
    """
    if noise is None:
        return PRESETS["none"]
    if isinstance(noise, EffectsConfig):
        return noise
    if isinstance(noise, str):
        if noise not in PRESETS:
            raise SimError(f"unknown noise preset {noise!r} (valid: {', '.join(PRESETS)}, or key=value pairs)")
        return PRESETS[noise]
    if isinstance(noise, dict):
        d = dict(noise)
        base = resolve_noise(d.pop("preset", "none"))
        valid = {f.name for f in fields(EffectsConfig)}
        for k in d:
            if k not in valid:
                raise SimError(f"unknown noise setting {k!r} (valid: preset, {', '.join(sorted(valid))})")
        return replace(base, **d)
    raise SimError(f"noise must be a preset name, a dict or an EffectsConfig, got {type(noise).__name__}")


def _line_kernel(length: float, angle: float) -> np.ndarray:
    """A normalised, anti-aliased line kernel of ``length`` pixels at ``angle`` radians."""
    half = length / 2
    r = int(math.ceil(half)) + 1
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    c, s = math.cos(angle), math.sin(angle)
    along = xx * c + yy * s
    across = -xx * s + yy * c
    # coverage of a 1-pixel-wide segment, with linear fall-off at its ends and sides
    k = np.clip(1.0 - np.abs(across), 0, 1) * np.clip(half + 0.5 - np.abs(along), 0, 1)
    return k / k.sum()


def apply_effects(grey, config=None, rng=None) -> np.ndarray:
    """Degrade one (h, w) uint8 image: exposure gain, then motion blur, then noise.

    Parameters
    ----------
    grey : (h, w) uint8
    config : EffectsConfig, preset name or dict
    rng : numpy.random.Generator or int seed
        Draws this frame's exposure, blur direction and noise; seed it per frame
        (e.g. ``default_rng([seed, frame_index])``) for reproducible sequences.

    Returns
    -------
    (h, w) uint8
        A new image (the input when every effect is off).
    """
    cfg = resolve_noise(config)
    img = np.asarray(grey)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise SimError(f"grey must be an (h, w) uint8 image, got {img.shape} {img.dtype}")
    if cfg.is_identity:
        return img.copy()
    rng = np.random.default_rng(rng)
    out = img.astype(np.float32)
    stops = cfg.exposure_bias + (rng.normal(0.0, cfg.exposure_sigma) if cfg.exposure_sigma > 0 else 0.0)
    if stops != 0.0:
        out *= np.float32(2.0**stops)
    if cfg.blur_px > 0:
        from scipy.ndimage import correlate

        angle = math.radians(cfg.blur_angle_deg) if cfg.blur_angle_deg is not None else rng.uniform(0, math.pi)
        out = correlate(out, _line_kernel(cfg.blur_px, angle).astype(np.float32), mode="nearest")
    if cfg.shot_noise > 0 or cfg.noise_sigma > 0:
        sigma = np.sqrt(cfg.noise_sigma**2 + cfg.shot_noise**2 * np.maximum(out, 0.0))
        out = out + sigma * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_motion_blurred(renderer, T_world_cam_start, T_world_cam_end, samples: int = 5):
    """True motion blur: the mean of ``samples`` renders along the camera's motion (SE(3) interpolation).

    Parameters
    ----------
    renderer : Renderer
    T_world_cam_start, T_world_cam_end : (4, 4)
        Camera poses at shutter open and close.
    samples : int
        Views averaged (>= 1).

    Returns
    -------
    RenderedFrame
        The averaged grey image, and the depth of the mid-exposure view.
    """
    from scipy.spatial.transform import Rotation, Slerp

    from geoexplore.sim.renderer import RenderedFrame

    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise SimError(f"samples must be a positive integer, got {samples!r}")
    A = np.asarray(T_world_cam_start, np.float64)
    B = np.asarray(T_world_cam_end, np.float64)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))
    acc = None
    mid = None
    for i, s in enumerate(np.linspace(0.0, 1.0, int(samples)) if samples > 1 else [0.5]):
        T = np.eye(4)
        T[:3, :3] = slerp([s]).as_matrix()[0]
        T[:3, 3] = (1 - s) * A[:3, 3] + s * B[:3, 3]
        f = renderer.render(T)
        acc = f.grey.astype(np.float32) if acc is None else acc + f.grey
        if i == int(samples) // 2:
            mid = f.depth
    grey = np.clip(np.rint(acc / int(samples)), 0, 255).astype(np.uint8)
    return RenderedFrame(grey, mid)
