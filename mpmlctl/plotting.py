"""The paper's figures from run folders, drawn headless with matplotlib.

- ``learning_curves.png`` (Fig. 3): L^u, L^l, E^u, E^l and squats of the greedy test episodes against
  learning steps, mean and 95% band over the runs of each profile, the nominal controller dashed.
- ``root_height.png`` (Fig. 5): root height of a greedy episode from the sitting start after learning,
  with the setpoints.
- ``knee_control.png`` (Fig. 7): the knee voltage applied after learning, its learned part, and the
  NMPC knee voltage on the idealized model.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpmlctl.episode import TRAJECTORY_COLUMNS, EpisodeResult
from mpmlctl.evaluation import Spec, ci95_half_width, resolve
from mpmlctl.leo.friction import NoFriction
from mpmlctl.profiles import PluginSection, Profile
from mpmlctl.runs import RunFolder, read_csv
from mpmlctl.training import build_loop

CURVES = (("L_u", "$L^u$"), ("L_l", "$L^l$"), ("E_u", "$E^u$"), ("E_l", "$E^l$"), ("squats", "squats"))
COLUMN = {name: i for i, name in enumerate(TRAJECTORY_COLUMNS)}


def _greedy(profile: Profile, learner_state: dict[str, np.ndarray] | None, pose: int) -> EpisodeResult:
    loop = build_loop(profile)
    try:
        if loop.learner is not None and learner_state is not None:
            loop.learner.restore(learner_state)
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


def _series(rows: list[dict[str, str]], key: str, pose: str) -> tuple[np.ndarray, np.ndarray]:
    picked = [r for r in rows if r["pose"] == pose] if key[-2:] in ("_u", "_l") else rows[::2]
    if key == "squats":
        pairs = [rows[i : i + 2] for i in range(0, len(rows) - 1, 2)]
        return (
            np.array([float(p[0]["step"]) for p in pairs]),
            np.array([np.mean([float(r["squats"]) for r in p]) for p in pairs]),
        )
    return np.array([float(r["step"]) for r in picked]), np.array([float(r[key]) for r in picked])


def _band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = values.mean(axis=0)
    if values.shape[0] < 2:
        return mean, np.zeros_like(mean)
    return mean, np.array([ci95_half_width(column) for column in values.T])


def learning_curves(runs: list[Path], out: Path) -> Path:
    groups: dict[str, list[list[dict[str, str]]]] = defaultdict(list)
    profiles: dict[str, Profile] = {}
    for run in runs:
        rows = read_csv(run / "metrics.csv")
        if rows:
            name = str(RunFolder(run).info()["profile"])
            groups[name].append(rows)
            profiles.setdefault(name, RunFolder(run).profile())
    fig, axes = plt.subplots(len(CURVES), 1, figsize=(7, 2.1 * len(CURVES)), sharex=True)
    for index, (name, members) in enumerate(sorted(groups.items())):
        color = f"C{index}"
        nominal = [_greedy(nominal_profile(profiles[name]), None, pose) for pose in (0, 1)]
        for ax, (key, label) in zip(axes, CURVES, strict=True):
            pose = "standing" if key.endswith("_l") else "sitting"
            series = [_series(rows, key, pose) for rows in members]
            n = min(len(s[0]) for s in series)
            steps = series[0][0][:n]
            mean, half = _band(np.array([s[1][:n] for s in series]))
            runs_text = "1 run" if len(members) == 1 else f"{len(members)} runs"
            ax.plot(steps, mean, color=color, label=f"{name} ({runs_text})")
            ax.fill_between(steps, np.maximum(mean - half, 0.0), mean + half, color=color, alpha=0.25, linewidth=0)
            ref = {
                "L_u": nominal[0].cost_to_switch,
                "L_l": nominal[1].cost_to_switch,
                "E_u": nominal[0].mismatch_to_switch,
                "E_l": nominal[1].mismatch_to_switch,
                "squats": (nominal[0].squats + nominal[1].squats) / 2,
            }[key]
            ax.axhline(ref, color=color, linestyle="--", linewidth=1)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title("Greedy test episodes (dashed: nominal controller alone)")
    axes[-1].set_xlabel("learning steps")
    return _save(fig, out / "learning_curves.png")


def root_height(runs: list[Path], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    first = RunFolder(runs[0]).profile()
    base = _greedy(nominal_profile(first), None, 0).trajectory or []
    by_profile: dict[str, list[Path]] = defaultdict(list)
    for run in runs:
        by_profile[str(RunFolder(run).info()["profile"])].append(run)
    shown = [run for rank in range(2) for _, group in sorted(by_profile.items()) for run in group[rank : rank + 1]]
    for i, run in enumerate(shown[:4]):  # the first run of every profile, then their second runs
        source = resolve(Spec("run", str(run)))
        profile, state = source.profile, source.learner_state
        traj = np.array(_greedy(profile, state, 0).trajectory or [])
        ax.plot(traj[:, COLUMN["time"]], traj[:, COLUMN["h"]], color=f"C{i}", label=f"{profile.name} {run.name}")
    base_arr = np.array(base)
    ax.plot(base_arr[:, COLUMN["time"]], base_arr[:, COLUMN["h"]], "k--", linewidth=1, label="nominal controller")
    for h in (first.task.h_low, first.task.h_high):
        ax.axhline(h, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("root height h (m)")
    ax.set_title("Root height after learning, greedy episode from the sitting start (dotted: setpoints)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out / "root_height.png")


def knee_control(runs: list[Path], out: Path) -> Path:
    """One panel per profile (its first run): applied knee voltage, its learned part, and idealized NMPC."""
    firsts: dict[str, Path] = {}
    for run in runs:
        firsts.setdefault(str(RunFolder(run).info()["profile"]), run)
    fig, axes = plt.subplots(len(firsts), 1, figsize=(8, 3.2 * len(firsts)), sharex=True, squeeze=False)
    for ax, (name, run) in zip(axes[:, 0], sorted(firsts.items()), strict=True):
        source = resolve(Spec("run", str(run)))
        profile, state = source.profile, source.learner_state
        learned = np.array(_greedy(profile, state, 0).trajectory or [])
        ideal = np.array(_greedy(nominal_profile(profile, idealized=True), None, 0).trajectory or [])
        ax.plot(learned[:, COLUMN["time"]], learned[:, COLUMN["u_knee"]], label=f"{name}: applied knee voltage")
        ax.plot(learned[:, COLUMN["time"]], learned[:, COLUMN["u_rl_knee"]], label="learned compensation")
        ax.plot(
            ideal[:, COLUMN["time"]],
            ideal[:, COLUMN["u_nmpc_knee"]],
            "k--",
            linewidth=1,
            label="NMPC on the idealized model",
        )
        ax.set_ylabel("knee voltage (V)")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("Knee control after learning, greedy episode from the sitting start")
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, out / "knee_control.png")


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
