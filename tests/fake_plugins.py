"""Small fake plugins shared by tests (importable as ``fake_plugins``, also through an entry point)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from mpmlctl.contracts import FloatArray, Observation, State, Transition


class NoSettings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class MomentumLearner:
    """Acts with a bias that each update moves through a momentum term: a learner with two state arrays."""

    Config: ClassVar[type[BaseModel]] = NoSettings
    needs_controller = False

    def __init__(self, config: NoSettings) -> None:
        self.bias, self.momentum = np.zeros(4), np.zeros(4)

    def reset(self) -> None:
        pass

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> Any:
        return self.bias.copy() if rng is None else self.bias + rng.normal(0.0, 0.1, 4)

    def update(self, transition: Transition) -> None:
        self.momentum = 0.9 * self.momentum + transition.cost * transition.action
        self.bias = self.bias + 0.01 * self.momentum

    def snapshot(self) -> State:
        return {"bias": self.bias.copy(), "momentum": self.momentum.copy()}

    def restore(self, state: State) -> None:
        self.bias, self.momentum = state["bias"].copy(), state["momentum"].copy()
