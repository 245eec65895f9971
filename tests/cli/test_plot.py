"""`mpmlctl plot`: output folders it cannot use, hardware runs (never re-run) and dry runs (left out)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.profiles import PluginSection

MakeRun = Callable[..., Path]
Refused = Callable[..., str]


def test_an_output_folder_that_cannot_be_made(refused: Refused, fast_runs: Path, tmp_path: Path) -> None:
    refused(["plot", str(fast_runs), "-o", "/proc/x"], "-o '/proc/x'", "cannot create the folder")
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    refused(["plot", str(fast_runs), "-o", str(a_file)], "is a file, not a folder")
    assert list(tmp_path.iterdir()) == [a_file]


def test_a_damaged_checkpoint_writes_no_figure(refused: Refused, fast_runs: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    shutil.copytree(fast_runs, runs)
    damaged = sorted(runs.glob("*/*/final/metrics.csv"))[0]
    damaged.write_text(damaged.read_text()[:100])
    refused(["plot", str(runs), "-o", str(tmp_path / "figs")], "metrics.csv is corrupted or truncated", "--resume")
    assert not (tmp_path / "figs").exists() or not list((tmp_path / "figs").iterdir())


def test_a_hardware_run_alone_gives_learning_curves_without_a_plant(
    runner: CliRunner, tmp_path: Path, hardware_run: MakeRun, no_plants: list[str]
) -> None:
    run = hardware_run(tmp_path / "runs")
    result = runner.invoke(app, ["plot", str(tmp_path / "runs"), "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0, result.output
    assert no_plants == []
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == ["learning_curves.png", "sample_efficiency.png"]
    flat = " ".join(result.stdout.split())
    assert f"learning curves only (never re-run): {run}" in flat
    assert "root_height.png: not drawn" in flat and "knee_control.png: not drawn" in flat


def test_hardware_next_to_simulated_runs(
    runner: CliRunner, tmp_path: Path, hardware_run: MakeRun, fast_runs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = PluginSection.build

    def build(self: PluginSection, group: Any) -> Any:
        assert (group, self.plugin) != ("plants", "dynamixel"), "plot opened the robot"
        return original(self, group)

    monkeypatch.setattr(PluginSection, "build", build)
    hardware_run(tmp_path / "robot")
    dry = hardware_run(tmp_path / "robot", "20260101-000001-s0", dry_run=True)
    result = runner.invoke(app, ["plot", str(fast_runs), str(tmp_path / "robot"), "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [
        "knee_control.png",
        "learning_curves.png",
        "root_height.png",
        "sample_efficiency.png",
    ]
    assert f"left out 1 dry run(s), which have no results: {dry}" in " ".join(result.stdout.split())


def test_a_hardware_reference_is_refused(refused: Refused, fast_runs: Path, tmp_path: Path) -> None:
    refused(["plot", str(fast_runs), "-r", "real-leo", "-o", str(tmp_path / "figs")], "--reference real-leo", "robot")
    assert not (tmp_path / "figs").exists()


def test_unfinished_runs_are_named_with_where_their_curves_end(
    runner: CliRunner, fast_runs: Path, fast_profile: Path, tmp_path: Path, stop_learning_at: Callable[[int], None]
) -> None:
    """Beside finished runs, a stopped one ends the profile's learning curves at its last test: plot says so,
    and a row cut short is not a test."""
    from mpmlctl.runs import read_csv

    stop_learning_at(4)
    args = ["train", "-p", str(fast_profile), "--steps", "300", "--out", str(tmp_path / "runs")]
    assert runner.invoke(app, args).exit_code == 1
    (stopped,) = (tmp_path / "runs" / "fast").iterdir()
    last_test = int(read_csv(stopped / "metrics.csv")[-1]["step"])
    assert 0 < last_test < 300
    with (stopped / "metrics.csv").open("a") as metrics:
        metrics.write("9")  # a row whose append a kill cut short: not a test at step 9

    targets = [str(tmp_path / "runs"), str(stopped), str(fast_runs)]  # the stopped run named twice counts once
    result = runner.invoke(app, ["plot", *targets, "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0, result.output
    flat = " ".join(result.stdout.split())
    assert (
        f"unfinished: 1 of 3 runs of fast, the profile's curves end at their newest test ({last_test:,} learning steps)"
        in flat
    )
    done = runner.invoke(app, ["plot", str(fast_runs), "-o", str(tmp_path / "figs")])
    assert done.exit_code == 0 and "unfinished:" not in done.stdout


def test_runs_not_tested_yet_are_left_out_with_a_note(
    runner: CliRunner, refused: Refused, fast_runs: Path, untested_run: Path, tmp_path: Path
) -> None:
    refused(["plot", str(untested_run.parent), "-o", str(tmp_path / "figs")], "nothing to draw", "no test episode yet")
    result = runner.invoke(app, ["plot", str(fast_runs), str(untested_run.parent), "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0, result.output
    flat = " ".join(result.stdout.split())
    assert f"left out 1 run(s) with no test episode yet (train them longer, or resume them): {untested_run}" in flat
