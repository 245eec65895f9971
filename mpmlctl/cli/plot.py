"""``mpmlctl plot``: the paper's figures (learning curves, root height, knee control) as PNG files."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from mpmlctl.cli.app import app, command, console, distinct_paths
from mpmlctl.cli.evaluate import left_out_notes, writable_folder
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.evaluation import is_hardware, runs_under
from mpmlctl.profiles import load_profile

if TYPE_CHECKING:
    from mpmlctl import plotting


@app.command("plot")
@command
def plot_command(
    runs: list[Path] = typer.Argument(..., help="Run folders (or folders holding runs)."),
    out: Path = typer.Option(Path("figures"), "-o", "--out", help="Folder for the PNG files."),
    reference: list[str] = typer.Option(
        [], "--reference", "-r", help="A profile that learns nothing, drawn as a line in sample_efficiency.png."
    ),
) -> None:
    """Draw learning curves (Fig. 3), root height (Fig. 5), knee control (Fig. 7) and sample efficiency.

    The sample efficiency is squats against steps of plant data.

    Hardware runs are never re-run: they appear in the learning curves, from their records, only."""
    from mpmlctl import plotting

    references = [load_profile(name) for name in reference]
    robots = [p.name for p in references if is_hardware(p)]
    if robots:
        raise ConfigError(f"--reference {', '.join(robots)}: runs on a robot, and figures never move one")

    found = distinct_paths(r for target in runs for r in (runs_under(target) if target.is_dir() else []))
    if not found:
        raise RunError(f"no run folders under {', '.join(map(str, runs))}; give folders made by 'mpmlctl train'")
    writable_folder(out, "-o")
    chosen, left = plotting.read_runs(found)
    if not chosen:
        raise RunError(f"nothing to draw: {'; '.join(left_out_notes(left))}")
    for note in left_out_notes(left):
        console.print(note)
    for note in _unfinished_notes(chosen):
        console.print(note)
    hardware = [str(r.path) for r in chosen if r.hardware]
    if hardware:
        console.print(f"hardware runs appear in the learning curves only (never re-run): {', '.join(hardware)}")
    drawn = []  # every figure is drawn before any is written: a run that fails half-way writes nothing
    for name, (draw, missing) in plotting.FIGURES.items():
        with console.status(f"drawing {name}"):
            drawn.append((name, draw(chosen), missing))
    with console.status("drawing sample_efficiency.png"):
        efficiency = plotting.draw_sample_efficiency(chosen, references)
    drawn.append(("sample_efficiency.png", efficiency, "no run has a test pair yet"))
    for name, fig, missing in drawn:
        if fig is None:
            console.print(f"{name}: not drawn, {missing}")
        else:
            console.print(f"wrote {plotting.save_figure(fig, out / name)}")


def _unfinished_notes(runs: list[plotting.PlotRun]) -> list[str]:
    """A line per profile with runs that have no final checkpoint: a profile's curves end with its
    shortest run, and its root height and knee control come from the newest checkpoint."""
    notes = []
    for name in sorted({r.name for r in runs}):
        members = [r for r in runs if r.name == name]
        steps = [r.unfinished_at for r in members if r.unfinished_at is not None]
        if steps:
            notes.append(
                f"unfinished: {len(steps)} of {len(members)} runs of {name}, the profile's curves end at their"
                f" newest test ({min(steps):,} learning steps); resume them or let them finish"
            )
    return notes
