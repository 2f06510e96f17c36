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
from tasks.learn import export_sequence_task, import_release_task
from tasks.mlflow_records import create_run, end_run


@flow(name="export-release", log_prints=True)
def export_release(workspace: str, sequences: list[str] | None = None, config: dict | None = None) -> list[dict]:
    """Export the sequences with a `shape` stage (or the named ones); `config`
    holds `ExportConfig` fields under "export" and runtime settings under
    "runtime". Returns one row per sequence: sequence, computed, key, summary."""
    from egopressure.io.release import ExportConfig

    logger = get_run_logger()
    config = dict(config or {})
    cfg = ExportConfig.model_validate(config.get("export", {}))
    rt = RuntimeConfig.model_validate(config.get("runtime", {}))
    ws = workspace_dirs(workspace)
    names = sequences or [n for n in ws.sequences() if ws.sequence(n).has("shape")]
    uri = tracking_uri(rt, ws)
    art = (ws.root / "mlartifacts").as_uri() if uri.startswith("sqlite:") else None
    run = create_run(uri, rt.mlflow_experiment, f"export-release {ws.root.name}", tags={"flow": "export_release"},
                     artifact_location=art)
    task = export_sequence_task.with_options(result_storage=ws.results_dir)
    futures = task.map(store_root=unmapped(str(ws.store_root)), sequence=names,
                       cfg=unmapped(cfg.model_dump(mode="json")), mlflow=unmapped(run))
    rows, failed = [], []
    for name, fut in zip(names, futures):
        try:
            res = fut.result()
            rows.append({"sequence": name, "computed": res.computed, "key": res.key, "summary": res.summary})
        except Exception as exc:  # noqa: BLE001 - other sequences are independent
            failed.append(name)
            rows.append({"sequence": name, "computed": None, "key": "", "error": str(exc)})
            logger.error(f"export {name}: {exc}")
    end_run(run, "FAILED" if failed else "FINISHED")
    if failed:
        raise RuntimeError(f"export failed for {failed}")
    return rows


@flow(name="import-release", log_prints=True)
def import_release(release_root: str, workspace: str, sequences: list[str] | None = None,
                   config: dict | None = None) -> list[dict]:
    """Import release sequences (every complete one under `release_root`, or the named ones)."""
    from egopressure.io.release_import import list_release_sequences

    ws = workspace_dirs(workspace)
    names = sequences or [s for _, s in list_release_sequences(release_root)]
    futures = import_release_task.map(release_root=unmapped(str(Path(release_root).resolve())), sequence=names,
                                      workspace=unmapped(str(ws.root)), cfg=unmapped(config or {}))
    return [{"sequence": n, "stages": f.result()} for n, f in zip(names, futures)]


def run_export_release(workspace: str, sequences: list[str] | None = None, config: dict | None = None) -> list[dict]:
    """Run the flow on the Dask task runner of the runtime config."""
    rt = RuntimeConfig.model_validate((config or {}).get("runtime", {}))
    return export_release.with_options(task_runner=make_task_runner(rt))(str(Path(workspace).resolve()), sequences,
                                                                         config)
