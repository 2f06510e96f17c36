"""The service end to end, on real servers (tests/e2e/conftest.py): two
sessions dropped into the watched inbox are processed once each, with the
task states, tags, MLflow runs and artifacts the dashboards show; a re-run
with an override executes only the stages whose key changed; a backfill
re-processes every session within its concurrency limit.

Everything is checked through the Prefect and MLflow APIs and the store,
never through the flows' own return values."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest

from egopressure.config import SHARED_SECTIONS, PipelineConfig
from egopressure.stages.registry import STAGES, is_calibration_sequence, stages_for

pytestmark = [pytest.mark.services, pytest.mark.slow]

SESSIONS = {"lab-101": 101, "lab-102": 102}
"""session id -> participant number of the integration sessions (tests/e2e/conftest.py)."""


def _cli(lab, *args, timeout=300) -> subprocess.CompletedProcess:
    env = {**os.environ, **lab.env, "COLUMNS": "200"}
    p = subprocess.run([str(Path(sys.executable).parent / "egopressure"), *args], env=env, capture_output=True,
                       text=True, timeout=timeout)
    return p


def _first_float(stage: str) -> tuple[str, float] | None:
    """The dotted key and default of `stage`'s first float config field
    (depth first through nested sections)."""
    from egopressure.configbase import ConfigBase

    def walk(model, prefix, skip=()):
        for name, f in model.model_fields.items():
            if name in skip:  # a pipeline section the stage reads (assets, calibration's pose): set elsewhere
                continue
            ann = f.annotation
            if ann is float:
                return f"{prefix}{name}", float(f.default)
            if isinstance(ann, type) and issubclass(ann, ConfigBase):
                hit = walk(ann, f"{prefix}{name}.")
                if hit:
                    return hit
        return None

    section = STAGES[stage].section
    return walk(PipelineConfig.model_fields[section].annotation, f"{section}.", SHARED_SECTIONS.get(section, ()))


def harmless_override(stage: str, factor: float = 1.01) -> str:
    """A config change of `stage` that keeps it valid: its first float field
    times `factor`."""
    hit = _first_float(stage)
    if hit is None:
        pytest.skip(f"stage {stage}: no float config field to change")
    key, default = hit
    return f"{key}={default * factor!r}"


def seq_stages(workspace, sequence: str) -> list[str]:
    """The stages `sequence` gets (β-calibration on calibration sequences, pose on the others)."""
    from egopressure.io.store import Workspace

    return stages_for(bool(is_calibration_sequence(Workspace(workspace).sequence(sequence))))


def downstream(stage: str) -> set[str]:
    """`stage` and every stage that depends on it, directly or not: on its
    output, or on its config section (calibration fits with the pose section)."""
    out = {stage}
    grew = True
    while grew:
        grew = False
        for name, entry in STAGES.items():
            if name in out:
                continue
            reads_the_changed_section = STAGES[stage].section in SHARED_SECTIONS.get(entry.section, ())
            if reads_the_changed_section or any(u in out for u in entry.upstream):
                out.add(name)
                grew = True
    return out


def cheapest_stage(run_id) -> str:
    """The stage whose re-run (it and what depends on it) took the least time
    in the integration run, among those with a float config field: the
    re-run and backfill tests change it, so they exercise the cache without
    recomputing the expensive stages."""
    from deployments import prefect_api as api

    cost: dict[str, float] = {}
    for t in api.task_states(run_id):
        stage = t.name.split("-", 1)[0]
        cost[stage] = cost.get(stage, 0.0) + t.seconds
    candidates = [s for s in STAGES if _first_float(s) is not None]
    return min(candidates, key=lambda s: (sum(cost.get(d, 0.0) for d in downstream(s)), -list(STAGES).index(s)))


def test_inbox_sessions_processed_once_with_tags_tasks_and_mlflow(lab, integration):
    from mlflow.tracking import MlflowClient

    from deployments import prefect_api as api
    from deployments.inbox import Ledger
    from deployments.names import PROCESS_DEPLOYMENT
    from egopressure.io.store import Workspace
    from flows.monitoring import artifact_key, table_stage

    # Another inbox scan after both runs ended started nothing new.
    done = max(r.end_time for r in integration.values())
    deadline = time.monotonic() + 90
    while True:
        later = [w for w in api.flow_runs(flow_name="inbox-watcher", limit=50, states=["COMPLETED"])
                 if w.start_time > done]
        if later:
            break
        assert time.monotonic() < deadline, f"the watcher stopped scanning:\n{lab.runner.tail(40)}"
        time.sleep(1)

    with api.client() as c:
        process_deployment = c.read_deployment_by_name(PROCESS_DEPLOYMENT)
    ledger = Ledger(lab.workspace)
    ws = Workspace(lab.workspace)
    mlf = MlflowClient(lab.mlflow.url)
    exp = mlf.get_experiment_by_name("egopressure")
    from distributed import Client

    with Client(lab.scheduler.url) as dc:
        worker_pids = {str(pid) for pid in dc.run(os.getpid).values()}
    for sid, participant in SESSIONS.items():
        seqs = lab.sequences(participant)
        runs = lab.session_runs(sid)
        assert len(runs) == 1, f"session {sid} started {len(runs)} times: {[r.name for r in runs]}"
        fr = runs[0]
        assert fr.state.name == "Completed", fr.state.message
        assert fr.deployment_id == process_deployment.id
        # an intake run, from the trigger (events, the default; Prefect's key "automation <id>, action 0, ...")
        # or the scan (idempotency key inbox-...): it carries the content key of its ledger entry
        assert fr.idempotency_key.startswith(("inbox-", "automation ")), fr.idempotency_key
        assert fr.parameters["content_key"][:12] == api.tag_value(fr.tags, "content")[0]
        assert {f"session:{sid}", f"participant:p_{participant:03d}", "inbox",
                *(f"sequence:{s}" for s in seqs)} <= set(fr.tags)
        assert len(api.tag_value(fr.tags, "content")) == 1

        # one task run per stage and sequence, each Completed, untagged (no per-task concurrency-slot request)
        tasks = {t.name: t for t in api.task_states(fr.id)}
        assert set(tasks) == {f"{st}-{sid}/{s}" for s in seqs for st in seq_stages(lab.workspace, s)}
        for s in seqs:
            for st in seq_stages(lab.workspace, s):
                t = tasks[f"{st}-{sid}/{s}"]
                assert t.state == "Completed" and t.tags == (), t

        # artifacts, keyed by session: the stages table and the quality table of the last (or QA) stage,
        # both linking the session's MLflow run and HTML report; a progress artifact per stage task
        arts = {a.key: a for a in api.artifacts(fr.id)}
        assert {f"stages-{sid}", f"quality-{sid}"} <= set(arts)
        assert arts[f"stages-{sid}"].type == arts[f"quality-{sid}"].type == "table"
        quality = json.loads(arts[f"quality-{sid}"].data)
        stage = table_stage([{"stage": st} for st in STAGES])
        assert f"`{stage}`" in arts[f"quality-{sid}"].description
        assert sorted(r["sequence"] for r in quality) == sorted(seqs)  # the session is the artifact's key
        assert all(r["status"] == "ran" for r in quality)
        assert any(isinstance(v, float) for r in quality for v in r.values())  # the metrics themselves
        stages_table = json.loads(arts[f"stages-{sid}"].data)
        assert {(r["sequence"], r["stage"], r["status"]) for r in stages_table} == {
            (s, st, "ran") for s in seqs for st in seq_stages(lab.workspace, s)}
        for key in (f"stages-{sid}", f"quality-{sid}"):
            desc = arts[key].description
            assert f"{lab.mlflow.url}/#/experiments/" in desc and f"reports/{sid}.html" in desc, desc
        progress = [a for a in api.artifacts(fr.id) if a.type == "progress"]
        assert {a.key for a in progress} >= {artifact_key("progress", f"init-{sid}/{s}") for s in seqs}
        assert all(float(a.data) == 100.0 for a in progress), [(a.key, a.data) for a in progress]

        # the ledger started it exactly once, and knows the flow run
        entries = [e for e in ledger.entries() if e.session_id == sid]
        assert [e.flow_run_id for e in entries] == [str(fr.id)]

        # the stages ran in the Dask workers, not in the flow's process
        for s in seqs:
            for st in seq_stages(lab.workspace, s):
                info = ws.sequence(s).info(st)
                assert info.computed_by.split(":")[1] in worker_pids, (info.computed_by, worker_pids)
        assert (ws.reports_dir / f"{sid}.html").is_file()

        # MLflow: one finished session run with config, quality table and report; one nested run per sequence
        parents = mlf.search_runs([exp.experiment_id], filter_string=f"tags.session = '{sid}' and "
                                  "tags.flow = 'process_session'")
        assert len(parents) == 1 and parents[0].info.status == "FINISHED"
        parent = parents[0]
        files = {a.path for d in ("config", "quality", "reports") for a in mlf.list_artifacts(parent.info.run_id, d)}
        assert {"config/config.yaml", "quality/summary.md", "quality/summary.json",
                f"reports/{sid}.html"} <= files
        assert any(k.startswith("quality/") for k in parent.data.metrics)
        children = mlf.search_runs([exp.experiment_id],
                                   filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
        assert sorted(c.data.tags["sequence"] for c in children) == sorted(seqs)
        for c in children:
            assert c.info.status == "FINISHED"
            assert c.data.tags["participant"] == f"p_{participant:03d}"
            if stage in seq_stages(lab.workspace, c.data.tags["sequence"]):  # the quality table's stage
                assert any(k.startswith(f"{stage}/") for k in c.data.metrics), c.data.metrics


def test_status_reads_run_states_from_prefect_api(lab, integration):
    p = _cli(lab, "status", str(lab.workspace))
    assert p.returncode == 0, p.stderr
    assert "process-session runs (Prefect API" in p.stdout
    for sid in SESSIONS:
        run = integration[sid]
        assert run.name in p.stdout and sid in p.stdout
    assert "Completed" in p.stdout


def test_rerun_with_override_executes_only_changed_stages(lab, integration):
    from deployments import prefect_api as api
    from egopressure.io.store import Workspace

    target = cheapest_stage(integration["lab-101"].id)
    override = harmless_override(target)
    sid, participant = "lab-101", SESSIONS["lab-101"]
    seqs = lab.sequences(participant)
    ws = Workspace(lab.workspace)
    per_seq = {s: seq_stages(lab.workspace, s) for s in seqs}
    before = {(s, st): ws.sequence(s).info(st).write_id for s in seqs for st in per_seq[s]}

    p = _cli(lab, "rerun", sid, "-w", str(lab.workspace), "--set", override)
    assert p.returncode == 0, p.stdout + p.stderr
    reruns = api.flow_runs(tags=[f"session:{sid}", "rerun"], flow_name="rerun-session")
    assert len(reruns) == 1 and reruns[0].state.name == "Completed"
    child = api.child_flow_runs(reruns[0].id)
    assert len(child) == 1 and child[0].state.name == "Completed"
    states = {t.name: t.state for t in api.task_states(child[0].id)}
    changed = downstream(target)
    for s in seqs:
        for st in per_seq[s]:
            assert states[f"{st}-{sid}/{s}"] == ("Completed" if st in changed else "Cached"), (st, s, states)
            assert (ws.sequence(s).info(st).write_id == before[(s, st)]) == (st not in changed)
    assert "completed" in p.stdout
    arts = {a.key: a.data for a in api.artifacts(reruns[0].id)}
    n_cached = sum(st not in changed for s in seqs for st in per_seq[s])
    assert override in arts[f"rerun-{sid}"] and f"Cached ({n_cached})" in arts[f"rerun-{sid}"]
    assert p.stdout.count("cached") >= n_cached


def test_backfill_reprocesses_every_session_within_limit(lab, integration):
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT
    from deployments.serve import ServiceSettings
    from deployments.service_flows import config_version
    from egopressure.config import load_config

    target = cheapest_stage(integration["lab-101"].id)
    override = harmless_override(target, factor=1.02)  # a new config version (the re-run test used 1.01)
    p = _cli(lab, "backfill", "-w", str(lab.workspace), "--set", override,
             *[a for sid in SESSIONS for a in ("--session", sid)], timeout=400)
    assert p.returncode == 0, p.stdout + p.stderr
    fills = api.flow_runs(flow_name="backfill")
    assert len(fills) == 1 and fills[0].state.name == "Completed"
    version = config_version(load_config(lab.config_path, [override]))[:12]
    children = api.child_flow_runs(fills[0].id)
    assert sorted(api.tag_value(c.tags, "session")[0] for c in children) == sorted(SESSIONS)
    for c in children:
        assert c.state.name == "Completed" and f"config:{version}" in c.tags and "backfill" in c.tags
        # the changed stage and its dependents ran again, everything upstream came from the cache
        for t in api.task_states(c.id):
            assert t.state == ("Completed" if t.name.split("-", 1)[0] in downstream(target) else "Cached"), t
    # submitted at once, bounded by the process-session deployment's limit (serve --max-runs, ENQUEUE)
    with api.client() as c:
        dep = c.read_deployment_by_name(PROCESS_DEPLOYMENT)
    default_max_runs = ServiceSettings.__dataclass_fields__["max_runs"].default  # the lab's runner keeps it
    assert dep.global_concurrency_limit is not None and dep.global_concurrency_limit.limit == default_max_runs
    assert getattr(dep.concurrency_options.collision_strategy, "value", None) == "ENQUEUE"
    starts = sorted(c.start_time for c in children)
    assert starts[-1] - starts[0] < timedelta(seconds=60)  # no run waited for another to finish
    assert "backfill" in p.stdout and "ran" in p.stdout  # the live table's lines (not a terminal: one per change)


def test_prefect_yaml_deploys_to_a_work_pool(lab, tmp_path):
    """`prefect --no-prompt deploy --all` with the repository's prefect.yaml
    (its deployment and pool names changed, so the served deployments stay)."""
    import yaml

    from deployments import prefect_api as api

    repo = Path(__file__).resolve().parents[2]
    spec = yaml.safe_load((repo / "prefect.yaml").read_text())
    for d in spec["deployments"]:
        d["name"] = "yaml-check"
        d["work_pool"]["name"] = "yaml-check-pool"
        d.pop("triggers", None)  # else the lab's session events would start runs in the check pool too
    pf = tmp_path / "prefect.yaml"
    pf.write_text(yaml.safe_dump(spec, sort_keys=False))
    env = {**os.environ, **lab.env, "EGOPRESSURE_CODE_DIR": str(repo), "EGOPRESSURE_INBOX": str(lab.inbox),
           "EGOPRESSURE_WORKSPACE": str(lab.workspace)}
    prefect = str(Path(sys.executable).parent / "prefect")
    p = subprocess.run([prefect, "work-pool", "create", "yaml-check-pool", "--type", "process"], env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    p = subprocess.run([prefect, "--no-prompt", "deploy", "--all", "--prefect-file", str(pf)], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    with api.client() as c:
        deps = {f: c.read_deployment_by_name(f"{f}/yaml-check")
                for f in ("inbox-watcher", "process-session", "rerun-session", "backfill")}
        try:
            for name, d in deps.items():
                assert d.work_pool_name == "yaml-check-pool" and d.parameters["workspace"] == str(lab.workspace)
                assert d.pull_steps[0]["prefect.deployments.steps.set_working_directory"]["directory"] == str(repo)
            watcher = deps["inbox-watcher"]
            assert watcher.parameters["inbox"] == str(lab.inbox)
            assert watcher.schedules[0].schedule.interval.total_seconds() == 60
            assert deps["process-session"].entrypoint == "deployments.service_flows.process_session_service"
        finally:
            for d in deps.values():
                c.delete_deployment(d.id)  # no worker polls that pool: leave no schedule behind
