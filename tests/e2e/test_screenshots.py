"""What a person sees after the integration run (tests/e2e/test_services.py):
the Prefect UI's flow-run page, the MLflow run page and the HTML report, in
headless Chromium. Each page must show the run (its name, state, metrics), not
an error page; the screenshots stay in out/e2e/screenshots/ (or
$EGOPRESSURE_E2E_OUT/screenshots/).

Chromium is the system package (`apt-get install chromium`): the session
fixture below installs it when /usr/bin/chromium is missing, so CI needs no
extra step (.ci/run may still preinstall it to save the minute)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

pytestmark = [pytest.mark.services, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
ERROR_MARKERS = (re.compile(r"(?<![\w.:/-])404(?![\w.:/-])"),  # "404" on its own, not inside a key or a figure
                 "Page not found", "Something went wrong", "Internal Server Error", "Unable to load")


@pytest.fixture(scope="session")
def chromium() -> Path:
    """/usr/bin/chromium, installed from the Debian packages if missing."""
    if not CHROMIUM.exists():
        if shutil.which("apt-get") is None or os.geteuid() != 0:
            pytest.fail("Chromium is missing: `apt-get install -y chromium chromium-driver` (as root)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "update", "-q"], check=True, env=env, capture_output=True, timeout=600)
        p = subprocess.run(["apt-get", "install", "-y", "-q", "chromium", "chromium-driver"], env=env,
                           capture_output=True, text=True, timeout=900)
        assert p.returncode == 0 and CHROMIUM.exists(), f"apt-get install chromium failed:\n{p.stderr[-2000:]}"
    return CHROMIUM


@pytest.fixture(scope="module")
def browser(chromium, tmp_path_factory):
    """A headless Chromium context on a fresh profile (Playwright's persistent
    context: it takes the --user-data-dir)."""
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile), executable_path=str(chromium), headless=True, viewport={"width": 1440, "height": 1000},
            args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"])
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def shots(artifacts_dir) -> Path:
    d = artifacts_dir / "screenshots"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _shoot(browser, url: str, must_show: list[str], out: Path, timeout_s: float = 90) -> str:
    """Open `url`, wait until every string of `must_show` is on the page,
    screenshot it to `out`; returns the page's text."""
    page = browser.new_page()
    try:
        page.goto(url, wait_until="domcontentloaded", timeout=timeout_s * 1000)
        for text in must_show:
            page.get_by_text(text, exact=False).first.wait_for(state="visible", timeout=timeout_s * 1000)
        page.wait_for_timeout(1500)  # let charts and late widgets settle for the picture
        page.screenshot(path=str(out), full_page=True)
        return page.inner_text("body")
    except Exception:
        page.screenshot(path=str(out.with_name(out.stem + "-failed.png")), full_page=True)
        raise
    finally:
        page.close()


def _assert_not_error(text: str, what: str) -> None:
    bad = [getattr(m, "pattern", m) for m in ERROR_MARKERS if (m.search(text) if hasattr(m, "search") else m in text)]
    assert not bad, f"{what} shows an error page ({bad}):\n{text[:1500]}"


def test_prefect_flow_run_page(lab, integration, browser, shots):
    run = integration["lab-101"]
    out = shots / "prefect-flow-run.png"
    text = _shoot(browser, f"{lab.prefect.url}/runs/flow-run/{run.id}", [run.name, "Completed"], out)
    _assert_not_error(text, "the Prefect flow-run page")
    assert "participant:p_101" in text and "inbox" in text  # tags the run carries (the UI folds the rest: "+2")
    assert out.stat().st_size > 20_000


def test_mlflow_run_page(lab, integration, browser, shots):
    from mlflow.tracking import MlflowClient

    mlf = MlflowClient(lab.mlflow.url)
    exp = mlf.get_experiment_by_name("egopressure")
    (run,) = mlf.search_runs([exp.experiment_id], filter_string="tags.session = 'lab-101' and "
                             "tags.flow = 'process_session'", max_results=1, order_by=["attributes.start_time ASC"])
    out = shots / "mlflow-run.png"
    text = _shoot(browser, f"{lab.mlflow.url}/#/experiments/{exp.experiment_id}/runs/{run.info.run_id}",
                  [run.info.run_name, "Finished"], out)
    _assert_not_error(text, "the MLflow run page")
    assert out.stat().st_size > 20_000


def test_quality_report_page(lab, integration, browser, shots):
    """The QA stage's report when the pipeline has one, else the session's
    processing report (`flows.monitoring.html_report`: stages + quality table)."""
    reports = lab.workspace / "reports"
    qa = sorted(p for p in reports.rglob("*.html") if "qa" in p.name.lower() and "lab-101" in str(p))
    page = qa[0] if qa else reports / "lab-101.html"
    assert page.is_file(), f"no HTML report in {reports}"
    out = shots / ("qa-report.png" if qa else "session-report.png")
    seqs = lab.sequences(101)
    text = _shoot(browser, page.as_uri(), ["lab-101", *seqs], out)
    _assert_not_error(text, f"the report {page}")
    print(f"report screenshot: {page} ({'QA report' if qa else 'session report: no QA report exists yet'})")
    assert out.stat().st_size > 10_000


def test_prefect_session_table_artifact(lab, integration, browser, shots):
    """The Prefect UI's page of the session's stages table (a table artifact keyed by session)."""
    from prefect.client.schemas.filters import ArtifactCollectionFilter, ArtifactCollectionFilterKey

    from deployments import prefect_api as api
    from flows.monitoring import artifact_key

    key = artifact_key("stages", "lab-101")
    with api.client() as c:  # the latest version's page shows the table (the key's page lists the versions)
        (latest,) = c.read_latest_artifacts(artifact_filter=ArtifactCollectionFilter(
            key=ArtifactCollectionFilterKey(any_=[key])))
    seqs = lab.sequences(101)
    out = shots / "prefect-session-table.png"
    text = _shoot(browser, f"{lab.prefect.url}/artifacts/artifact/{latest.latest_id}",
                  [seqs[0], "MLflow run"], out)
    _assert_not_error(text, "the Prefect artifact page")
    assert all(s in text for s in seqs) and "ran" in text
    assert out.stat().st_size > 20_000


def test_prefect_automations_page(lab, browser, shots):
    """The failure automations (deployments/automations.py) in the Prefect UI,
    applied to the lab's server for this test and removed afterwards."""
    from deployments import automations
    from services import WebhookReceiver

    receiver = WebhookReceiver()
    try:
        automations.apply(receiver.url)
        out = shots / "prefect-automations.png"
        text = _shoot(browser, f"{lab.prefect.url}/automations",
                      [automations.ZOMBIE_AUTOMATION, automations.NOTIFY_AUTOMATION], out)
        _assert_not_error(text, "the Prefect automations page")
        assert out.stat().st_size > 20_000
    finally:
        for name in (automations.ZOMBIE_AUTOMATION, automations.NOTIFY_AUTOMATION):
            automations.remove_automation(name)
        receiver.stop()


def test_mlflow_loss_curves(lab, integration, browser, shots):
    """A sequence run's per-step pose losses as charts on the MLflow run's metrics tab."""
    from mlflow.tracking import MlflowClient

    mlf = MlflowClient(lab.mlflow.url)
    exp = mlf.get_experiment_by_name("egopressure")
    runs = mlf.search_runs([exp.experiment_id], filter_string="tags.session = 'lab-101'", max_results=50)
    with_losses = [(r, k) for r in runs for k in r.data.metrics
                   if k.endswith("/loss_total") and len(mlf.get_metric_history(r.info.run_id, k)) > 1]
    assert with_losses, "no run of session lab-101 has a per-step loss series"
    run, metric = with_losses[0]
    out = shots / "mlflow-loss-curves.png"
    page = browser.new_page()
    try:  # the metrics tab groups charts by the name's first part: search for the series to show its chart
        page.goto(f"{lab.mlflow.url}/#/experiments/{exp.experiment_id}/runs/{run.info.run_id}/model-metrics",
                  wait_until="domcontentloaded", timeout=90_000)
        search = page.get_by_placeholder("Search metric charts")
        search.wait_for(state="visible", timeout=90_000)
        search.fill(metric)
        page.get_by_text(metric.rsplit("/", 1)[-1], exact=False).first.wait_for(state="visible", timeout=90_000)
        page.wait_for_timeout(2000)  # the chart's lines
        page.screenshot(path=str(out), full_page=True)
        text = page.inner_text("body")
    except Exception:
        page.screenshot(path=str(out.with_name(out.stem + "-failed.png")), full_page=True)
        raise
    finally:
        page.close()
    _assert_not_error(text, "the MLflow metrics page")
    assert out.stat().st_size > 20_000
