"""What every command gets from ``mpmlctl.cli.app``: signals as interrupts with exit 128 + signal, and -v logging."""

from __future__ import annotations

import logging
import os
import re
import signal
import time
from collections.abc import Iterator

import pytest
import typer
from typer.testing import CliRunner

from mpmlctl.cli.app import command, root

demo = typer.Typer()
demo.callback()(root)
events: list[str] = []


@demo.command("wait")
@command
def wait_command(signame: str, seconds: float = 5.0) -> None:
    try:
        os.kill(os.getpid(), signal.Signals[signame])
        time.sleep(seconds)
        events.append("not interrupted")
    finally:
        events.append("cleanup")


@demo.command("log")
@command
def log_command() -> None:
    logging.getLogger("mpmlctl.demo").info("an info record")
    logging.getLogger("mpmlctl.demo").warning("a warning")


@pytest.fixture(autouse=True)
def clear_events() -> Iterator[None]:
    events.clear()
    yield
    events.clear()


@pytest.mark.parametrize(("signame", "code"), [("SIGINT", 130), ("SIGTERM", 143), ("SIGHUP", 129)])
def test_a_signal_runs_the_cleanup_and_exits_128_plus_the_signal(runner: CliRunner, signame: str, code: int) -> None:
    before = signal.getsignal(signal.Signals[signame])
    result = runner.invoke(demo, ["wait", signame])
    assert result.exit_code == code, result.output
    assert events == ["cleanup"]
    assert result.stderr.strip() == f"interrupted by {signame}"
    assert signal.getsignal(signal.Signals[signame]) is before  # the command's handlers are gone again


def test_an_ignored_signal_stays_ignored(runner: CliRunner) -> None:
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup does
    try:
        result = runner.invoke(demo, ["wait", "SIGHUP", "--seconds", "0.1"])
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert result.exit_code == 0, result.output
    assert events == ["not interrupted", "cleanup"]


def test_verbose_logs_info_records_one_line_each(runner: CliRunner) -> None:
    quiet = runner.invoke(demo, ["log"])
    assert quiet.exit_code == 0
    assert "an info record" not in quiet.stderr and "a warning" in quiet.stderr
    verbose = runner.invoke(demo, ["-v", "log"])
    assert verbose.exit_code == 0
    lines = verbose.stderr.splitlines()
    assert len(lines) == 2
    assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} INFO mpmlctl\.demo: an info record", lines[0]), lines
    assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} WARNING mpmlctl\.demo: a warning", lines[1]), lines
    assert "INFO mpmlctl.demo: an info record" in runner.invoke(demo, ["--verbose", "log"]).stderr
