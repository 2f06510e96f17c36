"""Workspace status: which stages are published for which sequences, and
whether each is current for a given config (same config section, same code
version, upstream outputs current and unchanged since it was computed).

A stage downstream of a stale or missing one is stale too: it will re-run
when its upstream does. `workspace_config` is the config the workspace runs
(its service's, else its last run's), what `egopressure status` compares
against unless told otherwise."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
from pathlib import Path

from egopressure.config import PipelineConfig, config_to_yaml, load_config
from egopressure.configbase import canonical_json, content_hash
from egopressure.io.store import Workspace
from egopressure.stages.registry import STAGES, is_calibration_sequence

SERVICE_CONFIG = "service-config.yaml"
"""The resolved config of the workspace's service (`egopressure serve` writes it)."""
RUN_CONFIG = "config.yaml"
"""The resolved config of the workspace's latest flow run (`save_run_config`)."""


def workspace_config_path(ws: Workspace) -> Path | None:
    """The config file the workspace runs: its service's, else its latest
    run's, else None (the defaults)."""
    for name in (SERVICE_CONFIG, RUN_CONFIG):
        if (ws.root / name).is_file():
            return ws.root / name
    return None


def workspace_config(ws: Workspace) -> PipelineConfig:
    """The config of `workspace_config_path` (defaults if there is none)."""
    return load_config(workspace_config_path(ws))


def save_service_overrides(ws: Workspace, overrides: list[str], base: str | os.PathLike | None = None) -> Path:
    """Persist `--set` overrides: the workspace's service config (or `base`,
    else the defaults, where it has none) with `overrides` applied, written
    atomically to `<ws>/service-config.yaml`, which the service's watcher, re-runs
    and backfills read at every run. Raises ConfigError (writing nothing) on a
    bad override. Returns the file."""
    current = ws.root / SERVICE_CONFIG
    cfg = load_config(base if base is not None else (current if current.is_file() else None), overrides)
    _write_atomic(current, config_to_yaml(cfg))
    return current


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def save_run_config(ws: Workspace, cfg: PipelineConfig, run_name: str) -> Path:
    """Keep the resolved config of one run: `<ws>/runs/<UTC time>-<run_name>/config.yaml`,
    and the same as `<ws>/config.yaml` (the workspace's latest). Returns the run's file."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    text = config_to_yaml(cfg)
    run_file = ws.root / "runs" / f"{stamp}-{run_name}" / RUN_CONFIG
    for path in (run_file, ws.root / RUN_CONFIG):
        _write_atomic(path, text)
    return run_file


def workspace_status(ws: Workspace, cfg: PipelineConfig, sessions: list[str] | None = None) -> list[dict]:
    """One row per (sequence, stage the sequence gets), for every session of
    the workspace (or those of `sessions`): `session`, `sequence` (its id
    `<session>/<sequence>`), `stage`, `state` 'current', 'stale' or 'missing',
    and `why` a stale one is stale. An upstream stage of another sequence (a
    pose's β-calibration) counts as unchanged if it is that stage's current
    output in some sequence of the workspace. A raw input whose content
    changed since (`raw_input_key`) makes its stage stale; one whose folder is
    gone leaves it as it is (the output stays valid; nothing would re-run it)."""
    raw_keys = RawKeyCache(ws)
    rows = []
    by_key: dict[tuple[str, str], str] = {}  # (stage, key) -> state of that output
    ids = [i for s in (ws.sessions() if sessions is None else sessions) for i in ws.sequences(s)]
    calibration = {seq: is_calibration_sequence(ws.sequence(seq)) for seq in ids}
    for seq in sorted(calibration, key=lambda s: not calibration[s]):  # β-calibrations first: poses depend on them
        store = ws.sequence(seq)
        calib = calibration[seq]
        states: dict[str, tuple[str, str]] = {}  # stage -> (state, key) in this sequence
        for name, entry in STAGES.items():
            if calib is not None and not entry.applies_to(calib):
                continue
            if not store.has(name):
                states[name] = ("missing", "")
                rows.append({"session": store.session, "sequence": seq, "stage": name, "state": "missing", "key": "",
                             "created_utc": "", "why": "not computed"})
                continue
            info = store.info(name)
            why = []
            if info.config != cfg.section(entry.section).model_dump(mode="json"):
                why.append("config changed")
            if info.code_version != entry.definition.code_version(cfg.section(entry.section)):
                why.append("code changed")
            for name_, raw in info.inputs.items():
                now = raw_keys.key(raw)
                if now is not None and now != raw.get("key"):
                    why.append(f"{name_} input changed")
            for up, key in info.upstream.items():
                if up not in STAGES:
                    continue
                state, current_key = states.get(up) or (by_key.get((up, key), "missing"), key)
                if state != "current":
                    why.append(f"{up} {state}")
                elif current_key != key:
                    why.append(f"{up} recomputed since")
            state = "stale" if why else "current"
            states[name] = (state, info.key)
            by_key[(name, info.key)] = state
            rows.append({"session": store.session, "sequence": seq, "stage": name, "state": state, "key": info.key,
                         "created_utc": info.created_utc, "metrics": info.metrics, "why": ", ".join(why)})
    raw_keys.save()
    return rows


class RawKeyCache:
    """The current content key of raw inputs (`StageInfo.inputs`), cached in
    `<ws>/.cache/raw-keys.json` under a fingerprint of the files' names, sizes
    and mtimes: a status call hashes a raw sequence's bytes again only when one
    of its files changed on disk (touching a file re-hashes it; the key, a hash
    of the content, stays the same)."""

    def __init__(self, ws: Workspace):
        self.path = ws.root / ".cache" / "raw-keys.json"
        try:
            self.entries: dict = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            self.entries = {}
        self.changed = False

    def key(self, raw: dict) -> str | None:
        """The content key the raw input of `raw` ({kind, path, key, sequence}) has now; None if it
        cannot be read (gone, or not a raw-session sequence: a release slice is not re-checked)."""
        if raw.get("kind") != "raw-sequence":
            return None
        from egopressure.io.raw import RawSessionError, read_raw_session

        seq_dir = Path(raw["path"])
        try:
            session = read_raw_session(seq_dir.parent)
            files = session.rig_files() + session.sequences[raw["sequence"]].files()
            stamp = content_hash(canonical_json(sorted([str(p), p.stat().st_size, p.stat().st_mtime_ns]
                                                       for p in files)))
        except (RawSessionError, KeyError, OSError):
            return None
        hit = self.entries.get(str(seq_dir))
        if hit is not None and hit.get("stamp") == stamp:
            return hit["key"]
        key = session.sequence_key(raw["sequence"])
        self.entries[str(seq_dir)] = {"stamp": stamp, "key": key}
        self.changed = True
        return key

    def save(self) -> None:
        if self.changed:
            with contextlib.suppress(OSError):  # a cache: a read-only workspace just hashes again next time
                _write_atomic(self.path, json.dumps(self.entries, sort_keys=True))
