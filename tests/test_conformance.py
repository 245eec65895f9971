"""Every registered plugin, built-in or third-party, passes the conformance check of its group; and the
checks catch what breaks a resume or the loop (fake plugins that each get one thing wrong)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
from fake_plugins import MomentumLearner, NoSettings
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig
from pydantic import BaseModel

from mpmlctl.conformance import CHECKS, check_controller, check_learner, check_plant
from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.leo import params
from mpmlctl.registry import GROUPS, Group, available, load_plugin

NEEDS_HARDWARE = {("plants", "dynamixel")}
"""Checked against the servo-bus emulator in tests/plugins/plants/dynamixel instead."""

PLUGINS = [(g, n) for g in GROUPS for n in sorted(available(g)) if (g, n) not in NEEDS_HARDWARE]


@pytest.mark.parametrize(("group", "name"), PLUGINS, ids=[f"{g}:{n}" for g, n in PLUGINS])
def test_registered_plugin_conforms(group: Group, name: str) -> None:
    CHECKS[group](load_plugin(group, name))


class ForgetfulLearner(MomentumLearner):
    """Leaves its momentum out of the snapshot: a resumed run silently diverges."""

    def snapshot(self) -> State:
        return {"bias": self.bias.copy()}

    def restore(self, state: State) -> None:
        self.bias = state["bias"].copy()


class NarrowExplorer(MomentumLearner):
    """Greedy actions of shape (4,), but exploring ones of shape (1,), which would broadcast in the loop."""

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> Any:
        return super().act(obs, h_ref, u_nominal, None) if rng is None else np.zeros(1)


class DivergingLearner(MomentumLearner):
    """Its greedy action turns NaN once it has learned something."""

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: np.random.Generator | None) -> Any:
        action = super().act(obs, h_ref, u_nominal, rng)
        return action if rng is not None or not self.bias.any() else np.full(4, np.nan)


class AdaptiveController:
    """A gain that grows with every act and survives resets, but is left out of the snapshot."""

    Config: ClassVar[type[BaseModel]] = NoSettings

    def __init__(self, config: NoSettings) -> None:
        self.gain = 1.0

    def reset(self, obs: Observation, h_ref: float) -> None:
        pass

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        self.gain *= 1.01
        u: FloatArray = np.clip(self.gain * (params.STANDING - obs.q), -10.0, 10.0)
        return u

    @property
    def info(self) -> dict[str, float]:
        return {}

    def snapshot(self) -> State:
        return {}

    def restore(self, state: State) -> None:
        pass


class ColdPlant(IdealPlant):
    """The thermal ideal plant with a snapshot that forgets the motors' heat (a wrapper of a built-in)."""

    def snapshot(self) -> State:
        return {"temperature": np.full(4, params.AMBIENT_TEMPERATURE)}


def test_a_complete_learner_passes() -> None:
    check_learner(MomentumLearner)


def test_learner_leaving_state_out_of_its_snapshot_fails() -> None:
    with pytest.raises(AssertionError, match="ForgetfulLearner: a fresh instance restored from snapshot"):
        check_learner(ForgetfulLearner)


def test_exploring_action_must_have_shape_4() -> None:
    with pytest.raises(AssertionError, match=r"act\(\) in the exploring path .* returned shape \(1,\)"):
        check_learner(NarrowExplorer)


def test_nan_action_is_reported_as_such() -> None:
    with pytest.raises(AssertionError, match=r"act\(\) in the greedy path .* returned a non-finite value") as caught:
        check_learner(DivergingLearner)
    assert "snapshot" not in str(caught.value)


def test_controller_leaving_state_out_of_its_snapshot_fails() -> None:
    with pytest.raises(AssertionError, match="AdaptiveController: a fresh instance restored from snapshot"):
        check_controller(AdaptiveController)


def test_plant_leaving_state_out_of_its_snapshot_fails() -> None:
    config = IdealPlantConfig.model_validate({"friction": "thermal"})
    check_plant(IdealPlant, config)
    with pytest.raises(AssertionError, match="ColdPlant: a fresh instance restored from snapshot"):
        check_plant(ColdPlant, config)
