"""``mpmlctl plot``: the paper's figures (learning curves, root height, knee control) as PNG files."""

from __future__ import annotations

from pathlib import Path

import typer

from mpmlctl.cli.app import app, command, console
from mpmlctl.errors import RunError
from mpmlctl.evaluation import runs_under


@app.command("plot")
@command
def plot_command(
    runs: list[Path] = typer.Argument(..., help="Run folders (or folders holding runs)."),
    out: Path = typer.Option(Path("figures"), "-o", "--out", help="Folder for the PNG files."),
) -> None:
    """Draw learning curves (Fig. 3), root-height trajectories (Fig. 5) and knee control (Fig. 7)."""
    from mpmlctl import plotting

    found = [r for target in runs for r in (runs_under(target) if target.is_dir() else [])]
    if not found:
        raise RunError(f"no run folders under {', '.join(map(str, runs))}; give folders made by 'mpmlctl train'")
    with console.status("drawing"):
        paths = [
            plotting.learning_curves(found, out),
            plotting.root_height(found, out),
            plotting.knee_control(found, out),
        ]
    for path in paths:
        console.print(f"wrote {path}")
