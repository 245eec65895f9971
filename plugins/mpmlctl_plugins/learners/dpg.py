"""``dpg``: deterministic policy gradient alone, driving the robot without a nominal controller."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from mpmlctl.contracts import Transition
from mpmlctl_plugins.learners.base import TileDpgConfig, TileDpgLearner


class DpgConfig(TileDpgConfig):
    """DPG settings; reward -L per step and ``failure_reward`` at a failure (FACTS sections 3, 5)."""

    failure_reward: float | Literal["signal"] = Field(
        -100.0, description='Reward of a failing (absorbing) step, reward units; "signal": -L as on any step.'
    )


class DpgLearner(TileDpgLearner):
    """The whole policy is learned: reward r = -L (the task cost at the next state), -100 on failure."""

    Config: ClassVar[type[DpgConfig]] = DpgConfig
    needs_controller: ClassVar[bool] = False

    def signal(self, transition: Transition) -> float:
        return -transition.cost
