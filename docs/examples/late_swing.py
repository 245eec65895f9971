"""How far the mean over a folder's runs still moved near the end: each Table I measure at the runs' last
test pair, and its lowest and highest mean over the test pairs of the last ``--window`` learning steps
(docs/results.md, "Table I at full scale"). A measure that has settled moves little; one that has not
can put the paper's value inside its swing, so that where the runs stop decides the comparison.

    python docs/examples/late_swing.py sweeps/table1/ideal-cal/runs
    python docs/examples/late_swing.py sweeps/table1/coulomb-cal-g099/runs --window 200000
    python docs/examples/late_swing.py sweeps/table1/ideal-cal/runs --curve   # and the mean at every pair

Means are over the runs, of each run's test pair as ``mpmlctl eval`` takes it (L and RMSE in Table I's
units, x10 and x10^4); only test pairs that every run has recorded are counted.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mpmlctl.evaluation import Evaluated, TestEpisode, runs_under
from mpmlctl.runs import read_csv

MEASURES = {"squats": 1.0, "L_u": 10.0, "L_l": 10.0, "rmse": 1e4}
"""Table I's measures and the factor that puts each in the table's units."""


class Swing(NamedTuple):
    final: float
    low: float
    low_step: int
    high: float
    high_step: int


def pair_values(rows: list[dict[str, str]]) -> dict[int, dict[str, float]]:
    """Each recorded test pair of one run (by learning step): its measures in Table I's units."""
    episodes: dict[int, list[TestEpisode]] = defaultdict(list)
    for row in rows:
        episodes[int(row["step"])].append(TestEpisode.from_metrics(row))
    pairs = {}
    for step, pair in episodes.items():
        run = Evaluated("", "", "", "", pair)
        pairs[step] = {key: scale * run.value(key) for key, scale in MEASURES.items()}
    return pairs


def curve(runs: list[dict[int, dict[str, float]]]) -> list[tuple[int, dict[str, float], dict[str, float]]]:
    """At every test pair that all ``runs`` recorded: (step, mean of each measure, its standard deviation)."""
    rows = []
    for step in sorted(set.intersection(*(set(pairs) for pairs in runs))):
        values = {key: np.array([pairs[step][key] for pairs in runs]) for key in MEASURES}
        sd = {key: float(v.std(ddof=1)) if v.size > 1 else 0.0 for key, v in values.items()}
        rows.append((step, {key: float(v.mean()) for key, v in values.items()}, sd))
    return rows


def late_swing(runs: list[dict[int, dict[str, float]]], window: int) -> dict[str, Swing]:
    """The swing of each measure's mean over ``runs`` (from ``pair_values``) in the last ``window`` steps."""
    rows = curve(runs)
    if not rows:
        raise SystemExit("the runs have no test pair in common")
    recent = [(step, mean) for step, mean, _ in rows if step >= rows[-1][0] - window]
    swings = {}
    for key in MEASURES:
        means = [mean[key] for _, mean in recent]
        low, high = int(np.argmin(means)), int(np.argmax(means))
        swings[key] = Swing(means[-1], means[low], recent[low][0], means[high], recent[high][0])
    return swings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--window", type=int, default=400_000, help="learning steps (default 400000)")
    parser.add_argument("--curve", action="store_true", help="also print the mean (and sd over the runs) at every pair")
    args = parser.parse_args()
    for folder in args.folders:
        runs = [pair_values(read_csv(run / "metrics.csv")) for run in runs_under(folder)]
        if not runs:
            raise SystemExit(f"{folder}: no runs there (a folder of run folders, for example sweeps/table1/P/runs)")
        print(f"{folder}: {len(runs)} runs, the last {args.window:,} steps")
        for key, s in late_swing(runs, args.window).items():
            spread = 100 * (s.high - s.low) / abs(s.final) if s.final else float("nan")
            print(
                f"  {key:6s} final {s.final:.3f}; lowest {s.low:.3f} at {s.low_step:,}, highest {s.high:.3f} at"
                f" {s.high_step:,} (a spread of {spread:.1f} % of the final)"
            )
        if args.curve:
            for step, mean, sd in curve(runs):
                print(f"  {step:>9,}  " + "  ".join(f"{k} {mean[k]:.3f} (sd {sd[k]:.3f})" for k in MEASURES))


if __name__ == "__main__":
    main()
