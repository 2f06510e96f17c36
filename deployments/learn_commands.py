"""The learning and release commands of the `egopressure` CLI: `train`,
`evaluate`, `export-release`, `import-release`, `dataset-report`.
`deployments.cli` registers them with `register(app)`.

Examples::

    egopressure train pressure_vision_net -w ws --preset cpu --set train.max_steps=200 --set data.crop_size=64
    egopressure evaluate ws/training/<key> -w ws
    egopressure evaluate models:/egopressure-pvnet/3 -w ws   # a registered version (the workspace's MLflow)
    egopressure export-release -w ws            # -> ws/release/<session>/, a release root per session
    egopressure import-release slice/ -w ws2    # a downloaded release slice -> ws2/store/slice/<sequence>/
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from deployments.cli_common import set_env_defaults


def _overrides(items: list[str]) -> dict:
    """`data.crop_size=64` style overrides (values parsed as YAML) -> a nested dict."""
    from egopressure.config import parse_override

    out: dict = {}
    for item in items:
        path, value = parse_override(item)
        node = out
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = value
    return out


def _metrics_table(console: Console, title: str, metrics: dict) -> None:
    t = Table(title=title)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in metrics.items():
        pct = k.endswith("iou") or k.endswith("accuracy")
        t.add_row(k + (" [%]" if pct else ""), f"{100 * v:.2f}" if pct else f"{v:.3f}")
    console.print(t)


def register(app: typer.Typer) -> None:
    console = Console()

    @app.command()
    def train(model: str = typer.Argument(..., help="pressure_vision_net | pressure_vision_net_keypoints | "
                                                    "pressure_former"),
              workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace with annotated sequences."),
              preset: str = typer.Option("cpu", help="Model preset: cpu (the benchmarks' CPU preset), paper, light, "
                                                     "mobile, small, tiny."),
              sequence: list[str] = typer.Option([], "--sequence", help="Train on these sequences only (repeatable)."),
              set_: list[str] = typer.Option([], "--set", "-s", help="Override: data.crop_size=64, "
                                                                     "train.max_steps=200, split.train_cameras=[d] ..."),
              weights: Optional[Path] = typer.Option(None, help="A user's checkpoint to start from (never downloaded).")):
        """Train a pressure model (cached: data + config + code; a killed run resumes in the same MLflow run)."""
        set_env_defaults()
        from flows.train import run_train

        ov = _overrides(set_)
        data = dict(ov.pop("data", {}))
        model_spec = {"name": model, "preset": preset, "overrides": dict(ov.pop("model", {}))}
        if weights is not None:
            model_spec["overrides"]["weights_path"] = str(weights.resolve())
        dataset = {"workspace": str(workspace), **data, "split": ov.pop("split", {})}
        if sequence:
            dataset["sequences"] = list(sequence)
        out = run_train(model_spec, dataset, ov)
        _metrics_table(console, f"train {model} -> {out['work_dir']} (MLflow run {out['run_id']}"
                                + (f", model {out['model_uri']})" if out.get("model_uri") else ")"), out["test_metrics"])

    @app.command()
    def evaluate(checkpoint: str = typer.Argument(..., help="A checkpoint file, a training folder, or a registered "
                                                            "model: models:/egopressure-pvnet/<version> "
                                                            "(models:/<name>@<alias>)."),
                 workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w"),
                 set_: list[str] = typer.Option([], "--set", "-s", help="Override: split.eval_cameras=[1,6,7] ...")):
        """Evaluate a checkpoint on the test participants (contact IoU, volumetric IoU, MAE, temporal accuracy, UV)."""
        set_env_defaults()
        from flows.evaluate import run_evaluate

        ov = _overrides(set_)
        dataset = {"workspace": str(workspace), **ov.pop("data", {})}
        if "split" in ov:
            dataset["split"] = ov.pop("split")
        out = run_evaluate(checkpoint, dataset, ov)
        _metrics_table(console, f"evaluate {out.get('model_uri') or out['checkpoint']}", out["metrics"])

    @app.command("export-release")
    def export_release(workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w"),
                       sequence: list[str] = typer.Option([], "--sequence",
                                                          help="Only these (<session>/<sequence>, or a unique bare name)."),
                       session: list[str] = typer.Option([], "--session", help="Only these sessions."),
                       set_: list[str] = typer.Option([], "--set", "-s", help="Export config: release_dir=/data/release")):
        """Export annotated sequences to the public release layout, one release
        root per session: <release_dir>/<session>/."""
        set_env_defaults()
        from flows.export import run_export_release

        rows = run_export_release(str(workspace), list(sequence) or None, {"export": _overrides(set_)},
                                  list(session) or None)
        for r in rows:
            console.print(f"{r['sequence']}: {'exported' if r['computed'] else 'up to date'} "
                          f"-> {r['summary'].get('release_root', '')}")

    @app.command("import-release")
    def import_release(release_root: Path = typer.Argument(..., help="A release slice (configs/ and data/)."),
                       workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w"),
                       sequence: list[str] = typer.Option([], "--sequence"),
                       session: Optional[str] = typer.Option(None, "--session",
                                                             help="Session to import as (default: the root's folder name).")):
        """Import release sequences as stores (ingest, sync, tracking, shape from
        the release's data) under store/<session>/."""
        set_env_defaults()
        from flows.export import import_release as flow

        rows = flow(str(release_root.resolve()), str(workspace.resolve()), list(sequence) or None, None, session)
        for r in rows:
            done = [k for k, v in r["stages"].items() if v["computed"]]
            console.print(f"{r['sequence']}: {'imported ' + ', '.join(done) if done else 'up to date'}")

    @app.command("dataset-report")
    def dataset_report(workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w"),
                       out: Optional[Path] = typer.Option(None, help="Output folder (default <workspace>/reports/statistics).")):
        """Dataset statistics: contact share, per-vertex contact and pressure, lengths, betas, pose t-SNE."""
        set_env_defaults()
        from flows.evaluate import dataset_report as flow

        res = flow({"workspace": str(workspace)}, str(out) if out else None)
        console.print(json.dumps(res["scalars"], indent=1))
        for name, path in res["files"].items():
            console.print(f"{name}: {path}")
