"""``mpmlctl eval`` (Table I) and ``mpmlctl export`` (portable policy files)."""

from __future__ import annotations

import csv
import math
import os
import sys
from dataclasses import replace
from pathlib import Path

import typer
from rich.table import Table

from mpmlctl.cli.app import JSON_OPTION, SET_OPTION, app, command, console, print_json
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.evaluation import (
    COLUMNS,
    LeftOut,
    Spec,
    TableRow,
    evaluate_all,
    resolve,
    row_dict,
    runs_under,
    spec_for_path,
    table,
    with_results,
)
from mpmlctl.paper import TABLE_I
from mpmlctl.policy_file import read_policy, write_policy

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


def _specs(targets: list[Path], profiles: list[str], overrides: list[str], rerun: bool, hardware: bool) -> list[Spec]:
    """What to evaluate; only a target named on the command line may be re-run on hardware."""
    specs = [Spec("profile", p, tuple(overrides)) for p in profiles]
    for target in targets:
        found = runs_under(target) if target.is_dir() and not (target / "run.json").is_file() else []
        if found:
            specs.extend(Spec("run", str(p), rerun=rerun) for p in found)
        else:
            specs.append(replace(spec_for_path(target), rerun=rerun, hardware=hardware))
    if not specs:
        found = runs_under(Path("runs"))
        specs = [Spec("run", str(p), rerun=rerun) for p in found] or [Spec("profile", p) for p in DEFAULT_PROFILES]
    if overrides and not profiles:
        raise ConfigError("--set applies to --profile evaluations only; a run is evaluated with its own profile")
    return _once(specs)


def _once(specs: list[Spec]) -> list[Spec]:
    """Each source once: a run named twice, or found under two of the folders given, is one run of its row."""
    unique: dict[tuple[str, str], Spec] = {}
    for spec in specs:
        key = (spec.kind, spec.target if spec.kind == "profile" else str(Path(spec.target).resolve()))
        seen = unique.setdefault(key, spec)
        unique[key] = replace(seen, hardware=seen.hardware or spec.hardware)
    return list(unique.values())


def writable_folder(path: Path, option: str) -> Path:
    """Create the output folder ``path`` (and its parents), or say in one line why it cannot be one."""
    if path.exists() and not path.is_dir():
        raise RunError(f"{option} '{path}' is a file, not a folder; give a folder for the output")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"{option} '{path}': cannot create the folder ({exc.strerror}); choose another one") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise RunError(f"{option} '{path}': the folder is not writable; choose another one")
    return path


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
        value = _paper_values(row).get(key)
        text += f" [dim]({value * scale:.1f})[/dim]" if value is not None else " [dim](-)[/dim]"
    return text


def _paper_values(row: TableRow) -> dict[str, float | None]:
    """The paper's Table I values of the row's model and method, unscaled; empty when the paper has no such row."""
    ref = TABLE_I.get((row.model, row.method))
    return {key: getattr(ref, field) for key, field in PAPER_KEYS.items()} if ref else {}


def _print_table(rows: list[TableRow], paper: bool, recorded: bool, left: LeftOut) -> None:
    t = Table(
        title="Table I: greedy test episodes" + (" (paper's values in brackets)" if paper else ""),
        caption="L^u, E^u: cost and mismatch from the sitting start until the upper setpoint;"
        " L^l, E^l: from the standing start until the lower setpoint",
    )
    t.add_column("model")
    t.add_column("method")
    t.add_column("profile", overflow="fold")  # grid points share long prefixes: never cut them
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
    cells = [c for r in rows for c in r.cells.values()]
    if any(c.unreached for c in cells):
        console.print("* setpoint never reached: the sum runs over the whole episode")
    if any(not math.isnan(c.mean) and not math.isnan(c.half_width) for c in cells):
        console.print("± is the half width of the 95% confidence interval over runs (t-distribution)")
    if recorded:
        console.print("runs: their last recorded test pair (--rerun runs the greedy episodes again)")
    for note in _notes(rows, left):
        console.print(note)


def _notes(rows: list[TableRow], left: LeftOut) -> list[str]:
    """What the rows leave out (dry runs, runs not tested yet) and, a line per row, runs without a final
    checkpoint: their numbers may still change."""
    notes = left_out_notes(left)
    for row in rows:
        if row.unfinished_at:
            low, high = min(row.unfinished_at), max(row.unfinished_at)
            at = f"{low:,}" if low == high else f"{low:,} to {high:,}"
            notes.append(
                f"unfinished: {len(row.unfinished_at)} of {row.runs} runs of {row.profile}, shown at their newest"
                f" checkpoint ({at} learning steps); resume them or let them finish"
            )
    return notes


def _squats_of_runs(squats: list[float]) -> str:
    """Each run's squats, most first, repeats counted: "3 x7, 2.75 x2, 1" (squats come in quarters)."""
    counts: dict[float, int] = {}
    for value in sorted(squats, reverse=True):
        counts[value] = counts.get(value, 0) + 1
    return ", ".join(f"{value:.4g}" + (f" x{n}" if n > 1 else "") for value, n in counts.items())


def _print_per_run(rows: list[TableRow]) -> None:
    t = Table(title="Per run: final squats, and learning steps to the first test pair with 3 squats")
    t.add_column("model")
    t.add_column("method")
    t.add_column("profile", overflow="fold")  # grid points share long prefixes: never cut them
    t.add_column("runs", justify="right")
    t.add_column("squats of each run")
    t.add_column("min", justify="right")
    t.add_column("max", justify="right")
    t.add_column("steps to 3 squats", justify="right")
    t.add_column("runs there", justify="right")
    for row in rows:
        learned = row.learned
        if row.learned_at is None:
            steps, there = "-", "-"
        else:
            steps = "never" if math.isnan(learned.mean) else f"{learned.mean:,.0f}"
            if not math.isnan(learned.half_width):
                steps += f" ±{learned.half_width:,.0f}"
            there = f"{row.learned_runs}/{row.runs}"
        t.add_row(
            row.model, row.method, row.profile, str(row.runs), _squats_of_runs(row.squats_per_run),
            f"{min(row.squats_per_run):.4g}", f"{max(row.squats_per_run):.4g}", steps, there,
        )  # fmt: skip
    console.print(t)
    console.print(
        "steps to 3 squats: mean ± 95% CI over the runs that got there, from their recorded test pairs"
        " (every test_every_episodes learning episodes); '-': no learning history (a profile or a policy)"
    )


def left_out_notes(left: LeftOut) -> list[str]:
    """A line for each kind of run left out, naming them (``evaluation.why_no_results``)."""
    why = {
        "dry": "dry run(s), which have no results",
        "untested": "run(s) with no test episode yet (train them longer, or resume them)",
    }
    return [f"left out {len(paths)} {why[kind]}: {', '.join(paths)}" for kind, paths in left.items() if paths]


@app.command("eval")
@command
def eval_command(
    targets: list[Path] = typer.Argument(None, help="Run folders, folders of runs, or policy files."),
    profiles: list[str] = typer.Option([], "--profile", "-p", help="Evaluate a profile as it stands (repeatable)."),
    overrides: list[str] = SET_OPTION,
    episodes: int = typer.Option(1, "--episodes", min=1, help="Greedy episodes from each start pose (re-runs)."),
    rerun: bool = typer.Option(
        False, "--rerun", help="Run each run's greedy episodes again on its plant instead of reading its record."
    ),
    rerun_hardware: bool = typer.Option(
        False, "--rerun-hardware", help="Also re-run hardware runs named on the command line: this moves the robot."
    ),
    jobs: int = typer.Option(os.cpu_count() or 1, "--jobs", min=1, help="Parallel processes for independent runs."),
    paper: bool = typer.Option(False, "--paper", help="Show the paper's Table I values beside each row."),
    per_run: bool = typer.Option(
        False, "--per-run", help="Also show each row's runs: final squats, min, max, steps to 3 squats."
    ),
    save_trajectories: Path | None = typer.Option(
        None, "--save-trajectories", help="Write each episode as CSV here (needs --rerun for runs)."
    ),
    json_out: bool = JSON_OPTION,
    csv_out: bool = typer.Option(False, "--csv", help="Print CSV instead of a table."),
) -> None:
    """Greedy test episodes (no exploration, no learning) from both start poses, as the paper's Table I.

    A run shows its recorded final test pair; --rerun runs it again (hardware only with --rerun-hardware)."""
    if json_out and csv_out:
        raise ConfigError("choose one of --json and --csv")
    rerun = rerun or rerun_hardware
    specs, left = with_results(_specs(list(targets or []), profiles, overrides, rerun, rerun_hardware))
    if not specs:
        raise RunError(f"nothing to evaluate: {'; '.join(left_out_notes(left))}")
    records = [s.target for s in specs if s.kind == "run" and not s.rerun]
    if records and save_trajectories is not None:
        raise ConfigError(
            f"--save-trajectories records new episodes, and '{records[0]}' is shown from its record: add --rerun"
        )
    if records and episodes > 1:
        raise ConfigError(f"--episodes {episodes}: '{records[0]}' records one test pair; add --rerun to run more")
    save = str(writable_folder(save_trajectories, "--save-trajectories")) if save_trajectories else None
    if json_out or csv_out:
        results = evaluate_all(specs, episodes, save, jobs)
    else:
        with console.status(f"evaluating {len(specs)} source(s)"):
            results = evaluate_all(specs, episodes, save, jobs)
    rows = table(results)
    if json_out:
        print_json(
            {
                "rows": [
                    {
                        **row_dict(r),
                        "squats_per_run": r.squats_per_run,
                        "steps_to_3_squats_per_run": r.learned_at,
                        "unfinished_at_steps": r.unfinished_at,
                        **({"paper": _paper_values(r) or None} if paper else {}),
                    }
                    for r in rows
                ],
                "episodes": [
                    {
                        "source": e.label,
                        "recorded": e.recorded,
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
                "skipped_dry_runs": left["dry"],
                "skipped_untested_runs": left["untested"],
            }
        )
    elif csv_out:
        dicts = [row_dict(r) for r in rows]
        writer = csv.DictWriter(sys.stdout, fieldnames=list(dicts[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(dicts)
        for note in _notes(rows, left):
            typer.echo(note, err=True)
    else:
        _print_table(rows, paper, bool(records), left)
        if per_run:
            _print_per_run(rows)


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
    if output.is_dir():
        raise RunError(f"-o '{output}' is a folder; give a file name, for example {output / (run.name + '.policy')}")
    writable_folder(output.parent, "-o")
    if output.exists():
        try:
            read_policy(output)  # a policy file is exported again over itself; anything else is kept
        except RunError:
            raise RunError(
                f"-o '{output}' exists and is not a readable policy file; it is kept: remove it or choose another -o"
            ) from None
    source = resolve(spec)
    profile, state = source.profile, source.learner_state
    if profile.learner is None or state is None:
        raise RunError(f"run '{run}' has no learner to export")
    learner = profile.learner.build("learners")  # the actor is all a policy needs: no plant, no robot
    if not hasattr(learner, "policy_arrays"):
        raise RunError(
            f"learner plugin '{profile.learner.plugin}' cannot export a policy: its class has no"
            " policy_arrays(); add policy_arrays() -> dict[str, numpy.ndarray] (the greedy policy as named"
            " arrays) and load_policy(arrays) to it (see docs/export.md)"
        )
    learner.restore(state)
    try:
        size = write_policy(output, profile, learner.policy_arrays(), str(run))
    except OSError as exc:
        raise RunError(f"-o '{output}': cannot write the policy file ({exc.strerror}); choose another -o") from None
    console.print(f"wrote {output} ({size / 1e6:.2f} MB)")
    if source.unfinished_at is not None:
        console.print(
            f"the run has not finished: this is its newest checkpoint, at {source.unfinished_at:,} learning steps;"
            " export it again once it has"
        )
