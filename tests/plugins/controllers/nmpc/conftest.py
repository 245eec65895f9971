"""Shared NMPC fixtures: the controller machinery compiles once per test session (and is disk-cached)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from mpmlctl_plugins.controllers.nmpc import NmpcConfig, NmpcController
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

from mpmlctl.contracts import Observation
from mpmlctl.leo import params
from mpmlctl.leo.friction import CoulombFriction
from mpmlctl.task import TaskConfig, constraint_violation, is_failure, next_setpoint


@pytest.fixture(scope="session")
def make_controller() -> Callable[..., NmpcController]:
    def make(**overrides: object) -> NmpcController:
        return NmpcController(NmpcConfig.model_validate(overrides))

    return make


@pytest.fixture(scope="session")
def controller(make_controller: Callable[..., NmpcController]) -> NmpcController:
    return make_controller()


def observation(x: np.ndarray, time: float = 0.0) -> Observation:
    return Observation(
        q=np.asarray(x[:4], dtype=float),
        qdot=np.asarray(x[4:], dtype=float),
        temperature=params.AMBIENT_TEMPERATURE,
        time=time,
    )


def squat_episode(controller: NmpcController, pose: int, friction: float = 0.0, steps: int = 500) -> dict[str, float]:
    """A closed loop (ideal plant, the task's switching rule); counts switches, violations, falls."""
    config = IdealPlantConfig(friction=CoulombFriction(voltage=friction)) if friction else IdealPlantConfig()
    plant = IdealPlant(config)
    task = TaskConfig()
    q0, h_ref = params.START_POSES[pose], params.START_SETPOINTS[pose]
    obs = plant.reset(q0)
    controller.reset(obs, h_ref)
    switches = violations = fallbacks = 0
    for _ in range(steps):
        u = controller.act(obs, h_ref)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= controller.config.u_max)
        fallbacks += int(controller.info["fallback"])
        obs = plant.step(u)
        if is_failure(obs.q, obs.qdot, task):
            return {"switches": switches, "violations": violations, "failed": 1.0, "fallbacks": fallbacks}
        violations += int(constraint_violation(obs.q))
        new = next_setpoint(obs.q, obs.qdot, h_ref, task)
        switches += int(new != h_ref)
        h_ref = new
    return {"switches": switches, "violations": violations, "failed": 0.0, "fallbacks": fallbacks}
