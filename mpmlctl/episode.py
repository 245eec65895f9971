"""One closed-loop episode, read top to bottom like the paper's Fig. 2.

    x_k -> task (setpoint, cost, falls) -> NMPC u_hat = pi_NMPC(x_k, h_ref) -> learner u_rl = pi(s_k) + n
        -> plant.step(clip(u_hat + u_rl)) -> x_{k+1} -> learner.update (reward from its own signal)

The same loop serves learning episodes (exploration and updates) and greedy test episodes. It is a
generator that yields the plant steps, nominal actions and learner actions it needs (``mpmlctl.lockstep``),
so that lock-step training can make them for many runs at once; ``Loop.episode`` runs it alone. After
each step it also yields a ``StepReport``: the Gymnasium environment (``mpmlctl.gym``) answers the
learner's calls with its agent's actions and turns the reports into rewards; ``lockstep.drive`` passes
over them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpmlctl.contracts import Controller, FloatArray, Learner, Observation, Plant, Transition
from mpmlctl.errors import ActionError
from mpmlctl.leo import params
from mpmlctl.leo.actuation import applied_command
from mpmlctl.leo.kinematics import root_height
from mpmlctl.lockstep import Call, run_alone
from mpmlctl.plugin_errors import PluginCall, checked_action, plugin_call
from mpmlctl.registry import Kind
from mpmlctl.task import SquatTask, StepOutcome

JOINTS, N_JOINTS = params.JOINTS, params.N_JOINTS
Predictor = Callable[[FloatArray, FloatArray], FloatArray]
"""One control step of the idealized model: (x (8,), u (4,)) -> x_next (8,)."""
_NOT_CHOSEN = np.zeros(N_JOINTS)
"""``next_action`` of a reported step: the learner has not chosen it yet."""
_NOT_CHOSEN.flags.writeable = False

TRAJECTORY_COLUMNS = (
    ["time"]
    + [f"q_{j}" for j in JOINTS]
    + [f"qdot_{j}" for j in JOINTS]
    + ["h", "h_ref"]
    + [f"u_nmpc_{j}" for j in JOINTS]
    + [f"u_rl_{j}" for j in JOINTS]
    + [f"u_{j}" for j in JOINTS]
    + ["cost", "mismatch", "temperature"]
)


@dataclass
class EpisodeResult:
    """What one episode did. ``cost_to_switch`` and ``mismatch_to_switch`` run from the start until the
    first setpoint switch (the whole episode if it never switched): L^u / E^u from the sitting start,
    L^l / E^l from the standing start."""

    pose: int
    steps: int
    switches: int
    switch_times: list[float]
    cost_to_switch: float
    mismatch_to_switch: float
    reached: bool
    cost: float
    mismatch_sq: float
    falls: int
    failures: int
    violations: int
    fallbacks: int
    trajectory: list[list[float]] | None = field(default=None, repr=False)
    temperature_sum: float = 0.0
    """Sum over the steps of the mean knee-motor temperature, degC."""

    @property
    def squats(self) -> float:
        return self.switches / 2.0

    @property
    def rmse(self) -> float:
        """Root mean square of q(t+1) - q_hat(t+1) over the episode's transitions and the four joint angles, rad.

        The mean runs over joints too, as the paper's Table I has it: ||.||_2 / sqrt(4) per transition.
        """
        return float(np.sqrt(self.mismatch_sq / (self.steps * N_JOINTS))) if self.steps else 0.0

    @property
    def temperature(self) -> float:
        """Mean knee-motor temperature over the episode's steps, degC (the thermal study's curve)."""
        return self.temperature_sum / self.steps if self.steps else float("nan")


@dataclass(frozen=True, slots=True)
class StepReport:
    """One control step, reported right after it (before the nominal and the learner act on its outcome)."""

    transition: Transition
    """The step as the learner will see it, except ``next_action`` (not chosen yet: zeros)."""
    outcome: StepOutcome
    so_far: EpisodeResult
    """The episode's totals including this step (the loop's own record, updated in place as it goes on)."""


EpisodeSteps = Generator[Call | StepReport, Any, EpisodeResult]


@dataclass
class Loop:
    """The closed loop's components. ``controller`` or ``learner`` may be absent.

    ``names`` gives each component's plugin name by kind ("plant", "controller", "learner"): an error
    raised inside a plugin, or an action that is not finite and of shape (4,), is reported naming it.
    """

    plant: Plant
    task: SquatTask
    predict: Predictor
    controller: Controller | None = None
    learner: Learner | None = None
    names: Mapping[Kind, str] = field(default_factory=dict)
    _guards: dict[tuple[Kind, str], PluginCall] = field(default_factory=dict, init=False, repr=False)

    def guard(self, kind: Kind, method: str) -> PluginCall:
        """The guard of ``kind``'s ``method``, made once (it is stateless) and used for every call."""
        guard = self._guards.get((kind, method))
        if guard is None:
            guard = self._guards[kind, method] = plugin_call(kind, self.names.get(kind, "?"), method)
        return guard

    def nominal(self, obs: Observation, h_ref: float) -> Generator[Call, Any, FloatArray]:
        if self.controller is None:
            return np.zeros(N_JOINTS)
        u = yield Call(self.controller, "act", (obs, h_ref), self.guard("controller", "act"))
        return checked_action("controller", self.names.get("controller", "?"), "act", u)

    def learned(
        self, obs: Observation, h_ref: float, u_nom: FloatArray, rng: np.random.Generator | None
    ) -> Generator[Call, Any, FloatArray]:
        if self.learner is None:
            return np.zeros(N_JOINTS)
        a = yield Call(self.learner, "act", (obs, h_ref, u_nom, rng), self.guard("learner", "act"))
        return checked_action("learner", self.names.get("learner", "?"), "act", a)

    def update(self, transition: Transition) -> None:
        if self.learner is not None:
            with self.guard("learner", "update"):
                self.learner.update(transition)
        if getattr(self.controller, "learns", False):
            with self.guard("controller", "update"):
                self.controller.update(transition)  # type: ignore[union-attr]

    def episode(
        self,
        start: int | np.random.Generator,
        *,
        rng: np.random.Generator | None,
        learn: bool,
        max_steps: int | None = None,
        record: bool = False,
    ) -> EpisodeResult:
        """Run one episode alone; see ``episode_steps``."""
        return run_alone(self.episode_steps(start, rng=rng, learn=learn, max_steps=max_steps, record=record))

    def episode_steps(
        self,
        start: int | np.random.Generator,
        *,
        rng: np.random.Generator | None,
        learn: bool,
        max_steps: int | None = None,
        record: bool = False,
    ) -> EpisodeSteps:
        """One episode from start pose ``start`` (0 sitting, 1 standing, or drawn from a Generator).

        ``rng`` None means greedy: no exploration noise.
        """
        task, plant = self.task, self.plant
        q0, h_ref = task.start(start)
        pose = 0 if h_ref == task.config.h_high else 1
        with self.guard("plant", "reset"):
            obs = plant.reset(q0)
        if self.controller is not None:
            with self.guard("controller", "reset"):
                self.controller.reset(obs, h_ref)
        if self.learner is not None:
            with self.guard("learner", "reset"):
                self.learner.reset()
        u_nom = yield from self.nominal(obs, h_ref)
        a = yield from self.learned(obs, h_ref, u_nom, rng)

        limit = task.episode_steps if max_steps is None else min(max_steps, task.episode_steps)
        result = EpisodeResult(pose, 0, 0, [], 0.0, 0.0, False, 0.0, 0.0, 0, 0, 0, 0, [] if record else None)
        pending: Transition | None = None
        for k in range(limit):
            u = applied_command(u_nom, a)
            if not np.isfinite(u).all():
                raise ActionError(f"non-finite action at step {k}: nominal {u_nom}, learned {a}")
            next_obs: Observation = yield Call(plant, "step", (u,), self.guard("plant", "step"))
            if learn and pending is not None:
                self.update(pending)  # after the command has left: never delays it
            outcome = task.step(next_obs)
            q_ideal = self.predict(obs.x, u_nom)[:N_JOINTS]
            deviation = next_obs.q - q_ideal
            mismatch = math.sqrt(deviation.dot(deviation))  # np.linalg.norm's own arithmetic, without its checks
            self._account(result, k, next_obs, outcome, mismatch)
            if result.trajectory is not None:
                result.trajectory.append(_row(next_obs, h_ref, u_nom, a, u, outcome.cost, mismatch))
            next_h_ref = outcome.h_ref_next
            step = Transition(
                obs, h_ref, a, u_nom, next_obs, next_h_ref, _NOT_CHOSEN, outcome.cost, mismatch, outcome.failed, q_ideal
            )
            yield StepReport(step, outcome, result)

            last = outcome.done or k == limit - 1
            if outcome.failed:  # absorbing: nobody acts any more
                next_u_nom, next_a = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
            else:
                next_u_nom = yield from self.nominal(next_obs, next_h_ref)
                next_a = yield from self.learned(next_obs, next_h_ref, next_u_nom, rng)
            pending = Transition(
                obs, h_ref, a, u_nom, next_obs, next_h_ref, next_a, outcome.cost, mismatch, outcome.failed, q_ideal
            )
            obs, h_ref, u_nom, a = next_obs, next_h_ref, next_u_nom, next_a
            if last:
                break
        if learn and pending is not None:
            self.update(pending)
        return result

    def _account(self, result: EpisodeResult, k: int, obs: Observation, outcome: StepOutcome, mismatch: float) -> None:
        result.steps = k + 1
        result.cost += outcome.cost
        result.mismatch_sq += mismatch * mismatch
        result.temperature_sum += obs.temperature
        if not result.reached:
            result.cost_to_switch += outcome.cost
            result.mismatch_to_switch += mismatch
        if outcome.switched:
            result.switches += 1
            result.switch_times.append(round(obs.time, 6))
            result.reached = True
        result.falls += int(outcome.fell)
        result.failures += int(outcome.failed)
        result.violations += int(outcome.violation)
        if self.controller is not None:
            result.fallbacks += int(self.controller.info.get("fallback", 0.0))


def _row(
    obs: Observation, h_ref: float, u_nom: FloatArray, a: FloatArray, u: FloatArray, cost: float, mismatch: float
) -> list[float]:
    return [
        obs.time,
        *obs.q,
        *obs.qdot,
        float(root_height(obs.q)),
        h_ref,
        *u_nom,
        *a,
        *u,
        cost,
        mismatch,
        obs.temperature,
    ]
