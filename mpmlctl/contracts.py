"""The contracts between the core and its plugins.

A plugin is a class with a ``Config`` class attribute (a pydantic model validating its profile
section) and a constructor taking that config. The core only ever talks to plugins through the
three protocols below and the optional capabilities after them; see ``docs/plugins.md``.

Joint order everywhere: (ankle, knee, hip, arm). Angles in rad, rates in rad/s, voltages in V.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

FloatArray = npt.NDArray[np.float64]
State = dict[str, FloatArray]
"""Checkpointable state of a component: named float arrays only (saved as .npz, never pickled)."""


@dataclass(frozen=True, slots=True)
class Observation:
    """What a plant reports after a reset or a control step."""

    q: FloatArray
    """Joint angles (ankle, knee, hip, arm), rad, shape (4,)."""
    qdot: FloatArray
    """Joint rates, rad/s, shape (4,)."""
    temperature: float
    """Mean knee-motor temperature, degC (a constant ambient value where a plant has no thermal model)."""
    time: float
    """Time since the episode started, s."""

    @property
    def x(self) -> FloatArray:
        """The model state (q, qdot), shape (8,)."""
        return np.concatenate([self.q, self.qdot])


@dataclass(frozen=True, slots=True)
class Transition:
    """One control step as a learner sees it."""

    obs: Observation
    h_ref: float
    """Root-height setpoint in force during the step, m."""
    action: FloatArray
    """The learner's own action a (V), before it was added to the nominal action."""
    u_nominal: FloatArray
    """The nominal controller's action (V); zeros when there is no nominal controller."""
    next_obs: Observation
    next_h_ref: float
    next_action: FloatArray
    """The behaviour action the learner chose in ``next_obs`` (needed by the SARSA-style TD error)."""
    cost: float
    """The task cost L evaluated at ``next_obs`` with ``h_ref``."""
    mismatch: float
    """||next_obs.q - q_ideal||_2 over the four angles, rad."""
    failed: bool
    """A fall or another failure: the transition is absorbing."""
    q_ideal: FloatArray | None = None
    """The idealized model's one-step prediction of the four angles at t+1 under ``u_nominal`` alone, rad,
    shape (4,): ``next_obs.q - q_ideal`` is the per-joint mismatch, and ``mismatch`` its 2-norm. None
    where nobody computed it (a Transition built by hand); the core's episode loop always fills it."""


@runtime_checkable
class Plant(Protocol):
    """A robot: the frictionless model, a simulator, or servos on a serial bus."""

    Config: ClassVar[type[BaseModel]]
    dt: float
    """Control period, s."""
    realtime: bool
    """True when ``step`` is paced by the wall clock (hardware)."""
    teleports: bool
    """True when ``reset`` can place the robot at any pose; False when it must be driven there."""

    def reset(self, q: FloatArray) -> Observation:
        """Start an episode at angles ``q`` (rad, shape (4,)) with zero rates."""
        ...

    def step(self, u: FloatArray) -> Observation:
        """Apply voltages ``u`` (V, shape (4,)) for one control period (zero-order hold).

        Raises ``ActionError`` for a wrong shape or a non-finite value and leaves the state unchanged.
        """
        ...

    def snapshot(self) -> State:
        """State that survives an episode reset (for example motor temperatures)."""
        ...

    def restore(self, state: State) -> None: ...

    def close(self) -> None:
        """Safe stop: on hardware, torque off. Idempotent."""
        ...


@runtime_checkable
class Controller(Protocol):
    """A nominal controller working on the idealized model."""

    Config: ClassVar[type[BaseModel]]

    def reset(self, obs: Observation, h_ref: float) -> None:
        """Start of an episode: initialise the plan (for NMPC, a few initialisation iterations)."""
        ...

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        """Nominal voltages (V, shape (4,)), always finite and within the controller's own bounds."""
        ...

    @property
    def info(self) -> Mapping[str, float]:
        """Counters of the last ``act`` call, for example ``{"fallback": 0.0}``."""
        ...

    def snapshot(self) -> State: ...

    def restore(self, state: State) -> None: ...


@runtime_checkable
class Learner(Protocol):
    """A learned compensation (or a whole policy when ``needs_controller`` is False)."""

    Config: ClassVar[type[BaseModel]]
    needs_controller: bool

    def reset(self) -> None:
        """Start of an episode: clear traces and exploration noise."""
        ...

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> FloatArray:
        """The learner's action (V, shape (4,)); ``rng`` None means greedy (no exploration)."""
        ...

    def update(self, transition: Transition) -> None: ...

    def snapshot(self) -> State: ...

    def restore(self, state: State) -> None: ...


# --- optional capabilities ---------------------------------------------------------------------


@runtime_checkable
class SignalLearner(Protocol):
    """A learner that lends its state layout, action bound and reward signal to an outside agent: the
    Gymnasium environment (``mpmlctl.gym``) makes them its observation, action space and reward."""

    action_limit: float
    """Every action of the learner lies within +- this, V."""

    def state_input(self, obs: Observation, h_ref: float) -> FloatArray:
        """The vector the learner acts on, float64 of a fixed shape (n,)."""
        ...

    def state_bounds(self, h_low: float, h_high: float) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bound of each ``state_input`` entry (+-inf where nothing bounds it), given the
        task's two setpoints (m)."""
        ...

    def reward(self, transition: Transition) -> float:
        """The reward of one transition; it must not read ``next_action`` (the agent has not chosen it yet)."""
        ...


# --- optional batch extensions ------------------------------------------------------------------
# Lock-step training steps many independent runs together. A plugin class may offer a batch method;
# the core then calls it once for all the runs' instances of that class (in the runs' order) instead of
# looping over the single method. A batch method must give exactly what the loop over the single
# method gives, instance by instance (and update each instance's state and ``info`` the same way).


@runtime_checkable
class BatchPlant(Protocol):
    @classmethod
    def step_batch(cls, plants: Sequence[Any], u: Sequence[FloatArray]) -> list[Observation]:
        """``[p.step(ui) for p, ui in zip(plants, u)]`` in one call."""
        ...


@runtime_checkable
class BatchController(Protocol):
    @classmethod
    def act_batch(
        cls, controllers: Sequence[Any], obs: Sequence[Observation], h_ref: Sequence[float]
    ) -> list[FloatArray]:
        """``[c.act(o, h) for c, o, h in zip(controllers, obs, h_ref)]`` in one call."""
        ...


@runtime_checkable
class LearningController(Protocol):
    """A controller that learns, as a learner does: for example an NMPC fitting its model's mismatch.

    Where ``learns`` is True, the core calls ``update`` with every transition of a learning episode, where
    it calls ``Learner.update``, and never in a test episode; ``train`` accepts a profile with such a
    controller and no learner. ``snapshot`` must then hold what it learned (it is checkpointed). The
    class's ``Config`` says so before anything is built, with a ``learns`` attribute of the same value.
    """

    learns: bool

    def update(self, transition: Transition) -> None: ...
