"""Which exploration noise σ a learner falls least at, and from which other σ that is told apart (Fig. 4).

Per run, the falls (or NMPC constraint violations) summed over its learning episodes, as
``mpmlctl sweep --summary`` counts them; the σ with the lowest mean over its runs; and Welch's t-test
(unequal variances) of its runs against each other σ's. Overlapping 95 % intervals do not settle
whether two means differ; the test does, at the level you choose (p below 0.05, say).

    python docs/examples/best_sigma.py sweeps/fig4-dpg --learner dpg
    python docs/examples/best_sigma.py sweeps/fig4-s025 sweeps/fig4-low --learner cal --measure violations
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import NamedTuple

from scipy import stats

from mpmlctl.sweep_summary import GridPoint, summarize


class Row(NamedTuple):
    sigma: float
    runs: int
    mean: float
    half_width: float
    p_value: float
    """Welch's t-test against the best σ (nan for the best itself, or with fewer than 2 runs on a side)."""


def compare(points: list[GridPoint], measure: str) -> list[Row]:
    """One row per σ, in σ order; the best σ is the row whose ``p_value`` is nan and whose mean is lowest."""
    finished = sorted((p for p in points if len(p.per_run.get(measure, [])) > 0), key=lambda p: p.sigma)
    if not finished:
        return []
    best = min(finished, key=lambda p: getattr(p, measure).mean)
    rows = []
    for point in finished:
        runs = point.per_run[measure]
        p_value = math.nan
        if point is not best and len(runs) > 1 and len(best.per_run[measure]) > 1:
            p_value = float(stats.ttest_ind(best.per_run[measure], runs, equal_var=False).pvalue)
        summary = getattr(point, measure)
        rows.append(Row(point.sigma, len(runs), summary.mean, summary.half_width, p_value))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="sweep folders (made by mpmlctl sweep)")
    parser.add_argument("--learner", required=True, help="learner plugin of the grid points compared")
    parser.add_argument("--measure", choices=("falls", "violations"), default="falls")
    args = parser.parse_args()
    points = [p for folder in args.folders for p in summarize(folder) if p.learner == args.learner]
    rows = compare(points, args.measure)
    if not rows:
        raise SystemExit(f"no finished run of learner '{args.learner}' in {', '.join(map(str, args.folders))}")
    best = min(rows, key=lambda r: r.mean)  # the row ``compare`` tested against
    print(f"{args.learner}, {args.measure} per run (mean ±95 % half width); Welch's t-test against σ = {best.sigma:g}")
    for r in rows:
        test = "best" if r is best else ("-" if math.isnan(r.p_value) else f"p = {r.p_value:.3g}")
        print(f"  σ = {r.sigma:<6g} {r.runs:>3} runs  {r.mean:>10,.1f} ±{r.half_width:,.1f}  {test}")


if __name__ == "__main__":
    main()
