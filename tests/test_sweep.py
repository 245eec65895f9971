"""Sweeps: a small grid on the local pool and on Ray with identical per-cell results, resume, killed cells."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from mpmlctl import sweep as sweep_module
from mpmlctl.cli import app
from mpmlctl.profiles import load_profile
from mpmlctl.registry import load_plugin
from mpmlctl.runs import load_checkpoint, read_progress
from mpmlctl.sweep import SIGMA_KEY, Cell, Counts, Display, Sweep
from mpmlctl.sweep_ray import Update, changes, mirror, units

BASE = """description = "fast sweep base for tests"
[plant]
plugin = "ideal"
friction = "coulomb"
[learner]
plugin = "mpml"
[controller]
plugin = "pd"
[task]
episode_duration = 0.6
[training]
test_every_episodes = 2
checkpoint_every_episodes = 1
"""
GRID = ["--learners", "cal,dpg", "--sigma", "0.005,0.1", "--seeds", "2", "--steps", "120"]


@pytest.fixture
def base(write_profile: Callable[[str, str], Path]) -> Path:
    return write_profile("base", BASE.replace('plugin = "pd"', 'plugin = "nmpc"'))


def cell_results(folder: Path) -> dict[str, tuple[str, dict[str, np.ndarray]]]:
    out = {}
    for final in sorted(folder.glob("runs/*/*/final")):
        ckpt = load_checkpoint(final)
        out[str(final.parent.relative_to(folder))] = ((final / "metrics.csv").read_text(), ckpt.arrays)
    return out


def same(a: dict[str, tuple[str, dict[str, np.ndarray]]], b: dict[str, tuple[str, dict[str, np.ndarray]]]) -> bool:
    return a.keys() == b.keys() and all(
        a[k][0] == b[k][0]
        and a[k][1].keys() == b[k][1].keys()
        and all(np.array_equal(a[k][1][n], b[k][1][n]) for n in a[k][1])
        for k in a
    )


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("local")
    profile = folder / "base.toml"
    profile.write_text(BASE.replace('plugin = "pd"', 'plugin = "nmpc"'))
    result = CliRunner().invoke(app, ["sweep", "-p", str(profile), *GRID, "--jobs", "2", "--out", str(folder / "sw")])
    assert result.exit_code == 0, result.output
    (folder / "output.txt").write_text(result.output)
    return folder / "sw"


def test_local_grid_makes_one_run_folder_per_cell(local_sweep: Path) -> None:
    manifest = json.loads((local_sweep / "sweep.json").read_text())
    assert len(manifest["cells"]) == 2 * 2 * 2
    results = cell_results(local_sweep)
    assert len(results) == 8
    assert {Path(k).parts[1] for k in results} == {
        "base-cal-sigma0.005",
        "base-cal-sigma0.1",
        "base-dpg-sigma0.005",
        "base-dpg-sigma0.1",
    }
    dpg_profile = (local_sweep / "profiles" / "base-dpg-sigma0.1.toml").read_text()
    assert "[controller]" not in dpg_profile and "ou_sigma = 0.1" in dpg_profile
    assert "failure_reward = -100.0" in dpg_profile  # dpg's own default, not the base mpml's "signal"


def test_a_log_file_sees_a_progress_line_for_each_finished_cell(local_sweep: Path) -> None:
    output = (local_sweep.parent / "output.txt").read_text().splitlines()
    lines = [line for line in output if line.startswith("sweep: step")]  # not a terminal: plain lines
    done = [int(line.split("cells ")[1].split("/")[0]) for line in lines]
    assert done[0] == 0 and done == sorted(done) and len(lines) >= 3  # a line whenever a cell finished
    assert lines[-1].startswith(f"sweep: step {8 * 120:,}/{8 * 120:,} (100.0 %), cells 8/8 done, 0 running, 0 failed")


@pytest.mark.parametrize(("first", "second"), list(itertools.permutations(("cal", "mpml", "dpg"), 2)))
def test_a_swapped_in_learner_has_its_defaults_and_the_command_lines_keys(
    first: str, second: str, tmp_path: Path, write_profile: Callable[[str, str], Path]
) -> None:
    file_keys = {"failure_reward": -7.0, "alpha": 0.02}  # the base profile's own: they belong to its learner
    text = BASE.replace('plugin = "pd"', 'plugin = "nmpc"').replace(
        'plugin = "mpml"', f'plugin = "{first}"\nfailure_reward = -7.0\nalpha = 0.02'
    )
    base = load_profile(str(write_profile("base", text)), ["learner.gamma=0.9"])
    axes = {"learner.plugin": [first, second], SIGMA_KEY: ["0.1"]}
    Sweep(tmp_path / "sw", base, axes, seeds=1, steps=20, overrides=("learner.gamma=0.9",)).prepare()
    given = {"gamma": 0.9, "ou_sigma": 0.1}
    for learner, settings in ((first, file_keys | given), (second, given)):
        cell = tomllib.loads((tmp_path / "sw" / "profiles" / f"base-{learner}-sigma0.1.toml").read_text())
        defaults = load_plugin("learners", learner).Config().model_dump(mode="json", exclude_none=True)
        assert cell["learner"] == {"plugin": learner, **defaults, **settings}
        swapped = f"learner '{learner}' (its own defaults) in place of '{first}' in: fast sweep base for tests"
        assert cell["description"] == (swapped if learner == second else "fast sweep base for tests")


def test_a_learner_added_to_a_profile_without_one_says_so(
    tmp_path: Path, write_profile: Callable[[str, str], Path]
) -> None:
    text = BASE.replace('plugin = "pd"', 'plugin = "nmpc"').replace('[learner]\nplugin = "mpml"\n', "")
    base = load_profile(str(write_profile("base", text)))
    assert base.learner is None
    Sweep(tmp_path / "sw", base, {"learner.plugin": ["cal"]}, seeds=1, steps=20).prepare()
    cell = tomllib.loads((tmp_path / "sw" / "profiles" / "base-cal.toml").read_text())
    assert cell["description"] == "learner 'cal' (its own defaults) added to: fast sweep base for tests"


def test_summary_table_and_figure(local_sweep: Path, runner: CliRunner) -> None:
    result = runner.invoke(app, ["sweep", "--summary", str(local_sweep), "--json"])
    assert result.exit_code == 0, result.output
    rows = {r["profile"]: r for r in json.loads(result.stdout)}
    assert all(r["seeds_done"] == 2 and r["seeds_failed"] == 0 for r in rows.values())
    assert (local_sweep / "safety.png").stat().st_size > 10_000


def test_a_summary_of_a_sweep_with_no_cell_done_shows_no_numbers(
    local_sweep: Path, tmp_path: Path, runner: CliRunner
) -> None:
    running = tmp_path / "running"
    shutil.copytree(local_sweep, running)
    for final in running.glob("runs/*/*/final"):
        shutil.rmtree(final)  # as while every cell still trains
    result = runner.invoke(app, ["sweep", "--summary", str(running)])
    assert result.exit_code == 0, result.output
    rows = [line for line in result.stdout.splitlines() if "sigma" in line and "│" in line and "grid point" not in line]
    assert rows and all("nan" not in row and row.rstrip("│ ").endswith("-") for row in rows), result.stdout


def test_a_summary_refuses_a_damaged_table_and_names_its_repair(
    local_sweep: Path, tmp_path: Path, runner: CliRunner
) -> None:
    damaged = tmp_path / "sw"
    shutil.copytree(local_sweep, damaged)
    table = sorted(damaged.glob("runs/*/s0/final/episodes.csv"))[0]
    table.write_text(table.read_text()[:60])
    result = runner.invoke(app, ["sweep", "--summary", str(damaged)])
    assert result.exit_code == 2, result.output
    assert "episodes.csv is corrupted or truncated" in result.stderr
    assert f"'mpmlctl train --resume {table.parent.parent}' writes it again" in result.stderr


def test_one_summary_over_several_sweep_folders(local_sweep: Path, tmp_path: Path, runner: CliRunner) -> None:
    """Fig. 4's cells run as several sweeps (one per stage or learner) and are shown as one grid."""
    other = tmp_path / "other"
    shutil.copytree(local_sweep, other)
    png = tmp_path / "fig4.png"
    both = ["--summary", str(local_sweep), "--summary", str(other), "--figure", str(png)]
    result = runner.invoke(app, ["sweep", *both, "--json"])
    assert result.exit_code == 0, result.output
    alone = json.loads(runner.invoke(app, ["sweep", "--summary", str(local_sweep), "--json"]).stdout)
    assert json.loads(result.stdout) == alone + alone
    again = ["--summary", str(local_sweep), "--summary", str(local_sweep / "."), "--figure", str(png)]
    assert json.loads(runner.invoke(app, ["sweep", *again, "--json"]).stdout) == alone  # one folder, named twice
    assert png.stat().st_size > 10_000
    stray = runner.invoke(app, ["sweep", "--figure", str(png)])
    assert stray.exit_code == 2 and "--figure goes with --summary" in stray.stderr


def test_a_saved_summary_makes_the_same_table_and_figure(local_sweep: Path, tmp_path: Path, runner: CliRunner) -> None:
    """Fig. 4's parts are summarized into files that outlive their run folders and are drawn from them."""
    saved = tmp_path / "part.json"
    from_folder = runner.invoke(
        app, ["sweep", "--summary", str(local_sweep), "--json", "--figure", str(tmp_path / "a.png")]
    )
    saved.write_text(from_folder.stdout)
    from_file = runner.invoke(app, ["sweep", "--summary", str(saved), "--json", "--figure", str(tmp_path / "b.png")])
    assert from_file.exit_code == 0, from_file.output
    assert json.loads(from_file.stdout) == json.loads(from_folder.stdout)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    mixed = runner.invoke(app, ["sweep", "--summary", str(saved), "--summary", str(local_sweep)])
    assert mixed.exit_code == 0, mixed.output
    assert (tmp_path / "safety.png").is_file()  # beside the first saved summary
    assert f"mpmlctl eval {local_sweep / 'runs'}" in " ".join(mixed.stdout.split())
    table = runner.invoke(app, ["sweep", "--summary", str(saved)])
    assert table.exit_code == 0 and "Table I" not in table.stdout  # no runs left to evaluate
    parts = tmp_path / "parts"  # a folder of saved summaries stands for all of them
    parts.mkdir()
    rows = json.loads(from_folder.stdout)
    for i, row in enumerate(rows):
        (parts / f"part{i}.json").write_text(json.dumps([row]))
    joined = runner.invoke(app, ["sweep", "--summary", str(parts), "--json", "--figure", str(tmp_path / "c.png")])
    assert joined.exit_code == 0, joined.output
    assert json.loads(joined.stdout) == rows
    assert (tmp_path / "c.png").read_bytes() == (tmp_path / "a.png").read_bytes()


def test_a_damaged_saved_summary_is_refused_and_names_its_repair(
    local_sweep: Path, tmp_path: Path, runner: CliRunner
) -> None:
    text = runner.invoke(app, ["sweep", "--summary", str(local_sweep), "--json"]).stdout
    edited_mean = json.loads(text)
    edited_mean[0]["falls"] = edited_mean[0]["falls"] + 1
    lost_run = json.loads(text)
    lost_run[1]["per_run"]["violations"].pop()
    negative = json.loads(text)
    negative[2]["per_run"]["steps"][0] = -5
    damaged = {
        "truncated": (text[: len(text) // 2], "not a saved sweep summary"),
        "edited": (json.dumps(edited_mean), "its mean falls ("),
        "lost": (json.dumps(lost_run), "has 1 runs of violations for its 2 seeds done"),
        "negative": (json.dumps(negative), "greater than or equal to 0"),
        "manifest": ((local_sweep / "sweep.json").read_text(), "not a saved sweep summary"),
    }
    for name, (content, why) in damaged.items():
        path = tmp_path / f"{name}.json"
        path.write_text(content)
        result = runner.invoke(app, ["sweep", "--summary", str(path)])
        assert result.exit_code == 2, (name, result.output)
        message = " ".join(result.stderr.split())
        assert why in message and "mpmlctl sweep --summary DIR --json > FILE" in message, (name, message)
        assert not (tmp_path / "safety.png").exists()  # nothing drawn from a damaged file


def test_ray_gives_identical_cells(local_sweep: Path, tmp_path: Path, base: Path) -> None:
    pytest.importorskip("ray")
    result = CliRunner().invoke(
        app, ["sweep", "-p", str(base), *GRID, "--executor", "ray", "--jobs", "2", "--out", str(tmp_path / "ray")]
    )
    assert result.exit_code == 0, result.output
    assert same(cell_results(local_sweep), cell_results(tmp_path / "ray"))


def test_cells_packed_into_lock_step_batches_equal_cells_run_one_per_process(
    local_sweep: Path, tmp_path: Path, base: Path
) -> None:
    for batch in ("1", "3"):
        out = tmp_path / f"batch{batch}"
        result = CliRunner().invoke(app, ["sweep", "-p", str(base), *GRID, "--batch", batch, "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert same(cell_results(local_sweep), cell_results(out))
        assert (batch == "1") != any((out / "batches").glob("*.json"))
    refused = CliRunner().invoke(app, ["sweep", "-p", str(base), *GRID, "--batch", "2", "--executor", "ray"])
    assert refused.exit_code == 2 and "--batch" in refused.stderr


def test_a_lock_step_process_is_split_over_idle_processes_and_its_cells_end_the_same(
    tmp_path: Path, base: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 4 CAL cells (NMPC underneath) and 4 DPG cells (none) on 2 processes: the DPG process ends first,
    # and the CAL process is then stopped and its cells continue over both.
    launched: list[list[str]] = []
    launch = sweep_module._launch

    def recording(sweep: Sweep, cells: list[Cell]) -> object:
        launched.append([c.name for c in cells])
        return launch(sweep, cells)

    monkeypatch.setattr(sweep_module, "_launch", recording)
    monkeypatch.setattr(sweep_module, "SPLIT_MIN_STEPS", 1)
    grid = ["--learners", "cal,dpg", "--sigma", "0.005", "--seeds", "4", "--steps", "1000", "--jobs", "2"]
    result = CliRunner().invoke(app, ["sweep", "-p", str(base), *grid, "--out", str(tmp_path / "split")])
    assert result.exit_code == 0, result.output
    cal = [f"base-cal-sigma0.005/s{seed}" for seed in range(4)]
    assert launched[0] == cal and len(launched) > 2
    assert all(len(cells) < 4 and set(cells) <= set(cal) for cells in launched[2:])
    status = json.loads((tmp_path / "split" / "status.json").read_text())
    assert all(s["state"] == "done" and s["attempts"] == 0 for s in status.values())  # a split is no attempt

    monkeypatch.setattr(sweep_module, "_launch", launch)
    whole = CliRunner().invoke(app, ["sweep", "-p", str(base), *grid, "--batch", "4", "--out", str(tmp_path / "whole")])
    assert whole.exit_code == 0, whole.output
    assert same(cell_results(tmp_path / "split"), cell_results(tmp_path / "whole"))


class _FakeSweep:
    """What ``_split_one`` reads of a sweep: the steps per cell and each cell's progress file."""

    def __init__(self, folder: Path, steps: int) -> None:
        self.folder, self.steps = folder, steps

    def progress_path(self, cell: Cell) -> Path:
        return self.folder / f"{cell.name.replace('/', '-')}.progress"

    def done(self, cell: Cell) -> bool:
        return read_progress(self.progress_path(cell)) >= self.steps


class _FakeProcess:
    terminated = False

    def terminate(self) -> None:
        self.terminated = True


def test_the_process_split_is_the_one_with_the_most_steps_left_and_only_if_worth_a_restart(tmp_path: Path) -> None:
    sweep = _FakeSweep(tmp_path, 100_000)
    jobs = []
    for name, done_steps in {"three": [80_000] * 3, "two": [50_000] * 2, "one": [0], "short": [91_000] * 20}.items():
        cells = [Cell(name, seed, ()) for seed in range(len(done_steps))]
        for cell, steps in zip(cells, done_steps, strict=True):
            sweep.progress_path(cell).write_text(json.dumps({"steps": steps}))
        jobs.append(sweep_module._Job(cells, _FakeProcess(), tmp_path / f"{name}.log"))  # type: ignore[arg-type]
    three, two, one, short = jobs

    sweep_module._split_one(sweep, jobs)  # type: ignore[arg-type]
    # two's 2 x 50,000 left beat three's 3 x 20,000; one has a single cell; short has more in all, but
    # 9,000 < 10,000 each
    assert [job.splitting for job in jobs] == [False, True, False, False]
    assert two.proc.terminated and not any(job.proc.terminated for job in (three, one, short))  # type: ignore[attr-defined]

    sweep_module._split_one(sweep, jobs)  # type: ignore[arg-type]
    assert not three.proc.terminated  # type: ignore[attr-defined]  # one split at a time
    jobs.remove(two)
    sweep_module._split_one(sweep, jobs)  # type: ignore[arg-type]
    assert three.proc.terminated and not short.proc.terminated  # type: ignore[attr-defined]


class _LaunchSweep:
    """What ``_launch`` uses of a sweep: a cell's run folder, the command of its process, its status."""

    def __init__(self, folder: Path, command: list[str]) -> None:
        self.folder, self.command = folder, command

    def run_dir(self, cell: Cell) -> Path:
        return self.folder / "runs" / cell.name

    def batch_command(self, cells: list[Cell]) -> list[str]:
        return self.command

    def record(self, cell: Cell, state: str) -> None:
        pass


def test_a_process_is_reported_by_its_own_words_not_by_an_earlier_process_of_its_cell(tmp_path: Path) -> None:
    cell = Cell("point", 0, ())
    log = tmp_path / "runs" / "point" / ".s0.log"
    log.parent.mkdir(parents=True)
    log.write_text("error: non-finite action at step 7 (an earlier attempt)\n")

    def ended(code: str) -> str:
        job = sweep_module._launch(_LaunchSweep(tmp_path, [sys.executable, "-c", code]), [cell])  # type: ignore[arg-type]
        return sweep_module.exit_error(job.proc.wait(), sweep_module.last_error(job.log, job.log_start))

    assert ended("import os, signal; os.kill(os.getpid(), signal.SIGKILL)") == "exit code -9 (SIGKILL): no output"
    assert ended("import sys; sys.exit('error: the serial port went away')") == (
        "exit code 1: error: the serial port went away"
    )
    assert "an earlier attempt" in log.read_text()  # the log keeps every process's words


def test_rerun_skips_completed_cells(local_sweep: Path, runner: CliRunner) -> None:
    before = {p: p.stat().st_mtime_ns for p in local_sweep.glob("runs/*/*/final/meta.json")}
    profile = local_sweep.parent / "base.toml"
    result = runner.invoke(app, ["sweep", "-p", str(profile), *GRID, "--out", str(local_sweep)])
    assert result.exit_code == 0, result.output
    assert before == {p: p.stat().st_mtime_ns for p in local_sweep.glob("runs/*/*/final/meta.json")}


def test_a_sweep_started_before_a_key_existed_resumes(local_sweep: Path, runner: CliRunner) -> None:
    """A key added to a plugin's Config since the sweep began, at its default, changes nothing: the same
    command continues the sweep (the manifest stores every key of the resolved profile)."""
    manifest = local_sweep / "sweep.json"
    original = manifest.read_text()
    stored = json.loads(original)
    profile = local_sweep.parent / "base.toml"
    try:
        del stored["base"]["learner"]["failure_reward"]  # as if written before the key existed
        manifest.write_text(json.dumps(stored))
        result = runner.invoke(app, ["sweep", "-p", str(profile), *GRID, "--out", str(local_sweep)])
        assert result.exit_code == 0, result.output
        stored["base"]["learner"]["failure_reward"] = -1000.0  # a stored value unlike the default still differs
        manifest.write_text(json.dumps(stored))
        result = runner.invoke(app, ["sweep", "-p", str(profile), *GRID, "--out", str(local_sweep)])
        assert result.exit_code == 2 and "holds a different sweep" in result.stderr
    finally:
        manifest.write_text(original)  # the sweep is shared by this module's tests


def test_a_larger_steps_extends_every_cell_as_a_resume_would(
    local_sweep: Path, tmp_path: Path, runner: CliRunner
) -> None:
    sweep = tmp_path / "sw"
    shutil.copytree(local_sweep, sweep)
    cell = "runs/base-cal-sigma0.1/s1"
    shutil.copytree(sweep / cell, tmp_path / "alone")
    profile = local_sweep.parent / "base.toml"
    longer = [*GRID[:-1], "240"]
    result = runner.invoke(app, ["sweep", "-p", str(profile), *longer, "--out", str(sweep)])
    assert result.exit_code == 0, result.output
    assert {load_checkpoint(final).steps for final in sweep.glob("runs/*/*/final")} == {240}
    assert len(list(sweep.glob("runs/*/*/final"))) == 8
    resumed = runner.invoke(app, ["train", "--resume", str(tmp_path / "alone"), "--steps", "240"])
    assert resumed.exit_code == 0, resumed.output
    extended, alone = load_checkpoint(sweep / cell / "final"), load_checkpoint(tmp_path / "alone" / "final")
    for table in ("metrics.csv", "episodes.csv"):
        assert (sweep / cell / table).read_text() == (tmp_path / "alone" / table).read_text()
    assert all(np.array_equal(extended.arrays[k], alone.arrays[k]) for k in alone.arrays)
    before = {p: p.stat().st_mtime_ns for p in sweep.glob("runs/*/*/final/meta.json")}
    shorter = runner.invoke(app, ["sweep", "-p", str(profile), *GRID, "--out", str(sweep)])
    assert shorter.exit_code == 2
    assert "holds a sweep of 240 steps per cell" in shorter.stderr and "--steps 240 or more" in shorter.stderr
    assert before == {p: p.stat().st_mtime_ns for p in sweep.glob("runs/*/*/final/meta.json")}


def test_different_grid_in_same_folder_is_refused(local_sweep: Path, runner: CliRunner) -> None:
    profile = local_sweep.parent / "base.toml"
    result = runner.invoke(
        app, ["sweep", "-p", str(profile), "--sigma", "0.2", "--seeds", "1", "--out", str(local_sweep)]
    )
    assert result.exit_code == 2 and "holds a different sweep" in result.stderr


@pytest.mark.parametrize(
    ("manifest", "named"),
    [
        ("{", "unreadable sweep manifest (Invalid JSON"),
        ("[]", "Input should be an object"),
        (json.dumps({"format": sweep_module.FORMAT}), "base: Field required"),
    ],
)
def test_a_damaged_manifest_is_named_and_nothing_is_written(
    local_sweep: Path, tmp_path: Path, runner: CliRunner, manifest: str, named: str
) -> None:
    folder = tmp_path / "sw"
    folder.mkdir()
    (folder / "sweep.json").write_text(manifest)
    for args in (["--summary", str(folder)], ["-p", str(local_sweep.parent / "base.toml"), "--out", str(folder)]):
        result = runner.invoke(app, ["sweep", *args])
        assert result.exit_code == 2, result.output
        assert named in result.stderr and "put the original back" in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert [p.name for p in folder.iterdir()] == ["sweep.json"]


@pytest.mark.parametrize(
    ("status", "named"),
    [("{", "Invalid JSON"), ("[]", "Input should be an object"), ('{"a/s0": "done"}', "a/s0: Input should be")],
)
def test_a_damaged_status_is_named_and_deleting_it_loses_no_cell(
    local_sweep: Path, tmp_path: Path, runner: CliRunner, status: str, named: str
) -> None:
    folder = tmp_path / "sw"
    shutil.copytree(local_sweep, folder)
    (folder / "status.json").write_text(status)
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    again = ["-p", str(local_sweep.parent / "base.toml"), *GRID, "--out", str(folder)]
    for args in (["--summary", str(folder)], again):
        result = runner.invoke(app, ["sweep", *args])
        assert result.exit_code == 2, result.output
        assert named in result.stderr and "unreadable sweep status" in result.stderr, result.stderr
        assert "delete it" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert before == {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    (folder / "status.json").unlink()
    result = runner.invoke(app, ["sweep", *again])
    assert result.exit_code == 0, result.output
    assert "cells 8/8 done" in result.output


def test_a_bad_grid_value_is_named_and_a_refused_sweep_leaves_nothing(
    local_sweep: Path, tmp_path: Path, runner: CliRunner, monkeypatch: pytest.MonkeyPatch
) -> None:
    profile = str(local_sweep.parent / "base.toml")
    before = {p: p.stat().st_mtime_ns for p in local_sweep.rglob("*")}
    existing = runner.invoke(app, ["sweep", "-p", profile, "--sigma", "0.01,x", "--out", str(local_sweep)])
    assert existing.exit_code == 2 and "'x'" in existing.stderr and "ou_sigma" in existing.stderr
    assert "different sweep" not in existing.stderr
    assert before == {p: p.stat().st_mtime_ns for p in local_sweep.rglob("*")}
    new = runner.invoke(app, ["sweep", "-p", profile, "--sigma", "0.01,x", "--out", str(tmp_path / "new")])
    assert new.exit_code == 2 and "'x'" in new.stderr and not (tmp_path / "new").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "sweep.json").write_text(json.dumps({"format": 1}))
    old = runner.invoke(app, ["sweep", "-p", profile, "--sigma", "0.01", "--out", str(tmp_path / "old")])
    assert old.exit_code == 2 and "another mpmlctl version (format 1" in old.stderr
    assert [p.name for p in (tmp_path / "old").iterdir()] == ["sweep.json"]
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    no_ray = runner.invoke(app, ["sweep", "-p", profile, "--executor", "ray", "--out", str(tmp_path / "ray")])
    assert no_ray.exit_code == 2 and "needs Ray" in no_ray.stderr and not (tmp_path / "ray").exists()


def _train_pids(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"train" in cmd and any(marker.encode() in part for part in cmd):
                pids.append(int(entry.name))
    return pids


def sweep_process(base: Path, out: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "mpmlctl", "sweep", "-p", str(base), *args, "--out", str(out)]


def test_interrupted_sweep_resumes_and_killed_cell_is_retried(local_sweep: Path, tmp_path: Path, base: Path) -> None:
    out = tmp_path / "killed"
    # One cell per process, so that the killed process's cell is still retrying when the driver is killed
    # (the cells of a lock-step batch finish together, and a finished cell's status drops its error).
    cmd = sweep_process(base, out, *GRID, "--jobs", "2", "--retries", "1", "--batch", "1")
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    killed = False
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not killed:  # SIGKILL one training process mid-cell
        if any(out.glob("runs/*/*/checkpoints/0*/meta.json")):
            for pid in _train_pids(str(out)):
                os.kill(pid, signal.SIGKILL)
                killed = True
                break
        time.sleep(0.01)
    assert killed
    while time.monotonic() < deadline and len(list(out.glob("runs/*/*/final"))) < 3:
        time.sleep(0.01)
    os.killpg(driver.pid, signal.SIGKILL)  # the whole sweep is interrupted
    driver.wait()
    status = json.loads((out / "status.json").read_text())
    assert any(s.get("attempts", 0) >= 1 and "exit code -9" in s.get("error", "") for s in status.values())
    result = CliRunner().invoke(app, ["sweep", "-p", str(base), *GRID, "--jobs", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert same(cell_results(local_sweep), cell_results(out))


def _wait(condition: Callable[[], object], deadline: float) -> object:
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        time.sleep(0.02)
    raise AssertionError("timed out")


def _latest_step(out: Path) -> int:
    return max((int(p.parent.name) for p in out.glob("runs/*/*/checkpoints/0*/meta.json")), default=0)


def test_interrupted_ray_sweep_resumes_mid_cell(tmp_path: Path, write_profile: Callable[[str, str], Path]) -> None:
    pytest.importorskip("ray")
    marker = f"raykill{os.getpid()}"  # in the cell's profile name: only this test's training processes are killed
    base = write_profile(marker, BASE.replace('plugin = "pd"', 'plugin = "nmpc"'))
    grid = ["--learners", "cal", "--seeds", "1", "--steps", "1500", "--jobs", "1"]
    out = tmp_path / "ray"
    with (tmp_path / "driver.log").open("wb") as log:
        driver = subprocess.Popen(
            sweep_process(base, out, *grid, "--executor", "ray", "--retries", "1"),
            stdout=subprocess.DEVNULL,
            stderr=log,
            start_new_session=True,
        )
    reference = subprocess.Popen(
        sweep_process(base, tmp_path / "local", *grid), stdout=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.monotonic() + 240

    def on_worker(resuming: bool) -> list[int]:
        return [
            pid
            for pid in _train_pids(marker)
            if "mpmlctl-cell-" in _cmdline(pid) and resuming == ("--resume" in _cmdline(pid))
        ]

    try:
        # A checkpoint reaches the sweep folder while the cell still trains on its worker: kill the training.
        _wait(lambda: _latest_step(out) > 0 and on_worker(resuming=False), deadline)
        for pid in on_worker(resuming=False):
            os.kill(pid, signal.SIGKILL)
        # The retry resumes from there; interrupt the whole sweep once the retry has shipped a checkpoint.
        _wait(lambda: on_worker(resuming=True), deadline)
        resumed_at = _latest_step(out)
        _wait(lambda: _latest_step(out) > resumed_at, deadline)
        os.killpg(driver.pid, signal.SIGKILL)  # the driver, its Ray cluster and the cell's training
        driver.wait()
        assert not list(out.glob("runs/*/*/final"))
        assert json.loads((out / "status.json").read_text())[f"{marker}-cal/s0"]["attempts"] == 1  # killed once
        assert "Started a local Ray instance" not in (tmp_path / "driver.log").read_text()  # no Ray INFO noise
        result = CliRunner().invoke(app, ["sweep", "-p", str(base), *grid, "--executor", "ray", "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert reference.wait(timeout=240) == 0
    finally:
        for process in (driver, reference):  # on a failure: no process of this test is left running
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    assert same(cell_results(tmp_path / "local"), cell_results(out))


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_killed_cell_without_retries_is_marked_failed(tmp_path: Path, base: Path, runner: CliRunner) -> None:
    out = tmp_path / "failing"
    cmd = sweep_process(
        base, out, "--learners", "cal", "--seeds", "2", "--steps", "120", "--jobs", "1", "--retries", "0", "--json",
        "--batch", "1",  # one cell per process: killing the process kills just that cell
    )  # fmt: skip
    driver = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 120
    killed = False
    while time.monotonic() < deadline and not killed:
        for pid in _train_pids(str(out)):
            os.kill(pid, signal.SIGKILL)
            killed = True
        time.sleep(0.01)
    driver.communicate(timeout=120)
    assert killed and driver.returncode == 1
    summary = runner.invoke(app, ["sweep", "--summary", str(out), "--json"])
    (row,) = json.loads(summary.stdout)
    assert row["seeds_failed"] == 1 and row["seeds_done"] == 1


def test_bad_sweep_arguments_are_refused(tmp_path: Path, base: Path, runner: CliRunner) -> None:
    summary = runner.invoke(app, ["sweep", "--summary", str(tmp_path)])
    assert summary.exit_code == 2 and "not a sweep folder" in summary.stderr
    missing = runner.invoke(app, ["sweep", "--summary", str(tmp_path / "part.json")])
    assert missing.exit_code == 2 and "no such sweep folder or saved summary" in missing.stderr
    assert "holds no saved summary (*.json)" in " ".join(summary.stderr.split())
    executor = runner.invoke(app, ["sweep", "-p", str(base), "--executor", "slurm", "--out", str(tmp_path / "x")])
    assert executor.exit_code == 2 and "expected local or ray" in executor.stderr
    grid = runner.invoke(app, ["sweep", "-p", str(base), "--grid", "gamma", "--out", str(tmp_path / "y")])
    assert grid.exit_code == 2 and "expected section.key=v1,v2" in grid.stderr


def test_steps_beyond_the_bound_are_refused_before_anything_is_written(tmp_path: Path, base: Path) -> None:
    result = CliRunner().invoke(app, ["sweep", "-p", str(base), "--steps", str(10**11), "--out", str(tmp_path / "s")])
    assert result.exit_code == 2 and "10^10" in result.stderr and not (tmp_path / "s").exists()


def test_a_real_robot_sweep_runs_one_cell_at_a_time(tmp_path: Path, runner: CliRunner) -> None:
    result = runner.invoke(app, ["sweep", "-p", "real-leo", "--sigma", "0.01", "--jobs", "2", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "drives a real robot" in result.stderr


def test_grid_over_any_profile_key(tmp_path: Path, base: Path, runner: CliRunner) -> None:
    result = runner.invoke(app, ["sweep", "-p", str(base), "--grid", "learner.gamma=0.9,0.97", "--seeds", "1",
                                 "--steps", "40", "--out", str(tmp_path / "g"), "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sorted(r["values"]["learner.gamma"] for r in json.loads(result.stdout)) == ["0.9", "0.97"]
    assert "gamma = 0.9\n" in (tmp_path / "g" / "profiles" / "base-gamma0.9.toml").read_text()


def test_a_workers_run_folder_is_mirrored_one_checkpoint_at_a_time(tmp_path: Path) -> None:
    worker, driver = tmp_path / "worker", tmp_path / "driver"
    for rel in ("run.json", "checkpoints/000000020/meta.json", "checkpoints/000000020/state.npz"):
        (worker / rel).parent.mkdir(parents=True, exist_ok=True)
        (worker / rel).write_text(rel)
    (worker / "checkpoints" / ".000000040.staging").mkdir()  # being written: not shipped yet
    sent: dict[str, dict[str, tuple[int, int]]] = {}

    def ship() -> Update:
        shipped, present = changes(worker, sent)
        update = Update(units=shipped, present=present, steps=0, exit=None, error="")
        mirror(driver, update)
        return update

    assert set(ship()["units"]) == {"run.json", "checkpoints/000000020"}
    os.rename(worker / "checkpoints" / ".000000040.staging", worker / "checkpoints" / "000000040")
    (worker / "checkpoints" / "000000040" / "meta.json").write_text("40")
    shutil.rmtree(worker / "checkpoints" / "000000020")  # pruned on the worker
    assert set(ship()["units"]) == {"checkpoints/000000040"}  # run.json unchanged: not sent again
    assert units(driver).keys() == units(worker).keys() == {"run.json", "checkpoints/000000040"}
    assert (driver / "checkpoints" / "000000040" / "meta.json").read_text() == "40"
    shutil.rmtree(worker)  # a fresh run that failed before its first checkpoint removes its folder
    ship()
    assert not driver.exists()


def test_a_folder_that_vanishes_while_the_worker_looks_is_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Training renames a staged checkpoint and prunes an old one between the worker's listing of
    ``checkpoints`` and its look inside them (a Ray retry once failed on this race)."""
    run = tmp_path / "run"
    for rel in ("run.json", "checkpoints/000000020/meta.json", "checkpoints/.000000040.staging/meta.json"):
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_text(rel)
    real_scandir = os.scandir
    seen: list[os.DirEntry[str]] = []

    def training_moves_on(path: Any) -> Any:
        if isinstance(path, int) or Path(path).name != "checkpoints":  # rmtree scans by descriptor
            return real_scandir(path)
        if not seen:  # every listing of it was made before training renamed and pruned
            seen.extend(real_scandir(path))
            os.rename(run / "checkpoints" / ".000000040.staging", run / "checkpoints" / "000000040")
            shutil.rmtree(run / "checkpoints" / "000000020")
        return _Listing(seen)

    monkeypatch.setattr(os, "scandir", training_moves_on)
    assert set(units(run)) == {"run.json"}  # nothing half-seen; the next look ships 000000040
    monkeypatch.setattr(os, "scandir", real_scandir)
    assert set(units(run)) == {"run.json", "checkpoints/000000040"}


class _Listing:
    """A finished ``os.scandir`` listing, usable as one."""

    def __init__(self, entries: list[os.DirEntry[str]]) -> None:
        self.entries = iter(entries)

    def __iter__(self) -> _Listing:
        return self

    def __next__(self) -> os.DirEntry[str]:
        return next(self.entries)

    def __enter__(self) -> _Listing:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def test_the_display_counts_at_most_once_a_period(tmp_path: Path, base: Path) -> None:
    sweep = Sweep(tmp_path / "sw", load_profile(str(base)), {SIGMA_KEY: ["0.1"]}, seeds=2, steps=20)
    sweep.prepare()
    shown: list[Counts] = []
    slow, fast = Display(sweep, shown.append, period_s=3600.0), Display(sweep, shown.append, period_s=0.0)
    for _ in range(50):
        slow([], set())
    assert len(shown) == 1 and (shown[0].done, shown[0].steps) == (0, 0)
    for _ in range(3):
        fast(sweep.cells[:1], {"x"})
    assert len(shown) == 4 and (shown[-1].running, shown[-1].failed) == (1, 1)
    final = sweep.run_dir(sweep.cells[1]) / "final"  # a cell finished while its lock-step process runs on
    final.mkdir(parents=True)
    (final / "meta.json").write_text(json.dumps({"steps": 20}))
    fast(sweep.cells, set())
    assert (shown[-1].done, shown[-1].running) == (1, 1)


def test_a_ray_worker_gets_no_staged_write_of_the_drivers_copy(tmp_path: Path) -> None:
    from mpmlctl.sweep_ray import folder_files

    run = tmp_path / "runs" / "p" / "s0"
    (run / "checkpoints" / "000000500").mkdir(parents=True)
    (run / "checkpoints" / "000000500" / "meta.json").write_text("{}")
    (run / "checkpoints" / ".000001000.staging").mkdir()  # the driver was killed while it wrote these
    (run / "checkpoints" / ".000001000.staging" / "meta.json").write_text("{")
    (run / ".metrics.csv.tmp").write_text("step")
    assert list(folder_files(tmp_path, run)) == ["runs/p/s0/checkpoints/000000500/meta.json"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sigma", ","], "--sigma ',': no values"),
        (["--learners", ""], "--learners '': no values"),
        (["--grid", "learner.gamma=,"], "--grid 'learner.gamma=,': no values"),
        (["--sigma", "0.1,0.02,0.1"], "--sigma '0.1,0.02,0.1' lists '0.1' twice"),
        (["--sigma", "0.1", "--grid", "learner.ou_sigma=0.2"], "learner.ou_sigma is already an axis"),
        (["--grid", "learner.gamma=0.9", "--grid", "learner.gamma=0.97"], "learner.gamma is already an axis"),
        (["--grid", "task.name=a/b,a_b"], "two grid points get the same name 'base-namea_b'"),
    ],
)
def test_a_grid_that_is_empty_repeats_a_value_or_an_axis_is_refused_and_writes_nothing(
    tmp_path: Path, base: Path, runner: CliRunner, args: list[str], message: str
) -> None:
    result = runner.invoke(
        app, ["sweep", "-p", str(base), *args, "--seeds", "1", "--steps", "40", "--out", str(tmp_path / "s")]
    )
    assert result.exit_code == 2 and message in result.stderr, result.output
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "s").exists()
