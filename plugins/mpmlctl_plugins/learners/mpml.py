"""``mpml``: model-plant mismatch learning (paper section IV.B, reward (5)).

The reward is r = -||q_plant(t+1) - q_ideal(t+1)||_2 over the four joint angles (rad), where q_ideal
is one step of the idealized model under the NMPC action alone (``Transition.mismatch``).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from mpmlctl.contracts import Transition
from mpmlctl_plugins.learners.base import TileDpgConfig, TileDpgLearner


class MpmlConfig(TileDpgConfig):
    """MPML settings (FACTS section 5); no failure reward by default (paper V.C: R_a not used)."""

    failure_reward: float | Literal["signal"] = Field(
        "signal", description='Reward of a failing (absorbing) step, rad; "signal": -mismatch as on any step.'
    )


class MpmlLearner(TileDpgLearner):
    """A compensation learned to make the plant move as the idealized model predicts."""

    Config: ClassVar[type[MpmlConfig]] = MpmlConfig
    needs_controller: ClassVar[bool] = True

    def signal(self, transition: Transition) -> float:
        return -transition.mismatch
