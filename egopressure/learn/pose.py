"""Predicted hand poses for the benchmarks, and the pose benchmark (the
paper's HaMeR fine-tuning table).

The HaMeR-style regressor is the init engineer's `egopressure.init.training.nets.InitNet`
(its PyTorch side: pose head with MANO rotations, betas and a weak-perspective
camera [s, tx, ty]; the ONNX export `pose_regressor.onnx` is its HaMeR
interface). Here:

- `pretrain_pose_regressor`: the "pretrained HaMeR" of the benchmarks: InitNet
  trained by `egopressure.init.training.build.train_init_net` on the init's generic
  simulated training views (`generate_training_views`: random cameras, hands
  and poses, not the annotated dataset), cached as a torch file;
- `PosePredictor` (`InitNetPosePredictor` on a torch InitNet,
  `OnnxPosePredictor` on a HaMeR-format ONNX file via
  `egopressure.init.hamer.HandRegressor`): one colour image + a hand box ->
  MANO parameters in the camera frame, and the 21 joints and 778 vertices
  (hand model forward), metres;
- `run_pose_prediction`: the `pose_prediction` store stage, predictions for
  every (timeline frame, camera) with an annotation: what the "RGB + pred
  pose" baselines and PressureFormer's V_hand read. The hand box is the box of
  the annotated mesh's projection (as HaMeR is evaluated with given boxes);
  nothing else of the annotation enters the prediction;
- `annotated_pose_views`, `finetune_pose_regressor`, `evaluate_pose_regressor`
  (`evaluate_pose_predictor` for any predictor, e.g. the shipped ONNX):
  fine-tuning on the annotated dataset and MPJPE / Procrustes-aligned
  reconstruction error (PA-MPJPE) of the 21 joints, root (wrist) aligned, mm;
- `load_shipped_regressor`: the PyTorch side of the shipped
  `pose_regressor.onnx` from the state_dict its build keeps in its cache,
  checked against the ONNX file (the benchmark's `--baseline shipped`).

Crop conventions are the init stage's (`egopressure.init.crops.CropWindow`,
left hands mirrored, `crop_to_camera`).
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from egopressure.assets import model_path
from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.frames import SequenceFrames
from egopressure.io.release_schema import read_shape_annotation
from egopressure.io.store import SequenceStore, StageWriter, write_array
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, Intrinsics, project_points, transform_points
from egopressure.stages.contract import StageDef, StageRef, StageResult

STAGE = StageDef("pose_prediction", code=__name__, version="1")


class RegressorSettings(ConfigBase):
    """Pretraining and fine-tuning of the HaMeR-style regressor (CPU-sized defaults)."""

    width: float = 0.75
    """InitNet channel width multiplier (the init build's)."""
    crop_scale: float = 1.3
    """Crop side / hand box side (the init stage's)."""
    pretrain_views: int = 1200
    """Generic simulated views to pretrain on (the init build: 6000)."""
    pretrain_steps: int = 600
    """Pretraining optimizer steps (the init build: 1500)."""
    finetune_steps: int = 300
    """Fine-tuning steps on the annotated dataset."""
    finetune_lr: float = 5e-4
    """Fine-tuning learning rate (AdamW, cosine to 0)."""
    batch: int = 16
    lr: float = 2e-3
    """Pretraining peak learning rate (OneCycle)."""
    seed: int = 0
    threads: int = 1


def _hand_layer(side: str):
    from egopressure.hand import HandLayer
    from egopressure.hand.loader import load_hand_model

    key = ("layer", side)
    if key not in _LAYERS:
        _LAYERS[key] = HandLayer(load_hand_model("synthetic", side))
    return _LAYERS[key]


_LAYERS: dict = {}


@dataclass
class HandPrediction:
    """One view's predicted hand, camera frame (metres, radians):
    full_pose (48,) axis-angle (flat hand), betas (10,), transl (3,),
    joints (21, 3), vertices (778, 3)."""

    full_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    vertices: np.ndarray


def mano_forward(side: str, full_pose: np.ndarray, betas: np.ndarray, transl: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Joints (B, 21, 3) and vertices (B, 778, 3) of MANO parameters (B, 48), (B, 10), (B, 3)."""
    layer = _hand_layer(side)
    with torch.no_grad():
        o = layer(torch.as_tensor(np.asarray(betas, np.float64)).reshape(-1, 10),
                  full_pose=torch.as_tensor(np.asarray(full_pose, np.float64)).reshape(-1, 48),
                  transl=torch.as_tensor(np.asarray(transl, np.float64)).reshape(-1, 3))
    return o.keypoints.numpy(), o.vertices.numpy()


class PosePredictor(Protocol):
    """bgr image (H, W, 3), box (4,) x0 y0 x1 y1 pixels, side, colour intrinsics -> HandPrediction."""

    digest: str

    def predict(self, bgr: np.ndarray, box: np.ndarray, side: str, intr: Intrinsics) -> HandPrediction: ...


class InitNetPosePredictor:
    """Predictions of a torch InitNet (the PyTorch side of the HaMeR-style regressor)."""

    def __init__(self, net, crop_scale: float = 1.3, digest: str | None = None):
        self.net = net.eval()
        self.crop_scale = float(crop_scale)
        self.digest = digest or content_hash(b"".join(p.detach().numpy().tobytes() for p in net.state_dict().values()
                                                      if p.dtype.is_floating_point))

    @torch.no_grad()
    def predict(self, bgr: np.ndarray, box: np.ndarray, side: str, intr: Intrinsics) -> HandPrediction:
        from egopressure.hand.model import mirror_axis_angle
        from egopressure.init.crops import CropWindow, imagenet_tensor, resize_crop
        from egopressure.init.hamer import crop_to_camera
        from egopressure.init.training.nets import CROP

        win = CropWindow.around_box(np.asarray(box, np.float64), self.crop_scale)
        flip = side == "left"
        x = torch.as_tensor(imagenet_tensor(resize_crop(win.extract(bgr), CROP, flip)))
        out = self.net.pose(self.net.backbone(x))
        rot = torch.cat([out["global_orient"], out["hand_pose"]], 1)[0].numpy().astype(np.float64)
        aa = Rotation.from_matrix(rot).as_rotvec().reshape(-1)
        cam = out["pred_cam"][0].numpy().astype(np.float64).copy()
        betas = out["betas"][0].numpy().astype(np.float64)
        if flip:
            aa = mirror_axis_angle(aa)
            cam[1] = -cam[1]
        transl = crop_to_camera(cam, win, intr.fx, intr.fy, intr.cx, intr.cy)
        j, v = mano_forward(side, aa, betas, transl)
        return HandPrediction(aa, betas, transl, j[0], v[0])


class OnnxPosePredictor:
    """Predictions of a HaMeR-format ONNX regressor (`egopressure.init.hamer.HandRegressor`)."""

    def __init__(self, path: str | os.PathLike, crop_scale: float = 1.3, threads: int = 1):
        from egopressure.assets import sha256_file
        from egopressure.init.hamer import HandRegressor

        self.regressor = HandRegressor(path, threads)
        self.crop_scale = float(crop_scale)
        self.digest = sha256_file(path)

    def predict(self, bgr: np.ndarray, box: np.ndarray, side: str, intr: Intrinsics) -> HandPrediction:
        from egopressure.init.crops import CropWindow

        win = CropWindow.around_box(np.asarray(box, np.float64), self.crop_scale)
        est = self.regressor.predict(bgr, win, side, intr.fx, intr.fy, intr.cx, intr.cy)
        j, v = mano_forward(side, est.full_pose, est.betas, est.transl)
        return HandPrediction(est.full_pose, est.betas, est.transl, j[0], v[0])


def annotation_box(vertices_world: np.ndarray, R: np.ndarray, T: np.ndarray, intr: Intrinsics) -> np.ndarray | None:
    """(4,) x0, y0, x1, y1 of the mesh's projection (with distortion), pixels; None when off-image."""
    z = transform_points(R, T, vertices_world)[:, 2]
    if (z <= 1e-3).any():
        return None
    uv = project_points(vertices_world, R, T, intr)
    lo, hi = uv.min(0) - 0.5, uv.max(0) + 0.5
    lo, hi = np.maximum(lo, [-0.5, -0.5]), np.minimum(hi, [intr.width - 0.5, intr.height - 0.5])
    if (hi - lo).min() < 4:
        return None
    return np.concatenate([lo, hi])


class PosePredictionConfig(ConfigBase):
    """The `pose_prediction` stage."""

    predictor: str = ""
    """Digest of the predictor's weights (part of the stage key)."""
    cameras: tuple[str, ...] = CAMERA_TOKENS
    """Cameras to predict in."""
    frame_stride: int = 1
    """Predict on every n-th annotated frame (the others stay NaN)."""


def run_pose_prediction(store: SequenceStore, ingest: StageRef, sync: StageRef, tracking: StageRef,
                        shape: StageRef, predictor: PosePredictor, cfg: PosePredictionConfig | None = None,
                        progress: Progress = NULL_PROGRESS) -> StageResult:
    """Publish `pose_prediction.h5`: per (frame, camera) the predicted MANO
    parameters and joints / vertices in that camera's colour frame.

    ```
    joints_cam   (T, 8, 21, 3) float32 metres, NaN where nothing was predicted
    vertices_cam (T, 8, 778, 3) float32 metres
    full_pose    (T, 8, 48) float32 camera frame; betas (T, 8, 10); transl (T, 8, 3)
    attrs: predictor (digest)
    ```"""
    cfg = (cfg or PosePredictionConfig()).model_copy(update={"predictor": predictor.digest})

    def compute(out: StageWriter) -> None:
        ann = read_shape_annotation(shape.path)
        with SequenceFrames(ingest, sync, tracking) as fr:
            T, C = len(fr), len(CAMERA_TOKENS)
            side = fr.meta.hand_side
            arrays = {"joints_cam": np.full((T, C, 21, 3), np.nan, np.float32),
                      "vertices_cam": np.full((T, C, 778, 3), np.nan, np.float32),
                      "full_pose": np.full((T, C, 48), np.nan, np.float32),
                      "betas": np.full((T, C, 10), np.nan, np.float32),
                      "transl": np.full((T, C, 3), np.nan, np.float32)}
            n = 0
            for t in range(0, T, cfg.frame_stride):
                if not ann.has_annotation[t]:
                    continue
                for token in cfg.cameras:
                    if not fr.has(t, token):
                        continue
                    R, Tv = fr.pose(t, token)
                    if not (np.isfinite(R).all() and np.isfinite(Tv).all()):
                        continue
                    intr = fr.calibration[token].color
                    box = annotation_box(ann.vertices[t].astype(np.float64), R, Tv, intr)
                    if box is None:
                        continue
                    p = predictor.predict(fr.color(t, token), box, side, intr)
                    c = CAMERA_TOKENS.index(token)
                    arrays["joints_cam"][t, c], arrays["vertices_cam"][t, c] = p.joints, p.vertices
                    arrays["full_pose"][t, c], arrays["betas"][t, c], arrays["transl"][t, c] = \
                        p.full_pose, p.betas, p.transl
                    n += 1
                progress.advance("pose predictions", t + 1, T)
        for k, a in arrays.items():
            write_array(out.h5, k, a, chunk_frames=1)
        out.h5.attrs["predictor"] = predictor.digest
        out.metrics["predictions"] = n

    return STAGE.run(store, {"ingest": ingest, "sync": sync, "tracking": tracking, "shape": shape}, cfg, compute)


# -- regressor training ---------------------------------------------------------------------------------


def _settings_key(s: RegressorSettings, extra: dict | None = None) -> str:
    from egopressure.codeversion import source_hash

    return content_hash(canonical_json({"s": s.model_dump(mode="json"), "init": source_hash("egopressure.init"),
                                        **(extra or {})}))[:16]


def save_regressor(path: str | os.PathLike, net, info: dict) -> Path:
    """torch file {state_dict, width, info}, written atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"state_dict": net.state_dict(), "width": float(getattr(net, "_width", 0.75)), "info": info}, tmp)
    os.replace(tmp, path)
    return path


def load_regressor(path: str | os.PathLike):
    """An InitNet from `save_regressor`'s file (eval mode)."""
    from egopressure.init.training.nets import InitNet

    data = torch.load(path, map_location="cpu", weights_only=True)
    net = InitNet(data["width"])
    net._width = data["width"]
    net.load_state_dict(data["state_dict"])
    return net.eval()


def generic_pose_views(cache_dir: str | os.PathLike, settings: RegressorSettings | None = None,
                       progress: Progress = NULL_PROGRESS, workers: int = 1):
    """The generic simulated training views of the pretraining
    (`settings.pretrain_views` of `generate_training_views`, seed
    `settings.seed`; rendered once, cached under `cache_dir/views`)."""
    from egopressure.init.training.synthdata import TrainingSpec, generate_training_views

    s = settings or RegressorSettings()
    spec = TrainingSpec(n_views=s.pretrain_views, seed=s.seed)
    return generate_training_views(spec, workers=workers, progress=progress, cache_dir=Path(cache_dir) / "views")


def pretrain_pose_regressor(cache_dir: str | os.PathLike, settings: RegressorSettings | None = None,
                            progress: Progress = NULL_PROGRESS, workers: int = 1) -> Path:
    """The pretrained regressor (cached in `cache_dir/pose-regressor-<key>.pt`):
    InitNet trained on `settings.pretrain_views` generic simulated views
    (`generic_pose_views`)."""
    from egopressure.init.training.build import TrainSettings, train_init_net

    s = settings or RegressorSettings()
    cache = Path(cache_dir)
    # keyed on the pretraining's settings only: one pretrained net serves every fine-tuning budget
    path = cache / f"pose-regressor-{_settings_key(s.model_copy(update={'finetune_steps': 0, 'finetune_lr': 0.0}))}.pt"
    if path.is_file():
        return path
    t0 = time.perf_counter()
    views = generic_pose_views(cache, s, progress, workers)
    t_render = time.perf_counter() - t0
    ts = TrainSettings(steps=s.pretrain_steps, batch=s.batch, lr=s.lr, width=s.width, crop_scale=s.crop_scale,
                       threads=s.threads)
    net, metrics = train_init_net(views, ts, s.seed, progress)
    net._width = s.width
    return save_regressor(path, net, {"kind": "pretrained on generic simulated views", "views": len(views),
                                      "steps": s.pretrain_steps, "metrics": metrics, "render_s": t_render,
                                      "train_s": time.perf_counter() - t0 - t_render})


def camera_frame_mano(full_pose_world: np.ndarray, betas: np.ndarray, transl_world: np.ndarray, R: np.ndarray,
                      T: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """World-frame MANO (48,), (10,), (3,) -> the same hand in a camera frame:
    global orientation R R_g and transl' = R (J0 + t) + T - J0, with J0 the
    rest root joint of `betas` (LBS rotates about it)."""
    from egopressure.hand.loader import load_hand_model

    J0 = load_hand_model("synthetic", side).rest_joints(np.asarray(betas, np.float64))[0]
    Rg = Rotation.from_rotvec(np.asarray(full_pose_world[:3], np.float64)).as_matrix()
    go = Rotation.from_matrix(np.asarray(R) @ Rg).as_rotvec()
    t = np.asarray(R) @ (J0 + np.asarray(transl_world, np.float64)) + np.asarray(T) - J0
    return np.concatenate([go, np.asarray(full_pose_world[3:], np.float64)]), t


def annotated_pose_views(sequences, cameras=CAMERA_TOKENS, participants=None, frame_stride: int = 1,
                         max_views: int | None = None, frames=None):
    """`egopressure.init.training.synthdata.TrainingView`s from annotated stores: the
    full colour image, the annotated mesh's silhouette, its box, the projected
    joints, and the annotation's MANO parameters in the camera frame.

    `frames`: timeline frame indices to take (e.g. `range(0, 10)`; a held-out
    split by frame), None = every `frame_stride`-th annotated frame."""
    keep = None if frames is None else {int(t) for t in frames}
    from egopressure.hand.loader import load_hand_model
    from egopressure.init.training.synthdata import TrainingView
    from egopressure.io.release import hand_silhouette

    views = []
    for seq in sequences:
        ann = read_shape_annotation(seq.shape.path)
        with SequenceFrames(seq.ingest, seq.sync, seq.tracking) as fr:
            if participants is not None and fr.meta.participant_id not in participants:
                continue
            side = fr.meta.hand_side
            faces = np.asarray(load_hand_model("synthetic", side).faces)
            for t in range(0, len(fr), frame_stride):
                if not ann.has_annotation[t] or (keep is not None and t not in keep):
                    continue
                for token in cameras:
                    if not fr.has(t, token):
                        continue
                    R, Tv = fr.pose(t, token)
                    if not (np.isfinite(R).all() and np.isfinite(Tv).all()):
                        continue
                    intr = fr.calibration[token].color
                    verts = ann.vertices[t].astype(np.float64)
                    box = annotation_box(verts, R, Tv, intr)
                    if box is None:
                        continue
                    pose_c, transl_c = camera_frame_mano(ann.full_pose[t], ann.betas[t], ann.transl[t], R, Tv, side)
                    joints = ann.joint_position[t].astype(np.float64)
                    views.append(TrainingView(
                        image=fr.color(t, token), mask=hand_silhouette(verts, faces, R, Tv, fr.calibration[token]) > 0,
                        keypoints_2d=project_points(joints, R, Tv, intr).astype(np.float32),
                        box=box.astype(np.float32), side=side, global_orient=pose_c[:3].astype(np.float32),
                        hand_pose=pose_c[3:].astype(np.float32), betas=ann.betas[t].astype(np.float32),
                        transl=transl_c.astype(np.float32),
                        keypoints_cam=transform_points(R, Tv, joints).astype(np.float32),
                        fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy))
    if max_views is not None and len(views) > max_views:
        idx = np.linspace(0, len(views) - 1, max_views).round().astype(int)
        views = [views[i] for i in idx]
    return views


def finetune_pose_regressor(net, views, settings: RegressorSettings | None = None,
                            progress: Progress = NULL_PROGRESS):
    """A fine-tuned copy of `net` on `views` (the init build's crops,
    augmentation and losses; AdamW with a cosine schedule)."""
    from egopressure.init.training.build import training_batch, training_step

    s = settings or RegressorSettings()
    torch.manual_seed(s.seed)
    rng = np.random.default_rng([s.seed, 0xF17E])
    tuned = copy.deepcopy(net).train()
    opt = torch.optim.AdamW(tuned.parameters(), lr=s.finetune_lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, s.finetune_steps))
    for step in range(s.finetune_steps):
        b = training_batch(views, rng.integers(0, len(views), s.batch), rng, s.crop_scale)
        loss, _ = training_step(tuned, opt, sched, b)
        progress.metric("finetune/loss", float(loss.detach()), step + 1)
        progress.advance("finetune steps", step + 1, s.finetune_steps)
    return tuned.eval()


def procrustes_align(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Similarity (scale, rotation, translation) alignment of pred (N, 3) onto gt (N, 3)."""
    mp, mg = pred.mean(0), gt.mean(0)
    p, g = pred - mp, gt - mg
    U, S, Vt = np.linalg.svd(p.T @ g)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = (U @ D @ Vt).T
    scale = (S * np.diag(D)).sum() / max((p ** 2).sum(), 1e-12)
    return scale * p @ R.T + mg


def pose_errors(pred_joints: np.ndarray, gt_joints: np.ndarray) -> dict[str, float]:
    """MPJPE (wrist-aligned) and PA-MPJPE (Procrustes-aligned, "reconstruction
    error") over (B, 21, 3) joints in metres -> mean over joints and samples, mm."""
    pred, gt = np.asarray(pred_joints, np.float64), np.asarray(gt_joints, np.float64)
    rel_p, rel_g = pred - pred[:, :1], gt - gt[:, :1]
    mpjpe = np.linalg.norm(rel_p - rel_g, axis=-1).mean()
    pa = np.mean([np.linalg.norm(procrustes_align(p, g) - g, axis=-1).mean() for p, g in zip(pred, gt)])
    return {"mpjpe_mm": float(mpjpe * 1000), "pa_mpjpe_mm": float(pa * 1000), "samples": float(len(pred))}


def evaluate_pose_predictor(predictor: PosePredictor, views) -> dict[str, float]:
    """MPJPE / PA-MPJPE (mm) of any `PosePredictor`'s 21 joints on `views`
    (`TrainingView`s; the views' boxes, un-augmented crops)."""
    if not views:
        raise ValueError("evaluate_pose_predictor: no views to evaluate on")
    out_p, out_g = [], []
    for v in views:
        intr = Intrinsics(v.fx, v.fy, v.cx, v.cy, v.image.shape[1], v.image.shape[0])
        p = predictor.predict(v.image, v.box, v.side, intr)
        out_p.append(p.joints)
        out_g.append(np.asarray(v.keypoints_cam, np.float64))
    return pose_errors(np.stack(out_p), np.stack(out_g))


@torch.no_grad()
def evaluate_pose_regressor(net, views, crop_scale: float = 1.3) -> dict[str, float]:
    """MPJPE / PA-MPJPE (mm) of a torch InitNet's 21 joints on `views` (un-augmented crops)."""
    return evaluate_pose_predictor(InitNetPosePredictor(net, crop_scale, digest="eval"), views)


def load_shipped_regressor(weights: str | os.PathLike, model_dir: str | os.PathLike | None = None, views=(),
                           tol_m: float = 1e-4):
    """The PyTorch side of the shipped `pose_regressor.onnx` (eval mode).

    The repository ships only the ONNX export; `build_models` keeps the
    trained InitNet's state_dict in its cache (`<cache>/init_net-seed<seed>.pt`,
    e.g. `.cache/init-views/` of `egopressure models build`). `weights` is
    that file; the width comes from `model_dir/manifest.json`
    (`training.width`; `model_dir` defaults to the built-in models). With
    `views`, the net's joints must match the ONNX model's on each of them
    within `tol_m` metres, else ValueError (weights of another build)."""
    from egopressure.init.training.build import BUILTIN_MODEL_DIR
    from egopressure.init.training.nets import InitNet

    model_dir = Path(model_dir) if model_dir is not None else BUILTIN_MODEL_DIR
    manifest = model_dir / "manifest.json"
    try:
        width = float(json.loads(manifest.read_text(encoding="utf-8"))["training"]["width"])
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{manifest}: no training.width ({e})") from e
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file (the shipped regressor's state_dict is written by "
                                f"`egopressure models build --cache DIR` as DIR/init_net-seed<seed>.pt)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    net = InitNet(width)
    net._width = width
    try:
        net.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path}: not an InitNet(width={width}) state_dict ({manifest}): {e}") from e
    net.eval()
    if views:
        onnx_pred = OnnxPosePredictor(model_dir / "pose_regressor.onnx")
        torch_pred = InitNetPosePredictor(net, onnx_pred.crop_scale, digest="check")
        for v in views:
            intr = Intrinsics(v.fx, v.fy, v.cx, v.cy, v.image.shape[1], v.image.shape[0])
            d = np.abs(torch_pred.predict(v.image, v.box, v.side, intr).joints
                       - onnx_pred.predict(v.image, v.box, v.side, intr).joints).max()
            if d > tol_m:
                raise ValueError(f"{path}: its joints differ from {model_dir / 'pose_regressor.onnx'}'s by "
                                 f"{d * 1000:.2f} mm (> {tol_m * 1000:.2f}): not the weights of the shipped build")
    return net


def predictor_from(path: str | os.PathLike, crop_scale: float = 1.3) -> PosePredictor:
    """A predictor from a file: `.onnx` (HaMeR interface) or a `save_regressor` torch file; or a
    registered model version (`models:/egopressure-regressor/3`: `egopressure.assets.model_path`)."""
    p = model_path(path)
    if p.suffix == ".onnx":
        return OnnxPosePredictor(p, crop_scale)
    return InitNetPosePredictor(load_regressor(p), crop_scale, digest=content_hash(p.read_bytes()))


__all__ = ["HandPrediction", "InitNetPosePredictor", "OnnxPosePredictor", "PosePredictionConfig", "PosePredictor",
           "RegressorSettings", "STAGE", "annotated_pose_views", "annotation_box", "camera_frame_mano",
           "evaluate_pose_predictor", "evaluate_pose_regressor", "finetune_pose_regressor", "generic_pose_views",
           "load_regressor", "load_shipped_regressor", "mano_forward", "pose_errors",
           "predictor_from", "pretrain_pose_regressor", "procrustes_align", "run_pose_prediction", "save_regressor"]
