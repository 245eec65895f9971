"""Sweeps: a grid of training runs (learner x sigma x seed, plus any profile key), run by a local
process pool or on a Ray cluster, resumable, with bounded retries of killed cells.

Each cell is an ordinary training run folder, made by ``mpmlctl train`` in its own process:

    <sweep>/sweep.json                 the manifest: base profile, grid, steps, cells
    <sweep>/status.json                per cell: done / failed, attempts, last error
    <sweep>/profiles/<profile>.toml    the resolved profile of each grid point (seeds share it)
    <sweep>/runs/<profile>/s<seed>/    the cell's run folder
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mpmlctl.atomic import write_text
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.profiles import Profile, apply_overrides, profile_from_dict
from mpmlctl.registry import load_plugin
from mpmlctl.runs import read_progress

FORMAT = 1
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


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``--grid learner.gamma=0.97,0.99`` -> {"learner.gamma": ["0.97", "0.99"]}."""
    grid: dict[str, list[str]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or "." not in key or not values:
            raise ConfigError(
                f"--grid '{item}': expected section.key=v1,v2, for example --grid learner.gamma=0.97,0.99"
            )
        grid[key.strip()] = [v.strip() for v in values.split(",") if v.strip()]
    return grid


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
        cells.extend(Cell(name, seed, overrides) for seed in range(seeds))
    return cells


def cell_profile(base: Profile, cell: Cell) -> Profile:
    """The base profile with the cell's grid values; a learner that needs no controller runs without one."""
    raw, keys = apply_overrides(base.resolved(), cell.overrides)
    learner = raw.get("learner", {})
    if "learner.plugin" in keys and learner.get("plugin") != base.resolved().get("learner", {}).get("plugin"):
        defaults = load_plugin("learners", learner["plugin"])
        kept = {k: v for k, v in learner.items() if k == "plugin" or k in defaults.Config.model_fields}
        raw["learner"] = kept
        if not getattr(defaults, "needs_controller", True):
            raw.pop("controller", None)
    return profile_from_dict(raw, cell.profile, f"sweep cell {cell.name}", keys)


@dataclass
class Sweep:
    folder: Path
    base: Profile
    axes: dict[str, list[str]]
    seeds: int
    steps: int
    cells: list[Cell] = field(default_factory=list)
    status: dict[str, dict[str, Any]] = field(default_factory=dict)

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
            "cells": [asdict(c) for c in self.cells],
        }

    def prepare(self) -> None:
        """Write the manifest and the cells' profiles, or check that an existing sweep has the same grid."""
        self.cells = make_cells(self.base.name, self.axes, self.seeds)
        wanted = self.manifest()
        if self.manifest_path.is_file():
            found = json.loads(self.manifest_path.read_text(encoding="utf-8"))
            if {k: v for k, v in found.items() if k != "cells"} != {k: v for k, v in wanted.items() if k != "cells"}:
                raise ConfigError(
                    f"{self.folder} holds a different sweep (profile, grid, seeds or steps differ);"
                    " choose another --out or repeat the original command"
                )
        (self.folder / "profiles").mkdir(parents=True, exist_ok=True)
        for cell in {c.profile: c for c in self.cells}.values():
            write_text(self.profile_path(cell), cell_profile(self.base, cell).to_toml())
        write_text(self.manifest_path, json.dumps(wanted, indent=2))
        self.status = load_status(self.folder)

    def done(self, cell: Cell) -> bool:
        return (self.run_dir(cell) / "final" / "meta.json").is_file()

    def started(self, cell: Cell) -> bool:
        return (self.run_dir(cell) / "run.json").is_file()

    def progress_path(self, cell: Cell, root: Path | None = None) -> Path:
        return self.run_dir(cell, root).parent / f".s{cell.seed}.progress"

    def command(self, cell: Cell, root: Path | None = None) -> list[str]:
        """The ``mpmlctl train`` command of a cell: a fresh run, or a resume of the cell's folder."""
        run = self.run_dir(cell, root)
        tail = ["--progress-file", str(self.progress_path(cell, root))]
        if self.started(cell):
            return [sys.executable, "-m", "mpmlctl", "train", "--resume", str(run), *tail]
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

    def progress_steps(self, cell: Cell) -> int:
        if self.done(cell):
            return self.steps
        return read_progress(self.progress_path(cell))

    def record(self, cell: Cell, state: str, error: str = "") -> None:
        entry = self.status.setdefault(cell.name, {"attempts": 0})
        entry["state"] = state
        if state in ("done", "failed", "retrying"):
            entry["attempts"] = int(entry.get("attempts", 0)) + (0 if state == "done" else 1)
        entry["error"] = error
        write_text(self.folder / "status.json", json.dumps(self.status, indent=2))


def load_status(folder: Path) -> dict[str, dict[str, Any]]:
    path = folder / "status.json"
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{path}: unreadable sweep status ({exc})") from exc
    return data if isinstance(data, dict) else {}


def load_sweep(folder: Path) -> dict[str, Any]:
    path = folder / "sweep.json"
    if not path.is_file():
        raise RunError(f"'{folder}' is not a sweep folder (no sweep.json); give a folder made by 'mpmlctl sweep'")
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data


@dataclass
class Counts:
    done: int = 0
    running: int = 0
    failed: int = 0
    steps: int = 0


Monitor = Callable[[Counts], None]


def _last_error(path: Path) -> str:
    try:
        lines = [line for line in path.read_text(encoding="utf-8", errors="replace").splitlines() if line.strip()]
    except OSError:
        return ""
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or [""])[-1][:300]


def run_local(sweep: Sweep, jobs: int, retries: int, monitor: Monitor | None = None) -> Counts:
    """Run the pending cells as ``mpmlctl train`` processes, ``jobs`` at a time; retry killed ones."""
    pending = [c for c in sweep.cells if not sweep.done(c)]
    running: dict[str, tuple[Cell, subprocess.Popen[bytes], Path]] = {}
    failed: set[str] = set()
    attempts = {c.name: 0 for c in pending}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                cell = pending.pop(0)
                sweep.run_dir(cell).parent.mkdir(parents=True, exist_ok=True)
                log = sweep.run_dir(cell).parent / f".s{cell.seed}.log"
                with log.open("ab") as handle:
                    proc = subprocess.Popen(sweep.command(cell), stdout=subprocess.DEVNULL, stderr=handle)
                running[cell.name] = (cell, proc, log)
                sweep.record(cell, "running")
            for name, (cell, proc, log) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                del running[name]
                attempts[name] += 1
                if code == 0 and sweep.done(cell):
                    sweep.record(cell, "done")
                elif code != 2 and attempts[name] <= retries:
                    sweep.record(cell, "retrying", f"exit code {code}: {_last_error(log)}")
                    pending.append(cell)
                else:
                    sweep.record(cell, "failed", f"exit code {code}: {_last_error(log)}")
                    failed.add(name)
            if monitor is not None:
                monitor(counts(sweep, len(running), failed))
            time.sleep(0.05)
    finally:
        for _, proc, _ in running.values():
            proc.terminate()
        for _, proc, _ in running.values():
            proc.wait()
    return counts(sweep, 0, failed)


def counts(sweep: Sweep, running: int, failed: set[str]) -> Counts:
    done = sum(sweep.done(c) for c in sweep.cells)
    steps = sum(sweep.progress_steps(c) for c in sweep.cells)
    return Counts(done=done, running=running, failed=len(failed), steps=steps)
