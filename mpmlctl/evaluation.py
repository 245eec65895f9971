"""Greedy test episodes of runs, policy files or profiles, aggregated into the paper's Table I.

L^u / E^u: cost / mismatch summed from the sitting start until the first switch (to the upper
setpoint); L^l / E^l: the same from the standing start. A setpoint never reached sums the whole
episode, and the table marks it. RMSE: the root mean square of q(t+1) - q_hat(t+1) over the episode's
transitions and the four joint angles, q_hat one idealized step under the NMPC action.
"""

from __future__ import annotations

import csv
import math
import multiprocessing
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.contracts import State
from mpmlctl.episode import TRAJECTORY_COLUMNS, EpisodeResult
from mpmlctl.errors import RunError
from mpmlctl.policy_file import Policy, install_policy, read_policy
from mpmlctl.profiles import Profile, load_profile
from mpmlctl.runs import RunFolder, load_checkpoint
from mpmlctl.training import POSE_NAMES, POSES, build_loop

LEARNER_PREFIX = "learner."


@dataclass(frozen=True)
class Spec:
    """What to evaluate, in a form that crosses process boundaries: a run folder, a policy or a profile."""

    kind: str
    target: str
    overrides: tuple[str, ...] = ()


@dataclass
class Evaluated:
    label: str
    profile: str
    model: str
    method: str
    episodes: list[EpisodeResult]

    def per_pose(self, pose: int) -> list[EpisodeResult]:
        return [e for e in self.episodes if e.pose == pose]

    def value(self, key: str) -> float:
        """One run's figure: the mean over its episodes (of the matching start pose for L and E)."""
        up, low = self.per_pose(0), self.per_pose(1)
        pick = {
            "L_u": [e.cost_to_switch for e in up],
            "L_l": [e.cost_to_switch for e in low],
            "E_u": [e.mismatch_to_switch for e in up],
            "E_l": [e.mismatch_to_switch for e in low],
            "squats": [e.squats for e in self.episodes],
            "rmse": [e.rmse for e in self.episodes],
            "falls": [float(e.falls) for e in self.episodes],
            "violations": [float(e.violations) for e in self.episodes],
        }[key]
        return float(np.mean(pick)) if pick else math.nan

    def unreached(self, pose: int) -> bool:
        return any(not e.reached for e in self.per_pose(pose))


def model_label(profile: Profile) -> str:
    if profile.plant.plugin == "dynamixel":
        return "real robot"
    friction = getattr(profile.plant.config, "friction", None)
    kind = getattr(friction, "kind", None)
    return {"none": "idealized", "coulomb": "realistic", "thermal": "thermal"}.get(str(kind), profile.plant.plugin)


def method_label(profile: Profile) -> str:
    if profile.learner is None:
        return profile.controller.plugin.upper() if profile.controller else "none"
    name = profile.learner.plugin
    if name == "cal":
        return f"CAL γ={getattr(profile.learner.config, 'gamma', '?')}"
    return name.upper() if name in ("mpml", "dpg") else name


def spec_for_path(path: Path) -> Spec:
    if (path / "run.json").is_file():
        return Spec("run", str(path))
    if path.is_file():
        return Spec("policy", str(path))
    if path.is_dir():
        raise RunError(
            f"'{path}' is neither a run folder (no run.json) nor a policy file; give one made by"
            " 'mpmlctl train' or 'mpmlctl export'"
        )
    raise RunError(f"'{path}' does not exist; give a run folder, a policy file or --profile NAME")


def runs_under(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("run.json")) if root.is_dir() else []


@dataclass(frozen=True)
class Source:
    """What a Spec stands for once read: a profile and, for runs and policies, what the learner knows."""

    label: str
    profile: Profile
    learner_state: State | None = None
    policy: Policy | None = None


def resolve(spec: Spec) -> Source:
    if spec.kind == "run":
        path = Path(spec.target)
        run = RunFolder(path)
        ckpt = load_checkpoint(path / "final") if (path / "final").is_dir() else run.latest_checkpoint()
        if ckpt is None or not ckpt.metrics:
            raise RunError(f"run '{path}' has no completed test episode yet; train it longer (or resume it) first")
        learner = {k[len(LEARNER_PREFIX) :]: v for k, v in ckpt.arrays.items() if k.startswith(LEARNER_PREFIX)}
        return Source(spec.target, run.profile(), learner_state=learner)
    if spec.kind == "policy":
        policy = read_policy(Path(spec.target))
        return Source(spec.target, policy.profile, policy=policy)
    profile = load_profile(spec.target, spec.overrides)
    return Source(profile.name, profile)


def evaluate(spec: Spec, episodes: int = 1, save_dir: str | None = None) -> Evaluated:
    """Greedy episodes (``episodes`` from each start pose): no exploration, no learning."""
    source = resolve(spec)
    profile = source.profile
    loop = build_loop(profile)
    try:
        if loop.learner is not None:
            if source.policy is not None:
                install_policy(loop.learner, source.policy)
            elif source.learner_state is not None:
                loop.learner.restore(source.learner_state)
        results = [
            loop.episode(pose, rng=None, learn=False, record=save_dir is not None)
            for _ in range(episodes)
            for pose in POSES
        ]
    finally:
        loop.plant.close()
    if save_dir is not None:
        save_trajectories(Path(save_dir), source.label, results)
    for r in results:
        r.trajectory = None
    return Evaluated(source.label, profile.name, model_label(profile), method_label(profile), results)


def save_trajectories(folder: Path, label: str, results: list[EpisodeResult]) -> None:
    target = folder / re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")
    target.mkdir(parents=True, exist_ok=True)
    counts = dict.fromkeys(POSES, 0)
    for r in results:
        path = target / f"{POSE_NAMES[r.pose]}-{counts[r.pose]}.csv"
        counts[r.pose] += 1
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(TRAJECTORY_COLUMNS)
            writer.writerows(r.trajectory or [])


def evaluate_all(specs: list[Spec], episodes: int, save_dir: str | None, jobs: int) -> list[Evaluated]:
    """Evaluate independent sources, in parallel processes when ``jobs`` > 1 (never with a real robot)."""
    if jobs <= 1 or len(specs) <= 1 or any(_on_hardware(s) for s in specs):
        return [evaluate(s, episodes, save_dir) for s in specs]
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(specs)), mp_context=context) as pool:
        return list(pool.map(evaluate, specs, [episodes] * len(specs), [save_dir] * len(specs)))


def _on_hardware(spec: Spec) -> bool:
    """A real-time plant has one robot and one port: its episodes must not run in parallel."""
    from mpmlctl.registry import load_plugin

    profile = RunFolder(Path(spec.target)).profile() if spec.kind == "run" else resolve(spec).profile
    return bool(getattr(load_plugin("plants", profile.plant.plugin), "realtime", False))


@dataclass
class Cell:
    mean: float
    half_width: float
    """Half width of the 95% confidence interval (t-distribution); nan for a single run."""
    unreached: bool = False


COLUMNS = ("L_u", "L_l", "squats", "E_u", "E_l", "rmse", "falls", "violations")


def cell(values: list[float], unreached: bool = False) -> Cell:
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=float)
    if arr.size == 0:
        return Cell(math.nan, math.nan, unreached)
    if arr.size == 1:
        return Cell(float(arr[0]), math.nan, unreached)
    return Cell(float(arr.mean()), ci95_half_width(arr), unreached)


def ci95_half_width(samples: np.ndarray) -> float:
    """Half width of the 95% confidence interval of the mean (t-distribution), for two or more samples."""
    from scipy import stats  # imported here: it costs a second at start-up

    return float(stats.t.ppf(0.975, samples.size - 1) * samples.std(ddof=1) / math.sqrt(samples.size))


@dataclass
class TableRow:
    model: str
    method: str
    profile: str
    runs: int
    cells: dict[str, Cell]


MODEL_ORDER = ("idealized", "realistic", "thermal", "real robot")
METHOD_ORDER = ("NMPC", "CAL γ=0.97", "MPML", "CAL γ=0.99", "DPG")


def table(evaluated: list[Evaluated]) -> list[TableRow]:
    """One row per profile; cells are mean and 95% CI over its runs."""
    groups: dict[tuple[str, str, str], list[Evaluated]] = {}
    for e in evaluated:
        groups.setdefault((e.model, e.method, e.profile), []).append(e)
    rows = []
    for (model, method, profile), members in groups.items():
        cells = {key: cell([m.value(key) for m in members]) for key in COLUMNS}
        cells["L_u"].unreached = any(m.unreached(0) for m in members)
        cells["L_l"].unreached = any(m.unreached(1) for m in members)
        cells["E_u"].unreached, cells["E_l"].unreached = cells["L_u"].unreached, cells["L_l"].unreached
        rows.append(TableRow(model, method, profile, len(members), cells))

    def order(row: TableRow) -> tuple[int, int, str]:
        m = MODEL_ORDER.index(row.model) if row.model in MODEL_ORDER else len(MODEL_ORDER)
        k = METHOD_ORDER.index(row.method) if row.method in METHOD_ORDER else len(METHOD_ORDER)
        return m, k, row.profile

    return sorted(rows, key=order)


def row_dict(row: TableRow) -> dict[str, Any]:
    out: dict[str, Any] = {"model": row.model, "method": row.method, "profile": row.profile, "runs": row.runs}
    for key, c in row.cells.items():
        out[key] = None if math.isnan(c.mean) else c.mean
        out[f"{key}_ci95"] = None if math.isnan(c.half_width) else c.half_width
        if key in ("L_u", "L_l"):
            out[f"{key}_reached"] = not c.unreached
    return out
