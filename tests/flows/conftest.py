"""Flow tests run against a real Prefect server started once per session
(ephemeral mode does not mix with process workers), and, where a test needs
several processes to log, a real MLflow server."""

import os

import pytest

from services import start_mlflow_server, start_prefect_server


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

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


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    svc = start_mlflow_server(tmp_path_factory.mktemp("mlflow"))
    yield svc
    svc.stop()
