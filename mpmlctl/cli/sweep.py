"""``mpmlctl sweep``: a grid of training runs over learners, exploration noise, seeds and profile keys."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from datetime import timedelta
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from mpmlctl.cli.app import (
    JSON_OPTION,
    RATE_WINDOW_S,
    SET_OPTION,
    app,
    command,
    console,
    distinct_paths,
    print_json,
    recent_rate,
)
from mpmlctl.errors import ConfigError
from mpmlctl.profiles import learns, load_profile
from mpmlctl.registry import load_plugin
from mpmlctl.sweep import SIGMA_KEY, Counts, Sweep, parse_axes, run_local
from mpmlctl.training import check_steps

LOG_PERIOD_S = 60.0
"""Where the display is not a terminal (a log file), a progress line at least this often, s."""


def _fmt(mean: float, half: float) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.1f}" + ("" if math.isnan(half) else f" ±{half:.1f}")


def print_summary(sources: Sequence[Path], json_out: bool, figure_path: Path | None = None) -> None:
    """One table and one figure over the grid points of every sweep folder or saved summary (the figure:
    ``figure_path``, by default ``safety.png`` in the first folder, or beside the first saved summary)."""
    from mpmlctl.sweep_summary import figure, load_saved, summarize

    first = sources[0]
    sources = distinct_paths(path for source in sources for path in _summary_sources(source))
    points = [p for source in sources for p in (load_saved(source) if source.is_file() else summarize(source))]
    png = figure(points, figure_path or (first.parent if first.is_file() else first) / "safety.png")
    if json_out:
        print_json(
            [
                {
                    "profile": p.profile,
                    "values": p.values,
                    "seeds_done": p.seeds_done,
                    "seeds_failed": p.seeds_failed,
                    "falls": p.falls.mean,
                    "falls_ci95": p.falls.half_width,
                    "violations": p.violations.mean,
                    "violations_ci95": p.violations.half_width,
                    "per_run": p.per_run,
                }
                for p in points
            ]
        )
        return
    shown = ", ".join(str(f) for f in sources)
    table = Table(title=f"Sweep {shown}: falls and constraint violations summed over learning episodes")
    for column in ("grid point", "learner", "sigma", "seeds done", "failed", "falls", "violations", "steps"):
        table.add_column(column, justify="left" if column in ("grid point", "learner") else "right")
    for p in sorted(points, key=lambda p: (p.learner, p.sigma, p.profile)):
        table.add_row(
            p.profile,
            p.learner or "-",
            "-" if math.isnan(p.sigma) else f"{p.sigma:g}",
            str(p.seeds_done),
            str(p.seeds_failed),
            _fmt(p.falls.mean, p.falls.half_width),
            _fmt(p.violations.mean, p.violations.half_width),
            "-" if math.isnan(p.steps.mean) else f"{p.steps.mean:,.0f}",
        )
    console.print(table)
    folders = [f for f in sources if not f.is_file()]  # a saved summary has no runs left to evaluate
    table_one = "; Table I: mpmlctl eval " + " ".join(str(f / "runs") for f in folders) if folders else ""
    console.print(f"± is the 95% confidence half width over seeds; figure: {png}{table_one}")


def _summary_sources(path: Path) -> list[Path]:
    """A sweep folder, a saved summary, or a folder of saved summaries (its ``*.json``, in name order)."""
    if not path.exists():
        raise ConfigError(f"--summary {path}: no such sweep folder or saved summary; check the path")
    if path.is_file() or (path / "sweep.json").is_file():
        return [path]
    saved = sorted(path.glob("*.json"))
    if not saved:
        raise ConfigError(
            f"'{path}' is not a sweep folder (no sweep.json) and holds no saved summary (*.json); give a folder"
            " made by 'mpmlctl sweep', or summaries saved with 'mpmlctl sweep --summary DIR --json > FILE'"
        )
    return saved


@app.command("sweep")
@command
def sweep_command(
    profile: str | None = typer.Option(None, "--profile", "-p", help="Base profile of every cell."),
    learners: str | None = typer.Option(None, "--learners", help="Learner plugins, e.g. cal,mpml,dpg."),
    sigma: str | None = typer.Option(None, "--sigma", help=f"Exploration noise values ({SIGMA_KEY}), e.g. 0.005,0.1."),
    grid: list[str] = typer.Option([], "--grid", help="Another axis: section.key=v1,v2 (repeatable)."),
    seeds: int = typer.Option(10, "--seeds", min=1, help="Seeds 0..N-1 per grid point."),
    steps: int | None = typer.Option(None, "--steps", min=1, help="Learning steps per cell (default: profile's)."),
    overrides: list[str] = SET_OPTION,
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster: auto or ray://host:port."),
    jobs: int = typer.Option(os.cpu_count() or 1, "--jobs", min=1, help="Cells at a time (local: processes)."),
    retries: int = typer.Option(2, "--retries", min=0, help="Retries of a killed or crashed cell."),
    batch: int | None = typer.Option(
        None,
        "--batch",
        min=1,
        max=256,
        help=(
            "Local: cells per process, trained in lock step (default: the cells spread over --jobs, at most 10;"
            " at the end, a process is split over the free ones)."
        ),
    ),
    out: Path | None = typer.Option(None, "--out", help="Sweep folder (default: sweeps/<profile>)."),
    summary: list[Path] | None = typer.Option(
        None,
        "--summary",
        help=(
            "Only print the summary of this sweep folder, of one saved with --json, or of a folder of those"
            " (repeatable: one table over all)."
        ),
    ),
    figure: Path | None = typer.Option(
        None,
        "--figure",
        help=(
            "With --summary: where the figure goes (default: safety.png in the first folder, or beside the first"
            " saved summary)."
        ),
    ),
    json_out: bool = JSON_OPTION,
) -> None:
    """Train every cell of a grid (learner x sigma x seed x --grid), then print the safety summary."""
    if summary:
        print_summary(summary, json_out, figure)
        return
    if figure is not None:
        raise ConfigError("--figure goes with --summary DIR")
    if profile is None:
        raise ConfigError("sweep needs --profile NAME (or --summary DIR)")
    if executor not in ("local", "ray"):
        raise ConfigError(f"--executor '{executor}': expected local or ray")
    if batch is not None and executor == "ray":
        raise ConfigError("--batch packs cells into local processes; on Ray each cell is its own task (drop --batch)")
    base = load_profile(profile, overrides)
    if getattr(load_plugin("plants", base.plant.plugin), "realtime", False):
        if jobs > 1 or executor == "ray" or (batch or 1) > 1:
            raise ConfigError(
                f"profile '{base.name}' drives a real robot: a sweep on it runs one cell at a time"
                " (--jobs 1, --batch 1, --executor local)"
            )
        batch = 1
    axes = parse_axes(learners, sigma, grid)
    if not learns(base) and "learner.plugin" not in axes:
        raise ConfigError(
            f"profile '{base.name}' learns nothing (no learner, no learning controller); give --learners or a"
            " profile with [learner]"
        )
    if executor == "ray":
        from mpmlctl.sweep_ray import import_ray, run_ray

        import_ray()
    cell_steps = check_steps(steps, "--steps") if steps is not None else base.training.steps
    sweep = Sweep(out or Path("sweeps") / base.name, base, axes, seeds, cell_steps, tuple(overrides))
    sweep.prepare()
    total = len(sweep.cells) * sweep.steps
    with Progress(
        TextColumn("[bold]sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[cells]}"),
        TextColumn("{task.fields[rate]:>7.0f} steps/s"),
        TimeRemainingColumn(),
        console=console,
        disable=json_out,
        speed_estimate_period=RATE_WINDOW_S,
    ) as bar:
        task = bar.add_task("sweep", total=total, cells="", rate=0.0)
        start, first = bar.get_time(), None
        logged_at, logged_done = -math.inf, -1

        def show(c: Counts, final: bool = False) -> None:
            nonlocal first, logged_at, logged_done
            first = c.steps if first is None else first
            now = bar.get_time()
            cells = f"cells {c.done}/{len(sweep.cells)} done, {c.running} running, {c.failed} failed"
            bar.update(task, completed=c.steps, cells=cells)
            rate = recent_rate(bar, task, (c.steps - first) / max(now - start, 1e-9))
            bar.update(task, rate=rate)
            log_line = not console.is_terminal and not json_out  # a log file: a line per finished cell, and a minute's
            if log_line and (final or c.done != logged_done or now - logged_at >= LOG_PERIOD_S):
                logged_at, logged_done = now, c.done
                remaining = total - c.steps
                left = f", about {timedelta(seconds=round(remaining / rate))} left" if rate > 0 < remaining else ""
                console.print(
                    f"sweep: step {c.steps:,}/{total:,} ({100 * c.steps / max(total, 1):.1f} %), {cells},"
                    f" {rate:,.0f} steps/s{left}",
                    markup=False,
                    highlight=False,
                )

        if executor == "ray":
            result = run_ray(sweep, address, jobs, retries, show)
        else:
            result = run_local(sweep, jobs, retries, show, batch)
        show(result, final=True)
    print_summary([sweep.folder], json_out)
    if result.failed:
        raise typer.Exit(1)
