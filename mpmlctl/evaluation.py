"""Greedy test episodes of runs, policy files or profiles, aggregated into the paper's Table I.

A run is shown by default as its record: the last greedy test pair of its final (or newest) checkpoint,
read back without building a plant. A run without a final checkpoint (still training, or stopped) is
marked unfinished, with the learning steps of the checkpoint shown. ``rerun`` runs those greedy
episodes again on the run's plant; a hardware plant (``dynamixel``, or any plant class with
``realtime = True``) only for a target the user named with ``hardware`` (``--rerun-hardware``). Dry
runs of hardware have no results and are left out.

L^u / E^u: cost / mismatch summed from the sitting start until the first switch (to the upper
setpoint); L^l / E^l: the same from the standing start. A setpoint never reached sums the whole
episode, and the table marks it. RMSE: the root mean square of q(t+1) - q_hat(t+1) over the episode's
transitions and the four joint angles, q_hat one idealized step under the NMPC action.
"""

from __future__ import annotations

import csv
import io
import math
import multiprocessing
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.atomic import visible_files, write_text
from mpmlctl.contracts import State
from mpmlctl.episode import TRAJECTORY_COLUMNS, EpisodeResult, Loop
from mpmlctl.errors import RunError
from mpmlctl.policy_file import Policy, install_policy, read_policy
from mpmlctl.profiles import Profile, load_profile
from mpmlctl.registry import load_plugin
from mpmlctl.runs import Checkpoint, RunFolder, load_checkpoint
from mpmlctl.training import POSE_NAMES, POSES, build_loop

LEARNER_PREFIX = "learner."
CONTROLLER_PREFIX = "controller."


@dataclass(frozen=True)
class Spec:
    """What to evaluate, in a form that crosses process boundaries: a run folder, a policy or a profile."""

    kind: str
    target: str
    overrides: tuple[str, ...] = ()
    rerun: bool = False
    """For a run: run its greedy episodes again instead of reading its recorded test pair."""
    hardware: bool = False
    """The user named this target with --rerun-hardware: its episodes may run on a robot."""


@dataclass(frozen=True)
class TestEpisode:
    """What Table I needs of one greedy test episode, run now or read back from a run's metrics.csv."""

    pose: int
    switches: int
    cost_to_switch: float
    mismatch_to_switch: float
    reached: bool
    rmse: float
    falls: int
    violations: int
    fallbacks: int
    switch_times: list[float] | None = None
    """Seconds from the start; metrics.csv does not record them (None for a recorded episode)."""

    @property
    def squats(self) -> float:
        return self.switches / 2.0

    @classmethod
    def from_result(cls, r: EpisodeResult) -> TestEpisode:
        return cls(
            r.pose, r.switches, r.cost_to_switch, r.mismatch_to_switch, r.reached, r.rmse, r.falls, r.violations,
            r.fallbacks, list(r.switch_times),
        )  # fmt: skip

    @classmethod
    def from_metrics(cls, row: dict[str, Any]) -> TestEpisode:
        """A row of metrics.csv (see ``training.metric_row``); floats there are written exactly (repr)."""
        pose = POSE_NAMES.index(str(row["pose"]))
        suffix = "_u" if pose == 0 else "_l"
        return cls(
            pose, int(row["switches"]), float(row["L" + suffix]), float(row["E" + suffix]), bool(int(row["reached"])),
            float(row["rmse"]), int(row["falls"]), int(row["violations"]), int(row["fallbacks"]),
        )  # fmt: skip


@dataclass
class Evaluated:
    label: str
    profile: str
    model: str
    method: str
    episodes: list[TestEpisode]
    recorded: bool = False
    """The episodes were read from the run's record, not run now."""
    history: bool = False
    """A run's learning history is known (its recorded test pairs): ``learned_at`` means something."""
    learned_at: int | None = None
    """Learning steps at the run's first recorded test pair with ``LEARNED_SQUATS`` in both episodes."""
    unfinished_at: int | None = None
    """A run with no final checkpoint yet: the learning steps of the newest one, which is shown."""

    def per_pose(self, pose: int) -> list[TestEpisode]:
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


LEARNED_SQUATS = 3.0
"""The task done: 3 squats (6 switches) in a 15 s episode from either start pose, as in the paper."""


def steps_to_learn(metrics: list[dict[str, Any]]) -> int | None:
    """Learning steps at the first recorded test pair in which both greedy episodes make ``LEARNED_SQUATS``."""
    for first, second in zip(metrics[::2], metrics[1::2], strict=False):
        if min(int(first["switches"]), int(second["switches"])) / 2.0 >= LEARNED_SQUATS:
            return int(first["step"])
    return None


def model_label(profile: Profile) -> str:
    if profile.plant.plugin == "dynamixel":
        return "real robot"
    friction = getattr(profile.plant.config, "friction", None)
    kind = getattr(friction, "kind", None)
    return {"none": "idealized", "coulomb": "realistic", "thermal": "thermal"}.get(str(kind), profile.plant.plugin)


def method_label(profile: Profile) -> str:
    """CAL γ=0.97, MPML, NMPC, ...; a controller's ``variant`` (its Config's, if any) in parentheses."""
    variant = str(getattr(profile.controller.config, "variant", "")) if profile.controller else ""
    if profile.learner is None:
        name = profile.controller.plugin.upper() if profile.controller else "none"
        return f"{name} ({variant})" if variant else name
    name = profile.learner.plugin
    if name == "cal":
        label = f"CAL γ={getattr(profile.learner.config, 'gamma', '?')}"
    else:
        label = name.upper() if name in ("mpml", "dpg") else name
    return f"{label} (NMPC: {variant})" if variant else label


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
    """Run folders under ``root``, also while a sweep creates runs there (staged in dot folders)."""
    return sorted(p.parent for p in visible_files(root) if p.name == "run.json")


def is_hardware(profile: Profile) -> bool:
    """A plant that moves a real robot: the ``dynamixel`` plugin, or any plant class saying ``realtime = True``."""
    plugin = profile.plant.plugin
    return plugin == "dynamixel" or getattr(load_plugin("plants", plugin), "realtime", False) is True


def is_dry_run(run: RunFolder, profile: Profile) -> bool:
    """Marked in run.json by ``train --dry-run``, or set in the run's profile: torque stayed off, no results."""
    return run.info().get("dry_run") is True or getattr(profile.plant.config, "dry_run", False) is True


LeftOut = dict[str, list[str]]
"""Runs with nothing to show, by path, under why: ``dry`` and ``untested`` (see ``why_no_results``)."""


def why_no_results(run: RunFolder, profile: Profile) -> str | None:
    """``dry``: a dry run, torque stayed off; ``untested``: training has not reached its first test
    episode yet (a sweep's cell that just started); None: the run has results. A damaged newest
    checkpoint is an error here, as in ``last_checkpoint``."""
    if is_dry_run(run, profile):
        return "dry"
    if (run.path / "final").is_dir():
        return None
    newest = run.latest_checkpoint(arrays=False)
    return "untested" if newest is None or not newest.metrics else None


def with_results(specs: list[Spec]) -> tuple[list[Spec], LeftOut]:
    """The specs to tabulate, and the runs left out."""
    kept: list[Spec] = []
    left: LeftOut = {"dry": [], "untested": []}
    for spec in specs:
        run = RunFolder(Path(spec.target))
        why = why_no_results(run, run.profile()) if spec.kind == "run" else None
        if why is None:
            kept.append(spec)
        else:
            left[why].append(spec.target)
    return kept, left


def guard_hardware(spec: Spec, profile: Profile) -> None:
    """Refuse to run episodes of ``spec`` on a robot unless the user named it with --rerun-hardware.

    Profiles are exempt: ``--profile NAME`` asks for that profile's plant by name."""
    if spec.kind != "profile" and not spec.hardware and is_hardware(profile):
        what, other = (
            ("run", "drop --rerun to show its recorded test episodes")
            if spec.kind == "run"
            else ("policy file", "or evaluate the run it was exported from, which shows its record")
        )
        raise RunError(
            f"{what} '{spec.target}' runs on the robot (plant '{profile.plant.plugin}'); eval runs it only when"
            f" it is named on the command line with --rerun-hardware ({other})"
        )


@dataclass(frozen=True)
class Source:
    """What a Spec stands for once read: a profile and, for runs and policies, what the learner knows."""

    label: str
    profile: Profile
    learner_state: State | None = None
    policy: Policy | None = None
    controller_state: State | None = None
    """What a learning controller (``LearningController``) learned, for a run."""
    metrics: list[dict[str, Any]] | None = None
    """A run's recorded test episodes (its learning history); None for a policy or a profile."""
    unfinished_at: int | None = None
    """See ``Evaluated.unfinished_at``."""


def restore_controller(loop: Loop, state: State | None) -> None:
    """Give a controller that learns (``LearningController``) what its run learned; others keep their own."""
    if loop.controller is not None and state and getattr(loop.controller, "learns", False):
        loop.controller.restore(state)


def last_checkpoint(path: Path, *, arrays: bool = True) -> tuple[Checkpoint, int | None]:
    """A run's final checkpoint, else its newest one (verified), holding at least one test pair; and, for
    the newest one, its learning steps (``Evaluated.unfinished_at``). Training writes ``final`` last.
    ``arrays``: as in ``load_checkpoint``."""
    finished = (path / "final").is_dir()
    run = RunFolder(path)
    if not finished:
        ckpt = run.latest_checkpoint(arrays=arrays)  # names its own repair when damaged
    else:
        try:
            ckpt = load_checkpoint(path / "final", arrays=arrays)
        except RunError as exc:
            if is_hardware(run.profile()):  # resuming would connect to the robot: no hint
                raise
            hint = f"'mpmlctl train --resume {path}' writes it again from the newest checkpoint"
            raise RunError(f"{exc}; {hint}") from None
    if ckpt is None or not ckpt.metrics:
        raise RunError(f"run '{path}' has no completed test episode yet; train it longer (or resume it) first")
    return ckpt, None if finished else ckpt.steps


def resolve(spec: Spec) -> Source:
    if spec.kind == "run":
        path = Path(spec.target)
        ckpt, unfinished_at = last_checkpoint(path)
        learner = {k[len(LEARNER_PREFIX) :]: v for k, v in ckpt.arrays.items() if k.startswith(LEARNER_PREFIX)}
        controller = {k[len(CONTROLLER_PREFIX) :]: v for k, v in ckpt.arrays.items() if k.startswith(CONTROLLER_PREFIX)}
        return Source(
            spec.target, RunFolder(path).profile(), learner_state=learner, controller_state=controller,
            metrics=ckpt.metrics, unfinished_at=unfinished_at,
        )  # fmt: skip
    if spec.kind == "policy":
        policy = read_policy(Path(spec.target))
        return Source(spec.target, policy.profile, policy=policy)
    profile = load_profile(spec.target, spec.overrides)
    return Source(profile.name, profile)


def recorded(path: Path) -> Evaluated:
    """A run's last greedy test pair as its checkpoint records it; no plant, controller or learner is built."""
    ckpt, unfinished_at = last_checkpoint(path, arrays=False)
    pair = ckpt.metrics[-2:]
    try:
        if [row["pose"] for row in pair] != list(POSE_NAMES):
            raise ValueError(f"the last two rows are {[row['pose'] for row in pair]}, not a sitting/standing pair")
        episodes = [TestEpisode.from_metrics(row) for row in pair]
    except (KeyError, ValueError) as exc:
        raise RunError(f"run '{path}': its metrics.csv holds no readable test pair ({exc})") from exc
    profile = RunFolder(path).profile()
    return Evaluated(
        str(path), profile.name, model_label(profile), method_label(profile), episodes, recorded=True,
        history=True, learned_at=steps_to_learn(ckpt.metrics), unfinished_at=unfinished_at,
    )  # fmt: skip


def evaluate(spec: Spec, episodes: int = 1, save_dir: str | None = None) -> Evaluated:
    """Greedy episodes (``episodes`` from each start pose): no exploration, no learning.

    A run without ``rerun`` is read from its record instead (one test pair)."""
    if spec.kind == "run" and not spec.rerun:
        return recorded(Path(spec.target))
    source = resolve(spec)
    profile = source.profile
    guard_hardware(spec, profile)
    loop = build_loop(profile)
    try:
        if loop.learner is not None:
            if source.policy is not None:
                install_policy(loop.learner, source.policy)
            elif source.learner_state is not None:
                loop.learner.restore(source.learner_state)
        restore_controller(loop, source.controller_state)
        results = [
            loop.episode(pose, rng=None, learn=False, record=save_dir is not None)
            for _ in range(episodes)
            for pose in POSES
        ]
    finally:
        loop.plant.close()
    if save_dir is not None:
        save_trajectories(Path(save_dir), source.label, results)
    tests = [TestEpisode.from_result(r) for r in results]
    evaluated = Evaluated(
        source.label, profile.name, model_label(profile), method_label(profile), tests,
        unfinished_at=source.unfinished_at,
    )  # fmt: skip
    if source.metrics is not None:
        evaluated.history, evaluated.learned_at = True, steps_to_learn(source.metrics)
    return evaluated


def save_trajectories(folder: Path, label: str, results: list[EpisodeResult]) -> None:
    target = folder / re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")
    target.mkdir(parents=True, exist_ok=True)
    counts = dict.fromkeys(POSES, 0)
    for r in results:
        path = target / f"{POSE_NAMES[r.pose]}-{counts[r.pose]}.csv"
        counts[r.pose] += 1
        text = io.StringIO(newline="")
        writer = csv.writer(text)
        writer.writerow(TRAJECTORY_COLUMNS)
        writer.writerows(r.trajectory or [])
        write_text(path, text.getvalue())  # whole or absent: an interrupted eval leaves no cut episode


def evaluate_all(specs: list[Spec], episodes: int, save_dir: str | None, jobs: int) -> list[Evaluated]:
    """Evaluate independent sources: records in this process, episodes in parallel processes when ``jobs`` > 1
    (never on a robot: it has one port). Every hardware refusal comes before any episode runs."""
    live = [s for s in specs if s.kind != "run" or s.rerun]
    on_hardware = False
    for spec in live:
        profile = RunFolder(Path(spec.target)).profile() if spec.kind == "run" else resolve(spec).profile
        guard_hardware(spec, profile)
        on_hardware = on_hardware or is_hardware(profile)
    if jobs <= 1 or len(live) <= 1 or on_hardware:
        return [evaluate(s, episodes, save_dir) for s in specs]
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(live)), mp_context=context) as pool:
        results = pool.map(evaluate, live, [episodes] * len(live), [save_dir] * len(live))
        done = dict(zip(map(id, live), results, strict=True))
    return [done[id(s)] if id(s) in done else evaluate(s) for s in specs]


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
    from scipy.special import stdtrit  # the t quantile; scipy.stats would add a second to every eval

    return float(stdtrit(samples.size - 1, 0.975) * samples.std(ddof=1) / math.sqrt(samples.size))


@dataclass
class TableRow:
    model: str
    method: str
    profile: str
    runs: int
    cells: dict[str, Cell]
    squats_per_run: list[float]
    """Each run's squats (mean of its greedy episodes), in the order the runs were given."""
    learned_at: list[int | None] | None = None
    """Each run's ``Evaluated.learned_at``; None when the row's sources have no learning history."""
    unfinished_at: list[int] = field(default_factory=list)
    """The learning steps of each unfinished run in the row (``Evaluated.unfinished_at``)."""

    @property
    def learned(self) -> Cell:
        """Steps to the first test pair with 3 squats over the runs that got there (``learned_runs`` of them)."""
        return cell([float(s) for s in self.learned_at or [] if s is not None])

    @property
    def learned_runs(self) -> int:
        return sum(s is not None for s in self.learned_at or [])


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
        history = all(m.history for m in members)
        rows.append(
            TableRow(
                model, method, profile, len(members), cells, [m.value("squats") for m in members],
                [m.learned_at for m in members] if history else None,
                [m.unfinished_at for m in members if m.unfinished_at is not None],
            )
        )  # fmt: skip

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
    out["squats_min"], out["squats_max"] = min(row.squats_per_run), max(row.squats_per_run)
    learned = row.learned
    out["steps_to_3_squats"] = None if math.isnan(learned.mean) else learned.mean
    out["steps_to_3_squats_ci95"] = None if math.isnan(learned.half_width) else learned.half_width
    out["runs_with_3_squats"] = None if row.learned_at is None else row.learned_runs
    out["unfinished_runs"] = len(row.unfinished_at)
    return out
