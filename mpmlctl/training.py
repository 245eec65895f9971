"""Training: learning episodes from random start poses, a greedy test pair every few episodes,
atomic checkpoints at episode boundaries, and exact resume.

Everything random comes from one ``numpy.random.Generator`` seeded by the run's seed; its state is
checkpointed with the learner, the controller's warm start and the plant's persistent state, so a
resumed run finishes bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.contracts import State
from mpmlctl.episode import EpisodeResult, Loop
from mpmlctl.errors import ConfigError, MpmlError, PluginError, RunError
from mpmlctl.leo.dynamics import one_step
from mpmlctl.profiles import PluginSection, Profile
from mpmlctl.registry import KIND, Group
from mpmlctl.runs import Checkpoint, RunFolder
from mpmlctl.task import SquatTask

POSES = (0, 1)
POSE_NAMES = ("sitting", "standing")
METRIC_COLUMNS = [
    "step",
    "episode",
    "pose",
    "switches",
    "squats",
    "L_u",
    "L_l",
    "E_u",
    "E_l",
    "reached",
    "falls",
    "violations",
    "rmse",
    "fallbacks",
    "cost",
]
EPISODE_COLUMNS = [
    "episode",
    "step",
    "pose",
    "steps",
    "switches",
    "falls",
    "failures",
    "violations",
    "fallbacks",
    "cost",
]


MAX_STEPS = 10**10
"""10^4 times a run of the paper (months of computing at any speed this tool reaches): more is a typo."""


def check_steps(steps: int, where: str) -> int:
    if steps > MAX_STEPS:
        raise ConfigError(f"{where}: {steps} steps is beyond the bound of 10^10 ({MAX_STEPS:,}); give fewer steps")
    return steps


def _start(section: PluginSection, group: Group) -> Any:
    """Construct a plugin; whatever its constructor raises becomes one line naming the plugin."""
    try:
        return section.build(group)
    except MpmlError:
        raise
    except Exception as exc:  # a third-party constructor may raise anything
        raise PluginError(
            f"{KIND[group]} plugin '{section.plugin}' failed to start: {type(exc).__name__}: {exc}"
        ) from exc


def build_loop(profile: Profile) -> Loop:
    """Instantiate the profile's plugins around the squatting task and the idealized one-step model."""
    plant = _start(profile.plant, "plants")
    try:
        controller = _start(profile.controller, "controllers") if profile.controller else None
        learner = _start(profile.learner, "learners") if profile.learner else None
        if learner is not None and learner.needs_controller and controller is None:
            raise ConfigError(
                f"{profile.source}: learner '{profile.learner.plugin if profile.learner else ''}' needs a nominal"
                ' controller; add a [controller] section, for example plugin = "nmpc"'
            )
    except BaseException:
        plant.close()
        raise
    return Loop(
        plant=plant, task=SquatTask(profile.task), predict=one_step(None), controller=controller, learner=learner
    )


def metric_row(step: int, episode: int, result: EpisodeResult) -> dict[str, Any]:
    upper = result.pose == 0
    return {
        "step": step,
        "episode": episode,
        "pose": POSE_NAMES[result.pose],
        "switches": result.switches,
        "squats": result.squats,
        "L_u": result.cost_to_switch if upper else "",
        "L_l": "" if upper else result.cost_to_switch,
        "E_u": result.mismatch_to_switch if upper else "",
        "E_l": "" if upper else result.mismatch_to_switch,
        "reached": int(result.reached),
        "falls": result.falls,
        "violations": result.violations,
        "rmse": result.rmse,
        "fallbacks": result.fallbacks,
        "cost": result.cost,
    }


@dataclass
class Progress:
    """What the progress display shows after each learning episode."""

    steps: int
    total: int
    episodes: int
    falls: int
    violations: int
    last_test: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class Trainer:
    profile: Profile
    loop: Loop
    run: RunFolder
    seed: int
    total_steps: int
    steps: int = 0
    episodes: int = 0
    metrics: list[dict[str, Any]] = field(default_factory=list)
    episode_rows: list[dict[str, Any]] = field(default_factory=list)
    rng: np.random.Generator = field(init=False)
    saved_steps: int = 0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    # -- checkpoints ---------------------------------------------------------------------------
    def components(self) -> dict[str, Any]:
        return {"plant": self.loop.plant, "controller": self.loop.controller, "learner": self.loop.learner}

    def checkpoint(self) -> Checkpoint:
        arrays: State = {}
        for name, component in self.components().items():
            if component is not None:
                arrays.update({f"{name}.{key}": np.array(v, copy=True) for key, v in component.snapshot().items()})
        meta = {"profile": self.profile.name, "seed": self.seed, "rng": self.rng.bit_generator.state}
        return Checkpoint(self.steps, self.episodes, meta, arrays, list(self.metrics), list(self.episode_rows))

    def restore(self, ckpt: Checkpoint) -> None:
        if ckpt.meta.get("profile") != self.profile.name or ckpt.meta.get("seed") != self.seed:
            raise RunError(
                f"checkpoint of profile '{ckpt.meta.get('profile')}' seed {ckpt.meta.get('seed')} does not"
                f" belong to this run ({self.profile.name}, seed {self.seed})"
            )
        for name, component in self.components().items():
            prefix = f"{name}."
            state = {k[len(prefix) :]: v for k, v in ckpt.arrays.items() if k.startswith(prefix)}
            if component is not None:
                component.restore(state)
        self.rng.bit_generator.state = ckpt.meta["rng"]
        self.steps, self.episodes = ckpt.steps, ckpt.episodes
        self.metrics, self.episode_rows = list(ckpt.metrics), list(ckpt.episode_rows)

    def save(self, ckpt: Checkpoint, name: str | None = None) -> Path:
        path = self.run.save_checkpoint(ckpt, METRIC_COLUMNS, EPISODE_COLUMNS, name)
        self.run.write_tables(ckpt.metrics, METRIC_COLUMNS, ckpt.episode_rows, EPISODE_COLUMNS)
        return path

    # -- the protocol ----------------------------------------------------------------------------
    def test_pair(self) -> list[dict[str, Any]]:
        rows = [metric_row(self.steps, self.episodes, self.loop.episode(pose, rng=None, learn=False)) for pose in POSES]
        self.metrics.extend(rows)
        return rows

    def learning_episode(self) -> EpisodeResult:
        result = self.loop.episode(self.rng, rng=self.rng, learn=True, max_steps=self.total_steps - self.steps)
        self.steps += result.steps
        self.episodes += 1
        self.episode_rows.append(
            {
                "episode": self.episodes,
                "step": self.steps,
                "pose": POSE_NAMES[result.pose],
                "steps": result.steps,
                "switches": result.switches,
                "falls": result.falls,
                "failures": result.failures,
                "violations": result.violations,
                "fallbacks": result.fallbacks,
                "cost": result.cost,
            }
        )
        return result

    def train(self, on_episode: Callable[[Progress], None] | None = None) -> Checkpoint:
        """Learn until ``total_steps``; on KeyboardInterrupt save the last episode boundary and re-raise."""
        training = self.profile.training
        boundary = self.checkpoint()
        last_test: list[dict[str, Any]] = self.metrics[-2:]
        try:
            while self.steps < self.total_steps:
                self.learning_episode()
                if self.episodes % training.test_every_episodes == 0 or self.steps >= self.total_steps:
                    last_test = self.test_pair()
                boundary = self.checkpoint()
                if self.episodes % training.checkpoint_every_episodes == 0 and self.steps < self.total_steps:
                    self.save(boundary)
                if on_episode is not None:
                    on_episode(self.progress(last_test))
        except KeyboardInterrupt:
            self.saved_steps = boundary.steps
            self.save(boundary)
            raise
        self.save(boundary)
        self.save(boundary, "final")
        return boundary

    def progress(self, last_test: list[dict[str, Any]]) -> Progress:
        falls = sum(int(r["falls"]) for r in self.episode_rows)
        violations = sum(int(r["violations"]) for r in self.episode_rows)
        return Progress(self.steps, self.total_steps, self.episodes, falls, violations, last_test)


def summarize_test(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Squats and costs of the last test pair, for the progress bar and the end-of-run summary."""
    if not rows:
        return {}

    def value(key: str) -> float:
        found = [float(r[key]) for r in rows if r.get(key) not in ("", None)]
        return found[0] if found else math.nan

    return {"squats": float(np.mean([float(r["squats"]) for r in rows])), "L_u": value("L_u"), "L_l": value("L_l")}
