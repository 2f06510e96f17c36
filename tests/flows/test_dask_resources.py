"""Where the stage tasks run on a Dask cluster (flows/runtime.py, tasks/stages.py):
the fitting stages ask for the GPU resource only with `runtime.device: cuda`,
torch threads are sized on the worker a task runs on, and the flow's client
reaches a tls:// scheduler with the credentials of `runtime.dask_tls`.

Real in-process Dask clusters on 127.0.0.1 and small Prefect tasks; no stage
algorithm runs. The GPU is only a resource label: no GPU is needed.
"""

from __future__ import annotations

import os

import pytest

from egopressure.config import ConfigError, RuntimeConfig
from egopressure.stages.registry import STAGES
from flows.runtime import GPU_RESOURCE, client_security, make_task_runner, stage_annotations, submit_stage
from services import refuses

DEVICE_STAGES = [n for n, e in STAGES.items() if e.device]
OTHER_STAGES = [n for n, e in STAGES.items() if not e.device]
CORES = len(os.sched_getaffinity(0))


def test_only_fitting_stages_ask_for_the_gpu_and_only_with_cuda():
    assert DEVICE_STAGES and OTHER_STAGES
    for name, entry in STAGES.items():
        cuda = stage_annotations(entry, RuntimeConfig(device="cuda"))
        assert cuda == ({"resources": {GPU_RESOURCE: 1}} if entry.device else {}), name
        assert stage_annotations(entry, RuntimeConfig(device="cpu")) == {}, name
        assert stage_annotations(entry, RuntimeConfig(device="auto")) == {}, name


def test_a_local_cluster_for_cuda_labels_every_task_slot():
    cuda = make_task_runner(RuntimeConfig(device="cuda", threads_per_worker=3, processes=False))
    assert cuda.cluster_kwargs["resources"] == {GPU_RESOURCE: 3}
    for device in ("cpu", "auto"):
        assert "resources" not in make_task_runner(RuntimeConfig(device=device, processes=False)).cluster_kwargs


def _two_workers():
    """An in-process cluster: worker "cpu" without resources, worker "gpu" with GPU=1."""
    from distributed import Scheduler, SpecCluster, Worker

    return SpecCluster(scheduler={"cls": Scheduler, "options": {"dashboard_address": None}},
                       workers={"cpu": {"cls": Worker, "options": {"nthreads": 1}},
                                "gpu": {"cls": Worker, "options": {"nthreads": 1, "resources": {GPU_RESOURCE: 1}}}})


def _placement(stage: str) -> dict:
    """Inside a task: the worker running it and the resources its Dask task asked for."""
    from distributed import get_worker

    w = get_worker()
    ts = w.state.tasks[w.get_current_task()]
    return {"stage": stage, "worker": w.name, "resources": dict(ts.resource_restrictions or {})}


@pytest.mark.services
@pytest.mark.parametrize("device", ["cuda", "cpu"])
def test_fitting_stages_run_on_the_gpu_worker_with_cuda_only(prefect_server, device):
    from prefect import flow, task
    from prefect_dask import DaskTaskRunner

    placement = task(_placement, name="placement")
    rt = RuntimeConfig(device=device)
    stages = [*DEVICE_STAGES, *OTHER_STAGES]

    with _two_workers() as cluster:
        @flow(task_runner=DaskTaskRunner(address=cluster.scheduler_address))
        def place() -> list[dict]:
            futures = [submit_stage(placement.with_options(task_run_name=f"{s}-{i}"), STAGES[s], rt, stage=s)
                       for i, s in enumerate(stages)]
            return [f.result() for f in futures]

        rows = place()
    assert len(rows) == len(stages)
    for row in rows:
        fitting = STAGES[row["stage"]].device
        if device == "cuda" and fitting:
            assert row["resources"] == {GPU_RESOURCE: 1} and row["worker"] == "gpu", row
        else:
            assert row["resources"] == {}, row  # nothing requested: any worker may run it


def _threads_on_worker(explicit: int | None = None, host: int | None = None) -> tuple[int | None, int]:
    """Inside a Dask task: what `_set_torch_threads` chose, and torch's count after it (restored)."""
    import torch

    from tasks.stages import _set_torch_threads

    before = torch.get_num_threads()
    try:
        chosen = _set_torch_threads(explicit, host)
        return chosen, torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("nthreads", [(1,), (1, 1), (2, 1, 1)])
def test_torch_threads_are_the_workers_share_of_the_cores_in_process(nthreads):
    """In-process cluster: every worker shares this process, so the slots of all of them split its cores."""
    from distributed import Client, Scheduler, SpecCluster, Worker

    workers = {f"w{i}": {"cls": Worker, "options": {"nthreads": n}} for i, n in enumerate(nthreads)}
    with SpecCluster(scheduler={"cls": Scheduler, "options": {"dashboard_address": None}}, workers=workers) as cluster, \
            Client(cluster) as client:
        client.wait_for_workers(len(nthreads))
        results = [client.submit(_threads_on_worker, host=99, workers=[addr], pure=False).result()
                   for addr in client.scheduler_info()["workers"]]
        explicit = client.submit(_threads_on_worker, 3, 99, pure=False).result()
    expected = max(1, CORES // sum(nthreads))
    assert results == [(expected, expected)] * len(nthreads)
    assert explicit == (3, 3)  # runtime.torch_threads wins over the worker's share


def test_torch_threads_outside_a_worker_follow_the_flow_hosts_rule():
    from flows.runtime import torch_threads

    assert _threads_on_worker(None, 3) == (3, 3)
    assert _threads_on_worker(2, 3) == (2, 2)
    assert _threads_on_worker(None, None)[0] is None
    assert torch_threads(RuntimeConfig(n_workers=2)) == max(1, (os.cpu_count() or 1) // 2)
    assert torch_threads(RuntimeConfig(torch_threads=5)) == 5


@pytest.mark.services
@pytest.mark.slow
def test_worker_processes_of_one_host_split_its_cores():
    """`dask worker --nworkers 2 --nthreads 1` (make serve): two processes, one slot each, one host."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.wait_for_workers(2)
        results = [client.submit(_threads_on_worker, workers=[addr], pure=False).result()
                   for addr in client.scheduler_info()["workers"]]
    expected = max(1, CORES // 2)
    assert results == [(expected, expected)] * 2


def _tls_files(folder):
    """Temporary self-signed credentials written as a `runtime.dask_tls` folder; the
    Security of a cluster (scheduler, workers, and the cluster object's own
    client connection) that uses the same files."""
    from distributed import Security

    from deployments.slurm import write_client_tls

    write_client_tls(Security.temporary(), folder)
    ca, cert, key = (str(folder / f) for f in ("ca.pem", "cert.pem", "key.pem"))
    return Security(require_encryption=True, tls_ca_file=ca, tls_scheduler_cert=cert, tls_scheduler_key=key,
                    tls_worker_cert=cert, tls_worker_key=key, tls_client_cert=cert, tls_client_key=key)


def test_tls_settings_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="runtime.dask_tls"):
        client_security(RuntimeConfig(dask_address="tls://127.0.0.1:8786"))
    with pytest.raises(ConfigError, match="not a tls:// address"):
        client_security(RuntimeConfig(dask_address="tcp://127.0.0.1:8786", dask_tls=str(tmp_path)))
    with pytest.raises(ConfigError, match="ca.pem: no such file"):
        client_security(RuntimeConfig(dask_address="tls://127.0.0.1:8786", dask_tls=str(tmp_path)))
    assert client_security(RuntimeConfig(dask_address="tcp://127.0.0.1:8786")) is None
    _tls_files(tmp_path / "tls")
    sec = client_security(RuntimeConfig(dask_address="tls://h:1", dask_tls=str(tmp_path / "tls")))
    assert sec == {"require_encryption": True, "tls_ca_file": str(tmp_path / "tls" / "ca.pem"),
                   "tls_client_cert": str(tmp_path / "tls" / "cert.pem"),
                   "tls_client_key": str(tmp_path / "tls" / "key.pem")}
    assert oct((tmp_path / "tls" / "key.pem").stat().st_mode & 0o777) == "0o600"


@pytest.mark.services
def test_a_flow_runs_its_tasks_on_a_tls_scheduler(prefect_server, tmp_path):
    from distributed import LocalCluster, Security
    from prefect import flow, task

    security = _tls_files(tmp_path / "tls")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls://", host="127.0.0.1",
                      security=security, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        for other in (Security(), Security.temporary()):  # no credentials; credentials of another CA
            assert refuses(address, other)
        assert not refuses(address, Security(**client_security(RuntimeConfig(dask_address=address,
                                                                             dask_tls=str(tmp_path / "tls")))))

        @task
        def where() -> str:
            from distributed import get_worker

            return get_worker().address

        runner = make_task_runner(RuntimeConfig(dask_address=address, dask_tls=str(tmp_path / "tls")))

        @flow(task_runner=runner)
        def over_tls() -> list[str]:
            return [f.result() for f in [where.submit() for _ in range(2)]]

        assert over_tls() == [cluster.workers[0].address] * 2
