import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # tests/tiny_session.py and friends

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")


def _prefect_logging_on_the_session_streams() -> None:
    """Set up Prefect's logging now, on pytest's session-long streams. Set up
    first inside a CliRunner test (a command that runs a flow), its console
    handler would keep that test's stream, which CliRunner closes; the next
    flow's log line then fails inside logging (a RecursionError) wherever it
    runs."""
    from prefect.logging.configuration import setup_logging

    setup_logging()


_prefect_logging_on_the_session_streams()


E2E_GROUPS = {"test_services.py": "e2e-services", "test_screenshots.py": "e2e-services"}
"""xdist groups of tests/e2e: the service's own tests and the screenshots of what
they processed in one, every other e2e module in "e2e-lab" (each group starts
its own lab on the worker that runs it)."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    """tests/e2e last: its lab (servers, workers, a watcher) is stopped right
    after its last test, and nothing after it may meet the settings it left.

    Under pytest-xdist (`make test`: `-n 2 --dist loadgroup
    --no-loadscope-reorder`) every module is one group, sent whole to one
    worker (its module fixtures are built once), in collection order; the
    two e2e groups come last, so no worker runs anything else after one."""
    e2e = ROOT / "tests" / "e2e"
    items.sort(key=lambda it: e2e in Path(str(it.fspath)).parents)  # stable: order kept within each part
    for it in items:
        path = Path(str(it.fspath))
        group = E2E_GROUPS.get(path.name, "e2e-lab") if e2e in path.parents else str(path.relative_to(ROOT))
        it.add_marker(pytest.mark.xdist_group(group))


def pytest_sessionfinish(session, exitstatus):
    """Stop Prefect's temporary (ephemeral) servers while pytest's capture is
    still open: left to their atexit hook, they log "Stopping temporary
    server" into a closed stream and print a traceback after the summary."""
    import logging

    server = sys.modules.get("prefect.server.api.server")
    if server is not None:
        logging.disable(logging.INFO)  # nor its "Stopping temporary server" line after the summary
        try:
            for instance in list(server.SubprocessASGIServer._instances.values()):
                instance.stop()
        finally:
            logging.disable(logging.NOTSET)


@pytest.fixture
def tiny_session(tmp_path):
    from tiny_session import write_tiny_session

    return write_tiny_session(tmp_path / "session")


@pytest.fixture(scope="session")
def sim_session_dir(tmp_path_factory):
    """A tiny simulated session (rig simulator 'tiny' preset: calibration +
    one gesture, 16 frames each), generated once per test session. Read-only:
    tests that modify it use `sim_session`."""
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    out = tmp_path_factory.mktemp("sim") / "session"
    simulate_session(out, sim_preset("tiny"))
    return out


@pytest.fixture
def sim_session(sim_session_dir, tmp_path):
    """A private copy of the tiny simulated session (with its ground truth)."""
    import shutil

    dst = tmp_path / "session"
    shutil.copytree(sim_session_dir, dst)
    gt = sim_session_dir.parent / (sim_session_dir.name + ".groundtruth")
    if gt.is_dir():
        shutil.copytree(gt, tmp_path / (dst.name + ".groundtruth"))
    return dst


# -- real services, started once per test session, stopped by pid (tests/services.py) ------------


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """A real `prefect server` on 127.0.0.1 that the flows and Dask workers of the tests report to."""
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings
    from services import start_prefect_server

    home = tmp_path_factory.mktemp("prefect-home")
    svc = start_prefect_server(home)
    saved = {k: os.environ.get(k) for k in svc.env}
    os.environ.update(svc.env)  # Dask worker processes inherit it
    try:
        with temporary_settings({PREFECT_API_URL: svc.env["PREFECT_API_URL"], PREFECT_HOME: str(home)}):
            yield svc
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        svc.stop()
