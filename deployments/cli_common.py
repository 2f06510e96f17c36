"""What the command modules share (the console, the config options, config
loading and the run table): `deployments.cli` builds the app from
`commands`, `sim_commands` and `learn_commands`, and all of them import this
module, not each other."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

console = Console()

ConfigOpt = typer.Option(None, "--config", "-c", help="YAML config file (overrides the defaults).")
SetOpt = typer.Option([], "--set", "-s", help="Override a config key: --set pose.lr=0.003 (repeatable).")
PresetOpt = typer.Option(None, "--preset", help="Named preset from configs/presets/.")


def set_env_defaults() -> None:
    """Quiet, analytics-free Prefect and Dask for a command's in-process runs (an explicit setting wins)."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")  # the local cluster's start/stop chatter


def load_cli_config(config: Optional[Path], overrides: list[str], preset: Optional[str]):
    """`load_config`, a config error printed and the command ended with exit code 2."""
    from egopressure.config import ConfigError, load_config

    try:
        return load_config(config, overrides, preset)
    except ConfigError as exc:
        console.print(f"[red]config error:[/red] {exc}")
        raise typer.Exit(2) from None


def with_live_progress(title: str, session_dirs: list, run, root: str | None = None):
    """`run()` (which starts process-session runs) with the live table of
    sequences x stages on the console (`deployments.live`); returns what `run`
    returns. The plan comes from the sessions' JSON files; if one is unreadable,
    the table just shows what the runs report (the run names the bad file)."""
    from prefect import tags

    from deployments.live import LiveProgress, session_plan

    try:
        plan = session_plan(session_dirs)
    except Exception:  # noqa: BLE001  (the flow's own error is the one to show)
        plan = {}
    with LiveProgress(console, title, plan=plan, root=root) as live:
        with tags(live.tag) if root is None else contextlib.nullcontext():
            return run()


def print_run_table(rows: list[dict], title: str = "what ran") -> None:
    t = Table(title=title)
    for col in ("sequence", "stage", "status", "key"):
        t.add_column(col)
    colour = {"ran": "green", "cached": "cyan", "failed": "red"}
    for r in rows:
        status = r["status"] + (f": {r['error'][:60]}" if r.get("error") else "")
        t.add_row(r["sequence"], r["stage"], f"[{colour.get(r['status'], 'white')}]{status}[/]", r["key"][:12])
    console.print(t)
