"""``cal``: compensatory action learning (paper section IV.A) -- DPG on top of the nominal controller.

Same reward as ``dpg`` (r = -L, the NMPC-inspired reward (4)); the learner's action is added to the
NMPC's. The failure reward defaults to the original code's -100 (FACTS section 5); the paper
(section V.C) says R_a was not used, which is ``failure_reward = "signal"`` (r = -L at a failure too).
"""

from __future__ import annotations

from typing import ClassVar

from mpmlctl_plugins.learners.dpg import DpgConfig, DpgLearner


class CalConfig(DpgConfig):
    """CAL settings: those of ``dpg``; the paper uses gamma 0.97 and 0.99."""


class CalLearner(DpgLearner):
    """A compensation learned with reward -L; needs the nominal controller."""

    Config: ClassVar[type[CalConfig]] = CalConfig
    needs_controller: ClassVar[bool] = True
