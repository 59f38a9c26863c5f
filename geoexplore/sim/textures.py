"""Seeded procedural textures for the simulator's surfaces.

Every texture is a tileable *dead-leaves* image: opaque shapes (rectangles,
discs) of random grey levels whose radii follow a power law ``p(r) ~ r^-3``,
painted over each other in random order (Lee, Mumford & Huang 2001, "Occlusion models for
natural images"). Such images are scale-invariant over the radius range (here
two decades, from 1.5 texels to a quarter tile), so a camera sees shape
corners and T-junctions at every distance, which is what FAST/ORB needs.

Shapes are painted at 2x resolution and box-filtered down, so their edges are
anti-aliased; the renderers then sample the texture through a mip pyramid
(:func:`mip_pyramid`, trilinear), so detail stays band-limited at every range
instead of aliasing into flicker as the camera moves. A tile of
:data:`TEXTURE_SIZE` texels covers :attr:`TextureStyle.tile` metres of
surface (8 mm texels on walls and ground, 2-4 mm on small objects); each object gets its own random
texture offset, so neighbours sharing a texture differ.

Textures are deterministic in ``(name, seed, size)`` and cached per process and
on disk (``$GEOEXPLORE_CACHE_DIR``, default ``~/.cache/geoexplore/textures``;
set it to ``off`` to disable); the arrays returned are read-only.
"""

import hashlib
import io
import logging
import os
from dataclasses import astuple, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from geoexplore.errors import SimError

log = logging.getLogger(__name__)
_GENERATOR_VERSION = 1  # bump when the painting changes, so disk caches refill

#: Texture edge length in texels (a power of two, so mip levels halve exactly).
TEXTURE_SIZE = 2048


@dataclass(frozen=True)
class TextureStyle:
    """Parameters of one dead-leaves texture family.

    Attributes
    ----------
    shape : str
        ``"rect"``, ``"disc"`` or ``"mixed"``.
    r_min, r_max : float
        Shape radius range as a fraction of the tile edge.
    aspect : (float, float)
        Range of a rectangle's width/height ratio (log-uniform).
    mean, spread : float
        Grey levels are uniform in ``mean ± spread`` (0..1).
    density : float
        Shapes painted per tile, in units of ``(1 / r_min)²`` (coverage of the smallest scale).
    tile : float
        Surface edge length one texture tile covers, metres.
    """

    shape: str
    r_min: float
    r_max: float
    aspect: tuple
    mean: float
    spread: float
    density: float
    tile: float = 5.0


_R0 = 1.5 / TEXTURE_SIZE  # smallest shape radius: 1.5 texels at full size
#: The named textures a world spec may use.
STYLES = {
    # ground and wall materials cover big surfaces: 8 m tiles (8 mm texels) repeat less often
    "grass": TextureStyle("disc", _R0, 0.20, (1.0, 1.0), 0.45, 0.40, 0.10, 8.0),
    "gravel": TextureStyle("mixed", _R0, 0.15, (0.6, 1.7), 0.50, 0.45, 0.10, 8.0),
    "asphalt": TextureStyle("mixed", _R0, 0.12, (0.7, 1.4), 0.40, 0.36, 0.10, 8.0),
    "concrete": TextureStyle("mixed", _R0, 0.25, (0.5, 2.0), 0.55, 0.40, 0.08, 8.0),
    "brick": TextureStyle("rect", _R0 * 1.5, 0.22, (1.8, 3.2), 0.50, 0.45, 0.06, 8.0),
    "plaster": TextureStyle("rect", _R0, 0.30, (0.4, 2.5), 0.60, 0.38, 0.07, 8.0),
    "poster": TextureStyle("mixed", _R0 * 1.5, 0.30, (0.5, 2.0), 0.50, 0.50, 0.06, 8.0),
    "tiles": TextureStyle("rect", _R0 * 1.5, 0.22, (0.8, 1.25), 0.55, 0.45, 0.06, 8.0),
    # materials of small objects, seen close up: finer texels
    "wood": TextureStyle("rect", _R0, 0.25, (3.0, 8.0), 0.45, 0.40, 0.05, 3.0),
    "bark": TextureStyle("rect", _R0, 0.20, (0.12, 0.35), 0.40, 0.40, 0.05, 3.0),
    "foliage": TextureStyle("disc", _R0, 0.18, (1.0, 1.0), 0.40, 0.45, 0.10, 4.0),
    "metal": TextureStyle("rect", _R0, 0.28, (0.3, 3.0), 0.55, 0.42, 0.06, 2.0),
    "fabric": TextureStyle("mixed", _R0, 0.14, (0.5, 2.0), 0.50, 0.45, 0.10, 3.0),
    "sky": TextureStyle("disc", _R0 * 2, 0.30, (1.0, 1.0), 0.72, 0.26, 0.06, 60.0),
}


def texture_names() -> list[str]:
    """The texture names a world spec may use, sorted."""
    return sorted(STYLES)


def check_texture_name(name: str, where: str = "texture") -> str:
    """Return ``name`` if it is a known texture, else raise :class:`SimError` listing the valid ones."""
    if name not in STYLES:
        raise SimError(f"{where}: unknown texture {name!r} (valid: {', '.join(texture_names())})")
    return name


def tile_metres(name: str) -> float:
    """Surface edge length (metres) one tile of the named texture covers."""
    return STYLES[check_texture_name(name)].tile


def _power_law_radii(rng: np.random.Generator, n: int, r_min: float, r_max: float) -> np.ndarray:
    """Radii with density ``~ r^-3`` on ``[r_min, r_max]`` by inverse-CDF sampling."""
    u = rng.random(n)
    a, b = r_min**-2, r_max**-2
    return (a - u * (a - b)) ** -0.5


@lru_cache(maxsize=1)
def _painter():
    """The numba kernel that paints the shapes (compiled on first use, cached on disk)."""
    from numba import njit

    @njit(cache=True, nogil=True)
    def paint(img, cy, cx, hy, hx, disc, values):  # pragma: no cover - compiled
        size = img.shape[0]
        for k in range(cy.shape[0]):
            ry, rx = hy[k], hx[k]
            iy0, iy1 = int(np.floor(cy[k] - ry)), int(np.ceil(cy[k] + ry))
            ix0, ix1 = int(np.floor(cx[k] - rx)), int(np.ceil(cx[k] + rx))
            v = values[k]
            for yy in range(iy0, iy1 + 1):
                dy = (yy + 0.5 - cy[k]) / ry
                if dy < -1.0 or dy > 1.0:
                    continue
                row = yy % size
                for xx in range(ix0, ix1 + 1):
                    dx = (xx + 0.5 - cx[k]) / rx
                    if dx < -1.0 or dx > 1.0:
                        continue
                    if disc[k] and dx * dx + dy * dy > 1.0:
                        continue
                    img[row, xx % size] = v  # modulo: the texture tiles seamlessly

    return paint


def _cache_path(name: str, seed: int, size: int) -> Path | None:
    where = os.environ.get("GEOEXPLORE_CACHE_DIR", "")
    if where.lower() in ("off", "0", "none"):
        return None
    base = Path(where) if where else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "geoexplore"
    key = hashlib.sha1(repr((_GENERATOR_VERSION, astuple(STYLES[name]), seed, size)).encode()).hexdigest()[:16]
    return base / "textures" / f"{name}-{seed}-{size}-{key}.npy"


@lru_cache(maxsize=64)
def make_texture(name: str, seed: int = 0, size: int = TEXTURE_SIZE) -> np.ndarray:
    """The named dead-leaves texture (cached in memory and on disk).

    Parameters
    ----------
    name : str
        A key of :data:`STYLES`.
    seed : int
        Texture seed; the same ``(name, seed, size)`` always gives the same image.
    size : int
        Edge length in texels, a power of two >= 8.

    Returns
    -------
    (size, size) uint8, read-only
        Tileable grey texture.
    """
    check_texture_name(name)
    if isinstance(size, bool) or int(size) != size or size < 8 or int(size) & (int(size) - 1):
        raise SimError(f"texture size must be a power of two >= 8, got {size}")
    size, seed = int(size), int(seed)
    path = _cache_path(name, seed, size)
    if path is not None and path.is_file():
        try:
            out = np.load(path, allow_pickle=False)
            if out.shape == (size, size) and out.dtype == np.uint8:
                out.flags.writeable = False
                return out
        except (OSError, ValueError) as exc:
            log.debug("texture cache %s unreadable (%s); regenerating", path, exc)
    out = paint_texture(name, seed, size)
    if path is not None:
        try:
            from geoexplore.io.atomic import atomic_write_bytes

            buf = io.BytesIO()
            np.save(buf, out, allow_pickle=False)
            atomic_write_bytes(path, buf.getvalue())
        except OSError as exc:  # a read-only home is fine: the texture is just painted again next time
            log.debug("cannot write texture cache %s (%s)", path, exc)
    return out


def paint_texture(name: str, seed: int, size: int) -> np.ndarray:
    """Paint the named dead-leaves texture (uncached; see :func:`make_texture`)."""
    style = STYLES[check_texture_name(name)]
    # the name enters the seed, so two materials with seed 0 still differ
    name_key = int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, name_key])
    ss = 2 if size < 2048 else 1  # supersample small tiles; big ones are anti-aliased by their mip chain
    big = size * ss
    n = int(style.density / style.r_min**2)
    r = _power_law_radii(rng, n, style.r_min * big, style.r_max * big)
    values = np.clip(style.mean + style.spread * (2.0 * rng.random(n) - 1.0), 0.0, 1.0).astype(np.float32)
    cy, cx = rng.random(n) * big, rng.random(n) * big
    lo, hi = np.log(style.aspect[0]), np.log(style.aspect[1])
    s = np.sqrt(np.exp(lo + (hi - lo) * rng.random(n)))
    if style.shape == "mixed":
        disc = rng.random(n) < 0.5
    else:
        disc = np.full(n, style.shape == "disc")
    hx = np.where(disc, r, r * s)
    hy = np.where(disc, r, r / s)
    img = np.full((big, big), style.mean, dtype=np.float32)
    _painter()(img, cy, cx, np.maximum(hy, 0.5), np.maximum(hx, 0.5), disc, values)
    small = img.reshape(size, ss, size, ss).mean(axis=(1, 3))
    out = np.clip(np.rint(small * 255.0), 0, 255).astype(np.uint8)
    out.flags.writeable = False
    return out


def mip_pyramid(texture: np.ndarray) -> list[np.ndarray]:
    """Mip levels of a square power-of-two uint8 texture by 2x2 box filtering.

    This is the filter ``glGenerateMipmap`` applies in Mesa for power-of-two
    unorm textures (each level from the previous one, rounded), so the ray
    caster samples the same texels the GL renderer does.

    Returns
    -------
    list of (s, s) uint8
        Level 0 (the texture itself) down to 1x1.
    """
    levels = [np.asarray(texture, dtype=np.uint8)]
    while levels[-1].shape[0] > 1:
        a = levels[-1].astype(np.float32)
        s = a.shape[0] // 2
        m = a.reshape(s, 2, s, 2).mean(axis=(1, 3))
        levels.append(np.clip(np.floor(m + 0.5), 0, 255).astype(np.uint8))
    return levels
