"""End to end: ``mpmlctl train --profile real-leo`` against the emulated servo bus on a real pty."""

from __future__ import annotations

import csv
from pathlib import Path

from dxl_emulated import Launcher
from typer.testing import CliRunner

from mpmlctl.cli import app

# The shared test machine stalls processes for up to ~150 ms; a real bus does not (see fast_config).
STALL_TOLERANT = [
    "plant.comm_loss_timeout=1.0",
    "plant.retries=10",
    "plant.reset_ramp_s=0.3",
    "plant.latency_timer_ms=2.0",
    "task.episode_duration=3.0",
]


def test_train_real_leo_against_the_emulator(launch: Launcher, tmp_path: Path) -> None:
    emu = launch()
    sets = [arg for kv in [f"plant.port={emu.port}", *STALL_TOLERANT] for arg in ("--set", kv)]
    result = CliRunner().invoke(
        app, ["train", "--profile", "real-leo", "--steps", "300", "--out", str(tmp_path), *sets]
    )
    assert result.exit_code == 0, result.output
    (run,) = (tmp_path / "real-leo").iterdir()
    with (run / "episodes.csv").open() as handle:
        learning = list(csv.DictReader(handle))
    assert sum(int(r["steps"]) for r in learning) == 300
    assert all(int(r["falls"]) == 0 for r in learning)
    with (run / "metrics.csv").open() as handle:
        tests = list(csv.DictReader(handle))
    assert [r["pose"] for r in tests] == ["sitting", "standing"]
    assert not any(emu.torque().values()), "torque must be off after training"


def test_dry_run_never_enables_torque(launch: Launcher, tmp_path: Path) -> None:
    emu = launch()
    sets = [arg for kv in [f"plant.port={emu.port}", *STALL_TOLERANT] for arg in ("--set", kv)]
    result = CliRunner().invoke(app, ["train", "--profile", "real-leo", "--dry-run", "--steps", "60", "--out",
                                      str(tmp_path), *sets])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert not any(emu.torque().values())
    assert all(emu.ask("get", servo_id, "goal_pwm") == 0 for servo_id in range(1, 8))
