"""The SLURM cluster of deployments/slurm.py without SLURM: the worker lifetime
derived from the walltime, the job script dask_jobqueue builds (TLS options,
lifetime options), and a real TLS connection to its scheduler on 127.0.0.1 with
the client credentials `publish` writes. No job is ever submitted."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from deployments.slurm import cluster_kwargs, lifetime_args, publish, slurm_cluster, walltime_seconds
from egopressure.config import RuntimeConfig
from flows.runtime import client_security
from services import refuses

ROOT = Path(__file__).resolve().parents[2]
LAB_YAML = ROOT / "infra" / "slurm" / "slurm.yaml"
LOCAL = {"interface": None, "scheduler_options": {"host": "127.0.0.1", "port": 0, "dashboard_address": None}}


@pytest.mark.parametrize("walltime, seconds", [
    ("30", 1800), ("30:15", 1815), ("08:00:00", 28800), ("1-00", 86400), ("2-03:04", 183840),
    ("1-02:03:04", 93784), (45, 2700)])
def test_walltime_seconds_reads_every_sbatch_time_format(walltime, seconds):
    assert walltime_seconds(walltime) == seconds


@pytest.mark.parametrize("bad", ["8h", "", "1:2:3:4", "00:00:00", "-5"])
def test_a_bad_walltime_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="walltime"):
        walltime_seconds(bad)


def _seconds(arg: str) -> int:
    assert arg.endswith("s")
    return int(arg[:-1])


@pytest.mark.parametrize("walltime", ["00:05:00", "00:30:00", "04:00:00", "08:00:00", "3-00:00:00"])
def test_every_worker_retires_before_its_job_ends(walltime):
    args = lifetime_args(walltime)
    assert args[0] == "--lifetime" and args[2] == "--lifetime-stagger" and len(args) == 4
    lifetime, stagger = _seconds(args[1]), _seconds(args[3])
    total = walltime_seconds(walltime)
    assert stagger > 0 and lifetime - stagger > total / 2  # staggered, and not retired absurdly early
    assert lifetime + stagger <= total - 60  # the latest retirement leaves at least a minute before SLURM kills


def test_eight_hours_give_7h40_with_a_5_minute_stagger():
    assert lifetime_args("08:00:00") == ["--lifetime", "27600s", "--lifetime-stagger", "300s"]


def test_a_walltime_too_short_to_retire_is_an_error_naming_the_file(tmp_path):
    cfg = tmp_path / "lab.yaml"
    cfg.write_text(yaml.safe_dump({"cluster": {"walltime": "00:01:00"}}))
    with pytest.raises(ValueError, match=r"lab.yaml: cluster.walltime '00:01:00': too short"):
        cluster_kwargs(cfg)


def test_cluster_kwargs_add_the_lifetime_and_tls_unless_the_lab_sets_them(tmp_path):
    kw = cluster_kwargs(LAB_YAML)
    extra = kw["worker_extra_args"]
    assert extra[:4] == ["--preload", "deployments.preload", "--resources", "GPU=1"]  # the lab's own, first
    assert extra[4:] == lifetime_args(yaml.safe_load(LAB_YAML.read_text())["cluster"]["walltime"])
    assert "--lifetime-restart" not in extra  # a restart would land in the same, ending job
    assert kw["security"] is True and kw["shared_temp_directory"] == kw["log_directory"]

    own = tmp_path / "own.yaml"
    own.write_text(yaml.safe_dump({"cluster": {"walltime": "08:00:00", "security": False,
                                               "worker_extra_args": ["--lifetime=2h"]}}))
    kw = cluster_kwargs(own)
    assert kw["worker_extra_args"] == ["--lifetime=2h"]  # the lab's lifetime, nothing added
    assert "security" not in kw and "shared_temp_directory" not in kw  # plain tcp://


def test_job_script_has_tls_and_lifetime_options(tmp_path):
    logs = tmp_path / "logs"
    with slurm_cluster(LAB_YAML, log_directory=str(logs), **LOCAL) as cluster:
        script = cluster.job_script()
        address = cluster.scheduler_address
        assert len(cluster.workers) == 0  # never scaled: nothing submitted
        worker_files = sorted(p.name for p in logs.iterdir())
    assert address.startswith("tls://127.0.0.1:")
    command = next(line for line in script.splitlines() if "distributed.cli.dask_worker" in line)
    assert command.split()[3] == address
    assert "--protocol tls://" in command
    for flag in ("--tls-ca-file", "--tls-cert", "--tls-key"):
        path = command.split(flag + " ")[1].split()[0]
        assert Path(path).parent == logs and Path(path).name in worker_files  # on the shared log folder
    assert " --lifetime 27600s --lifetime-stagger 300s" in command and "--lifetime-restart" not in command
    assert "--resources GPU=1" in command and "#SBATCH -t 08:00:00" in script


def test_job_script_without_tls_is_plain_tcp(tmp_path):
    with slurm_cluster(LAB_YAML, log_directory=str(tmp_path / "logs"), security=False, **LOCAL) as cluster:
        script = cluster.job_script()
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    assert "--tls-" not in script and "--lifetime 27600s" in script


def test_published_credentials_reach_the_tls_scheduler(tmp_path):
    """The long-lived cluster's scheduler (here, on 127.0.0.1) accepts a client
    with the credentials `publish` wrote for runtime.dask_tls, and refuses one without."""
    from distributed import Security

    address_file = tmp_path / "ws" / "dask-address"
    with slurm_cluster(LAB_YAML, log_directory=str(tmp_path / "logs"), **LOCAL) as cluster:
        publish(cluster, address_file, None)
        address = address_file.read_text().strip()
        assert address == cluster.scheduler_address and address.startswith("tls://")
        tls = address_file.parent / "dask-tls"
        assert sorted(p.name for p in tls.iterdir()) == ["ca.pem", "cert.pem", "key.pem"]
        assert {oct(p.stat().st_mode & 0o777) for p in tls.iterdir()} == {"0o600"}
        assert oct(tls.stat().st_mode & 0o777) == "0o700"
        sec = client_security(RuntimeConfig(dask_address=address, dask_tls=str(tls)))
        assert not refuses(address, Security(**sec))
        for other in (Security(), Security.temporary()):  # no credentials; credentials of another CA
            assert refuses(address, other)


def test_publish_refuses_tls_without_a_place_for_the_credentials(tmp_path):
    with slurm_cluster(LAB_YAML, log_directory=str(tmp_path / "logs"), **LOCAL) as cluster:
        with pytest.raises(SystemExit, match="--tls-dir"):
            publish(cluster, None, None)
        publish(cluster, None, tmp_path / "creds")  # an explicit folder, no address file
    assert (tmp_path / "creds" / "key.pem").is_file()


def test_print_job_script_from_the_command_line(tmp_path, capsys):
    from deployments import slurm

    cfg = tmp_path / "lab.yaml"
    data = yaml.safe_load(LAB_YAML.read_text())
    data["cluster"].update(log_directory=str(tmp_path / "logs"), **LOCAL)
    cfg.write_text(yaml.safe_dump(data))
    assert slurm.main(["--config", str(cfg), "--print-job-script"]) == 0
    out = capsys.readouterr().out
    assert "--tls-ca-file" in out and "--lifetime 27600s" in out


@pytest.mark.services
def test_a_retired_worker_is_replaced_by_a_new_job():
    """dask_jobqueue's LocalCluster runs the job script as a local process instead of
    sbatch: a worker with a 10 s lifetime retires, and `replace_retired` starts its job
    again (without it the cluster would stay empty: the plan does not change). A
    replacement whose worker dies before registering is submitted again on a later
    call (`unstarted_jobs`)."""
    import time

    import dask
    from dask_jobqueue.local import LocalCluster

    from deployments.slurm import replace_retired

    with dask.config.set({"distributed.deploy.lost-worker-timeout": "1s"}), \
            LocalCluster(cores=1, processes=1, memory="1GB", interface=None,
                         worker_extra_args=["--lifetime", "10s", "--lifetime-stagger", "0s"],
                         scheduler_options={"host": "127.0.0.1", "dashboard_address": None}) as cluster:
        cluster.scale(jobs=1)
        addresses: set[str] = set()
        deadline = time.monotonic() + 120
        while len(addresses) < 2 and time.monotonic() < deadline:
            workers = dict(cluster.scheduler.workers)  # the in-process scheduler's own (scheduler_info lags)
            addresses |= set(workers)
            names = {w.name for w in workers.values()}
            if addresses:
                replace_retired(cluster)
            time.sleep(0.5)
        _close_cleanly(cluster)
    assert len(addresses) >= 2, "the retired worker was not replaced"
    assert names <= {"LocalCluster-0"}  # the same planned job, submitted again


def _close_cleanly(cluster, timeout_s: float = 30) -> None:
    """Wait for a submission in flight (the cluster holds its lock while it
    starts jobs), and drop a job whose start failed: dask_jobqueue's LocalJob
    cannot close a job without a pid (int(None))."""
    import time

    from deployments.slurm import drop_unstarted_jobs

    settle = time.monotonic() + timeout_s
    while time.monotonic() < settle and (cluster._lock.locked() or any(
            getattr(job, "job_id", 0) is None for job in cluster.workers.values())):
        drop_unstarted_jobs(cluster)
        time.sleep(0.2)
    drop_unstarted_jobs(cluster)


@pytest.mark.services
def test_a_job_that_failed_to_start_is_submitted_again(tmp_path):
    """A submission that fails (here the job's python does not exist, so its
    worker never registers) leaves dask_jobqueue a job that never started;
    a plain rescale keeps it for good, `replace_retired` drops it and submits
    the planned job again (a new job: here it fails the same way, the cause
    is still there). No worker ever starts, so nothing is left running (the
    lifetime test above has a resubmitted job's worker register)."""
    import time

    from distributed.core import Status
    from dask_jobqueue.local import LocalCluster

    from deployments.slurm import drop_unstarted_jobs, replace_retired, unstarted_jobs

    def wait_unstarted(timeout_s: float = 60):
        deadline = time.monotonic() + timeout_s
        while not unstarted_jobs(cluster) and time.monotonic() < deadline:
            time.sleep(0.2)
        return unstarted_jobs(cluster)

    with LocalCluster(cores=1, processes=1, memory="1GB", interface=None, python=str(tmp_path / "no-python"),
                      scheduler_options={"host": "127.0.0.1", "dashboard_address": None}) as cluster:
        cluster.scale(jobs=1)
        assert wait_unstarted() == ["LocalCluster-0"]
        first = cluster.workers["LocalCluster-0"]
        cluster.scale(jobs=1)  # a plain rescale keeps the failed job: nothing is submitted
        time.sleep(1)
        assert cluster.workers.get("LocalCluster-0") is first
        replace_retired(cluster)
        assert first.status == Status.failed  # forgotten (and closable)
        assert wait_unstarted() == ["LocalCluster-0"]
        assert cluster.workers["LocalCluster-0"] is not first  # the planned job, submitted again
        drop_unstarted_jobs(cluster)  # nothing without a pid is left for dask_jobqueue to close
        assert not cluster.workers
