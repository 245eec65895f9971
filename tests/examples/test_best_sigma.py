"""docs/examples/best_sigma.py: the σ with the fewest falls and Welch's test of it against the others."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from mpmlctl.evaluation import cell
from mpmlctl.sweep_summary import GridPoint

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "best_sigma.py"
spec = importlib.util.spec_from_file_location("best_sigma", SCRIPT)
assert spec is not None and spec.loader is not None
best_sigma = importlib.util.module_from_spec(spec)
spec.loader.exec_module(best_sigma)


def point(sigma: float, falls: list[float]) -> GridPoint:
    values = {"learner.plugin": "dpg", "learner.ou_sigma": str(sigma)}
    return GridPoint(f"dpg-{sigma}", values, len(falls), 0, cell(falls), cell([0.0]), cell([1.0]), {"falls": falls})


def test_the_best_sigma_is_tested_against_each_other_sigma() -> None:
    close = [100.0, 104.0, 98.0, 102.0, 101.0]  # mean 101, like the best's 100
    best = [99.0, 101.0, 100.0, 102.0, 98.0]
    far = [150.0, 152.0, 149.0, 151.0, 148.0]
    rows = best_sigma.compare([point(0.1, far), point(0.02, best), point(0.01, close), point(0.5, [])], "falls")
    assert [r.sigma for r in rows] == [0.01, 0.02, 0.1]  # in σ order; a σ without a finished run is left out
    assert math.isnan(rows[1].p_value) and rows[1].mean == pytest.approx(100.0)
    assert rows[0].p_value > 0.3  # not told apart
    assert rows[2].p_value < 1e-6  # told apart
    assert rows[2].runs == 5 and rows[2].half_width == pytest.approx(cell(far).half_width)


def test_a_single_run_is_not_tested() -> None:
    rows = best_sigma.compare([point(0.02, [5.0, 6.0]), point(0.05, [9.0])], "falls")
    assert math.isnan(rows[0].p_value) and math.isnan(rows[1].p_value)
    assert best_sigma.compare([], "falls") == []
