"""egopressure.tracking.pose: PnP on the IR sensor, the colour camera's pose, the gate."""

import numpy as np
import pytest

from egopressure.rig.camera import project_points
from egopressure.rig.markers import default_marker_layout
from egopressure.tracking.config import PoseConfig
from egopressure.tracking.identify import MarkerIdentification, identify_markers
from egopressure.tracking.pose import estimate_pose, solve_pnp
from tracking.marker_synth import EGO_IR, ego_calibration, rotation_error_deg, to_color, view_pose


@pytest.mark.parametrize("method", ["ippe", "iterative"])
@pytest.mark.parametrize("view", [(0, 90, 0.4, 0), (120, 35, 0.65, 30), (250, 60, 0.5, -100)])
def test_exact_projections_give_the_exact_pose(method, view):
    lay = default_marker_layout()
    R, T = view_pose(*view)
    uv = project_points(lay.positions, R, T, EGO_IR)
    sol = solve_pnp(lay.positions, uv, EGO_IR, PoseConfig(method=method))
    assert sol is not None
    R_e, T_e, err = sol
    assert rotation_error_deg(R_e, R) < 1e-4 and np.linalg.norm(T_e - T) < 1e-6 and err < 1e-4


def test_colour_pose_is_depth_to_color_after_the_ir_pose():
    lay = default_marker_layout()
    calib = ego_calibration()
    R_d, T_d = view_pose(80, 55, 0.5, 15)
    uv = project_points(lay.positions, R_d, T_d, EGO_IR)
    ident = identify_markers(uv, lay, EGO_IR)
    est = estimate_pose(ident, lay, calib)
    assert est.ok and est.n_markers == 9
    R_c, T_c = to_color(calib, R_d, T_d)
    assert rotation_error_deg(est.R, R_c) < 1e-4 and np.linalg.norm(est.T - T_c) < 1e-6
    assert rotation_error_deg(est.R_depth, R_d) < 1e-4
    # the colour camera sees the markers where its own projection puts them
    P_c = lay.positions @ est.R.T + est.T
    P_d = lay.positions @ est.R_depth.T + est.T_depth
    d2c = calib.depth_to_color
    assert np.allclose(P_c, P_d @ d2c[:3, :3].T + d2c[:3, 3], atol=1e-9)


def test_reprojection_gate_rejects_bad_frames():
    lay = default_marker_layout()
    calib = ego_calibration()
    R, T = view_pose(10, 60, 0.5, 0)
    uv = project_points(lay.positions, R, T, EGO_IR)
    rows = np.arange(9)
    bad = uv + np.random.default_rng(0).normal(0, 2.0, uv.shape)  # 2 px noise: a mean error > 1 px
    ident = MarkerIdentification(ok=True, marker_index=rows, blob_index=rows, points_px=bad,
                                 ids=lay.ids, residual_px=0.0, method="test")
    est = estimate_pose(ident, lay, calib, PoseConfig(max_reprojection_error_px=1.0))
    assert not est.ok and est.reprojection_error_px > 1.0 and "reprojection" in est.reason
    assert np.all(np.isfinite(est.R))  # the rejected pose is kept for diagnosis
    assert estimate_pose(ident, lay, calib, PoseConfig(max_reprojection_error_px=5.0)).ok


def test_failed_identification_gives_no_pose():
    est = estimate_pose(MarkerIdentification(ok=False, reason="too few"), default_marker_layout(), ego_calibration())
    assert not est.ok and "too few" in est.reason and np.all(np.isnan(est.T))
    assert solve_pnp(np.zeros((3, 3)), np.zeros((3, 2)), EGO_IR) is None


def test_pose_from_below_the_pad_is_refused():
    """A camera under the pad: PnP must never return a pose below the pad."""
    lay = default_marker_layout()
    R, T = view_pose(0, 60, 0.5, 0)
    flip = np.diag([1.0, -1.0, -1.0])  # mirror the world through the pad plane
    R_b, T_b = R @ flip, T
    uv = project_points(lay.positions, R_b, T_b, EGO_IR)
    sol = solve_pnp(lay.positions, uv, EGO_IR)
    assert sol is None or (-sol[0].T @ sol[1])[2] < 0
