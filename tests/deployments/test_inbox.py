"""The inbox scanner and the ledger (deployments/inbox.py): plain functions,
no Prefect."""

import json
import os
import shutil
import threading
import time

import pytest

from deployments.inbox import Ledger, LedgerEntry, check_ready, content_key, find_sessions, snapshot
from tiny_session import write_tiny_session

OLD = time.time() - 3600


def _age(root, seconds_ago=3600.0):
    """Set every file's mtime `seconds_ago` in the past (a settled session)."""
    t = time.time() - seconds_ago
    for p in root.rglob("*"):
        os.utime(p, (t, t))


@pytest.fixture
def inbox(tmp_path):
    d = tmp_path / "inbox"
    d.mkdir()
    return d


def test_complete_settled_session_is_ready(inbox):
    s = write_tiny_session(inbox / "a", n_frames=3)
    _age(s)
    (c,) = find_sessions(inbox, settle_seconds=0.05)
    assert c.ready and c.path == s and c.reason == ""


def test_session_without_marker_waits(inbox):
    s = write_tiny_session(inbox / "a", n_frames=3)
    (s / "COMPLETE").unlink()
    _age(s)
    (c,) = find_sessions(inbox, settle_seconds=0.05)
    assert not c.ready and "COMPLETE" in c.reason


def test_marker_delivered_before_the_files_waits(inbox):
    """rsync copies COMPLETE (upper case sorts first) before the other files."""
    s = write_tiny_session(inbox / "a", n_frames=3)
    victim = next(p for p in sorted(s.rglob("*.png")))
    victim.unlink()
    _age(s)
    (c,) = find_sessions(inbox, settle_seconds=0.05)
    expected = json.loads((s / "COMPLETE").read_text())["files"]
    assert not c.ready and f"{expected - 1} of {expected} files" in c.reason


def test_recently_modified_session_waits(inbox):
    s = write_tiny_session(inbox / "a", n_frames=3)
    _age(s)
    os.utime(s / "session.json")  # just now
    (c,) = find_sessions(inbox, settle_seconds=30)
    assert not c.ready and "settling" in c.reason


def test_file_growing_during_the_settle_wait_is_not_ready(inbox):
    s = write_tiny_session(inbox / "a", n_frames=3)
    _age(s)
    force = s / "p_001_press_palm_low_right" / "pressure" / "force.npy"

    def grow(_seconds):  # what a slow copy does while the watcher waits
        with open(force, "ab") as f:
            f.write(b"\0" * 16)
        os.utime(force, (OLD, OLD))  # even with its old mtime preserved (cp -p)

    (c,) = find_sessions(inbox, settle_seconds=0.05, sleep=grow)
    assert not c.ready and "changed while settling" in c.reason


def test_folders_that_are_not_sessions_are_ignored(inbox):
    (inbox / "notes").mkdir()
    (inbox / "notes" / "readme.txt").write_text("x")
    (inbox / ".partial").mkdir()
    assert find_sessions(inbox, settle_seconds=0) == []


def test_missing_inbox_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="inbox folder .*nope"):
        find_sessions(tmp_path / "nope")


def test_check_ready_reads_the_marker_count(inbox):
    s = write_tiny_session(inbox / "a", n_frames=3)
    snap = snapshot(s)
    ok, _ = check_ready(s, snap, settle_seconds=10, now=snap.newest_mtime_s + 11)
    assert ok
    ok, reason = check_ready(s, snap, settle_seconds=10, now=snap.newest_mtime_s + 1)
    assert not ok and "settling" in reason


def test_content_key_follows_bytes_not_mtimes(inbox, tmp_path):
    s = write_tiny_session(inbox / "a", n_frames=3)
    key = content_key(s)
    _age(s)
    assert content_key(s) == key  # touched, same bytes
    copy = shutil.copytree(s, tmp_path / "elsewhere" / "a")
    assert content_key(copy) == key  # same content in another folder
    f = next(s.rglob("*.png"))
    f.write_bytes(f.read_bytes() + b"\0")
    assert content_key(s) != key


def test_ledger_records_once_per_session_and_content(tmp_path):
    ledger = Ledger(tmp_path / "ws")
    assert ledger.get("sess", "k1") is None and ledger.entries() == []
    ledger.record(LedgerEntry("sess", "k1", "/in/a", "run-1", "sess-k1"))
    ledger.record(LedgerEntry("other", "k9", "/in/b", "run-2"))
    time.sleep(1.1)  # started_utc has one-second resolution
    ledger.record(LedgerEntry("sess", "k2", "/in/a2", "run-3"))
    assert ledger.get("sess", "k1").flow_run_id == "run-1"
    assert {e.flow_run_id for e in ledger.entries()} == {"run-1", "run-2", "run-3"}
    assert ledger.latest_per_session()["sess"].content_key == "k2"
    assert ledger.find_session("a2").flow_run_id == "run-3"
    assert ledger.find_session("sess").flow_run_id == "run-3"
    assert ledger.find_session("unknown") is None
    # survives a restart: a new Ledger object reads the same files
    assert Ledger(tmp_path / "ws").get("sess", "k1").flow_run_id == "run-1"
    assert not list(ledger.dir.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_ledger_remembers_snapshots_so_folders_are_hashed_once(inbox, tmp_path):
    s = write_tiny_session(inbox / "a", n_frames=3)
    ledger = Ledger(tmp_path / "ws")
    snap = snapshot(s)
    assert ledger.seen(snap) is None and not ledger.is_started(snap)
    ledger.remember(snap, "tiny-0", "k1")
    assert ledger.seen(snap)["content_key"] == "k1"
    assert not ledger.is_started(snap)  # seen, but no run recorded
    ledger.record(LedgerEntry("tiny-0", "k1", str(s), "run-1"))
    assert ledger.is_started(snap)
    # the watcher skips it without stat-ing further
    assert find_sessions(inbox, settle_seconds=0, skip=ledger.is_started) == []
    os.utime(s / "session.json")  # a new snapshot: looked at again (and then its content key decides)
    assert not ledger.is_started(snapshot(s))


def test_unreadable_ledger_entry_is_a_clear_error(tmp_path):
    ledger = Ledger(tmp_path / "ws")
    ledger.record(LedgerEntry("s", "k", "/x", "r"))
    path = next(ledger.dir.glob("s--k.json"))
    path.write_text("{not json")
    with pytest.raises(ValueError, match="ledger entry .*s--k.json"):
        ledger.get("s", "k")


def test_scan_lock_is_exclusive_and_released(tmp_path):
    ledger = Ledger(tmp_path / "ws")
    other = Ledger(tmp_path / "ws")
    seen = []
    with ledger.scan_lock() as mine:
        assert mine
        def try_lock():
            with other.scan_lock() as got:
                seen.append(got)

        t = threading.Thread(target=try_lock)
        t.start()
        t.join()
    assert seen == [False]  # a second watcher on the same workspace backs off
    with other.scan_lock() as theirs:
        assert theirs  # released when the first scan ended
