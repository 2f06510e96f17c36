"""`egopressure build-dataset`: simulate a multi-participant capture, annotate
it with the pipeline and export the release (`flows.build_dataset`).
`deployments.cli` registers it with `register(app)`.

Example::

    egopressure build-dataset work/ --participants 4 --gestures index_press_high,press_palm_low --frames 24
    egopressure train pressure_vision_net -w work/workspace --preset cpu   # trains on the pipeline's annotation
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from deployments.cli_common import PresetOpt, SetOpt, console, load_cli_config, set_env_defaults


def _ints(text: str, option: str) -> list[int]:
    """"101,102" -> [101, 102]; anything else is an error naming the option."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        console.print(f"[red]{option}: comma-separated integers, got {text!r}[/red]")
        raise typer.Exit(2) from None


def register(app: typer.Typer) -> None:
    @app.command("build-dataset")
    def build_dataset(workdir: Path = typer.Argument(..., help="Cache folder: simulated sessions (sim-<key>/) and, "
                                                               "unless --workspace, the workspace."),
                      participants: int = typer.Option(2, "--participants", help="Simulated participants."),
                      gestures: str = typer.Option("index_press_high,press_palm_low", "--gestures",
                                                   help="Comma-separated gesture families."),
                      hands: str = typer.Option("right,left", "--hands", help="Comma-separated: right,left."),
                      frames: int = typer.Option(24, "--frames", help="Trigger pulses (30 Hz) per gesture sequence."),
                      seeds: str = typer.Option("101", "--seeds",
                                                help="Comma-separated simulator seeds, one session each."),
                      workspace: Optional[Path] = typer.Option(None, "--workspace", "-w",
                                                               help="Workspace (default WORKDIR/workspace)."),
                      set_: list[str] = SetOpt, preset: Optional[str] = PresetOpt,
                      export: bool = typer.Option(True, "--export/--no-export", help="Export the release.")):
        """Simulate a capture (with the calibration routine), annotate it with the
        pipeline (process_session) and export the release; cached: a rerun
        computes nothing."""
        set_env_defaults()
        load_cli_config(None, list(set_), preset)  # a config error ends the command here, with exit code 2
        from flows.build_dataset import run_build_dataset

        try:
            out = run_build_dataset(workdir, participants=participants, gestures=gestures.split(","),
                                    hands=hands.split(","), frames=frames, seeds=_ints(seeds, "--seeds"),
                                    preset=preset, overrides=list(set_), workspace=str(workspace) if workspace else None,
                                    export=export)
        except ValueError as exc:  # the simulator's or the flow's validation (a gesture, a hand, a seed)
            console.print(f"[red]build-dataset: {exc}[/red]")
            raise typer.Exit(2) from None
        t = Table(title=f"build-dataset -> {out['workspace']} ({out['ran']} task(s) computed)")
        for col in ("sequence", "shape key", "MPJPE vs GT mm"):
            t.add_column(col)
        for sid in out["sequences"]:
            mpjpe = out["qa"].get(sid, {}).get("mpjpe_mm_shape")
            t.add_row(sid, out["shape_keys"][sid][:12], f"{mpjpe:.2f}" if mpjpe is not None else "-")
        console.print(t)
        for session, root in out["release"].items():
            console.print(f"release {session}: {root}")
        console.print(json.dumps({k: out[k] for k in ("workspace", "sequences", "release")}))
