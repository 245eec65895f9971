"""docs/examples/late_swing.py: the lowest and highest mean over the runs in the last steps, as eval reads a pair."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "late_swing.py"
spec = importlib.util.spec_from_file_location("late_swing", SCRIPT)
assert spec is not None and spec.loader is not None
late_swing = importlib.util.module_from_spec(spec)
spec.loader.exec_module(late_swing)


def recorded(*pairs: tuple[int, int, float, float]) -> list[dict[str, str]]:
    """Test pairs (step, switches of each episode, L^u, rmse) as metrics.csv holds them."""
    rows = []
    for step, switches, up, rmse in pairs:
        common = {"step": str(step), "switches": str(switches), "reached": "1", "rmse": repr(rmse),
                  "falls": "0", "violations": "0", "fallbacks": "0"}  # fmt: skip
        rows.append({**common, "pose": "sitting", "L_u": repr(up), "E_u": "0.1", "L_l": "", "E_l": ""})
        rows.append({**common, "pose": "standing", "L_u": "", "E_u": "", "L_l": repr(up - 0.1), "E_l": "0.1"})
    return rows


def test_the_swing_is_over_the_window_and_the_pairs_every_run_has() -> None:
    one = late_swing.pair_values(recorded((100, 6, 0.9, 1e-4), (200, 8, 0.5, 3e-4), (300, 6, 0.6, 2e-4)))
    two = late_swing.pair_values(recorded((100, 6, 0.9, 1e-4), (200, 6, 0.8, 3e-4), (300, 7, 0.6, 2e-4),
                                          (400, 9, 0.1, 9e-4)))  # fmt: skip  # 400: only this run got there
    swings = late_swing.late_swing([one, two], window=100)
    squats = swings["squats"]
    assert (squats.final, squats.low, squats.low_step, squats.high, squats.high_step) == (3.25, 3.25, 300, 3.5, 200)
    assert swings["L_u"] == pytest.approx((6.0, 6.0, 300, 6.5, 200))  # x10: Table I's units
    assert swings["L_l"].final == pytest.approx(5.0)
    assert swings["rmse"] == pytest.approx((2.0, 2.0, 300, 3.0, 200))  # x10^4
    wide = late_swing.late_swing([one, two], window=1000)
    assert (wide["squats"].high, wide["squats"].low) == (3.5, 3.0)  # step 100 counts now
    assert wide["L_u"].high == pytest.approx(9.0)


def test_the_curve_is_the_mean_and_spread_at_every_common_pair() -> None:
    one = late_swing.pair_values(recorded((100, 6, 0.9, 1e-4), (200, 8, 0.5, 3e-4)))
    two = late_swing.pair_values(recorded((100, 6, 0.9, 1e-4), (200, 6, 0.8, 3e-4), (300, 9, 0.1, 9e-4)))
    (first, mean_1, sd_1), (second, mean_2, sd_2) = late_swing.curve([one, two])
    assert (first, second) == (100, 200) and sd_1["L_u"] == 0.0 and mean_1["squats"] == 3.0
    assert mean_2["L_u"] == pytest.approx(6.5) and sd_2["L_u"] == pytest.approx(np.std([5.0, 8.0], ddof=1))
    assert mean_2["squats"] == 3.5 and sd_2["squats"] == pytest.approx(np.std([4.0, 3.0], ddof=1))


def test_runs_without_a_common_pair_are_refused() -> None:
    with pytest.raises(SystemExit, match="no test pair in common"):
        late_swing.late_swing([late_swing.pair_values(recorded((100, 6, 0.9, 1e-4))), {}], window=100)
