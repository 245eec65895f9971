"""What the dpg, cal and mpml learners share: the Learner protocol on top of the DPG core.

A learner here is the DPG core, an input layout, Ornstein-Uhlenbeck exploration and a reward
signal; the plugins differ only in the signal and in whether a nominal controller is present.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import params
from mpmlctl_plugins.learners.dpg_core import DpgCore, DpgCoreConfig
from mpmlctl_plugins.learners.noise import OuNoise
from mpmlctl_plugins.learners.policy import POLICY_FORMAT, GreedyPolicy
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
    switch_ends_episode: bool = Field(
        True,
        description="A setpoint switch ends the learner's sub-episode (no bootstrap across it, traces cleared,"
        " noise restarted), as the original's per-setpoint compartments did.",
    )
    failure_reward: float | Literal["signal"] = Field(
        "signal",
        description='Reward of a failing (absorbing) step, reward units; "signal": the usual per-step reward.',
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
        self._h_ref = np.nan
        """The setpoint of the last act() (NaN at an episode start): a change is a setpoint switch."""
        self._policy: GreedyPolicy | None = None
        """An exported actor loaded for greedy evaluation (``load_policy``), replacing the core's actor."""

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

    def state_bounds(self, h_low: float, h_high: float) -> tuple[FloatArray, FloatArray]:
        """Angles and rates are unbounded (a failing step may exceed any limit); the temperature is the
        fixed input, or at least absolute zero; h_ref is one of the two setpoints."""
        t_low, t_high = (-273.15, np.inf) if self._fixed_temperature is None else (self._fixed_temperature,) * 2
        low = np.array([-np.inf] * 8 + [t_low, h_low])
        high = np.array([np.inf] * 8 + [t_high, h_high])
        return low, high

    @property
    def action_limit(self) -> float:
        """Actions (V) lie within +- this: the core's action limit, 10.7745 V."""
        return self.core.action_limit

    # --- the Learner protocol ------------------------------------------------------------------

    def reset(self) -> None:
        self.core.clear_traces()
        self.noise.reset()
        self._h_ref = np.nan

    def _switched(self, h_ref: float, next_h_ref: float) -> bool:
        return self.config.switch_ends_episode and next_h_ref != h_ref

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> FloatArray:
        if self._policy is not None:
            if rng is not None:
                raise RunError("a learner holding an exported policy acts greedily only; train from a run instead")
            return self._policy(self.state_input(obs, h_ref))
        mu = self.core.policy(self.state_input(obs, h_ref))
        if not np.isnan(self._h_ref) and self._switched(self._h_ref, h_ref):
            self.noise.reset()  # a new sub-episode starts at the new setpoint
        self._h_ref = h_ref
        if rng is None:
            return mu
        limit = params.VOLTAGE_LIMIT
        return np.minimum(np.maximum(mu + self.noise.sample(rng), -limit), limit)

    def update(self, transition: Transition) -> None:
        if self._policy is not None:
            raise RunError("a learner holding an exported policy cannot learn; train from a run instead")
        t = transition
        if t.action.shape != (ACTIONS,) or t.next_action.shape != (ACTIONS,):
            raise ActionError(
                f"learner update: action and next_action must have shape ({ACTIONS},),"
                f" got {t.action.shape} and {t.next_action.shape}"
            )
        switched = self._switched(t.h_ref, t.next_h_ref)
        self.core.update(
            self.state_input(t.obs, t.h_ref), t.action, self.reward(t),
            self.state_input(t.next_obs, t.next_h_ref), t.next_action, t.failed or switched,
        )  # fmt: skip
        if switched:
            self.core.clear_traces()

    def snapshot(self) -> State:
        return {**self.core.snapshot(), "ou_noise": self.noise.state.copy(), "last_h_ref": np.array([self._h_ref])}

    def restore(self, state: State) -> None:
        noise, h_ref = state.get("ou_noise"), state.get("last_h_ref")
        if noise is None or noise.shape != (ACTIONS,) or h_ref is None or h_ref.shape != (1,):
            raise RunError(
                f"learner checkpoint: expected ou_noise ({ACTIONS},) and last_h_ref (1,), got"
                f" {None if noise is None else noise.shape} and {None if h_ref is None else h_ref.shape};"
                " it was not written by this learner"
            )
        self.core.restore(state)
        self.noise.state = noise.astype(np.float64)
        self._h_ref = float(h_ref[0])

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

    LAYOUT_KEYS = ("tile_widths", "tile_offsets", "hash_multipliers", "key_mask", "action_limit", "use_temperature",
                   "ambient_temperature")  # fmt: skip
    """What must agree between an exported policy and this learner's configuration."""

    def load_policy(self, arrays: Mapping[str, npt.NDArray[np.generic]]) -> None:
        """Act greedily with an exported actor; raises ValueError if its observation layout differs from ours."""
        policy = GreedyPolicy(arrays)
        own = self.policy_arrays()
        for key in self.LAYOUT_KEYS:
            if np.shape(own[key]) != np.shape(arrays[key]) or not np.array_equal(own[key], arrays[key]):
                raise ValueError(
                    f"the policy was exported for another observation layout: '{key}' is"
                    f" {np.asarray(arrays[key]).tolist()}, this learner has {own[key].tolist()}"
                )
        self._policy = policy
