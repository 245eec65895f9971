"""A joint-space PD controller for Leo, registered as the controller plugin ``pd``.

It drives the joints towards the standing pose when the setpoint is high and towards the sitting
pose when it is low: u = kp (q_target - q) - kd qdot, clipped to the voltage bound.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.leo import params


class PdConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    kp: float = Field(20.0, ge=0.0, description="Proportional gain, V/rad.")
    kd: float = Field(1.0, ge=0.0, description="Derivative gain, V s/rad.")
    u_max: float = Field(10.0, gt=0.0, le=params.VOLTAGE_LIMIT, description="Voltage bound, V.")


class PdController:
    Config: ClassVar[type[BaseModel]] = PdConfig

    def __init__(self, config: PdConfig) -> None:
        self.config = config
        self._info: dict[str, float] = {}

    def reset(self, obs: Observation, h_ref: float) -> None:
        self._info = {}

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        high = abs(h_ref - params.H_HIGH) < abs(h_ref - params.H_LOW)
        target = params.STANDING if high else params.SITTING
        u = self.config.kp * (target - obs.q) - self.config.kd * obs.qdot
        return np.clip(np.nan_to_num(u), -self.config.u_max, self.config.u_max)

    @property
    def info(self) -> Mapping[str, float]:
        return self._info

    def snapshot(self) -> State:
        return {}

    def restore(self, state: State) -> None:
        if state:
            raise ValueError(f"the pd controller has no state, got keys {sorted(state)}")
