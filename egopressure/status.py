"""Workspace status: which stages are published for which sequences, and
whether each is current for a given config (same config section, same code
version, upstream outputs unchanged since it was computed)."""

from __future__ import annotations

from egopressure.config import PipelineConfig
from egopressure.io.store import Workspace
from egopressure.stages import STAGES, is_calibration_sequence


def workspace_status(ws: Workspace, cfg: PipelineConfig) -> list[dict]:
    """One row per (sequence, stage the sequence gets): state is 'current',
    'stale' or 'missing'. An upstream stage of another sequence (a pose's
    β-calibration) counts as unchanged if it is that stage's current output
    in some sequence of the workspace."""
    rows = []
    published: dict[str, set[str]] = {}
    for seq in ws.sequences():
        store = ws.sequence(seq)
        for name in STAGES:
            if store.has(name):
                published.setdefault(name, set()).add(store.info(name).key)
    for seq in ws.sequences():
        store = ws.sequence(seq)
        calib = is_calibration_sequence(store)
        keys: dict[str, str] = {}
        for name, entry in STAGES.items():
            if calib is not None and not entry.applies_to(calib):
                continue
            if not store.has(name):
                rows.append({"sequence": seq, "stage": name, "state": "missing", "key": "", "created_utc": ""})
                continue
            info = store.info(name)
            keys[name] = info.key
            section = cfg.section(entry.section).model_dump(mode="json")
            same_upstream = all(keys.get(up) == k if up in keys else k in published.get(up, ())
                                for up, k in info.upstream.items() if up in STAGES)
            current = (info.config == section and info.code_version == entry.definition().code_version
                       and same_upstream)
            rows.append({"sequence": seq, "stage": name, "state": "current" if current else "stale",
                         "key": info.key, "created_utc": info.created_utc, "metrics": info.metrics})
    return rows
