"""What the dpg, cal and mpml learners share: the Learner protocol on top of the DPG core.

A learner here is the DPG core, an input layout, Ornstein-Uhlenbeck exploration and a reward
signal; the plugins differ only in the signal and in whether a nominal controller is present.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import params
from mpmlctl_plugins.learners.dpg_core import DpgCore, DpgCoreConfig
from mpmlctl_plugins.learners.noise import OuNoise
from mpmlctl_plugins.learners.policy import POLICY_FORMAT
from mpmlctl_plugins.learners.tiles import TileCoding

ACTIONS = 4
"""Voltages of (ankle, knee, hip, arm)."""


class TileDpgConfig(DpgCoreConfig):
    """Settings shared by the DPG-based learners (defaults: FACTS section 5)."""

    angle_tile: float = Field(0.28, gt=0, description="Tile width of the four joint angles, rad.")
    rate_tile: float = Field(10.0, gt=0, description="Tile width of the four joint rates, rad/s.")
    temperature_tile: float = Field(10.0, gt=0, description="Tile width of the knee-motor temperature, degC.")
    height_tile: float = Field(
        0.01, gt=0, description="Tile width of the setpoint h_ref, m (0.01 keeps the two setpoints apart)."
    )
    use_temperature: bool = Field(
        False,
        description="Put the observed knee temperature (degC) in the state; false: ambient_temperature.",
    )
    ambient_temperature: float = Field(
        params.AMBIENT_TEMPERATURE, description="Temperature input when use_temperature is false, degC."
    )
    ou_theta: float = Field(
        0.5, gt=0, le=1, description="OU noise reversion: n_t = (1 - theta) n_{t-1} + N(0, sigma^2), 1."
    )
    ou_sigma: float = Field(
        0.005, ge=0, le=1, description="OU noise innovation std, in units of the voltage limit 10.7745 V, 1."
    )
    failure_reward: float | Literal["signal"] = Field(
        "signal",
        description='Reward of a failing (absorbing) step, reward units; "signal": the own reward signal.',
    )


class TileDpgLearner(ABC):
    """A DPG learner on tile coding; subclasses choose the reward ``signal`` and ``needs_controller``."""

    Config: ClassVar[type[TileDpgConfig]] = TileDpgConfig
    needs_controller: ClassVar[bool]

    def __init__(self, config: TileDpgConfig) -> None:
        self.config = config
        widths = [config.angle_tile] * 4 + [config.rate_tile] * 4
        widths += [config.temperature_tile, config.height_tile]
        coding = TileCoding.standard(widths, config.tilings)
        self.core = DpgCore(config, coding, ACTIONS, params.VOLTAGE_LIMIT)
        self.noise = OuNoise(config.ou_theta, config.ou_sigma, params.VOLTAGE_LIMIT, ACTIONS)
        self._fixed_temperature = None if config.use_temperature else float(config.ambient_temperature)

    @abstractmethod
    def signal(self, transition: Transition) -> float:
        """The reward of a non-failing step, reward units."""

    def reward(self, transition: Transition) -> float:
        failure_reward = self.config.failure_reward
        if transition.failed and failure_reward != "signal":
            return float(failure_reward)
        return self.signal(transition)

    def state_input(self, obs: Observation, h_ref: float) -> FloatArray:
        """[4 angles rad, 4 rates rad/s, temperature degC, h_ref m] (FACTS section 5)."""
        temperature = obs.temperature if self._fixed_temperature is None else self._fixed_temperature
        return np.concatenate((obs.q, obs.qdot, (temperature, h_ref)))

    # --- the Learner protocol ------------------------------------------------------------------

    def reset(self) -> None:
        self.core.clear_traces()
        self.noise.reset()

    def act(
        self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None
    ) -> FloatArray:
        mu = self.core.policy(self.state_input(obs, h_ref))
        if rng is None:
            return mu
        limit = params.VOLTAGE_LIMIT
        return np.minimum(np.maximum(mu + self.noise.sample(rng), -limit), limit)

    def update(self, transition: Transition) -> None:
        t = transition
        if t.action.shape != (ACTIONS,) or t.next_action.shape != (ACTIONS,):
            raise ActionError(
                f"learner update: action and next_action must have shape ({ACTIONS},),"
                f" got {t.action.shape} and {t.next_action.shape}"
            )
        self.core.update(
            self.state_input(t.obs, t.h_ref), t.action, self.reward(t),
            self.state_input(t.next_obs, t.next_h_ref), t.next_action, t.failed,
        )  # fmt: skip

    def snapshot(self) -> State:
        return {**self.core.snapshot(), "ou_noise": self.noise.state.copy()}

    def restore(self, state: State) -> None:
        noise = state.get("ou_noise")
        if noise is None or noise.shape != (ACTIONS,):
            raise RunError(
                f"learner checkpoint: ou_noise must have shape ({ACTIONS},), got"
                f" {None if noise is None else noise.shape}; it was not written by this learner"
            )
        self.core.restore(state)
        self.noise.state = noise.astype(np.float64)

    # --- export --------------------------------------------------------------------------------

    def policy_arrays(self) -> dict[str, npt.NDArray[np.generic]]:
        """The actor alone, for ``policy.GreedyPolicy`` (numpy only); layout in ``policy.py``."""
        keys, coords, actor = self.core.actor_table()
        coding = self.core.coding
        return {
            "format": np.array(POLICY_FORMAT, dtype=np.int64),
            "tile_widths": coding.widths.copy(),
            "tile_offsets": coding.offsets.copy(),
            "hash_multipliers": coding.multipliers.copy(),
            "key_mask": np.array(coding.key_mask, dtype=np.uint64),
            "keys": keys,
            "tile_coords": coords.astype(np.int32),
            "actor_weights": actor.copy(),
            "action_limit": np.array(params.VOLTAGE_LIMIT),
            "use_temperature": np.array(self.config.use_temperature),
            "ambient_temperature": np.array(float(self.config.ambient_temperature)),
        }
