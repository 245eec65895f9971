"""The paper's Table I (Koryakovskiy et al., via FACTS.md section 6), in the tool's units.

The paper prints L x 10 and RMSE x 10^4; values here are unscaled (L in cost units, RMSE in rad).
"""

from __future__ import annotations

from typing import NamedTuple


class PaperRow(NamedTuple):
    cost_up: float | None
    cost_low: float | None
    squats: float | None
    rmse: float | None


TABLE_I: dict[tuple[str, str], PaperRow] = {
    ("idealized", "NMPC"): PaperRow(0.52, 0.40, 3.0, 0.0),
    ("idealized", "CAL γ=0.97"): PaperRow(0.54, 0.44, 3.0, 6.4e-4),
    ("idealized", "MPML"): PaperRow(0.52, 0.40, 3.5, 1.7e-4),
    ("idealized", "CAL γ=0.99"): PaperRow(0.51, 0.40, 3.5, 11.8e-4),
    ("realistic", "NMPC"): PaperRow(0.93, 0.71, 0.0, 20.1e-4),
    ("realistic", "CAL γ=0.97"): PaperRow(0.56, 0.46, 2.5, 10.4e-4),
    ("realistic", "MPML"): PaperRow(0.54, 0.41, 3.2, 4.3e-4),
    ("realistic", "CAL γ=0.99"): PaperRow(0.54, 0.41, 3.9, 13.2e-4),
    ("real robot", "NMPC"): PaperRow(2.20, None, 0.0, None),
    ("real robot", "MPML"): PaperRow(0.79, 0.44, 3.3, 94.9e-4),
}
