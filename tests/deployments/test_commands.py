"""The service commands without a server: they fail fast and say why."""

import pytest
from typer.testing import CliRunner

from deployments.cli import app


@pytest.fixture
def no_server(monkeypatch):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(updates={PREFECT_API_URL: None}):
        yield


def test_rerun_rejects_an_unknown_key_before_starting_anything(tmp_path, no_server):
    r = CliRunner().invoke(app, ["rerun", "some-session", "-w", str(tmp_path), "--set", "ingest.no_such_key=1"])
    assert r.exit_code == 2 and "unknown config key 'ingest.no_such_key'" in r.output


def test_rerun_and_backfill_need_a_server_unless_local(tmp_path, no_server):
    for args in (["rerun", "s", "-w", str(tmp_path)], ["backfill", "-w", str(tmp_path)]):
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and "needs a Prefect server" in r.output, r.output


def test_serve_needs_a_server(tmp_path, no_server):
    r = CliRunner().invoke(app, ["serve", "--inbox", str(tmp_path / "in"), "-w", str(tmp_path / "ws")])
    assert r.exit_code == 2 and "PREFECT_API_URL" in r.output


def test_local_rerun_of_an_unknown_session_names_it(tmp_path, no_server):
    r = CliRunner().invoke(app, ["rerun", "lab-404", "-w", str(tmp_path), "--local"])
    assert r.exit_code != 0
    assert "lab-404" in str(r.exception) and "inbox ledger" in str(r.exception)


def test_status_without_a_server_shows_the_store_only(tmp_path, no_server):
    r = CliRunner().invoke(app, ["status", str(tmp_path)])
    assert r.exit_code == 1 and "no sequences" in r.output and "Prefect API" not in r.output


def test_save_keeps_the_overrides_for_the_service_and_status(tmp_path, no_server):
    """`--save` writes the overrides into the workspace's service config (on top of what it held), which the
    service's runs read when they start and `status` compares with; a bad key saves nothing."""
    from egopressure.config import load_config
    from egopressure.io.store import Workspace
    from egopressure.status import workspace_config, workspace_config_path

    ws = tmp_path / "ws"
    r = CliRunner().invoke(app, ["backfill", "-w", str(ws), "--set", "pose.lr_pose=0.004", "--save"])
    assert "saved pose.lr_pose=0.004" in " ".join(r.output.split())
    assert r.exit_code == 2  # the run itself needs a server; the overrides are kept anyway
    r = CliRunner().invoke(app, ["rerun", "s", "-w", str(ws), "--set", "shape.weight_normal=0.2", "--save"])
    assert workspace_config_path(Workspace(ws)).name == "service-config.yaml"
    assert workspace_config(Workspace(ws)) == load_config(overrides=["pose.lr_pose=0.004", "shape.weight_normal=0.2"])
    before = (ws / "service-config.yaml").read_text()
    r = CliRunner().invoke(app, ["rerun", "s", "-w", str(ws), "--set", "pose.no_such_key=1", "--save"])
    assert r.exit_code == 2 and (ws / "service-config.yaml").read_text() == before
