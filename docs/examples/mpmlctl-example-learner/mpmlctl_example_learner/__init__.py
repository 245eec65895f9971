"""A linear actor-critic compensation for Leo, registered as the learner plugin ``linear``.

It adds ``a = clip(W phi(s) + n, +-u_max)`` to the nominal controller's action, with features
``phi(s) = [q - q_standing (rad), qdot / 10 (rad/s), (h_ref - h_low) / (h_high - h_low), 1]`` and
Gaussian exploration noise ``n ~ N(0, sigma^2)`` drawn from the ``rng`` the core hands in. Each step
it forms the TD error ``delta = r + gamma V(s') - V(s)`` of a linear critic ``V(s) = v . phi(s)`` and
moves the critic along ``delta phi(s)`` and the actor along ``delta (a - W phi(s)) phi(s)^T`` (the
policy gradient of a Gaussian policy, its 1/sigma^2 folded into the step size).

Everything a resumed run needs is in ``snapshot()``: both weight arrays and the update counter.
``policy_arrays()`` exports the actor for ``mpmlctl export``; ``load_policy()`` reads it back.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.leo import params

FEATURES = 2 * params.N_JOINTS + 2
POLICY_FORMAT = 1


class LinearConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    reward: Literal["mismatch", "cost"] = Field(
        "mismatch", description="r = -mismatch (rad, model-plant mismatch as MPML) or -cost (task cost, as CAL)."
    )
    gamma: float = Field(0.97, ge=0.0, lt=1.0, description="Discount factor per 0.03 s step, 1.")
    actor_step: float = Field(1e-3, gt=0.0, description="Actor step size, V^-1 per unit reward.")
    critic_step: float = Field(1e-2, gt=0.0, description="Critic step size, 1.")
    sigma: float = Field(0.2, ge=0.0, description="Exploration noise standard deviation, V.")
    u_max: float = Field(2.0, gt=0.0, le=params.VOLTAGE_LIMIT, description="Bound of the compensation, V.")


class LinearLearner:
    Config: ClassVar[type[BaseModel]] = LinearConfig
    needs_controller: ClassVar[bool] = True

    def __init__(self, config: LinearConfig) -> None:
        self.config = config
        self.actor = np.zeros((params.N_JOINTS, FEATURES))
        """W: compensation voltages per feature, V."""
        self.critic = np.zeros(FEATURES)
        """v: value per feature, reward units."""
        self.updates = 0

    def features(self, obs: Observation, h_ref: float) -> FloatArray:
        height = (h_ref - params.H_LOW) / (params.H_HIGH - params.H_LOW)
        return np.concatenate((obs.q - params.STANDING, obs.qdot / 10.0, (height, 1.0)))

    def greedy(self, phi: FloatArray) -> FloatArray:
        u_max = self.config.u_max
        action: FloatArray = np.clip(self.actor @ phi, -u_max, u_max)
        return action

    # --- the Learner contract ------------------------------------------------------------------

    def reset(self) -> None:
        """Nothing to clear: the noise is drawn afresh each step, and there are no traces."""

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> FloatArray:
        mu = self.greedy(self.features(obs, h_ref))
        if rng is None:
            return mu
        noise = rng.normal(0.0, self.config.sigma, params.N_JOINTS)
        action: FloatArray = np.clip(mu + noise, -self.config.u_max, self.config.u_max)
        return action

    def update(self, transition: Transition) -> None:
        t, c = transition, self.config
        reward = -t.mismatch if c.reward == "mismatch" else -t.cost
        phi, phi_next = self.features(t.obs, t.h_ref), self.features(t.next_obs, t.next_h_ref)
        bootstrap = 0.0 if t.failed else c.gamma * float(self.critic @ phi_next)
        delta = reward + bootstrap - float(self.critic @ phi)
        self.actor += c.actor_step * delta * np.outer(t.action - self.greedy(phi), phi)
        self.critic += c.critic_step * delta * phi
        self.updates += 1

    def snapshot(self) -> State:
        return {"actor": self.actor.copy(), "critic": self.critic.copy(), "updates": np.array([float(self.updates)])}

    def restore(self, state: State) -> None:
        self.actor = _checked(state, "actor", self.actor.shape).copy()
        self.critic = _checked(state, "critic", self.critic.shape).copy()
        self.updates = int(_checked(state, "updates", (1,))[0])

    # --- export (mpmlctl export / mpmlctl eval FILE) ---------------------------------------------

    def policy_arrays(self) -> dict[str, npt.NDArray[np.generic]]:
        return {"format": np.array(POLICY_FORMAT), "actor": self.actor.copy()}

    def load_policy(self, arrays: Mapping[str, npt.NDArray[np.generic]]) -> None:
        """Take an exported actor; ValueError (reported as "policy does not fit the learner") if it is not ours."""
        if int(_checked(arrays, "format", ())) != POLICY_FORMAT:
            raise ValueError(f"linear learner reads policy format {POLICY_FORMAT}, found {arrays['format']}")
        self.actor = _checked(arrays, "actor", self.actor.shape).astype(np.float64)


def _checked(arrays: Mapping[str, npt.NDArray[np.generic]], key: str, shape: tuple[int, ...]) -> FloatArray:
    value = arrays.get(key)
    if value is None or value.shape != shape or not np.all(np.isfinite(value)):
        found = None if value is None else value.shape
        raise ValueError(f"linear learner: '{key}' must be a finite array of shape {shape}, found {found}")
    return np.asarray(value, dtype=np.float64)
