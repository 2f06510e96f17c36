import os
import stat

import h5py
import numpy as np
import pytest

from egopressure.io.store import (LegacyLayoutError, SequenceStore, StoreError, Workspace, migrate_workspace, read_bytes,
                                  write_array, write_bytes_list)


def _publish(store, key="k1", value=1.0, stage="sync"):
    with store.publish(stage, key, {"a": 1}, "code-v1", {"ingest": "up"}) as out:
        write_array(out.h5, "x", np.arange(10, dtype=np.uint16).reshape(5, 2))
        out.metrics["m"] = value
        out.summary["note"] = "ok"


def test_publish_records_key_config_code_metrics(tmp_path):
    store = SequenceStore(tmp_path, "seq_a")
    _publish(store)
    info = store.info("sync")
    assert (info.key, info.config, info.code_version, info.upstream) == ("k1", {"a": 1}, "code-v1", {"ingest": "up"})
    assert info.metrics == {"m": 1.0} and info.summary == {"note": "ok"}
    assert store.has("sync") and store.has("sync", "k1") and not store.has("sync", "k2")
    with store.open("sync") as f:
        assert f["x"].chunks == (1, 2) and f["x"].compression == "lzf"
        np.testing.assert_array_equal(f["x"][()], np.arange(10).reshape(5, 2))
    # the sequence file shows one group per stage
    with h5py.File(store.dir / "sequence.h5", "r") as f:
        assert list(f) == ["sync"]
        np.testing.assert_array_equal(f["sync/x"][()], np.arange(10).reshape(5, 2))


def test_failed_write_keeps_previous_output(tmp_path):
    store = SequenceStore(tmp_path, "seq_a")
    _publish(store, key="old", value=1.0)
    with pytest.raises(RuntimeError, match="boom"):
        with store.publish("sync", "new") as out:
            out.h5["y"] = np.zeros(3)
            raise RuntimeError("boom")
    assert store.info("sync").key == "old"
    assert not list(store.dir.glob("*.tmp-*"))


def test_incomplete_file_is_not_trusted(tmp_path):
    store = SequenceStore(tmp_path, "seq_a")
    store.dir.mkdir(parents=True)
    with h5py.File(store.stage_path("sync"), "w") as f:  # a foreign / half-written file
        f.attrs["stage"] = "sync"
    (store.dir / "pose.h5").write_bytes(b"not hdf5 at all")
    assert not store.has("sync") and not store.has("pose")
    assert store.stages() == []
    with pytest.raises(StoreError, match="stage 'sync' has no complete output"):
        store.info("sync")


def test_unwritable_store_is_a_clear_error_and_publishes_nothing(tmp_path):
    if os.geteuid() == 0:
        # root ignores permission bits: make the folder path a file instead.
        (tmp_path / "store").write_text("")
        store = SequenceStore(tmp_path / "store", "seq_a")
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
        store = SequenceStore(ro, "seq_a")
    with pytest.raises(StoreError, match="seq_a"):
        _publish(store)
    assert not store.has("sync")


def test_bytes_roundtrip(tmp_path):
    store = SequenceStore(tmp_path, "s")
    blobs = [b"\xff\xd8abc", b"", b"\x00" * 7]
    with store.publish("ingest", "k") as out:
        write_bytes_list(out.h5, "color", blobs)
    with store.open("ingest") as f:
        assert [read_bytes(f["color"], i) for i in range(3)] == blobs


def test_workspace_lists_sequences_by_session(tmp_path):
    ws = Workspace(tmp_path)
    _publish(ws.sequence("s2/b"))
    _publish(ws.sequence("s1/a"))
    _publish(ws.sequence("s1/b"))
    assert ws.sessions() == ["s1", "s2"]
    assert ws.sequences() == ["s1/a", "s1/b", "s2/b"]
    assert ws.sequences("s2") == ["s2/b"]
    assert ws.sequence("s1/b").dir == ws.store_root / "s1" / "b"
    assert ws.sequence("a").id == "s1/a"  # a bare name resolves where it is unique
    with pytest.raises(StoreError, match=r"several sessions.*s1/b, s2/b"):
        ws.sequence("b")
    with pytest.raises(StoreError, match=r"no sequence 'c'.*s1/a, s1/b, s2/b"):
        ws.sequence("c")


def test_same_sequence_name_in_two_sessions_keeps_both(tmp_path):
    """The data-loss bug: one slot per sequence name let a later session replace an earlier one's stage."""
    ws = Workspace(tmp_path)
    _publish(ws.sequence("session-a/p_001_press_right"), key="first", value=1.0, stage="shape")
    _publish(ws.sequence("session-b/p_001_press_right"), key="second", value=2.0, stage="shape")
    assert ws.sequence("session-a/p_001_press_right").info("shape").key == "first"
    assert ws.sequence("session-b/p_001_press_right").info("shape").metrics == {"m": 2.0}
    a, b = ws.sequence("session-a/p_001_press_right"), ws.sequence("session-b/p_001_press_right")
    assert a.lock_dir != b.lock_dir and a.file_stem != b.file_stem


def test_invalid_sequence_and_session_names(tmp_path):
    with pytest.raises(ValueError, match="invalid sequence name"):
        SequenceStore(tmp_path, "../x")
    with pytest.raises(ValueError, match="invalid session name"):
        SequenceStore(tmp_path, "x", ".hidden")
    with pytest.raises(ValueError, match="invalid session name"):
        Workspace(tmp_path).sequence("../x/y")


def _legacy_workspace(tmp_path, session_attr="lab-1"):
    """A store of the flat pre-session layout: store/<sequence>/ingest.h5 recording its session."""
    ws = Workspace(tmp_path / "ws")
    flat = SequenceStore(ws.store_root, "p_001_press_right")
    with flat.publish("ingest", "ki") as out:
        out.h5.attrs["session"] = session_attr
    _publish(flat, key="ks")
    return ws


def test_legacy_layout_is_refused_with_how_to_migrate(tmp_path):
    ws = _legacy_workspace(tmp_path)
    for call in (ws.sequences, ws.sessions, lambda: ws.sequence("p_001_press_right"),
                 lambda: ws.sequence("lab-1/p_001_press_right")):
        with pytest.raises(LegacyLayoutError, match=r"flat layout.*p_001_press_right.*egopressure migrate"):
            call()


def test_migrate_moves_sequences_under_their_session(tmp_path):
    ws = _legacy_workspace(tmp_path)
    keys = {s: SequenceStore(ws.store_root, "p_001_press_right").info(s).key for s in ("ingest", "sync")}
    assert migrate_workspace(ws) == [("p_001_press_right", "lab-1/p_001_press_right")]
    store = ws.sequence("lab-1/p_001_press_right")
    assert {s: store.info(s).key for s in ("ingest", "sync")} == keys  # nothing recomputed, keys unchanged
    assert ws.sequences() == ["lab-1/p_001_press_right"]
    assert migrate_workspace(ws) == []  # idempotent


def test_migrate_refuses_without_a_session_and_moves_nothing(tmp_path):
    ws = _legacy_workspace(tmp_path, session_attr="")
    with pytest.raises(StoreError, match=r"ingest.h5 records no session.*nothing was moved"):
        migrate_workspace(ws)
    assert (ws.store_root / "p_001_press_right" / "sync.h5").is_file()


def test_writer_lock_admits_one_thread_at_a_time(tmp_path):
    """Threads of one process (a Dask worker's) exclude each other too: the
    POSIX record lock alone would let them all in."""
    import threading
    import time

    store = SequenceStore(tmp_path / "store", "seq")
    inside, overlaps = [], []

    def hold():
        with store.writer_lock("pose"):
            inside.append(1)
            overlaps.append(len(inside))
            time.sleep(0.05)
            inside.pop()

    threads = [threading.Thread(target=hold) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlaps == [1, 1, 1, 1]
    with store.writer_lock("shape"), store.writer_lock("pose"):  # one lock per stage
        pass


def test_bytes_of_one_length_roundtrip(tmp_path):
    """Blobs of equal length are still a list of blobs (numpy would make them one 2-D array)."""
    store = SequenceStore(tmp_path, "s")
    blobs = [bytes([i]) * 5 for i in range(4)]
    with store.publish("ingest", "k") as out:
        write_bytes_list(out.h5, "color", blobs)
    with store.open("ingest") as f:
        assert [read_bytes(f["color"], i) for i in range(4)] == blobs
