"""docs/examples/cost_settling.py: the first test whose cost is within the tolerance of the final one."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "cost_settling.py"
spec = importlib.util.spec_from_file_location("cost_settling", SCRIPT)
assert spec is not None and spec.loader is not None
cost_settling = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cost_settling)


def recorded(*pairs: tuple[int, float, float]) -> list[dict[str, str]]:
    rows = []
    for step, up, low in pairs:
        rows.append({"step": str(step), "pose": "sitting", "L_u": repr(up), "L_l": ""})
        rows.append({"step": str(step), "pose": "standing", "L_u": "", "L_l": repr(low)})
    return rows


def test_settling_is_the_first_test_within_the_tolerance_of_the_final_cost() -> None:
    rows = recorded((100, 1.0, 0.8), (200, 0.64, 0.5), (300, 0.62, 0.47), (400, 0.6, 0.46))
    assert cost_settling.settled_at(rows, "L_u", "sitting", None, 0.05) == 300  # 0.64 > 1.05 x 0.6
    assert cost_settling.settled_at(rows, "L_l", "standing", None, 0.05) == 300
    assert cost_settling.settled_at(rows, "L_u", "sitting", 0.5, 0.05) is None  # a final it never reached
    assert cost_settling.settled_at(rows, "L_u", "sitting", 0.5, 0.3) == 200
    assert cost_settling.settled_at([], "L_u", "sitting", None, 0.05) is None  # no test yet
