"""What a flow run shows in the dashboards: its tags, its quality table and
its HTML report.

- Tags: every `process_session` run carries `session:<id>`, one
  `participant:<id>` and one `sequence:<name>` per sequence, however it was
  started (deployment, CLI, test), so the Prefect UI filters runs by any of
  them. `session_tags` reads only the small JSON files of the session, so a
  session whose images are corrupt still gets tagged.
- Tables: per session, two Prefect table artifacts keyed by session (the
  stages table `stages-<session>`, the quality table `quality-<session>`),
  whose descriptions link the MLflow run and the HTML report.
- Quality table: per sequence, the summary metrics of the QA stage, or of the
  last stage of the pipeline while there is no QA stage (generic over
  `egopressure.stages.registry.STAGES`). It is published three ways: a Prefect
  table artifact (`quality-<session>`), MLflow metrics on the session's
  run (`quality/<metric>` = mean over sequences; the per-sequence values are
  on the nested sequence runs as `<stage>/<metric>`), and MLflow artifacts
  `quality/summary.md` and `quality/summary.json`.
- HTML report: `<workspace>/reports/<session>.html`, the stage table and the
  quality table in one self-contained page, also logged to MLflow under
  `reports/`. HTML files that a stage names in its summary (a string value
  ending in `.html`, e.g. the QA stage's report) are logged there as well.

Nothing here decides whether a run failed: these are views of the run record.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
import re
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from egopressure.stages.registry import STAGES

QUALITY_STAGE = "qa"
"""The stage whose metrics are the quality table once it exists."""


# -- tags --------------------------------------------------------------------


def session_tags(session_dir: str | Path) -> list[str]:
    """Prefect tags of a raw session: `session:<id>`, `participant:<id>` and
    `sequence:<name>` (sorted, unique). Reads `session.json` and each
    `<sequence>/sequence.json` only; a missing or unreadable file just drops
    the tags it would have given (the session id falls back to the folder
    name), so tagging never fails a run."""
    root = Path(session_dir)
    sess = _read_json_or_empty(root / "session.json")
    tags = {f"session:{sess.get('session') or root.name}"}
    names = sess.get("sequences") if isinstance(sess.get("sequences"), list) else []
    for name in names:
        tags.add(f"sequence:{name}")
        meta = _read_json_or_empty(root / str(name) / "sequence.json")
        participant = meta.get("participant")
        if isinstance(participant, dict) and participant.get("id") not in (None, ""):
            tags.add(f"participant:{participant['id']}")
    return sorted(tags)


def session_id_of(session_dir: str | Path) -> str:
    """The session id from `session.json` (the folder name if unreadable)."""
    root = Path(session_dir)
    return str(_read_json_or_empty(root / "session.json").get("session") or root.name)


def tag_current_flow_run(tags: Iterable[str]) -> list[str]:
    """Add `tags` to the flow run this is called from (no-op outside a flow
    run). Returns the run's tags afterwards."""
    from prefect.client.orchestration import get_client
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    if ctx is None or ctx.flow_run is None:
        return sorted(set(tags))
    merged = sorted(set(ctx.flow_run.tags or []) | set(tags))
    if merged != sorted(ctx.flow_run.tags or []):
        with get_client(sync_client=True) as client:
            client.update_flow_run(ctx.flow_run.id, tags=merged)
        ctx.flow_run.tags = merged
    return merged


def _read_json_or_empty(path: Path) -> dict:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


# -- quality table -----------------------------------------------------------


def table_stage(rows: Sequence[Mapping]) -> str | None:
    """The stage whose metrics make the quality table: the QA stage if the
    run has it, else the last stage of the pipeline that the run has rows for."""
    present = {r["stage"] for r in rows}
    if QUALITY_STAGE in present:
        return QUALITY_STAGE
    ordered = [s for s in STAGES if s in present] + sorted(present - set(STAGES))
    return ordered[-1] if ordered else None


def quality_table(rows: Sequence[Mapping]) -> tuple[str | None, list[str], dict[str, dict[str, float]]]:
    """(stage, metric names, {sequence: {metric: value}}) from the run record
    rows (`flows.runtime.RunRecord.rows`). A failed sequence has no metrics."""
    stage = table_stage(rows)
    per_seq: dict[str, dict[str, float]] = {}
    names: list[str] = []
    for r in rows:
        if r["stage"] != stage:
            continue
        metrics = {k: float(v) for k, v in (r.get("metrics") or {}).items()}
        per_seq[r["sequence"]] = metrics
        names.extend(k for k in metrics if k not in names)
    return stage, names, per_seq


def _fmt(v: float | None) -> str:
    if v is None:
        return ""
    if math.isnan(v):
        return "nan"
    if v == int(v) and abs(v) < 1e12:
        return str(int(v))
    return f"{v:.4g}"


def quality_markdown(session_id: str, rows: Sequence[Mapping]) -> str:
    """The quality table as markdown: one row per sequence, one column per
    metric, plus each sequence's status."""
    stage, names, per_seq = quality_table(rows)
    status = _sequence_status(rows)
    title = f"# Quality: session {session_id}\n\n"
    if stage is None:
        return title + "No stage ran.\n"
    lines = [f"Metrics of stage `{stage}` per sequence.", "",
             "| sequence | status | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    for seq in sorted(status):
        vals = per_seq.get(seq, {})
        lines.append(f"| {seq} | {status[seq]} | " + " | ".join(_fmt(vals.get(n)) for n in names) + " |")
    return title + "\n".join(lines) + "\n"


def _sequence_status(rows: Sequence[Mapping]) -> dict[str, str]:
    out: dict[str, str] = {}
    for r in rows:
        prev = out.get(r["sequence"])
        if r["status"] == "failed" or prev == "failed":
            out[r["sequence"]] = "failed"
        elif r["status"] == "ran" or prev == "ran":
            out[r["sequence"]] = "ran"
        else:
            out[r["sequence"]] = "cached"
    return out


def artifact_key(prefix: str, name: str) -> str:
    """A Prefect artifact key (lowercase letters, digits, dashes)."""
    return re.sub(r"-+", "-", re.sub(r"[^a-z0-9]+", "-", f"{prefix}-{name}".lower())).strip("-")[:120]


# -- HTML report -------------------------------------------------------------

_CSS = """body{font-family:system-ui,sans-serif;margin:2em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 10px;text-align:left}
th{background:#f3f3f3}.ran{color:#17702b}.cached{color:#1f5f99}.failed{color:#b00020;font-weight:bold}
code{background:#f6f6f6;padding:0 3px}"""


def html_report(session_id: str, rows: Sequence[Mapping], flow_run: Mapping[str, str] | None = None) -> str:
    """A self-contained HTML page: what ran per sequence and stage, and the
    quality table."""
    e = html.escape
    stage, names, per_seq = quality_table(rows)
    status = _sequence_status(rows)
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>EgoPressure session {e(session_id)}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>EgoPressure session <code>{e(session_id)}</code></h1>",
             f"<p>Generated {e(now)}"]
    for k, v in (flow_run or {}).items():
        parts.append(f" &middot; {e(k)}: <code>{e(str(v))}</code>")
    parts.append("</p><h2>Quality</h2>")
    if stage is None:
        parts.append("<p>No stage ran.</p>")
    else:
        parts.append(f"<p>Metrics of stage <code>{e(stage)}</code> per sequence.</p><table><tr><th>sequence</th>"
                     "<th>status</th>" + "".join(f"<th>{e(n)}</th>" for n in names) + "</tr>")
        for seq in sorted(status):
            vals = per_seq.get(seq, {})
            parts.append(f"<tr><td>{e(seq)}</td><td class='{status[seq]}'>{status[seq]}</td>"
                         + "".join(f"<td>{_fmt(vals.get(n))}</td>" for n in names) + "</tr>")
        parts.append("</table>")
    parts.append("<h2>Stages</h2><table><tr><th>sequence</th><th>stage</th><th>status</th><th>key</th>"
                 "<th>error</th></tr>")
    for r in rows:
        parts.append(f"<tr><td>{e(r['sequence'])}</td><td>{e(r['stage'])}</td>"
                     f"<td class='{e(r['status'])}'>{e(r['status'])}</td><td><code>{e(r['key'][:12])}</code></td>"
                     f"<td>{e(r.get('error') or '')}</td></tr>")
    parts.append("</table></body></html>\n")
    return "".join(parts)


def html_files_named_in(rows: Sequence[Mapping]) -> list[Path]:
    """HTML files that stage summaries point to (e.g. a QA report)."""
    out = []
    for r in rows:
        for v in (r.get("summary") or {}).values():
            if isinstance(v, str) and v.endswith(".html") and Path(v).is_file() and Path(v) not in out:
                out.append(Path(v))
    return out


# -- publishing ----------------------------------------------------------------


def quality_rows(rows: Sequence[Mapping]) -> list[dict]:
    """The quality table as a Prefect table artifact's rows: sequence, status,
    then one key per metric (None where a sequence has no value, or NaN)."""
    _, names, per_seq = quality_table(rows)
    status = _sequence_status(rows)
    out = []
    for seq in sorted(status):
        vals = per_seq.get(seq, {})
        out.append({"sequence": seq, "status": status[seq],
                    **{n: (None if n not in vals or math.isnan(vals[n]) else round(vals[n], 6)) for n in names}})
    return out


def stage_rows(rows: Sequence[Mapping]) -> list[dict]:
    """The stages table as a Prefect table artifact's rows: what ran, what was cached, what failed."""
    return [{"sequence": r["sequence"], "stage": r["stage"], "status": r["status"], "key": r["key"][:12],
             "error": (r.get("error") or "")[:300]} for r in rows]


def mlflow_run_url(target) -> str | None:
    """The MLflow UI page of run `target` (an `MlflowTarget`) when MLflow is a
    server (http/https); None for a local store, which has no UI of its own."""
    uri = getattr(target, "tracking_uri", "") or ""
    if not uri.startswith(("http://", "https://")):
        return None
    from tasks.mlflow_records import mlflow_client

    experiment = mlflow_client(uri).get_run(target.run_id).info.experiment_id
    return f"{uri.rstrip('/')}/#/experiments/{experiment}/runs/{target.run_id}"


def links_markdown(session_id: str, report: Path, mlflow_target=None) -> str:
    """Markdown links from a session's artifacts to its MLflow run and HTML report."""
    parts = [f"Session `{session_id}`."]
    if mlflow_target is not None:
        url = mlflow_run_url(mlflow_target)
        parts.append(f"[MLflow run]({url})" if url else
                     f"MLflow run `{mlflow_target.run_id}` in `{mlflow_target.tracking_uri}`")
    parts.append(f"[HTML report]({Path(report).resolve().as_uri()})")
    return " · ".join(parts)


def publish_run_views(session_id: str, rows: Sequence[Mapping], reports_dir: Path, mlflow_target=None) -> Path:
    """Publish the session's two table artifacts (`stages-<session>`: what ran
    per sequence and stage; `quality-<session>`: the quality table), each
    linking to the MLflow run and the HTML report, the quality table to MLflow
    (metrics and artifacts), and write the HTML report. Keyed by session, so
    the Prefect UI keeps every session's latest tables side by side. Returns
    the report's path. Called at the end of `process_session`, also when
    sequences failed."""
    from prefect.artifacts import create_table_artifact
    from prefect.context import FlowRunContext

    md = quality_markdown(session_id, rows)
    ctx = FlowRunContext.get()
    run_info = {}
    if ctx is not None and ctx.flow_run is not None:
        run_info = {"flow run": ctx.flow_run.name, "id": str(ctx.flow_run.id)}
    report = Path(reports_dir) / f"{session_id}.html"
    report.parent.mkdir(parents=True, exist_ok=True)
    tmp = report.with_name(report.name + ".tmp")
    tmp.write_text(html_report(session_id, rows, run_info), encoding="utf-8")
    tmp.replace(report)
    try:
        links = links_markdown(session_id, report, mlflow_target)
    except Exception as exc:  # noqa: BLE001  (an unreachable MLflow must not cost the tables)
        links = f"Session `{session_id}` (no MLflow link: {type(exc).__name__}: {exc})"
    stage, _, _ = quality_table(rows)
    create_table_artifact(table=stage_rows(rows), key=artifact_key("stages", session_id),
                          description=f"**Stages run / cached / failed per sequence.** {links}")
    create_table_artifact(table=quality_rows(rows), key=artifact_key("quality", session_id),
                          description=f"**Quality: metrics of stage `{stage}` per sequence.** {links}")
    if mlflow_target is not None:
        _log_quality_to_mlflow(mlflow_target, md, rows, [report, *html_files_named_in(rows)])
    return report


def _log_quality_to_mlflow(target, md: str, rows: Sequence[Mapping], html_files: list[Path]) -> None:
    from tasks.mlflow_records import MlflowProgress

    stage, names, per_seq = quality_table(rows)
    progress = MlflowProgress(target)
    for n in names:
        vals = [m[n] for m in per_seq.values() if n in m and not math.isnan(m[n])]
        if vals:
            progress.metric(f"quality/{n}", sum(vals) / len(vals))
    progress.flush()
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "summary.md").write_text(md, encoding="utf-8")
        (Path(d) / "summary.json").write_text(json.dumps({"stage": stage, "metrics": per_seq}, indent=1,
                                                         sort_keys=True), encoding="utf-8")
        progress.artifact(str(Path(d) / "summary.md"), "quality")
        progress.artifact(str(Path(d) / "summary.json"), "quality")
    for f in html_files:
        progress.artifact(str(f), "reports")


__all__ = ["QUALITY_STAGE", "artifact_key", "html_report", "links_markdown", "mlflow_run_url", "publish_run_views",
           "quality_markdown", "quality_rows", "quality_table", "stage_rows", "session_id_of", "session_tags", "table_stage", "tag_current_flow_run"]
