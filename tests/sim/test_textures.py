"""Procedural textures: deterministic, tileable, anti-aliased, corner-rich at every mip level."""

import cv2
import numpy as np
import pytest

from geoexplore.errors import SimError
from geoexplore.sim.textures import STYLES, make_texture, mip_pyramid, paint_texture, texture_names, tile_metres


def test_deterministic_and_seeded():
    a = make_texture("brick", 3, 256)
    b = paint_texture("brick", 3, 256)  # painted again, bypassing the caches
    assert np.array_equal(a, b)
    assert not np.array_equal(a, make_texture("brick", 4, 256))
    assert not np.array_equal(make_texture("grass", 3, 256), make_texture("gravel", 3, 256))
    assert a.dtype == np.uint8 and a.shape == (256, 256) and not a.flags.writeable


def test_tileable_without_seams():
    t = make_texture("concrete", 0, 512).astype(float)
    # the step across the wrap-around seam is no larger than steps between ordinary neighbours
    seam = np.abs(t[:, 0] - t[:, -1]).mean()
    inner = np.abs(np.diff(t, axis=1)).mean()
    assert seam < 1.3 * inner
    seam_v = np.abs(t[0] - t[-1]).mean()
    assert seam_v < 1.3 * np.abs(np.diff(t, axis=0)).mean()


def test_anti_aliased_edges():
    t = make_texture("tiles", 0, 512)
    # supersampled shape edges leave intermediate grey levels, not just the painted values
    assert len(np.unique(t)) > 200


@pytest.mark.parametrize("name", texture_names())
def test_every_texture_is_corner_rich_at_every_scale(name):
    t = make_texture(name, 0)
    orb = cv2.ORB_create(1000)
    assert t.std() > 25
    # a view from afar samples coarse mip levels: corners must survive down to 1/8 size
    for level in mip_pyramid(t)[:4]:
        reps = max(1, 640 // level.shape[0])  # at least camera-sized, as a tiled surface would look
        img = np.tile(level, (reps, reps))[:360, :640]
        assert len(orb.detect(img, None)) >= 300, (name, level.shape)


def test_mip_pyramid_box_filter():
    t = make_texture("fabric", 1, 64)
    levels = mip_pyramid(t)
    assert [lv.shape[0] for lv in levels] == [64, 32, 16, 8, 4, 2, 1]
    expect = np.floor(t.astype(float).reshape(32, 2, 32, 2).mean(axis=(1, 3)) + 0.5)
    assert np.array_equal(levels[1], expect.astype(np.uint8))
    assert abs(float(levels[-1][0, 0]) - t.mean()) < 3


def test_bad_names_and_sizes():
    with pytest.raises(SimError, match="unknown texture 'lava'.*valid: asphalt"):
        make_texture("lava")
    with pytest.raises(SimError, match="power of two"):
        make_texture("grass", 0, 100)
    assert tile_metres("sky") > tile_metres("grass") > 0
    assert set(texture_names()) == set(STYLES)


def test_disk_cache_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("GEOEXPLORE_CACHE_DIR", str(tmp_path))
    a = make_texture.__wrapped__("gravel", 9, 128)  # bypass the in-memory cache: paints and stores
    files = list((tmp_path / "textures").glob("gravel-9-128-*.npy"))
    assert len(files) == 1
    b = make_texture.__wrapped__("gravel", 9, 128)  # loads
    assert np.array_equal(a, b) and not b.flags.writeable
    files[0].write_bytes(b"garbage")  # a broken cache file is repainted, not an error
    assert np.array_equal(make_texture.__wrapped__("gravel", 9, 128), a)
    monkeypatch.setenv("GEOEXPLORE_CACHE_DIR", "off")
    assert np.array_equal(make_texture.__wrapped__("gravel", 9, 128), a)
