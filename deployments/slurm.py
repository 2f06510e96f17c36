"""Running the stage tasks on a SLURM cluster, through `dask_jobqueue`.

Two ways, both with Dask's own scheduler (nothing home-made):

1. A long-lived cluster that every flow run shares (recommended): start it on
   a login node, and point the service config at its scheduler:

   ```
   python -m deployments.slurm --config infra/slurm/slurm.yaml --jobs 4 --address-file ws/dask-address
   # lab.yaml:  runtime: {dask_address: tcp://<login-node>:8786}
   ```

   Workers are SLURM jobs (`--jobs N`, or `--adapt MIN MAX` to grow and shrink
   with the queue); the process prints the scheduler address and keeps the
   cluster up until interrupted.

2. A cluster per flow run: `slurm_task_runner(...)` is a `DaskTaskRunner`
   that creates a `SLURMCluster` when the flow starts and releases its jobs
   when it ends (`process_session.with_options(task_runner=...)`).

`infra/slurm/slurm.yaml` documents the keyword arguments a lab sets (queue,
account, cores, memory, walltime, job directives, environment set-up).

What `cluster_kwargs` adds to them:

- **TLS** (`security: true`, the default): dask_jobqueue makes temporary
  self-signed credentials (`distributed.Security.temporary()`, in memory),
  the scheduler listens on tls://, and each worker job gets `--tls-ca-file`,
  `--tls-cert`, `--tls-key` pointing at copies dask_jobqueue writes (0600,
  removed when the cluster closes) into `shared_temp_directory`, which must be
  on a filesystem the compute nodes see: the `log_directory` unless the lab
  sets one. The long-lived cluster writes the client's copy to `--tls-dir`
  (`write_client_tls`), for the service config's `runtime.dask_tls`; a cluster
  per flow run hands its credentials to the flow's client itself.
- **Worker lifetime** (`lifetime_args`): `--lifetime` and `--lifetime-stagger`
  from `walltime`, so a worker retires (the scheduler moves its results and
  reruns its tasks elsewhere) before SLURM kills its job; no
  `--lifetime-restart`, which would restart the worker inside the same job,
  minutes before that job ends. The long-lived cluster submits a fresh job
  for each retired worker (`replace_retired`, every `RESCALE_S` seconds); a
  cluster per flow run is adaptive and asks for jobs as its queue needs. A
  lab that sets any lifetime option in `worker_extra_args` keeps its own.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import time
from pathlib import Path
from typing import Any

import yaml

from flows.runtime import TLS_FILES

DEFAULTS: dict[str, Any] = {
    "cores": 4,
    "processes": 1,
    "memory": "16GB",
    "walltime": "04:00:00",
    "worker_extra_args": ["--preload", "deployments.preload"],
    "security": True,
}
"""What a SLURMCluster gets unless the lab's YAML says otherwise."""

LIFETIME_FLAGS = ("--lifetime", "--lifetime-stagger", "--lifetime-restart", "--no-lifetime-restart")
"""`dask worker` options by which a lab's `worker_extra_args` sets the lifetime itself."""

RESCALE_S = 60.0
"""Seconds between two checks of the long-lived cluster for retired workers to replace (`replace_retired`)."""

_WALLTIME = re.compile(r"^(?:(?P<days>\d+)-)?(?P<a>\d+)(?::(?P<b>\d+))?(?::(?P<c>\d+))?$")


def walltime_seconds(walltime: str) -> int:
    """A SLURM time limit in seconds: "MM", "MM:SS", "HH:MM:SS", "D-HH",
    "D-HH:MM" or "D-HH:MM:SS" (sbatch --time)."""
    m = _WALLTIME.match(str(walltime).strip())
    if not m:
        raise ValueError(f"walltime {walltime!r}: not a SLURM time (MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS)")
    days, a, b, c = (int(m[k]) if m[k] is not None else None for k in ("days", "a", "b", "c"))
    if days is None:  # MM | MM:SS | HH:MM:SS
        hms = (0, a, b or 0) if c is None else (a, b, c)
    else:  # D-HH | D-HH:MM | D-HH:MM:SS
        hms = (a, b or 0, c or 0)
    seconds = (days or 0) * 86400 + hms[0] * 3600 + hms[1] * 60 + hms[2]
    if seconds <= 0:
        raise ValueError(f"walltime {walltime!r}: must be longer than 0 s")
    return seconds


def lifetime_args(walltime: str) -> list[str]:
    """`dask worker` options that retire a worker before its job's `walltime`:
    `--lifetime L --lifetime-stagger S` (seconds). Dask retires a worker after
    L +/- S, so the last one leaves at walltime - grace, where grace is 10 % of
    the walltime within [60 s, 15 min] (time to move its results and for the
    job to end); S is 5 % of the walltime, at most 5 min (jobs started
    together do not all retire at once). 8 h: L = 7 h 40 min, S = 5 min."""
    total = walltime_seconds(walltime)
    grace = int(max(60, min(0.1 * total, 900)))
    stagger = int(min(300, 0.05 * total))
    lifetime = total - grace - stagger
    if lifetime <= 0:
        raise ValueError(f"walltime {walltime!r}: too short for a worker to retire before SLURM ends its job "
                         f"(needs more than {grace + stagger} s); set --lifetime in worker_extra_args yourself")
    return ["--lifetime", f"{lifetime}s", "--lifetime-stagger", f"{stagger}s"]


def cluster_kwargs(config: str | Path | None = None, **overrides: Any) -> dict[str, Any]:
    """SLURMCluster keyword arguments: DEFAULTS, then the YAML file's
    `cluster:` mapping, then `overrides`; then the worker lifetime from the
    walltime and, with TLS, the `shared_temp_directory` (module docstring).
    `security: false` (or null) turns TLS off."""
    kw = dict(DEFAULTS)
    source = str(config) if config is not None else "deployments.slurm.DEFAULTS"
    if config is not None:
        data = yaml.safe_load(Path(config).read_text(encoding="utf-8")) or {}
        cluster = data.get("cluster", {})
        if not isinstance(cluster, dict):
            raise ValueError(f"{config}: 'cluster' must be a mapping of SLURMCluster arguments")
        kw.update(cluster)
    kw.update(overrides)
    if not kw.get("security"):
        kw.pop("security", None)  # dask_jobqueue would still switch to tls:// for any value but None
    elif kw.get("shared_temp_directory") is None and kw.get("log_directory"):
        kw["shared_temp_directory"] = kw["log_directory"]
    extra = [str(a) for a in kw.get("worker_extra_args") or []]
    if kw.get("walltime") and not any(a.split("=")[0] in LIFETIME_FLAGS for a in extra):
        try:
            extra += lifetime_args(kw["walltime"])
        except ValueError as exc:
            raise ValueError(f"{source}: cluster.{exc}") from None
    kw["worker_extra_args"] = extra
    return kw


def _shared_dirs(kw: dict[str, Any]) -> None:
    """Create the folder dask_jobqueue writes the workers' credentials to
    (before it writes them: it creates `log_directory` only later)."""
    if kw.get("security") and kw.get("shared_temp_directory"):
        Path(os.path.expandvars(str(kw["shared_temp_directory"]))).expanduser().mkdir(parents=True, exist_ok=True)


def slurm_cluster(config: str | Path | None = None, **overrides: Any):
    """A `dask_jobqueue.SLURMCluster` (starts its scheduler here; submits no
    job until scaled)."""
    from dask_jobqueue import SLURMCluster

    kw = cluster_kwargs(config, **overrides)
    _shared_dirs(kw)
    return SLURMCluster(**kw)


def slurm_task_runner(config: str | Path | None = None, adapt: tuple[int, int] | None = (1, 8), **overrides: Any):
    """A DaskTaskRunner that runs a flow's tasks on a SLURMCluster of its own
    (over TLS unless `security: false`: the flow's client takes the cluster's
    credentials). Creates the workers' credential folder now, in the process
    that will start the cluster."""
    from prefect_dask import DaskTaskRunner

    kw = cluster_kwargs(config, **overrides)
    _shared_dirs(kw)
    return DaskTaskRunner(cluster_class="dask_jobqueue.SLURMCluster", cluster_kwargs=kw,
                          adapt_kwargs={"minimum": adapt[0], "maximum": adapt[1]} if adapt else None)


def write_client_tls(security, folder: str | Path) -> Path:
    """Write the client credentials of `security` (a `distributed.Security`
    holding PEM text, as `Security.temporary()` makes) into `folder` as
    `TLS_FILES` (ca.pem, cert.pem, key.pem), the folder 0700 and the files
    0600, for `runtime.dask_tls`. Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    tls = security.get_tls_config_for_role("client")
    pem = {"tls_ca_file": tls["ca_file"], "tls_client_cert": tls["cert"], "tls_client_key": tls["key"]}
    for name, file in TLS_FILES.items():
        value = pem[name]
        if not value:
            raise ValueError(f"the cluster's security has no {name}: no TLS credentials to write")
        text = value if "\n" in value else Path(value).read_text(encoding="utf-8")  # PEM text, or a file path
        path = folder / file
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        path.chmod(0o600)
    return folder


def publish(cluster, address_file: Path | None, tls_dir: Path | None) -> None:
    """Write what a flow host needs to reach `cluster`: its scheduler address
    to `address_file` and, for a tls:// scheduler, the client credentials to
    `tls_dir` (default: `dask-tls` beside `address_file`; `write_client_tls`)."""
    address = cluster.scheduler_address
    if address.startswith("tls://"):
        if tls_dir is None and address_file is None:
            raise SystemExit("the scheduler uses TLS: give --tls-dir (or --address-file) so that clients get its "
                             "credentials, or set `security: false` in the cluster config")
        folder = write_client_tls(cluster.security, tls_dir or address_file.parent / "dask-tls")
        print(f"TLS client credentials in {folder} (runtime.dask_tls)", flush=True)
    if address_file is not None:
        address_file.parent.mkdir(parents=True, exist_ok=True)
        address_file.write_text(address + "\n")


def replace_retired(cluster) -> None:
    """Submit a job again for every planned worker that left (its lifetime
    reached, or SLURM ended its job): rescaling to the planned number of jobs
    reopens the specs whose workers are gone; adaptive scaling alone keeps the
    plan while it is the same size, and would not. Works for one worker
    process per job (`processes: 1`): the workers of a multi-process job are
    named apart from their job, and dask_jobqueue never sees them leave
    (dask/dask-jobqueue#611).

    A job whose submission failed (sbatch refused it, or its worker died
    before it registered) stays in the cluster's jobs, never started, and
    would hold its place in the plan for good: it is dropped first
    (`drop_unstarted_jobs`), so the same rescale submits it again."""
    drop_unstarted_jobs(cluster)
    cluster.scale(jobs=len(cluster.worker_spec))


def unstarted_jobs(cluster) -> list[str]:
    """The names of the cluster's jobs whose start failed: still in Dask's
    "created" state (a `SpecCluster` adds a job to `cluster.workers` only once
    its start returned, so none of them is starting)."""
    from distributed.core import Status

    return [name for name, job in list(cluster.workers.items()) if getattr(job, "status", None) == Status.created]


def drop_unstarted_jobs(cluster) -> list[str]:
    """Forget the jobs whose start failed (`unstarted_jobs`): out of the
    cluster's jobs, marked failed (what closing the cluster expects of a job
    it created), their planned specs kept for the next rescale. Returns their
    names."""
    from distributed.core import Status

    names = unstarted_jobs(cluster)
    for name in names:
        job = cluster.workers.pop(name, None)
        if job is not None:
            job.status = Status.failed
    return names


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.slurm", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="YAML with a 'cluster:' mapping of SLURMCluster arguments")
    p.add_argument("--jobs", type=int, default=2, help="SLURM worker jobs to keep (ignored with --adapt)")
    p.add_argument("--adapt", type=int, nargs=2, metavar=("MIN", "MAX"), help="adaptive scaling between MIN and MAX jobs")
    p.add_argument("--address-file", type=Path, help="write the scheduler address here")
    p.add_argument("--tls-dir", type=Path, help="write the client's TLS credentials (ca.pem, cert.pem, key.pem) here, "
                   "for runtime.dask_tls; default: dask-tls beside --address-file")
    p.add_argument("--print-job-script", action="store_true", help="print the sbatch script and exit")
    a = p.parse_args(argv)
    with slurm_cluster(a.config) as cluster:
        if a.print_job_script:
            print(cluster.job_script())
            return 0
        publish(cluster, a.address_file, a.tls_dir)
        if a.adapt:
            cluster.adapt(minimum_jobs=a.adapt[0], maximum_jobs=a.adapt[1])
        else:
            cluster.scale(jobs=a.jobs)
        print(f"Dask scheduler {cluster.scheduler_address}  dashboard {cluster.dashboard_link}", flush=True)
        stop = []
        signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        last = time.monotonic()
        try:
            while not stop:
                time.sleep(5)
                if time.monotonic() - last >= RESCALE_S:
                    replace_retired(cluster)
                    last = time.monotonic()
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
