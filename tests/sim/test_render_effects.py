"""Image effects: off by default, seeded, and each one does what it says."""

import numpy as np
import pytest

from geoexplore.errors import SimError
from geoexplore.geometry import make_T
from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix
from geoexplore.sim import load_world, make_renderer
from geoexplore.sim.effects import PRESETS, EffectsConfig, apply_effects, render_motion_blurred, resolve_noise
from geoexplore.sim.textures import make_texture, mip_pyramid


@pytest.fixture(scope="module")
def image():
    # mip level 1: about the texel-to-pixel ratio of a wall seen from 2-3 m
    return np.ascontiguousarray(mip_pyramid(make_texture("poster", 0))[1][:360, :640])


def test_off_by_default(image):
    assert EffectsConfig().is_identity and PRESETS["none"].is_identity
    out = apply_effects(image, None, rng=0)
    assert np.array_equal(out, image) and out is not image


def test_seeded_and_deterministic(image):
    a = apply_effects(image, "difficult", np.random.default_rng([3, 7]))
    b = apply_effects(image, "difficult", np.random.default_rng([3, 7]))
    c = apply_effects(image, "difficult", np.random.default_rng([3, 8]))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.dtype == np.uint8 and a.shape == image.shape


def test_noise_has_the_requested_std():
    flat = np.full((200, 300), 100, np.uint8)
    out = apply_effects(flat, {"noise_sigma": 5.0}, rng=1).astype(float)
    assert abs(out.std() - 5.0) < 0.3 and abs(out.mean() - 100) < 0.3


def test_exposure_scales_intensity(image):
    out = apply_effects(image, {"exposure_bias": -1.0}, rng=0).astype(float)
    assert np.allclose(out, np.rint(image * 0.5), atol=1)


def test_motion_blur_smooths_along_its_direction(image):
    out = apply_effects(image, {"blur_px": 7, "blur_angle_deg": 0.0}, rng=0).astype(float)
    src = image.astype(float)
    along = np.abs(np.diff(out, axis=1)).mean() / np.abs(np.diff(src, axis=1)).mean()
    across = np.abs(np.diff(out, axis=0)).mean() / np.abs(np.diff(src, axis=0)).mean()
    assert along < 0.6 and across > 0.8 and along < 0.7 * across
    assert abs(out.mean() - src.mean()) < 1.0  # blur keeps the brightness


def test_bad_settings():
    with pytest.raises(SimError, match="unknown noise preset 'heavy'"):
        resolve_noise("heavy")
    with pytest.raises(SimError, match="unknown noise setting 'grain'"):
        resolve_noise({"grain": 1.0})
    with pytest.raises(SimError, match="noise_sigma"):
        resolve_noise({"noise_sigma": -1.0})
    with pytest.raises(SimError, match=r"\(h, w\) uint8"):
        apply_effects(np.zeros((4, 4, 3), np.uint8), "medium", 0)
    assert resolve_noise({"preset": "medium", "blur_px": 4}).blur_px == 4


def test_rendered_motion_blur():
    w = load_world("room")
    T0 = make_T(yaw_matrix(0.0), [-1.0, 0.0, 1.2]) @ T_BODY_CAM
    T1 = make_T(yaw_matrix(0.08), [-1.0, 0.0, 1.2]) @ T_BODY_CAM  # a 4.6 degree pan during the exposure
    with make_renderer(w, backend="gl") as r:
        sharp = r.render(T0).grey.astype(float)
        blurred = render_motion_blurred(r, T0, T1, samples=7)
        one = render_motion_blurred(r, T0, T0, samples=1)
    g = blurred.grey.astype(float)
    assert np.abs(np.diff(g, axis=1)).mean() < 0.7 * np.abs(np.diff(sharp, axis=1)).mean()
    assert blurred.depth.shape == g.shape and (blurred.depth > 0).all()
    assert np.array_equal(one.grey, sharp.astype(np.uint8))
