"""The paper's pressure benchmarks on a simulated dataset that the platform
annotated itself, side by side with the same models trained on the simulator's
ground truth; every model is scored against the ground truth.

    .venv/bin/python benchmarks/pressure_tables.py                 # default CPU scale, both columns
    .venv/bin/python benchmarks/pressure_tables.py --annotations pipeline   # one column
    .venv/bin/python benchmarks/pressure_tables.py --scale paper   # GPU scale (see SCALES), cuda when available
    .venv/bin/python benchmarks/pressure_tables.py --workspace WS  # any workspace with shape stages (an imported
                                                                   # release): trained and tested on itself

1. Data (`build_annotated_data`): `flows.build_dataset` simulates P
   participants x both hands x G gesture families with the calibration
   routine (the "tiny" rig preset, seeds `--seeds`, default
   `flows.build_dataset.DEFAULT_SEEDS`, one no tuning run uses) and annotates
   it with the pipeline (`process_session`: ingest, sync, tracking, init,
   β-calibration, pose, shape, qa; `--pipeline-preset`, `--pipeline-set`)
   and exports the release, all cached (simulation by its config, stages by
   their keys). The ground-truth workspace is built from the very same
   session folders (`egopressure.synth.gt_store.build_groundtruth_workspace`,
   with the pipeline's ingest / sync / tracking config): same sequences, same
   timelines, `shape` from the simulator (labelled as such).
2. Predicted poses: a HaMeR-style regressor (`egopressure.init.training.nets.InitNet`)
   pretrained on the init's generic simulated views (`egopressure.learn.pose`;
   or --pose-regressor FILE: a HaMeR-format ONNX or a saved regressor) predicts
   MANO in every (frame, camera) of each workspace's stores (its hand crops
   follow that workspace's annotation): the "pred pose" 2.5D channel and V_hand.
3. Per annotation source (`--annotations pipeline,groundtruth`), the paper's
   two tables. Training and validation samples come from that source's
   stores; the test samples always from the ground truth's
   (`scored_data` -> `egopressure.synth.gt_store.groundtruth_evaluation_data`):
   crops, keypoint channel, V_hand and UV targets of the simulator, the same
   test participants. Image pressure targets are the pad's in both.
   - "Pressure inference using different input modalities": PressureVisionNet
     with RGB, RGB + predicted 2.5D keypoints, RGB + annotated 2.5D keypoints
     ("GT pose": the training source's joints; at test time the ground
     truth's); trained and evaluated on the ego camera; trained on 2, 3, 4, 5
     and evaluated on 2, 3, 4, 5 and on the novel views 1, 6, 7.
   - "PressureFormer" (all cameras): PressureVisionNet, the same with the
     predicted pose, PressureFormer (L_PF = 0.2 L_c + 0.05 L_p, L_p through the
     differentiable renderer), PressureFormer w/o L_c; image metrics and UV
     metrics (image models' pressure baked onto the UV map through the
     predicted mesh).
4. Annotation quality of the pipeline dataset: MPJPE / V2V of its shape
   stage against the ground truth over every annotated frame
   (`gt_store.annotation_errors`), and the QA stage's own means
   (`qa_mpjpe_mm_shape`, ...).

Models: `--model-preset cpu` (`egopressure.learn.experiment.CPU_PRESETS`) or
the paper's, hand-centred crops of --crop pixels, cross-entropy with the force
classes above "no pressure" weighted by --contact-weight (10; contact is
~0.5 % of a 64-pixel crop, and with the paper's plain cross-entropy, 1, every
model of these short runs predicts no contact at all: measured, 100 and 600
steps), Adam lr 1e-3 (the paper's schedule drops to 1e-4 at 100k steps, far
beyond these runs), participant split 15/6 of 21 scaled to the participants
simulated. Metrics: contact IoU, volumetric IoU and temporal accuracy in %,
MAE in kPa (the paper's Table 1 prints MAE in Pa).

Scales (`SCALES`; any option given explicitly wins):
- cpu (default): 4 participants (train 2, val 1, test 1) x both hands x
  index_press_high, press_palm_low, 24 trigger pulses each (14 timeline
  frames between the markers' switch-on and -off), the pipeline's quick
  preset, 64-px crops, CPU model presets, 100 steps of batch 8: sized for
  <= 60 min on 2 cores with both columns (measured below);
- paper: 21 participants (train 12, val 3, test 6) x both hands x four
  gesture families, 60 frames, the pipeline's default config, 128-px crops,
  the paper's model presets, 5000 steps of batch 16, 6000-view pose
  regressor; the models train and evaluate on cuda when
  `torch.cuda.is_available()` (the pipeline's fitting stages use the GPU
  through `runtime.device: auto`; the pose regressor's pretraining stays on
  the CPU: `egopressure.learn.pose` has no device setting). Not measured
  (no GPU was lent to this task).

The last line is one JSON object of every figure: the ground-truth column's
keys as before (`modalities_..._pct`, `pressureformer_..._pct`, ...), the
pipeline column's under `pipeline_...`, the annotation quality under
`pipeline_annotation_...`, and timings.

Measured 2026-12-24, reduced scale (an end-to-end check, not a benchmark:
4 steps per model), CPU, 1 torch thread, the shared 2-core machine (load
average 4-5 from other engineers' test runs); 410 s in all, 247 s of it the
data (simulation 8 sequences, process_session on the quick preset, the
ground-truth workspace):

    .venv/bin/python benchmarks/pressure_tables.py --participants 2 --gestures index_press_high \
        --steps 4 --pose-views 32 --pose-steps 5 --eval-samples 16 --batch 4

2 participants (train p_001, test p_002) x both hands x index_press_high,
16 pulses each (6 timeline frames per gesture sequence). The pipeline's
annotation against the ground truth, over its 28 annotated frames: MPJPE
8.33 mm, V2V 6.88 mm (the QA stage's own figures: MPJPE 8.42, fingertips
14.60, V2V 6.95 mm). After 4 steps every model is at chance (contact IoU
< 0.5 % in both columns, ego temporal accuracy 57.14 % in both): the run
shows the chain works (both columns trained, each scored on the ground
truth's p_002), not what the annotations are worth.

Measured 2026-12-24, the default (`--scale cpu`, both columns), CPU, 1
torch thread, the shared 2-core machine (load average 5-11 from other
engineers' test runs during the data phase, 2 at the end); 50 min 54 s in all
(3033 s): data 1793 s (simulation of 24 sequences, process_session on the
quick preset, export, the ground-truth workspace), pose regressor and
predictions on both workspaces 289 s, 20 models ~35-80 s each:

    .venv/bin/python benchmarks/pressure_tables.py

16 annotated sequences, train p_001/p_002, val p_003, test p_004; 14
timeline frames each (ego: 117 train / 55 test samples; all cameras: 932 /
440). The pipeline's annotation against the ground truth over its 227
annotated frames: MPJPE 7.91 mm, V2V 7.00 mm (QA stage: MPJPE 7.88,
fingertips 12.28, V2V 6.98 mm, pressure reprojection contact IoU 0.44).
Both columns scored on the ground truth's p_004:

    trained on                          pipeline              ground truth
                                     Cont. Vol.  Temp.     Cont. Vol.  Temp.
    Ego, RGB                          1.33 0.55 47.27      12.43 4.96 52.73
    Ego, RGB & pred / GT pose         0.00 0.00 45.45       0.00 0.00 45.45
    Exo 2-5 (on 1,6,7), every input   0.00 0.00 45.00      0.00 0.00 45.00
    all cameras, PVN (+ pred pose)    0.00 0.00 45.50       0.00 0.00 45.50
    PressureFormer                    0.00 0.00 45.50       0.76 0.23 54.50
      (UV contact / vol. IoU)         0.00 0.00            19.23 14.23
    PressureFormer w/o L_c            0.00 0.00 45.50       0.00 0.00 45.50

(contact IoU, volumetric IoU, temporal accuracy, %; on 1, 6, 7 the temporal
accuracy is 45.45 in both columns; MAE 0.04-0.14 kPa in
every row.) What it shows: at this scale, 100 steps, almost every model
of either column still predicts no contact at all (temporal accuracy = the
no-contact share, 45 %): most rows cannot tell the two columns apart;
the two models that learned something (ego RGB, PressureFormer's UV map)
learned it from the ground truth and not from the pipeline's annotation
(12.4 vs 1.3 % ego contact IoU; 19.2 vs 0 % UV contact IoU). With one test
participant and one seed that is a hint, not a result: the comparison needs
more steps (the 2026-12-14 ground-truth run below learned at 500) or
`--scale paper`.

Earlier measurement, 2026-12-14, ground truth only (the previous script
trained on the simulator's ground truth; CPU, 1 thread, shared 2-core
machine, 36 min; `--participants 6 --frames 24 --pose-views 400 --pose-steps
300 --steps 500 --eval-samples 200` then): ego contact IoU 19.7 (RGB) ->
23.5 (predicted pose) -> 27.8 (GT pose); novel views <= 2 %; PressureFormer
UV contact IoU 31.3 % against <= 0.6 % for the image models baked onto the
hand.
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

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")  # the local cluster's start/stop chatter

SOURCES = ("pipeline", "groundtruth")
"""Annotation sources of `--annotations`: the pipeline's (`flows.build_dataset`) and the simulator's ground truth."""

SCALES: dict[str, dict] = {
    "cpu": {"participants": 4, "gestures": "index_press_high,press_palm_low", "frames": 24, "calibration_frames": None,
            "pipeline_preset": "quick", "crop": 64, "steps": 100, "batch": 8, "eval_samples": 200,
            "pose_views": 400, "pose_steps": 200, "model_preset": "cpu"},
    "paper": {"participants": 21, "gestures": "index_press_high,press_palm_low,pinch_zoom,press_fingers_high",
              "frames": 60, "calibration_frames": None, "pipeline_preset": None, "crop": 128, "steps": 5000,
              "batch": 16, "eval_samples": 4000, "pose_views": 6000, "pose_steps": 1500, "model_preset": "paper"},
}
"""`--scale` defaults (an explicit option wins). cpu: the default, <= 60 min on
2 cores with both annotation sources (the docstring's measurement); paper:
the paper's 21 participants (15 train/val, 6 test), 60-frame sequences of four
gesture families, the pipeline's default config, 128-px crops, the paper's
model presets and 5000 steps per model, on the GPU when torch sees one."""


def _parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "egopressure-pressure-tables"),
                    help="cache folder (simulation, workspaces, pose regressor, training runs)")
    ap.add_argument("--scale", choices=sorted(SCALES), default="cpu",
                    help="defaults of the options below: cpu (<= 60 min on 2 cores) or paper (GPU scale)")
    ap.add_argument("--annotations", default="pipeline,groundtruth",
                    help="comma list of annotation sources to train on: pipeline, groundtruth (each model "
                         "is evaluated against the ground truth)")
    ap.add_argument("--workspace", default=None,
                    help="instead: train and evaluate on this workspace's annotated sequences (one column)")
    ap.add_argument("--participants", type=int, default=None,
                    help="simulated participants (pad overlays cycle over 4)")
    ap.add_argument("--gestures", default=None, help="comma list of gesture families")
    ap.add_argument("--frames", type=int, default=None, help="trigger pulses per simulated gesture sequence")
    ap.add_argument("--calibration-frames", type=int, default=None,
                    help="trigger pulses of each calibration routine (default: --frames)")
    ap.add_argument("--seeds", default=None,
                    help="comma list of simulator seeds, one session each (default: flows.build_dataset.DEFAULT_SEEDS)")
    ap.add_argument("--pipeline-preset", default=None, help="pipeline config preset of the annotation (none: defaults)")
    ap.add_argument("--pipeline-set", action="append", default=[], help="pipeline config override (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the models' training and the pose regressor")
    ap.add_argument("--crop", type=int, default=None, help="crop side, pixels (multiple of 16)")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps per model")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--model-preset", choices=("cpu", "paper"), default=None,
                    help="model presets: cpu (egopressure.learn.experiment.CPU_PRESETS) or the paper's")
    ap.add_argument("--contact-weight", type=float, default=10.0,
                    help="cross-entropy weight of the force classes above 'no pressure' (1 = the paper's plain CE)")
    ap.add_argument("--eval-samples", type=int, default=None, help="test samples per evaluation (evenly spaced)")
    ap.add_argument("--pose-regressor", default=None, help="HaMeR-format ONNX or saved regressor (else pretrain one)")
    ap.add_argument("--pose-views", type=int, default=None, help="generic views to pretrain the regressor on")
    ap.add_argument("--pose-steps", type=int, default=None, help="pretraining steps of the regressor")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    ap.add_argument("--skip", default="", help="comma list of tables to skip: modalities, pressureformer")
    args = ap.parse_args(argv)
    for k, v in SCALES[args.scale].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.pipeline_preset in ("", "none"):
        args.pipeline_preset = None
    sources = [a for a in args.annotations.split(",") if a]
    bad = [a for a in sources if a not in SOURCES]
    if bad or not sources:
        ap.error(f"--annotations: {bad or 'empty'}; choose from {', '.join(SOURCES)}")
    args.sources = sources
    if args.crop % 16:
        ap.error(f"--crop {args.crop}: must be a multiple of 16")
    return args


def build_annotated_data(args, log) -> dict:
    """The dataset, annotated twice: `flows.build_dataset` (simulate with the
    calibration routine, process_session, export) and the ground-truth
    workspace of the very same session folders (`build_groundtruth_workspace`
    with the pipeline's ingest/sync/tracking config). Returns {"pipeline",
    "groundtruth": workspaces, "sequences": ids, "build": the flow's dict}."""
    from egopressure.config import load_config
    from egopressure.synth.gt_store import build_groundtruth_workspace
    from flows.build_dataset import DEFAULT_SEEDS, run_build_dataset

    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else list(DEFAULT_SEEDS)
    overrides = list(args.pipeline_set) + ["runtime.torch_threads=1"]
    out = run_build_dataset(Path(args.work) / "dataset", participants=args.participants,
                            gestures=args.gestures.split(","), frames=args.frames,
                            calibration_frames=args.calibration_frames, seeds=seeds, preset=args.pipeline_preset,
                            overrides=overrides)
    log.message(f"pipeline dataset: {len(out['sequences'])} sequences in {out['workspace']} "
                f"({out['ran']} task(s) computed)")
    cfg = load_config(overrides=overrides, preset=args.pipeline_preset)
    gt_ws = Path(args.work) / "dataset" / "groundtruth-workspace"
    wanted = set(out["sequences"])
    gt_ids = []
    for session in out["sessions"]:
        sid = json.loads((Path(session) / "session.json").read_text())["session"]
        names = sorted(i.split("/", 1)[1] for i in wanted if i.split("/", 1)[0] == sid)
        gt_ids += build_groundtruth_workspace(session, gt_ws, sequences=names, pipeline_config=cfg, progress=log)
    gt_ids = sorted(i for i in gt_ids if i in wanted)
    if gt_ids != out["sequences"]:
        raise RuntimeError(f"ground-truth workspace {gt_ws}: sequences {gt_ids} differ from the pipeline's "
                           f"{out['sequences']}")
    return {"pipeline": out["workspace"], "groundtruth": str(gt_ws), "sequences": out["sequences"], "build": out}


def scored_data(source: str, seqs: dict, data_cfg, split_cfg):
    """The splits of a model trained on `source`'s annotations and tested
    against the ground truth: `seqs` maps a source to its AnnotatedSequences
    (the same sequences in every source); "groundtruth" (and "workspace",
    `--workspace`) are their own test set, any other source's test set is the
    ground truth's (`egopressure.synth.gt_store.groundtruth_evaluation_data`)."""
    from egopressure.learn.datasets import build_datasets
    from egopressure.synth.gt_store import groundtruth_evaluation_data

    if source in ("groundtruth", "workspace"):
        return build_datasets(seqs[source], data_cfg, split_cfg)
    return groundtruth_evaluation_data(seqs[source], seqs["groundtruth"], data_cfg, split_cfg)


def main(argv: list[str] | None = None) -> None:
    args = _parse(argv)
    import torch

    torch.set_num_threads(args.threads)
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import DatasetConfig, SplitConfig, annotated_sequences
    from egopressure.learn.experiment import EvalConfig, ExperimentConfig, ModelSpec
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
    device = "cuda" if torch.cuda.is_available() and args.scale == "paper" else "cpu"

    # 1. data: the pipeline's annotation and the ground truth of the same sessions
    t0 = time.perf_counter()
    built = None
    if args.workspace:
        sources = ["workspace"]
        workspaces = {"workspace": Workspace(args.workspace)}
        names = None
    else:
        sources = args.sources
        built = build_annotated_data(args, log)
        workspaces = {"pipeline": Workspace(built["pipeline"]), "groundtruth": Workspace(built["groundtruth"])}
        names = built["sequences"]
    timings["data_s"] = time.perf_counter() - t0
    print(f"data: {', '.join(f'{k} {v.root}' for k, v in workspaces.items())} ({timings['data_s']:.0f} s)", flush=True)

    # 2. predicted poses, on every workspace's stores (the crops follow each one's annotation)
    t0 = time.perf_counter()
    if args.pose_regressor:
        predictor = predictor_from(args.pose_regressor)
        pose_src = str(args.pose_regressor)
    else:
        rs = RegressorSettings(pretrain_views=args.pose_views, pretrain_steps=args.pose_steps, seed=args.seed,
                               threads=args.threads)
        path = pretrain_pose_regressor(work / "pose", rs, log)
        predictor = predictor_from(path)
        pose_src = f"InitNet pretrained on {args.pose_views} generic simulated views, {args.pose_steps} steps"
    seqs = {}
    for src, ws in workspaces.items():
        for s in annotated_sequences(ws, names):
            run_pose_prediction(s.shape.store, s.ingest, s.sync, s.tracking, s.shape, predictor)
        seqs[src] = annotated_sequences(ws, names, need_predictions=True)
    timings["pose_prediction_s"] = time.perf_counter() - t0
    print(f"predicted poses: {pose_src} ({timings['pose_prediction_s']:.0f} s)", flush=True)
    quality = {}
    if built is not None:
        quality = annotation_quality(seqs["pipeline"], seqs["groundtruth"], built["build"]["qa"])
        print(f"pipeline annotation vs ground truth (V2V: {quality.pop('v2v_definition')}): "
              + ", ".join(f"{k}={v:.2f}" for k, v in quality.items()),
              flush=True)

    train = TrainConfig(epochs=10_000, max_steps=args.steps, lr=1e-3, lr_after=1e-4, lr_drop_step=100_000,
                        checkpoint_every_steps=max(args.steps // 3, 1), device=device, seed=args.seed)
    kp_map = KeypointDepthMapConfig(radius_px=max(1.5, 2.0 * args.crop / 128))
    ev = EvalConfig(max_samples=args.eval_samples, val_max_samples=32)

    def spec(name: str) -> ModelSpec:
        return ModelSpec.cpu(name) if args.model_preset == "cpu" else ModelSpec(name=name, preset="paper")

    def experiment(name: str, cameras, eval_cameras, keypoints="none", mesh="predicted", uv=False, **loss):
        data = DatasetConfig(crop="hand", crop_size=args.crop, keypoints=keypoints, mesh=mesh, keypoint_map=kp_map)
        split = SplitConfig(train_cameras=tuple(cameras), eval_cameras=tuple(eval_cameras))
        return ExperimentConfig(model=spec(name), data=data, split=split, train=train,
                                eval=ev.model_copy(update={"uv_metrics": uv}), batch_size=args.batch,
                                loss={"w1": 0.2, "w2": 0.05, "contact_class_weight": args.contact_weight, **loss})

    columns = {}
    for src in sources:
        print(f"annotations: {src}" + ("" if src in ("groundtruth", "workspace") else
                                       " (evaluated against the ground truth)"), flush=True)
        columns[src] = run_tables(src, seqs, experiment, args, work, log)
    total = time.perf_counter() - t_start

    print()
    for src, col in columns.items():
        print_tables(src, col, args, pose_src, device)
    figures = {}
    for src, col in columns.items():
        prefix = "" if src in ("groundtruth", "workspace") else f"{src}_"
        figures.update({prefix + k: v for k, v in table_figures(col).items()})
    figures.update({f"pipeline_annotation_{k}": round(v, 3) for k, v in quality.items()})
    figures.update({k: round(v, 1) for k, v in timings.items()})
    figures["total_s"] = round(total, 1)
    figures["steps_per_model"] = args.steps
    figures["crop_px"] = args.crop
    figures["scale"] = args.scale
    figures["annotations"] = ",".join(sources)
    print()
    print(json.dumps(figures))


def annotation_quality(pipeline_seqs, gt_seqs, qa: dict) -> dict[str, float | str]:
    """The pipeline dataset's distance to the ground truth: MPJPE and V2V (mm)
    of the shape stage's joints and vertices over every annotated frame
    (`annotation_errors`; "v2v_definition" says how V2V was measured), and
    the QA stage's own error-vs-ground-truth means (`qa_*`, process_session's
    QA of the same frames)."""
    from egopressure.synth.gt_store import annotation_errors

    errs = annotation_errors(pipeline_seqs, gt_seqs)
    out = {"mpjpe_mm": errs["mpjpe_mm"], "v2v_mm": errs["v2v_mm"], "frames": errs["frames"],
           "v2v_definition": errs["v2v_definition"]}
    for k in ("mpjpe_mm_shape", "tips_mm_shape", "v2v_mm_shape", "pressure_contact_iou"):
        vals = [m[k] for m in qa.values() if k in m and m[k] is not None and not math.isnan(m[k])]
        if vals:
            out[f"qa_{k}"] = float(sum(vals) / len(vals))
    return out


def run_tables(source: str, seqs: dict, experiment, args, work: Path, log) -> dict:
    """Both tables' models trained on `source`'s annotations and scored on the
    ground truth's test participants (`scored_data`); novel views likewise on
    the ground truth's stores. Returns {"rows1", "rows2", "results"}."""
    from egopressure.learn.datasets import build_datasets
    from egopressure.learn.experiment import evaluate_experiment, load_experiment_checkpoint, run_training

    test_source = "workspace" if source == "workspace" else "groundtruth"
    results: dict[str, dict] = {}
    data_cache: dict[str, object] = {}

    def data_for(cfg):
        dk = cfg.data.model_dump_json() + cfg.split.model_dump_json()
        if dk not in data_cache:
            data_cache[dk] = scored_data(source, seqs, cfg.data, cfg.split)
        return data_cache[dk]

    def run(tag: str, cfg) -> dict:
        t = time.perf_counter()
        data = data_for(cfg)
        key = cfg.key(data.key)
        res = run_training(cfg, seqs[source], work / "runs" / key[:16], log, resume=True, data=data)
        m = dict(res.test_metrics)
        m["train_s"] = time.perf_counter() - t
        m["steps"] = res.fit.step
        m["train_samples"] = res.data["train_samples"]
        results[tag] = {"metrics": m, "checkpoint": str(res.checkpoint), "config": cfg, "data": res.data}
        print(f"  {source}|{tag}: " + ", ".join(f"{k}={v:.3f}" for k, v in m.items() if isinstance(v, float)),
              flush=True)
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
                for ev_name, ev_cams in evals[1:]:  # novel views: the test participants of the ground truth
                    cfg_novel = cfg.model_copy(update={"split": cfg.split.model_copy(update={"eval_cameras": ev_cams})})
                    model = load_experiment_checkpoint(r["checkpoint"], cfg_novel)
                    dk = "test" + cfg_novel.data.model_dump_json() + cfg_novel.split.model_dump_json()
                    if dk not in data_cache:
                        data_cache[dk] = build_datasets(seqs[test_source], cfg_novel.data, cfg_novel.split).test
                    m = evaluate_experiment(model, cfg_novel, data_cache[dk])
                    rows1.append((split_name, ev_name, modality, m))
                    print(f"  {source}|{split_name}|{modality} on {ev_name}: contact_iou={m['contact_iou']:.3f}",
                          flush=True)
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
    for d in data_cache.values():
        for ds in ([d] if not hasattr(d, "train") else [d.train, d.val, d.test]):
            if ds is not None:
                ds.close()
    return {"rows1": rows1, "rows2": rows2, "results": results}


def _pct(v) -> str:
    return "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.2f}"


def print_tables(source: str, col: dict, args, pose_src: str, device: str) -> None:
    """The paper's two tables for one annotation source."""
    rows1, rows2, results = col["rows1"], col["rows2"], col["results"]
    any_r = next(iter(results.values()))["data"] if results else {}
    evaluated = "its own test participants" if source == "workspace" else "the ground truth's test participants"
    print(f"=== Trained on the {source} annotations ({', '.join(any_r.get('annotation_sources', []))}); "
          f"evaluated on {evaluated}")
    print(f"Participants: train {any_r.get('train_participants')} val {any_r.get('val_participants')} test "
          f"{any_r.get('test_participants')}")
    print(f"Models: {args.model_preset} presets on {device}, {args.crop} px hand crops, {args.steps} steps of batch "
          f"{args.batch}, contact class weight {args.contact_weight:g}; predicted pose: {pose_src}")
    if rows1:
        print()
        print("Table: Pressure inference using different input modalities (contact IoU, volumetric IoU, temporal "
              "accuracy in %; MAE in kPa)")
        print(f"{'Model':<36} {'Train':<15} {'Eval':<15} {'Modality':<17} {'Cont. IoU':>9} {'Vol. IoU':>9} "
              f"{'MAE kPa':>8} {'Temp. Acc.':>10}")
        model_name = {"RGB": "PressureVisionNet", "RGB & pred pose": "PressureVisionNet w. pred pose",
                      "RGB & GT pose": "PressureVisionNet w. GT pose"}
        for split_name, ev_name, modality, m in rows1:
            print(f"{model_name[modality]:<36} {split_name:<15} {ev_name:<15} {modality:<17} "
                  f"{_pct(m['contact_iou']):>9} {_pct(m['volumetric_iou']):>9} {m['mae_kpa']:>8.3f} "
                  f"{_pct(m['temporal_accuracy']):>10}")
    if rows2:
        print()
        print("Table: PressureFormer vs image-projected baselines (all cameras; % and kPa)")
        print(f"{'Model':<34} {'Im. Cont. IoU':>13} {'Im. Vol. IoU':>12} {'Im. MAE kPa':>11} {'UV Cont. IoU':>12} "
              f"{'UV Vol. IoU':>11} {'Temp. Acc.':>10}")
        for label, m in rows2:
            print(f"{label:<34} {_pct(m['contact_iou']):>13} {_pct(m['volumetric_iou']):>12} {m['mae_kpa']:>11.3f} "
                  f"{_pct(m.get('uv_contact_iou')):>12} {_pct(m.get('uv_volumetric_iou')):>11} "
                  f"{_pct(m['temporal_accuracy']):>10}")
    print()


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s.lower()).strip("_").replace("__", "_")


def table_figures(col: dict) -> dict:
    """The JSON figures of one annotation source's tables (the keys of the ground-truth column)."""
    figures = {}
    for split_name, ev_name, modality, m in col["rows1"]:
        base = f"modalities_{_slug(split_name)}_on_{_slug(ev_name)}_{_slug(modality)}"
        figures[f"{base}_contact_iou_pct"] = round(100 * m["contact_iou"], 3)
        figures[f"{base}_volumetric_iou_pct"] = round(100 * m["volumetric_iou"], 3)
        figures[f"{base}_mae_kpa"] = round(m["mae_kpa"], 4)
        figures[f"{base}_temporal_accuracy_pct"] = round(100 * m["temporal_accuracy"], 3)
    for label, m in col["rows2"]:
        base = f"pressureformer_{_slug(label)}"
        for k in ("contact_iou", "volumetric_iou", "temporal_accuracy", "uv_contact_iou", "uv_volumetric_iou"):
            figures[f"{base}_{k}_pct"] = round(100 * m[k], 3) if not math.isnan(m[k]) else None
        figures[f"{base}_mae_kpa"] = round(m["mae_kpa"], 4)
    for tag, r in col["results"].items():
        figures[f"train_s_{_slug(tag)}"] = round(r["metrics"]["train_s"], 1)
    return figures


if __name__ == "__main__":
    main()
