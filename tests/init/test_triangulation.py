import numpy as np

from egopressure.init.triangulation import project, projection_matrix, triangulate_dlt, triangulate_robust
from egopressure.rig.camera import look_at


def _rig(n=7, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[320.0, 0, 320], [0, 320, 180], [0, 0, 1]])
    Ps = []
    for i in range(n):
        a = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        eye = np.array([0.5 * np.cos(a), 0.5 * np.sin(a), -0.35 - rng.uniform(0, 0.15)])
        R, T = look_at(eye, np.zeros(3))
        Ps.append(projection_matrix(K, R, T))
    return np.stack(Ps)


def test_dlt_round_trip_exact():
    P = _rig()
    X = np.array([0.02, -0.01, -0.05])
    uv = project(P, X)
    np.testing.assert_allclose(triangulate_dlt(P, uv), X, atol=1e-9)


def test_robust_round_trip_with_noise_and_outliers():
    P = _rig()
    rng = np.random.default_rng(1)
    errs = []
    for trial in range(20):
        X = rng.uniform([-0.08, -0.05, -0.12], [0.08, 0.05, -0.01])
        uv = project(P, X) + rng.normal(0, 1.0, (7, 2))
        bad = rng.choice(7, 2, replace=False)
        uv[bad] += rng.uniform(40, 120, (2, 2)) * rng.choice([-1, 1], (2, 2))
        tri = triangulate_robust(P, uv, max_residual_px=10.0)
        assert tri.ok
        assert not tri.used[bad].any(), "outlier views must be rejected"
        assert tri.n_used == 5
        assert np.all(tri.residual_px[bad] > 10.0)
        errs.append(np.linalg.norm(tri.point - X))
    assert np.median(errs) < 2e-3  # 1 px noise at 0.5 m with 5 views: ~1 mm


def test_missing_views_and_too_few():
    P = _rig()
    X = np.array([0.0, 0.0, -0.05])
    uv = project(P, X)
    valid = np.zeros(7, bool)
    valid[[2, 5]] = True
    tri = triangulate_robust(P, uv, valid)
    np.testing.assert_allclose(tri.point, X, atol=1e-7)
    assert tri.used.tolist() == valid.tolist()
    assert np.isnan(tri.residual_px[0])
    one = triangulate_robust(P, uv, np.eye(7, dtype=bool)[3])
    assert not one.ok and one.n_used == 0
    uv_nan = uv.copy()
    uv_nan[1:] = np.nan
    assert not triangulate_robust(P, uv_nan).ok


def test_two_inconsistent_views_are_refused():
    P = _rig()
    uv = project(P, np.array([0.0, 0.0, -0.05]))
    valid = np.zeros(7, bool)
    valid[[0, 3]] = True
    uv[3] += 80.0
    assert not triangulate_robust(P, uv, valid, max_residual_px=10.0).ok
