"""The two simulated plants agree: same voltages, same trajectory (within 1e-3 rad over 0.3 s)."""

from __future__ import annotations

import numpy as np
import pytest
from mpmlctl_plugins.plants.bullet import BulletPlant, BulletPlantConfig
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

from mpmlctl.leo import dynamics, params


def holding_voltage(q: np.ndarray) -> np.ndarray:
    """Voltages that hold the robot still at ``q`` (gravity compensation), V."""
    fall = dynamics.accelerations(q, np.zeros(4), np.zeros(4))
    volts: np.ndarray = -(dynamics.mass_matrix(q) @ fall) / params.TORQUE_PER_VOLT
    return volts


@pytest.mark.parametrize("friction", ["none", "coulomb", "thermal"])
@pytest.mark.parametrize("centre", ["zero", "holding"])
def test_open_loop_random_voltages(friction: str, centre: str) -> None:
    ideal = IdealPlant(IdealPlantConfig.model_validate({"friction": friction}))
    bullet = BulletPlant(BulletPlantConfig.model_validate({"friction": friction}))
    rng = np.random.default_rng(21)
    try:
        for q0 in (params.SITTING, params.STANDING):
            a, b = ideal.reset(q0), bullet.reset(q0)
            base = holding_voltage(q0) if centre == "holding" else np.zeros(4)
            worst = 0.0
            for _ in range(10):  # 0.3 s
                u = base + rng.uniform(-10.0, 10.0, size=4)
                a, b = ideal.step(u), bullet.step(u)
                worst = max(worst, float(np.abs(a.q - b.q).max()))
            assert worst < 1e-3
            assert np.abs(a.q - q0).max() > 0.05  # the voltages really moved the robot
            assert np.abs(a.qdot - b.qdot).max() < 2e-2
            assert a.temperature == pytest.approx(b.temperature, abs=1e-3)
    finally:
        bullet.close()
