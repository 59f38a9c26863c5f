"""Image files: read as 8-bit grey, write PNG atomically. cv2 is imported on first use."""

from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError, require
from geoexplore.io.atomic import atomic_write_bytes


def _cv2():
    return require("cv2", "opencv-python-headless")


def read_image(path) -> np.ndarray:
    """Read an image file as (h, w) uint8 grey.

    Colour images are converted with OpenCV's BGR->grey weights; 16-bit images are
    reduced to 8 bits (OpenCV's ``IMREAD_GRAYSCALE`` shifts by 8).

    Raises
    ------
    InputFormatError
        The file is missing or cannot be decoded.
    """
    p = Path(path)
    if not p.is_file():
        raise InputFormatError(f"{p}: no such image file" if not p.exists() else f"{p}: is a directory, not an image")
    cv2 = _cv2()
    # imdecode on the bytes (not imread on the name) so non-ASCII paths work everywhere
    buf = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    if img is None:
        raise InputFormatError(f"{p}: cannot decode image")
    return img if img.dtype == np.uint8 else np.clip(img, 0, 255).astype(np.uint8)


def write_png(path, img) -> Path:
    """Write an image as PNG atomically.

    Parameters
    ----------
    img : (h, w) or (h, w, 3) uint8 (BGR), or (h, w) uint16
    """
    a = np.asarray(img)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)) or a.dtype not in (np.uint8, np.uint16):
        raise InputFormatError(f"img must be (h, w) or (h, w, 3) uint8/uint16, got {a.shape} {a.dtype}")
    ok, enc = _cv2().imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise InputFormatError(f"{path}: cannot encode image {a.shape} {a.dtype} as PNG")
    return atomic_write_bytes(path, enc.tobytes())
