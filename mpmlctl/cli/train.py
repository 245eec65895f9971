"""``mpmlctl train``: learn a compensation on top of the nominal controller, with run folders and resume.

``--seeds 0-9`` trains several seeds of a profile in lock step in one process (``mpmlctl.lockstep``),
each into its own ordinary run folder; one run is a batch of one.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn
from rich.table import Table

from mpmlctl.cli.app import RATE_WINDOW_S, SET_OPTION, app, command, console, recent_rate
from mpmlctl.episode import Loop
from mpmlctl.errors import ConfigError, MpmlError, RunError
from mpmlctl.interrupts import interrupt_exit_code
from mpmlctl.profiles import Profile, learns, load_profile
from mpmlctl.registry import plugin_versions
from mpmlctl.runs import (
    Checkpoint,
    RunFolder,
    check_writable,
    command_line,
    default_run_path,
    disk_full,
    package_versions,
    write_progress,
)
from mpmlctl.training import Progress as TrainProgress
from mpmlctl.training import Trainer, build_loop, check_steps, summarize_test, train_together

LEGEND = (
    "L, E: NMPC cost and model-plant mismatch until the first setpoint is reached, L^u/E^u from the sitting start"
    " to the upper setpoint, L^l/E^l from standing to the lower one; the progress line's squats: mean of the pair"
)
MAX_SEEDS = 256
"""More runs than this in one process is a sweep, not a batch."""


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"`` or a mix (``"0-2,7"``) -> distinct non-negative seeds in the given order."""
    seeds: list[int] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            span = range(int(low), int(high) + 1) if dash else range(int(low), int(low) + 1)
        except ValueError:
            raise ConfigError(f"--seeds '{text}': '{part}' is not a seed or a range like 0-9") from None
        if not span or span.start < 0:
            raise ConfigError(f"--seeds '{text}': '{part}' is empty or negative; write for example 0-9")
        seeds.extend(s for s in span if s not in seeds)
    if len(seeds) > MAX_SEEDS:
        raise ConfigError(f"--seeds '{text}' gives {len(seeds)} runs; at most {MAX_SEEDS} (use mpmlctl sweep)")
    return seeds


@dataclass
class Target:
    """One run of the batch: profile, seed, step budget, and its folder (``run``, None until created:
    then made at ``path``, or at a dated path under --out)."""

    profile: Profile
    seed: int
    total: int
    run: RunFolder | None = None
    path: Path | None = None
    progress: Path | None = None
    """Where to write the steps done (for a sweep's display)."""
    dry_run: bool = False
    created: bool = False
    """Made by this process (a resumed run is never removed)."""


def _cell_targets(cells: Path) -> list[Target]:
    """The runs a sweep packs into one process: a JSON list of {profile, seed, steps, run_dir, progress}.

    A cell whose run folder exists is resumed from its last checkpoint and trained to ``steps`` (more
    than it had when the sweep was extended); the others start there.
    """
    try:
        entries = json.loads(cells.read_text(encoding="utf-8"))
        targets = []
        for entry in entries:
            run_dir, progress = Path(entry["run_dir"]), Path(entry["progress"])
            steps = check_steps(int(entry["steps"]), f"--cells {cells}: steps")
            if (run_dir / "run.json").is_file():
                (target,) = _resume_targets([run_dir], None, [], steps)
                target.progress = progress
            else:
                profile = load_profile(str(entry["profile"]))
                target = Target(profile, int(entry["seed"]), steps, path=run_dir, progress=progress)
            targets.append(target)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--cells {cells}: not a list of sweep cells ({type(exc).__name__}: {exc})") from exc
    return targets


def _resume_targets(
    resume: list[Path], profile_name: str | None, overrides: list[str], steps: int | None
) -> list[Target]:
    """The runs to resume, each locked until this process ends (a second writer is refused)."""
    if overrides:
        raise ConfigError("--set cannot change a run being resumed; start a new run instead")
    named = [path.resolve() for path in resume]
    twice = next((path for i, path in enumerate(resume) if named[i] in named[:i]), None)
    if twice is not None:
        raise ConfigError(f"--resume names '{twice}' twice; give each run once")
    targets: list[Target] = []
    try:
        for path in resume:
            run = RunFolder.open_for_training(path)
            targets.append(Target(run.profile(), 0, 0, run))
            info = run.info()
            if profile_name is not None and Path(profile_name).stem != info["profile"]:
                raise ConfigError(
                    f"--resume {path}: that run is of profile '{info['profile']}', not '{profile_name}';"
                    " drop --profile or resume a run of that profile"
                )
            targets[-1].seed = int(info["seed"])
            targets[-1].total = (
                check_steps(steps, "--steps")
                if steps is not None
                else int(info.get("steps", targets[-1].profile.training.steps))
            )
    except BaseException:
        for target in targets:
            if target.run is not None:
                target.run.unlock()
        raise
    return targets


def _new_targets(
    profile: str, overrides: list[str], seeds: list[int], steps: int | None, dry_run: bool
) -> list[Target]:
    resolved = load_profile(profile, overrides)
    if dry_run:
        if "dry_run" not in type(resolved.plant.config).model_fields:
            raise ConfigError(
                f"--dry-run is for hardware plants (plugin dynamixel); profile '{resolved.name}' uses"
                f" '{resolved.plant.plugin}', which never moves a motor anyway"
            )
        resolved = load_profile(profile, [*overrides, "plant.dry_run=true"])
    if not learns(resolved):
        raise ConfigError(
            f"profile '{resolved.name}' has no [learner] section and its controller learns nothing; nothing to"
            " train (try 'mpmlctl eval')"
        )
    total = (
        check_steps(steps, "--steps")
        if steps is not None
        else check_steps(resolved.training.steps, f"{resolved.source}: training.steps")
    )
    return [Target(resolved, seed, total, dry_run=dry_run) for seed in seeds]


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
        speed_estimate_period=RATE_WINDOW_S,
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
    steps: int | None = typer.Option(None, "--steps", min=1, help="Learning steps per run (default: the profile's)."),
    seed: int | None = typer.Option(None, "--seed", min=0, help="Seed of every random choice in the run [default: 0]."),
    seeds: str | None = typer.Option(
        None, "--seeds", help="Train these seeds in lock step in one process, e.g. 0-9 or 0,3,5 (one run folder each)."
    ),
    overrides: list[str] = SET_OPTION,
    out: Path | None = typer.Option(None, "--out", help="Folder under which run folders are made [default: runs]."),
    resume: list[Path] = typer.Option(
        [], "--resume", help="Continue this run folder from its last checkpoint (repeat to resume a batch)."
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Hardware: read sensors and log the commands that would be sent; torque stays off."
    ),
    run_dir: Path | None = typer.Option(None, "--run-dir", hidden=True, help="Exact run folder (used by sweep)."),
    progress_file: Path | None = typer.Option(None, "--progress-file", hidden=True, help="Write steps here (sweep)."),
    cells: Path | None = typer.Option(None, "--cells", hidden=True, help="JSON list of sweep cells to train together."),
) -> None:
    """Train PROFILE's learner on its plant, with greedy test episodes and checkpoints."""
    if resume and dry_run:
        raise ConfigError("--dry-run starts a new run; it cannot be combined with --resume")
    if resume and seeds is not None:
        raise ConfigError("--seeds starts new runs; to resume a batch, repeat --resume RUN for each run")
    if resume and (seed is not None or out is not None):
        raise ConfigError(
            f"{'--seed' if seed is not None else '--out'} is for a new run; a resumed run keeps its seed and its folder"
        )
    if seed is not None and seeds is not None:
        raise ConfigError("--seed and --seeds both name the seeds; give one of them")
    out = Path("runs") if out is None else out
    if seeds is not None and run_dir is not None:
        raise ConfigError("--run-dir names one run folder; it cannot be combined with --seeds")
    if cells is not None:
        targets = _cell_targets(cells)
    elif resume:
        targets = _resume_targets(resume, profile, overrides, steps)
    else:
        if profile is None:
            raise ConfigError("train needs --profile NAME (see 'mpmlctl profiles') or --resume RUN")
        targets = _new_targets(profile, overrides, parse_seeds(seeds) if seeds else [seed or 0], steps, dry_run)
        check_writable(run_dir.parent if run_dir is not None else out)
        for target in targets:
            target.path = run_dir
    if progress_file is not None and len(targets) == 1:
        targets[0].progress = progress_file
    loops: list[Loop] = []
    try:
        try:
            for target in targets:
                loops.append(build_loop(target.profile))
            if len(loops) > 1 and any(loop.plant.realtime for loop in loops):
                raise ConfigError("a batch cannot drive a real robot: train one run at a time on hardware")
            trainers = _start(targets, loops, out)
        except BaseException:
            for target in targets:  # refused before training: a run made for it holds nothing
                if target.created and target.run is not None and not target.run.holds_results():
                    target.run.discard()
            raise
        try:
            results = _train(trainers, [target.progress for target in targets])
        except BaseException as exc:
            reported = [_stopped(target, exc) for target in targets]
            if len(targets) == 1 and reported[0] is not None:
                raise reported[0] from exc
            raise
    except OSError as exc:
        if disk_full(exc):
            raise RunError(f"no space left on device (writing '{exc.filename}'); free space and try again") from exc
        raise RunError(f"could not write '{exc.filename}' ({exc.strerror}); fix the disk or choose --out DIR") from exc
    finally:
        for loop in loops:
            loop.plant.close()
        for target in targets:
            if target.run is not None:
                target.run.unlock()
    _report(trainers, targets, results)


def _start(targets: list[Target], loops: list[Loop], out: Path) -> list[Trainer]:
    """Create (or open) every run folder and its trainer; restore the resumed ones."""
    trainers = []
    now = datetime.now(UTC)
    for target, loop in zip(targets, loops, strict=True):
        if target.run is None:
            info = {
                "profile": target.profile.name,
                "seed": target.seed,
                "steps": target.total,
                "command": command_line(),
                "dry_run": target.dry_run,
                "versions": package_versions(),
                "plugins": plugin_versions(target.profile),
                "status": "running",
            }
            path = target.path or default_run_path(out, target.profile.name, target.seed, now)
            target.run = RunFolder.create(path, target.profile.to_toml(), info)
            target.created = True
        trainer = Trainer(target.profile, loop, target.run, target.seed, target.total)
        if not target.created:
            latest = target.run.latest_checkpoint()
            if latest is not None:
                trainer.restore(latest)
                if target.total < trainer.steps:
                    raise ConfigError(
                        f"--steps {target.total}: the run is at step {trainer.steps} already ({target.run.path});"
                        " give more steps, or none"
                    )
                console.print(f"resuming {target.run.path} at step {trainer.steps}")
            target.run.update_info(status="running", steps=target.total)
        trainers.append(trainer)
    return trainers


def _resume_hint(trainers: list[Trainer]) -> str:
    return "mpmlctl train " + " ".join(f"--resume {t.run.path}" for t in trainers)


def _stopped(target: Target, exc: BaseException) -> MpmlError | None:
    """Record why a run stopped and return the error that says what to do next (None: nothing to add).

    A run made by this process that holds nothing of value is removed instead.
    """
    run = target.run
    if run is None:
        return None
    if isinstance(exc, MpmlError | OSError):  # OSError: a full disk, or a device that failed
        return run.stopped(exc, fresh=target.created)
    if target.created and not run.holds_results():
        run.discard()  # nothing worth resuming: leave no half-made folder
    return None


def _train(trainers: list[Trainer], progress: list[Path | None]) -> list[Checkpoint | Exception]:
    with _progress_bar() as bar:
        callbacks = [_display(bar, trainer, file) for trainer, file in zip(trainers, progress, strict=True)]
        try:
            return train_together(trainers, callbacks)
        except KeyboardInterrupt as exc:
            unfinished = [t for t in trainers if not t.done]
            if not unfinished:  # the signal came after the last step: every run is finished and saved
                for trainer in trainers:
                    trainer.run.update_info(status="done")
                raise
            for trainer in unfinished:
                trainer.run.update_info(status="interrupted")
            bar.stop()
            saved = ", ".join(str(t.saved_steps) for t in unfinished)
            with contextlib.suppress(OSError):  # after SIGHUP the terminal may be gone; the run is saved
                typer.echo(
                    f"interrupted; checkpoint saved at step {saved}. Resume with: {_resume_hint(unfinished)}", err=True
                )
            raise typer.Exit(interrupt_exit_code(exc)) from None


def _report(trainers: list[Trainer], targets: list[Target], results: list[Checkpoint | Exception]) -> None:
    """Each finished run's summary; the runs that stopped with an error are recorded and reported."""
    errors: list[Exception] = []
    for trainer, target, result in zip(trainers, targets, results, strict=True):
        if isinstance(result, Exception):
            errors.append(_stopped(target, result) or result)
        else:
            trainer.run.update_info(status="done")
    _print_summary([t for t, r in zip(trainers, results, strict=True) if not isinstance(r, Exception)])
    if len(trainers) == 1 and errors:
        if errors[0] is results[0]:
            raise errors[0]
        raise errors[0] from results[0]  # type: ignore[misc]
    if errors:
        for error in errors:
            typer.echo(f"error: {error}", err=True)
        raise MpmlError(f"{len(errors)} of {len(trainers)} runs stopped with an error (see above)")


def _display(bar: Progress, trainer: Trainer, progress_file: Path | None) -> Callable[[TrainProgress], None]:
    """The callback that shows one run's progress after each learning episode (one bar per run)."""
    task = bar.add_task(
        f"{trainer.profile.name} s{trainer.seed}",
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
        test = _test_text(p.last_test)
        bar.update(task, completed=p.steps, episodes=p.episodes, falls=p.falls, test=test)
        rate = recent_rate(bar, task, (p.steps - start_steps) / (bar.tasks[task].elapsed or 1e-9))
        bar.update(task, rate=rate)
        if not console.is_terminal and len(trainer.metrics) > logged_tests:  # a log file sees each test pair
            logged_tests = len(trainer.metrics)
            console.print(
                f"{trainer.profile.name} s{trainer.seed}: step {p.steps}/{p.total}  {rate:.0f} steps/s"
                f"  episodes {p.episodes}  falls {p.falls}  test: {test}",
                markup=False,
                highlight=False,
            )
        if progress_file is not None:
            write_progress(progress_file, p.steps, p.total)

    return show


def _print_summary(finished: list[Trainer]) -> None:
    """One table of the last test pair of every finished run (a seed column for a batch)."""
    if not finished:
        return
    batch = len(finished) > 1
    first = finished[0]
    title = f"{first.profile.name}{'' if batch else f' s{first.seed}'}: last test episodes after {first.steps} steps"
    table = Table(title=title)
    for column in (("seed",) if batch else ()) + ("pose", "squats", "L", "E", "falls", "violations", "rmse"):
        table.add_column(column)
    for trainer in finished:
        for row in trainer.metrics[-2:]:
            upper = row["pose"] == "sitting"
            table.add_row(
                *((str(trainer.seed),) if batch else ()),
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
    for trainer in finished:
        console.print(f"run folder: {trainer.run.path}")
