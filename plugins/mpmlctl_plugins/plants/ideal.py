"""The model itself as a plant: Leo's CasADi dynamics, RK4 with 25 substeps per 0.03 s control step.

With ``friction = "none"`` this is the paper's idealized model, with ``"coulomb"`` its realistic one;
``"thermal"`` adds motor temperatures to the integrated state. One compiled native call per step.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.errors import RunError
from mpmlctl.leo import params
from mpmlctl.leo.actuation import validate_action, validate_pose
from mpmlctl.leo.compiled import CompiledFunction
from mpmlctl.leo.dynamics import one_step_function, state_size
from mpmlctl.leo.friction import FrictionModel, NoFriction


class IdealPlantConfig(BaseModel):
    """The ``[plant]`` section for ``plugin = "ideal"``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    friction: FrictionModel = Field(
        default_factory=NoFriction,
        description='Joint friction: "none" (idealized), "coulomb" (0.2 V, realistic), "thermal", or a table',
    )
    voltage_limit: float = Field(
        params.VOLTAGE_LIMIT, gt=0.0, description="Applied voltages are clipped to +- this, V."
    )


class IdealPlant:
    """Leo's CasADi model integrated with fixed-step RK4 (1.2 ms), zero-order hold on u."""

    Config: ClassVar[type[BaseModel]] = IdealPlantConfig

    def __init__(self, config: IdealPlantConfig) -> None:
        self.config = config
        self.dt = params.CONTROL_PERIOD
        self.realtime = False
        self.teleports = True
        self._friction = config.friction
        self._thermal = config.friction.n_states == 4
        self._step = CompiledFunction(one_step_function(config.friction))
        self._x = np.zeros(state_size(config.friction))
        self._x[:4] = params.SITTING
        if self._thermal:
            self._x[8:] = config.friction.initial_state()
        self._time = 0.0
        self._closed = False

    @property
    def state(self) -> FloatArray:
        """The integrated state (q, qdot[, motor temperatures]), a copy."""
        return self._x.copy()

    def _observation(self) -> Observation:
        temperature = float(self._x[9]) if self._thermal else params.AMBIENT_TEMPERATURE
        return Observation(q=self._x[:4].copy(), qdot=self._x[4:8].copy(), temperature=temperature, time=self._time)

    def reset(self, q: FloatArray) -> Observation:
        self._check_open()
        self._x[:4] = validate_pose(q)
        self._x[4:8] = 0.0
        self._time = 0.0
        return self._observation()

    def step(self, u: FloatArray) -> Observation:
        self._check_open()
        applied = validate_action(u, self.config.voltage_limit)
        (x_next,) = self._step(self._x, applied)
        self._x = x_next
        self._time += self.dt
        return self._observation()

    def snapshot(self) -> State:
        """Motor temperatures (degC), which survive episode resets."""
        if self._thermal:
            return {"temperature": self._x[8:].copy()}
        return {"temperature": np.full(4, params.AMBIENT_TEMPERATURE)}

    def restore(self, state: State) -> None:
        temperature = np.asarray(state.get("temperature", np.empty(0)), dtype=float)
        if temperature.shape != (4,) or not np.all(np.isfinite(temperature)):
            raise RunError(f"ideal plant: snapshot needs 'temperature' of 4 finite values, got {temperature!r}")
        if self._thermal:
            self._x[8:] = temperature

    def _check_open(self) -> None:
        if self._closed:
            raise RunError("ideal plant is closed; create a new plant")

    def close(self) -> None:
        self._closed = True
