"""The Ray executor of a sweep: each cell is a Ray task that runs ``mpmlctl train`` on a worker.

A task receives the cell's profile and, when resuming, its run folder as file contents, and trains in
a temporary folder on the worker. It is a generator task: while training runs it streams back every
checkpoint as soon as it is written, and the driver mirrors them into the sweep folder, so a cell that
is interrupted resumes from its last checkpoint, on a retry and on a re-run of the sweep alike, and no
node needs to share a filesystem with the driver. Nothing pickled crosses the wire but file contents,
strings and numbers. The driver retries a cell whose training was killed or whose worker died up to
``retries`` times, as the local executor does.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypedDict

from mpmlctl.atomic import fsync_dir, visible_files, write_bytes
from mpmlctl.errors import ConfigError
from mpmlctl.runs import read_progress, write_progress
from mpmlctl.sweep import Cell, Counts, Display, Monitor, Sweep, counts, exit_error, last_error

Files = dict[str, bytes]
POLL_S = 0.2
"""How often a worker looks for new checkpoints, s."""


class Update(TypedDict):
    """What a worker streams back: the changed parts of the run folder and what it holds now."""

    units: dict[str, Files]
    """Changed units (a checkpoint folder, ``final``, or one file) -> their files, paths relative to the run."""
    present: list[str]
    """Every unit the run folder holds now; the driver deletes the others."""
    steps: int
    exit: int | None
    """The exit code of ``mpmlctl train`` in the last update, else None."""
    error: str


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'mpmlctl[ray]' (or pip install ray)") from None
    return ray


def folder_files(root: Path, folder: Path) -> Files:
    """What a worker gets of the driver's copy of a run: not the staged writes a killed driver left."""
    return {str(p.relative_to(root)): p.read_bytes() for p in visible_files(folder)}


def _unit(rel: Path) -> str:
    """The part of a run folder that must arrive whole: a checkpoint folder, ``final``, or a single file."""
    if rel.parts[0] == "checkpoints" and len(rel.parts) > 2:
        return "/".join(rel.parts[:2])
    if rel.parts[0] == "final" and len(rel.parts) > 1:
        return "final"
    return rel.as_posix()


def units(run: Path) -> dict[str, dict[str, tuple[int, int]]]:
    """unit -> {file: (mtime ns, size)}, leaving out what is being written, while training writes on."""
    found: dict[str, dict[str, tuple[int, int]]] = {}
    for path in visible_files(run):
        try:
            stat = path.stat()
        except OSError:  # pruned while we looked
            continue
        rel = path.relative_to(run)
        found.setdefault(_unit(rel), {})[rel.as_posix()] = (stat.st_mtime_ns, stat.st_size)
    return found


def changes(run: Path, sent: dict[str, dict[str, tuple[int, int]]]) -> tuple[dict[str, Files], list[str]]:
    """The units that differ from ``sent`` (read whole; ``sent`` updated), and every unit present."""
    now = units(run)
    changed: dict[str, Files] = {}
    for unit, signature in now.items():
        if sent.get(unit) == signature:
            continue
        try:
            changed[unit] = {rel: (run / rel).read_bytes() for rel in signature}
        except OSError:  # pruned while we read: it is gone from the next look too
            continue
        sent[unit] = signature
    return changed, sorted(now)


def train_cell(command_tail: list[str], files: Files, run_rel: str, progress_rel: str) -> Iterator[Update]:
    """Run on a Ray worker: restore ``files``, run ``mpmlctl train``, stream the run folder's changes."""
    with tempfile.TemporaryDirectory(prefix="mpmlctl-cell-") as tmp:
        root = Path(tmp)
        for rel, data in files.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        run = root / run_rel
        sent = units(run)
        steps = read_progress(root / progress_rel)
        command = [sys.executable, "-m", "mpmlctl", "train", *[a.replace("{root}", tmp) for a in command_tail]]
        log = root / "train.log"
        with log.open("wb") as handle:
            proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=handle)
        try:
            while proc.poll() is None:
                time.sleep(POLL_S)
                changed, present = changes(run, sent)
                now = read_progress(root / progress_rel)
                if changed or now != steps:
                    steps = now
                    yield Update(units=changed, present=present, steps=steps, exit=None, error="")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        changed, present = changes(run, sent)
        steps = read_progress(root / progress_rel)
        yield Update(units=changed, present=present, steps=steps, exit=proc.returncode, error=last_error(log))


def mirror(run: Path, update: Update) -> None:
    """Apply a worker's update to the driver's copy of the run folder; a folder unit appears whole or not at all."""
    for unit, files in update["units"].items():
        target = run / unit
        target.parent.mkdir(parents=True, exist_ok=True)
        if list(files) == [unit]:
            write_bytes(target, files[unit])
            continue
        staging = target.parent / f".{target.name}.staging"
        shutil.rmtree(staging, ignore_errors=True)
        for rel, data in files.items():
            path = staging / Path(rel).relative_to(unit)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_bytes(path, data)
        if target.exists():
            shutil.rmtree(target)
        os.rename(staging, target)
        fsync_dir(target.parent)
    if not update["present"]:  # the worker's run folder is gone (a fresh run that failed before any checkpoint)
        shutil.rmtree(run, ignore_errors=True)
        return
    for unit in set(units(run)) - set(update["present"]):
        path = run / unit
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def run_ray(sweep: Sweep, address: str | None, jobs: int, retries: int, monitor: Monitor | None = None) -> Counts:
    ray = import_ray()
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address:
        ray.init(address=address, **quiet)
    else:
        ray.init(num_cpus=jobs, include_dashboard=False, **quiet)
    remote = ray.remote(num_cpus=1, max_retries=0)(train_cell)  # the driver retries, from the latest checkpoint
    placeholder = Path("{root}")
    active: dict[Any, Cell] = {}
    attempts: dict[str, int] = {}
    failed: set[str] = set()
    display = Display(sweep, monitor)

    def submit(cell: Cell) -> None:
        profile = sweep.profile_path(cell)
        files = {str(profile.relative_to(sweep.folder)): profile.read_bytes()}
        if sweep.started(cell):
            files.update(folder_files(sweep.folder, sweep.run_dir(cell)))
        run_rel = str(sweep.run_dir(cell).relative_to(sweep.folder))
        progress_rel = str(sweep.progress_path(cell).relative_to(sweep.folder))
        tail = sweep.command(cell, placeholder)[4:]
        active[remote.remote(tail, files, run_rel, progress_rel)] = cell
        sweep.record(cell, "running")

    try:
        for cell in (c for c in sweep.cells if not sweep.done(c)):
            submit(cell)
        while active:
            ready, _ = ray.wait(list(active), num_returns=1, timeout=0.5)
            for stream in ready:
                cell = active[stream]
                try:
                    update: Update = ray.get(next(stream))
                except StopIteration:
                    code, error = None, "the task ended without an exit code"
                except Exception as exc:  # the worker died, or Ray lost the task
                    code, error = None, (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:300]
                else:
                    mirror(sweep.run_dir(cell), update)
                    sweep.progress_path(cell).parent.mkdir(parents=True, exist_ok=True)
                    write_progress(sweep.progress_path(cell), update["steps"], sweep.steps)
                    if update["exit"] is None:
                        continue
                    code, error = update["exit"], exit_error(update["exit"], update["error"])
                del active[stream]
                attempts[cell.name] = attempts.get(cell.name, 0) + 1
                state = sweep.settle(cell, code, error, attempts[cell.name], retries)
                if state == "retrying":
                    submit(cell)
                elif state == "failed":
                    failed.add(cell.name)
            display(list(active.values()), failed)
    finally:
        ray.shutdown()
    return counts(sweep, (), failed)
