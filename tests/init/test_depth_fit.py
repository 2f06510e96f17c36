"""Root and orientation from depth (egopressure.init.depth_fit): synthetic
round trips (z-buffered depth images of a posed hand seen by a small RGB-D
rig, then solve), and on a simulated sequence the stage's depth root against
the ground truth and the keypoint triangulation (slow)."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from egopressure.init.depth_fit import (HandCloud, fit_rigid_to_points, hand_cloud, hand_points_world,
                                        sample_surface, surface_samples)
from egopressure.rig.camera import CameraCalibration, Intrinsics, look_at, project_points, rt_to_matrix


def _posed(right_hand, full_pose, transl):
    from egopressure.hand.lbs import HandLayer

    with torch.no_grad():
        o = HandLayer(right_hand)(torch.zeros(1, 10, dtype=torch.float64),
                                  torch.as_tensor(np.asarray(full_pose, np.float64)[None]),
                                  transl=torch.as_tensor(np.asarray(transl, np.float64)[None]))
    return o.vertices[0].numpy(), o.normals[0].numpy(), o.keypoints[0].numpy()


def _pose(seed=0):
    rng = np.random.default_rng(seed)
    fp = np.zeros(48)
    fp[:3] = Rotation.from_euler("xyz", [180, 0, 20], degrees=True).as_rotvec()  # palm down, above the pad
    fp[3:] = rng.normal(0, 0.15, 45)
    return fp


def _rig(n=4):
    """n RGB-D devices around the pad, looking at it from 0.45 m (depth sensor 1 cm beside the colour camera)."""
    col = Intrinsics(fx=160.0, fy=160.0, cx=160.0, cy=90.0, width=320, height=180, dist=np.zeros(8))
    dep = Intrinsics(fx=126.0, fy=126.0, cx=80.0, cy=72.0, width=160, height=144,
                     dist=np.array([-0.05, 0.01, 0, 0, 0, 0, 0, 0]))
    d2c = rt_to_matrix(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), np.array([0.01, 0.0, 0.0]))
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = np.array([0.32 * np.cos(a), 0.32 * np.sin(a), -0.32])
        R, T = look_at(eye, np.array([0.0, 0.0, -0.03]))
        cams.append(CameraCalibration(str(i + 1), col, dep, d2c, rt_to_matrix(R, T)))
    return cams


def _depth_and_mask(cam, verts, faces):
    """Z-buffered depth image (uint16 mm, depth sensor frame) and colour mask of the hand's dense surface."""
    ids, w = surface_samples(faces)
    s = sample_surface(verts, ids, w)
    # Denser still: midpoints of samples and their face centroids are close enough for a 160 x 144 sensor.
    w2d = cam.world_to_depth()
    pd = s @ w2d[:3, :3].T + w2d[:3, 3]
    d = cam.depth
    uv = project_points(pd, np.eye(3), np.zeros(3), d)
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (u >= 0) & (u < d.width) & (v >= 0) & (v < d.height)
    depth = np.full((d.height, d.width), np.inf)
    np.minimum.at(depth, (v[ok], u[ok]), pd[ok, 2] * 1000.0)
    depth = np.where(np.isfinite(depth), np.round(depth), 0).astype(np.uint16)
    c = cam.color
    uvc = project_points(s, cam.R, cam.T, c)
    mask = np.zeros((c.height, c.width), np.uint8)
    uc, vc = np.floor(uvc[:, 0] + 0.5).astype(int), np.floor(uvc[:, 1] + 0.5).astype(int)
    okc = (uc >= 0) & (uc < c.width) & (vc >= 0) & (vc < c.height)
    mask[vc[okc], uc[okc]] = 1
    import cv2

    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) > 0
    return depth, mask


@pytest.fixture(scope="module")
def scene(right_hand):
    fp = _pose()
    transl = np.array([0.0, 0.0, -0.02])
    V, N, K = _posed(right_hand, fp, transl)
    # Keep the hand above the pad (z < 0): shift up so its lowest point is 8 mm above it.
    lift = np.array([0.0, 0.0, -(V[:, 2].max() + 0.008)])
    transl = transl + lift
    V, N, K = V + lift, N, K + lift
    cams = _rig()
    per_view, centers = {}, {}
    for v, cam in enumerate(cams):
        depth, mask = _depth_and_mask(cam, V, right_hand.faces)
        per_view[v] = hand_points_world(depth, cam, mask, erode_px=1)
        centers[v] = cam.center
    return dict(fp=fp, transl=transl, V=V, N=N, K=K, cams=cams, cloud=hand_cloud(per_view, centers, 400),
                per_view=per_view)


def test_hand_points_lie_on_the_surface(scene, right_hand):
    from scipy.spatial import cKDTree

    ids, w = surface_samples(right_hand.faces)
    tree = cKDTree(sample_surface(scene["V"], ids, w))
    for v, p in scene["per_view"].items():
        assert len(p) > 100, f"view {v}: {len(p)} points"
        d, _ = tree.query(p)
        assert np.median(d) < 0.003, f"view {v}: median distance {1000 * np.median(d):.1f} mm"


def test_hand_points_reject_the_pad_and_check_shapes(scene):
    cam = scene["cams"][0]
    d = cam.depth
    # A flat pad at z = 0 seen by the depth sensor: nothing above the pad, nothing kept.
    rays = np.stack(np.meshgrid(np.arange(d.width), np.arange(d.height)), -1).reshape(-1, 2).astype(float)
    from egopressure.rig.camera import undistort_pixels

    xy = (undistort_pixels(rays, d) - [d.cx, d.cy]) / [d.fx, d.fy]
    d2w = np.linalg.inv(cam.world_to_depth())
    ray_w = np.c_[xy, np.ones(len(xy))] @ d2w[:3, :3].T
    o = d2w[:3, 3]
    s = -o[2] / ray_w[:, 2]  # hit z = 0
    depth = np.clip(np.round(1000 * s).reshape(d.height, d.width), 0, 65535).astype(np.uint16)
    full = np.ones((cam.color.height, cam.color.width), bool)
    assert len(hand_points_world(depth, cam, full)) == 0
    with pytest.raises(ValueError, match="depth image"):
        hand_points_world(depth[:-1], cam, full)
    with pytest.raises(ValueError, match="mask"):
        hand_points_world(depth, cam, full[:-1])


def test_rigid_fit_recovers_the_wrist_from_centimetres_off(scene, right_hand):
    ids, w = surface_samples(right_hand.faces)
    # The init hand: the true pose turned by 12 degrees and moved 4 cm (what the keypoint root gives).
    turn = Rotation.from_rotvec(np.radians(12) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3]))
    fp = scene["fp"].copy()
    fp[:3] = (turn * Rotation.from_rotvec(fp[:3])).as_rotvec()
    V, N, K = _posed(right_hand, fp, scene["transl"] + np.array([0.03, -0.025, -0.008]))
    err0 = np.linalg.norm(K[0] - scene["K"][0])
    fit = fit_rigid_to_points(sample_surface(V, ids, w), sample_surface(N, ids, w), K[0], scene["cloud"])
    K2 = fit.apply(K, K[0])
    err = np.linalg.norm(K2[0] - scene["K"][0])
    tips = np.linalg.norm(K2[[4, 8, 12, 16, 20]] - scene["K"][[4, 8, 12, 16, 20]], axis=1)
    assert err0 > 0.035
    assert err < 0.003, f"wrist {1000 * err:.1f} mm after the fit"
    assert np.median(tips) < 0.004
    assert fit.inliers > 0.8


def test_wrong_orientation_explains_the_points_worse(scene, right_hand):
    ids, w = surface_samples(right_hand.faces)

    def cost(fp):
        V, N, K = _posed(right_hand, fp, scene["transl"] + 0.01)
        return fit_rigid_to_points(sample_surface(V, ids, w), sample_surface(N, ids, w), K[0], scene["cloud"]).cost

    flipped = scene["fp"].copy()
    flipped[:3] = (Rotation.from_euler("z", 180, degrees=True) * Rotation.from_rotvec(flipped[:3])).as_rotvec()
    assert cost(scene["fp"]) < 0.5 * cost(flipped)


def test_fit_without_points_is_the_identity():
    V = np.random.default_rng(0).normal(size=(50, 3))
    fit = fit_rigid_to_points(V, V, V[0], HandCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)))
    assert not np.isfinite(fit.cost)
    np.testing.assert_array_equal(fit.R, np.eye(3))
    np.testing.assert_array_equal(fit.t, np.zeros(3))


def test_surface_samples_are_convex_combinations(right_hand):
    ids, w = surface_samples(right_hand.faces)
    assert ids.shape == w.shape and ids.shape[1] == 3
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert len(ids) > 3 * right_hand.num_vertices
    V = np.random.default_rng(0).normal(size=(right_hand.num_vertices, 3))
    s = sample_surface(V, ids, w)
    np.testing.assert_allclose(s[:right_hand.num_vertices], V)
    st = sample_surface(torch.as_tensor(V), torch.as_tensor(ids), torch.as_tensor(w))
    np.testing.assert_allclose(st.numpy(), s)


def test_hand_cloud_caps_points_per_view():
    rng = np.random.default_rng(0)
    c = hand_cloud({0: rng.normal(size=(500, 3)), 3: rng.normal(size=(20, 3)), 5: np.zeros((0, 3))},
                   {0: np.ones(3), 3: -np.ones(3), 5: np.zeros(3)}, max_points_per_view=100)
    assert len(c) == 120 and len(c.centers) == 2
    assert (c.view == 0).sum() == 100 and (c.view == 1).sum() == 20


# -- the stage on a simulated sequence ------------------------------------------------------


@pytest.fixture(scope="module")
def sim_sequence(tmp_path_factory):
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session
    from sim_helpers import ingest_and_sync

    root = tmp_path_factory.mktemp("init_depth")
    cfg = sim_preset("tiny", calibration=False, color_scale=0.25, depth_scale=0.5, forearm=True, workers=1)
    session = simulate_session(root / "session", cfg)
    seq = "p_001_index_press_high_right"
    store, ing, sync = ingest_and_sync(session, seq, root / "store")
    return session, seq, store, ing, sync


@pytest.mark.slow
def test_stage_depth_root_beats_the_keypoint_triangulation(sim_sequence):
    import h5py

    from egopressure.init.config import InitConfig
    from egopressure.stages.init import run_init
    from egopressure.synth.groundtruth import load_groundtruth

    session, seq, store, ing, sync = sim_sequence
    gt = load_groundtruth(session, seq)
    errs = {}
    for depth in (False, True):
        res = run_init(store, ing, sync, InitConfig(depth_refine=depth))
        with h5py.File(res.ref.path, "r") as f:
            root, kp = f["root"][()], f["init_keypoints"][()]
            fitted = res.metrics["depth_fitted_frames"]
        kgt = gt.mesh["keypoints"][:len(root)]
        ok = np.isfinite(root).all(1)
        assert ok.sum() >= len(root) // 2
        errs[depth] = (np.median(np.linalg.norm(root[ok] - kgt[ok, 0], axis=1)),
                       np.median(np.linalg.norm(kp[ok][:, [4, 8, 12, 16, 20]] - kgt[ok][:, [4, 8, 12, 16, 20]], axis=-1)))
        if depth:
            assert fitted >= ok.sum() - 1
    # Measured 1.3 mm root, 3.1 mm fingertips with depth; 39 / 31 mm from the keypoints alone.
    assert errs[True][0] < 0.006, f"depth root {1000 * errs[True][0]:.1f} mm"
    assert errs[True][1] < 0.015, f"depth fingertips {1000 * errs[True][1]:.1f} mm"
    assert errs[True][0] < 0.5 * errs[False][0], errs
    assert errs[True][1] < errs[False][1], errs
    print("root / fingertip error, mm, without and with depth:",
          {k: tuple(round(1000 * float(x), 1) for x in v) for k, v in errs.items()})


def test_articulated_fit_moves_the_fingers_onto_the_depth(scene, right_hand):
    from egopressure.hand.lbs import HandLayer
    from egopressure.init.depth_fit import ViewEvidence, fit_mano_to_clouds

    # The init hand: right orientation and root, articulation off by a PCA perturbation.
    comps = np.asarray(right_hand.hands_components)
    fp = scene["fp"].copy()
    fp[3:] = fp[3:] + np.array([1.2, -0.8, -0.6, 0.5]) @ comps[:4]
    _, _, K0 = _posed(right_hand, fp, scene["transl"])
    tips = [4, 8, 12, 16, 20]
    err0 = np.median(np.linalg.norm(K0[tips] - scene["K"][tips], axis=1))
    ev = []
    for cam in scene["cams"]:
        _, mask = _depth_and_mask(cam, scene["V"], right_hand.faces)
        ev.append(ViewEvidence.from_mask(mask, cam.R, cam.T, cam.color))
    fit = fit_mano_to_clouds(HandLayer(right_hand), [scene["cloud"]], [ev], fp[None], scene["transl"][None],
                             np.zeros(10), comps, n_pca=10, outer=3, iterations=20, scale_start_m=0.012)
    assert fit.fitted.all()
    _, _, K1 = _posed(right_hand, fit.full_pose[0], fit.transl[0])
    err1 = np.median(np.linalg.norm(K1[tips] - scene["K"][tips], axis=1))
    assert err0 > 0.015
    assert err1 < 0.012 and err1 < 0.3 * err0, (err0, err1)
    assert np.linalg.norm(K1[0] - scene["K"][0]) < 0.004
    assert fit.point_rms_m[0] < 0.003


def test_view_evidence_is_zero_inside_the_mask(scene, right_hand):
    import torch

    from egopressure.init.depth_fit import ViewEvidence, _StackedViews

    evs = []
    for cam in scene["cams"][:2]:
        _, mask = _depth_and_mask(cam, scene["V"], right_hand.faces)
        evs.append(ViewEvidence.from_mask(mask, cam.R, cam.T, cam.color))
    st = _StackedViews(evs, torch.float64)
    inside = st.outside_m(torch.as_tensor(scene["V"])).numpy()
    assert inside.shape == (2, len(scene["V"]))
    assert np.percentile(inside, 95) < 1e-3
    # Moved 8 cm sideways (about half a hand length), much of the hand leaves the masks.
    far = st.outside_m(torch.as_tensor(scene["V"] + np.array([0.08, 0.0, 0.0]))).numpy()
    assert (far.max(0) > 0.005).mean() > 0.5 and far.mean() > 20 * max(inside.mean(), 1e-4)


def test_depth_options_change_the_stage_key():
    from egopressure.init.config import InitConfig
    from egopressure.stages.contract import StageRef
    from egopressure.stages.init import STAGE

    up = [StageRef("s", "ingest", "a" * 32, "x"), StageRef("s", "sync", "b" * 32, "y")]
    keys = {STAGE.key(up, InitConfig(**kw)) for kw in
            ({}, {"depth_refine": False}, {"mask_depth_support": False}, {"depth_articulated": False},
             {"depth_silhouette_weight": 0.5}, {"mask_refine": "none"}, {"mask_refine_sure_erode_px": 3})}
    assert len(keys) == 7
    assert "egopressure.init.depth_fit" in STAGE.modules


def test_neutral_start_escapes_a_wrong_articulation(right_hand):
    """The stage's depth refinement (`Initializer._depth_refine`) on one frame of
    a near-neutral hand seen by 4 RGB-D views, started from a regressor-like
    articulation far off (a local minimum of the articulated fit): only the
    neutral start finds the hand; started from the truth, the neutral start
    does not pull it away."""
    from egopressure.hand.lbs import HandLayer
    from egopressure.init.config import InitConfig
    from egopressure.init.depth_fit import hand_cloud
    from egopressure.init.initializer import Initializer

    fp = _pose()
    fp[3:] = right_hand.hands_mean + np.random.default_rng(3).normal(0, 0.1, 45)
    V, _, K = _posed(right_hand, fp, np.zeros(3))
    transl = np.array([0.0, 0.0, -(V[:, 2].max() + 0.008)])
    V, K = V + transl, K + transl
    cams = _rig()
    per_view, centers, masks = {}, {}, []
    for v, cam in enumerate(cams):
        depth, mask = _depth_and_mask(cam, V, right_hand.faces)
        per_view[v], centers[v] = hand_points_world(depth, cam, mask, erode_px=1), cam.center
        masks.append(mask)
    cloud = hand_cloud(per_view, centers, 400)
    masks = np.stack(masks)[None].astype(np.uint8)
    wrong = fp.copy()
    wrong[3:] += np.array([2.5, -1.5, -1.5, 1.5]) @ np.asarray(right_hand.hands_components)[:4]
    tips = [4, 8, 12, 16, 20]

    def tips_error_mm(start, neutral):
        # This random articulation about the mean has fingers through each other (L_insec 139 mm^2,
        # unlike the simulator's hands): the self-intersection term would fight the truth, so it is off.
        ini = Initializer(InitConfig(depth_neutral_start=neutral, depth_intersection_weight=0.0))
        _, _, K0 = _posed(right_hand, start, transl)
        full_pose, tr, _, fitted = ini._depth_refine(
            HandLayer(right_hand), np.zeros(10), start[None], transl[None], K0[:1].copy(), [cloud],
            np.full((1, len(cams), 48), np.nan), np.ones((1, len(cams)), bool), np.ones((1, len(cams)), bool),
            masks, cams)
        assert fitted.all()
        _, _, K1 = _posed(right_hand, full_pose[0], tr[0])
        return 1000 * np.median(np.linalg.norm(K1[tips] - K[tips], axis=1))

    # Measured: 35.4 mm without the neutral start, 3.2 mm with it; 1.2 mm from the truth.
    assert tips_error_mm(wrong, False) > 30
    assert tips_error_mm(wrong, True) < 6
    assert tips_error_mm(fp, True) < 3


def test_rigid_residual_jacobian_matches_finite_differences():
    from egopressure.init.depth_fit import _rigid_residuals

    rng = np.random.default_rng(3)
    M = 40
    A = rng.normal(0, 0.03, (M, 3))
    N = rng.normal(size=(M, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    pivot = np.array([0.01, -0.02, -0.05])
    p = pivot + A + rng.normal(0, 0.005, (M, 3))
    res, jac = _rigid_residuals(p, A, N, pivot, np.sqrt(0.1))
    for y in (np.zeros(6), np.array([0.3, -0.2, 0.5, 0.01, -0.004, 0.02])):
        J = jac(y)
        assert J.shape == (4 * M, 6)
        h = 1e-7
        fd = np.stack([(res(y + h * e) - res(y - h * e)) / (2 * h) for e in np.eye(6)], 1)
        np.testing.assert_allclose(J, fd, atol=1e-6)
    # at y = 0 the residuals are the point-to-plane and point-to-point offsets
    r0 = res(np.zeros(6))
    np.testing.assert_allclose(r0[:M], np.einsum("ij,ij->i", p - pivot - A, N), atol=1e-12)


def test_intersection_term_keeps_the_fingers_apart(scene, right_hand):
    """From articulations with fingers through each other (L_insec 428-736 mm^2)
    and the depth and mask of one view, the fit without the self-intersection
    term pushes them further in; with it they end less entangled.

    One L-BFGS-B path is chaotic here (it varies with the machine's float
    summation order: 528 -> 486 mm^2 on one machine, 88-176 on another), so
    the test compares medians over five nearby starts, each fitted with and
    without the term from the same start. Measured (2-core x86-64, 1 and 2
    threads alike): the paired ratio with/without median 0.38 (the anatomical prior's PCA);
    without the term every start ends above where it began."""
    from egopressure.fit.intersection import PartFilter, detect_collisions, mesh_intersection_loss
    from egopressure.hand.lbs import HandLayer
    from egopressure.init.depth_fit import ViewEvidence, fit_mano_to_clouds

    comps = np.asarray(right_hand.hands_components)
    faces = np.asarray(right_hand.faces)
    faces_t = torch.as_tensor(np.array(faces, np.int64))
    pf = PartFilter(right_hand)

    def insec(fp, tr):
        V = torch.as_tensor(_posed(right_hand, fp, tr)[0][None])
        return float(mesh_intersection_loss(V, faces_t, detect_collisions(V, faces, pf))[0])

    tangled = scene["fp"].copy()
    tangled[3:] = tangled[3:] + np.array([2.61, 1.89, -1.41, -2.53, 1.25, -0.08]) @ comps[:6]
    cam = scene["cams"][0]
    cloud = hand_cloud({0: scene["per_view"][0]}, {0: cam.center}, 400)
    ev = [ViewEvidence.from_mask(_depth_and_mask(cam, scene["V"], faces)[1], cam.R, cam.T, cam.color)]
    starts, without, with_term = [], [], []
    for seed in range(5):
        fp = tangled.copy()
        if seed:
            fp[3:] += np.random.default_rng(seed).normal(0.0, 0.02, 45)
        starts.append(insec(fp, scene["transl"]))
        for w, out in ((0.0, without), (1e-7, with_term)):
            fit = fit_mano_to_clouds(HandLayer(right_hand), [cloud], [ev], fp[None], scene["transl"][None],
                                     np.zeros(10), comps, outer=4, iterations=20, scale_start_m=0.012,
                                     intersection_weight=w, intersection_rounds=4)
            out.append(insec(fit.full_pose[0], fit.transl[0]))
    starts, without, with_term = map(np.asarray, (starts, without, with_term))
    report = dict(start=starts.round(), without=without.round(), with_term=with_term.round())
    assert np.min(starts) > 300, report
    assert np.median(without / starts) > 1.2, report
    assert np.median(with_term / without) < 0.65, report


def test_irls_gauss_newton_reaches_least_squares_soft_l1_minimum():
    """The rigid ICP's solver: on a robust line-and-plane fit with 20 % gross outliers, reweighted
    Gauss-Newton reaches the minimum that scipy's least_squares(loss="soft_l1") finds."""
    from scipy.optimize import least_squares

    from egopressure.init.depth_fit import _irls_gauss_newton

    rng = np.random.default_rng(1)
    A = rng.normal(size=(400, 4))
    x_true = np.array([0.5, -1.0, 2.0, 0.1])
    b = A @ x_true + rng.normal(0, 0.01, 400)
    b[rng.choice(400, 80, replace=False)] += rng.normal(0, 3.0, 80)
    res = lambda x: A @ x - b  # noqa: E731
    jac = lambda x: A  # noqa: E731
    ref = least_squares(res, np.zeros(4), jac=jac, loss="soft_l1", f_scale=0.02, xtol=1e-12, ftol=1e-12).x
    got = _irls_gauss_newton(res, np.zeros(4), jac, 0.02, max_steps=50)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert np.abs(got - x_true).max() < 0.01
