"""Workspace status: which stages are published for which sequences, and
whether each is current for a given config (same config section, same code
version, upstream outputs current and unchanged since it was computed).

A stage downstream of a stale or missing one is stale too: it will re-run
when its upstream does. `workspace_config` is the config the workspace runs
(its service's, else its last run's), what `egopressure status` compares
against unless told otherwise."""

from __future__ import annotations

from pathlib import Path

import datetime as _dt
import os

from egopressure.config import PipelineConfig, config_to_yaml, load_config
from egopressure.io.store import Workspace
from egopressure.stages import STAGES, is_calibration_sequence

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


def save_run_config(ws: Workspace, cfg: PipelineConfig, run_name: str) -> Path:
    """Keep the resolved config of one run: `<ws>/runs/<UTC time>-<run_name>/config.yaml`,
    and the same as `<ws>/config.yaml` (the workspace's latest). Returns the run's file."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    text = config_to_yaml(cfg)
    run_file = ws.root / "runs" / f"{stamp}-{run_name}" / RUN_CONFIG
    for path in (run_file, ws.root / RUN_CONFIG):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    return run_file


def workspace_status(ws: Workspace, cfg: PipelineConfig) -> list[dict]:
    """One row per (sequence, stage the sequence gets): state is 'current',
    'stale' or 'missing'; `why` says what makes a stale one stale. An
    upstream stage of another sequence (a pose's β-calibration) counts as
    unchanged if it is that stage's current output in some sequence of the
    workspace."""
    rows = []
    by_key: dict[tuple[str, str], str] = {}  # (stage, key) -> state of that output
    calibration = {seq: is_calibration_sequence(ws.sequence(seq)) for seq in ws.sequences()}
    for seq in sorted(calibration, key=lambda s: not calibration[s]):  # β-calibrations first: poses depend on them
        store = ws.sequence(seq)
        calib = calibration[seq]
        states: dict[str, tuple[str, str]] = {}  # stage -> (state, key) in this sequence
        for name, entry in STAGES.items():
            if calib is not None and not entry.applies_to(calib):
                continue
            if not store.has(name):
                states[name] = ("missing", "")
                rows.append({"sequence": seq, "stage": name, "state": "missing", "key": "", "created_utc": "",
                             "why": "not computed"})
                continue
            info = store.info(name)
            why = []
            if info.config != cfg.section(entry.section).model_dump(mode="json"):
                why.append("config changed")
            if info.code_version != entry.definition().code_version:
                why.append("code changed")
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
            rows.append({"sequence": seq, "stage": name, "state": state, "key": info.key,
                         "created_utc": info.created_utc, "metrics": info.metrics, "why": ", ".join(why)})
    return rows
