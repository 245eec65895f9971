"""End to end: ``mpmlctl train --profile real-leo`` against the emulated servo bus on a real pty."""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dxl_emulated import Launcher
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.runs import load_checkpoint

# The shared test machine stalls processes for up to ~150 ms; a real bus does not (see fast_config).
STALL_TOLERANT = [
    "plant.comm_loss_timeout=1.0",
    "plant.retries=10",
    "plant.reset_ramp_s=0.3",
    "plant.latency_timer_ms=2.0",
    "task.episode_duration=3.0",
]


def settings(port: str) -> list[str]:
    return [arg for kv in [f"plant.port={port}", *STALL_TOLERANT] for arg in ("--set", kv)]


def test_train_real_leo_against_the_emulator(launch: Launcher, tmp_path: Path) -> None:
    emu = launch()
    sets = settings(emu.port)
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


def test_dry_run_never_enables_torque_and_logs_every_command_with_verbose(launch: Launcher, tmp_path: Path) -> None:
    emu = launch()
    sets = settings(emu.port)
    result = CliRunner().invoke(app, ["-v", "train", "--profile", "real-leo", "--dry-run", "--steps", "60", "--out",
                                      str(tmp_path), *sets])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert not any(emu.torque().values())
    assert all(emu.ask("get", servo_id, "goal_pwm") == 0 for servo_id in range(1, 8))
    log = result.stderr.splitlines()
    commands = [line for line in log if "INFO" in line and "dry run: would send Goal PWM {1: " in line]
    resets = [line for line in log if "dry run: would switch torque on and drive to q = [" in line]
    # 60 learning steps and the two 3 s test episodes (100 steps each), each episode after one reset
    (run,) = (tmp_path / "real-leo").iterdir()
    with (run / "episodes.csv").open() as handle:
        episodes = list(csv.DictReader(handle))
    assert len(commands) == 60 + 2 * 100, log[:5]
    assert len(resets) == len(episodes) + 2
    assert all(line.endswith(" V)") for line in commands)  # one line per command, joint voltages at the end


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_signal_mid_training_switches_torque_off_and_keeps_the_run(
    launch: Launcher, tmp_path: Path, runner: CliRunner, signum: int
) -> None:
    emu = launch()
    cmd = [sys.executable, "-m", "mpmlctl", "train", "--profile", "real-leo", "--steps", "3000",
           "--out", str(tmp_path), *settings(emu.port)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and not all(emu.torque().values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(emu.torque().values()), "training never switched torque on"
        time.sleep(1.0)  # the start pose is reached after the 0.3 s ramp: the episode is under way
        assert any(emu.ask("get", servo_id, "goal_pwm") != 0 for servo_id in range(1, 8))
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr
    assert not any(emu.torque().values())
    for servo_id, writes in emu.last_writes().items():
        assert writes[-1] == ("torque_enable", 0), (servo_id, writes)
    check = runner.invoke(app, ["hw", "check", "--profile", "real-leo", "--set", f"plant.port={emu.port}"])
    assert check.exit_code == 0 and "torque is on" not in check.output, check.output
    (run,) = (tmp_path / "real-leo").iterdir()
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    saved = re.search(r"checkpoint saved at step (\d+)", stderr)
    assert saved is not None, stderr
    if signum == signal.SIGTERM:  # one resume is enough: the three signals take the same path from here
        steps = int(saved.group(1)) + 30
        resumed = runner.invoke(app, ["train", "--resume", str(run), "--steps", str(steps)])
        assert resumed.exit_code == 0, resumed.output
        assert f"resuming {run} at step {saved.group(1)}" in resumed.output
        assert load_checkpoint(run / "final").steps == steps
        assert not any(emu.torque().values())
