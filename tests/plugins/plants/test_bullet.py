"""The PyBullet plant: contract, action checks, thermal state, close."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest
from mpmlctl_plugins.plants import bullet_motors
from mpmlctl_plugins.plants.bullet import BulletPlant, BulletPlantConfig
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

from mpmlctl.conformance import check_plant
from mpmlctl.contracts import Plant
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import params
from mpmlctl.leo.friction import ThermalFriction
from mpmlctl.registry import load_plugin


def _state(plant: BulletPlant) -> list[tuple[float, float]]:
    return [s[:2] for s in pb.getJointStates(plant.body, range(4), physicsClientId=plant.client)]


def _voltages(seed: int, steps: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-5.0, 5.0, size=(steps, 4))


def _trajectory(plant: BulletPlant | IdealPlant, q0: np.ndarray, voltages: np.ndarray) -> np.ndarray:
    plant.reset(q0)
    return np.array([np.concatenate([obs.q, obs.qdot]) for obs in map(plant.step, voltages)])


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
        engine = pb.getPhysicsEngineParameters(physicsClientId=plant.client)
        assert (engine["fixedTimeStep"], engine["numSubSteps"]) == (0.03, 25)  # one call per control step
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


def test_same_actions_give_the_same_observations_and_reset_forgets_the_episode() -> None:
    config = BulletPlantConfig.model_validate({"friction": "coulomb"})
    first, second = BulletPlant(config), BulletPlant(config)
    try:
        _trajectory(first, params.STANDING, _voltages(1, 7))  # an episode the other plant never saw
        for q0 in params.START_POSES:
            a = _trajectory(first, q0, _voltages(2, 12))
            b = _trajectory(second, q0, _voltages(2, 12))
            assert np.array_equal(a, b)
    finally:
        first.close()
        second.close()


def test_plants_of_different_friction_in_one_process_keep_their_own_motor_model() -> None:
    # pybullet opens plugins RTLD_GLOBAL: an exported motor function of the first plugin would win
    frictionless = BulletPlant(BulletPlantConfig())
    coulomb = BulletPlant(BulletPlantConfig.model_validate({"friction": "coulomb"}))
    try:
        voltages = _voltages(3, 10)
        ideal_plant = IdealPlant(IdealPlantConfig.model_validate({"friction": "coulomb"}))
        ideal = _trajectory(ideal_plant, params.SITTING, voltages)
        got = _trajectory(coulomb, params.SITTING, voltages)
        assert np.abs(got[:, :4] - ideal[:, :4]).max() < 1e-3
        assert np.abs(_trajectory(frictionless, params.SITTING, voltages) - got).max() > 1e-3
    finally:
        frictionless.close()
        coulomb.close()


def test_without_a_c_compiler_the_plant_says_what_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bullet_motors, "compile_source", lambda *args, **kwargs: None)
    with pytest.raises(RunError, match="C compiler"):
        BulletPlant(BulletPlantConfig())
