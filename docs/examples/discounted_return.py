"""What a learner's own objective says of a greedy episode: its discounted return from the start pose, next to
the undiscounted cost L of Table I (docs/results.md, "Table I at full scale").

CAL's reward is -L_k per step (``dpg`` plugins), and with ``switch_ends_episode`` (the default) its return
ends at the step that switches the setpoint. So the return of a greedy episode from its start pose is
G = -sum_{k <= K} gamma^k L_k, K the switching step (the whole episode if it never switches), where L^u/L^l
is the same sum undiscounted. The episodes come from ``mpmlctl eval --rerun --save-trajectories``:

    mpmlctl eval sweeps/table1/ideal-cal/runs --rerun --save-trajectories traj/ideal-cal
    mpmlctl eval --profile ideal-nmpc --save-trajectories traj/ideal-nmpc
    python docs/examples/discounted_return.py traj/ideal-nmpc traj/ideal-cal --gamma 0.97,0.99

Each folder given is one group: every sitting-*.csv and standing-*.csv below it is one of its episodes.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mpmlctl.evaluation import ci95_half_width

POSES = ("sitting", "standing")


class FirstSetpoint(NamedTuple):
    costs: list[float]
    """L_k of the steps up to and including the one that switched the setpoint."""
    switched: bool


def first_setpoint(path: Path) -> FirstSetpoint:
    """The steps of a saved episode until its first setpoint switch (the row after it has the new h_ref)."""
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise SystemExit(f"{path}: no steps in this episode")
    costs: list[float] = []
    for row in rows:
        if row["h_ref"] != rows[0]["h_ref"]:
            return FirstSetpoint(costs, True)
        costs.append(float(row["cost"]))
    return FirstSetpoint(costs, False)


def discounted_return(costs: list[float], gamma: float) -> float:
    """-sum_k gamma^k L_k: the return of reward -L_k from the first step on."""
    return -float(np.sum(np.asarray(costs) * gamma ** np.arange(len(costs))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--gamma", default="0.97,0.99", help="discount rates per step (default 0.97,0.99)")
    args = parser.parse_args()
    gammas = [float(g) for g in args.gamma.split(",")]
    for folder in args.folders:
        for pose in POSES:
            episodes = [first_setpoint(p) for p in sorted(folder.rglob(f"{pose}-*.csv"))]
            if not episodes:
                raise SystemExit(f"{folder}: no {pose}-*.csv below it (write them with eval --save-trajectories)")
            cost = np.array([sum(e.costs) for e in episodes])
            parts = [f"{folder} {pose}: {len(episodes)} episodes, L {cost.mean():.4f}"]
            for gamma in gammas:
                returns = np.array([discounted_return(e.costs, gamma) for e in episodes])
                spread = f" ±{ci95_half_width(returns):.4f}" if returns.size > 1 else ""
                parts.append(f"G({gamma:g}) {returns.mean():.4f}{spread}")
            steps = np.mean([len(e.costs) for e in episodes])
            switched = sum(e.switched for e in episodes)
            parts.append(f"{steps:.1f} steps to the switch ({switched}/{len(episodes)} switched)")
            print(", ".join(parts))


if __name__ == "__main__":
    main()
