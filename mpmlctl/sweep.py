"""Sweeps: a grid of training runs (learner x sigma x seed, plus any profile key), run by a local
process pool or on a Ray cluster, resumable, with bounded retries of killed cells.

Each cell is an ordinary training run folder, made by ``mpmlctl train``; the local executor packs
several cells into one process, trained in lock step (``mpmlctl.lockstep``):

    <sweep>/sweep.json                 the manifest: base profile, --set overrides, grid, steps, cells
    <sweep>/status.json                per cell: done / failed, attempts, last error
    <sweep>/profiles/<profile>.toml    the resolved profile of each grid point (seeds share it)
    <sweep>/runs/<profile>/s<seed>/    the cell's run folder
    <sweep>/batches/<cell>.json        the cells one process trains in lock step (``--batch``)
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, TypeAdapter, ValidationError

from mpmlctl.atomic import write_text
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.profiles import PluginSection, Profile, apply_overrides, parse_override, profile_from_dict
from mpmlctl.registry import load_plugin
from mpmlctl.runs import read_progress

FORMAT = 2
"""2: a swapped-in learner no longer inherits the base learner's settings; ``set`` is recorded."""
MAX_BATCH = 10
"""Cells trained in lock step in one process at the most, by default."""
SIGMA_KEY = "learner.ou_sigma"
"""The exploration-noise field that ``--sigma`` sets (the DPG learners' OU innovation std)."""


@dataclass(frozen=True)
class Cell:
    profile: str
    """Name of the grid point's profile (shared by its seeds)."""
    seed: int
    overrides: tuple[str, ...]
    """The grid values, as --set overrides of the base profile."""

    @property
    def name(self) -> str:
        return f"{self.profile}/s{self.seed}"


def _value_name(value: str) -> str:
    return value.replace("/", "_").replace(" ", "")


def parse_axes(learners: str | None, sigma: str | None, grid: Sequence[str]) -> dict[str, list[str]]:
    """The grid's axes, key -> values: ``--learners cal,mpml``, ``--sigma 0.005,0.1`` and each
    ``--grid section.key=v1,v2``. An axis without values, a value listed twice or a key given twice is
    refused: each would make an empty grid, two cells of one name, or silently drop values."""
    given: list[tuple[str, str, str]] = []  # (option as the user wrote it, key, values)
    if learners is not None:
        given.append((f"--learners '{learners}'", "learner.plugin", learners))
    if sigma is not None:
        given.append((f"--sigma '{sigma}'", SIGMA_KEY, sigma))
    for item in grid:
        key, sep, text = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(
                f"--grid '{item}': expected section.key=v1,v2, for example --grid learner.gamma=0.97,0.99"
            )
        given.append((f"--grid '{item}'", key.strip(), text))
    axes: dict[str, list[str]] = {}
    for option, key, text in given:
        values = [v.strip() for v in text.split(",") if v.strip()]
        if not values:
            raise ConfigError(f"{option}: no values; list them separated by commas, as in --sigma 0.005,0.1")
        twice = next((v for i, v in enumerate(values) if v in values[:i]), None)
        if twice is not None:
            raise ConfigError(f"{option} lists '{twice}' twice; give each value once")
        if key in axes:
            raise ConfigError(f"{option}: {key} is already an axis of this grid; give all its values in one place")
        axes[key] = values
    return axes


AXIS_NAMES = {"learner.plugin": "", SIGMA_KEY: "sigma"}


def make_cells(base: str, axes: dict[str, list[str]], seeds: int) -> list[Cell]:
    keys = list(axes)
    cells: list[Cell] = []
    for combo in itertools.product(*(axes[k] for k in keys)):
        parts = [base] + [
            f"{AXIS_NAMES.get(k, k.split('.')[-1])}{_value_name(v)}" for k, v in zip(keys, combo, strict=True)
        ]
        name = "-".join(parts)
        overrides = tuple(f"{k}={v}" for k, v in zip(keys, combo, strict=True))
        if any(c.profile == name for c in cells):
            raise ConfigError(
                f"two grid points get the same name '{name}' (in names, '/' becomes '_' and spaces go):"
                " give values that differ otherwise"
            )
        cells.extend(Cell(name, seed, overrides) for seed in range(seeds))
    return cells


def cell_profile(base: Profile, cell: Cell, overrides: Sequence[str] = ()) -> Profile:
    """The base profile with the cell's grid values.

    A swapped-in learner starts from its own defaults plus the learner keys given on the command line
    (``overrides``, the sweep's --set, then the grid's): the base profile's [learner] settings, defaults
    or not, are those of the base learner, and its description says so. A learner that needs no
    controller runs without one.
    """
    raw, _ = apply_overrides(base.resolved(), cell.overrides)
    plugin = raw.get("learner", {}).get("plugin")
    if plugin != _plugin(base.learner):
        learner = load_plugin("learners", plugin)
        given = [o for o in (*overrides, *cell.overrides) if parse_override(o)[0][0] == "learner"]
        explicit = apply_overrides({}, given)[0]["learner"]
        raw["learner"] = {k: v for k, v in explicit.items() if k == "plugin" or k in learner.Config.model_fields}
        if not getattr(learner, "needs_controller", True):
            raw.pop("controller", None)
        before = _plugin(base.learner)
        swapped = f"in place of '{before}' in" if before else "added to"
        raw["description"] = f"learner '{plugin}' (its own defaults) {swapped}: {base.description}"
    set_keys = apply_overrides({}, overrides)[1]
    return profile_from_dict(raw, cell.profile, f"sweep grid point '{cell.profile}'", set_keys)


def _plugin(section: PluginSection | None) -> str | None:
    return None if section is None else section.plugin


@dataclass
class Sweep:
    folder: Path
    base: Profile
    axes: dict[str, list[str]]
    seeds: int
    steps: int
    overrides: tuple[str, ...] = ()
    """The command line's --set overrides (already applied to ``base``)."""
    cells: list[Cell] = field(default_factory=list)
    status: dict[str, dict[str, Any]] = field(default_factory=dict)
    _final_steps: dict[str, tuple[int, int]] = field(default_factory=dict, repr=False)
    """Per cell: (mtime_ns, steps) of its final checkpoint's meta.json as last read."""

    @property
    def manifest_path(self) -> Path:
        return self.folder / "sweep.json"

    def run_dir(self, cell: Cell, root: Path | None = None) -> Path:
        return (root or self.folder) / "runs" / cell.profile / f"s{cell.seed}"

    def profile_path(self, cell: Cell, root: Path | None = None) -> Path:
        return (root or self.folder) / "profiles" / f"{cell.profile}.toml"

    def manifest(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "base_profile": self.base.name,
            "base": self.base.resolved(),
            "axes": self.axes,
            "seeds": self.seeds,
            "steps": self.steps,
            "set": list(self.overrides),
            "cells": [asdict(c) for c in self.cells],
        }

    def prepare(self) -> None:
        """Validate every grid point, check that an existing sweep here has the same grid, then write the
        manifest and the grid points' profiles (nothing is written when anything is refused)."""
        self.cells = make_cells(self.base.name, self.axes, self.seeds)
        points = {c.profile: c for c in self.cells}.values()
        profiles = {self.profile_path(c): cell_profile(self.base, c, self.overrides).to_toml() for c in points}
        wanted = self.manifest()
        if self.manifest_path.is_file():
            found = load_sweep(self.folder)
            if same_sweep_keys(found) != same_sweep_keys(wanted):
                raise ConfigError(
                    f"{self.folder} holds a different sweep (profile, grid, seeds or --set differ);"
                    " choose another --out or repeat the original command"
                )
            if int(found.get("steps", 0)) > self.steps:
                raise ConfigError(
                    f"{self.folder} holds a sweep of {found['steps']} steps per cell; --steps can extend it"
                    f" but not shorten it: give --steps {found['steps']} or more"
                )
        self.status = load_status(self.folder)
        (self.folder / "profiles").mkdir(parents=True, exist_ok=True)
        for path, text in profiles.items():
            write_text(path, text)
        write_text(self.manifest_path, json.dumps(wanted, indent=2))

    def done(self, cell: Cell) -> bool:
        """Its final checkpoint holds this sweep's steps (fewer: the sweep was extended since).

        The display asks every 50 ms for every cell: a stat each, and a read only of a new final.
        """
        meta = self.run_dir(cell) / "final" / "meta.json"
        try:
            stamp = meta.stat().st_mtime_ns
        except OSError:
            return False
        known = self._final_steps.get(cell.name)
        if known is None or known[0] != stamp:
            try:
                known = (stamp, int(json.loads(meta.read_text(encoding="utf-8"))["steps"]))
            except (OSError, ValueError, KeyError, TypeError):
                return False
            self._final_steps[cell.name] = known
        return known[1] >= self.steps

    def started(self, cell: Cell) -> bool:
        return (self.run_dir(cell) / "run.json").is_file()

    def progress_path(self, cell: Cell, root: Path | None = None) -> Path:
        return self.run_dir(cell, root).parent / f".s{cell.seed}.progress"

    def command(self, cell: Cell, root: Path | None = None) -> list[str]:
        """The ``mpmlctl train`` command of a cell: a fresh run, or a resume of the cell's folder."""
        run = self.run_dir(cell, root)
        tail = ["--progress-file", str(self.progress_path(cell, root))]
        if self.started(cell):
            return [sys.executable, "-m", "mpmlctl", "train", "--resume", str(run), "--steps", str(self.steps), *tail]
        return [
            sys.executable,
            "-m",
            "mpmlctl",
            "train",
            "--profile",
            str(self.profile_path(cell, root)),
            "--seed",
            str(cell.seed),
            "--steps",
            str(self.steps),
            "--run-dir",
            str(run),
            *tail,
        ]

    def batch_command(self, cells: Sequence[Cell]) -> list[str]:
        """One ``mpmlctl train`` process for several cells, trained in lock step (``train --cells``).

        The list of cells is written next to their run folders; a started cell is resumed.
        """
        if len(cells) == 1:
            return self.command(cells[0])
        listing = [
            {
                "profile": str(self.profile_path(c)),
                "seed": c.seed,
                "steps": self.steps,
                "run_dir": str(self.run_dir(c)),
                "progress": str(self.progress_path(c)),
            }
            for c in cells
        ]
        path = self.folder / "batches" / f"{cells[0].name.replace('/', '-')}.json"
        path.parent.mkdir(exist_ok=True)
        write_text(path, json.dumps(listing, indent=2))
        return [sys.executable, "-m", "mpmlctl", "train", "--cells", str(path)]

    def settle(self, cell: Cell, code: int | None, error: str, attempt: int, retries: int) -> str:
        """Record how attempt ``attempt`` (from 1) of a cell ended and return the new state: done, retrying
        (killed or crashed, ``code`` None for a lost worker, with retries left) or failed (exit code 2 is
        a usage error: never retried)."""
        if self.done(cell):  # its final checkpoint is written last: done, whatever its batch's exit code
            state = "done"
        elif code != 2 and attempt <= retries:
            state = "retrying"
        else:
            state = "failed"
        self.record(cell, state, "" if state == "done" else error)
        return state

    def record(self, cell: Cell, state: str, error: str = "") -> None:
        entry = self.status.setdefault(cell.name, {"attempts": 0})
        entry["state"] = state
        if state in ("done", "failed", "retrying"):
            entry["attempts"] = int(entry.get("attempts", 0)) + (0 if state == "done" else 1)
        entry["error"] = error
        write_text(self.folder / "status.json", json.dumps(self.status, indent=2))


def same_sweep_keys(manifest: dict[str, Any]) -> dict[str, Any]:
    """What must match for a sweep to continue in a folder: everything but the cells and the steps (a larger
    --steps extends every cell; ``Sweep.prepare`` refuses a smaller one), with the base profile
    read again by today's plugins, so that a key added since (at its default, which changes nothing) does
    not orphan a sweep that was started before it existed."""
    keys = {k: v for k, v in manifest.items() if k not in ("cells", "steps")}
    with contextlib.suppress(ConfigError, KeyError, TypeError):  # unreadable: it differs from any profile
        keys["base"] = profile_from_dict(keys["base"], "base", "sweep.json").resolved()
    return keys


class _CellStatus(BaseModel):
    attempts: int = 0
    state: str
    error: str = ""


_STATUS = TypeAdapter(dict[str, _CellStatus])


def load_status(folder: Path) -> dict[str, dict[str, Any]]:
    """Per cell: its state, attempts and last error. Only a record: which cells are done is read from their
    checkpoints, so a damaged file can be deleted and loses no result."""
    path = folder / "status.json"
    if not path.is_file():
        return {}
    fix = "delete it (the cells' checkpoints say which are done)"
    status = read_json(path, _STATUS, "unreadable sweep status", fix)
    return {name: entry.model_dump() for name, entry in status.items()}


T = TypeVar("T")


def read_json(path: Path, schema: TypeAdapter[T], what: str, fix: str) -> T:
    """The file parsed and validated, or a one-line error: the file, what it is not and why, and the fix."""
    try:
        return schema.validate_json(path.read_bytes())
    except (OSError, ValidationError) as exc:
        why = str(exc) if isinstance(exc, OSError) else first_error(exc)
        raise RunError(f"{path}: {what} ({why}); {fix}") from None


def first_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(map(str, first["loc"]))
    return f"{where}: {first['msg']}" if where else first["msg"]


class _ManifestCell(BaseModel):
    profile: str
    seed: int
    overrides: list[str]


class _Manifest(BaseModel):
    """The keys of sweep.json that are read back (``Sweep.manifest`` writes more)."""

    base: dict[str, Any]
    steps: int
    cells: list[_ManifestCell]


_OBJECT = TypeAdapter(dict[str, Any])


def load_sweep(folder: Path) -> dict[str, Any]:
    path = folder / "sweep.json"
    if not path.is_file():
        raise RunError(f"'{folder}' is not a sweep folder (no sweep.json); give a folder made by 'mpmlctl sweep'")
    what, fix = "unreadable sweep manifest", "put the original back, or choose another --out"
    data = read_json(path, _OBJECT, what, fix)
    if data.get("format") != FORMAT:  # before the keys: another version's keys may differ
        raise RunError(
            f"{folder} holds a sweep of another mpmlctl version (format {data.get('format')},"
            f" this one writes {FORMAT}); use that version, or choose another --out"
        )
    try:
        _Manifest.model_validate(data)
    except ValidationError as exc:
        raise RunError(f"{path}: {what} ({first_error(exc)}); {fix}") from None
    return data


@dataclass
class Counts:
    done: int = 0
    running: int = 0
    failed: int = 0
    steps: int = 0


Monitor = Callable[[Counts], None]
DISPLAY_PERIOD_S = 0.5
"""How often a sweep's monitor is shown the counts, s: counting Fig. 4's 180 cells took 11.6 ms (65 us
per cell, loaded machine), too much for every 50 ms poll of the processes."""


class Display:
    """Calls ``monitor`` with the sweep's counts at most every ``period_s`` seconds."""

    def __init__(self, sweep: Sweep, monitor: Monitor | None, period_s: float = DISPLAY_PERIOD_S) -> None:
        self.sweep, self.monitor, self.period_s = sweep, monitor, period_s
        self.shown = -float("inf")

    def __call__(self, running: Collection[Cell], failed: set[str]) -> None:
        """``running``: the cells of the running processes or tasks (a finished one among them is not counted)."""
        now = time.monotonic()
        if self.monitor is None or now - self.shown < self.period_s:
            return
        self.shown = now
        self.monitor(counts(self.sweep, running, failed))


def last_error(path: Path, start: int = 0) -> str:
    """The last ``error:`` line of a training log from byte ``start`` on (else its last line), at most 300
    characters. A cell's processes append to one log: ``start`` keeps an earlier process's words out."""
    try:
        with path.open("rb") as log:
            log.seek(start)
            text = log.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    lines = [line for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or [""])[-1][:300]


def exit_error(code: int, output: str) -> str:
    """How a training process ended, for ``status.json``: its exit code, the signal that killed it, and
    its last words (``last_error``)."""
    ended = f"exit code {code}"
    if code < 0:
        with contextlib.suppress(ValueError):
            ended += f" ({signal.Signals(-code).name})"
    return f"{ended}: {output or 'no output'}"


def default_batch(cells: int, jobs: int) -> int:
    """Cells per process: the pending cells spread evenly over the jobs, at most ``MAX_BATCH`` each."""
    return max(1, min(MAX_BATCH, -(-cells // max(jobs, 1))))


SPLIT_MIN_STEPS = 10_000
"""A lock-step process is stopped and its cells spread over idle processes only if they have this many
learning steps left each: a process takes a few seconds to start."""


@dataclass
class _Job:
    cells: list[Cell]
    proc: subprocess.Popen[bytes]
    log: Path
    log_start: int = 0
    """The log's size when the process started: what it wrote comes after."""
    splitting: bool = False
    """Stopped by the pool to spread its cells over idle processes: its exit is not an attempt."""


def run_local(
    sweep: Sweep, jobs: int, retries: int, monitor: Monitor | None = None, batch: int | None = None
) -> Counts:
    """Run the pending cells as ``mpmlctl train`` processes of ``batch`` cells each (trained in lock step),
    ``jobs`` processes at a time; retry the cells of a killed process.

    Without ``batch``, each process takes its share of the pending cells over the free processes. When no
    cell is left to start and a process is free, the lock-step process with the most work left is
    stopped (it saves its runs) and its cells continue spread over the free processes; resume is exact,
    so no result changes.
    """
    pending = [c for c in sweep.cells if not sweep.done(c)]
    running: list[_Job] = []
    failed: set[str] = set()
    attempts = {c.name: 0 for c in pending}
    display = Display(sweep, monitor)
    freed = False
    try:
        while pending or running:
            while pending and len(running) < jobs:
                size = batch or default_batch(len(pending), jobs - len(running))
                cells, pending = pending[:size], pending[size:]
                running.append(_launch(sweep, cells))
            if freed and batch is None and len(running) < jobs:
                _split_one(sweep, running)
            freed = False
            for job in list(running):
                code = job.proc.poll()
                if code is None:
                    continue
                running.remove(job)
                freed = True
                for cell in job.cells:
                    if job.splitting and not sweep.done(cell):
                        pending.append(cell)
                        continue
                    attempts[cell.name] += 1
                    error = exit_error(code, last_error(job.log, job.log_start))
                    state = sweep.settle(cell, code, error, attempts[cell.name], retries)
                    if state == "retrying":
                        pending.append(cell)
                    elif state == "failed":
                        failed.add(cell.name)
            display([cell for job in running for cell in job.cells], failed)
            time.sleep(0.05)
    finally:
        for job in running:
            job.proc.terminate()
        for job in running:
            job.proc.wait()
    return counts(sweep, (), failed)


def _launch(sweep: Sweep, cells: list[Cell]) -> _Job:
    for cell in cells:
        sweep.run_dir(cell).parent.mkdir(parents=True, exist_ok=True)
    log = sweep.run_dir(cells[0]).parent / f".s{cells[0].seed}.log"
    with log.open("ab") as handle:
        start = handle.seek(0, os.SEEK_END)
        proc = subprocess.Popen(sweep.batch_command(cells), stdout=subprocess.DEVNULL, stderr=handle)
    for cell in cells:
        sweep.record(cell, "running")
    return _Job(cells, proc, log, start)


def _split_one(sweep: Sweep, running: list[_Job]) -> None:
    """Stop the lock-step process with the most steps left, if it has two cells or more with at least
    ``SPLIT_MIN_STEPS`` left each (one at a time: the stopped process's cells fill the free processes)."""
    if any(job.splitting for job in running):
        return
    best, most = None, 0
    for job in running:
        left = [sweep.steps - read_progress(sweep.progress_path(c)) for c in job.cells if not sweep.done(c)]
        if len(left) >= 2 and min(left) >= SPLIT_MIN_STEPS and sum(left) > most:
            best, most = job, sum(left)
    if best is not None:
        best.splitting = True
        best.proc.terminate()


def counts(sweep: Sweep, running: Collection[Cell], failed: set[str]) -> Counts:
    finished = {c: sweep.done(c) for c in sweep.cells}
    steps = sum(sweep.steps if done else read_progress(sweep.progress_path(c)) for c, done in finished.items())
    busy = sum(1 for c in running if not finished[c])
    return Counts(done=sum(finished.values()), running=busy, failed=len(failed), steps=steps)
