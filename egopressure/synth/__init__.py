"""The rig simulator: synthetic raw sessions with exact ground truth.

```python
from egopressure.synth import SimConfig, simulate_session, load_groundtruth, write_contact_sheet

session = simulate_session("inbox/demo", SimConfig())           # the default demo session
gt = load_groundtruth(session, "p_001_index_press_high_right")  # ground truth beside it
write_contact_sheet(session, "demo.png")
```

Modules: `config` (SimConfig, presets), `rig` (the eight devices), `scene`
(pad, frame, pedestal, table, green surround), `raster` (numpy z-buffer),
`imaging` (colour, depth, IR, masks), `motion` (gestures, participants, head),
`contact` (placement, deformation, pressure), `appearance` (skin, sleeve),
`clocks` (trigger, device clocks, drops, markers, pad), `frames` (one trigger
pulse of every camera), `session` (simulate_session), `groundtruth` (the
`<session>.groundtruth/` layout and its reader), `contact_sheet`.

Names are resolved lazily so that rendering workers import neither torch nor
the hand model.
"""

from __future__ import annotations

_EXPORTS = {
    "SimConfig": "egopressure.synth.config",
    "SIM_PRESETS": "egopressure.synth.config",
    "sim_preset": "egopressure.synth.config",
    "simulate_session": "egopressure.synth.session",
    "load_groundtruth": "egopressure.synth.groundtruth",
    "load_participants": "egopressure.synth.groundtruth",
    "groundtruth_dir": "egopressure.synth.groundtruth",
    "write_contact_sheet": "egopressure.synth.contact_sheet",
    "GESTURES": "egopressure.synth.motion",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'egopressure.synth' has no attribute {name!r}")
