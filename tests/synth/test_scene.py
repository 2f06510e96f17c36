import numpy as np
import pytest

from egopressure.synth.scene import (
    M_BEZEL, M_CLOTH, M_FRAME, M_OVERLAY, PAD_TEXTURES, TABLE_Z_M, PlanarScene, over_device, over_frame,
    over_sensing_area, overlay_texture,
)


@pytest.fixture(scope="module")
def scene():
    return PlanarScene("light_wood", seed=1)


def test_ray_hits_pad_top_with_overlay(scene):
    o = np.array([0.0, 0.2, -0.5])
    targets = np.array([[0.05, 0.02, 0.0], [0.0, 0.08, 0.0], [0.16, 0.0, 0.0065], [0.5, 0.3, TABLE_Z_M]])
    hit = scene.cast(o, targets - o)
    np.testing.assert_allclose(hit.t, 1.0, atol=1e-6)
    np.testing.assert_allclose(hit.point, targets, atol=1e-6)
    assert list(hit.material) == [M_OVERLAY, M_BEZEL, M_FRAME, M_CLOTH]
    np.testing.assert_allclose(hit.normal[:, 2], -1.0)


def test_rays_never_escape_the_green_surround(scene):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5000, 3))
    hit = scene.cast(np.array([0.1, 0.2, -0.4]), d)
    assert np.isfinite(hit.t).all()
    rgb, ir = scene.albedo(hit)
    assert rgb.shape == (5000, 3) and (ir > 0).all()


def test_overlay_textures_distinct_and_deterministic():
    texs = {n: overlay_texture(n, seed=2) for n in PAD_TEXTURES}
    assert np.array_equal(overlay_texture("dark_wood", seed=2), texs["dark_wood"])
    means = [t.mean(axis=(0, 1)) for t in texs.values()]
    for i in range(len(means)):
        for j in range(i + 1, len(means)):
            assert np.abs(means[i] - means[j]).max() > 0.05
    assert texs["white"].mean() > 0.7 and texs["dark_wood"].mean() < 0.15
    with pytest.raises(ValueError, match="pad texture"):
        overlay_texture("marble", 0)


def test_footprints():
    xy = np.array([[0.0, 0.0], [0.121, 0.0], [0.15, 0.0], [0.0, 0.11], [0.3, 0.0]])
    assert list(over_sensing_area(xy)) == [True, False, False, False, False]
    assert list(over_device(xy)) == [True, True, False, False, False]
    assert list(over_frame(xy)) == [False, False, True, False, False]
