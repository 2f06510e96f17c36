"""The files that describe how to run the service elsewhere: infra/compose.yaml
and infra/Dockerfile (their structure is parsed: health checks probe the port
each service's command listens on, published ports sit on BIND_ADDRESS,
dependencies wait for health, the image installs only from the wheelhouse),
the wheelhouse script (scripts/build_wheelhouse.py) and the image check
(scripts/check_image.py), a real offline image build where a Docker daemon
answers, prefect.yaml (every entrypoint loads the flow it names, with the
parameters it passes), and the SLURM cluster (its job script is built,
nothing is submitted)."""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
import time
import zipfile
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "infra" / "compose.yaml"
DOCKERFILE = ROOT / "infra" / "Dockerfile"
LAB_SECTION = "## On a lab server"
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
    # the one-shot deploy applies the failure automations before it registers the deployments
    assert cmds["deploy"] == "sh -c python -m deployments.automations apply && prefect --no-prompt deploy --all"
    # the inbox observer (event-driven intake) serves no port: restarted by Docker, the watcher's scan as fallback
    assert cmds["inbox-observer"].startswith("python -m deployments.watcher --inbox /data/inbox")
    assert services["inbox-observer"]["restart"] == "unless-stopped"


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
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    assert 'pip install --no-index --find-links /wheelhouse ".[orchestration]"' in text
    for pkg in ("egopressure", "tasks", "flows", "deployments", "prefect.yaml"):  # configs and models: egopressure's
        assert re.search(rf"^COPY {re.escape(pkg)}\b", text, re.M), f"the image lacks {pkg}"
    assert re.search(r"^USER (?!root)", text, re.M), "services must not run as root"
    assert not re.search(r"(PASSWORD|SECRET|TOKEN)\s*=", text), "no credentials in the image"


# ---- health checks, ports and start order, parsed from the files ------------------------------

def _load_script(name: str):
    """A script of scripts/ as a module (they are no package)."""
    spec = importlib.util.spec_from_file_location(f"_scripts_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def wheelhouse_script():
    return _load_script("build_wheelhouse")


def _args(svc: dict) -> list[str]:
    cmd = svc.get("command") or []
    return list(cmd) if isinstance(cmd, list) else str(cmd).split()


def _option(args: list[str], name: str) -> str | None:
    for i, a in enumerate(args):
        if a == name and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def _listening(name: str, svc: dict) -> dict[int, str]:
    """port -> bind host (\"\" = every interface) of what the service's command and
    environment make it listen on, in the container."""
    args, env, ports = _args(svc), _env(svc), {}
    if name == "postgres":
        conf = dict(a.split("=", 1) for a in args if "=" in a)
        ports[int(conf.get("port", 5432))] = "*"  # listen_addresses defaults to '*' in the official image
    if (port := _option(args, "--port")) is not None:
        ports[int(port)] = _option(args, "--host") or "127.0.0.1"
    if (dash := _option(args, "--dashboard-address")) is not None:
        host, _, port = dash.rpartition(":")
        ports[int(port)] = host
    if "--with-healthcheck" in args:  # a Prefect worker's health webserver
        ports[int(env.get("PREFECT_WORKER_WEBSERVER_PORT", 8080))] = env.get("PREFECT_WORKER_WEBSERVER_HOST",
                                                                              "0.0.0.0")
    return ports


def _probe(svc: dict) -> tuple[str, int]:
    """(host, port) the service's health check connects to."""
    test = svc["healthcheck"]["test"]
    text = " ".join(test[1:]) if isinstance(test, list) else test
    if "pg_isready" in text:
        host = re.search(r"-h\s+(\S+)", text)
        port = re.search(r"-p\s+(\d+)", text)
        return (host.group(1) if host else "127.0.0.1"), int(port.group(1) if port else 5432)
    m = re.search(r"https?://([^/:'\"]+):(\d+)/", text)
    assert m, f"health check without a URL: {text}"
    return m.group(1), int(m.group(2))


def _published(spec: str) -> tuple[str, int, int]:
    """(address, host port, container port) of a compose short-syntax `ports` entry."""
    m = re.fullmatch(r"(\$\{[^}]+\}|[\d.]+):(\d+):(\d+)", spec)
    assert m, f"port {spec}: not ADDRESS:HOST:CONTAINER"
    return m.group(1), int(m.group(2)), int(m.group(3))


def _lab_section() -> str:
    text = (ROOT / "docs" / "operations.md").read_text()
    return text.split(LAB_SECTION, 1)[1].split("\n## ", 1)[0]


def test_every_healthcheck_probes_the_port_its_service_listens_on(compose):
    for name in LONG_RUNNING:
        svc = compose["services"][name]
        listening = _listening(name, svc)
        assert listening, f"{name}: its command listens on no port this test can read"
        host, port = _probe(svc)
        assert port in listening, f"{name}: the health check probes :{port}, the command listens on {listening}"
        assert host in ("127.0.0.1", "localhost"), f"{name}: the probe must run inside the container, not {host}"
        assert listening[port] in ("", "*", "0.0.0.0", "127.0.0.1", "localhost"), \
            f"{name}: :{port} is bound to {listening[port]}, which the in-container probe does not reach"
        hc = svc["healthcheck"]
        assert hc["test"][0] in ("CMD", "CMD-SHELL") and hc.get("interval") and hc.get("retries"), name


def test_published_ports_are_the_services_ports_on_the_documented_address(compose):
    default = "127.0.0.1"
    published = {}
    for name, svc in compose["services"].items():
        for spec in svc.get("ports", []):
            address, host_port, container_port = _published(spec)
            assert address == f"${{BIND_ADDRESS:-{default}}}", f"{name}: {spec} is not bound to BIND_ADDRESS"
            listening = _listening(name, svc)
            assert container_port in listening, f"{name}: publishes :{container_port}, listens on {listening}"
            # published: the server must listen on every interface of the container, not its loopback
            assert listening[container_port] in ("", "*", "0.0.0.0"), \
                f"{name}: :{container_port} is published but bound to {listening[container_port]}"
            assert host_port == container_port, f"{name}: {spec} (the docs' URLs use the service's own port)"
            published[host_port] = name
    assert set(published) == {4200, 5000, 8787}, published  # the Prefect UI, the MLflow UI, the Dask dashboard
    example = dict(re.findall(r"^([A-Z_]+)=(\S*)", (ROOT / "infra" / "lab.env.example").read_text(), re.M))
    assert example["BIND_ADDRESS"] == default
    header = COMPOSE.read_text().split("\nname:", 1)[0]
    for port, name in published.items():
        assert f"${{BIND_ADDRESS}}:{port}" in header, f"compose.yaml's header does not name {name}'s :{port}"
    section = _lab_section()
    assert f"`BIND_ADDRESS`\n({default} by default" in section or f"`BIND_ADDRESS` ({default} by default" in section
    for port in published:
        assert f":{port}" in section, f"docs/operations.md ({LAB_SECTION}) does not name the published port {port}"


def test_every_dependency_waits_until_the_other_is_healthy(compose):
    services = compose["services"]
    waits = 0
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on as a list starts it before its dependencies are healthy"
        for dep, spec in deps.items():
            assert dep in services, f"{name}: depends on an unknown service {dep}"
            assert spec.get("condition") == "service_healthy", f"{name} -> {dep}: {spec}"
            assert services[dep].get("healthcheck", {}).get("test"), f"{name} waits on {dep}, which has no check"
            waits += 1
    assert waits >= 8
    for name in ("prefect-server", "mlflow"):  # both need their database first
        assert "postgres" in services[name]["depends_on"]


# ---- the offline image: the Dockerfile, the compose build, the wheelhouse ---------------------

def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    lines, cur = [], ""
    for line in text.splitlines():
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        cur += line.rstrip("\\").rstrip() + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            lines.append(cur)
            cur = ""
    return [(ln.split(None, 1)[0].upper(), ln.split(None, 1)[1] if " " in ln.strip() else "") for ln in lines]


def test_the_dockerfile_installs_from_the_wheelhouse_only(wheelhouse_script):
    text = DOCKERFILE.read_text()
    assert not re.match(r"#\s*syntax\s*=", text), "a `# syntax=` line pulls a frontend image at build time"
    runs = [args for ins, args in _instructions(text) if ins == "RUN"]
    for net in ("apt-get", "apk ", "curl ", "wget ", "--index-url", "--extra-index-url", "git clone", "http://",
                "https://"):
        assert not any(net in r for r in runs), f"infra/Dockerfile: a RUN step uses the network ({net.strip()})"
    installs = [r for r in runs if "pip install" in r]
    assert len(installs) >= 2
    for r in installs:
        assert "--no-index" in r and "--find-links /wheelhouse" in r, f"not offline: {r}"
        assert "--mount=type=bind,source=wheelhouse,target=/wheelhouse" in r, f"no wheelhouse mounted: {r}"
    assert "--require-hashes -r /wheelhouse/requirements.lock" in installs[0], "third-party wheels: the lock first"
    assert not re.search(r"^(COPY|ADD)\s+.*wheelhouse", text, re.M), "the wheelhouse is mounted, not baked in"
    assert not re.search(r"^ADD\s+https?://", text, re.M)
    # the torch pins: one in the Makefile, the wheelhouse script and the image's check
    make = (ROOT / "Makefile").read_text()
    pins = dict(re.findall(r"\b(torch|torchvision)==(\d[\w.]*)", make))
    assert pins == wheelhouse_script.TORCH_PINS, (pins, wheelhouse_script.TORCH_PINS)
    check = next(r for r in runs if "check_image.py" in r)
    assert f"--torch {pins['torch']} --torchvision {pins['torchvision']}" in check, \
        f"infra/Dockerfile's image check does not use the Makefile's pins {pins}: {check}"
    assert "source=scripts/check_image.py" in check
    assert any(extra.split("==")[0] in text for extra in wheelhouse_script.IMAGE_EXTRAS)


def test_compose_builds_the_image_with_no_network_and_runs_an_init(compose):
    app = [n for n, s in compose["services"].items() if s.get("build")]
    assert len(app) >= 6
    for name in app:
        svc = compose["services"][name]
        assert svc["build"]["network"] == "none", f"{name}: the build must not reach a network"
        assert svc["build"]["context"] == ".." and svc["build"]["dockerfile"] == "infra/Dockerfile"
        # the image has no init of its own (no tini from apt): Docker's forwards signals and reaps zombies
        assert svc.get("init") is True, f"{name}: no init"
    assert "ENTRYPOINT" not in [ins for ins, _ in _instructions(DOCKERFILE.read_text())]


def _ignored(patterns: list[str], path: str) -> bool:
    """Whether .dockerignore's `patterns` exclude `path` (or a folder above it); `!` re-includes."""
    parts = path.split("/")
    out = False
    for pat in patterns:
        neg = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        candidates = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
        if any(fnmatch(c, pat) or (pat.startswith("**/") and fnmatch(c.rsplit("/", 1)[-1], pat[3:]))
               for c in candidates):
            out = not neg
    return out


def test_the_build_context_keeps_the_wheelhouse_and_sources_and_drops_local_state():
    patterns = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    needed = ["wheelhouse/requirements.lock", "wheelhouse/torch-2.14.1-cp311-cp311-manylinux_2_28_x86_64.whl",
              "scripts/check_image.py", "pyproject.toml", "README.md", "prefect.yaml",
              "egopressure/models/manifest.json", "egopressure/models/pose_regressor.onnx",
              "egopressure/configs/default.yaml", "tasks/stages.py", "flows/process_session.py", "deployments/cli.py"]
    needed += [f"egopressure/models/{n}" for n in json.loads((ROOT / "egopressure/models/manifest.json").read_text())
               ["files"]]
    for path in needed:
        assert not _ignored(patterns, path), f".dockerignore drops {path}, which the image build reads"
    for path in (".git/HEAD", ".venv/bin/python", "demo-workspace/store/x.h5", "egopressure/__pycache__/x.pyc",
                 "egopressure.egg-info/PKG-INFO", "build/lib/x.py"):
        assert _ignored(patterns, path), f".dockerignore keeps {path} in the build context"
    gitignore = (ROOT / ".gitignore").read_text().split()
    assert "/wheelhouse/" in gitignore or "wheelhouse/" in gitignore


def test_the_wheelhouse_targets_the_images_platform(wheelhouse_script):
    wb = wheelhouse_script
    tags = wb.platform_tags((2, 36), "x86_64")
    assert tags[0] == "manylinux_2_36_x86_64" and "manylinux_2_17_x86_64" in tags and "manylinux_2_5_x86_64" in tags
    assert {"manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"} <= set(tags)
    assert "manylinux_2_37_x86_64" not in tags  # would not run on the image's glibc
    assert "manylinux2014_x86_64" not in wb.platform_tags((2, 12), "x86_64")
    args = wb.target_args()
    assert "--only-binary=:all:" in args and args[args.index("--python-version") + 1] == "3.11"
    base = re.search(r"^FROM (\S+)", DOCKERFILE.read_text(), re.M).group(1)
    assert base == "python:3.11-slim-bookworm" and wb.GLIBC == (2, 36), "bookworm's glibc is 2.36"
    assert wb.PYTHON_VERSION == re.search(r"python:(\d+\.\d+)", base).group(1)


def _fake_wheel(path: Path, files: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return path


def test_the_wheelhouse_allows_one_torch_at_its_pin(wheelhouse_script, tmp_path):
    wb = wheelhouse_script
    W = lambda name: wb.Wheel.parse(tmp_path / name)  # noqa: E731
    pins = {"torch": "2.14.1", "torchvision": "0.29.1"}
    ok = [W("torch-2.14.1+cpu-cp311-cp311-manylinux_2_28_x86_64.whl"),
          W("torchvision-0.29.1-cp311-cp311-manylinux_2_28_x86_64.whl")]
    wb.check_torch(ok, pins)
    with pytest.raises(wb.WheelhouseError, match=r"exactly one torch wheel, version 2\.14\.1; found: torch-2\.13\.0"):
        wb.check_torch([W("torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl"), ok[1]], pins)
    with pytest.raises(wb.WheelhouseError, match="torch-2.14.1-cp311.*torch-2.14.1.cpu"):
        wb.check_torch([W("torch-2.14.1-cp311-cp311-manylinux_2_28_x86_64.whl"), *ok], pins)
    with pytest.raises(wb.WheelhouseError, match="torchvision wheel, version 0.29.1; found: none"):
        wb.check_torch(ok[:1], pins)
    wb.check_torch([], pins, required=False)  # a --subset without torch
    with pytest.raises(wb.WheelhouseError, match="not a wheel file name"):
        wb.Wheel.parse(tmp_path / "torch-2.14.1.tar.gz")
    assert W("PyYAML-6.0.2-cp311-cp311-manylinux_2_17_x86_64.whl").name == "pyyaml"


def test_the_wheelhouse_refuses_a_project_wheel_without_its_models(wheelhouse_script, tmp_path):
    wb = wheelhouse_script
    repo = tmp_path / "repo"
    models = repo / "egopressure" / "models"
    models.mkdir(parents=True)
    blobs = {"a.onnx": b"onnx-a", "b.onnx": b"onnx-b"}
    (models / "manifest.json").write_text(json.dumps(
        {"files": {n: {"bytes": len(d), "sha256": hashlib.sha256(d).hexdigest()} for n, d in blobs.items()}}))
    members = {"egopressure/models/manifest.json": (models / "manifest.json").read_bytes(),
               **{f"egopressure/models/{n}": d for n, d in blobs.items()}}
    good = _fake_wheel(tmp_path / "egopressure-0.1.0-py3-none-any.whl", members)
    assert wb.check_models(good, repo) == {n: hashlib.sha256(d).hexdigest() for n, d in blobs.items()}
    lacking = _fake_wheel(tmp_path / "lacking.whl", {k: v for k, v in members.items() if not k.endswith("b.onnx")})
    with pytest.raises(wb.WheelhouseError, match="lacks the built-in model egopressure/models/b.onnx"):
        wb.check_models(lacking, repo)
    changed = _fake_wheel(tmp_path / "changed.whl", {**members, "egopressure/models/a.onnx": b"onnx-A"})
    with pytest.raises(wb.WheelhouseError, match="egopressure/models/a.onnx differs from .*manifest.json"):
        wb.check_models(changed, repo)
    (models / "manifest.json").write_text("{")
    with pytest.raises(wb.WheelhouseError, match="manifest.json: unreadable models manifest"):
        wb.check_models(good, repo)


def test_the_lock_pins_every_wheel_by_version_and_hash(wheelhouse_script, tmp_path):
    wb = wheelhouse_script
    files = {"numpy-2.4.6-cp311-cp311-manylinux_2_28_x86_64.whl": b"numpy",
             "psycopg2_binary-2.9.13-cp311-cp311-manylinux_2_17_x86_64.whl": b"pg",
             "torch-2.14.1+cpu-cp311-cp311-manylinux_2_28_x86_64.whl": b"torch"}
    wheels = [wb.Wheel.parse(_fake_wheel(tmp_path / n, {"x": d})) for n, d in files.items()]
    project = wb.Wheel.parse(_fake_wheel(tmp_path / "egopressure-0.1.0-py3-none-any.whl", {"x": b"p"}))
    text = wb.lock_text(wheels, project, {"torch": "2.14.1+cpu"}, subset=False)
    (tmp_path / "requirements.lock").write_text(text)
    lock = wb.read_lock(tmp_path / "requirements.lock")
    assert lock == {w.name: (w.version, wb.sha256(w.path)) for w in wheels}
    assert "psycopg2-binary" in lock and lock["torch"][0] == "2.14.1+cpu"
    assert "egopressure" not in lock and f"sha256={wb.sha256(project.path)}" in text
    assert "# Pins: torch==2.14.1+cpu" in text and "SUBSET" not in text
    assert "SUBSET" in wb.lock_text(wheels, project, {}, subset=True)


@pytest.mark.slow
def test_make_wheelhouse_logic_on_a_subset_from_the_registry(wheelhouse_script, tmp_path):
    """The whole script on one small requirement (the full set is ~3 GB of torch and CUDA wheels)."""
    out = tmp_path / "wheelhouse"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "build_wheelhouse.py"), str(out),
                        "--subset", "psycopg2-binary==2.9.13"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    lock = wheelhouse_script.read_lock(out / "requirements.lock")
    assert set(lock) == {"psycopg2-binary"} and lock["psycopg2-binary"][0] == "2.9.13"
    (pg,) = out.glob("psycopg2_binary-2.9.13-*.whl")
    assert lock["psycopg2-binary"][1] == wheelhouse_script.sha256(pg)
    (project,) = out.glob("egopressure-*.whl")
    assert wheelhouse_script.check_models(project)  # the checkout's built-in models, byte for byte
    assert "SUBSET" in (out / "requirements.lock").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wheelhouse"], "the staging folder was left behind"
    # a requirement the registry cannot satisfy leaves the previous wheelhouse as it was
    before = sorted(p.name for p in out.iterdir())
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "build_wheelhouse.py"), str(out),
                          "--subset", "psycopg2-binary==0.0.0.0"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1 and "build_wheelhouse: `pip download` failed" in bad.stderr
    assert sorted(p.name for p in out.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wheelhouse"]


def test_the_image_check_accepts_this_environment_and_names_what_is_wrong(tmp_path):
    check = _load_script("check_image")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    script = str(ROOT / "scripts" / "check_image.py")
    make = (ROOT / "Makefile").read_text()
    pins = dict(re.findall(r"\b(torch|torchvision)==(\d[\w.]*)", make))
    p = subprocess.run([sys.executable, script, "--torch", pins["torch"], "--torchvision", pins["torchvision"],
                        "--skip-import", "psycopg2"],  # the image's extra, not the venv's
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["torch"].split("+")[0] == pins["torch"] and Path(got["models"], "manifest.json").is_file()
    assert check.check_pin("torch", "2.13.0") == [f"torch: {got['torch']} installed, the pin is torch==2.13.0"]
    assert check.check_pin("no-such-dist-egopressure", "1.0") == \
        ["no-such-dist-egopressure: not installed (the pin is no-such-dist-egopressure==1.0)"]
    models = tmp_path / "models"
    shutil.copytree(Path(got["models"]), models, ignore=shutil.ignore_patterns("cache", "hand_landmark_full.onnx"))
    assert check.check_models(models) == []
    (models / "segmenter_decoder.onnx").write_bytes(b"not the model")
    (models / "pose_regressor.onnx").unlink()
    assert check.check_models(models) == [
        f"{models / 'pose_regressor.onnx'}: built-in model missing",
        f"{models / 'segmenter_decoder.onnx'}: differs from {models / 'manifest.json'} "
        f"(13 bytes, the manifest says {(ROOT / 'egopressure/models/segmenter_decoder.onnx').stat().st_size})"]
    assert check.check_imports(("no_such_module_egopressure",))[0].startswith("import no_such_module_egopressure:")


# ---- a real image, where a Docker daemon answers ----------------------------------------------

def _docker(*args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"docker {' '.join(args[:3])}... exit {p.returncode}: {(p.stderr or p.stdout)[-3000:]}")
    return p


def _docker_unavailable() -> str | None:
    """Why no image can be built here, or None when `docker info` answers."""
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        p = subprocess.run(["docker", "info"], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "`docker info` did not answer in 60 s"
    if p.returncode != 0:
        lines = [ln for ln in (p.stderr or p.stdout).splitlines() if ln.strip()]
        return f"`docker info` failed: {lines[-1] if lines else 'exit %d' % p.returncode}"
    return None


def _context_with_wheelhouse(wb, dest: Path) -> Path:
    """The checkout's files plus a wheelhouse (the repository's, else built now) as a build context."""
    wb.source_copy(ROOT, dest)
    wheelhouse = ROOT / "wheelhouse"
    lock = wheelhouse / wb.LOCK_NAME
    if not lock.is_file() or "SUBSET" in lock.read_text():
        wheelhouse = dest.parent / "wheelhouse"
        wb.build(wheelhouse)
    try:
        shutil.copytree(wheelhouse, dest / "wheelhouse", copy_function=os.link)
    except OSError:
        shutil.rmtree(dest / "wheelhouse", ignore_errors=True)
        shutil.copytree(wheelhouse, dest / "wheelhouse")
    return dest


@pytest.mark.slow
@pytest.mark.services
@pytest.mark.timeout(3600)
def test_the_image_builds_offline_and_a_service_in_it_passes_its_health_check(compose, wheelhouse_script, tmp_path):
    reason = _docker_unavailable()
    if reason:
        pytest.skip(f"no Docker daemon to build the image with: {reason}")
    base = re.search(r"^FROM (\S+)", DOCKERFILE.read_text(), re.M).group(1)
    if _docker("image", "inspect", base, check=False).returncode != 0:
        pytest.skip(f"the offline build needs the base image {base} loaded first (`docker pull {base}`, or "
                    f"`docker load` on a machine without a registry)")
    ctx = _context_with_wheelhouse(wheelhouse_script, tmp_path / "ctx")
    tag = f"egopressure:offline-test-{os.getpid()}"
    _docker("build", "--network", "none", "-f", "infra/Dockerfile", "-t", tag, str(ctx), timeout=3000)
    try:
        helped = _docker("run", "--rm", "--network", "none", tag, "egopressure", "--help", timeout=120)
        assert "Usage" in helped.stdout and "process" in helped.stdout
        svc = compose["services"]["dask-scheduler"]
        cid = _docker("run", "-d", "--init", "--network", "none", tag, *_args(svc)).stdout.strip()
        try:
            test = svc["healthcheck"]["test"]
            assert test[0] == "CMD"
            deadline, probe = time.monotonic() + 120, None
            while time.monotonic() < deadline:
                probe = _docker("exec", cid, *test[1:], check=False, timeout=60)
                if probe.returncode == 0:
                    break
                time.sleep(2)
            assert probe is not None and probe.returncode == 0, \
                f"dask-scheduler's health check never passed: {probe.stderr[-2000:] if probe else ''}\n" + \
                _docker("logs", cid, check=False).stderr[-2000:]
            user = _docker("exec", cid, "id", "-u").stdout.strip()
            assert user == "1000", "services must not run as root"
        finally:
            _docker("rm", "-f", cid, check=False)
    finally:
        _docker("rmi", "-f", tag, check=False)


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
