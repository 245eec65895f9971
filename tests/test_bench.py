"""The bench frame and its table, on a tiny fake benchmark (no real measurement)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mpmlctl_plugins.controllers.nmpc import baseline
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig
from typer.testing import CliRunner

from mpmlctl import bench
from mpmlctl.cli import app
from mpmlctl.leo import params

LATENCIES = [0.001 * k for k in range(1, 101)]  # 1..100 ms


def fake(ctx: bench.BenchContext) -> list[bench.Figure]:
    return [*bench.Figure.ms("fake.step_ms", LATENCIES), bench.Figure("fake.tiles", 1234.0, "tiles")]


@pytest.fixture
def fake_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bench, "discover", lambda: {"fake": fake})


def rows(output: str) -> dict[str, list[str]]:
    cells = [[c.strip() for c in line.split("│")[1:-1]] for line in output.splitlines() if line.count("│") == 7]
    return {r[0]: r[1:] for r in cells}


def test_a_percentile_has_no_spread_and_counts_its_measurements(fake_only: None, runner: CliRunner) -> None:
    result = runner.invoke(app, ["bench", "--only", "fake"])
    assert result.exit_code == 0, result.output
    table = rows(result.stdout)
    assert table["fake.step_ms.median"] == ["50.5", "10.9", "90.1", "100", "ms"]
    assert table["fake.step_ms.p99"] == ["99.01", "-", "-", "100", "ms"]
    assert table["fake.tiles"] == ["1234", "-", "-", "1", "tiles"]


def test_json_is_strict_and_a_missing_figure_is_null(monkeypatch: pytest.MonkeyPatch, runner: CliRunner) -> None:
    monkeypatch.setattr(bench, "discover", lambda: {"fake": lambda ctx: [bench.Figure("fake.nan", float("nan"), "x")]})
    result = runner.invoke(app, ["bench", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout, parse_constant=reject) == {"fake.nan": None}


def reject(constant: str) -> None:
    raise ValueError(f"not JSON: {constant}")


def test_the_nmpc_benchmarks_reference_solver_prints_no_casadi_warning(capfd: pytest.CaptureFixture[str]) -> None:
    x = np.r_[params.START_POSES[0], np.zeros(4)]
    solver = baseline.plain_sqp(NmpcConfig(), x, hessian="limited-memory")
    x[5] = np.nan  # an evaluation that gives NaN, as a full step of the one-iteration reference can
    solver.step(x, params.H_LOW)
    out, err = capfd.readouterr()
    assert "NaN detected" not in out + err
