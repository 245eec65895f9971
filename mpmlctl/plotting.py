"""The paper's figures from run folders, drawn headless with matplotlib.

- ``learning_curves.png`` (Fig. 3): L^u, L^l, E^u, E^l and squats of the recorded greedy test episodes
  against learning steps, mean and 95% band over the runs of each profile, the nominal controller dashed;
  and the knee-motor temperature where a plant heats up (the thermal study, as the paper's Fig. 6).
- ``root_height.png`` (Fig. 5): root height of a greedy episode from the sitting start after learning,
  with the setpoints and the nominal controller on each plant.
- ``knee_control.png`` (Fig. 7): the knee voltage applied after learning, its learned part (on its own
  axis), and the NMPC knee voltage on the idealized model.
- ``sample_efficiency.png``: squats against steps of plant data on a log scale, for every profile's runs,
  with horizontal lines for reference profiles that learn nothing (``mpmlctl plot --reference``).

Learning curves are the runs' records. Root height, knee control and the nominal lines need whole
trajectories, which runs do not record: they come from greedy episodes simulated on the run's plant.
A hardware run is never re-run: it has learning curves only, without a nominal line.
"""

from __future__ import annotations

import io
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from mpmlctl import atomic
from mpmlctl.episode import TRAJECTORY_COLUMNS, EpisodeResult
from mpmlctl.errors import RunError
from mpmlctl.evaluation import (
    LeftOut,
    Spec,
    ci95_half_width,
    is_hardware,
    model_label,
    resolve,
    restore_controller,
    with_results,
)
from mpmlctl.leo import params
from mpmlctl.leo.friction import NoFriction
from mpmlctl.profiles import PluginSection, Profile
from mpmlctl.runs import RunFolder, read_csv
from mpmlctl.training import POSES, build_loop

CURVES = (
    ("L_u", "$L^u$: cost from sitting\nto upper setpoint"),
    ("L_l", "$L^l$: cost from standing\nto lower setpoint"),
    ("E_u", "$E^u$: mismatch (rad) from\nsitting to upper setpoint"),
    ("E_l", "$E^l$: mismatch (rad) from\nstanding to lower setpoint"),
    ("squats", "squats per episode\n(mean of the pair)"),
)
TEMPERATURE = ("temperature", "knee-motor temperature\n(°C, mean over the episode)")
"""The panel added where a run's plant heats up (the thermal study, Fig. 6)."""
PAIRED = ("squats", "temperature")
"""Panels that show the mean of each test pair."""
COUNTS = ("squats",)
"""Panels that count: their axes start at 0."""
COLUMN = {name: i for i, name in enumerate(TRAJECTORY_COLUMNS)}
NOMINAL_STYLES = ("--", "-.", (0, (1, 1)), (0, (5, 1, 1, 1, 1, 1)))
"""One line style per plant for the nominal controller (black), dotted grey is taken by the setpoints."""


@dataclass(frozen=True)
class PlotRun:
    path: Path
    profile: Profile
    hardware: bool
    unfinished_at: int | None = None
    """For a run without a final checkpoint: the learning steps of its last recorded test."""

    @property
    def name(self) -> str:
        return self.profile.name


def read_runs(paths: list[Path]) -> tuple[list[PlotRun], LeftOut]:
    """The runs to draw, and those left out: dry runs and runs not tested yet have no results."""
    kept, left = with_results([Spec("run", str(path)) for path in paths])
    runs = []
    for spec in kept:
        path = Path(spec.target)
        profile = RunFolder(path).profile()
        runs.append(PlotRun(path, profile, is_hardware(profile), _unfinished_at(path)))
    return runs, left


def _unfinished_at(path: Path) -> int | None:
    if (path / "final").is_dir():
        return None
    metrics = path / "metrics.csv"
    rows = read_csv(metrics) if metrics.is_file() else []
    return int(rows[-1]["step"]) if rows else 0


def _greedy(
    profile: Profile,
    learner_state: dict[str, np.ndarray] | None,
    pose: int,
    controller_state: dict[str, np.ndarray] | None = None,
) -> EpisodeResult:
    """A greedy episode; ``controller_state`` is restored only into a controller that learns."""
    if is_hardware(profile):  # callers leave hardware out; this keeps a figure from ever moving a robot
        raise RunError(f"profile '{profile.name}' runs on a robot; figures never re-run hardware")
    loop = build_loop(profile)
    try:
        if loop.learner is not None and learner_state is not None:
            loop.learner.restore(learner_state)
        restore_controller(loop, controller_state)
        return loop.episode(pose, rng=None, learn=False, record=True)
    finally:
        loop.plant.close()


def nominal_profile(profile: Profile, idealized: bool = False) -> Profile:
    """The same setting with the learner removed (and, if ``idealized``, a frictionless ``ideal`` plant)."""
    update: dict[str, object] = {"learner": None}
    if idealized:
        plant_cls = type(profile.plant.config) if profile.plant.plugin == "ideal" else None
        from mpmlctl.registry import load_plugin

        config = (plant_cls or load_plugin("plants", "ideal").Config)(friction=NoFriction())
        update["plant"] = PluginSection(plugin="ideal", config=config)
    return profile.model_copy(update=update)


def plant_label(profile: Profile) -> str:
    return f"{profile.plant.plugin} plant, {model_label(profile)} model"


def _value(row: dict[str, str], key: str) -> float:
    """A metrics.csv cell; NaN where a run recorded before the column existed has none."""
    return float(row.get(key) or "nan")


def _series(rows: list[dict[str, str]], key: str, pose: str) -> tuple[np.ndarray, np.ndarray]:
    picked = [r for r in rows if r["pose"] == pose] if key[-2:] in ("_u", "_l") else rows[::2]
    if key in PAIRED:
        pairs = [rows[i : i + 2] for i in range(0, len(rows) - 1, 2)]
        return (
            np.array([float(p[0]["step"]) for p in pairs]),
            np.array([np.mean([_value(r, key) for r in p]) for p in pairs]),
        )
    return np.array([float(r["step"]) for r in picked]), np.array([_value(r, key) for r in picked])


def _heats_up(rows: list[dict[str, str]]) -> bool:
    """Whether a run's test episodes saw the knee motors away from the ambient temperature."""
    temperatures = np.array([_value(r, "temperature") for r in rows])
    recorded = temperatures[np.isfinite(temperatures)]
    return bool(np.any(np.abs(recorded - params.AMBIENT_TEMPERATURE) > 1e-9))


def _latest_at_common_steps(series: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Runs test at different steps when their episodes end early (a fall, a switch): at every test
    step of any run, from the latest first test to the earliest last test, each run counts with its
    latest test value (one row per run). Runs that test at the same steps keep exactly their values."""
    steps = np.unique(np.concatenate([s[0] for s in series]))
    steps = steps[(steps >= max(s[0][0] for s in series)) & (steps <= min(s[0][-1] for s in series))]
    return steps, np.array([s[1][np.searchsorted(s[0], steps, side="right") - 1] for s in series])


def _band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = values.mean(axis=0)
    if values.shape[0] < 2:
        return mean, np.zeros_like(mean)
    return mean, np.array([ci95_half_width(column) for column in values.T])


def draw_learning_curves(runs: list[PlotRun]) -> Figure | None:
    """Fig. 3 from the runs' metrics.csv; None if no run has a test episode yet."""
    groups: dict[str, list[list[dict[str, str]]]] = defaultdict(list)
    profiles: dict[str, PlotRun] = {}
    for run in runs:
        rows = read_csv(run.path / "metrics.csv")
        if len(rows) >= 2:
            groups[run.name].append(rows)
            profiles.setdefault(run.name, run)
    if not groups:
        return None
    thermal = any(_heats_up(rows) for members in groups.values() for rows in members)
    curves = (*CURVES, TEMPERATURE) if thermal else CURVES
    fig, axes = plt.subplots(len(curves), 1, figsize=(9, 2.1 * len(curves)), sharex=True, layout="constrained")
    for index, (name, members) in enumerate(sorted(groups.items())):
        color = f"C{index}"
        first = profiles[name]
        nominal = None if first.hardware else [_greedy(nominal_profile(first.profile), None, pose) for pose in POSES]
        for ax, (key, _) in zip(axes, curves, strict=True):
            pose = "standing" if key.endswith("_l") else "sitting"
            steps, values = _latest_at_common_steps([_series(rows, key, pose) for rows in members])
            mean, half = _band(values)
            runs_text = "1 run" if len(members) == 1 else f"{len(members)} runs"
            marker = "o" if len(steps) == 1 else None  # a single test pair is a point, not a line
            ax.plot(steps, mean, color=color, marker=marker, clip_on=False, label=f"{name} ({runs_text})")
            ax.fill_between(steps, np.maximum(mean - half, 0.0), mean + half, color=color, alpha=0.25, linewidth=0)
            if nominal is not None and key != "temperature":  # a fresh plant is at ambient: no reference
                ref = {
                    "L_u": nominal[0].cost_to_switch,
                    "L_l": nominal[1].cost_to_switch,
                    "E_u": nominal[0].mismatch_to_switch,
                    "E_l": nominal[1].mismatch_to_switch,
                    "squats": (nominal[0].squats + nominal[1].squats) / 2,
                }[key]
                ax.axhline(ref, color=color, linestyle="--", linewidth=1)
    for ax, (key, label) in zip(axes, curves, strict=True):
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
        if key in COUNTS:
            count_axis(ax)
    handles = axes[0].get_legend_handles_labels()
    fig.legend(*handles, loc="outside lower center", ncols=min(len(handles[0]), 3), fontsize=8)
    fig.suptitle(
        "Greedy test episodes: mean over runs, band 95% CI where a profile has 2+ runs\n"
        "(dashed: nominal controller alone on the same plant; none for hardware runs)",
        fontsize=10,
    )
    axes[-1].set_xlabel("learning steps")
    return fig


ROOT_HEIGHT_LINES = 4
"""Fig. 5 draws this many runs, or one per profile where there are more profiles."""


def root_height_runs(runs: list[PlotRun]) -> list[PlotRun]:
    """The simulated runs Fig. 5 draws: the first run of every profile, then their second runs."""
    by_profile: dict[str, list[PlotRun]] = defaultdict(list)
    for run in runs:
        if not run.hardware:
            by_profile[run.name].append(run)
    shown = [run for rank in range(2) for _, group in sorted(by_profile.items()) for run in group[rank : rank + 1]]
    return shown[: max(ROOT_HEIGHT_LINES, len(by_profile))]


def draw_root_height(runs: list[PlotRun]) -> Figure | None:
    """Fig. 5 (see ``root_height_runs``); None if every run is on hardware."""
    shown = root_height_runs(runs)
    if not shown:
        return None
    fig, ax = plt.subplots(figsize=(10, 3.8), layout="constrained")
    plants: dict[str, Profile] = {}
    for i, run in enumerate(shown):
        source = resolve(Spec("run", str(run.path)))
        traj = np.array(_greedy(source.profile, source.learner_state, 0, source.controller_state).trajectory or [])
        ax.plot(traj[:, COLUMN["time"]], traj[:, COLUMN["h"]], color=f"C{i}", label=f"{run.name} {run.path.name}")
        plants.setdefault(run.profile.plant.model_dump_json(), run.profile)
    for style, profile in zip(NOMINAL_STYLES, plants.values(), strict=False):
        base = np.array(_greedy(nominal_profile(profile), None, 0).trajectory or [])
        label = f"nominal controller ({plant_label(profile)})"
        ax.plot(base[:, COLUMN["time"]], base[:, COLUMN["h"]], color="k", linestyle=style, linewidth=1, label=label)
    task = shown[0].profile.task
    for h in (task.h_low, task.h_high):
        ax.axhline(h, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("root height h (m)")
    ax.set_title("Root height after learning, greedy episode from the sitting start (dotted: setpoints)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.grid(alpha=0.3)
    return fig


def draw_knee_control(runs: list[PlotRun]) -> Figure | None:
    """Fig. 7, one panel per profile (its first simulated run); None if every run is on hardware."""
    firsts: dict[str, PlotRun] = {}
    for run in runs:
        if not run.hardware:
            firsts.setdefault(run.name, run)
    if not firsts:
        return None
    fig, axes = plt.subplots(
        len(firsts), 1, figsize=(10, 3.2 * len(firsts)), sharex=True, squeeze=False, layout="constrained"
    )
    for ax, (name, run) in zip(axes[:, 0], sorted(firsts.items()), strict=True):
        source = resolve(Spec("run", str(run.path)))
        learned = np.array(_greedy(source.profile, source.learner_state, 0, source.controller_state).trajectory or [])
        ideal = np.array(_greedy(nominal_profile(source.profile, idealized=True), None, 0).trajectory or [])
        time = learned[:, COLUMN["time"]]
        ax.plot(time, learned[:, COLUMN["u_knee"]], color="C0", label="applied knee voltage (left axis)")
        ax.plot(
            ideal[:, COLUMN["time"]],
            ideal[:, COLUMN["u_nmpc_knee"]],
            "k--",
            linewidth=1,
            label="NMPC on the idealized model (left axis)",
        )
        ax.set_title(f"{name} ({run.path.name})", fontsize=9)
        ax.set_ylabel("knee voltage (V)")
        ax.grid(alpha=0.3)
        # the compensation is a few tenths of a volt at most: on the 0-5 V scale it would be a flat line
        compensation = learned[:, COLUMN["u_rl_knee"]]
        right = ax.twinx()
        right.plot(time, compensation, color="C1", label="learned compensation (right axis)")
        limit = 1.1 * max(float(np.abs(compensation).max(initial=0.0)), 1e-3)
        right.set_ylim(-limit, limit)
        right.set_ylabel("learned compensation (V)", color="C1")
        right.tick_params(axis="y", colors="C1")
    (left_handles, left_labels), (right_handles, right_labels) = (a.get_legend_handles_labels() for a in (ax, right))
    fig.legend(
        left_handles + right_handles, left_labels + right_labels, loc="outside lower center", ncols=3, fontsize=8
    )
    fig.suptitle("Knee control after learning, greedy episode from the sitting start", fontsize=10)
    axes[-1, 0].set_xlabel("time (s)")
    return fig


def draw_sample_efficiency(runs: list[PlotRun], references: list[Profile]) -> Figure | None:
    """Squats against steps of plant data (log scale), mean and 95% band over each profile's runs, and a
    horizontal line for each reference profile (greedy episodes of a controller that learns nothing)."""
    groups: dict[str, list[list[dict[str, str]]]] = defaultdict(list)
    for run in runs:
        rows = read_csv(run.path / "metrics.csv")
        if len(rows) >= 2:
            groups[run.name].append(rows)
    if not groups:
        return None
    fig, ax = plt.subplots(figsize=(10, 4.2), layout="constrained")
    for index, (name, members) in enumerate(sorted(groups.items())):
        steps, values = _latest_at_common_steps([_series(rows, "squats", "sitting") for rows in members])
        mean, half = _band(values)
        runs_text = "1 run" if len(members) == 1 else f"{len(members)} runs"
        ax.plot(steps, mean, color=f"C{index}", marker="o" if len(steps) == 1 else None, label=f"{name} ({runs_text})")
        ax.fill_between(steps, np.maximum(mean - half, 0.0), mean + half, color=f"C{index}", alpha=0.25, linewidth=0)
    for style, profile in zip(NOMINAL_STYLES * 4, references, strict=False):
        squats = float(np.mean([_greedy(profile, None, pose).squats for pose in POSES]))
        ax.axhline(squats, color="k", linestyle=style, linewidth=1, label=f"{profile.name} (learns nothing)")
    ax.set_xscale("log")
    ax.set_xlabel("steps of plant data (learning steps; 10^5 steps = 50 min on the robot)")
    ax.set_ylabel("squats per episode\n(mean of the greedy pair)")
    count_axis(ax)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title("Sample efficiency: greedy test pairs, mean over runs, band 95% CI", fontsize=10)
    return fig


FIGURES = {
    "learning_curves.png": (draw_learning_curves, "no run has a test pair yet"),
    "root_height.png": (draw_root_height, "every run is on hardware, and figures never re-run hardware"),
    "knee_control.png": (draw_knee_control, "every run is on hardware, and figures never re-run hardware"),
}
"""File name: how to draw it, and why it is not drawn when the drawing gives None."""


def count_axis(ax: Any) -> None:
    """A count never goes below 0, and all-zero counts still get a readable 0-1 scale."""
    ax.set_ylim(0.0, max(ax.get_ylim()[1], 1.0))


def save_figure(fig: Any, path: Path) -> Path:
    """Write a PNG whole or not at all: an interrupt or a full disk leaves the figure that was there."""
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=120)
    finally:
        plt.close(fig)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(path, buffer.getvalue())
    except OSError as exc:
        raise RunError(
            f"cannot write the figure '{path}' ({exc.strerror}); free some space or choose another folder"
        ) from None
    return path
