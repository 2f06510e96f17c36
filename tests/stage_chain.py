"""Every stage of the tiny simulated session, run in this process without
Prefect (the registry's order and upstream declarations, the quick preset with
init's default path),
each under a tracer that records the library files it executes. Built once
per test process and shared by tests/test_codeversion.py and tests/test_status.py."""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from egopressure.codeversion import PACKAGE_ROOT
from egopressure.stages.registry import STAGES


class Tracer:
    """The `egopressure` source files whose code runs while it is active (every
    function call and module body, in this thread and threads started meanwhile)."""

    def __init__(self):
        self.files: set[str] = set()
        self._prefix = str(PACKAGE_ROOT) + "/"

    def _profile(self, frame, event, arg):
        if event == "call":
            f = frame.f_code.co_filename
            if f.startswith(self._prefix):
                self.files.add(f)

    def __enter__(self):
        sys.setprofile(self._profile)
        threading.setprofile(self._profile)
        return self

    def __exit__(self, *exc):
        sys.setprofile(None)
        threading.setprofile(None)


@dataclass
class ProcessedTiny:
    workspace: Path
    config: object  # PipelineConfig
    results: dict = field(default_factory=dict)
    """sequence -> stage -> StageResult"""
    executed: dict = field(default_factory=dict)
    """stage -> the library files it executed (both sequences)"""


_CACHE: dict[str, ProcessedTiny] = {}


def processed_tiny(session_dir: Path, tmp_path_factory) -> ProcessedTiny:
    if str(session_dir) in _CACHE:
        return _CACHE[str(session_dir)]
    import torch

    from egopressure.config import load_config
    from egopressure.fit.calibration import calibration_plan
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import Workspace
    from egopressure.stages.ingest import raw_ref
    from egopressure.stages.qa import groundtruth_for

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # the quick preset, but init's full path (articulated depth fit, GrabCut): every branch a default run takes
        cfg = load_config(preset="quick", overrides=["ingest.workers=1", "init.mask_refine=grabcut",
                                                     "init.depth_articulated=true"])
        session = read_raw_session(session_dir)
        plan = calibration_plan({n: s.meta for n, s in session.sequences.items()})
        out = ProcessedTiny(tmp_path_factory.mktemp("chain") / "ws", cfg, executed={n: set() for n in STAGES})
        ws = Workspace(out.workspace)
        for seq in sorted(session.sequences, key=lambda n: plan[n] != n):  # the calibration first
            done = out.results.setdefault(seq, {})
            extra = {"raw": raw_ref(session, seq), "groundtruth": groundtruth_for(raw=raw_ref(session, seq))}
            if plan[seq] not in (None, seq):
                extra["calibration"] = out.results[plan[seq]]["calibration"].ref
            for name, entry in STAGES.items():
                if not entry.applies_to(plan[seq] == seq):
                    continue
                refs = {k: (done[k].ref if k in done else extra.get(k)) for k in entry.upstream}
                kwargs = {"device": "cpu"} if entry.device else {}
                run, section = entry.run, cfg.section(entry.section)
                with Tracer() as tracer:
                    done[name] = run(ws.sequence(f"{session.session_id}/{seq}"), **refs, cfg=section, **kwargs)
                assert done[name].computed, f"{seq}/{name} was not computed"
                out.executed[name] |= tracer.files
    finally:
        torch.set_num_threads(threads)
    _CACHE[str(session_dir)] = out
    return out
