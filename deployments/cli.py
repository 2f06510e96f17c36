"""The `egopressure` command line.

It sits above the flows (deployments -> flows -> tasks -> egopressure), so the
library never imports Prefect. Heavy imports happen inside the commands, so
`egopressure --help` is instant.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from deployments.cli_common import (ConfigOpt, PresetOpt, SetOpt, console, load_cli_config, print_run_table,
                                    set_env_defaults, with_live_progress)

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="EgoPressure: raw capture sessions -> annotated hand-pressure datasets.")


@app.command()
def process(session: Path = typer.Argument(..., help="Raw session folder."),
            workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace folder."),
            config: Optional[Path] = ConfigOpt, set_: list[str] = SetOpt, preset: Optional[str] = PresetOpt):
    """Process every sequence of a raw session (cached: only what changed runs)."""
    set_env_defaults()
    cfg = load_cli_config(config, set_, preset)
    from flows.process_session import run_process_session

    t0 = time.perf_counter()
    rows = with_live_progress(f"process {session.name}", [session],
                              lambda: run_process_session(session, workspace, cfg))
    print_run_table(rows, f"process {session.name} ({time.perf_counter() - t0:.1f} s)")


@app.command()
def status(workspace: Path = typer.Argument(Path("workspace"), help="Workspace folder."),
           session: list[str] = typer.Option([], "--session", help="Only these sessions (repeatable)."),
           config: Optional[Path] = ConfigOpt, set_: list[str] = SetOpt, preset: Optional[str] = PresetOpt):
    """Which stages are done for which sequences, with their keys; a stage is
    'stale' when its config or code differs from the current one, or an upstream
    stage is stale or changed. Compared against the config the workspace runs
    (its service's, else its last run's) unless --config / --set / --preset say otherwise."""
    from egopressure.io.store import StoreError, Workspace
    from egopressure.status import workspace_config_path, workspace_status

    ws = Workspace(workspace)
    against = config if (config or set_ or preset) else workspace_config_path(ws)
    cfg = load_cli_config(against, set_, preset)
    try:
        rows = workspace_status(ws, cfg, list(session) or None)
    except StoreError as exc:  # e.g. a store of the flat pre-session layout
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    if not rows:
        console.print(f"no sequences in {ws.store_root}")
        shown = print_prefect_runs(console)  # run states from the Prefect API, if a server is configured
        raise typer.Exit(0 if shown else 1)
    t = Table(title=f"workspace {ws.root} against {against or 'the default config'}")
    for col in ("sequence", "stage", "state", "key", "created (UTC)", "why"):
        t.add_column(col)
    for r in rows:
        c = {"current": "green", "stale": "yellow", "missing": "red"}[r["state"]]
        t.add_row(r["sequence"], r["stage"], f"[{c}]{r['state']}[/]", r["key"][:12], r["created_utc"][:19],
                  r["why"] if r["state"] == "stale" else "")
    console.print(t)
    print_prefect_runs(console)  # run states from the Prefect API, if a server is configured


@app.command()
def report(workspace: Path = typer.Argument(Path("workspace"), help="Workspace folder."),
           out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output folder (default: WORKSPACE/reports)."),
           sequence: list[str] = typer.Option([], "--sequence",
                                              help="Only these sequences (<session>/<sequence>, or a unique bare name)."),
           session: list[str] = typer.Option([], "--session", help="Only the sequences of these sessions.")):
    """Write the static QA report (HTML + Markdown + PNGs) of every sequence with a QA stage."""
    from egopressure.io.store import StoreError, Workspace
    from egopressure.qa.report import write_report

    ws = Workspace(workspace)
    if not ws.store_root.is_dir():
        console.print(f"[red]no store at {ws.store_root}[/red]")
        raise typer.Exit(1)
    try:
        wanted = list(sequence) + [i for s in session for i in ws.sequences(s)]
        page = write_report(ws, out or ws.reports_dir, wanted or None)
    except StoreError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    console.print(f"QA report: {page}")


@app.command("evaluate-clicks")
def evaluate_clicks(clicks: Path = typer.Argument(..., help="Manual fingertip clicks (CSV or JSON, docs/manual-annotations.md)."),
                    workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace folder."),
                    max_px: float = typer.Option(2.0, "--max-reprojection-px",
                                                 help="Drop triangulated tips whose reprojection error exceeds this.")):
    """3D fingertip error of the annotation (and of init) against tips
    triangulated from manual clicks, per sequence of the click file."""
    import json

    from egopressure.io.store import StoreError, Workspace
    from egopressure.qa.clicks import read_clicks
    from egopressure.qa.manual import evaluate_against_clicks, pool_evaluations

    ws = Workspace(workspace)
    all_clicks = read_clicks(clicks)
    stores = {}
    for name in sorted(set(all_clicks.sequence.tolist())):  # bare names where unique, or <session>/<sequence>
        try:
            store = ws.sequence(name)
        except StoreError as exc:
            console.print(f"[red]{clicks}: {exc}[/red]")
            raise typer.Exit(1) from None
        stores[store.id] = store
    results = []
    t = Table(title=f"fingertips vs manual clicks ({clicks.name})")
    for col in ("sequence", "tips kept", "dropped", "annotation mean mm", "init mean mm"):
        t.add_column(col)
    for name, store in stores.items():
        r = evaluate_against_clicks(store, all_clicks, max_reprojection_px=max_px)
        results.append(r)
        t.add_row(name, str(r["tips_kept"]), str(r["tips_dropped_single_view"] + r["tips_dropped_reprojection"]),
                  f"{r['annotation']['mean_mm']:.2f}" if r["annotation"]["n"] else "-",
                  f"{r['init']['mean_mm']:.2f}" if r["init"]["n"] else "-")
    console.print(t)
    pooled = pool_evaluations(results)
    console.print(json.dumps({k: v for k, v in pooled.items() if k != "per_tip"}, default=float))


@app.command()
def migrate(workspace: Path = typer.Argument(..., help="Workspace folder.")):
    """Move a store of the flat pre-session layout (store/<sequence>/) to
    store/<session>/<sequence>/, the session read from each sequence's ingest
    stage. Nothing is recomputed; stage keys are unchanged."""
    from egopressure.io.store import StoreError, Workspace, migrate_workspace

    ws = Workspace(workspace)
    try:
        moved = migrate_workspace(ws)
    except StoreError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    for old, new in moved:
        console.print(f"store/{old} -> store/{new}")
    console.print(f"{len(moved)} sequence(s) moved" if moved else f"{ws.store_root}: nothing to migrate")


@app.command("config")
def show_config(defaults: bool = typer.Option(False, "--defaults", help="Print the built-in defaults."),
                config: Optional[Path] = ConfigOpt, set_: list[str] = SetOpt, preset: Optional[str] = PresetOpt):
    """Print the resolved config as YAML."""
    from egopressure.config import config_to_yaml, default_config_yaml

    if defaults:
        sys.stdout.write(default_config_yaml())
    else:
        sys.stdout.write(config_to_yaml(load_cli_config(config, set_, preset)))


from deployments.learn_commands import register as _register_learn_commands  # noqa: E402

_register_learn_commands(app)  # train, evaluate, export-release, import-release, dataset-report

from deployments.dataset_commands import register as _register_dataset_commands  # noqa: E402

_register_dataset_commands(app)  # build-dataset

from deployments.commands import print_prefect_runs, register as _register_service_commands  # noqa: E402

_register_service_commands(app)  # serve, rerun, backfill (docs/operations.md)

from deployments.sim_commands import register as _register_sim_commands  # noqa: E402

_register_sim_commands(app)  # synth, demo


def main() -> None:
    app()


if __name__ == "__main__":
    main()
