"""egopressure.tracking.blobs: thresholds from the image, components, centroids."""

import numpy as np
import pytest

from egopressure.tracking.blobs import background_level, detect_blobs
from egopressure.tracking.config import BlobDetectionConfig
from tracking.marker_synth import render_spots


def frame(centres, rng, flux=1.2e6, sigma=1.0, bg=900.0, noise=25.0, shape=(120, 160)):
    img = bg + rng.normal(0, noise, shape)
    render_spots(shape, np.asarray(centres, float), np.full(len(centres), flux), sigma, img)
    return np.clip(img, 0, 65535).round().astype(np.uint16)


def test_subpixel_centroids_of_saturated_spots():
    rng = np.random.default_rng(0)
    centres = np.column_stack([rng.uniform(15, 145, 12), rng.uniform(15, 105, 12)])
    centres = centres[np.all(np.linalg.norm(centres[:, None] - centres[None], axis=-1) + 99 * np.eye(12) > 12, 1)]
    img = frame(centres, rng)
    assert (img == 65535).sum() > len(centres)  # cores saturate
    b = detect_blobs(img)
    assert len(b) == len(centres)
    d = np.linalg.norm(b.centroids[:, None] - centres[None], axis=-1)
    assert np.max(d.min(axis=1)) < 0.05
    assert np.all(b.area >= 3) and np.all(np.diff(b.flux) <= 0)  # brightest first


def test_threshold_follows_the_image_not_a_constant():
    """Scaling the whole image (gain) finds the same blobs at the same places."""
    rng = np.random.default_rng(1)
    centres = [(30.3, 40.7), (100.6, 80.2), (130.1, 20.9)]
    img = frame(centres, rng, flux=2e5, bg=300, noise=8)
    a = detect_blobs(img)
    b = detect_blobs((img.astype(np.float32) * 0.25).astype(np.float32))
    assert len(a) == len(b) == 3
    assert np.allclose(np.sort(a.centroids, axis=0), np.sort(b.centroids, axis=0), atol=1e-3)
    assert b.threshold == pytest.approx(a.threshold * 0.25, rel=0.05)
    bg, noise = background_level(img, 4)
    assert bg == pytest.approx(300, abs=5) and noise == pytest.approx(8, rel=0.2)


def test_noise_only_frame_has_no_blobs():
    rng = np.random.default_rng(2)
    img = (900 + rng.normal(0, 25, (120, 160))).astype(np.uint16)
    assert len(detect_blobs(img)) == 0
    assert len(detect_blobs(np.full((50, 60), 700, np.uint16))) == 0


def test_size_and_shape_rejection():
    rng = np.random.default_rng(3)
    img = frame([(40.2, 60.4)], rng).astype(np.float64)
    img[10:40, 100:140] = 60000  # a large bright region (scene, not an LED)
    img[80:82, 90:150] = 60000  # a thin streak
    img[95:99, 20:24] = 60000
    img[96:98, 21:23] = 900  # a ring: low fill... (4x4 box with a hole)
    b = detect_blobs(img.astype(np.uint16), BlobDetectionConfig(min_fill_ratio=0.8))
    assert len(b) == 1 and np.allclose(b.centroids[0], (40.2, 60.4), atol=0.05)
    tiny = np.full((40, 40), 900.0)
    tiny[20, 20] = 60000  # a single hot pixel
    assert len(detect_blobs(tiny)) == 0


def test_max_blobs_keeps_the_brightest():
    rng = np.random.default_rng(4)
    centres = [(20 + 25 * i, 60.0) for i in range(6)]
    img = 900 + rng.normal(0, 25, (120, 160))
    render_spots((120, 160), np.array(centres), np.array([2e5, 4e5, 6e5, 8e5, 1e6, 1.2e6]), 1.0, img)
    b = detect_blobs(np.clip(img, 0, 65535).astype(np.uint16), BlobDetectionConfig(max_blobs=2))
    assert len(b) == 2 and sorted(np.rint(b.centroids[:, 0]).tolist()) == [120, 145]


def test_rejects_non_2d_input():
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        detect_blobs(np.zeros((2, 10, 10), np.uint16))
