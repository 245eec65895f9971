"""``mpmlctl train``: learn a compensation on top of the nominal controller, with run folders and resume."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn
from rich.table import Table

from mpmlctl.cli.app import SET_OPTION, app, command, console
from mpmlctl.episode import Loop
from mpmlctl.errors import ConfigError, MpmlError, RunError
from mpmlctl.profiles import Profile, load_profile
from mpmlctl.runs import (
    RunFolder,
    check_writable,
    command_line,
    default_run_path,
    disk_full,
    package_versions,
    write_progress,
)
from mpmlctl.training import Progress as TrainProgress
from mpmlctl.training import Trainer, build_loop, check_steps, summarize_test


def _resume_target(
    run: RunFolder, profile_name: str | None, overrides: list[str], steps: int | None
) -> tuple[Profile, int, int]:
    """The resolved profile, seed and total steps of a run being resumed."""
    info = run.info()
    if profile_name is not None and Path(profile_name).stem != info["profile"]:
        raise ConfigError(
            f"--resume {run.path}: that run is of profile '{info['profile']}', not '{profile_name}';"
            " drop --profile or resume a run of that profile"
        )
    if overrides:
        raise ConfigError("--set cannot change a run being resumed; start a new run instead")
    resolved = run.profile()
    total = check_steps(steps, "--steps") if steps is not None else int(info.get("steps", resolved.training.steps))
    return resolved, int(info["seed"]), total


def _new_target(profile: str | None, overrides: list[str], dry_run: bool, steps: int | None) -> tuple[Profile, int]:
    if profile is None:
        raise ConfigError("train needs --profile NAME (see 'mpmlctl profiles') or --resume RUN")
    resolved = load_profile(profile, overrides)
    if dry_run:
        if "dry_run" not in type(resolved.plant.config).model_fields:
            raise ConfigError(
                f"--dry-run is for hardware plants (plugin dynamixel); profile '{resolved.name}' uses"
                f" '{resolved.plant.plugin}', which never moves a motor anyway"
            )
        resolved = load_profile(profile, [*overrides, "plant.dry_run=true"])
    if resolved.learner is None:
        raise ConfigError(f"profile '{resolved.name}' has no [learner] section; nothing to train (try 'mpmlctl eval')")
    if steps is not None:
        return resolved, check_steps(steps, "--steps")
    return resolved, check_steps(resolved.training.steps, f"{resolved.source}: training.steps")


LEGEND = (
    "L, E: NMPC cost and model-plant mismatch until the first setpoint is reached, L^u/E^u from the sitting start"
    " to the upper setpoint, L^l/E^l from standing to the lower one; the progress line's squats: mean of the pair"
)


def _progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        TextColumn("{task.fields[rate]:>6.0f} steps/s"),
        TimeRemainingColumn(),
        TextColumn("ep {task.fields[episodes]}  falls {task.fields[falls]}  test: {task.fields[test]}"),
        console=console,
        transient=False,
    )


def _test_text(rows: list[dict[str, object]]) -> str:
    summary = summarize_test(rows)
    if not summary:
        return "-"
    return f"{summary['squats']:.1f} squats (mean of pair), L^u {summary['L_u']:.3g}, L^l {summary['L_l']:.3g}"


@app.command("train")
@command
def train_command(
    profile: str | None = typer.Option(None, "--profile", "-p", help="Profile name or .toml path."),
    steps: int | None = typer.Option(None, "--steps", min=1, help="Learning steps (default: the profile's)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of every random choice in the run."),
    overrides: list[str] = SET_OPTION,
    out: Path = typer.Option(Path("runs"), "--out", help="Folder under which run folders are made."),
    resume: Path | None = typer.Option(None, "--resume", help="Continue this run folder from its last checkpoint."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Hardware: read sensors and log the commands that would be sent; torque stays off."
    ),
    run_dir: Path | None = typer.Option(None, "--run-dir", hidden=True, help="Exact run folder (used by sweep)."),
    progress_file: Path | None = typer.Option(None, "--progress-file", hidden=True, help="Write steps here (sweep)."),
) -> None:
    """Train PROFILE's learner on its plant, with greedy test episodes and checkpoints."""
    if resume is not None and dry_run:
        raise ConfigError("--dry-run starts a new run; it cannot be combined with --resume")
    run: RunFolder | None = None
    loop: Loop | None = None
    try:
        if resume is not None:
            run = RunFolder.open_for_training(resume)  # locked until this process ends
            resolved, seed, total = _resume_target(run, profile, overrides, steps)
        else:
            resolved, total = _new_target(profile, overrides, dry_run, steps)
            check_writable(run_dir.parent if run_dir is not None else out)
        loop = build_loop(resolved)
        if run is None:
            info = {
                "profile": resolved.name,
                "seed": seed,
                "steps": total,
                "dry_run": dry_run,
                "command": command_line(),
                "versions": package_versions(),
                "status": "running",
            }
            path = run_dir if run_dir is not None else default_run_path(out, resolved.name, seed)
            run = RunFolder.create(path, resolved.to_toml(), info)
        trainer = Trainer(resolved, loop, run, seed, total)
        if resume is not None:
            latest = run.latest_checkpoint()
            if latest is not None:
                trainer.restore(latest)
                if total < trainer.steps:
                    raise ConfigError(
                        f"--steps {total}: the run is at step {trainer.steps} already; give more steps, or none"
                    )
                console.print(f"resuming {run.path} at step {trainer.steps}")
            run.update_info(status="running", steps=total)
        _train_recorded(trainer, run, progress_file, fresh=resume is None)
    except OSError as exc:
        if not disk_full(exc):
            raise
        raise RunError(f"no space left on device (writing '{exc.filename}'); free space and try again") from exc
    finally:
        if loop is not None:
            loop.plant.close()
        if run is not None:
            run.unlock()


def _train_recorded(trainer: Trainer, run: RunFolder, progress_file: Path | None, *, fresh: bool) -> None:
    """Train; a stop mid-run is recorded in the run and told with what can be done next."""
    try:
        _train(trainer, run, progress_file)
    except BaseException as exc:
        if isinstance(exc, MpmlError) or disk_full(exc):
            raise run.stopped(exc, fresh=fresh) from exc
        if fresh and not run.holds_results():
            run.discard()  # nothing worth resuming: leave no half-made folder
        raise


def _train(trainer: Trainer, run: RunFolder, progress_file: Path | None) -> None:
    with _progress_bar() as bar:
        task = bar.add_task(
            trainer.profile.name,
            total=trainer.total_steps,
            completed=trainer.steps,
            rate=0.0,
            episodes=trainer.episodes,
            falls=0,
            test="-",
        )
        start_steps = trainer.steps

        logged_tests = len(trainer.metrics)

        def show(p: TrainProgress) -> None:
            nonlocal logged_tests
            elapsed = bar.tasks[0].elapsed or 1e-9
            rate = (p.steps - start_steps) / elapsed
            test = _test_text(p.last_test)
            bar.update(task, completed=p.steps, rate=rate, episodes=p.episodes, falls=p.falls, test=test)
            if not console.is_terminal and len(trainer.metrics) > logged_tests:  # a log file sees each test pair
                logged_tests = len(trainer.metrics)
                console.print(
                    f"step {p.steps}/{p.total}  {rate:.0f} steps/s  episodes {p.episodes}"
                    f"  falls {p.falls}  test: {test}",
                    markup=False,
                    highlight=False,
                )
            if progress_file is not None:
                write_progress(progress_file, p.steps, p.total)

        try:
            trainer.train(show)
        except KeyboardInterrupt:
            run.update_info(status="interrupted")
            bar.stop()
            typer.echo(
                f"interrupted; checkpoint saved at step {trainer.saved_steps}. "
                f"Resume with: mpmlctl train --resume {run.path}",
                err=True,
            )
            raise typer.Exit(130) from None
    run.update_info(status="done")
    _print_summary(trainer, run)


def _print_summary(trainer: Trainer, run: RunFolder) -> None:
    table = Table(title=f"{trainer.profile.name}: last test episodes after {trainer.steps} steps")
    for column in ("pose", "squats", "L", "E", "falls", "violations", "rmse"):
        table.add_column(column)
    for row in trainer.metrics[-2:]:
        upper = row["pose"] == "sitting"
        table.add_row(
            str(row["pose"]),
            f"{float(row['squats']):.1f}",
            f"{float(row['L_u' if upper else 'L_l']):.4g}",
            f"{float(row['E_u' if upper else 'E_l']):.4g}",
            str(row["falls"]),
            str(row["violations"]),
            f"{float(row['rmse']):.3g}",
        )
    console.print(table)
    console.print(LEGEND, markup=False, highlight=False)
    console.print(f"run folder: {run.path}")
