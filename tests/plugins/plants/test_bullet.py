"""The PyBullet plant: contract, action checks, thermal state, close."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest
from mpmlctl_plugins.plants.bullet import BulletPlant, BulletPlantConfig

from mpmlctl.conformance import check_plant
from mpmlctl.contracts import Plant
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import params
from mpmlctl.leo.friction import ThermalFriction
from mpmlctl.registry import load_plugin


def _state(plant: BulletPlant) -> list[tuple[float, float]]:
    return [s[:2] for s in pb.getJointStates(plant.body, range(4), physicsClientId=plant.client)]


@pytest.mark.parametrize("friction", ["none", "coulomb", "thermal"])
def test_conformance(friction: str) -> None:
    check_plant(BulletPlant, BulletPlantConfig.model_validate({"friction": friction}))


def test_registered_and_protocol() -> None:
    assert load_plugin("plants", "pybullet") is BulletPlant
    plant = BulletPlant(BulletPlantConfig())
    try:
        assert isinstance(plant, Plant)
        assert (plant.dt, plant.realtime, plant.teleports) == (0.03, False, True)
        assert not BulletPlantConfig().gui
    finally:
        plant.close()


def test_simulator_setup() -> None:
    plant = BulletPlant(BulletPlantConfig())
    try:
        for link, body in enumerate(params.MOVING_BODIES):  # the fixed base reports mass 0
            info = pb.getDynamicsInfo(plant.body, link, physicsClientId=plant.client)
            assert info[0] == pytest.approx(body.mass, rel=1e-12)
            assert info[2][1] == pytest.approx(body.iyy, rel=1e-12)  # local inertia diagonal
        for j in range(4):
            assert pb.getJointInfo(plant.body, j, physicsClientId=plant.client)[6] == 0.0  # joint damping
        obs = plant.reset(params.STANDING)
        np.testing.assert_allclose(obs.q, params.STANDING, atol=1e-12)
        assert obs.qdot.tolist() == [0.0] * 4
        # with zero volts, no velocity motor holds the robot: gravity moves it
        assert np.abs(plant.step(np.zeros(4)).q - params.STANDING).max() > 1e-3
    finally:
        plant.close()


@pytest.mark.parametrize(
    "bad",
    [np.array([np.nan, 0, 0, 0]), np.array([0, np.inf, 0, 0]), np.zeros(3), np.zeros((2, 2)), "volts"],
    ids=["nan", "inf", "short", "matrix", "text"],
)
def test_bad_actions_are_rejected_without_touching_the_state(bad: object) -> None:
    plant = BulletPlant(BulletPlantConfig())
    try:
        plant.reset(params.SITTING)
        plant.step(np.ones(4))
        before = _state(plant)
        with pytest.raises(ActionError, match="action"):
            plant.step(bad)  # type: ignore[arg-type]
        assert _state(plant) == before
        assert plant.step(np.zeros(4)).time == pytest.approx(0.06)
    finally:
        plant.close()


def test_thermal_temperature_survives_resets_and_snapshots() -> None:
    plant = BulletPlant(BulletPlantConfig(friction=ThermalFriction(time_constant=5.0)))
    try:
        plant.reset(params.SITTING)
        for _ in range(30):
            obs = plant.step(np.array([0.0, -6.0, 0.0, 0.0]))
        assert obs.temperature > 25.5
        snap = plant.snapshot()
        assert plant.reset(params.STANDING).temperature == pytest.approx(obs.temperature)
        plant.restore({"temperature": np.full(4, 40.0)})
        assert plant.reset(params.STANDING).temperature == 40.0
        plant.restore(snap)
        assert plant.reset(params.STANDING).temperature == pytest.approx(obs.temperature)
        with pytest.raises(RunError):
            plant.restore({})
    finally:
        plant.close()


def test_close_is_idempotent_and_final() -> None:
    plant = BulletPlant(BulletPlantConfig())
    plant.close()
    plant.close()
    with pytest.raises(RunError, match="closed"):
        plant.step(np.zeros(4))
