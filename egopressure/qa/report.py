"""The QA report of a workspace: one Markdown and one HTML page over every
sequence with a `qa` stage, and a few PNG images per sequence.

Per sequence: the "Losses by Stages" table (L_D and L_M, Initial / Pose. /
Pose. + Shape., overall / with contact / without contact, as the paper's
supplementary table), the pressure reprojection figures, the errors against
the simulator's ground truth where the QA had it, the pose and shape stages'
summary metrics, the flagged frames, and images of the frame with the
largest measured pressure:

- `<sequence>_overlay.png`: the annotated (shape-stage) mesh drawn over the
  static camera frame whose hand mask is largest, with the observed mask's
  outline (yellow);
- `<sequence>_uv_pressure.png`: the UV pressure map (kPa, colour scale in the caption);
- `<sequence>_pad_pressure.png`: measured | rendered pad pressure (kPa, same scale);
- `<sequence>_views.png`: the annotated mesh over every static view (columns)
  at sampled frames (rows: first annotated, peak pressure, last annotated);
- `<sequence>_losses.png`: per-frame curves of the hard L_M and L_D of each
  stage (QA) and of the pose and shape stages' objective terms.

`write_report(workspace, out_dir)` returns the HTML page's path (the
Markdown page `report.md` is beside it).
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

import cv2
import h5py
import numpy as np

from egopressure.io.store import SequenceStore, Workspace
from egopressure.qa.metrics import GROUNDTRUTH_METRICS, STAGES
from egopressure.stages.contract import StageRef

STAGE_TITLES = {"init": "Initial", "pose": "Pose.", "shape": "Pose. + Shape."}
ROW_TITLES = {"overall": "Overall", "with_contact": "With Contact", "without_contact": "Without Contact"}


def _fmt(v, digits: int = 4) -> str:
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def losses_table_rows(table: dict) -> list[list[str]]:
    """The table as text rows: header, then one row per category
    (Category | L_D x 3 stages | L_M x 3 stages)."""
    head = ["Category"] + [f"L_D {STAGE_TITLES[s]}" for s in STAGES] + [f"L_M {STAGE_TITLES[s]}" for s in STAGES]
    rows = [head]
    for row, title in ROW_TITLES.items():
        n = table.get("counts", {}).get(row, {})
        label = f"{title} ({n.get('n_frames', 0)} frames, {n.get('n_views', 0)} views)"
        rows.append([label] + [_fmt(table["L_D"][row].get(s)) for s in STAGES]
                    + [_fmt(table["L_M"][row].get(s)) for s in STAGES])
    return rows


def _markdown_table(rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


def _html_table(rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows[1:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def colorize_kpa(kpa: np.ndarray, vmax: float, support: np.ndarray | None = None) -> np.ndarray:
    """(H, W) kPa -> (H, W, 3) uint8 BGR (inferno colour map, 0 black; zero
    cells inside `support` (H, W) bool dark grey, e.g. the UV atlas)."""
    x = np.clip(np.nan_to_num(kpa) / max(vmax, 1e-6), 0, 1)
    img = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    img[x <= 0] = 0
    if support is not None:
        img[(x <= 0) & support] = 48
    return img


def draw_mesh_overlay(image_bgr: np.ndarray, vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, T: np.ndarray,
                      intr, mask: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """The mesh (V, 3) world metres drawn (flat-shaded, far faces first) over
    a colour frame with the camera's distortion; the mask's outline in yellow."""
    from egopressure.rig.camera import project_points, transform_points

    img = image_bgr.copy()
    uv = project_points(vertices, R, T, intr)
    pc = transform_points(R, T, vertices)
    tri = pc[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    view = -tri.mean(1)
    view /= np.linalg.norm(view, axis=1, keepdims=True) + 1e-12
    shade = np.clip((n * view).sum(1), 0, 1)
    front = shade > 0
    order = np.argsort(-tri[:, :, 2].mean(1))
    layer = img.copy()
    scale = 16
    for fi in order:
        if not front[fi]:
            continue
        s = 0.35 + 0.65 * shade[fi]
        pts = np.round(uv[faces[fi]] * scale).astype(np.int32)
        cv2.fillConvexPoly(layer, pts, (int(230 * s), int(90 * s), int(240 * s)), lineType=cv2.LINE_AA, shift=4)
    img = cv2.addWeighted(layer, alpha, img, 1 - alpha, 0)
    if mask is not None and mask.any():
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 230, 255), 1)
    return img


def _upscale(img: np.ndarray, min_width: int = 480) -> np.ndarray:
    f = int(np.ceil(min_width / img.shape[1])) if img.shape[1] < min_width else 1
    return cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST) if f > 1 else img


def view_grid(frames, est, vertices: np.ndarray, faces: np.ndarray, sampled: list[int], tile_width: int = 200
              ) -> np.ndarray:
    """Rows = `sampled` timeline frames, columns = the static views: the mesh
    (T, 778, 3) drawn over each view's colour frame with the init mask's
    outline; a grey tile where the view has no frame. uint8 BGR."""
    from egopressure.rig.camera import STATIC_TOKENS

    rows = []
    for t in sampled:
        tiles = []
        for v, tok in enumerate(STATIC_TOKENS):
            if frames.has(t, tok):
                R, T = frames.pose(t, tok)
                img = draw_mesh_overlay(frames.color(t, tok), vertices[t], faces, R, T,
                                        frames.calibration[tok].color, est.mask(t, v))
                h = int(round(img.shape[0] * tile_width / img.shape[1]))
                tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
            else:
                tile = np.full((rows[0].shape[0] if rows else tile_width * 9 // 16, tile_width, 3), 96, np.uint8)
            cv2.putText(tile, f"t={t} cam-{tok}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
        hmax = max(x.shape[0] for x in tiles)
        tiles = [np.pad(x, ((0, hmax - x.shape[0]), (0, 2), (0, 0)), constant_values=255) for x in tiles]
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate([np.pad(r, ((0, 2), (0, 0), (0, 0)), constant_values=255) for r in rows], 0)


def loss_curves(store: SequenceStore, out_path: Path, metric_names: list[str], frame_metrics: np.ndarray) -> Path:
    """Per-frame loss curves: the QA's hard L_M / L_D per stage (left) and
    the pose and shape stages' objective terms (right, log scale). PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.4), constrained_layout=True)
    for i, n in enumerate(metric_names):
        if n.startswith(("L_M_", "L_D_")):
            a.plot(frame_metrics[:, i], marker=".", label=n)
    a.set_xlabel("timeline frame")
    a.set_title("hard render losses by stage (QA)")
    a.legend(fontsize=7)
    for stage in ("pose", "shape"):
        if not store.has(stage):
            continue
        with h5py.File(store.stage_path(stage), "r") as f:
            if "losses" not in f:
                continue
            losses = f["losses"][()]
            names = [str(x) for x in f["losses"].attrs.get("loss_names", [])]
        for i, n in enumerate(names):
            y = losses[:, i]
            if np.isfinite(y).any() and np.nanmax(np.abs(y)) > 0:
                b.plot(np.abs(y), label=f"{stage} {n}", lw=1)
    b.set_yscale("log")
    b.set_xlabel("timeline frame")
    b.set_title("objective terms at the end of each stage")
    b.legend(fontsize=6, ncol=2)
    fig.savefig(out_path, dpi=90)
    plt.close(fig)
    return out_path


def _sequence_images(store: SequenceStore, out_dir: Path, shape: dict, qa_rendered: np.ndarray | None) -> dict:
    """Write the images of one sequence; returns {"frame", "view", name: file} (empty if nothing annotated)."""
    from egopressure.fit.inputs import InitEstimate
    from egopressure.fit.shape_refinement import release_to_uv_pressure_kpa
    from egopressure.io.frames import SequenceFrames
    from egopressure.rig.camera import STATIC_TOKENS

    ann = shape["has_annotation"]
    if not ann.any():
        return {}
    out: dict = {}
    with SequenceFrames(StageRef.of(store, "ingest"), StageRef.of(store, "sync")) as frames:
        kpa = np.asarray(frames.pressure_kpa(), np.float32)
        peak = kpa.reshape(len(kpa), -1).max(1)
        cand = np.flatnonzero(ann)
        t = int(cand[np.argmax(peak[cand])]) if peak[cand].max() > 0 else int(cand[len(cand) // 2])
        out["frame"] = t
        est = InitEstimate.load(StageRef.of(store, "init"))
        areas = est.mask_pixels[t].astype(float)
        present = np.array([frames.has(t, tok) for tok in STATIC_TOKENS])
        areas[~present] = -1
        v = int(np.argmax(areas))
        if areas[v] > 0:
            tok = STATIC_TOKENS[v]
            cal = frames.calibration[tok]
            R, T = frames.pose(t, tok)
            img = draw_mesh_overlay(frames.color(t, tok), shape["vertices"][t], shape["faces"], R, T, cal.color,
                                    est.mask(t, v))
            name = f"{store.file_stem}_overlay.png"
            cv2.imwrite(str(out_dir / name), _upscale(img))
            out["overlay"], out["view"] = name, tok
        sampled = sorted({int(cand[0]), t, int(cand[-1])})
        grid = view_grid(frames, est, shape["vertices"], shape["faces"], sampled)
        name = f"{store.file_stem}_views.png"
        cv2.imwrite(str(out_dir / name), grid)
        out["views"], out["sampled_frames"] = name, sampled
        est.close()
    uv = release_to_uv_pressure_kpa(shape["pressure_map"][t:t + 1], shape["pressure_map_range"][t:t + 1])[0]
    vmax = float(max(np.nanmax(kpa[t]), np.nanmax(np.nan_to_num(uv)), 1.0))
    name = f"{store.file_stem}_uv_pressure.png"
    cv2.imwrite(str(out_dir / name), _upscale(colorize_kpa(uv, vmax, shape.get("uv_support")), 448))
    out["uv_pressure"], out["vmax_kpa"] = name, vmax
    if qa_rendered is not None:
        sep = np.full((kpa.shape[1], 3, 3), 255, np.uint8)
        pad = np.concatenate([colorize_kpa(kpa[t], vmax), sep, colorize_kpa(qa_rendered[t], vmax)], 1)
        name = f"{store.file_stem}_pad_pressure.png"
        cv2.imwrite(str(out_dir / name), _upscale(pad[::-1], 560))  # rows flipped: +y up, as seen from above
        out["pad_pressure"] = name
    return out


def _sequence_section(store: SequenceStore, out_dir: Path) -> dict:
    """Everything one sequence contributes: texts and image names."""
    with h5py.File(store.stage_path("qa"), "r") as f:
        table = json.loads(f.attrs["table_json"])
        names = [str(n) for n in f["frame_metrics"].attrs["metric_names"]]
        fm = f["frame_metrics"][()]
        flags = f["flags"][()]
        rendered = f["rendered_pressure_kpa"][()] if "rendered_pressure_kpa" in f else None
    shape: dict = {}
    with h5py.File(store.stage_path("shape"), "r") as f:
        for k in ("has_annotation", "vertices", "pressure_map", "pressure_map_range"):
            shape[k] = f[k][()]
        hand_model = str(f.attrs.get("hand_model", "synthetic"))
        side = str(f.attrs.get("hand_side", "right"))
    from egopressure.hand.loader import load_hand_model

    model = load_hand_model(hand_model, side)
    shape["faces"] = np.asarray(model.faces)
    if model.has_uv:
        from egopressure.hand.uv import UVLayout, rasterize_uv_layout

        layout = UVLayout(np.asarray(model.uv_coords), np.asarray(model.uv_faces), shape["faces"], model.num_vertices)
        shape["uv_support"] = rasterize_uv_layout(layout, shape["pressure_map"].shape[-1])[2]
    shape["has_annotation"] = shape["has_annotation"].astype(bool)
    try:
        images = _sequence_images(store, out_dir, shape, rendered)
    except Exception as exc:  # a report without pictures beats no report
        images = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        if "frame" in images:
            images["losses"] = loss_curves(store, out_dir / f"{store.file_stem}_losses.png", names, fm).name
    except Exception as exc:  # noqa: BLE001 - as above
        images["losses_error"] = f"{type(exc).__name__}: {exc}"
    metrics = {s: store.info(s).metrics for s in ("pose", "shape", "qa") if store.has(s)}
    flagged = np.flatnonzero((flags & ~np.uint8(8)) != 0)
    return {"name": store.id, "table": table, "rows": losses_table_rows(table), "metrics": metrics,
            "flags": flags, "flagged": flagged, "metric_names": names, "frame_metrics": fm, "images": images}


def _kv(d: dict, keys: list[str] | None = None) -> list[tuple[str, str]]:
    keys = keys or sorted(d)
    return [(k, _fmt(float(d[k]), 4) if isinstance(d[k], (int, float)) else str(d[k])) for k in keys if k in d]


def write_report(workspace: Workspace | str | os.PathLike, out_dir: str | os.PathLike,
                 sequences: list[str] | None = None) -> Path:
    """Write `report.md`, `report.html` and the images into `out_dir` for
    every sequence with a QA stage (or those of `sequences`: ids
    `<session>/<sequence>`, or bare names unique in the workspace); returns the
    HTML page's path."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace(workspace)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sections = []
    wanted = None if sequences is None else {ws.sequence(n).id for n in sequences}  # bare names where unique
    for name in ws.sequences():
        store = ws.sequence(name)
        if (wanted is None or name in wanted) and store.has("qa") and store.has("shape"):
            sections.append(_sequence_section(store, out))
    md = [f"# EgoPressure QA report\n\nWorkspace: `{ws.root}` — {len(sections)} sequence(s) with a QA stage.\n",
          "L_M = 1 − IoU of the hard-rendered silhouette and the mask; L_D = depth volumetric IoU loss; "
          "means over (frame, view) pairs of annotated frames (paper, supplementary \"Losses by Stages\").\n"]
    body = [f"<h1>EgoPressure QA report</h1><p>Workspace: <code>{html.escape(str(ws.root))}</code> — "
            f"{len(sections)} sequence(s) with a QA stage.</p>"]
    for s in sections:
        md.append(f"## {s['name']}\n\n### Losses by Stages\n\n{_markdown_table(s['rows'])}\n")
        body.append(f"<h2>{html.escape(s['name'])}</h2><h3>Losses by Stages</h3>{_html_table(s['rows'])}")
        p = s["table"].get("pressure", {})
        prow = [["pressure MAE (kPa)", "contact IoU", "volumetric IoU", "correlation"],
                [_fmt(p.get("mae_kpa")), _fmt(p.get("contact_iou")), _fmt(p.get("volumetric_iou")),
                 _fmt(p.get("correlation"))]]
        thr = p.get("contact_threshold_kpa")
        md.append(f"### Pressure reprojection (shape stage; contact > {thr} kPa)\n\n{_markdown_table(prow)}\n")
        body.append(f"<h3>Pressure reprojection (shape stage; contact &gt; {thr} kPa)</h3>{_html_table(prow)}")
        g = s["table"].get("groundtruth")
        if g:
            grow = [["error vs ground truth (mm)"] + [STAGE_TITLES[x] for x in STAGES]]
            grow += [[m] + [_fmt(g.get(f"{m}_{x}"), 2) for x in STAGES] for m in GROUNDTRUTH_METRICS]
            md.append(f"### Errors vs simulator ground truth\n\n{_markdown_table(grow)}\n")
            body.append(f"<h3>Errors vs simulator ground truth</h3>{_html_table(grow)}")
            v2v = s["table"].get("groundtruth_definitions", {}).get("v2v_mm")
            if v2v:
                md.append(f"V2V: {v2v}\n")
                body.append(f"<p>V2V: {html.escape(str(v2v))}</p>")
        for st, m in s["metrics"].items():
            rows = [["metric", "value"]] + [list(kv) for kv in _kv(m)]
            md.append(f"<details><summary>{st} stage metrics</summary>\n\n{_markdown_table(rows)}\n\n</details>\n")
            body.append(f"<details><summary>{st} stage metrics</summary>{_html_table(rows)}</details>")
        fl = ", ".join(f"{int(t)} (bits {int(s['flags'][t])})" for t in s["flagged"]) or "none"
        md.append(f"Flagged frames: {fl}\n")
        body.append(f"<p>Flagged frames: {html.escape(fl)}</p>")
        im = s["images"]
        if "error" in im:
            md.append(f"(images failed: {im['error']})\n")
            body.append(f"<p>(images failed: {html.escape(im['error'])})</p>")
        elif im:
            cap = f"frame {im['frame']}" + (f", camera {im['view']}" if "view" in im else "")
            for key, what in (("overlay", f"annotated mesh over the colour frame ({cap}); yellow: the hand mask"),
                              ("views", f"annotated mesh over every static view at frames "
                                        f"{', '.join(map(str, im.get('sampled_frames', [])))}"),
                              ("losses", "per-frame losses: QA hard L_M / L_D per stage; pose and shape objective terms"),
                              ("uv_pressure", f"UV pressure map, frame {im['frame']}, 0 – {im['vmax_kpa']:.1f} kPa"),
                              ("pad_pressure", f"pad pressure, measured | rendered, frame {im['frame']}, "
                                               f"0 – {im['vmax_kpa']:.1f} kPa")):
                if key in im:
                    md.append(f"![{what}]({im[key]})\n\n*{what}*\n")
                    body.append(f"<figure><img src=\"{html.escape(im[key])}\"><figcaption>{html.escape(what)}"
                                f"</figcaption></figure>")
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse;margin:.5em 0}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}figure{display:inline-block;margin:.5em}")
    page = out / "report.html"
    page.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>EgoPressure QA report</title>"
                    f"<style>{style}</style></head><body>{''.join(body)}</body></html>", encoding="utf-8")
    return page


__all__ = ["colorize_kpa", "draw_mesh_overlay", "loss_curves", "losses_table_rows", "view_grid", "write_report"]
