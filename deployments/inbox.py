"""The inbox: finding new, complete sessions, and the durable ledger of the
ones already started.

A session folder in the inbox is *ready* when

1. its writer's completion marker `COMPLETE` exists (docs/raw-session.md),
2. the number of files the marker records (`"files"`, counted before the
   marker was written) is present, so a copy that delivered the marker first
   (rsync sorts `COMPLETE` before lowercase names) is not ready yet, and
3. its files are stable: no file was modified in the last `settle_seconds`,
   and a second look after `settle_seconds` sees the same names, sizes and
   modification times (a copy that preserves old mtimes still changes sizes).

Each ready session gets a *content key*: a hash of every file's relative name
and bytes (`egopressure.io.raw.hash_files`). The ledger records one entry per
(session id, content key) under `<workspace>/inbox-ledger/`, written
atomically, so a session is started at most once across restarts of the
watcher and of the Prefect server; a changed session (new content) is a new
entry. Hashing a large session costs a read of its files, so the ledger also
remembers which stat snapshot (path, names, sizes, mtimes) gave which content
key, and an unchanged folder is never hashed twice.

`SettleTracker` applies the same rule to a stream of file-system notices
(the watchdog observer of `deployments.watcher`): a folder that changed is
looked at again `settle_seconds` later, and it is ready only when conditions
1-3 hold and two looks `settle_seconds` apart saw the same snapshot, exactly
what `find_sessions` requires of a scanned folder.

Pure Python: no Prefect here, so all of it is testable as plain functions.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import re
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

from egopressure.io.raw import COMPLETE_MARKER, hash_files

LEDGER_DIRNAME = "inbox-ledger"


@dataclass(frozen=True)
class Snapshot:
    """What `stat` says about a session folder: the files' relative names,
    sizes (bytes) and modification times (ns)."""

    root: str
    files: tuple[tuple[str, int, int], ...]

    @property
    def digest(self) -> str:
        h = hashlib.blake2b(digest_size=16)
        h.update(self.root.encode() + b"\0")
        for name, size, mtime in self.files:
            h.update(f"{name}\0{size}\0{mtime}\n".encode())
        return h.hexdigest()

    @property
    def newest_mtime_s(self) -> float:
        return max((m for _, _, m in self.files), default=0) / 1e9

    def count(self, exclude: str = COMPLETE_MARKER) -> int:
        return sum(1 for name, _, _ in self.files if name != exclude)


def snapshot(session_dir: str | os.PathLike) -> Snapshot:
    """Stat every file under `session_dir` (sorted by relative name)."""
    root = Path(session_dir)
    files = []
    for p in root.rglob("*"):
        try:
            st = p.stat()
        except FileNotFoundError:  # removed while we looked: the next scan sees the new state
            continue
        if p.is_file():
            files.append((p.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns))
    return Snapshot(str(root.resolve()), tuple(sorted(files)))


@dataclass(frozen=True)
class Candidate:
    """A session folder found in the inbox, and why it is or is not ready."""

    path: Path
    snapshot: Snapshot
    ready: bool
    reason: str = ""


def marker_file_count(session_dir: Path) -> int | None:
    """The file count the completion marker records, None if it has none
    (or is not JSON: an empty marker still marks completion)."""
    try:
        d = json.loads((session_dir / COMPLETE_MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    n = d.get("files") if isinstance(d, dict) else None
    return int(n) if isinstance(n, int) else None


def check_ready(session_dir: Path, snap: Snapshot, settle_seconds: float, now: float | None = None) -> tuple[bool, str]:
    """Conditions 1-2 and the mtime half of 3 of the module docstring."""
    if not (session_dir / COMPLETE_MARKER).is_file():
        return False, "no COMPLETE marker yet (still being written)"
    expected = marker_file_count(session_dir)
    if expected is not None and snap.count() < expected:
        return False, f"{snap.count()} of {expected} files present (still being copied)"
    age = (now if now is not None else time.time()) - snap.newest_mtime_s
    if age < settle_seconds:
        return False, f"a file changed {age:.1f} s ago (settling for {settle_seconds:g} s)"
    return True, ""


def find_sessions(inbox: str | os.PathLike, settle_seconds: float = 10.0, skip=lambda snap: False,
                  sleep=time.sleep) -> list[Candidate]:
    """Every session folder directly under `inbox` (folders holding a
    `session.json` or a `COMPLETE` marker), with its readiness.

    `skip(snapshot)` is asked first (the ledger knows it: nothing more to
    check). For the remaining folders that pass the marker, count and mtime
    checks, the snapshot is taken again after `settle_seconds` (one wait for
    all of them) and must be unchanged."""
    root = Path(inbox)
    if not root.is_dir():
        raise FileNotFoundError(f"inbox folder {root} does not exist")
    found: list[Candidate] = []
    pending: list[tuple[Path, Snapshot]] = []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if not ((d / "session.json").exists() or (d / COMPLETE_MARKER).exists()):
            continue
        snap = snapshot(d)
        if skip(snap):
            continue
        ok, reason = check_ready(d, snap, settle_seconds)
        if ok:
            pending.append((d, snap))
        else:
            found.append(Candidate(d, snap, False, reason))
    if pending and settle_seconds > 0:
        sleep(settle_seconds)
    for d, snap in pending:
        again = snapshot(d)
        if again == snap:
            found.append(Candidate(d, snap, True))
        else:
            found.append(Candidate(d, again, False, "files changed while settling"))
    return sorted(found, key=lambda c: c.path.name)


class SettleTracker:
    """The readiness rule of `find_sessions` for folders that file-system
    notices name, without a scan: `notice(folder, now)` when something under
    it changed, then `check(folder, now)` for each folder `due(now)` returns.

    A folder is ready when `check_ready` passes (marker, file count, no file
    modified for `settle_seconds`) and the snapshot equals the one the
    previous check took at least `settle_seconds` earlier (the scan's second
    look). A folder that is not ready is looked at again when it could be:
    when its newest file is `settle_seconds` old, or after the second look's
    wait; one without its marker or with files missing waits for the next
    notice (the copy's next file). Times are seconds on one clock (`now`)."""

    def __init__(self, settle_seconds: float, skip=lambda snap: False):
        if settle_seconds < 0:
            raise ValueError(f"settle_seconds must be >= 0, got {settle_seconds}")
        self.settle_seconds = float(settle_seconds)
        self.skip = skip
        """`skip(snapshot)`: True if this folder state was already started (the ledger)."""
        self._due: dict[Path, float] = {}
        self._looked: dict[Path, tuple[Snapshot, float]] = {}

    def notice(self, session_dir: str | os.PathLike, now: float) -> None:
        """Something under `session_dir` changed at `now`: look again once it
        can have settled (an earlier first look no longer counts)."""
        d = Path(session_dir)
        self._looked.pop(d, None)
        self._due[d] = now + self.settle_seconds

    def due(self, now: float) -> list[Path]:
        """The folders whose next look is due at `now`, oldest first."""
        return sorted((d for d, t in self._due.items() if t <= now), key=lambda d: (self._due[d], str(d)))

    def next_due(self) -> float | None:
        """When the earliest look is due (None: nothing is waiting)."""
        return min(self._due.values(), default=None)

    def retry(self, session_dir: str | os.PathLike, at: float) -> None:
        """Look at `session_dir` again at `at` (after a ready folder could not
        be handed on, e.g. the ledger was locked by a scan)."""
        self._due[Path(session_dir)] = at

    def check(self, session_dir: str | os.PathLike, now: float) -> Candidate:
        """Look at `session_dir` now. Returns a ready Candidate once (then the
        folder is forgotten until its next notice), else a not-ready one with
        the reason, having scheduled the next look where one can help."""
        d = Path(session_dir)
        self._due.pop(d, None)
        if not d.is_dir():
            self._looked.pop(d, None)
            return Candidate(d, Snapshot(str(d), ()), False, "folder is gone")
        snap = snapshot(d)
        if self.skip(snap):
            self._looked.pop(d, None)
            return Candidate(d, snap, False, "already started")
        ok, reason = check_ready(d, snap, self.settle_seconds, now)
        if not ok:
            self._looked.pop(d, None)
            if reason.startswith("a file changed"):  # young files: look when they are settle_seconds old
                self._due[d] = max(now, snap.newest_mtime_s + self.settle_seconds)
            return Candidate(d, snap, False, reason)
        first = self._looked.get(d)
        if first is not None and first[0] == snap and now - first[1] >= self.settle_seconds:
            del self._looked[d]
            return Candidate(d, snap, True)
        self._looked[d] = (snap, now)
        self._due[d] = now + self.settle_seconds
        return Candidate(d, snap, False, "settling" if first is None or first[0] == snap
                         else "files changed while settling")


def session_folder_of(inbox: str | os.PathLike, path: str | os.PathLike) -> Path | None:
    """The session folder (a direct child of `inbox`) that `path` lies in,
    None for the inbox itself, a path outside it or a hidden folder."""
    root = Path(inbox).resolve()
    try:
        rel = Path(os.path.abspath(path)).relative_to(root)
    except ValueError:
        return None
    if not rel.parts or rel.parts[0].startswith("."):
        return None
    return root / rel.parts[0]


def content_key(session_dir: str | os.PathLike) -> str:
    """Hash of every file's relative name and bytes (32 hex characters)."""
    root = Path(session_dir)
    return hash_files([p for p in root.rglob("*") if p.is_file()], root)


# -- ledger --------------------------------------------------------------------


@dataclass
class LedgerEntry:
    """One started session: which content, from where, and which flow run."""

    session_id: str
    content_key: str
    session_dir: str
    flow_run_id: str
    flow_run_name: str = ""
    deployment: str = ""
    started_utc: str = ""
    tags: list[str] = field(default_factory=list)
    recoveries: int = 0
    """How often the watcher put this run back to Scheduled after the
    orchestration lost it (`deployments.watcher.recover_lost_runs`)."""
    event_id: str = ""
    """The `egopressure.session.complete` event announced for this content
    (`deployments.watcher.emit_session_complete`); set on a *claim*, an entry
    written before the event whose `flow_run_id` is empty until the run the
    deployment trigger created is found (`deployments.watcher.resolve_claims`)."""

    @property
    def claimed(self) -> bool:
        """True while the entry is a claim whose triggered run is not known yet."""
        return not self.flow_run_id

    @property
    def key(self) -> str:
        return ledger_key(self.session_id, self.content_key)


def ledger_key(session_id: str, content: str) -> str:
    """The ledger's file stem for (session id, content key)."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", session_id).strip("._") or "session"
    return f"{safe}--{content}"


class Ledger:
    """`<workspace>/inbox-ledger/`: one JSON file per started (session,
    content), written atomically (temporary file + rename), and
    `seen/<snapshot digest>.json` mapping stat snapshots to content keys."""

    def __init__(self, workspace: str | os.PathLike):
        self.dir = Path(workspace).resolve() / LEDGER_DIRNAME

    def _ensure(self) -> None:
        (self.dir / "seen").mkdir(parents=True, exist_ok=True)

    def get(self, session_id: str, content: str) -> LedgerEntry | None:
        p = self.dir / f"{ledger_key(session_id, content)}.json"
        try:
            return LedgerEntry(**json.loads(p.read_text(encoding="utf-8")))
        except FileNotFoundError:
            return None
        except (ValueError, TypeError) as exc:
            raise ValueError(f"inbox ledger entry {p} is unreadable ({exc}); fix or remove it") from None

    def record(self, entry: LedgerEntry) -> Path:
        self._ensure()
        if not entry.started_utc:
            entry.started_utc = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        return _write_json_atomic(self.dir / f"{entry.key}.json", asdict(entry))

    def entries(self) -> list[LedgerEntry]:
        if not self.dir.is_dir():
            return []
        out = []
        for p in sorted(self.dir.glob("*.json")):
            with contextlib.suppress(ValueError, TypeError, OSError):
                out.append(LedgerEntry(**json.loads(p.read_text(encoding="utf-8"))))
        return sorted(out, key=lambda e: (e.started_utc, e.session_id))

    def latest_per_session(self) -> dict[str, LedgerEntry]:
        """The most recently started content of each session id."""
        out: dict[str, LedgerEntry] = {}
        for e in self.entries():
            out[e.session_id] = e  # entries() is sorted by start time
        return out

    def find_session(self, session: str) -> LedgerEntry | None:
        """The latest entry whose session id, or folder name, is `session`."""
        hits = [e for e in self.entries() if session in (e.session_id, Path(e.session_dir).name)]
        return hits[-1] if hits else None

    # -- snapshot -> content key cache

    def seen(self, snap: Snapshot) -> dict | None:
        try:
            return json.loads((self.dir / "seen" / f"{snap.digest}.json").read_text(encoding="utf-8"))
        except (FileNotFoundError, ValueError):
            return None

    def remember(self, snap: Snapshot, session_id: str, content: str) -> None:
        self._ensure()
        _write_json_atomic(self.dir / "seen" / f"{snap.digest}.json",
                           {"session_id": session_id, "content_key": content, "root": snap.root})

    def is_started(self, snap: Snapshot) -> bool:
        """True if this exact folder state was seen and its content started."""
        s = self.seen(snap)
        return s is not None and self.get(s["session_id"], s["content_key"]) is not None

    @contextlib.contextmanager
    def scan_lock(self) -> Iterator[bool]:
        """A non-blocking exclusive lock for one scan: yields False if another
        watcher holds it. The OS releases it if the holder dies."""
        self._ensure()
        f = open(self.dir / "watcher.lock", "a+")
        try:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
        finally:
            f.close()


def _write_json_atomic(path: Path, data: dict) -> Path:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
