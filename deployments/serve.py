"""Serve the four service deployments from one process (Prefect runners, as
`serve()` does): no work pool, no worker; the process polls the Prefect API
for scheduled and triggered runs and executes each in a subprocess. The
inbox watcher has a runner of its own (one scan at a time); process-session,
rerun-session and backfill share the other (`--limit` runs at a time).

process-session carries a deployment concurrency limit (`--max-runs`,
collision strategy ENQUEUE): the server lets at most that many of its runs
be Pending or Running at once, wherever they come from (inbox, trigger,
backfill); the others wait as Scheduled ("AwaitingConcurrencySlot") and
start when a slot frees. It also carries the trigger on
`egopressure.session.complete` (`deployments.watcher.session_complete_trigger`),
and this process runs the inbox observer that emits it (`--no-events`: the
60 s scan alone). The scan stays the fallback; a late event for a session the
fallback already started ends as a Cancelled duplicate (`flows.intake`).

```
PREFECT_API_URL=http://127.0.0.1:4200/api MLFLOW_TRACKING_URI=http://127.0.0.1:5000 \
    egopressure serve --inbox /data/inbox --workspace /data/ws --config lab.yaml --interval 60
```

The same deployments for a work pool and `prefect worker start` are in
`prefect.yaml` (docs/operations.md has both).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path

from deployments.names import CONFIG_ENV, DEPLOYMENT
from egopressure.config import config_to_yaml, load_config


@dataclass
class ServiceSettings:
    """What the service needs to know; everything else is in the config."""

    inbox: Path
    workspace: Path
    config: Path | None = None
    """Service config YAML (`runtime.dask_address`, stage configs)."""
    overrides: list[str] = field(default_factory=list)
    """`stage.key=value` overrides on top of `config`."""
    interval_s: float = 60.0
    """Inbox scan interval."""
    settle_s: float = 10.0
    """A session's files must be unchanged this long before it is started."""
    limit: int = 4
    """Session, re-run and backfill runs this process executes at once (the
    watcher has its own slot); a backfill holds one while its runs go, so keep
    it above `max_runs` + 1."""
    max_runs: int = 2
    """process-session runs at once, server-wide: the deployment's concurrency
    limit (collision strategy ENQUEUE: further runs wait as Scheduled)."""
    events: bool = True
    """Run the inbox observer (watchdog) that announces complete sessions as
    `egopressure.session.complete` events, and the deployment trigger on them;
    False (`--no-events`): the polling scan alone."""

    def __post_init__(self) -> None:
        if int(self.max_runs) < 1:
            raise ValueError(f"--max-runs (ServiceSettings.max_runs) must be at least 1, got {self.max_runs}")
        if int(self.limit) < 1:
            raise ValueError(f"--limit (ServiceSettings.limit) must be at least 1, got {self.limit}")


def resolved_config_path(s: ServiceSettings) -> Path:
    """Write the resolved service config into the workspace (so every flow
    run subprocess, and a later `egopressure rerun`, reads the same one) and
    return its path. Without `--config`, the workspace's own service config
    (with the overrides `rerun --save` / `backfill --save` kept there) is the
    base, not the defaults."""
    path = Path(s.workspace).resolve() / "service-config.yaml"
    cfg = load_config(s.config if s.config is not None or not path.is_file() else path, s.overrides)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(config_to_yaml(cfg), encoding="utf-8")
    tmp.replace(path)
    return path


ENTRYPOINTS = {
    "inbox-watcher": "deployments.watcher.inbox_watcher",
    "process-session": "deployments.service_flows.process_session_service",
    "rerun-session": "deployments.service_flows.rerun_session",
    "backfill": "deployments.service_flows.backfill",
}
"""Module-path entrypoints (also in prefect.yaml): each flow run subprocess
imports its flow from here, so `process-session` gets the service's task
runner, which a file-path entrypoint of the bare flow would not."""


def process_session_options(s: ServiceSettings) -> dict:
    """The concurrency limit and trigger of the process-session deployment,
    as keyword arguments of `RunnerDeployment.from_entrypoint` /
    `flow.to_deployment` (prefect.yaml spells out the same)."""
    from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy

    from deployments.watcher import session_complete_trigger

    return {"concurrency_limit": ConcurrencyLimitConfig(limit=int(s.max_runs),
                                                        collision_strategy=ConcurrencyLimitStrategy.ENQUEUE),
            "triggers": [session_complete_trigger(s.workspace)] if s.events else []}


def start_intake(s: ServiceSettings):
    """Start the inbox observer (`deployments.watcher.InboxObserver`) of the
    settings, None if `events` is off. The caller stops it."""
    if not s.events:
        return None
    from deployments.watcher import InboxObserver

    return InboxObserver(s.inbox, s.workspace, s.settle_s).start()


def build_deployments(s: ServiceSettings) -> tuple[list, list]:
    """The RunnerDeployments (see `deployments.service_flows`): the watcher,
    and the three that process sessions."""
    from prefect.deployments.runner import RunnerDeployment

    inbox, ws = str(Path(s.inbox).resolve()), str(Path(s.workspace).resolve())
    # No config parameter: every run reads the service config file ($EGOPRESSURE_CONFIG, the workspace's
    # service-config.yaml) when it starts, so what `--save` persists there reaches the next inbox session.
    common = {"workspace": ws}
    spec = {
        "inbox-watcher": dict(interval=s.interval_s, paused=False,
                              parameters={"inbox": inbox, **common, "settle_seconds": s.settle_s},
                              description=f"every {s.interval_s:g} s: one process-session run per new complete "
                                          f"session in {inbox}"),
        "process-session": dict(parameters=common, **process_session_options(s),
                                description=f"process one raw session into the workspace store, at most "
                                            f"{s.max_runs} at once (further runs wait)"),
        "rerun-session": dict(parameters=common,
                              description="re-process a session with --set overrides; only changed stages run"),
        "backfill": dict(parameters=common,
                         description="re-process every session of the workspace with a new config version"),
    }
    deps = {name: RunnerDeployment.from_entrypoint(ENTRYPOINTS[name], DEPLOYMENT, tags=["egopressure"], **kw)
            for name, kw in spec.items()}
    return [deps["inbox-watcher"]], [deps[n] for n in ("process-session", "rerun-session", "backfill")]


async def _serve(watch: list, work: list, limit: int) -> None:
    """Two runners in one process: the watcher's, one run at a time, and the
    sessions', `limit` at a time. A slow scan therefore never takes a slot
    from processing, and a session run never queues behind late scans (a
    runner starts due runs oldest first)."""
    import asyncio

    from prefect.runner import Runner

    scans = Runner(name="egopressure-watcher", limit=1)
    runs = Runner(name="egopressure-runs", limit=limit)
    for d in watch:
        await scans.add_deployment(d)
    for d in work:
        await runs.add_deployment(d)
    try:  # Prefect's own banner (a private helper: fall back to a plain one)
        from prefect.flows import _display_serve_start_message

        _display_serve_start_message(*watch, *work)
    except ImportError:
        names = ", ".join(f"{d.flow_name}/{d.name}" for d in (*watch, *work))
        print(f"Your deployments are being served and polling for scheduled runs: {names}", flush=True)
    await asyncio.gather(scans.start(), runs.start())


def serve_forever(s: ServiceSettings) -> None:
    """Resolve the config, then serve the deployments until interrupted."""
    import asyncio

    # Set before deployments.service_flows is imported: its process_session_service
    # binds the task runner of this config.
    os.environ[CONFIG_ENV] = str(resolved_config_path(s))
    Path(s.inbox).mkdir(parents=True, exist_ok=True)
    watch, work = build_deployments(s)
    observer = start_intake(s)
    try:
        asyncio.run(_serve(watch, work, s.limit))
    except KeyboardInterrupt:
        pass
    finally:
        if observer is not None:
            observer.stop()


def parse_args(argv: list[str] | None = None) -> ServiceSettings:
    p = argparse.ArgumentParser(prog="python -m deployments.serve", description=__doc__.split("\n")[0])
    p.add_argument("--inbox", type=Path, required=True)
    p.add_argument("--workspace", type=Path, required=True)
    p.add_argument("--config", type=Path)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--interval", type=float, default=60.0)
    p.add_argument("--settle", type=float, default=10.0)
    p.add_argument("--limit", type=int, default=4, help="runs this process executes at once (default 4)")
    p.add_argument("--max-runs", type=int, default=2,
                   help="process-session runs at once, server-wide (the deployment's concurrency limit; default 2)")
    p.add_argument("--events", dest="events", action=argparse.BooleanOptionalAction, default=True,
                   help="run the inbox observer and the event trigger beside the polling scan (default); "
                        "--no-events: the scan alone")
    a = p.parse_args(argv)
    try:
        return ServiceSettings(a.inbox, a.workspace, a.config, a.overrides, a.interval, a.settle, a.limit,
                               a.max_runs, a.events)
    except ValueError as exc:
        p.error(str(exc))


if __name__ == "__main__":
    serve_forever(parse_args())
