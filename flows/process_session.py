"""`process_session`: one raw session -> every stage of every sequence.

Sequences are independent (once a participant's β-calibration is done) and
run in parallel on the Dask task runner; within a sequence the stages chain.
Each stage is a cached task keyed by its stage key, so a re-run computes only
what a config or input change affects. One MLflow run per flow run, one nested
run per sequence.

The flow run carries the session's tags (session, participants, sequences);
its stage task runs carry none, not even the tags of a `prefect.tags` block
around the flow call: Prefect asks the server for a concurrency slot of
every tag of every task run before it starts (`tag:<tag>` limits), whether
or not a limit exists, and that request cost 0.6 s per task on 2 cores, the
largest part of the orchestration's overhead (docs/performance.md). A task
run's name, `<stage>-<session>/<sequence>`, says which sequence it is.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.context import TagsContext
from prefect.states import State

from egopressure.config import PipelineConfig, config_to_yaml, validate_config
from egopressure.fit.calibration import calibration_plan
from egopressure.io.raw import read_raw_session
from egopressure.io.store import sequence_id
from egopressure.stages.ingest import raw_ref
from egopressure.stages.qa import groundtruth_for
from egopressure.stages.registry import STAGES
from egopressure.status import save_run_config, workspace_config
from flows.failures import ORCHESTRATION_LOST, failed_on_its_own
from flows.intake import duplicate_state
from flows.monitoring import publish_run_views, session_tags, tag_current_flow_run
from flows.qa_publish import publish_qa
from flows.runtime import (RunRecord, artifact_location, make_task_runner, submit_stage, torch_threads,
                           tracking_uri, workspace_dirs)
from tasks.stages import STAGE_TASKS
from tasks.mlflow_records import MlflowProgress, create_run, end_run


@flow(name="process-session", log_prints=True)
def process_session(session_dir: str, workspace: str, config: dict[str, Any] | None = None,
                    content_key: str | None = None) -> list[dict] | State:
    """Process every sequence of the raw session at `session_dir` into the
    workspace's store. `config` is a (partial) pipeline config mapping; None:
    the config the workspace runs (`egopressure.status.workspace_config`: its
    service's, else its latest run's). `content_key` (the inbox's hash of the
    session's files) marks an intake run: the trigger's and the watcher's
    runs pass it, and a second intake run of the same content ends at once
    as Cancelled, naming the first (`flows.intake`).
    Returns one row per stage task: sequence, stage, status (ran / cached /
    failed), stage key and metrics."""
    logger = get_run_logger()
    if (duplicate := duplicate_state(session_dir, content_key)) is not None:
        return duplicate
    ws = workspace_dirs(workspace)
    cfg = validate_config(config) if config is not None else workspace_config(ws)
    tag_current_flow_run(session_tags(session_dir))  # session, participant, sequence tags in the UI
    session = read_raw_session(session_dir)
    uri = tracking_uri(cfg.runtime, ws)
    parent = create_run(uri, cfg.runtime.mlflow_experiment, f"process_session {session.session_id}",
                        tags={"session": session.session_id, "flow": "process_session"},
                        artifact_location=artifact_location(uri, ws))
    _log_config(parent, cfg)
    save_run_config(ws, cfg, f"{session.session_id}-{parent.run_id[:8]}")  # what `egopressure status` compares with
    threads, host_threads = cfg.runtime.torch_threads, torch_threads(cfg.runtime)  # None: sized on the worker

    tasks = {name: t.with_options(result_storage=ws.results_dir, retries=cfg.runtime.task_retries,
                                  timeout_seconds=cfg.runtime.stage_timeout(name))
             for name, t in STAGE_TASKS.items()}
    sections = {name: cfg.section(entry.section).model_dump(mode="json") for name, entry in STAGES.items()}
    record = RunRecord()
    chains: dict[str, dict[str, Any]] = {}
    seq_runs = {}
    # β-calibration sequences first: every other sequence of that participant and hand waits for its betas
    plan = calibration_plan({name: seq.meta for name, seq in session.sequences.items()})
    order = sorted(session.sequences, key=lambda n: plan[n] != n)
    for name in order:
        seq = session.sequences[name]
        seq_runs[name] = create_run(uri, cfg.runtime.mlflow_experiment, name, parent_run_id=parent.run_id, tags={
            "session": session.session_id, "sequence": name, "participant": seq.meta.participant_id,
            "hand_side": seq.meta.hand_side, "gesture": seq.meta.gesture})
        common = dict(store_root=str(ws.store_root), sequence=sequence_id(session.session_id, name),
                      mlflow=seq_runs[name], torch_threads=threads)
        raw = raw_ref(session, name)
        inputs = {"raw": raw, "groundtruth": groundtruth_for(raw=raw)}  # what no stage of the sequence produces
        calibration_chain = chains.get(plan[name], {}) if plan[name] not in (None, name) else {}
        with TagsContext(current_tags=set()):  # untagged task runs: see the module docstring
            f = {}
            for stage, entry in STAGES.items():  # the DAG is the registry's upstream declarations
                if not entry.applies_to(plan[name] == name):
                    continue
                upstream = {k: f[k] if k in f else calibration_chain.get(k, inputs.get(k)) for k in entry.upstream}
                device = {"device": cfg.runtime.device} if entry.device else {}
                f[stage] = submit_stage(tasks[stage], entry, cfg.runtime, upstream=upstream, cfg=sections[stage],
                                        host_threads=host_threads, **common, **device)  # GPU=1 if cuda
        chains[name] = f

    failed = []
    stage_errors = 0  # failures of a stage itself, not of the orchestration around it
    for name, futures in chains.items():
        seq_failed = False
        for stage_name, fut in futures.items():
            try:
                res = fut.result()
                record.add(name, stage_name, fut.state.name, res.computed, res.key, res.metrics, summary=res.summary)
            except Exception as exc:  # record and keep going: other sequences are independent
                state = fut.state.name if fut.state else "Failed"
                error = str(exc)
                if fut.state is not None and not fut.state.is_final():  # Pending / NotReady: it never ran
                    error = f"not run (state {state}; a stage it depends on failed, or the API was unreachable): {exc}"
                if isinstance(exc, TimeoutError):
                    error = (f"timed out after runtime.stage_timeout_s.{stage_name} = "
                             f"{cfg.runtime.stage_timeout(stage_name):g} s per attempt ({exc})")
                stage_errors += failed_on_its_own(fut.state, exc)
                record.add(name, stage_name, state, None, error=error)
                logger.error(f"{name}: stage {stage_name}: {error}")
                seq_failed = True
        end_run(seq_runs[name], "FAILED" if seq_failed else "FINISHED")
        if seq_failed:
            failed.append(name)
    qa_ok = [r for r in record.rows if r["stage"] == "qa" and not r.get("error")]
    try:  # the QA report and MLflow artifacts; the stage outputs are published whatever happens here
        qa_page = publish_qa(ws.root, session.session_id, [r["sequence"] for r in qa_ok],
                             [r["sequence"] for r in qa_ok if r["status"] == "ran"], parent, seq_runs)
        if qa_page is not None:
            logger.info(f"QA report: {qa_page}")
    except Exception as exc:  # noqa: BLE001
        logger.error(f"QA report of session {session.session_id} failed: {type(exc).__name__}: {exc}")
    publish_run_views(session.session_id, record.rows, ws.reports_dir, parent)  # table artifacts, HTML report
    end_run(parent, "FAILED" if failed else "FINISHED")
    if failed:
        errors = "; ".join(f"{r['sequence']}/{r['stage']}: {r['error']}" for r in record.rows if r["error"])
        lost = "" if stage_errors else f"{ORCHESTRATION_LOST} (no stage failed on its own; run it again): "
        raise RuntimeError(f"{lost}{len(failed)} sequence(s) failed: {errors}")
    return record.rows


def _log_config(target, cfg: PipelineConfig) -> None:
    progress = MlflowProgress(target)
    progress.params(cfg.model_dump(mode="json"))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "config.yaml"
        p.write_text(config_to_yaml(cfg))
        progress.artifact(str(p), "config")


def run_process_session(session_dir: str | Path, workspace: str | Path, cfg: PipelineConfig) -> list[dict]:
    """Run the flow with the task runner the runtime config asks for."""
    runner = make_task_runner(cfg.runtime)
    return process_session.with_options(task_runner=runner)(
        str(Path(session_dir).resolve()), str(Path(workspace).resolve()), cfg.model_dump(mode="json"))
