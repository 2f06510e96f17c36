"""The paper's pressure benchmarks on a simulated dataset, from real training runs.

    .venv/bin/python benchmarks/pressure_tables.py                 # default CPU scale
    .venv/bin/python benchmarks/pressure_tables.py --steps 600 --participants 6 --crop 96   # larger
    .venv/bin/python benchmarks/pressure_tables.py --workspace WS  # any workspace with shape stages
                                                                   # (pipeline annotations, an imported release)

1. Data: `egopressure.synth` simulates P participants x both hands x G gestures
   (cached under --work); ingest, sync and head tracking run as in the
   pipeline; the `shape` stage (the annotation) comes from the simulator's
   ground truth (`egopressure.synth.gt_store`, labelled as such) until the
   pipeline's own annotation exists (then pass --workspace).
2. Predicted poses: a HaMeR-style regressor (`egopressure.init.training.nets.InitNet`)
   pretrained on the init's generic simulated views (`egopressure.learn.pose`;
   or --pose-regressor FILE: a HaMeR-format ONNX or a saved regressor) predicts
   MANO in every (frame, camera): the "pred pose" 2.5D channel and V_hand.
3. Table "Pressure inference using different input modalities": PressureVisionNet
   with RGB, RGB + predicted 2.5D keypoints, RGB + ground-truth 2.5D keypoints;
   trained and evaluated on the ego camera; trained on 2, 3, 4, 5 and evaluated
   on 2, 3, 4, 5 and on the novel views 1, 6, 7.
4. Table "PressureFormer" (all cameras): PressureVisionNet, the same with the
   predicted pose, PressureFormer (L_PF = 0.2 L_c + 0.05 L_p, L_p through the
   differentiable renderer), PressureFormer w/o L_c; image metrics and UV
   metrics (image models' pressure baked onto the UV map through the predicted
   mesh).

Models use the CPU presets (`egopressure.learn.experiment.CPU_PRESETS`),
hand-centred crops of --crop pixels, cross-entropy with the force classes
above "no pressure" weighted by --contact-weight (10; contact is ~0.5 % of a
64-pixel crop, and with the paper's plain cross-entropy, 1, every model of
these short runs predicts no contact at all: measured, 100 and 600 steps),
Adam lr 1e-3 (the paper's schedule drops to
1e-4 at 100k steps, far beyond these runs), batch 8, participant split
15/6 of 21 scaled to the participants simulated. Metrics: contact IoU,
volumetric IoU and temporal accuracy in %, MAE in kPa (the paper's Table 1
prints MAE in Pa). The last line is one JSON object of every figure.

Measured 2026-12-14 (CPU, 1 thread, shared 2-core machine; 36 min):

    .venv/bin/python benchmarks/pressure_tables.py --participants 6 --frames 24 \
        --pose-views 400 --pose-steps 300 --steps 500 --eval-samples 200

24 sequences (simulator ground truth), train p_001-p_003, val p_004, test
p_005/p_006; 500 steps of batch 8, 64-px crops, contact class weight 10.

    Train  Eval     Modality          Cont. IoU  Vol. IoU  MAE kPa  Temp. Acc.
    Ego    Ego      RGB                   19.65     10.30    0.089       51.79
    Ego    Ego      RGB & pred pose       23.51     10.41    0.099       64.29
    Ego    Ego      RGB & GT pose         27.76     13.23    0.081       66.07
    Exo    2,3,4,5  RGB                   23.51     11.29    0.034       55.00
    Exo    1,6,7    RGB                    0.00      0.00    0.041       43.00
    Exo    2,3,4,5  RGB & pred pose       17.21      9.89    0.035       54.00
    Exo    1,6,7    RGB & pred pose        0.00      0.00    0.041       42.50
    Exo    2,3,4,5  RGB & GT pose         19.78     11.32    0.034       53.50
    Exo    1,6,7    RGB & GT pose          1.94      0.69    0.042       44.00

    all cameras               Im. Cont.  Im. Vol.  Im. MAE  UV Cont.  UV Vol.  Temp.
    PressureVisionNet             23.32     13.63    0.055      0.31     0.08  50.00
    PVN (w. pred pose)            22.22     13.12    0.051      0.55     0.10  50.00
    PressureFormer                 0.11      0.15    0.113     31.29    22.64  57.00
    PressureFormer w/o L_c         0.00      0.00    0.037      0.00     0.00  45.00

What it shows. On the ego camera, the 2.5D pose channel helps as in the
paper: contact IoU 19.7 (RGB) -> 23.5 (predicted pose) -> 27.8 (GT pose),
temporal accuracy 52 -> 64 -> 66. On the exo cameras the pose channel does
not help at this scale (23.5 / 17.2 / 19.8). Novel views (1, 6, 7) fail
completely (<= 2 %): four training views and 500 steps do not generalise,
a harsher drop than the paper's. In UV space PressureFormer is far ahead of
the image models baked onto the hand (31.3 % against <= 0.6 % contact IoU),
the paper's point. But its pressure rendered back to the image is near
zero, and so are the image models' UV figures. Both go through the
*predicted* mesh: the regressor here (300 pretraining steps, 15-49 mm
MPJPE, see `benchmarks/pose_finetune.py`) places it centimetres off, so the
transfer between image and UV misses the contact. Without L_c,
PressureFormer learns nothing in 500 steps: L_p alone, through the
renderer, is too weak a signal here. The paper's models train ~100k steps
on real data with HaMeR meshes; these numbers show the pipeline end to end,
not the paper's absolute figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "egopressure-pressure-tables"),
                    help="cache folder (simulation, pose regressor, training runs)")
    ap.add_argument("--workspace", default=None, help="use this workspace's annotated sequences instead of simulating")
    ap.add_argument("--participants", type=int, default=6,
                    help="simulated participants (pad overlays cycle over 4: with 6, the 2 test participants' "
                         "overlays are among the training ones)")
    ap.add_argument("--gestures", default="index_press_high,press_palm_low")
    ap.add_argument("--frames", type=int, default=32, help="trigger pulses per simulated sequence")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--crop", type=int, default=64, help="crop side, pixels (multiple of 16)")
    ap.add_argument("--steps", type=int, default=150, help="optimizer steps per model")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--contact-weight", type=float, default=10.0,
                    help="cross-entropy weight of the force classes above 'no pressure' (1 = the paper's plain CE)")
    ap.add_argument("--eval-samples", type=int, default=400, help="test samples per evaluation (evenly spaced)")
    ap.add_argument("--pose-regressor", default=None, help="HaMeR-format ONNX or saved regressor (else pretrain one)")
    ap.add_argument("--pose-views", type=int, default=1200, help="generic views to pretrain the regressor on")
    ap.add_argument("--pose-steps", type=int, default=600, help="pretraining steps of the regressor")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    ap.add_argument("--skip", default="", help="comma list of tables to skip: modalities, pressureformer")
    return ap.parse_args()


def main() -> None:
    args = _parse()
    import torch

    torch.set_num_threads(args.threads)
    from egopressure.synth.gt_store import benchmark_workspace
    from egopressure.learn.datasets import DatasetConfig, SplitConfig, annotated_sequences, build_datasets
    from egopressure.learn.experiment import EvalConfig, ExperimentConfig, ModelSpec, evaluate_experiment, \
        load_experiment_checkpoint, run_training
    from egopressure.learn.models.keypoint_map import KeypointDepthMapConfig
    from egopressure.learn.pose import RegressorSettings, predictor_from, \
        pretrain_pose_regressor, run_pose_prediction
    from egopressure.learn.train import TrainConfig
    from egopressure.progress import Progress

    class Log(Progress):
        def message(self, text: str) -> None:
            print(f"  [{time.strftime('%H:%M:%S')}] {text}", flush=True)

    log = Log()
    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    timings = {}

    # 1. data
    t0 = time.perf_counter()
    ws = benchmark_workspace(work, args.workspace, args.participants, tuple(args.gestures.split(",")), args.frames,
                             args.seed, log)
    seqs = annotated_sequences(ws)
    timings["data_s"] = time.perf_counter() - t0
    print(f"data: {len(seqs)} annotated sequences in {ws.root} ({timings['data_s']:.0f} s)", flush=True)

    # 2. predicted poses
    t0 = time.perf_counter()
    if args.pose_regressor:
        predictor = predictor_from(args.pose_regressor)
        pose_src = str(args.pose_regressor)
    else:
        rs = RegressorSettings(pretrain_views=args.pose_views, pretrain_steps=args.pose_steps, seed=args.seed)
        path = pretrain_pose_regressor(work / "pose", rs, log)
        predictor = predictor_from(path)
        pose_src = f"InitNet pretrained on {args.pose_views} generic simulated views, {args.pose_steps} steps"
    for s in seqs:
        run_pose_prediction(s.shape.store, s.ingest, s.sync, s.tracking, s.shape, predictor)
    seqs = annotated_sequences(ws, need_predictions=True)
    timings["pose_prediction_s"] = time.perf_counter() - t0
    print(f"predicted poses: {pose_src} ({timings['pose_prediction_s']:.0f} s)", flush=True)

    train = TrainConfig(epochs=10_000, max_steps=args.steps, lr=1e-3, lr_after=1e-4, lr_drop_step=100_000,
                        checkpoint_every_steps=max(args.steps // 3, 1), device="cpu", seed=args.seed)
    kp_map = KeypointDepthMapConfig(radius_px=max(1.5, 2.0 * args.crop / 128))
    ev = EvalConfig(max_samples=args.eval_samples, val_max_samples=32)

    def experiment(name: str, cameras, eval_cameras, keypoints="none", mesh="predicted", uv=False, **loss):
        data = DatasetConfig(crop="hand", crop_size=args.crop, keypoints=keypoints, mesh=mesh, keypoint_map=kp_map)
        split = SplitConfig(train_cameras=tuple(cameras), eval_cameras=tuple(eval_cameras))
        return ExperimentConfig(model=ModelSpec.cpu(name), data=data, split=split, train=train,
                                eval=ev.model_copy(update={"uv_metrics": uv}), batch_size=args.batch,
                                loss={"w1": 0.2, "w2": 0.05, "contact_class_weight": args.contact_weight, **loss})

    results: dict[str, dict] = {}
    data_cache: dict[str, object] = {}

    def run(tag: str, cfg: ExperimentConfig) -> dict:
        from egopressure.learn.datasets import dataset_key

        key = cfg.key(dataset_key(seqs, cfg.data, cfg.split))
        t = time.perf_counter()
        dk = cfg.data.model_dump_json() + cfg.split.model_dump_json()
        if dk not in data_cache:
            data_cache[dk] = build_datasets(seqs, cfg.data, cfg.split)
        res = run_training(cfg, seqs, work / "runs" / key[:16], log, resume=True, data=data_cache[dk])
        m = dict(res.test_metrics)
        m["train_s"] = time.perf_counter() - t
        m["steps"] = res.fit.step
        m["train_samples"] = res.data["train_samples"]
        results[tag] = {"metrics": m, "checkpoint": str(res.checkpoint), "config": cfg, "data": res.data}
        print(f"  {tag}: " + ", ".join(f"{k}={v:.3f}" for k, v in m.items() if isinstance(v, float)), flush=True)
        return results[tag]

    skip = set(filter(None, args.skip.split(",")))
    rows1 = []
    if "modalities" not in skip:
        print("table: modalities", flush=True)
        for split_name, cams, evals in (("Ego", ("d",), [("Ego", ("d",))]),
                                        ("Exo (2,3,4,5)", ("2", "3", "4", "5"),
                                         [("Exo (2,3,4,5)", ("2", "3", "4", "5")), ("Exo (1,6,7)", ("1", "6", "7"))])):
            for modality, name, kp in (("RGB", "pressure_vision_net", "none"),
                                       ("RGB & pred pose", "pressure_vision_net_keypoints", "predicted"),
                                       ("RGB & GT pose", "pressure_vision_net_keypoints", "gt")):
                cfg = experiment(name, cams, evals[0][1], keypoints=kp)
                r = run(f"{split_name}|{modality}", cfg)
                rows1.append((split_name, evals[0][0], modality, r["metrics"]))
                for ev_name, ev_cams in evals[1:]:
                    cfg_novel = cfg.model_copy(update={"split": cfg.split.model_copy(update={"eval_cameras": ev_cams})})
                    model = load_experiment_checkpoint(r["checkpoint"], cfg_novel)
                    dk = cfg_novel.data.model_dump_json() + cfg_novel.split.model_dump_json()
                    if dk not in data_cache:
                        data_cache[dk] = build_datasets(seqs, cfg_novel.data, cfg_novel.split)
                    m = evaluate_experiment(model, cfg_novel, data_cache[dk].test)
                    rows1.append((split_name, ev_name, modality, m))
                    print(f"  {split_name}|{modality} on {ev_name}: contact_iou={m['contact_iou']:.3f}", flush=True)
    rows2 = []
    if "pressureformer" not in skip:
        print("table: pressureformer", flush=True)
        allc = ("d", "1", "2", "3", "4", "5", "6", "7")
        for label, name, kp, loss in (("PressureVisionNet", "pressure_vision_net", "none", {}),
                                      ("PressureVisionNet (w. pred pose)", "pressure_vision_net_keypoints",
                                       "predicted", {}),
                                      ("PressureFormer", "pressure_former", "none", {}),
                                      ("PressureFormer w/o L_c", "pressure_former", "none",
                                       {"use_coarse_uv_loss": False})):
            r = run(f"PF|{label}", experiment(name, allc, allc, keypoints=kp, mesh="predicted", uv=True, **loss))
            rows2.append((label, r["metrics"]))

    total = time.perf_counter() - t_start
    any_r = next(iter(results.values()))["data"] if results else {}
    print()
    print(f"Annotated sequences: {len(seqs)} ({', '.join(any_r.get('annotation_sources', []))}); participants: train "
          f"{any_r.get('train_participants')} val {any_r.get('val_participants')} test {any_r.get('test_participants')}")
    print(f"Models: CPU presets, {args.crop} px hand crops, {args.steps} steps of batch {args.batch}, contact "
          f"class weight {args.contact_weight:g}; predicted pose: "
          f"{pose_src}")
    pct = lambda v: "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.2f}"  # noqa
    if rows1:
        print()
        print("Table: Pressure inference using different input modalities (contact IoU, volumetric IoU, temporal "
              "accuracy in %; MAE in kPa)")
        print(f"{'Model':<36} {'Train':<15} {'Eval':<15} {'Modality':<17} {'Cont. IoU':>9} {'Vol. IoU':>9} "
              f"{'MAE kPa':>8} {'Temp. Acc.':>10}")
        model_name = {"RGB": "PressureVisionNet", "RGB & pred pose": "PressureVisionNet w. pred pose",
                      "RGB & GT pose": "PressureVisionNet w. GT pose"}
        for split_name, ev_name, modality, m in rows1:
            print(f"{model_name[modality]:<36} {split_name:<15} {ev_name:<15} {modality:<17} {pct(m['contact_iou']):>9} "
                  f"{pct(m['volumetric_iou']):>9} {m['mae_kpa']:>8.3f} {pct(m['temporal_accuracy']):>10}")
    if rows2:
        print()
        print("Table: PressureFormer vs image-projected baselines (all cameras; % and kPa)")
        print(f"{'Model':<34} {'Im. Cont. IoU':>13} {'Im. Vol. IoU':>12} {'Im. MAE kPa':>11} {'UV Cont. IoU':>12} "
              f"{'UV Vol. IoU':>11} {'Temp. Acc.':>10}")
        for label, m in rows2:
            print(f"{label:<34} {pct(m['contact_iou']):>13} {pct(m['volumetric_iou']):>12} {m['mae_kpa']:>11.3f} "
                  f"{pct(m.get('uv_contact_iou')):>12} {pct(m.get('uv_volumetric_iou')):>11} "
                  f"{pct(m['temporal_accuracy']):>10}")
    figures = {}

    def slug(s: str) -> str:
        return "".join(c if c.isalnum() else "_" for c in s.lower()).strip("_").replace("__", "_")

    for split_name, ev_name, modality, m in rows1:
        base = f"modalities_{slug(split_name)}_on_{slug(ev_name)}_{slug(modality)}"
        figures[f"{base}_contact_iou_pct"] = round(100 * m["contact_iou"], 3)
        figures[f"{base}_volumetric_iou_pct"] = round(100 * m["volumetric_iou"], 3)
        figures[f"{base}_mae_kpa"] = round(m["mae_kpa"], 4)
        figures[f"{base}_temporal_accuracy_pct"] = round(100 * m["temporal_accuracy"], 3)
    for label, m in rows2:
        base = f"pressureformer_{slug(label)}"
        for k in ("contact_iou", "volumetric_iou", "temporal_accuracy", "uv_contact_iou", "uv_volumetric_iou"):
            figures[f"{base}_{k}_pct"] = round(100 * m[k], 3) if not math.isnan(m[k]) else None
        figures[f"{base}_mae_kpa"] = round(m["mae_kpa"], 4)
    for tag, r in results.items():
        figures[f"train_s_{slug(tag)}"] = round(r["metrics"]["train_s"], 1)
    figures.update({k: round(v, 1) for k, v in timings.items()})
    figures["total_s"] = round(total, 1)
    figures["steps_per_model"] = args.steps
    figures["crop_px"] = args.crop
    print()
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
