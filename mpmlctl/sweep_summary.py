"""The safety summary of a sweep (paper Fig. 4): falls and NMPC constraint violations accumulated over
the learning episodes of each cell, mean and 95% confidence interval over seeds, per learner x sigma."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import StrMethodFormatter
from pydantic import BaseModel, Field, NonNegativeInt, TypeAdapter

from mpmlctl.errors import RunError
from mpmlctl.evaluation import Cell as Stat
from mpmlctl.evaluation import cell as stat
from mpmlctl.evaluation import last_checkpoint
from mpmlctl.plotting import count_axis, save_figure
from mpmlctl.sweep import SIGMA_KEY, load_status, load_sweep, read_json

SAVE_HINT = "save it again with 'mpmlctl sweep --summary DIR --json > FILE'"


@dataclass
class GridPoint:
    profile: str
    values: dict[str, str]
    seeds_done: int
    seeds_failed: int
    falls: Stat
    violations: Stat
    steps: Stat
    per_run: dict[str, list[float]] = field(default_factory=dict)
    """The finished runs' own sums, by measure ("falls", "violations"), for tests between grid points, and
    their learning steps ("steps")."""

    @property
    def learner(self) -> str:
        return self.values.get("learner.plugin", "")

    @property
    def sigma(self) -> float:
        return float(self.values.get(SIGMA_KEY, "nan"))


def summarize(folder: Path) -> list[GridPoint]:
    manifest = load_sweep(folder)
    status = load_status(folder)
    by_profile: dict[str, list[dict[str, Any]]] = {}
    for c in manifest["cells"]:
        by_profile.setdefault(c["profile"], []).append(c)
    points = []
    for profile, cells in by_profile.items():
        falls, violations, steps, failed = [], [], [], 0
        for c in cells:
            run = folder / "runs" / profile / f"s{c['seed']}"
            if (run / "final" / "meta.json").is_file():
                rows = last_checkpoint(run, arrays=False)[0].episode_rows  # the final one, checksums verified
                falls.append(float(sum(int(r["falls"]) for r in rows)))
                violations.append(float(sum(int(r["violations"]) for r in rows)))
                steps.append(float(rows[-1]["step"]) if rows else 0.0)
            elif status.get(f"{profile}/s{c['seed']}", {}).get("state") == "failed":
                failed += 1
        values = {"learner.plugin": str(manifest["base"].get("learner", {}).get("plugin", ""))}
        values.update(dict(v.split("=", 1) for v in cells[0]["overrides"]))
        points.append(of_runs(profile, values, failed, {"falls": falls, "violations": violations, "steps": steps}))
    return points


def of_runs(profile: str, values: dict[str, str], failed: int, runs: dict[str, list[float]]) -> GridPoint:
    """A grid point from its finished runs' own sums, by measure: every statistic is derived from them."""
    falls, violations, steps = (stat(runs[m]) for m in ("falls", "violations", "steps"))
    return GridPoint(profile, values, len(runs["falls"]), failed, falls, violations, steps, runs)


Count = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _SavedRuns(BaseModel):
    falls: list[Count]
    violations: list[Count]
    steps: list[Count]


class _SavedPoint(BaseModel):
    """One grid point of ``mpmlctl sweep --summary DIR --json``, as read back."""

    profile: str
    values: dict[str, str]
    seeds_done: NonNegativeInt
    seeds_failed: NonNegativeInt
    falls: float | None
    violations: float | None
    per_run: _SavedRuns


_SAVED = TypeAdapter(list[_SavedPoint])


def load_saved(path: Path) -> list[GridPoint]:
    """The grid points of a saved summary: each run's own sums, so that the table and the figure can be made
    again after the run folders are gone. Its means must be the means of its runs, or the file was edited."""
    saved = read_json(path, _SAVED, "not a saved sweep summary", SAVE_HINT)
    points = []
    for s in saved:
        runs = s.per_run.model_dump()
        for measure, values in runs.items():
            if len(values) != s.seeds_done:
                raise RunError(
                    f"{path}: grid point '{s.profile}' has {len(values)} runs of {measure} for its"
                    f" {s.seeds_done} seeds done; {SAVE_HINT}"
                )
        point = of_runs(s.profile, s.values, s.seeds_failed, runs)
        for measure, mean in (("falls", s.falls), ("violations", s.violations)):
            if not _agrees(mean, getattr(point, measure).mean):
                raise RunError(
                    f"{path}: grid point '{s.profile}': its mean {measure} ({mean}) is not the mean of its runs"
                    f" (the file was edited); {SAVE_HINT}"
                )
        points.append(point)
    return points


def _agrees(saved: float | None, runs: float) -> bool:
    if saved is None:  # --json writes null for no data
        return math.isnan(runs)
    return math.isclose(saved, runs, rel_tol=1e-9, abs_tol=1e-9)


def figure(points: list[GridPoint], path: Path) -> Path:
    return save_figure(draw_figure(points), path)


def draw_figure(points: list[GridPoint]) -> Figure:
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
    learners = sorted({p.learner for p in points})
    for i, learner in enumerate(learners):
        shown = (p for p in points if p.learner == learner and p.seeds_done and not math.isnan(p.sigma))
        mine = sorted(shown, key=lambda p: p.sigma)  # a point without a finished seed has nothing to show
        if not mine:
            continue
        sigma = np.array([p.sigma for p in mine])
        for ax, attr in zip(axes, ("falls", "violations"), strict=True):
            cells = [getattr(p, attr) for p in mine]
            mean = np.array([c.mean for c in cells])
            half = np.nan_to_num(np.array([c.half_width for c in cells]))
            style = ("-", "--", ":", "-.")[i % 4]  # identical curves stay visible on top of each other
            ax.plot(
                sigma, mean, marker="osD^"[i % 4], linestyle=style, color=f"C{i}", label=learner.upper(), clip_on=False
            )
            ax.fill_between(sigma, np.maximum(mean - half, 0), mean + half, color=f"C{i}", alpha=0.2, linewidth=0)
    for ax, label in zip(axes, ("falls", "NMPC constraint violations"), strict=True):
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=1.0)  # 0, 13 and 50,000 violations per run all show; linear below 1
        ax.yaxis.set_major_formatter(StrMethodFormatter("{x:,.0f}"))  # counts read 0, 1, 10, 1,000, not 10^0
        ax.set_ylabel(f"{label} (count, sum over\nlearning episodes; log above 1)", fontsize=9)
        count_axis(ax)
        ax.grid(alpha=0.3, which="both")
    if axes[0].lines:
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper")
    axes[0].set_title(f"Safety during learning\n({_shown(points)})", fontsize=10)
    axes[1].set_xlabel("exploration noise σ (fraction of 10.7745 V)")
    return fig


def _shown(points: list[GridPoint]) -> str:
    """What the curves are: a confidence interval needs two seeds or more."""
    seeds = sorted({p.seeds_done for p in points if p.seeds_done > 0})
    if not seeds or seeds[-1] < 2:
        return "one seed per point: its values, no confidence interval"
    counts = str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
    one = ", no interval where there is one seed" if seeds[0] < 2 else ""
    return f"mean and 95% CI over {counts} seeds{one}{_steps(points)}"


def _steps(points: list[GridPoint]) -> str:
    """How far the runs shown had learned: the paper counts over 10^6 steps, a staged sweep fewer."""
    steps = [n for p in points for n in p.per_run.get("steps", [])]
    if not steps:
        return ""
    lo, hi = min(steps), max(steps)
    return f", {lo:,.0f} learning steps per run" if lo == hi else f", {lo:,.0f}-{hi:,.0f} learning steps per run"
