"""Training: learning episodes from random start poses, a greedy test pair every few episodes,
atomic checkpoints at episode boundaries, and exact resume.

Everything random comes from one ``numpy.random.Generator`` seeded by the run's seed; its state is
checkpointed with the learner, the controller's warm start and the plant's persistent state, so a
resumed run finishes bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.contracts import State
from mpmlctl.episode import EpisodeResult, Loop
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.leo.dynamics import one_step
from mpmlctl.lockstep import Steps, drive
from mpmlctl.profiles import Profile
from mpmlctl.registry import Kind
from mpmlctl.runs import Checkpoint, RunFolder
from mpmlctl.task import SquatTask

log = logging.getLogger(__name__)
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
    "temperature",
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


BOUNDARY_SHARE = 0.05
"""Of the training time, at most this share goes into copying the state at episode ends, for an
interrupt to save. A small state is copied at every episode end; DPG's tables grow to 10^5-10^6
tiles (16-160 MB a copy) while its episodes last some 25 steps, so its copies are spaced out."""
SAVE_SHARE = 0.05
"""Of the training time, at most this share goes into writing checkpoints, once one takes longer than
``SLOW_SAVE_S``: DPG's 10^5-10^6 tiles make a checkpoint of 16-160 MB (0.3 s for 45 MB, measured)
every 30 episodes of some 25 steps, which would otherwise take most of the run."""
SLOW_SAVE_S = 0.1
"""Checkpoints that take less than this (s, the state copy included) are written at every
``checkpoint_every_episodes``-th episode end, as the profile says."""
MAX_STEPS = 10**10
"""10^4 times a run of the paper (months of computing at any speed this tool reaches): more is a typo."""


def check_steps(steps: int, where: str) -> int:
    if steps > MAX_STEPS:
        raise ConfigError(f"{where}: {steps} steps is beyond the bound of 10^10 ({MAX_STEPS:,}); give fewer steps")
    return steps


def build_loop(profile: Profile) -> Loop:
    """Instantiate the profile's plugins around the squatting task and the idealized one-step model."""
    plant = profile.plant.build("plants")
    try:
        controller = profile.controller.build("controllers") if profile.controller else None
        learner = profile.learner.build("learners") if profile.learner else None
        if learner is not None and learner.needs_controller and controller is None:
            raise ConfigError(
                f"{profile.source}: learner '{profile.learner.plugin if profile.learner else ''}' needs a nominal"
                ' controller; add a [controller] section, for example plugin = "nmpc"'
            )
    except BaseException:
        plant.close()  # on hardware: torque off before the error is reported
        raise
    names: dict[Kind, str] = {"plant": profile.plant.plugin}
    if profile.controller is not None:
        names["controller"] = profile.controller.plugin
    if profile.learner is not None:
        names["learner"] = profile.learner.plugin
    return Loop(plant, SquatTask(profile.task), one_step(None), controller, learner, names)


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
        "temperature": result.temperature,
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
    boundary: Checkpoint | None = None
    """A recent episode boundary, what an interrupted run saves (see ``training``)."""
    done: bool = False
    saved_steps: int = 0
    tally: tuple[int, int, int] = (0, 0, 0)
    """(rows, falls, violations) of ``episode_rows`` counted so far: each progress report adds the new rows."""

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
        self.tally = (0, 0, 0)

    def save(self, ckpt: Checkpoint, name: str | None = None) -> Path:
        keep = self.profile.training.keep_checkpoints
        return self.run.save_checkpoint(ckpt, METRIC_COLUMNS, EPISODE_COLUMNS, name, None if keep == "all" else keep)

    # -- the protocol ----------------------------------------------------------------------------
    def test_pair(self) -> Steps[list[dict[str, Any]]]:
        rows = []
        for pose in POSES:
            result = yield from self.loop.episode_steps(pose, rng=None, learn=False)
            rows.append(metric_row(self.steps, self.episodes, result))
        self.metrics.extend(rows)
        return rows

    def learning_episode(self) -> Steps[EpisodeResult]:
        result = yield from self.loop.episode_steps(
            self.rng, rng=self.rng, learn=True, max_steps=self.total_steps - self.steps
        )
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

    def training(self, on_episode: Callable[[Progress], None] | None = None) -> Steps[Checkpoint]:
        """Learn until ``total_steps``, keeping ``boundary``, the checkpoint of a recent episode boundary:
        the last one, unless copying the state costs more than ``BOUNDARY_SHARE`` of the time between.
        It is written every ``checkpoint_every_episodes`` episodes, or less often when that would cost
        more than ``SAVE_SHARE`` of the time (``SLOW_SAVE_S``)."""
        training = self.profile.training
        started = time.monotonic()
        self.boundary = self.checkpoint()
        copied = saved = time.monotonic()
        cost = copied - started
        save_cost = 0.0
        last_test: list[dict[str, Any]] = self.metrics[-2:]
        while self.steps < self.total_steps:
            yield from self.learning_episode()
            finished = self.steps >= self.total_steps
            if self.episodes % training.test_every_episodes == 0 or finished:
                last_test = yield from self.test_pair()
            due = self.episodes % training.checkpoint_every_episodes == 0 and not finished
            now = time.monotonic()
            save = due and (save_cost < SLOW_SAVE_S or now - saved >= save_cost / SAVE_SHARE)
            if save or finished or now - copied >= cost / BOUNDARY_SHARE:
                self.boundary = self.checkpoint()
                copied = time.monotonic()
                cost = copied - now
            if save:
                self.save(self.boundary)
                saved = time.monotonic()
                save_cost = saved - now
            if on_episode is not None:
                on_episode(self.progress(last_test))
        self.save(self.boundary)
        self.save(self.boundary, "final")
        self.done = True
        return self.boundary

    def train(self, on_episode: Callable[[Progress], None] | None = None) -> Checkpoint:
        """Train alone: a batch of one (see ``train_together``)."""
        (result,) = train_together([self], [on_episode])
        if isinstance(result, Exception):
            raise result
        return result

    def progress(self, last_test: list[dict[str, Any]]) -> Progress:
        counted, falls, violations = self.tally
        for row in self.episode_rows[counted:]:
            falls += int(row["falls"])
            violations += int(row["violations"])
        self.tally = (len(self.episode_rows), falls, violations)
        return Progress(self.steps, self.total_steps, self.episodes, falls, violations, last_test)


def summarize_test(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Squats and costs of the last test pair, for the progress bar and the end-of-run summary."""
    if not rows:
        return {}

    def value(key: str) -> float:
        found = [float(r[key]) for r in rows if r.get(key) not in ("", None)]
        return found[0] if found else math.nan

    return {"squats": float(np.mean([float(r["squats"]) for r in rows])), "L_u": value("L_u"), "L_l": value("L_l")}


def train_together(
    trainers: Sequence[Trainer], on_episode: Sequence[Callable[[Progress], None] | None]
) -> list[Checkpoint | Exception]:
    """Train several runs in lock step in this process (``mpmlctl.lockstep``); each run's result or error.

    On KeyboardInterrupt every unfinished run saves its last episode boundary, then it is re-raised.
    """
    runs = [trainer.training(callback) for trainer, callback in zip(trainers, on_episode, strict=True)]
    try:
        return drive(runs)
    except KeyboardInterrupt:
        for trainer in trainers:
            if trainer.boundary is None:  # interrupted before it began: the checkpoint it resumed from stands
                trainer.saved_steps = trainer.steps
            elif not trainer.done:
                trainer.saved_steps = trainer.boundary.steps
                try:
                    trainer.save(trainer.boundary)
                except Exception as exc:  # one run's failing save must not cost the others theirs
                    log.error(
                        "%s: could not save the checkpoint at step %d: %s", trainer.run.path, trainer.saved_steps, exc
                    )
        raise
