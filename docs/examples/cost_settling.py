"""Learning steps until each run's greedy test cost settles: the first test whose L^u (L^l) is within a
tolerance of a final value, read from the runs' metrics.csv (docs/results.md, "Learning speed").

    python docs/examples/cost_settling.py sweeps/table1/coulomb-cal/runs
    python docs/examples/cost_settling.py sweeps/table1/coulomb-mpml/runs
    python docs/examples/cost_settling.py runs/cut-short --final 0.555,0.417

The final value is each run's last test (or ``--final L_u,L_l`` for all runs, for runs cut short of
their end); mean and 95% CI over the runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mpmlctl.evaluation import ci95_half_width, runs_under
from mpmlctl.runs import read_csv

COSTS = (("L_u", "sitting"), ("L_l", "standing"))


def settled_at(rows: list[dict[str, str]], key: str, pose: str, final: float | None, tolerance: float) -> int | None:
    tests = [r for r in rows if r["pose"] == pose]
    if not tests:  # a run that has not tested yet has not settled
        return None
    target = float(tests[-1][key]) if final is None else final
    return next((int(r["step"]) for r in tests if float(r[key]) <= target * (1 + tolerance)), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--final", help="L_u,L_l to settle to (default: each run's last test)")
    parser.add_argument("--tolerance", type=float, default=0.05, help="relative (default 0.05)")
    args = parser.parse_args()
    finals = [float(v) for v in args.final.split(",")] if args.final else [None, None]
    runs = [run for folder in args.folders for run in runs_under(folder)]
    rows = [read_csv(run / "metrics.csv") for run in runs]
    for (key, pose), final in zip(COSTS, finals, strict=True):
        steps = [settled_at(r, key, pose, final, args.tolerance) for r in rows]
        reached = np.array([s for s in steps if s is not None], dtype=float)
        spread = f" ±{ci95_half_width(reached):,.0f}" if reached.size > 1 else ""
        mean = f"{reached.mean():,.0f}{spread}" if reached.size else "never"
        print(f"{key}: {mean} steps ({reached.size}/{len(runs)} runs settled); per run {steps}")


if __name__ == "__main__":
    main()
