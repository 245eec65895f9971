"""``mpmlctl sweep``'s progress lines in a log file."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.cli import sweep as sweep_cli
from mpmlctl.sweep import Counts, Monitor, Sweep

TOTAL = 10_000_000
Paced = Callable[[], Iterator[int]]


def test_the_rate_and_time_left_are_those_of_the_last_minutes(
    fast_profile: Path, runner: CliRunner, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, paced_steps: Paced
) -> None:
    """After ``PACE``, the last line says 100 steps/s, and the time left at that rate (the average since
    the start, 275 steps/s, would promise the end almost three times too early)."""

    def run_local(sweep: Sweep, jobs: int, retries: int, show: Monitor, batch: int | None) -> Counts:
        steps = 0
        for steps in paced_steps():
            show(Counts(running=1, steps=steps))
        return Counts(running=1, steps=steps)

    monkeypatch.setattr(sweep_cli, "run_local", run_local)
    args = ["sweep", "-p", str(fast_profile), "--seeds", "1", "--steps", str(TOTAL), "--out", str(tmp_path / "sw")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("sweep: step")]
    last = lines[-1]
    assert last.startswith(f"sweep: step 660,000/{TOTAL:,} (6.6 %)"), last
    rate = float(re.search(r"([\d,]+) steps/s", last).group(1).replace(",", ""))  # type: ignore[union-attr]
    assert rate == pytest.approx(100, abs=1)
    assert last.endswith(f"about {timedelta(seconds=(TOTAL - 660_000) // 100)} left"), last
