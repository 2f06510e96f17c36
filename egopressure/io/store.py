"""The HDF5 store: one folder per (session, sequence), one HDF5 file per
stage, published atomically.

```
<workspace>/store/<session>/<sequence>/
    sequence.h5          the sequence's file: one group per stage (HDF5
                         external links to the stage files below), rebuilt on
                         every publish; open it with h5py to browse everything
    ingest.h5            one file per stage: its datasets, and as attributes
    sync.h5              its stage key, config, code version, upstream keys,
    ...                  summary metrics, write id and completion flag
```

Why a file per stage and not groups inside one file: HDF5 is not safe against
a process killed mid-write (the whole file, earlier stages included, can be
left unreadable), and only a file rename is atomic. So a stage writes
`<stage>.h5.tmp-<id>`, flushes, marks itself complete and renames onto
`<stage>.h5`; a killed run leaves at most a temporary file that no reader
trusts and the next writer removes. The per-sequence `sequence.h5` keeps the
"one file per sequence, a group per stage" view for people browsing with h5py.

Sessions are namespaced because sequence names are `<participant>_<gesture>_<hand>`:
a participant who records a gesture again in a later session gets the same
name, and one slot per name would let the later session silently replace the
earlier one's annotations. A sequence is addressed by its id
`<session>/<sequence>`; `Workspace.sequence` also takes a bare sequence name
where it is unique in the workspace. A store of the earlier flat layout
(`store/<sequence>/`) is refused until `egopressure migrate` has moved it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import socket
import threading
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

STORE_DIRNAME = "store"
INDEX_NAME = "sequence.h5"
_TMP_MARK = ".tmp-"


class StoreError(RuntimeError):
    """A stage output is missing, incomplete or cannot be written."""


class LegacyLayoutError(StoreError):
    """The workspace's store has the flat pre-session layout (`store/<sequence>/`)."""


def check_name(what: str, name: str) -> str:
    """A session or sequence name as a folder name: non-empty, no "/", no leading "."."""
    if not name or "/" in name or "\\" in name or name.startswith(".") or name != name.strip():
        raise ValueError(f"invalid {what} name {name!r} (a folder name: no '/', no leading '.')")
    return name


def sequence_id(session: str, sequence: str) -> str:
    """The workspace-wide id of a sequence: `<session>/<sequence>` (bare `sequence` without a session)."""
    return f"{session}/{sequence}" if session else sequence


def split_sequence_id(seq_id: str) -> tuple[str, str]:
    """`<session>/<sequence>` -> (session, sequence); a bare name -> ("", name)."""
    session, _, sequence = seq_id.rpartition("/")
    return session, sequence


@dataclass(frozen=True)
class StageInfo:
    """What a published stage file records about itself."""

    stage: str
    key: str
    config: dict[str, Any]
    code_version: str
    upstream: dict[str, str]
    metrics: dict[str, float]
    summary: dict[str, Any]
    write_id: str
    created_utc: str
    computed_by: str = ""
    """host:pid of the process that computed it (provenance)."""
    inputs: dict[str, dict] = field(default_factory=dict)
    """The inputs that are not stage outputs (a raw sequence): name -> {kind, path, key, sequence}, so that
    `egopressure status` can tell when one has changed since."""


@dataclass
class StageWriter:
    """Handed to a stage while it writes: `h5` is the (temporary) file, fill
    `metrics` (float summaries) and `summary` (small JSON-able extras)."""

    h5: h5py.File
    metrics: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


class SequenceStore:
    """All stage outputs of one sequence, under `<root>/<session>/<sequence>/`
    (`<root>/<sequence>/` for a store outside a workspace, session "")."""

    def __init__(self, root: str | os.PathLike, sequence: str, session: str = ""):
        self.root = Path(root)
        self.sequence = check_name("sequence", sequence)
        self.session = check_name("session", session) if session else ""
        self.dir = self.root / self.session / sequence if session else self.root / sequence

    @classmethod
    def at(cls, root: str | os.PathLike, seq_id: str) -> "SequenceStore":
        """The store of sequence id `<session>/<sequence>` (or a bare name) under `root`."""
        session, sequence = split_sequence_id(seq_id)
        return cls(root, sequence, session)

    @property
    def id(self) -> str:
        """`<session>/<sequence>`: unique in a workspace (a bare name has no session)."""
        return sequence_id(self.session, self.sequence)

    @property
    def file_stem(self) -> str:
        """The id as one file-name component (`<session>--<sequence>`), for reports and plots."""
        return self.id.replace("/", "--")

    def __repr__(self) -> str:
        return f"SequenceStore({str(self.dir)!r})"

    # -- reading -----------------------------------------------------------

    def stage_path(self, stage: str) -> Path:
        return self.dir / f"{stage}.h5"

    def stages(self) -> list[str]:
        """Names of the published (complete) stages, sorted by creation time."""
        if not self.dir.is_dir():
            return []
        infos = []
        for p in self.dir.glob("*.h5"):
            if p.name == INDEX_NAME or _TMP_MARK in p.name:
                continue
            info = self._read_info(p)
            if info is not None:
                infos.append(info)
        return [i.stage for i in sorted(infos, key=lambda i: i.created_utc)]

    def has(self, stage: str, key: str | None = None) -> bool:
        """True if `stage` is published complete (with stage key `key`, if given)."""
        info = self._read_info(self.stage_path(stage))
        return info is not None and (key is None or info.key == key)

    def info(self, stage: str) -> StageInfo:
        info = self._read_info(self.stage_path(stage))
        if info is None:
            raise StoreError(f"sequence {self.id!r}: stage {stage!r} has no complete output in {self.dir}")
        return info

    @contextlib.contextmanager
    def open(self, stage: str) -> Iterator[h5py.File]:
        """Read-only access to a published stage's file."""
        self.info(stage)  # raises if missing or incomplete
        with h5py.File(self.stage_path(stage), "r") as f:
            yield f

    def _read_info(self, path: Path) -> StageInfo | None:
        return read_stage_info(path)

    # -- writing -----------------------------------------------------------

    @property
    def lock_dir(self) -> Path:
        """Where the writer locks of this sequence live: beside the store, not
        in it (`<root>/../.locks/<root name>/<session>/<sequence>/`), so that a
        store holds stage files only, and a read-only or full store still locks."""
        return self.root.parent / ".locks" / self.root.name / self.id

    @contextlib.contextmanager
    def writer_lock(self, stage: str) -> Iterator[None]:
        """Hold the one-writer lock of (this sequence, `stage`): another holder,
        in this process (a thread) or another (a Dask worker, a second flow run,
        another machine on a shared workspace), waits until it is released.
        A POSIX record lock on `<lock_dir>/<stage>.lock` (fcntl locks hold
        across NFS clients, flock's may not), plus a thread lock (POSIX locks
        do not exclude threads of one process). The kernel drops the lock of
        a killed process."""
        path = self.lock_dir / f"{stage}.lock"
        with _thread_lock(path):
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise StoreError(f"sequence {self.id!r}: stage {stage!r}: cannot create its writer lock "
                                 f"{path}: {exc}; nothing was published") from exc
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # releases the record lock

    @contextlib.contextmanager
    def publish(
        self,
        stage: str,
        key: str,
        config: dict[str, Any] | None = None,
        code_version: str = "",
        upstream: dict[str, str] | None = None,
        clean: bool = False,
        inputs: dict[str, dict] | None = None,
    ) -> Iterator[StageWriter]:
        """Write a stage's output atomically.

        Yields a `StageWriter` on a temporary file; on a clean exit the file is
        marked complete, flushed to disk and renamed onto `<stage>.h5`. On an
        exception (or a killed process) the previous output, if any, is left
        untouched and the temporary file is removed (or ignored). Other
        temporary files of the stage are a killed writer's leftovers only when
        the caller holds `writer_lock(stage)` (as `StageDef.run` does): pass
        `clean=False` otherwise."""
        self._ensure_dir(stage)
        if clean:
            self._remove_stale_tmp(stage)
        tmp = self.dir / f"{stage}.h5{_TMP_MARK}{uuid.uuid4().hex[:12]}"
        try:
            # No raw-data chunk cache: datasets are written whole, and with a cache a full disk surfaces
            # in h5py's deallocation (a segfault) instead of in the write call (docs/operations.md).
            f = h5py.File(tmp, "w", libver="latest", rdcc_nbytes=0)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()  # a failed create can leave the empty file behind
            raise StoreError(f"sequence {self.id!r}: cannot create stage file {tmp}: {exc}; "
                             f"nothing was published") from exc
        ok = False
        try:
            w = StageWriter(f)
            yield w
            a = f.attrs
            a["stage"] = stage
            a["stage_key"] = key
            a["config_json"] = json.dumps(config or {}, sort_keys=True)
            a["code_version"] = code_version
            a["upstream_json"] = json.dumps(upstream or {}, sort_keys=True)
            a["inputs_json"] = json.dumps(inputs or {}, sort_keys=True)
            a["metrics_json"] = json.dumps({k: float(v) for k, v in w.metrics.items()}, sort_keys=True)
            a["summary_json"] = json.dumps(w.summary, sort_keys=True, default=_json_default)
            a["write_id"] = uuid.uuid4().hex
            a["computed_by"] = f"{socket.gethostname()}:{os.getpid()}"
            a["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")
            a["complete"] = True
            f.flush()
            f.close()
            _fsync_path(tmp)
            os.replace(tmp, self.stage_path(stage))
            _fsync_path(self.dir)
            ok = True
        except OSError as exc:
            raise StoreError(
                f"sequence {self.id!r}: writing stage {stage!r} to {tmp} failed: "
                f"{os.strerror(exc.errno) if exc.errno else exc}; nothing was published"
            ) from exc
        finally:
            if not ok:
                with contextlib.suppress(Exception):
                    f.close()
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
        self._refresh_index()

    def delete(self, stage: str) -> None:
        """Remove a stage's output (e.g. to force a recompute)."""
        with contextlib.suppress(FileNotFoundError):
            self.stage_path(stage).unlink()
        self._refresh_index()

    def _ensure_dir(self, stage: str) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"sequence {self.id!r}: cannot create store folder {self.dir} for stage "
                             f"{stage!r}: {exc.strerror or exc}") from exc
        if not os.access(self.dir, os.W_OK):
            raise StoreError(f"sequence {self.id!r}: store folder {self.dir} is not writable "
                             f"(stage {stage!r}); nothing was published")

    def _remove_stale_tmp(self, stage: str) -> None:
        for p in self.dir.glob(f"{stage}.h5{_TMP_MARK}*"):
            with contextlib.suppress(OSError):
                p.unlink()

    def _refresh_index(self) -> None:
        """Rebuild `sequence.h5`: one external link per published stage."""
        tmp = self.dir / f"{INDEX_NAME}{_TMP_MARK}{uuid.uuid4().hex[:12]}"
        try:
            with h5py.File(tmp, "w") as f:
                f.attrs["sequence"] = self.sequence
                f.attrs["session"] = self.session
                for stage in self.stages():
                    f[stage] = h5py.ExternalLink(f"{stage}.h5", "/")
            os.replace(tmp, self.dir / INDEX_NAME)
        except OSError:
            # The index is a convenience view; the stage files are the truth.
            with contextlib.suppress(OSError):
                tmp.unlink()


def read_stage_info(path: str | os.PathLike) -> StageInfo | None:
    """What a complete stage file at `path` records (None: missing, incomplete or foreign)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            a = f.attrs
            if not bool(a.get("complete", False)):
                return None
            return StageInfo(
                stage=str(a["stage"]),
                key=str(a["stage_key"]),
                config=json.loads(a["config_json"]),
                code_version=str(a["code_version"]),
                upstream=json.loads(a["upstream_json"]),
                metrics=json.loads(a["metrics_json"]),
                summary=json.loads(a["summary_json"]),
                write_id=str(a["write_id"]),
                created_utc=str(a["created_utc"]),
                computed_by=str(a.get("computed_by", "")),
                inputs=json.loads(a.get("inputs_json", "{}")),
            )
    except (OSError, KeyError, ValueError):
        # Unreadable or foreign file: not a trusted stage output.
        return None


_THREAD_LOCKS: dict[str, threading.Lock] = {}
_THREAD_LOCKS_GUARD = threading.Lock()


def _thread_lock(path: Path) -> threading.Lock:
    with _THREAD_LOCKS_GUARD:
        return _THREAD_LOCKS.setdefault(str(path.resolve()), threading.Lock())


class Workspace:
    """A processing workspace: the store, Prefect results, MLflow, reports."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).resolve()

    @property
    def store_root(self) -> Path:
        return self.root / STORE_DIRNAME

    @property
    def results_dir(self) -> Path:
        """Prefect result storage (task result records: small manifests)."""
        return self.root / "results"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    @property
    def mlflow_uri(self) -> str:
        return f"sqlite:///{self.root / 'mlflow.db'}"

    def sequence(self, name: str) -> SequenceStore:
        """The store of sequence `<session>/<sequence>`, or of a bare sequence
        name if exactly one session of the workspace has it (StoreError if
        none or several do: the message lists them)."""
        session, sequence = split_sequence_id(name)
        if session:
            self.check_layout()
            return SequenceStore(self.store_root, sequence, session)
        matches = [s for s in self.sequences() if split_sequence_id(s)[1] == sequence]
        if len(matches) == 1:
            return SequenceStore.at(self.store_root, matches[0])
        if not matches:
            raise StoreError(f"no sequence {sequence!r} in {self.store_root}; sequences: "
                             f"{', '.join(self.sequences()) or 'none'}")
        raise StoreError(f"sequence name {sequence!r} is in several sessions of {self.store_root}: "
                         f"{', '.join(matches)}; name one as <session>/<sequence>")

    def sessions(self) -> list[str]:
        """The sessions with a folder in the store, sorted."""
        self.check_layout()
        if not self.store_root.is_dir():
            return []
        return sorted(p.name for p in self.store_root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def sequences(self, session: str | None = None) -> list[str]:
        """Sequence ids `<session>/<sequence>` (of one session, if given), sorted."""
        out = []
        for sess in self.sessions() if session is None else [session]:
            d = self.store_root / sess
            if d.is_dir():
                out += [sequence_id(sess, p.name) for p in sorted(d.iterdir())
                        if p.is_dir() and not p.name.startswith(".")]
        return out

    def legacy_sequences(self) -> list[Path]:
        """Sequence folders of the flat pre-session layout (`store/<sequence>/*.h5`)."""
        if not self.store_root.is_dir():
            return []
        return sorted(p for p in self.store_root.iterdir()
                      if p.is_dir() and not p.name.startswith(".") and any(p.glob("*.h5")))

    def check_layout(self) -> None:
        """Raise `LegacyLayoutError` if the store has the flat pre-session layout."""
        legacy = self.legacy_sequences()
        if legacy:
            raise LegacyLayoutError(
                f"{self.store_root} has the flat layout of earlier versions (store/<sequence>/, e.g. "
                f"{legacy[0].name}/), in which a later session overwrites an earlier one's sequence of the same "
                f"name; move it to store/<session>/<sequence>/ with `egopressure migrate {self.root}`")


def migrate_workspace(ws: Workspace) -> list[tuple[str, str]]:
    """Move every sequence folder of the flat layout to `store/<session>/<sequence>/`,
    the session read from the sequence's ingest stage (`session` of its sequence
    meta). Returns (old folder name, new sequence id) pairs. Refuses (StoreError,
    nothing moved) if a folder has no readable session or its target exists."""
    moves = []
    for d in ws.legacy_sequences():
        session = _ingested_session(d)
        target = ws.store_root / session / d.name
        if target.exists():
            raise StoreError(f"cannot migrate {d}: {target} exists already; nothing was moved")
        moves.append((d, target))
    done = []
    for d, target in moves:
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(d, target)
        old_locks = ws.root / ".locks" / STORE_DIRNAME / d.name
        if old_locks.is_dir():
            import shutil

            shutil.rmtree(old_locks, ignore_errors=True)  # lock files hold no data
        done.append((d.name, sequence_id(target.parent.name, d.name)))
    return done


def _ingested_session(seq_dir: Path) -> str:
    ingest = seq_dir / "ingest.h5"
    if read_stage_info(ingest) is None:
        raise StoreError(f"cannot migrate {seq_dir}: no complete ingest stage ({ingest}) to read its session from; "
                         f"nothing was moved")
    try:
        with h5py.File(ingest, "r") as f:
            session = str(f.attrs.get("session", "")).removeprefix("release:")  # imports: the release root's name
    except OSError as exc:
        raise StoreError(f"cannot migrate {seq_dir}: {ingest} is unreadable: {exc}; nothing was moved") from exc
    if not session:
        raise StoreError(f"cannot migrate {seq_dir}: {ingest} records no session (attribute 'session'); "
                         f"nothing was moved")
    try:
        return check_name("session", session)
    except ValueError as exc:
        raise StoreError(f"cannot migrate {seq_dir}: {ingest}: {exc}; nothing was moved") from exc


# -- dataset helpers ---------------------------------------------------------

BYTES_DTYPE = h5py.vlen_dtype(np.dtype(np.uint8))
"""Variable-length byte strings (encoded images)."""


def write_array(group: h5py.Group, name: str, data: np.ndarray, chunk_frames: int | None = 1,
                compression: str | None = "lzf") -> h5py.Dataset:
    """Write `data` chunked along its first axis (`chunk_frames` frames per
    chunk; None lets h5py choose) and compressed."""
    data = np.asarray(data)
    chunks = None
    if data.ndim >= 1 and data.size > 0 and chunk_frames is not None:
        chunks = (min(chunk_frames, data.shape[0]), *data.shape[1:])
    if data.size == 0 or data.ndim == 0:
        return group.create_dataset(name, data=data)
    return group.create_dataset(name, data=data, chunks=chunks, compression=compression)


def write_bytes_list(group: h5py.Group, name: str, items: list[bytes]) -> h5py.Dataset:
    """Store a list of encoded blobs (one per frame) without decoding them."""
    ds = group.create_dataset(name, shape=(len(items),), dtype=BYTES_DTYPE)
    if items:  # one write of all blobs (a write per item costs 3-6x more)
        blobs = np.empty(len(items), dtype=object)
        for i, b in enumerate(items):  # element by element: blobs of one length must not become a 2-D array
            blobs[i] = np.frombuffer(b, dtype=np.uint8)
        ds.write_direct(blobs)  # (`ds[...] = blobs` would broadcast blobs of one length as a 2-D array)
    return ds


def read_bytes(ds: h5py.Dataset, index: int) -> bytes:
    """One encoded blob from a `write_bytes_list` dataset."""
    return np.asarray(ds[index], dtype=np.uint8).tobytes()


def _fsync_path(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
