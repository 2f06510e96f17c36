"""Shape refinement and the virtual pressure render (egopressure.fit.shape_refinement,
egopressure.fit.pressure_render)."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from egopressure.fit.pressure_render import (SupersampledPadCamera, VirtualPressureRenderer,  # noqa: E402
                                             pressure_reprojection_metrics)
from egopressure.fit.shape_refinement import LOSS_NAMES, release_to_uv_pressure_kpa, uv_pressure_to_release
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, grid_to_pad_xy  # noqa: E402


def _plane(n: int = 24, half: float = 0.03, z: float = 0.0, flip: bool = False):
    """A square grid mesh in the pad plane (x, y in [-half, half], world z),
    faces oriented to face down (+z, towards the pad camera) unless `flip`;
    one uv per vertex covering [0.1, 0.9]^2."""
    g = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(g, g)
    verts = np.stack([xx.ravel(), yy.ravel(), np.full(n * n, z)], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, d]]
    faces = np.array(faces)
    # outward normal +z (down, towards the pad camera): (c - a) x (b - a) has +z for this winding
    n0 = np.cross(verts[faces[0, 1]] - verts[faces[0, 0]], verts[faces[0, 2]] - verts[faces[0, 0]])
    if (n0[2] < 0) != flip:
        faces = faces[:, ::-1].copy()
    uv = 0.1 + 0.8 * (verts[:, :2] + half) / (2 * half)
    return (torch.tensor(verts, dtype=torch.float32)[None], torch.tensor(faces), torch.tensor(uv, dtype=torch.float32))


def test_supersampled_pad_camera_scales_the_grid():
    cam = SupersampledPadCamera(3)
    assert cam.image_size == (GRID_ROWS * 3, GRID_COLS * 3)
    x, y = grid_to_pad_xy(np.array([10.5]), np.array([20.5]))
    xy, depth = cam.project(torch.tensor([[[float(x[0]), float(y[0]), -0.01]]]))
    assert torch.allclose(xy[0, 0, 0], torch.tensor([31.5, 61.5]), atol=1e-3)
    assert torch.allclose(depth, torch.tensor(0.01))
    with pytest.raises(ValueError):
        SupersampledPadCamera(0)


@pytest.mark.parametrize("factor", [1, 2])
def test_uniform_texture_renders_its_value_on_the_covered_cells(factor):
    verts, faces, uv = _plane(z=-0.002)
    vr = VirtualPressureRenderer(faces, uv, faces, factor)
    tex = torch.full((1, 1, 32, 32), 3.0)
    r = vr.render(verts, tex)
    assert r.pressure.shape == (1, GRID_ROWS, GRID_COLS)
    full = r.coverage[0] == 1
    assert full.sum() > 1500  # 6 x 6 cm ~ 46 x 46 cells
    assert torch.allclose(r.pressure[0][full], torch.tensor(3.0), atol=1e-5)
    assert torch.allclose(r.height[0][full], torch.tensor(0.002), atol=1e-6)
    assert (r.pressure[0][r.coverage[0] == 0] == 0).all()


def test_culling_keeps_only_faces_towards_the_pad():
    verts, faces, uv = _plane(z=-0.002, flip=True)
    vr = VirtualPressureRenderer(faces, uv, faces, 1)
    assert vr.render(verts, torch.ones(1, 1, 8, 8)).coverage.sum() == 0


def test_bake_then_render_reproduces_a_pressure_blob_and_is_differentiable():
    verts, faces, uv = _plane(z=-0.0005)
    vr = VirtualPressureRenderer(faces, uv, faces, 2)
    rr, cc = np.mgrid[0:GRID_ROWS, 0:GRID_COLS]
    blob = 20.0 * np.exp(-((rr - 52) ** 2 + (cc - 95) ** 2) / (2 * 5.0 ** 2))
    measured = torch.tensor(blob[None], dtype=torch.float32)
    tex = vr.bake_pad_pressure(measured, verts, size=96)
    assert tex.shape == (1, 96, 96) and (tex >= 0).all() and tex.max() > 10
    r = vr.render(verts, tex[:, None])
    m = pressure_reprojection_metrics(r.pressure.numpy(), blob[None], 1.0)
    assert m["correlation"][0] > 0.98 and m["contact_iou"][0] > 0.85
    # gradients reach the texture and the vertices
    t = tex[:, None].clone().requires_grad_(True)
    v = verts.clone().requires_grad_(True)
    r = vr.render(v, t)
    ((r.pressure - measured) ** 2).mean().add(r.height.abs().mean()).backward()
    assert t.grad.abs().sum() > 0 and v.grad.abs().sum() > 0


def test_pressure_reprojection_metrics_on_constructed_grids():
    a = np.zeros((3, GRID_ROWS, GRID_COLS), np.float32)
    a[:, 10:20, 10:20] = 5.0
    b = a.copy()
    b[1] = 0
    b[1, 50:60, 50:60] = 5.0
    b[2] = 0
    a[2] = 0
    m = pressure_reprojection_metrics(b, a, 1.0)
    assert m["mae_kpa"][0] == 0 and m["contact_iou"][0] == 1 and m["volumetric_iou"][0] == 1
    assert m["correlation"][0] == pytest.approx(1.0)
    assert m["contact_iou"][1] == 0 and m["mae_kpa"][1] == pytest.approx(1000 / a[0].size)
    assert np.isnan(m["contact_iou"][2]) and np.isnan(m["volumetric_iou"][2])


def test_release_pressure_map_round_trip():
    uv = np.zeros((2, 16, 16), np.float32)
    uv[0, 3:6, 4:9] = np.linspace(1, 30, 15).reshape(3, 5)
    pmap, prange = uv_pressure_to_release(uv)
    assert pmap.dtype == np.float32 and pmap.max() == pytest.approx(1.0) and pmap[1].max() == 0
    assert prange[1].tolist() == [0.0, 0.0] and prange[0, 1] > 0
    np.testing.assert_allclose(release_to_uv_pressure_kpa(pmap, prange), uv, rtol=1e-5, atol=1e-5)


# -- the stage on the tiny simulated session -----------------------------------------------------


@pytest.fixture(scope="module")
def annotated(sim_session_dir, tmp_path_factory):
    from shape_fixture import annotated_workspace

    return annotated_workspace(sim_session_dir, tmp_path_factory.getbasetemp() / "annotated_ws")


def test_shape_stage_writes_the_annotation_layout(annotated):
    with h5py.File(annotated.pose.path) as f:
        pose_ann = f["has_annotation"][()]
        pose_v = f["vertices"][()]
        pose_joints = f["joints"][()]
    with h5py.File(annotated.shape.path) as f:
        ann = f["has_annotation"][()]
        T = len(ann)
        want = {"vertices": (T, 778, 3), "joint_position": (T, 21, 3), "betas": (T, 10), "full_pose": (T, 48),
                "transl": (T, 3), "normals": (T, 778, 3), "displacement": (T, 778), "visible_vertices": (T, 7, 778),
                "pressure_map": (T, 224, 224), "pressure_map_range": (T, 2), "losses": (T, len(LOSS_NAMES))}
        for k, shape in want.items():
            assert f[k].shape == shape, k
        assert list(f["losses"].attrs["loss_names"]) == list(LOSS_NAMES)
        assert f.attrs["hand_side"] in ("left", "right")
        assert f["visible_vertices"].dtype == bool and f["pressure_map"].dtype == np.float32
        d = f["displacement"][()]
        v = f["vertices"][()]
        joints = f["joint_position"][()]
        n = f["normals"][()]
        pm = f["pressure_map"][()]
        vis = f["visible_vertices"][()]
        losses = f["losses"][()]
    assert (ann == pose_ann).all() and ann.sum() >= 8
    # displacement bounded, along the normals of the pose mesh
    assert np.isfinite(d[ann]).all() and np.abs(d[ann]).max() <= 0.008 + 1e-7
    np.testing.assert_allclose(v[ann], pose_v[ann] + d[ann][..., None] * n[ann], atol=1e-6)
    assert np.isnan(v[~ann]).all()
    # the keypoints are the LBS mesh's (the skeleton), not moved with the soft-tissue displacement
    np.testing.assert_array_equal(joints[ann], pose_joints[ann])
    assert np.isnan(joints[~ann]).all()
    assert vis[ann].any(-1).sum() >= 2 * ann.sum()  # at least two views see some vertices
    assert (pm[ann] >= 0).all() and (pm[ann] <= 1 + 1e-6).all()
    assert np.isfinite(losses[ann]).all()


def test_shape_pressure_map_reproduces_the_measured_footprint(annotated):
    seq = annotated.seq
    with h5py.File(seq.sync.path) as f:
        kpa = f["pressure/kpa"][()]
    with h5py.File(annotated.shape.path) as f:
        ann = f["has_annotation"][()]
        rendered = f["rendered_pressure_kpa"][()]
        pr = f["pressure_map_range"][()]
    contact = ann & (kpa.reshape(len(kpa), -1).max(1) > 1.0)
    assert contact.sum() >= 1, "the tiny gesture presses the pad"
    assert (pr[contact, 1] > 0).all()
    m = pressure_reprojection_metrics(rendered[contact], kpa[contact], 1.0)
    assert np.isfinite(m["contact_iou"]).all()  # something rendered or measured on every contact frame
    # where the pose stage put the hand near the pad, every frame's footprint matches
    with h5py.File(annotated.pose.path) as f:
        height = -f["vertices"][()][..., 2].max(-1)  # lowest vertex above the pad, metres
    near = height[contact] < 0.012
    assert near.any(), height[contact]
    assert (m["contact_iou"][near] > 0.8).all() and (m["correlation"][near] > 0.95).all(), (m, height[contact])
    # frames without contact carry no pressure
    assert (pr[ann & (kpa.reshape(len(kpa), -1).max(1) == 0), 1] == 0).all()


def test_refine_batch_decreases_the_objective(annotated):
    from egopressure.fit.inputs import InitEstimate, PoseResult
    from egopressure.fit.observations import ObservationSource
    from egopressure.fit.pose_optimization import Fitter
    from egopressure.fit.shape_refinement import ShapeRefiner
    from egopressure.io.frames import SequenceFrames
    from shape_fixture import SHAPE_CFG

    seq = annotated.seq
    pose = PoseResult.load(annotated.pose)
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        kpa = frames.pressure_kpa()
        est = InitEstimate.load(seq.init)
        fitter = Fitter(SHAPE_CFG.assets, pose.hand_side, SHAPE_CFG.render)
        src = ObservationSource(frames, est, SHAPE_CFG.render, fitter.device)
        ann = np.flatnonzero(pose.has_annotation)
        height = -pose.vertices[ann][..., 2].max(-1)
        contact = kpa[ann].reshape(len(ann), -1).max(1) > 1
        near = ann[contact & (height < 0.012)]
        fr = np.unique(np.concatenate([near[:1], ann[~contact][:2]]))  # a press the pose put on the pad + two free
        assert len(fr) == 3
        r = ShapeRefiner(fitter, SHAPE_CFG).refine_batch(src, fr, pose.vertices[fr], pose.normals[fr], kpa[fr])
        est.close()
    h = r.history
    assert len(h) == 8 and h[-1] < h[0]
    assert r.visible.shape == (3, 7, 778) and r.pressure_uv_kpa.shape == (3, 224, 224)


def test_default_shape_settings_lower_the_qa_mask_and_depth_losses(annotated):
    """The issue's "L_M and L_D fall at each stage", for the shape stage at its default objective
    and schedule: the hard QA losses of the refined mesh are clearly below the pose stage's on the
    same frames (4 presses, 4 free frames). Here: L_M 0.078 -> 0.065, L_D 0.167 -> 0.150; the former
    defaults (blur 0.5, lambda_M / lambda_D 1, 14 steps of 1e-4) moved them by 0.2 % and 0.02 %."""
    from egopressure.fit.config import ShapeConfig
    from egopressure.fit.inputs import InitEstimate, PoseResult
    from egopressure.fit.objective import RenderObjective
    from egopressure.fit.observations import ObservationSource
    from egopressure.fit.pose_optimization import Fitter
    from egopressure.fit.shape_refinement import ShapeRefiner, refine_sequence
    from egopressure.hand.loader import load_hand_model
    from egopressure.io.frames import SequenceFrames
    from egopressure.qa.config import QaConfig
    from egopressure.qa.metrics import hard_render_losses

    seq, cfg, qa = annotated.seq, ShapeConfig(), QaConfig()
    pose = PoseResult.load(annotated.pose)
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        kpa = frames.pressure_kpa()
        est = InitEstimate.load(seq.init)
        ann = np.flatnonzero(pose.has_annotation)
        contact = kpa[ann].reshape(len(ann), -1).max(1) > 1
        fr = np.unique(np.concatenate([ann[contact][:4], ann[~contact][:4]]))
        fitter = Fitter(cfg.assets, pose.hand_side, cfg.render)
        res = refine_sequence(ShapeRefiner(fitter, cfg), ObservationSource(frames, est, cfg.render, fitter.device),
                              pose, kpa, frames=fr)
        obj = RenderObjective(qa.render_config(), load_hand_model(pose.hand_model, pose.hand_side))
        qsrc = ObservationSource(frames, est, qa.render_config(), obj.device)
        before = hard_render_losses(obj, qsrc, pose.vertices, fr, qa.crop_size)
        after = hard_render_losses(obj, qsrc, res.vertices, fr, qa.crop_size)
        est.close()
    for name, b, a in zip(("L_M", "L_D"), before, after):
        b, a = np.nanmean(b[fr]), np.nanmean(a[fr])
        assert a < 0.95 * b, (name, b, a)
