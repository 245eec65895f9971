"""The two simulated plants agree: same voltages, same trajectory (within 1e-3 rad over 0.3 s).

Inputs are i.i.d. uniform random voltages per control step, around zero or around the
gravity-holding voltage, from both start poses. Each sequence moves the robot by more than 0.05 rad.
"""

from __future__ import annotations

import numpy as np
import pytest
from mpmlctl_plugins.plants.bullet import BulletPlant, BulletPlantConfig
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

from mpmlctl.leo import dynamics, params

STEPS = 10  # 0.3 s
SEEDS = range(6)


def holding_voltage(q: np.ndarray) -> np.ndarray:
    """Voltages that hold the robot still at ``q`` (gravity compensation), V."""
    fall = dynamics.accelerations(q, np.zeros(4), np.zeros(4))
    volts: np.ndarray = -(dynamics.mass_matrix(q) @ fall) / params.TORQUE_PER_VOLT
    return volts


def worst_gap(friction: str, centre: str, amplitude: float) -> float:
    ideal = IdealPlant(IdealPlantConfig.model_validate({"friction": friction}))
    bullet = BulletPlant(BulletPlantConfig.model_validate({"friction": friction}))
    # Rates: with friction both integrators chatter where tanh(2000 qdot) sticks (slope far beyond
    # explicit stability at 1.2 ms); one substep of 0.2 V friction moves the arm's rate by ~0.02 rad/s.
    rate_tolerance = 1e-2 if friction == "none" else 0.1
    worst = 0.0
    try:
        for seed in SEEDS:
            rng = np.random.default_rng(seed)
            q0 = params.START_POSES[seed % 2]
            a, b = ideal.reset(q0), bullet.reset(q0)
            base = holding_voltage(q0) if centre == "holding" else np.zeros(4)
            for _ in range(STEPS):
                u = base + rng.uniform(-amplitude, amplitude, size=4)
                a, b = ideal.step(u), bullet.step(u)
                worst = max(worst, float(np.abs(a.q - b.q).max()))
            assert np.abs(a.q - q0).max() > 0.05  # the voltages really moved the robot
            assert np.abs(a.qdot - b.qdot).max() < rate_tolerance
            assert a.temperature == pytest.approx(b.temperature, abs=1e-3)
    finally:
        bullet.close()
    return worst


@pytest.mark.parametrize("friction", ["none", "coulomb", "thermal"])
@pytest.mark.parametrize("centre", ["zero", "holding"])
def test_open_loop_random_voltages(friction: str, centre: str) -> None:
    assert worst_gap(friction, centre, amplitude=5.0) < 1e-3


@pytest.mark.parametrize("centre", ["zero", "holding"])
def test_open_loop_full_range_voltages_without_friction(centre: str) -> None:
    assert worst_gap("none", centre, amplitude=10.0) < 1e-3
