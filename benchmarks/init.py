"""Init stage benchmark on held-out simulated sequences.

    .venv/bin/python benchmarks/init.py [--session DIR] [--store DIR] [--backend builtin|mediapipe]

Simulates (or reuses, `--session`) a session whose participants, pad texture
instances and rig are not those of the built-in models' training views
(SimConfig seed 11: 2 participants, right and left hand, press_fingers_high,
16 frames each, the demo's 640 x 360 colour), runs ingest, a sync stand-in
built from the ground-truth timeline, and the init stage, then compares with
the simulator's ground truth:

- mask IoU per (frame, static view) where the view sees the hand;
- triangulated root (wrist) error, mm;
- initial 3D fingertip error (the 5 tips of the init pose vs ground truth), mm,
  and all 21 keypoints;
- hand box IoU of the rig keying vs the ground-truth mask box;
- inference time per crop of each model (median over repeats, onnxruntime,
  1 thread) and the stage's seconds per timeline frame.

Prints a table; the last line is one JSON object (units in the key names).
`--sequences a,b` runs a subset, `--set FIELD=JSON` overrides InitConfig
fields (e.g. `--set depth_refine=false --set mask_depth_support=false` is
the stage before the depth refinement).

Measured 2026-12-14 (built-in models, 2-core CPU, 4 sequences x 16 frames,
394 view-frames; each run alone on the machine unless noted):

    .venv/bin/python benchmarks/init.py --store A --set mask_refine='"none"' \
        --set depth_neutral_start=false --set depth_all_views=false      # before
    .venv/bin/python benchmarks/init.py --store B                        # after (defaults)

    metric                                   before     after    target
    mask IoU, median                          0.930     0.955    >= 0.95
    mask IoU, 10th percentile                 0.836     0.918
    root (wrist) error, mm median              3.7       4.2     < 10
    initial fingertip error, mm median        27.2      11.3     <= 15
    initial keypoint error (21), mm median     8.7       5.2
    stage, s per timeline frame               1.46*     3.65
    (*: that run shared the machine with a demo run)

What each change did (same session, same models):

- `mask_refine` (GrabCut seeded by the mask and the depth support): mask IoU
  0.930 -> 0.955; the light-wood sequences 0.90 -> 0.943 / 0.958, the green
  ones 0.967 -> 0.956 / 0.959 (GrabCut's boundary is a pixel coarser there).
  Fingertips 27.2 -> 25.8 mm, stage 1.50 s per frame.
- `depth_neutral_start` on top: fingertips 25.8 -> 17.8 mm (the regressor's
  articulations put fingers on their neighbours' depth).
- `depth_all_views` on top (depth and silhouettes of every view with a kept
  mask, ~6 instead of the triangulation's 3): 17.8 -> 11.3 mm (without the
  neutral start: 16.4 mm at 2.40 s per frame).
- Not kept: `depth_articulated_starts=2` with the neutral start, 20.8 mm;
  `depth_articulated_rounds=6`, 16.9 mm (both before `depth_all_views`): the
  fit's cost does not rank the starts by their fingertip error well enough
  for more starts to pay.

Per sequence (after): IoU 0.958 / 0.943 / 0.959 / 0.956, fingertips 18.7 /
11.9 / 12.8 / 7.8 mm. The regressor's own keypoints stay poor (triangulated
keypoint error 38 mm): the depth and the masks carry the fingertips.

Measured 2026-12-15, two runs side by side on the 2 cores (so s per frame
is inflated for both), for the GrabCut erosion 3 -> 2 px and the depth
fit's self-intersection term (`--set depth_intersection_weight=0` vs the
defaults):

    metric                                   erosion 2   + L_insec (default)
    mask IoU, median / 10th percentile       0.954 / 0.919   0.954 / 0.919
    root (wrist) error, mm median              3.9           4.5
    initial fingertip error, mm median        12.2          13.3
    initial keypoint error (21), mm median     5.4           8.4
    stage, s per timeline frame (contended)   11.6          14.5

On these press-fingers sequences the intersection term costs init 1 mm of
fingertips and 3 mm of keypoints. It is on by default for what follows it:
on the demo's palm press, where the depth fit put fingers through each other
(L_insec ~400 mm^2 in 20 of 48 frames), the pose stage then ends at 2.6 mm
MPJPE and L_M 0.078 instead of 12.1 mm and 0.172; on the index press, pose
L_M 0.0578 -> 0.0548 and fingertips 5.5 -> 5.3 mm.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "init"))

TIPS = [4, 8, 12, 16, 20]


def heldout_session(path: Path) -> Path:
    from egopressure.synth.config import SimConfig
    from egopressure.synth.session import simulate_session

    if (path / "COMPLETE").is_file():
        return path
    cfg = SimConfig(seed=11, session_id="init-heldout", participants=2, hands=("right", "left"), calibration=False,
                    gestures=("press_fingers_high",), frames_per_sequence=16, repetitions=1, marker_on_ms=150.0,
                    textures=("light_wood", "green"), workers=2)
    return simulate_session(path, cfg)


def model_timings(cfg, repeats: int = 20) -> dict[str, float]:
    """Median ms per crop of each model file of `cfg` (1 onnxruntime thread)."""
    from egopressure.init.config import resolved_models
    from egopressure.init.sam import ort_session

    out = {}
    rng = np.random.default_rng(0)
    files = resolved_models(cfg)
    embed = None
    for role in ("segmenter_encoder", "segmenter_decoder", "regressor", "landmarks"):
        if role not in files or not files[role].is_file():
            continue
        sess = ort_session(files[role], 1)
        feeds = {}
        for i in sess.get_inputs():
            shape = [d if isinstance(d, int) else 1 for d in i.shape]
            feeds[i.name] = rng.normal(size=shape).astype(np.float32)
        if role == "segmenter_decoder":
            feeds["image_embeddings"] = embed
            feeds["point_coords"] = np.array([[[60.0, 60.0], [10.0, 10.0], [110.0, 110.0]]], np.float32)
            feeds["point_labels"] = np.array([[1.0, 2.0, 3.0]], np.float32)
            feeds["orig_im_size"] = np.array([160.0, 160.0], np.float32)
        ts = []
        for _ in range(repeats + 2):
            t = time.perf_counter()
            o = sess.run(None, feeds)
            ts.append(time.perf_counter() - t)
        if role == "segmenter_encoder":
            embed = o[0]
        out[f"{role}_ms_per_crop"] = 1000 * float(np.median(ts[2:]))
    return out


def evaluate(session: Path, store_root: Path, cfg, sequences: list[str] | None = None) -> dict:
    from egopressure.io.raw import read_raw_session
    from egopressure.rig.camera import STATIC_TOKENS
    from egopressure.stages.init import run_init
    from egopressure.synth.groundtruth import load_groundtruth
    from sim_helpers import gt_masks, ingest_and_sync

    raw = read_raw_session(session)
    ious, box_ious, root_err, tip_err, kp_err, tri_kp_err, s_frame, flagged, views_used = [], [], [], [], [], [], [], 0, []
    per_seq = {}
    for seq in raw.sequences:
        if sequences and seq not in sequences:
            continue
        store, ing, sync = ingest_and_sync(session, seq, store_root)
        t0 = time.perf_counter()
        res = run_init(store, ing, sync, cfg)
        s_frame.append(res.metrics.get("s_per_frame", np.nan))
        gt = load_groundtruth(session, seq)
        with h5py.File(res.ref.path, "r") as f:
            T = f["root"].shape[0]
            masks = f["masks"]
            boxes = f["boxes"][()]
            root = f["root"][()]
            kp_init = f["init_keypoints"][()]
            kp_tri = f["keypoints"][()]
            flagged += int((f["flags"][()] & 1).sum())
            views_used += f["views_used"][()].sum(1).tolist()
            seq_iou = []
            for v, tok in enumerate(STATIC_TOKENS):
                gms = gt_masks(gt, tok, T)
                for t in range(T):
                    g = gms[t]
                    if g is None or g.sum() < 20:
                        continue
                    m = masks[t, v] > 0
                    iou = float((m & g).sum() / max((m | g).sum(), 1))
                    ious.append(iou)
                    seq_iou.append(iou)
                    ys, xs = np.nonzero(g)
                    gb = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
                    b = boxes[t, v]
                    if np.all(np.isfinite(b)):
                        lo, hi = np.maximum(b[:2], gb[:2]), np.minimum(b[2:], gb[2:])
                        inter = np.prod(np.clip(hi - lo, 0, None))
                        box_ious.append(inter / (np.prod(b[2:] - b[:2]) + np.prod(gb[2:] - gb[:2]) - inter))
                    else:
                        box_ious.append(0.0)
        kp_gt = gt.mesh["keypoints"][:T].astype(np.float64)
        ok = np.all(np.isfinite(root), 1)
        root_err += (1000 * np.linalg.norm(root[ok] - kp_gt[ok, 0], axis=-1)).tolist()
        ok2 = np.all(np.isfinite(kp_init), (1, 2))
        tip_err += (1000 * np.linalg.norm(kp_init[ok2][:, TIPS] - kp_gt[ok2][:, TIPS], axis=-1)).ravel().tolist()
        kp_err += (1000 * np.linalg.norm(kp_init[ok2] - kp_gt[ok2], axis=-1)).ravel().tolist()
        fin = np.all(np.isfinite(kp_tri), -1)
        tri_kp_err += (1000 * np.linalg.norm(kp_tri[fin] - kp_gt[fin], axis=-1)).tolist()
        seq_tips = 1000 * np.linalg.norm(kp_init[ok2][:, TIPS] - kp_gt[ok2][:, TIPS], axis=-1)
        per_seq[seq] = {"mask_iou_median": float(np.median(seq_iou)) if seq_iou else float("nan"),
                        "fingertip_err_mm_median": float(np.median(seq_tips)) if seq_tips.size else float("nan"),
                        "root_err_mm_median": float(np.median(1000 * np.linalg.norm(root[ok] - kp_gt[ok, 0], axis=-1)))
                        if ok.any() else float("nan"),
                        "s": time.perf_counter() - t0}
    med = lambda x: float(np.median(x)) if len(x) else float("nan")
    return {
        "mask_iou_median": med(ious), "mask_iou_p10": float(np.percentile(ious, 10)) if ious else float("nan"),
        "box_iou_median": med(box_ious), "root_err_mm_median": med(root_err),
        "fingertip_err_mm_median": med(tip_err), "keypoint_err_mm_median": med(kp_err),
        "triangulated_keypoint_err_mm_median": med(tri_kp_err),
        "stage_s_per_frame_median": med(s_frame), "flagged_frames": flagged,
        "views_used_median": med(views_used), "n_mask_views": len(ious), "per_sequence": per_seq,
    }


def main() -> None:
    from egopressure.init.config import InitConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=Path("bench-workspace/init/session"))
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--backend", default="builtin", choices=["builtin", "mediapipe"])
    ap.add_argument("--no-refine", action="store_true", help="single-view pose (no keypoint refinement)")
    ap.add_argument("--sequences", default="", help="comma-separated subset of the sequences (default: all 4)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="InitConfig override, e.g. --set depth_refine=false (repeatable)")
    args = ap.parse_args()
    session = heldout_session(args.session)
    over = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
    cfg = InitConfig(backend=args.backend, keypoint_refine=not args.no_refine, **over)
    store = args.store or args.session.parent / f"store-{args.backend}{'-norefine' if args.no_refine else ''}"
    r = evaluate(session, store, cfg, [s for s in args.sequences.split(",") if s])
    r.update(model_timings(cfg))
    rows = [
        ("mask IoU, median (target >= 0.95)", r["mask_iou_median"]),
        ("mask IoU, 10th percentile", r["mask_iou_p10"]),
        ("rig keying box IoU, median", r["box_iou_median"]),
        ("triangulated root error, mm median (target < 10)", r["root_err_mm_median"]),
        ("initial fingertip error, mm median (target <= 15)", r["fingertip_err_mm_median"]),
        ("initial keypoint error (21), mm median", r["keypoint_err_mm_median"]),
        ("triangulated keypoint error, mm median", r["triangulated_keypoint_err_mm_median"]),
        ("stage, s per timeline frame (7 views)", r["stage_s_per_frame_median"]),
        ("views used per frame, median", r["views_used_median"]),
        ("frames flagged (< 2 views)", r["flagged_frames"]),
    ] + [(f"{k.replace('_ms_per_crop', '')}, ms per crop (target < 20)", v) for k, v in r.items()
         if k.endswith("_ms_per_crop")]
    print(f"init benchmark: backend {args.backend}, {r['n_mask_views']} view-frames, session {session}")
    for name, val in rows:
        print(f"  {name:<55s} {val:10.3f}")
    for seq, d in r["per_sequence"].items():
        print(f"  {seq:<40s} IoU {d['mask_iou_median']:.3f}  root {d['root_err_mm_median']:.1f} mm  "
              f"fingertips {d['fingertip_err_mm_median']:.1f} mm")
    out = {k: v for k, v in r.items() if k != "per_sequence"}
    out["backend"] = args.backend
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
