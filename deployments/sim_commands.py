"""`egopressure synth` and `egopressure demo`: the simulator-backed commands."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn

from egopressure.progress import Progress

console = Console()


class ConsoleProgress(Progress):
    """Drives rich progress bars from the library's progress callback."""

    def __init__(self, bars: RichProgress):
        self.bars = bars
        self._tasks: dict[str, int] = {}

    def advance(self, what: str, done: int, total: int) -> None:
        if what not in self._tasks:
            self._tasks[what] = self.bars.add_task(what, total=total)
        self.bars.update(self._tasks[what], completed=done, total=total)

    def message(self, text: str) -> None:
        self.bars.console.print(text)


def progress_bars() -> RichProgress:
    return RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        console=console, transient=False)


def synth(out: Path = typer.Argument(..., help="Folder to write the raw session into (must be empty)."),
          preset: str = typer.Option("demo", "--preset", help="Simulator preset: demo or tiny."),
          participants: Optional[int] = typer.Option(None, "--participants", help="Number of participants."),
          sequences: Optional[str] = typer.Option(None, "--sequences",
                                                  help="Comma-separated gestures, e.g. press_palm_low,pinch_zoom."),
          hands: Optional[str] = typer.Option(None, "--hands", help="Comma-separated: right,left."),
          frames: Optional[int] = typer.Option(None, "--frames", help="Frames (30 Hz) per sequence."),
          seed: Optional[int] = typer.Option(None, "--seed", help="Random seed (same seed: identical bytes)."),
          workers: Optional[int] = typer.Option(None, "--workers", help="Render processes."),
          format_: str = typer.Option("frames", "--format",
                                      help="Camera layout: frames (frame folders) or mkv (one k4arecorder MKV per "
                                           "camera and sequence)."),
          preview: bool = typer.Option(False, "--preview", help="Also write a contact sheet PNG.")):
    """Simulate a raw capture session (with ground truth beside it)."""
    if format_ not in ("frames", "mkv"):
        console.print(f"[red]--format must be frames or mkv, got {format_!r}[/red]")
        raise typer.Exit(2)
    if preview and format_ != "frames":
        console.print("[red]--preview reads frame folders: use it with --format frames[/red]")
        raise typer.Exit(2)
    from egopressure.synth.config import sim_preset
    from egopressure.synth.contact_sheet import write_contact_sheet
    from egopressure.synth.session import simulate_session

    overrides = {k: v for k, v in {
        "participants": participants, "frames_per_sequence": frames, "seed": seed, "workers": workers,
        "gestures": tuple(sequences.split(",")) if sequences else None,
        "hands": tuple(hands.split(",")) if hands else None}.items() if v is not None}
    try:
        cfg = sim_preset(preset, **overrides)
    except (KeyError, ValueError) as exc:
        console.print(f"[red]simulator config error:[/red] {exc}")
        raise typer.Exit(2) from None
    t0 = time.perf_counter()
    with progress_bars() as bars:
        simulate_session(out, cfg, ConsoleProgress(bars), layout=format_)
    console.print(f"session written to {out} in {time.perf_counter() - t0:.1f} s "
                  f"(ground truth: {out.parent / (out.name + '.groundtruth')})")
    if preview:
        png = write_contact_sheet(out, out.parent / f"{out.name}-contact-sheet.png")
        console.print(f"contact sheet: {png}")


def demo(workspace: Path = typer.Argument(Path("demo-workspace"), help="Workspace folder."),
         preset: str = typer.Option("demo", "--sim-preset", help="Simulator preset of the demo session."),
         set_: list[str] = typer.Option([], "--set", "-s", help="Pipeline config override (repeatable).")):
    """Simulate the demo session (once), process it end to end, print what ran."""
    from deployments.cli_common import load_cli_config, print_run_table, set_env_defaults, with_live_progress
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    set_env_defaults()
    cfg = load_cli_config(None, set_, None)
    workspace = workspace.resolve()
    session = workspace / "raw" / "demo-session"
    t0 = time.perf_counter()
    if not (session / "COMPLETE").is_file():
        import shutil

        for d in (session, session.parent / (session.name + ".groundtruth")):
            shutil.rmtree(d, ignore_errors=True)  # a half-written earlier attempt
        console.print(f"[bold]1/3 simulating[/bold] the demo session into {session}")
        with progress_bars() as bars:
            simulate_session(session, sim_preset(preset), ConsoleProgress(bars))
    else:
        console.print(f"[bold]1/3[/bold] demo session already simulated: {session}")
    t1 = time.perf_counter()
    console.print("[bold]2/3 processing[/bold] (Prefect flow on a local Dask cluster; MLflow in the workspace)")
    from flows.process_session import run_process_session

    rows = with_live_progress("demo", [session], lambda: run_process_session(session, workspace, cfg))
    t2 = time.perf_counter()
    print_run_table(rows, f"demo: simulate {t1 - t0:.0f} s, process {t2 - t1:.0f} s")
    from egopressure.qa.report import write_report

    report = write_report(workspace, workspace / "reports")
    console.print(f"[bold]3/3 report:[/bold] {report}")
    console.print(f"MLflow: {workspace / 'mlflow.db'}  (mlflow ui --backend-store-uri sqlite:///{workspace / 'mlflow.db'})")


models_app = typer.Typer(no_args_is_help=True, help="The init stage's built-in models.")


@models_app.command("build")
def models_build(out: Path = typer.Option(Path("models"), "--out", help="Where the ONNX files and manifest go."),
                 seed: int = typer.Option(0, "--seed", help="Seed of the training views and the training."),
                 cache: Path = typer.Option(Path(".cache/init-views"), "--cache",
                                            help="Rendered training views (an interrupted build resumes)."),
                 workers: int = typer.Option(2, "--workers", help="Render processes.")):
    """Render training views with the simulator, train the built-in segmenter
    and pose regressor, export them to ONNX and check parity (reproducible from the seed)."""
    from egopressure.init.training.build import build_models

    t0 = time.perf_counter()
    with progress_bars() as bars:
        manifest = build_models(out_dir=out, seed=seed, cache_dir=cache, workers=workers,
                                progress=ConsoleProgress(bars))
    console.print(f"built in {time.perf_counter() - t0:.0f} s: {manifest}")


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
    app.command("demo")(demo)
    app.add_typer(models_app, name="models")
