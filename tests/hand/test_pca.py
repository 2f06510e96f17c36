"""egopressure.hand.pca: articulation <-> PCA coefficients (least squares), fitting."""

import numpy as np
import pytest
import torch

from egopressure.hand.pca import articulation_to_pca, fit_articulation_pca, pca_to_articulation, project_articulation


def _non_orthonormal_basis(rng):
    q, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    # Scaled and sheared rows: like a PCA basis stored with variances folded in.
    return (q * rng.uniform(0.2, 3.0, size=(45, 1))) + 0.1 * np.tril(rng.normal(size=(45, 45)), -1)


@pytest.mark.parametrize("n", [1, 6, 25, 45])
def test_round_trip_through_n_coefficients(n):
    rng = np.random.default_rng(n)
    comps = _non_orthonormal_basis(rng)
    coeffs = rng.normal(size=(4, n))
    art = pca_to_articulation(coeffs, comps)
    assert art.shape == (4, 45)
    np.testing.assert_allclose(articulation_to_pca(art, comps, n), coeffs, atol=1e-9)
    # Torch, batched on two leading dimensions, same answer.
    t = torch.as_tensor(art.reshape(2, 2, 45))
    np.testing.assert_allclose(articulation_to_pca(t, comps, n).numpy().reshape(4, n), coeffs, atol=1e-8)
    np.testing.assert_allclose(pca_to_articulation(torch.as_tensor(coeffs), comps).numpy(), art, atol=1e-12)


def test_projection_is_least_squares_and_idempotent():
    rng = np.random.default_rng(0)
    comps = _non_orthonormal_basis(rng)
    art = rng.normal(size=(3, 45))
    proj = project_articulation(art, comps, 10)
    np.testing.assert_allclose(project_articulation(proj, comps, 10), proj, atol=1e-9)
    # The residual is orthogonal to the span of the first 10 components.
    np.testing.assert_allclose((art - proj) @ comps[:10].T, 0.0, atol=1e-9)
    # A naive dot-product projection (assuming orthonormal rows) is worse.
    naive = (art @ comps[:10].T) @ comps[:10]
    assert np.linalg.norm(art - proj) < np.linalg.norm(art - naive)


def test_fit_sorts_components_by_captured_energy():
    rng = np.random.default_rng(1)
    basis, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    scales = np.geomspace(1.0, 1e-3, 45)
    samples = (rng.normal(size=(2000, 45)) * scales) @ basis.T
    comps, mean, explained = fit_articulation_pca(samples)
    np.testing.assert_allclose(comps @ comps.T, np.eye(45), atol=1e-10)
    np.testing.assert_allclose(np.abs(comps[0] @ basis[:, 0]), 1.0, atol=1e-2)
    assert np.all(np.diff(explained) >= 0) and explained[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(mean, samples.mean(axis=0))
    # The energy captured by k components matches the reconstruction error.
    k = 5
    resid = samples - project_articulation(samples, comps, k)
    np.testing.assert_allclose(1 - (resid**2).sum() / (samples**2).sum(), explained[k - 1], rtol=1e-9)


def test_bad_shapes_raise():
    comps = np.eye(45)
    with pytest.raises(ValueError, match="n must be"):
        articulation_to_pca(np.zeros(45), comps, 46)
    with pytest.raises(ValueError, match="articulation"):
        articulation_to_pca(np.zeros(44), comps, 5)
    with pytest.raises(ValueError, match="samples"):
        fit_articulation_pca(np.zeros((10, 44)))
