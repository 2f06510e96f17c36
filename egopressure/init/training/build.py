"""`build_models`: reproduce the built-in init models from a seed.

Steps: render the training views with the rig simulator
(`egopressure.init.training.synthdata`), crop them exactly as the init stage crops
recorded frames (`egopressure.init.crops`) with augmentation (box shift and
scale, colour jitter, noise), train `egopressure.init.training.nets.InitNet` (PyTorch,
CPU, fixed number of steps), export the segmenter encoder / decoder and the
pose regressor to ONNX (opset 17), check the ONNX outputs against the PyTorch
model, and write `manifest.json` (seed, training data spec, training
settings, validation metrics, sha256 and size of every file).

The models the demo uses are versioned in the repository under `models/`
(`BUILTIN_MODEL_DIR`); `egopressure models build` calls `build_models(out_dir,
seed)` to reproduce them (the views are cached under `cache_dir`, so an
interrupted build resumes).

The committed models are `build_models(seed=0)` with the defaults below
(2148 views, 900 steps of batch 12, width 0.5: ~42 min of training on the
shared 2-core development machine). Their validation metrics are in the
manifest; on held-out simulated sequences (benchmarks/init.py) the masks are
close to the stage's target but the keypoint head is undertrained (root and
fingertip errors of several cm): a longer build (more views and steps) is
the lever, the interfaces and the stage do not change.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from egopressure.assets import sha256_file
from egopressure.configbase import ConfigBase
from egopressure.hand.model import mirror_axis_angle
from egopressure.init.crops import CropWindow, imagenet_tensor, resize_crop
from egopressure.init.hamer import camera_to_crop
from egopressure.init.sam import apply_coords
from egopressure.init.training.nets import CROP, LOG_S_MEAN, InitNet, export_onnx
from egopressure.init.training.synthdata import TrainingSpec, TrainingView, generate_training_views
from egopressure.progress import NULL_PROGRESS, Progress

BUILTIN_MODEL_DIR = Path(__file__).resolve().parents[2] / "models"
"""The shipped models (package data; `models/` at the repository root links here)."""
"""Where the versioned built-in ONNX files and their manifest live."""
MODEL_FILES = ("segmenter_encoder.onnx", "segmenter_decoder.onnx", "pose_regressor.onnx")


class TrainSettings(ConfigBase):
    """How the built-in models are trained (recorded in the manifest)."""

    steps: int = 900
    """Optimizer steps."""
    batch: int = 12
    lr: float = 2e-3
    width: float = 0.5
    """Channel width multiplier of InitNet."""
    crop_scale: float = 1.3
    """Crop side / box side (the stage's InitConfig.crop_scale)."""
    val_fraction: float = 0.05
    threads: int = 1
    """torch threads (1 is fastest on a shared 2-core machine)."""


def _augment_box(box: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The box a detector or the rig keying would give: shifted and rescaled."""
    c = (box[:2] + box[2:]) / 2
    wh = (box[2:] - box[:2]) * rng.uniform(0.9, 1.2, 2)
    c = c + rng.uniform(-0.07, 0.07, 2) * max(box[2] - box[0], box[3] - box[1])
    return np.concatenate([c - wh / 2, c + wh / 2])


def _colour_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = x * rng.uniform(0.9, 1.1, 3).astype(np.float32) * np.float32(rng.uniform(0.75, 1.25))
    m = x.mean()
    x = (x - m) * np.float32(rng.uniform(0.8, 1.2)) + m
    x = np.clip(x, 0, 1) ** np.float32(rng.uniform(0.85, 1.15))
    x = x + rng.normal(0, rng.uniform(0, 0.015), x.shape).astype(np.float32)
    return np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)


def training_sample(view: TrainingView, rng: np.random.Generator, crop_scale: float, augment: bool = True) -> dict:
    """One network input and its targets from a rendered view (crop as the stage does)."""
    box = _augment_box(view.box.astype(np.float64), rng) if augment else view.box.astype(np.float64)
    win = CropWindow.around_box(box, crop_scale)
    flip = view.side == "left"
    img = view.image if not augment else _colour_jitter(view.image, rng)
    crop = win.extract(img)
    if augment and rng.random() < 0.5:
        x = resize_crop(resize_crop(crop, 2 * CROP, flip), CROP)  # the regressor's 256 -> pooled path
    else:
        x = resize_crop(crop, CROP, flip)
    mask = cv2.resize(win.extract(view.mask.astype(np.float32)), (CROP, CROP), interpolation=cv2.INTER_AREA)
    if flip:
        mask = mask[:, ::-1]
    kp = win.to_norm(view.keypoints_2d)
    go, hp, tr = view.global_orient.astype(np.float64), view.hand_pose.astype(np.float64), view.transl
    cam = camera_to_crop(tr, win, view.fx, view.fy, view.cx, view.cy)
    root_uv = view.keypoints_2d[0].astype(np.float64)
    bw = win.side
    if flip:
        kp[:, 0] = -kp[:, 0]
        go, hp = mirror_axis_angle(go), mirror_axis_angle(hp)
        cam[1] = -cam[1]
        mirror = lambda uv: np.stack([2 * win.center[0] - uv[..., 0], uv[..., 1]], -1)
        box = np.array([2 * win.center[0] - box[2], box[1], 2 * win.center[0] - box[0], box[3]])
        root_uv = mirror(root_uv)
    # Prompts in the crop frame, SAM-style (apply_coords to the CROP-long-side frame).
    o = np.array([win.x0, win.y0], np.float64)
    pts, labels = [], []
    if not augment or rng.random() > 0.2:
        p = root_uv + (rng.uniform(-0.03, 0.03, 2) * bw if augment else 0)
        pts.append(p - o)
        labels.append(1.0)
    if not augment or rng.random() > 0.1:
        pts += [box[:2] - o, box[2:] - o]
        labels += [2.0, 3.0]
    else:
        pts.append(np.zeros(2))
        labels.append(-1.0)
    while len(pts) < 3:
        pts.append(np.zeros(2))
        labels.append(-1.0)
    coords = apply_coords(np.stack(pts), (bw, bw), CROP)
    rot = Rotation.from_rotvec(np.concatenate([go[None], hp.reshape(15, 3)])).as_matrix()
    return {
        "x": imagenet_tensor(x)[0], "coords": coords.astype(np.float32), "labels": np.array(labels, np.float32),
        "mask": np.ascontiguousarray(mask, dtype=np.float32)[None], "kp": kp.astype(np.float32),
        "rot": rot.astype(np.float32), "betas": view.betas.astype(np.float32),
        "cam": np.array([np.log(max(cam[0], 1e-6)) - LOG_S_MEAN, cam[1], cam[2]], np.float32),
    }


def training_batch(views, idx, rng, crop_scale, augment=True) -> dict[str, torch.Tensor]:
    """The training samples of `views[i]` for i in `idx`, stacked into tensors."""
    items = [training_sample(views[i], rng, crop_scale, augment) for i in idx]
    return {k: torch.as_tensor(np.stack([it[k] for it in items])) for k in items[0]}


def init_losses(out: dict, b: dict) -> dict[str, torch.Tensor]:
    """Per-term training losses (mask BCE + dice, IoU head, keypoints, rotations, betas, camera)."""
    logit = out["mask_logits"]
    bce = F.binary_cross_entropy_with_logits(logit, b["mask"])
    p = torch.sigmoid(logit)
    dice = 1 - (2 * (p * b["mask"]).sum((1, 2, 3)) + 1) / (p.sum((1, 2, 3)) + b["mask"].sum((1, 2, 3)) + 1)
    with torch.no_grad():
        pm, gm = logit > 0, b["mask"] > 0.5
        iou_true = (pm & gm).sum((1, 2, 3)).float() / ((pm | gm).sum((1, 2, 3)).float() + 1)
    rot = torch.cat([out["global_orient"], out["hand_pose"]], 1)
    cam = torch.cat([torch.log(out["pred_cam"][:, :1]) - LOG_S_MEAN, out["pred_cam"][:, 1:]], 1)
    return {
        "mask_bce": bce, "mask_dice": dice.mean(), "iou": F.mse_loss(out["iou"][:, 0], iou_true),
        "keypoints": (out["pred_keypoints_2d"] - b["kp"]).abs().mean() * 10,
        "global_orient": ((rot[:, 0] - b["rot"][:, 0]) ** 2).sum((1, 2)).mean(),
        "hand_pose": ((rot[:, 1:] - b["rot"][:, 1:]) ** 2).sum((2, 3)).mean(),
        "betas": ((out["betas"] - b["betas"]) ** 2).mean() * 0.1,
        "cam": (cam - b["cam"]).abs().mean(),
    }


def training_step(net: InitNet, opt, sched, b: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One optimizer step of `net` on batch `b`; returns the total loss and its `init_losses` terms."""
    out = net(b["x"], b["coords"], b["labels"])
    losses = init_losses(out, b)
    loss = sum(losses.values())
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    return loss, losses


def train_init_net(views: list[TrainingView], settings: TrainSettings, seed: int,
                   progress: Progress = NULL_PROGRESS) -> tuple[InitNet, dict[str, float]]:
    """Train InitNet on `views` (the last `val_fraction` held out); returns the
    net (eval mode) and validation metrics."""
    torch.manual_seed(seed)
    torch.set_num_threads(settings.threads)
    rng = np.random.default_rng([seed, 0x7A1])
    n_val = max(8, int(len(views) * settings.val_fraction))
    train, val = views[:-n_val], views[-n_val:]
    net = InitNet(settings.width)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=settings.lr, total_steps=settings.steps, pct_start=0.1)
    net.train()
    t0 = time.perf_counter()
    for step in range(settings.steps):
        b = training_batch(train, rng.integers(0, len(train), settings.batch), rng, settings.crop_scale)
        loss, losses = training_step(net, opt, sched, b)
        if step % 25 == 0 or step == settings.steps - 1:
            progress.metric("train/loss", float(loss.detach()), step)
            progress.message(f"init models: step {step}/{settings.steps} loss {float(loss.detach()):.4f} "
                             f"({time.perf_counter() - t0:.0f} s) " +
                             " ".join(f"{k}={float(v):.3f}" for k, v in losses.items()))
        progress.advance("train steps", step + 1, settings.steps)
    net.eval()
    return net, evaluate_views(net, val, settings.crop_scale, seed)


@torch.no_grad()
def evaluate_views(net: InitNet, views: list[TrainingView], crop_scale: float, seed: int) -> dict[str, float]:
    """Validation metrics on un-augmented crops: mask IoU at the crop resolution,
    keypoint error in crop pixels (of CROP) and rotation error (degrees)."""
    rng = np.random.default_rng([seed, 0xE7A])
    ious, kp_err, rot_err = [], [], []
    for a in range(0, len(views), 32):
        b = training_batch(views, range(a, min(a + 32, len(views))), rng, crop_scale, augment=False)
        out = net(b["x"], b["coords"], b["labels"])
        pm, gm = out["mask_logits"] > 0, b["mask"] > 0.5
        ious += ((pm & gm).sum((1, 2, 3)).float() / (pm | gm).sum((1, 2, 3)).clamp(min=1).float()).tolist()
        kp_err += ((out["pred_keypoints_2d"] - b["kp"]).norm(dim=-1).mean(1) * CROP).tolist()
        R = out["global_orient"][:, 0]
        G = b["rot"][:, 0]
        cos = ((R.transpose(1, 2) @ G).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
        rot_err += torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).tolist()
    return {"val_mask_iou_median": float(np.median(ious)), "val_keypoint_err_crop_px_median": float(np.median(kp_err)),
            "val_global_orient_err_deg_median": float(np.median(rot_err)), "val_views": float(len(views))}


def onnx_parity(net: InitNet, paths: dict[str, str], views: list[TrainingView], crop_scale: float,
                seed: int = 0) -> dict[str, float]:
    """Max |ONNX - PyTorch| over the outputs of each exported model on real crops."""
    import onnxruntime as ort

    from egopressure.init.sam import SAM_PIXEL_MEAN, SAM_PIXEL_STD
    from egopressure.init.training.nets import PoseRegressor, SegmenterDecoder, SegmenterEncoder

    rng = np.random.default_rng([seed, 0x0AA])
    sess = {k: ort.InferenceSession(p, providers=["CPUExecutionProvider"]) for k, p in paths.items()}
    diffs = {k: 0.0 for k in paths}
    enc, dec, reg = SegmenterEncoder(net).eval(), SegmenterDecoder(net).eval(), PoseRegressor(net).eval()
    with torch.no_grad():
        for v in views[:4]:
            s = training_sample(v, rng, crop_scale, augment=False)
            rgb = ((s["x"].transpose(1, 2, 0) * np.array([0.229, 0.224, 0.225]) + np.array([0.485, 0.456, 0.406]))
                   * 255.0)
            xs = ((rgb - SAM_PIXEL_MEAN) / SAM_PIXEL_STD).astype(np.float32).transpose(2, 0, 1)[None]
            emb_o = sess["segmenter_encoder"].run(None, {"image": xs})[0]
            emb_t = enc(torch.as_tensor(xs)).numpy()
            diffs["segmenter_encoder"] = max(diffs["segmenter_encoder"], float(np.abs(emb_o - emb_t).max()))
            m = emb_t.shape[-1]
            feeds = {"image_embeddings": emb_t, "point_coords": s["coords"][None], "point_labels": s["labels"][None],
                     "mask_input": np.zeros((1, 1, m, m), np.float32), "has_mask_input": np.zeros(1, np.float32),
                     "orig_im_size": np.array([157.0, 157.0], np.float32)}
            o = sess["segmenter_decoder"].run(None, feeds)
            t = dec(*[torch.as_tensor(feeds[k]) for k in feeds])
            diffs["segmenter_decoder"] = max(diffs["segmenter_decoder"],
                                             max(float(np.abs(a - b.numpy()).max()) for a, b in zip(o, t)))
            x256 = np.repeat(np.repeat(s["x"][None], 2, axis=2), 2, axis=3).astype(np.float32)
            o = sess["pose_regressor"].run(None, {"image": x256})
            t = reg(torch.as_tensor(x256))
            diffs["pose_regressor"] = max(diffs["pose_regressor"],
                                          max(float(np.abs(a - b.numpy()).max()) for a, b in zip(o, t)))
    return {f"onnx_parity_max_abs_{k}": v for k, v in diffs.items()}


def write_manifest(out_dir: Path, info: dict) -> Path:
    """`manifest.json` with the files' sha256 and sizes added."""
    files = {}
    for name in MODEL_FILES:
        p = out_dir / name
        files[name] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    info = {**info, "files": files}
    path = out_dir / "manifest.json"
    path.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return path


def build_models(out_dir: str | Path = BUILTIN_MODEL_DIR, seed: int = 0, spec: TrainingSpec | None = None,
                 settings: TrainSettings | None = None, cache_dir: str | Path | None = None, workers: int = 2,
                 progress: Progress = NULL_PROGRESS) -> Path:
    """Render, train, export and check the built-in init models; returns the
    manifest's path. `seed` seeds the training views and the training
    (`spec.seed` is set to it)."""
    spec = (spec or TrainingSpec()).model_copy(update={"seed": int(seed)})
    settings = settings or TrainSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    progress.message(f"init models: rendering {spec.n_views} training views")
    views = generate_training_views(spec, workers=workers, progress=progress, cache_dir=cache_dir)
    t_render = time.perf_counter() - t0
    net, metrics = train_init_net(views, settings, seed, progress)
    t_train = time.perf_counter() - t0 - t_render
    if cache_dir is not None:
        torch.save(net.state_dict(), Path(cache_dir) / f"init_net-seed{seed}.pt")
    paths = export_onnx(net, out)
    n_val = max(8, int(len(views) * settings.val_fraction))
    metrics.update(onnx_parity(net, paths, views[-n_val:], settings.crop_scale, seed))
    info = {
        "built_by": "egopressure.init.training.build.build_models", "seed": int(seed),
        "training_data": spec.model_dump(mode="json"), "training": settings.model_dump(mode="json"),
        "metrics": metrics, "render_s": round(t_render, 1), "train_s": round(t_train, 1),
        "torch": torch.__version__, "opset": 17,
        "interfaces": {
            "segmenter_encoder.onnx": f"image (1, 3, {CROP}, {CROP}) SAM-normalised RGB -> image_embeddings",
            "segmenter_decoder.onnx": "SAM decoder: image_embeddings, point_coords, point_labels, mask_input, "
                                      "has_mask_input, orig_im_size -> masks, iou_predictions, low_res_masks",
            "pose_regressor.onnx": "image (1, 3, 256, 256) ImageNet-normalised RGB (right hand) -> global_orient "
                                   "(1,1,3,3), hand_pose (1,15,3,3), betas (1,10), pred_cam (1,3) [s, tx, ty], "
                                   "pred_keypoints_2d (1,21,2) normalised crop coordinates",
        },
    }
    return write_manifest(out, info)


__all__ = ["BUILTIN_MODEL_DIR", "MODEL_FILES", "TrainSettings", "build_models", "init_losses", "onnx_parity",
           "train_init_net", "training_batch", "training_sample", "training_step", "write_manifest"]
