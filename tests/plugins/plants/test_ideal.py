"""The ideal plant: contract, integration, action checks, thermal state across resets."""

from __future__ import annotations

import numpy as np
import pytest
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

from mpmlctl.conformance import check_plant
from mpmlctl.contracts import Plant
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import dynamics, params
from mpmlctl.leo.friction import CoulombFriction, ThermalFriction
from mpmlctl.registry import load_plugin


@pytest.mark.parametrize("friction", ["none", "coulomb", "thermal"])
def test_conformance(friction: str) -> None:
    check_plant(IdealPlant, IdealPlantConfig.model_validate({"friction": friction}))


def test_registered_and_protocol() -> None:
    assert load_plugin("plants", "ideal") is IdealPlant
    plant = IdealPlant(IdealPlantConfig())
    assert isinstance(plant, Plant)
    assert (plant.dt, plant.realtime, plant.teleports) == (0.03, False, True)


def test_step_is_one_rk4_control_step_with_clipping() -> None:
    plant = IdealPlant(IdealPlantConfig.model_validate({"friction": "coulomb"}))
    obs = plant.reset(params.STANDING)
    np.testing.assert_array_equal(obs.q, params.STANDING)
    assert obs.qdot.tolist() == [0.0] * 4 and obs.time == 0.0 and obs.temperature == 25.0
    u = np.array([20.0, -1.0, 0.5, -30.0])
    nxt = plant.step(u)
    expected = dynamics.one_step(CoulombFriction())(obs.x, np.clip(u, -10.7745, 10.7745))
    np.testing.assert_array_equal(nxt.x, expected)
    assert nxt.time == pytest.approx(0.03)


@pytest.mark.parametrize(
    "bad",
    [
        np.array([np.nan, 0, 0, 0]),
        np.array([0, np.inf, 0, 0]),
        np.array([0, 0, -np.inf, 0]),
        np.zeros(3),
        np.zeros((4, 1)),
        np.zeros(5),
        "four volts",
        None,
    ],
    ids=["nan", "inf", "-inf", "short", "column", "long", "text", "none"],
)
def test_bad_actions_are_rejected_without_touching_the_state(bad: object) -> None:
    plant = IdealPlant(IdealPlantConfig())
    plant.reset(params.SITTING)
    plant.step(np.ones(4))
    before = plant.state
    with pytest.raises(ActionError, match="action"):
        plant.step(bad)  # type: ignore[arg-type]
    np.testing.assert_array_equal(plant.state, before)
    assert plant.step(np.zeros(4)).time == pytest.approx(0.06)


def test_bad_reset_pose_is_rejected() -> None:
    plant = IdealPlant(IdealPlantConfig())
    with pytest.raises(ActionError, match="reset pose"):
        plant.reset(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ActionError, match="reset pose"):
        plant.reset(np.zeros(3))


def test_thermal_temperature_survives_resets_and_snapshots() -> None:
    plant = IdealPlant(IdealPlantConfig(friction=ThermalFriction(time_constant=5.0)))
    plant.reset(params.SITTING)
    for _ in range(30):
        obs = plant.step(np.array([0.0, -6.0, 0.0, 0.0]))
    assert obs.temperature > 25.5
    hot = plant.snapshot()
    assert hot["temperature"][1] == pytest.approx(obs.temperature)
    again = plant.reset(params.STANDING)
    assert again.temperature == pytest.approx(obs.temperature)  # a reset does not cool the motors
    fresh = IdealPlant(IdealPlantConfig(friction=ThermalFriction(time_constant=5.0)))
    assert fresh.reset(params.STANDING).temperature == 25.0
    fresh.restore(hot)
    assert fresh.reset(params.STANDING).temperature == pytest.approx(obs.temperature)
    with pytest.raises(RunError):
        fresh.restore({"temperature": np.zeros(2)})


def test_temperature_is_ambient_without_thermal_model() -> None:
    plant = IdealPlant(IdealPlantConfig())
    plant.reset(params.SITTING)
    assert plant.step(np.full(4, 10.0)).temperature == 25.0
    assert plant.snapshot()["temperature"].tolist() == [25.0] * 4


def test_config_is_strict() -> None:
    with pytest.raises(ValueError):
        IdealPlantConfig.model_validate({"friction": "sticky"})
    with pytest.raises(ValueError):
        IdealPlantConfig.model_validate({"frition": "none"})


def test_close_is_idempotent_and_final() -> None:
    plant = IdealPlant(IdealPlantConfig())
    plant.close()
    plant.close()
    with pytest.raises(RunError, match="closed"):
        plant.step(np.zeros(4))
