"""The files that describe how to run the service elsewhere: infra/compose.yaml
and infra/Dockerfile (no Docker engine here: their structure is checked),
prefect.yaml (every entrypoint loads the flow it names, with the parameters
it passes), and the SLURM cluster (its job script is built, nothing is
submitted)."""

import inspect
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "infra" / "compose.yaml"
LONG_RUNNING = {"postgres", "prefect-server", "mlflow", "dask-scheduler", "dask-worker", "prefect-worker"}
SECRET_WORDS = ("PASSWORD", "SECRET", "TOKEN", "KEY")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _env(svc: dict) -> dict:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return env


def _command(svc: dict) -> str:
    cmd = svc.get("command")
    return " ".join(cmd) if isinstance(cmd, list) else str(cmd or "")


def test_compose_has_every_service_with_a_command_and_a_healthcheck(compose):
    services = compose["services"]
    assert LONG_RUNNING | {"deploy"} <= set(services)
    for name in LONG_RUNNING:
        svc = services[name]
        assert svc.get("healthcheck", {}).get("test"), f"{name}: no healthcheck"
        assert svc.get("restart") == "unless-stopped", f"{name}: not restarted"
        if name != "postgres":
            assert svc["image"].startswith("egopressure:") and svc["build"]["dockerfile"] == "infra/Dockerfile"
            assert _command(svc), f"{name}: no command"
    cmds = {n: _command(services[n]) for n in services}
    assert cmds["prefect-server"].startswith("prefect server start")
    assert cmds["mlflow"].startswith("mlflow server")
    assert cmds["dask-scheduler"].startswith("dask scheduler")
    assert cmds["dask-worker"].startswith("dask worker tcp://dask-scheduler:8786")
    assert cmds["prefect-worker"].startswith("prefect worker start --pool egopressure")
    assert cmds["deploy"] == "prefect --no-prompt deploy --all"


def test_compose_wires_databases_and_clients_to_the_servers(compose):
    s = compose["services"]
    assert _env(s["prefect-server"])["PREFECT_API_DATABASE_CONNECTION_URL"].startswith("postgresql+asyncpg://")
    assert "@postgres:5432/prefect" in _env(s["prefect-server"])["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert _env(s["mlflow"])["MLFLOW_BACKEND_STORE_URI"].endswith("@postgres:5432/mlflow")
    assert "--artifacts-destination" in _command(s["mlflow"])
    init = (ROOT / "infra" / "postgres" / "init.sql").read_text()
    assert "CREATE DATABASE mlflow" in init
    for name in ("dask-worker", "prefect-worker", "deploy"):
        env = _env(s[name])
        # ORCHESTRATION.md: process workers need the API URL; every task logs to the tracking server
        assert env["PREFECT_API_URL"] == "http://prefect-server:4200/api"
        assert env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
        assert env["EGOPRESSURE_CONFIG"].startswith("/data/")
    assert s["prefect-worker"]["depends_on"]["prefect-server"]["condition"] == "service_healthy"
    assert s["deploy"]["depends_on"]["prefect-worker"]["condition"] == "service_healthy"


def test_compose_configuration_is_environment_only(compose):
    text = COMPOSE.read_text()
    for name, svc in compose["services"].items():
        for k, v in _env(svc).items():
            if any(w in k for w in SECRET_WORDS):
                assert re.fullmatch(r"\$\{[A-Z_]+:\?[^}]*\}", str(v)), f"{name}: {k} must come from the environment"
        for v in _env(svc).values():
            # credentials inside URLs are interpolated too, never written
            m = re.search(r"://(.*)@", str(v))
            if m:
                assert re.fullmatch(r"\$\{[A-Z_]+(:-[^}]*)?\}:\$\{[A-Z_]+:\?[^}]*\}", m.group(1)), \
                    f"{name}: the credentials in {v} must be interpolated (password required from the environment)"
    assert "POSTGRES_PASSWORD:?" in text
    # every published port is bound to BIND_ADDRESS (127.0.0.1 unless the operator says otherwise)
    for name, svc in compose["services"].items():
        for port in svc.get("ports", []):
            assert port.startswith("${BIND_ADDRESS:-127.0.0.1}:"), f"{name}: {port}"
    example = (ROOT / "infra" / "lab.env.example").read_text()
    assert re.search(r"^POSTGRES_PASSWORD=\s*$", example, re.M), "the example must not carry a password"
    used = set(re.findall(r"\$\{([A-Z_]+)", text))
    documented = set(re.findall(r"^([A-Z_]+)=", example, re.M))
    assert used <= documented, f"variables used but not in lab.env.example: {used - documented}"


def test_dockerfile_builds_the_project_image():
    text = (ROOT / "infra" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    assert "torch==2.14.1" in text and "torchvision==0.29.1" in text
    assert 'pip install ".[orchestration]"' in text
    for pkg in ("egopressure", "tasks", "flows", "deployments", "prefect.yaml"):  # configs and models: egopressure's
        assert re.search(rf"^COPY {re.escape(pkg)}\b", text, re.M), f"the image lacks {pkg}"
    assert re.search(r"^USER (?!root)", text, re.M), "services must not run as root"
    assert not re.search(r"(PASSWORD|SECRET|TOKEN)\s*=", text), "no credentials in the image"


def test_prefect_yaml_deployments_load_their_flows():
    from prefect.flows import Flow, load_flow_from_entrypoint

    from deployments.names import DEPLOYMENT
    from deployments.serve import ENTRYPOINTS

    spec = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    deps = spec["deployments"]
    assert {d["entrypoint"] for d in deps} == set(ENTRYPOINTS.values()), "prefect.yaml and serve() disagree"
    compose = yaml.safe_load(COMPOSE.read_text())
    pool = re.search(r"--pool (\S+)", _command(compose["services"]["prefect-worker"])).group(1)
    for d in deps:
        assert d["name"] == DEPLOYMENT and d["work_pool"]["name"] == pool
        flow = load_flow_from_entrypoint(d["entrypoint"])
        assert isinstance(flow, Flow)
        assert ENTRYPOINTS[flow.name] == d["entrypoint"]
        params = set(inspect.signature(flow.fn).parameters)
        assert set(d.get("parameters", {})) <= params, f"{d['entrypoint']}: unknown parameters"
    watcher = next(d for d in deps if d["entrypoint"].endswith("inbox_watcher"))
    assert watcher["schedules"][0]["interval"] > 0


def test_slurm_cluster_job_script_without_submitting(tmp_path):
    from deployments.slurm import cluster_kwargs, slurm_cluster

    kw = cluster_kwargs(ROOT / "infra" / "slurm" / "slurm.yaml")
    assert {"queue", "account", "cores", "memory", "walltime", "job_extra_directives", "job_script_prologue"} <= set(kw)
    with slurm_cluster(ROOT / "infra" / "slurm" / "slurm.yaml", log_directory=str(tmp_path / "logs"), interface=None,
                       scheduler_options={"host": "127.0.0.1", "port": 0, "dashboard_address": None}) as cluster:
        script = cluster.job_script()
        assert len(cluster.workers) == 0  # scale() was never called: nothing submitted
        address = cluster.scheduler_address
    assert script.startswith("#!/usr/bin/env bash")
    for line in ("#SBATCH -p gpu", "#SBATCH -A egopressure", "#SBATCH --cpus-per-task=8", "#SBATCH -t 08:00:00",
                 "#SBATCH --gres=gpu:1", "module load cuda/12.4"):
        assert line in script
    assert f"dask_worker {address}" in script and "--preload deployments.preload" in script


def test_slurm_task_runner_points_prefect_at_a_slurm_cluster():
    from prefect_dask import DaskTaskRunner

    from deployments.slurm import slurm_task_runner

    runner = slurm_task_runner(ROOT / "infra" / "slurm" / "slurm.yaml", adapt=(1, 4))
    assert isinstance(runner, DaskTaskRunner)
    assert runner.cluster_class == "dask_jobqueue.SLURMCluster" or \
        getattr(runner.cluster_class, "__name__", "") == "SLURMCluster"
    assert runner.cluster_kwargs["queue"] == "gpu" and runner.adapt_kwargs == {"minimum": 1, "maximum": 4}
