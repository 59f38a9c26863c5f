"""Image IO: grey uint8 out of 8-bit, 16-bit and colour PNGs; corrupt files raise."""

import numpy as np
import pytest

from geoexplore.errors import InputFormatError
from geoexplore.io import read_image, write_png


def test_png_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, size=(48, 64), dtype=np.uint8)
    p = write_png(tmp_path / "d" / "a.png", img)
    back = read_image(p)
    assert back.dtype == np.uint8 and back.shape == (48, 64)
    np.testing.assert_array_equal(back, img)
    assert not list(p.parent.glob(".*tmp"))


def test_colour_and_16bit_become_8bit_grey(tmp_path):
    bgr = np.zeros((10, 12, 3), np.uint8)
    bgr[..., 1] = 200  # pure green: grey = 0.587 * 200
    g = read_image(write_png(tmp_path / "c.png", bgr))
    assert g.shape == (10, 12) and g.dtype == np.uint8
    assert abs(int(g[0, 0]) - round(0.587 * 200)) <= 1
    deep = (np.arange(120, dtype=np.uint16).reshape(10, 12) * 500)
    g16 = read_image(write_png(tmp_path / "d.png", deep))
    assert g16.dtype == np.uint8
    np.testing.assert_array_equal(g16, (deep >> 8).astype(np.uint8))


def test_bad_images(tmp_path):
    with pytest.raises(InputFormatError, match="no such image file"):
        read_image(tmp_path / "none.png")
    for name, data in [("trunc.png", b"\x89PNG\r\n\x1a\nxxxx"), ("empty.png", b""), ("text.png", b"hello")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputFormatError, match=rf"{name}: cannot decode image"):
            read_image(tmp_path / name)
    with pytest.raises(InputFormatError, match=r"img must be"):
        write_png(tmp_path / "x.png", np.zeros((4, 4), np.float32))
    assert not (tmp_path / "x.png").exists()
