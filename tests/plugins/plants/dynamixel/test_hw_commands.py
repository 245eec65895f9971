"""`mpmlctl hw scan`, `hw check` and `emulate`, against the emulated bus on a real pty."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dxl_emulated import Launcher
from mpmlctl_plugins.plants.dynamixel import DynamixelConfig
from typer.testing import CliRunner

from mpmlctl.cli import app


def test_scan_lists_every_servo(launch: Launcher, runner: CliRunner) -> None:
    emu = launch()
    result = runner.invoke(app, ["hw", "scan", "--port", emu.port, "--json"])
    assert result.exit_code == 0, result.output
    found = json.loads(result.stdout)
    assert [s["id"] for s in found] == [1, 2, 3, 4, 5, 6, 7]
    assert all(s["model"] == "XM430-W210" and not s["torque_enabled"] for s in found)


def test_check_passes_on_a_complete_bus(launch: Launcher, runner: CliRunner) -> None:
    emu = launch()
    result = runner.invoke(app, ["hw", "check", "--profile", "real-leo", "--set", f"plant.port={emu.port}"])
    assert result.exit_code == 0, result.output
    assert "are ready" in result.stdout


def test_check_names_a_missing_servo(launch: Launcher, runner: CliRunner) -> None:
    emu = launch([s for s in DynamixelConfig().servo_specs() if s.servo_id != 5])
    result = runner.invoke(app, ["hw", "check", "--profile", "real-leo", "--set", f"plant.port={emu.port}"])
    assert result.exit_code == 1
    assert "5" in result.stdout and "problem(s) between profile 'real-leo' and the bus" in result.stderr


def test_hw_commands_refuse_a_simulated_profile(runner: CliRunner) -> None:
    result = runner.invoke(app, ["hw", "check", "--profile", "sim-mpml"])
    assert result.exit_code == 2 and "give a dynamixel profile" in result.stderr


def test_emulate_serves_until_interrupted(tmp_path: Path, runner: CliRunner) -> None:
    link = tmp_path / "ttyLEO"
    proc = subprocess.Popen([sys.executable, "-m", "mpmlctl", "emulate", "--profile", "real-leo", "--link", str(link)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        result = runner.invoke(app, ["hw", "scan", "--port", str(link), "--json"])
        assert result.exit_code == 0, result.output
        assert len(json.loads(result.stdout)) == 7
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "stopped after" in stdout


@pytest.mark.parametrize(
    ("option", "value", "problem"),
    [("--drop", "2", "less than or equal to 1"), ("--corrupt", "nan", "finite"), ("--latency-ms", "inf", "finite")],
)
def test_emulate_names_a_bad_fault_option(runner: CliRunner, option: str, value: str, problem: str) -> None:
    result = runner.invoke(app, ["emulate", option, value])
    assert result.exit_code == 2 and result.stderr.startswith(f"error: {option}: ") and problem in result.stderr
    assert result.stderr.count("\n") == 1


def test_emulate_refuses_an_unknown_friction_and_a_link_over_a_file_which_it_keeps(
    runner: CliRunner, tmp_path: Path
) -> None:
    result = runner.invoke(app, ["emulate", "--friction", "sticky"])
    assert result.exit_code == 2 and result.stderr == "error: --friction 'sticky': expected none, coulomb or thermal\n"
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    result = runner.invoke(app, ["emulate", "--link", str(notes)])
    assert (
        result.exit_code == 2
        and len(result.stderr.splitlines()) == 1
        and "cannot be made (File exists)" in result.stderr
    )
    assert notes.read_text() == "keep me"


def test_scan_at_a_rate_no_servo_speaks_is_a_usage_error_before_the_port_opens(runner: CliRunner) -> None:
    result = runner.invoke(app, ["hw", "scan", "--port", "/dev/null", "--baudrate", "0"])
    assert result.exit_code == 2 and result.stderr.startswith("error: baud rate 0 is not a Dynamixel rate; use one of")


def test_scan_of_a_missing_port_is_a_usage_error(runner: CliRunner, tmp_path: Path) -> None:
    not_a_device = tmp_path / "notes.txt"
    not_a_device.write_text("x")
    for port, said in ((tmp_path / "ttyNONE", "does not exist"), (not_a_device, "is not a serial device")):
        result = runner.invoke(app, ["hw", "scan", "--port", str(port)])
        assert result.exit_code == 2, result.output
        (line,) = result.stderr.splitlines()
        assert line.startswith(f"error: servo port {port} {said}")
        assert "Traceback" not in result.output


def test_check_of_a_missing_port_is_a_usage_error(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(app, ["hw", "check", "--set", f"plant.port={tmp_path / 'ttyNONE'}"])
    assert result.exit_code == 2 and len(result.stderr.splitlines()) == 1 and "does not exist" in result.stderr
