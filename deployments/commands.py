"""The service commands of the `egopressure` CLI: `serve`, `rerun`,
`backfill`, and the Prefect run states that `egopressure status` shows when a
Prefect server is configured (`PREFECT_API_URL`). `deployments.cli`
registers them with `register(app)`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from deployments.names import BACKFILL_DEPLOYMENT, DEPLOYMENT, RERUN_DEPLOYMENT

_STATE_COLOUR = {"Completed": "green", "Cached": "cyan", "Running": "yellow", "Pending": "yellow",
                 "Scheduled": "white", "Failed": "red", "Crashed": "red", "Cancelled": "magenta"}


def print_prefect_runs(console: Console, session: str | None = None, limit: int = 20) -> bool:
    """Print the latest process-session flow runs (state, session tags, task
    state counts) from the Prefect API. Returns False, printing nothing, when
    no server is configured; prints a warning if it cannot be reached."""
    from deployments import prefect_api as api

    url = api.api_url()
    if not url:
        return False
    try:
        runs = api.flow_runs(tags=[f"session:{session}"] if session else [], flow_name="process-session",
                             limit=limit)
        rows = [(fr, api.task_states(fr.id)) for fr in runs]
    except Exception as exc:  # a status command must not die on an unreachable server
        console.print(f"[yellow]Prefect API {url} not reachable:[/yellow] {exc}")
        return True
    t = Table(title=f"process-session runs (Prefect API {url})")
    for col in ("flow run", "state", "session", "participants", "started (UTC)", "s", "tasks"):
        t.add_column(col)
    for fr, tasks in rows:
        state = fr.state.name if fr.state else "?"
        counts: dict[str, int] = {}
        for ts in tasks:
            counts[ts.state] = counts.get(ts.state, 0) + 1
        dur = f"{fr.total_run_time.total_seconds():.0f}" if fr.total_run_time else ""
        t.add_row(fr.name, f"[{_STATE_COLOUR.get(state, 'white')}]{state}[/]",
                  ",".join(api.tag_value(fr.tags, "session")), ",".join(api.tag_value(fr.tags, "participant")),
                  str(fr.start_time or "")[:19], dur,
                  " ".join(f"{k.lower()}:{v}" for k, v in sorted(counts.items())))
    console.print(t if rows else "no process-session runs in the Prefect API yet")
    return True


def _api_or_exit(console: Console, what: str, deployment: str) -> None:
    from deployments import prefect_api as api

    if not api.api_url():
        console.print(f"[red]{what} needs a Prefect server:[/red] set PREFECT_API_URL (make serve prints it), "
                      "or use --local")
        raise typer.Exit(2)
    if not api.deployment_exists(deployment):
        console.print(f"[red]deployment {deployment} is not served:[/red] start `make serve` or "
                      "`egopressure serve`, or use --local")
        raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add `serve`, `rerun` and `backfill` to the CLI."""
    console = Console()

    @app.command()
    def serve(inbox: Path = typer.Option(..., "--inbox", help="Folder new raw sessions are dropped into."),
              workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace folder."),
              config: Optional[Path] = typer.Option(None, "--config", "-c", help="Service config YAML."),
              set_: list[str] = typer.Option([], "--set", "-s", help="Config override key.path=value."),
              interval: float = typer.Option(60.0, help="Inbox scan interval, seconds."),
              settle: float = typer.Option(10.0, help="Seconds a session's files must be unchanged."),
              limit: int = typer.Option(4, help="Flow runs executed at once by this process.")):
        """Serve the deployments (inbox watcher, process-session, rerun-session,
        backfill) in the foreground; needs PREFECT_API_URL."""
        from deployments.serve import ServiceSettings, serve_forever

        if not os.environ.get("PREFECT_API_URL"):
            console.print("[red]serve needs a Prefect server:[/red] set PREFECT_API_URL "
                          "(or run `make serve`, which starts one)")
            raise typer.Exit(2)
        serve_forever(ServiceSettings(inbox, workspace, config, list(set_), interval, settle, limit))

    @app.command()
    def rerun(session: str = typer.Argument(..., help="Session folder, or a session id the inbox ledger knows."),
              workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace folder."),
              config: Optional[Path] = typer.Option(None, "--config", "-c",
                                                    help="Base config (default: the service's)."),
              set_: list[str] = typer.Option([], "--set", "-s", help="Override key.path=value (repeatable)."),
              local: bool = typer.Option(False, "--local", help="Run here instead of on the served deployment."),
              save: bool = typer.Option(False, "--save", help=SAVE_HELP),
              timeout: float = typer.Option(3600.0, help="Seconds to wait for the run.")):
        """Re-process a session with config overrides: only the stages whose
        key changed execute; prints which ran and which were cached."""
        from deployments.cli_common import load_cli_config, print_run_table, set_env_defaults, with_live_progress
        from egopressure.config import ConfigError, load_config

        try:
            load_config(config, list(set_))  # fail fast on unknown keys, here and not in the run
        except ConfigError as exc:
            console.print(f"[red]config error:[/red] {exc}")
            raise typer.Exit(2) from None
        if save:
            _save(console, workspace, config, set_)
        if local:
            set_env_defaults()
            from deployments.service_flows import rerun_session, resolve_session

            cfg = load_cli_config(config, [], None)
            session_dir = resolve_session(session, workspace)
            rows = with_live_progress(f"rerun {session}", [session_dir], lambda: rerun_session(
                str(session_dir), str(workspace.resolve()), list(set_), cfg.model_dump(mode="json")))
            print_run_table(rows, f"rerun {session}")
            return
        _api_or_exit(console, "rerun", RERUN_DEPLOYMENT)
        from prefect.deployments import run_deployment

        from deployments import prefect_api as api

        params = {"session": session, "workspace": str(workspace.resolve()), "overrides": list(set_)}
        if config is not None:
            params["config"] = load_cli_config(config, [], None).model_dump(mode="json")
        fr = run_deployment(RERUN_DEPLOYMENT, parameters=params, timeout=0, as_subflow=False)
        console.print(f"started {RERUN_DEPLOYMENT} run {fr.name}; waiting ...")
        fr = with_live_progress(f"rerun {session}", _session_dirs([session], workspace), root=str(fr.id),
                                run=lambda: api.wait_for_flow_runs([fr.id], timeout=timeout)[0])
        _print_task_table(console, fr, api)
        if fr.state.name != "Completed":
            raise typer.Exit(1)

    @app.command()
    def backfill(workspace: Path = typer.Option(Path("workspace"), "--workspace", "-w", help="Workspace folder."),
                 config: Optional[Path] = typer.Option(None, "--config", "-c",
                                                       help="Base config (default: the service's)."),
                 set_: list[str] = typer.Option([], "--set", "-s", help="Override key.path=value (repeatable)."),
                 session: list[str] = typer.Option([], "--session",
                                                   help="Only these sessions (default: all in the ledger)."),
                 save: bool = typer.Option(False, "--save", help=SAVE_HELP),
                 timeout: float = typer.Option(24 * 3600.0, help="Seconds to wait.")):
        """Re-process every session of the workspace with a new config version
        on the served deployments: all submitted at once; the process-session
        deployment's concurrency limit (`serve --max-runs`) queues them."""
        from deployments.cli_common import load_cli_config, with_live_progress
        from egopressure.config import ConfigError, load_config

        try:
            load_config(config, list(set_))
        except ConfigError as exc:
            console.print(f"[red]config error:[/red] {exc}")
            raise typer.Exit(2) from None
        if save:
            _save(console, workspace, config, set_)

        _api_or_exit(console, "backfill", BACKFILL_DEPLOYMENT)
        from prefect.deployments import run_deployment

        from deployments import prefect_api as api

        params = {"workspace": str(workspace.resolve()), "overrides": list(set_)}
        if session:
            params["sessions"] = list(session)
        if config is not None:
            params["config"] = load_cli_config(config, [], None).model_dump(mode="json")
        fr = run_deployment(BACKFILL_DEPLOYMENT, parameters=params, timeout=0, as_subflow=False)
        console.print(f"started {BACKFILL_DEPLOYMENT} run {fr.name}; waiting ...")
        fr = with_live_progress(f"backfill {fr.name}", _session_dirs(session, workspace), root=str(fr.id),
                                run=lambda: api.wait_for_flow_runs([fr.id], timeout=timeout)[0])
        t = Table(title=f"backfill {fr.name}: {fr.state.name}")
        for col in ("flow run", "session", "state", "tasks"):
            t.add_column(col)
        for child in api.child_flow_runs(fr.id):
            states = [s.state for s in api.task_states(child.id)]
            t.add_row(child.name, ",".join(api.tag_value(child.tags, "session")), child.state.name,
                      " ".join(f"{k.lower()}:{states.count(k)}" for k in sorted(set(states))))
        console.print(t)
        if fr.state.name != "Completed":
            console.print(f"[red]{fr.state.message}[/red]")
            raise typer.Exit(1)


def _session_dirs(sessions: list[str], workspace: Path) -> list[Path]:
    """The session folders a served run will process, for the live table's plan
    (none where this machine cannot resolve them: the table then shows what the runs report)."""
    from deployments.service_flows import backfill_targets

    try:
        return backfill_targets(workspace, list(sessions) or None)
    except Exception:  # noqa: BLE001  (a plan is a nicety; the run resolves its sessions itself)
        return []


SAVE_HELP = ("Also keep the overrides in WORKSPACE/service-config.yaml: the service's later inbox sessions, "
             "re-runs and backfills run with them.")


def _save(console: Console, workspace: Path, config: Path | None, overrides: list[str]) -> None:
    """`--save`: persist the overrides (on `--config`, else on the workspace's service config)."""
    from egopressure.io.store import Workspace
    from egopressure.status import save_service_overrides

    path = save_service_overrides(Workspace(workspace), list(overrides), base=config)
    console.print(f"saved {' '.join(overrides) or 'the config'} to {path}")


def _print_task_table(console: Console, fr, api) -> None:
    """The stage tasks of a re-run's process-session subflow: ran or cached."""
    children = [c for c in api.child_flow_runs(fr.id) if c.flow_id]  # the process-session run
    t = Table(title=f"{fr.name}: {fr.state.name}" + (f" ({fr.state.message})" if fr.state.message else ""))
    for col in ("flow run", "task", "state"):
        t.add_column(col)
    for child in children:
        for ts in api.task_states(child.id):
            c = _STATE_COLOUR.get(ts.state, "white")
            t.add_row(child.name, ts.name, f"[{c}]{'cached' if ts.state == 'Cached' else ts.state.lower()}[/]")
    console.print(t)


__all__ = ["DEPLOYMENT", "print_prefect_runs", "register"]
