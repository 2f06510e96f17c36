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
"""

from __future__ import annotations

import argparse
import signal
import time
from pathlib import Path
from typing import Any

import yaml

DEFAULTS: dict[str, Any] = {
    "cores": 4,
    "processes": 1,
    "memory": "16GB",
    "walltime": "04:00:00",
    "worker_extra_args": ["--preload", "deployments.preload"],
}
"""What a SLURMCluster gets unless the lab's YAML says otherwise."""


def cluster_kwargs(config: str | Path | None = None, **overrides: Any) -> dict[str, Any]:
    """SLURMCluster keyword arguments: DEFAULTS, then the YAML file's
    `cluster:` mapping, then `overrides`."""
    kw = dict(DEFAULTS)
    if config is not None:
        data = yaml.safe_load(Path(config).read_text(encoding="utf-8")) or {}
        cluster = data.get("cluster", {})
        if not isinstance(cluster, dict):
            raise ValueError(f"{config}: 'cluster' must be a mapping of SLURMCluster arguments")
        kw.update(cluster)
    kw.update(overrides)
    return kw


def slurm_cluster(config: str | Path | None = None, **overrides: Any):
    """A `dask_jobqueue.SLURMCluster` (starts its scheduler here; submits no
    job until scaled)."""
    from dask_jobqueue import SLURMCluster

    return SLURMCluster(**cluster_kwargs(config, **overrides))


def slurm_task_runner(config: str | Path | None = None, adapt: tuple[int, int] | None = (1, 8), **overrides: Any):
    """A DaskTaskRunner that runs a flow's tasks on a SLURMCluster of its own."""
    from prefect_dask import DaskTaskRunner

    return DaskTaskRunner(cluster_class="dask_jobqueue.SLURMCluster", cluster_kwargs=cluster_kwargs(config, **overrides),
                          adapt_kwargs={"minimum": adapt[0], "maximum": adapt[1]} if adapt else None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.slurm", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="YAML with a 'cluster:' mapping of SLURMCluster arguments")
    p.add_argument("--jobs", type=int, default=2, help="SLURM worker jobs to keep (ignored with --adapt)")
    p.add_argument("--adapt", type=int, nargs=2, metavar=("MIN", "MAX"), help="adaptive scaling between MIN and MAX jobs")
    p.add_argument("--address-file", type=Path, help="write the scheduler address here")
    p.add_argument("--print-job-script", action="store_true", help="print the sbatch script and exit")
    a = p.parse_args(argv)
    with slurm_cluster(a.config) as cluster:
        if a.print_job_script:
            print(cluster.job_script())
            return 0
        if a.adapt:
            cluster.adapt(minimum_jobs=a.adapt[0], maximum_jobs=a.adapt[1])
        else:
            cluster.scale(jobs=a.jobs)
        print(f"Dask scheduler {cluster.scheduler_address}  dashboard {cluster.dashboard_link}", flush=True)
        if a.address_file:
            a.address_file.write_text(cluster.scheduler_address + "\n")
        stop = []
        signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        try:
            while not stop:
                time.sleep(5)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
