"""`export_release(workspace, sequences, config)`: every annotated sequence of a
workspace to the public release layout (`egopressure.io.release`), as cached
export-stage tasks on the Dask task runner; `import_release(release_root,
workspace, sequences)`: a downloaded release slice into a workspace's store
(ingest, sync, tracking and shape published from the release's data).
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, unmapped

from egopressure.config import RuntimeConfig
from flows.runtime import make_task_runner, tracking_uri, workspace_dirs
from tasks.learn import import_release_task
from tasks.stages import STAGE_TASKS
from tasks.mlflow_records import create_run, end_run


@flow(name="export-release", log_prints=True)
def export_release(workspace: str, sequences: list[str] | None = None, config: dict | None = None,
                   sessions: list[str] | None = None) -> list[dict]:
    """Export the sequences with a `shape` stage (of `sessions`, if given; or the
    named ones: ids `<session>/<sequence>` or bare names unique in the
    workspace), each session to its own release root
    (`egopressure.io.release.release_root_for`); `config` holds `ExportConfig`
    fields under "export" and runtime settings under "runtime". Returns one row
    per sequence: sequence (its id), computed, key, summary."""
    from egopressure.io.release import ExportConfig

    logger = get_run_logger()
    config = dict(config or {})
    cfg = ExportConfig.model_validate(config.get("export", {}))
    rt = RuntimeConfig.model_validate(config.get("runtime", {}))
    ws = workspace_dirs(workspace)
    if sequences:
        names = [ws.sequence(n).id for n in sequences]
    else:
        names = [n for s in (sessions or ws.sessions()) for n in ws.sequences(s) if ws.sequence(n).has("shape")]
    uri = tracking_uri(rt, ws)
    art = (ws.root / "mlartifacts").as_uri() if uri.startswith("sqlite:") else None
    run = create_run(uri, rt.mlflow_experiment, f"export-release {ws.root.name}", tags={"flow": "export_release"},
                     artifact_location=art)
    task = STAGE_TASKS["export"].with_options(result_storage=ws.results_dir)  # the pipeline's own export task
    futures = [task.submit(store_root=str(ws.store_root), sequence=name, upstream=_published(ws.sequence(name)),
                           cfg=cfg.model_dump(mode="json"), mlflow=run) for name in names]
    rows, failed = [], []
    for name, fut in zip(names, futures):
        try:
            res = fut.result()
            computed = res.computed and fut.state.name != "Cached"  # a cache hit returns the manifest of its run
            rows.append({"sequence": name, "computed": computed, "key": res.key, "summary": res.summary})
        except Exception as exc:  # noqa: BLE001 - other sequences are independent
            failed.append(name)
            rows.append({"sequence": name, "computed": None, "key": "", "error": str(exc)})
            logger.error(f"export {name}: {exc}")
    end_run(run, "FAILED" if failed else "FINISHED")
    if failed:
        raise RuntimeError(f"export failed for {failed}")
    return rows


def _published(store) -> dict:
    """The export's upstream refs from what the store holds (an optional one absent: None)."""
    from egopressure.stages.contract import StageRef
    from egopressure.stages.registry import STAGES

    return {k: StageRef.of(store, k) if store.has(k) else None for k in STAGES["export"].upstream}


@flow(name="import-release", log_prints=True)
def import_release(release_root: str, workspace: str, sequences: list[str] | None = None,
                   config: dict | None = None, session: str | None = None) -> list[dict]:
    """Import release sequences (every complete one under `release_root`, or the
    named ones) as session `session` (default: the release root's folder name).
    Returns one row per sequence: sequence (its id in the workspace), stages."""
    from egopressure.io.release_import import list_release_sequences, release_session_name
    from egopressure.io.store import sequence_id

    ws = workspace_dirs(workspace)
    session = session or release_session_name(release_root)
    names = sequences or [s for _, s in list_release_sequences(release_root)]
    futures = import_release_task.map(release_root=unmapped(str(Path(release_root).resolve())), sequence=names,
                                      workspace=unmapped(str(ws.root)), cfg=unmapped(config or {}),
                                      session=unmapped(session))
    return [{"sequence": sequence_id(session, n), "stages": f.result()} for n, f in zip(names, futures)]


def run_export_release(workspace: str, sequences: list[str] | None = None, config: dict | None = None,
                       sessions: list[str] | None = None) -> list[dict]:
    """Run the flow on the Dask task runner of the runtime config."""
    rt = RuntimeConfig.model_validate((config or {}).get("runtime", {}))
    return export_release.with_options(task_runner=make_task_runner(rt))(str(Path(workspace).resolve()), sequences,
                                                                         config, sessions)
