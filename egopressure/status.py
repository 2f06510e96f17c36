"""Workspace status: which stages are published for which sequences, and
whether each is current for a given config (same config section, same code
version, upstream outputs unchanged since it was computed)."""

from __future__ import annotations

from egopressure.config import PipelineConfig
from egopressure.io.store import Workspace
from egopressure.stages import STAGES


def workspace_status(ws: Workspace, cfg: PipelineConfig) -> list[dict]:
    """One row per (sequence, stage): state is 'current', 'stale' or 'missing'."""
    rows = []
    for seq in ws.sequences():
        store = ws.sequence(seq)
        keys: dict[str, str] = {}
        for name, entry in STAGES.items():
            if not store.has(name):
                rows.append({"sequence": seq, "stage": name, "state": "missing", "key": "", "created_utc": ""})
                continue
            info = store.info(name)
            keys[name] = info.key
            section = cfg.section(entry.section).model_dump(mode="json")
            same_upstream = all(keys.get(up) == k for up, k in info.upstream.items() if up in STAGES)
            current = (info.config == section and info.code_version == entry.definition().code_version
                       and same_upstream)
            rows.append({"sequence": seq, "stage": name, "state": "current" if current else "stale",
                         "key": info.key, "created_utc": info.created_utc, "metrics": info.metrics})
    return rows
