"""``mpmlctl eval`` (Table I) and ``mpmlctl export`` (portable policy files)."""

from __future__ import annotations

import csv
import math
import os
import sys
from pathlib import Path

import typer
from rich.table import Table

from mpmlctl.cli.app import JSON_OPTION, SET_OPTION, app, command, console, print_json
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.evaluation import (
    COLUMNS,
    Spec,
    TableRow,
    evaluate_all,
    resolve,
    row_dict,
    runs_under,
    spec_for_path,
    table,
)
from mpmlctl.paper import TABLE_I
from mpmlctl.policy_file import write_policy
from mpmlctl.training import build_loop

DEFAULT_PROFILES = ("ideal-nmpc", "sim-nmpc")
SCALE = {"L_u": 10.0, "L_l": 10.0, "rmse": 1e4}
HEADERS = {
    "L_u": "L^u x10",
    "L_l": "L^l x10",
    "squats": "squats",
    "E_u": "E^u",
    "E_l": "E^l",
    "rmse": "RMSE x10^4",
    "falls": "falls",
    "violations": "viol.",
}
PAPER_KEYS = {"L_u": "cost_up", "L_l": "cost_low", "squats": "squats", "rmse": "rmse"}


def _specs(targets: list[Path], profiles: list[str], overrides: list[str]) -> list[Spec]:
    specs = [Spec("profile", p, tuple(overrides)) for p in profiles]
    for target in targets:
        found = runs_under(target) if target.is_dir() and not (target / "run.json").is_file() else []
        specs.extend(Spec("run", str(p)) for p in found) if found else specs.append(spec_for_path(target))
    if not specs:
        found = runs_under(Path("runs"))
        specs = [Spec("run", str(p)) for p in found] or [Spec("profile", p) for p in DEFAULT_PROFILES]
    if overrides and not profiles:
        raise ConfigError("--set applies to --profile evaluations only; a run is evaluated with its own profile")
    return specs


def _format(row: TableRow, key: str, paper: bool) -> str:
    c = row.cells[key]
    scale = SCALE.get(key, 1.0)
    if math.isnan(c.mean):
        text = "-"
    else:
        digits = 0 if key in ("falls", "violations") else 2
        text = f"{c.mean * scale:.{digits}f}"
        if not math.isnan(c.half_width):
            text += f" ±{c.half_width * scale:.{digits}f}"
        if c.unreached:
            text += "*"
    if paper and key in PAPER_KEYS:
        ref = TABLE_I.get((row.model, row.method))
        value = getattr(ref, PAPER_KEYS[key]) if ref else None
        text += f" [dim]({value * scale:.1f})[/dim]" if value is not None else " [dim](-)[/dim]"
    return text


def _print_table(rows: list[TableRow], paper: bool) -> None:
    t = Table(title="Table I: greedy test episodes" + (" (paper's values in brackets)" if paper else ""))
    t.add_column("model")
    t.add_column("method")
    t.add_column("profile")
    t.add_column("runs", justify="right")
    for key in COLUMNS:
        t.add_column(HEADERS[key], justify="right")
    last_model = None
    for row in rows:
        if last_model is not None and row.model != last_model:
            t.add_section()
        last_model = row.model
        t.add_row(row.model, row.method, row.profile, str(row.runs), *(_format(row, k, paper) for k in COLUMNS))
    console.print(t)
    if any(r.cells["L_u"].unreached or r.cells["L_l"].unreached for r in rows):
        console.print("* setpoint never reached: the sum runs over the whole 15 s episode")
    console.print("± is the half width of the 95% confidence interval over runs (t-distribution)")


@app.command("eval")
@command
def eval_command(
    targets: list[Path] = typer.Argument(None, help="Run folders, folders of runs, or policy files."),
    profiles: list[str] = typer.Option([], "--profile", "-p", help="Evaluate a profile as it stands (repeatable)."),
    overrides: list[str] = SET_OPTION,
    episodes: int = typer.Option(1, "--episodes", min=1, help="Greedy episodes from each start pose."),
    jobs: int = typer.Option(os.cpu_count() or 1, "--jobs", min=1, help="Parallel processes for independent runs."),
    paper: bool = typer.Option(False, "--paper", help="Show the paper's Table I values beside each row."),
    save_trajectories: Path | None = typer.Option(None, "--save-trajectories", help="Write each episode as CSV here."),
    json_out: bool = JSON_OPTION,
    csv_out: bool = typer.Option(False, "--csv", help="Print CSV instead of a table."),
) -> None:
    """Greedy test episodes (no exploration, no learning) from both start poses, as the paper's Table I."""
    if json_out and csv_out:
        raise ConfigError("choose one of --json and --csv")
    specs = _specs(list(targets or []), profiles, overrides)
    save = str(save_trajectories) if save_trajectories else None
    if json_out or csv_out:
        results = evaluate_all(specs, episodes, save, jobs)
    else:
        with console.status(f"evaluating {len(specs)} source(s)"):
            results = evaluate_all(specs, episodes, save, jobs)
    rows = table(results)
    if json_out:
        print_json(
            {
                "rows": [row_dict(r) for r in rows],
                "episodes": [
                    {
                        "source": e.label,
                        "pose": ep.pose,
                        "switches": ep.switches,
                        "switch_times": ep.switch_times,
                        "cost_to_switch": ep.cost_to_switch,
                        "mismatch_to_switch": ep.mismatch_to_switch,
                        "reached": ep.reached,
                        "rmse": ep.rmse,
                        "falls": ep.falls,
                        "violations": ep.violations,
                        "fallbacks": ep.fallbacks,
                    }
                    for e in results
                    for ep in e.episodes
                ],
            }
        )
    elif csv_out:
        dicts = [row_dict(r) for r in rows]
        writer = csv.DictWriter(sys.stdout, fieldnames=list(dicts[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(dicts)
    else:
        _print_table(rows, paper)


@app.command("export")
@command
def export_command(
    run: Path = typer.Argument(..., help="A run folder made by 'mpmlctl train'."),
    output: Path = typer.Option(..., "-o", "--output", help="Policy file to write."),
) -> None:
    """Write RUN's greedy policy as a portable, checksummed file (no pickle)."""
    spec = spec_for_path(run)
    if spec.kind != "run":
        raise RunError(f"'{run}' is not a run folder; export takes a folder made by 'mpmlctl train'")
    source = resolve(spec)
    profile, state = source.profile, source.learner_state
    if profile.learner is None or state is None:
        raise RunError(f"run '{run}' has no learner to export")
    loop = build_loop(profile)
    try:
        learner = loop.learner
        if learner is None or not hasattr(learner, "policy_arrays"):
            raise RunError(
                f"learner plugin '{profile.learner.plugin}' cannot export a policy: its class has no"
                " policy_arrays(); add policy_arrays() -> dict[str, numpy.ndarray] (the greedy policy as named"
                " arrays) and load_policy(arrays) to it (see docs/export.md)"
            )
        learner.restore(state)
        size = write_policy(output, profile, learner.policy_arrays(), str(run))
    finally:
        loop.plant.close()
    console.print(f"wrote {output} ({size / 1e6:.2f} MB)")
