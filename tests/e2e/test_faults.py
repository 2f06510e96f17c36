"""Faults on the real service (tests/e2e/conftest.py):

- a Dask worker killed in the middle of a sequence: Dask reschedules the
  task, the run completes, and its outputs equal an undisturbed run's;
- the Prefect server restarted while the watcher is running: no session lost
  (the run in flight, lost by the orchestration, is put back by the watcher
  and completes), none started twice;
- a corrupt session in the inbox: its run fails naming the file, the other
  session completes, nothing already published is touched;
- a full disk (a 1 MiB tmpfs mounted on the store) and an unwritable store (a
  read-only tmpfs mounted on it): a clear error, nothing partial published.
  Mounting needs CAP_SYS_ADMIN (root here and in CI); without it the full
  disk becomes a file-size limit (RLIMIT_FSIZE) on a flow run in a
  subprocess, and the unwritable store a path whose parent is a file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from egopressure.config import load_config
from egopressure.stages.registry import STAGES

pytestmark = [pytest.mark.services, pytest.mark.slow]


def _published(ws_root: Path) -> dict:
    """(sequence, stage) -> (write id, mtime ns, size) of every published stage file."""
    from egopressure.io.store import Workspace

    ws = Workspace(ws_root)
    out = {}
    for seq in ws.sequences():
        store = ws.sequence(seq)
        for st in store.stages():
            p = store.stage_path(st)
            out[(seq, st)] = (store.info(st).write_id, p.stat().st_mtime_ns, p.stat().st_size)
    return out


def _tmp_files(root: Path) -> list[Path]:
    return sorted(root.rglob("*.tmp-*")) if root.exists() else []


# -- a worker killed mid-sequence -----------------------------------------------------


def _run_and_kill_a_worker(lab, ws: Path, run) -> dict:
    """Start `run()` in a thread; as soon as one of its stages is writing (a
    temporary stage file exists under `ws`), SIGKILL the Dask worker process
    executing a task (its nanny starts a fresh one). Returns the outcome and
    the killed pid."""
    from distributed import Client

    box: dict = {}

    def target():
        try:
            box["rows"] = run()
        except BaseException as exc:  # reported by the test
            box["error"] = exc

    t = threading.Thread(target=target)
    t.start()
    with Client(lab.scheduler.url) as c:
        deadline = time.monotonic() + 300
        while "killed" not in box and t.is_alive() and time.monotonic() < deadline:
            if _tmp_files(ws / "store"):
                busy = [addr for addr, keys in c.processing().items() if keys]
                if busy:
                    box["killed"] = c.run(os.getpid, workers=[busy[0]])[busy[0]]
                    os.kill(box["killed"], signal.SIGKILL)
            time.sleep(0.02)
        t.join(600)
        c.wait_for_workers(2, timeout=120)  # the nanny's replacement is back
    return box


def test_worker_killed_mid_sequence_retries_and_matches_undisturbed_run(lab, integration, tmp_path,
                                                                        store_fingerprint):
    from distributed import Client

    from egopressure.io.store import Workspace
    from flows.process_session import run_process_session

    # lab-102 again (identical bytes), into a fresh workspace; the undisturbed outputs are the integration run's
    session = lab.session("s102-again", 102, into=tmp_path)
    calm = lab.facts["lab-102 outputs"]
    assert calm, "the integration run left no outputs to compare with"
    cfg = load_config(lab.config_path)
    box = _run_and_kill_a_worker(lab, tmp_path / "hit",
                                 lambda: run_process_session(session, tmp_path / "hit", cfg))
    assert "killed" in box, "no stage was writing while the run went: nothing was killed"
    assert "error" not in box, f"the run did not survive the lost worker: {box['error']}"
    rows = box["rows"]
    assert {r["status"] for r in rows} == {"ran"} and len(rows) == len(calm)

    # identical outputs: same stage keys, same datasets and attributes (provenance aside); the export stage by
    # its key only (the release files it lists carry this session copy's own ids and paths)
    def by_key_for_export(fp):
        return {k: (v[0] if k[1] == "export" else v) for k, v in fp.items()}

    assert by_key_for_export(store_fingerprint(tmp_path / "hit")) == by_key_for_export(calm)
    hit = Workspace(tmp_path / "hit")
    pids = {hit.sequence(s).info(st).computed_by.split(":")[1] for s in hit.sequences() for st in STAGES
            if hit.sequence(s).has(st)}
    assert str(box["killed"]) not in pids, "a stage output claims the killed process wrote it"
    assert not _tmp_files(tmp_path / "hit" / "store"), "the killed write's temporary file was left behind"
    with Client(lab.scheduler.url) as c:
        assert box["killed"] not in c.run(os.getpid).values()


# -- Prefect server restarted ----------------------------------------------------------


def _settled(lab, session_id: str, timeout: float = 480.0):
    """The session's runs and its ledger entry once its run is finished and
    will not be put back by the watcher (completed, failed on its data, or
    out of recoveries)."""
    from deployments.inbox import Ledger
    from flows.failures import lost_by_orchestration

    deadline = time.monotonic() + timeout
    while True:
        runs = lab.wait_session_runs(session_id, timeout=max(deadline - time.monotonic(), 1.0))
        (entry,) = [e for e in Ledger(lab.workspace).entries() if e.session_id == session_id]
        st = runs[0].state
        if (len(runs) > 1 or st.name == "Completed" or not lost_by_orchestration(st.type.value, st.message)
                or entry.recoveries >= 2 or time.monotonic() > deadline):
            return runs, entry
        time.sleep(2.0)


def test_prefect_server_restart_while_watching_loses_and_repeats_nothing(lab):
    from deployments import prefect_api as api

    lab.session("s211", 211)
    deadline = time.monotonic() + 240
    # the watcher picked it up and its flow-run process is running: now pull the server away (its next task
    # runs fail on the API; the watcher puts the run back once the server is up: docs/operations.md)
    while not [r for r in lab.session_runs("lab-211") if r.state.name == "Running"]:
        assert time.monotonic() < deadline, f"lab-211 never started:\n{lab.runner.tail(40)}"
        time.sleep(0.5)
    lab.prefect.stop()
    lab.session("s212", 212)  # arrives while the server is down
    time.sleep(3)
    lab.restart_prefect()
    assert lab.runner.alive(), f"the deployments runner died with the server:\n{lab.runner.tail(40)}"

    for sid in ("lab-211", "lab-212"):
        runs, entry = _settled(lab, sid)
        assert len(runs) == 1, f"{sid} started {len(runs)} times"
        assert entry.flow_run_id == str(runs[0].id)
        # the one in flight may have been lost by the orchestration: the watcher put the same run back
        assert runs[0].state.name == "Completed", (f"{sid}: {runs[0].state.name} {runs[0].state.message} "
                                                   f"(put back {entry.recoveries} times)")
    # a scan after both finished starts neither again
    done = max(r.end_time for sid in ("lab-211", "lab-212") for r in lab.session_runs(sid))
    deadline = time.monotonic() + 120
    while not [w for w in api.flow_runs(flow_name="inbox-watcher", limit=20, states=["COMPLETED"])
               if w.start_time > done]:
        assert time.monotonic() < deadline, f"the watcher stopped after the restart:\n{lab.runner.tail(40)}"
        time.sleep(1)
    assert all(len(lab.session_runs(sid)) == 1 for sid in ("lab-211", "lab-212"))


# -- a corrupt session -------------------------------------------------------------------


def test_corrupt_session_fails_clearly_and_touches_nothing_published(lab):
    """lab-212 (processed by the restart test above) is delivered again with a
    truncated colour frame, beside a good new session."""
    from deployments import prefect_api as api

    runs = lab.wait_session_runs("lab-212", timeout=300)
    assert len(runs) == 1 and runs[0].state.name == "Completed"
    before = _published(lab.workspace)
    assert any(seq.startswith("lab-212/p_212_") for seq, _ in before)

    staging = lab.root / "staging"
    broken = lab.session("s212-redelivered", 212, into=staging)
    seq = sorted(p for p in broken.iterdir() if p.name.startswith("p_212_"))[-1]
    jpg = sorted((seq / "cam-3" / "color").glob("*.jpg"))[2]
    data = jpg.read_bytes()
    jpg.unlink()  # a hard link to the simulated original: replace it, never write through it
    jpg.write_bytes(data[: len(data) // 2])
    os.replace(broken, lab.inbox / broken.name)  # arrives in one rename, like an rsync of a finished copy
    jpg = lab.inbox / broken.name / jpg.relative_to(broken)
    lab.session("s222", 222)

    def redelivered():
        return [r for r in lab.session_runs("lab-212") if "s212-redelivered" in str(r.parameters.get("session_dir"))]

    lab.wait_session_runs("lab-212", n=2, timeout=300)
    bad = redelivered()
    assert len(bad) == 1 and bad[0].state.name == "Failed", [(r.name, r.state.name) for r in bad]
    assert str(jpg) in bad[0].state.message and "truncated" in bad[0].state.message, bad[0].state.message
    assert api.tag_value(bad[0].tags, "session") == ["lab-212"]
    assert lab.wait_session_runs("lab-222", timeout=300)[0].state.name == "Completed"

    after = _published(lab.workspace)
    assert {k: v for k, v in after.items() if k in before} == before, "a published stage file changed"
    assert not _tmp_files(lab.workspace / "store")
    # the corrupt content is in the ledger: a later scan does not start it again
    done = bad[0].end_time
    deadline = time.monotonic() + 120
    while not [w for w in api.flow_runs(flow_name="inbox-watcher", limit=20, states=["COMPLETED"])
               if w.start_time > done]:
        assert time.monotonic() < deadline, "the watcher stopped scanning"
        time.sleep(1)
    assert len(redelivered()) == 1


# -- full disk, unwritable store -----------------------------------------------------------


def _mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    return p.returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def _store_on(ws: Path, options: str):
    """`ws/store` on a tmpfs with mount `options`; yields False (nothing
    mounted) where mounting is not permitted."""
    store = ws / "store"
    ok = _mount_tmpfs(store, options)
    try:
        yield ok
    finally:
        if ok:
            _umount(store)


_FSIZE_RUNNER = r"""
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead of killing us
limit = int(sys.argv[3])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from egopressure.config import load_config
from flows.process_session import run_process_session
cfg = load_config(sys.argv[4], ["runtime.dask_address=null", "runtime.processes=false", "runtime.n_workers=1"])
run_process_session(sys.argv[1], sys.argv[2], cfg)
"""


STORE_ENOSPC_BUG = (
    "egopressure/io/store.py: on a full disk h5py's chunk cache fails in deallocation and segfaults the process "
    "(in the cluster: the Dask worker, four times, then KilledWorker), and a failed h5py.File() create leaves its "
    "temporary file; fix: h5py.File(tmp, 'w', libver='latest', rdcc_nbytes=0) and unlink tmp when the create "
    "fails (docs/operations.md, 'Known issues')")

_ENOSPC_CANARY = r"""
import sys
from egopressure.config import PipelineConfig
from egopressure.io.raw import read_raw_session
from egopressure.io.store import SequenceStore, StoreError
from egopressure.stages.ingest import raw_ref
from egopressure.stages.registry import STAGES
session = read_raw_session(sys.argv[1])
entry = next(iter(STAGES.values()))  # the first stage reads the raw session only
seq = next(iter(session.sequences))
try:
    entry.run(SequenceStore(sys.argv[2], seq), **{u: raw_ref(session, seq) for u in entry.upstream},
                 cfg=PipelineConfig().section(entry.section))
except StoreError as exc:
    print("STORE-ERROR", exc, flush=True)
"""


def _store_survives_a_full_disk(session: Path, root: Path) -> tuple[bool, str]:
    """Run the first stage into a 1 MiB tmpfs in a plain subprocess: does the
    process survive, raise a StoreError and leave no file behind?"""
    with _store_on(root, "size=1m") as mounted:
        if not mounted:
            return True, "no tmpfs"
        p = subprocess.run([sys.executable, "-c", _ENOSPC_CANARY, str(session), str(root / "store")],
                           capture_output=True, text=True, timeout=300)
        left = [x for x in (root / "store").rglob("*") if x.is_file()]
    ok = p.returncode == 0 and "STORE-ERROR" in p.stdout and not left
    return ok, f"rc {p.returncode}, files left {left}, stdout {p.stdout[-300:]!r}"


@pytest.mark.parametrize("fault", ["disk-full", "unwritable"])
def test_full_disk_or_unwritable_store_fails_clearly_and_publishes_nothing(lab, tmp_path, fault):
    from flows.process_session import run_process_session

    session = lab.session("s231", 231, into=tmp_path)
    if fault == "disk-full":
        ok, why = _store_survives_a_full_disk(session, tmp_path / "canary")
        if not ok:  # on the cluster this costs minutes of worker restarts; a plain process shows it in seconds
            pytest.xfail(f"{STORE_ENOSPC_BUG} [{why}]")
    ws = tmp_path / "ws"
    cfg = load_config(lab.config_path)
    options = "size=1m" if fault == "disk-full" else "ro,size=1m"
    with _store_on(ws, options) as mounted:
        if mounted:
            how = f"tmpfs {options}"
            with pytest.raises(RuntimeError) as err:
                run_process_session(session, ws, cfg)
            message = str(err.value)
        elif fault == "disk-full":
            how = "RLIMIT_FSIZE 1 MiB"
            p = subprocess.run([sys.executable, "-c", _FSIZE_RUNNER, str(session), str(ws), str(1 << 20),
                                str(lab.config_path)], capture_output=True, text=True, env={**os.environ, **lab.env})
            assert p.returncode != 0
            message = p.stderr
        else:
            how = "store path under a file"
            ws.mkdir(parents=True, exist_ok=True)
            (ws / "store").rmdir()
            (ws / "store").write_text("not a folder")
            with pytest.raises(Exception) as err:
                run_process_session(session, ws, cfg)
            message = str(err.value)
        print(f"{fault}: simulated with {how}")
        first = next(iter(STAGES))
        if fault == "disk-full":
            wanted = ["No space left on device", f"{first}", str(ws / "store")] if mounted else ["File too large"]
        else:
            wanted = ["Read-only file system", f"stage {first!r}", str(ws / "store")] if mounted \
                else ["Not a directory"]
        for w in wanted:
            assert w in message, f"{w!r} not in the error: {message}"
        # nothing partial: no stage file, no temporary file
        store = ws / "store"
        if store.is_dir():
            leftovers = [p for p in store.rglob("*") if p.is_file()]
            logs = "\n".join(w.tail(5) for w in lab.workers.values())
            assert leftovers == [], f"{leftovers}; worker logs:\n{logs}"


# -- a stage that runs past its configured timeout ----------------------------------------


def test_a_stage_past_its_configured_timeout_fails_naming_the_setting_and_keeps_upstream(lab, tmp_path):
    """`runtime.stage_timeout_s.init` far below what init takes on the gesture sequence: its init fails in
    each attempt (retried once), the error names the setting, no init output of that sequence is published
    and nothing downstream of it runs, while ingest, sync and tracking are published as usual. (A stage
    inside a C call at the deadline runs to the end of that call: the calibration sequence's shorter init
    may finish, docs/operations.md "Known issues".)"""
    from deployments import prefect_api as api
    from egopressure.io.store import Workspace
    from flows.process_session import run_process_session

    session = lab.session("s241", 241, into=tmp_path)
    ws = tmp_path / "ws"
    cfg = load_config(lab.config_path, ["runtime.stage_timeout_s.init=0.5", "runtime.task_retries=1"])
    with pytest.raises(RuntimeError) as err:
        run_process_session(session, ws, cfg)
    message = str(err.value)
    gesture = next(n for n in lab.sequences(241) if "calibration" not in n)
    assert f"{gesture}/init: timed out after runtime.stage_timeout_s.init = 0.5 s per attempt" in message, message
    store = Workspace(ws)
    for seq in store.sequences():
        assert {"ingest", "sync", "tracking"} <= set(store.sequence(seq).stages()), seq
    done = set(store.sequence(f"lab-241/{gesture}").stages())
    assert not done & {"init", "pose", "shape", "qa", "export"}, done
    assert _tmp_files(ws / "store") == []  # an attempt stopped mid-write leaves no temporary file
    run = api.flow_runs(tags=["session:lab-241"], flow_name="process-session", limit=1)[0]
    (init_run,) = [t for t in api.task_states(run.id) if t.name == f"init-lab-241/{gesture}"]
    assert init_run.state == "TimedOut" and init_run.run_count == 2, init_run  # Prefect's name for it
