"""The CasADi dynamics against PyBullet's (independent) rigid-body algorithms, and its invariants."""

from __future__ import annotations

from collections.abc import Iterator

import casadi as ca
import numpy as np
import pybullet as pb
import pytest
from mpmlctl_plugins.plants.bullet import BulletPlant, BulletPlantConfig
from mpmlctl_plugins.plants.bullet_motors import motor_function

from mpmlctl.leo import dynamics, params
from mpmlctl.leo.friction import AnyFriction, CoulombFriction, NoFriction, ThermalFriction

FRICTIONS: list[AnyFriction] = [NoFriction(), CoulombFriction(), ThermalFriction()]


@pytest.fixture(scope="module")
def bullet() -> Iterator[BulletPlant]:
    plant = BulletPlant(BulletPlantConfig())
    yield plant
    plant.close()


def _random_states(rng: np.random.Generator, n: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    for k in range(n):
        q = rng.uniform(params.Q_LOWER, params.Q_UPPER)
        # a quarter of the states sit in the steep part of tanh(2000 qdot)
        qdot = rng.normal(scale=1e-3, size=4) if k % 4 == 0 else rng.uniform(-10.0, 10.0, size=4)
        u = rng.uniform(-params.VOLTAGE_LIMIT, params.VOLTAGE_LIMIT, size=4)
        yield q, qdot, u


@pytest.mark.parametrize("friction", FRICTIONS, ids=lambda f: f.kind)
def test_accelerations_match_pybullet(bullet: BulletPlant, friction: AnyFriction) -> None:
    """qdd = M^-1 (tau - h) from PyBullet's M and inverse dynamics, tau from the plant's motor code."""
    rhs = dynamics.leo_rhs(friction)
    motor = motor_function(friction)
    rng = np.random.default_rng(11)
    worst = 0.0
    for q, qdot, u in _random_states(rng, 200):
        temperature = rng.uniform(25.0, 50.0, size=4)
        tau = np.asarray(motor(qdot, qdot, u, temperature, 0.0)[0]).ravel()
        M = np.array(pb.calculateMassMatrix(bullet.body, q.tolist(), physicsClientId=bullet.client))
        h = np.array(
            pb.calculateInverseDynamics(
                bullet.body, q.tolist(), qdot.tolist(), [0.0] * 4, physicsClientId=bullet.client
            )
        )
        expected = np.linalg.solve(M, tau - h)
        x = np.concatenate([q, qdot, temperature if friction.n_states else []])
        got = np.asarray(rhs(x, u)).ravel()[4:8]
        worst = max(worst, float(np.linalg.norm(got - expected) / np.linalg.norm(expected)))
    assert worst < 1e-6


def test_mass_matrix_matches_pybullet(bullet: BulletPlant) -> None:
    rng = np.random.default_rng(12)
    for q in rng.uniform(params.Q_LOWER, params.Q_UPPER, size=(20, 4)):
        M = np.array(pb.calculateMassMatrix(bullet.body, q.tolist(), physicsClientId=bullet.client))
        np.testing.assert_allclose(dynamics.mass_matrix(q), M, rtol=1e-9, atol=1e-12)


def test_aba_agrees_with_lagrangian_mass_matrix() -> None:
    """M(q) qdd = tau - h(q, qdot): the ABA's qdd responds to torque through the Jacobian mass matrix."""
    rng = np.random.default_rng(13)
    q, qdot = rng.uniform(params.Q_LOWER, params.Q_UPPER), rng.normal(size=4)
    for j in range(4):
        du = np.zeros(4)
        du[j] = 1.0
        dqdd = dynamics.accelerations(q, qdot, du) - dynamics.accelerations(q, qdot, np.zeros(4))
        np.testing.assert_allclose(dynamics.mass_matrix(q) @ dqdd, params.TORQUE_PER_VOLT * du, rtol=0, atol=1e-12)


def test_rhs_signature() -> None:
    f = dynamics.leo_rhs()
    assert f.name() == "leo_rhs"
    assert (f.name_in(0), f.name_in(1), f.name_out(0)) == ("x", "u", "xdot")
    assert (f.size1_in(0), f.size1_in(1), f.size1_out(0)) == (8, 4, 8)
    thermal = dynamics.leo_rhs(ThermalFriction())
    assert thermal.size1_in(0) == 12 and thermal.size1_out(0) == 12
    # callable with MX inside integrators
    x, u = ca.MX.sym("x", 8), ca.MX.sym("u", 4)
    assert f(x, u).shape == (8, 1)


@pytest.mark.parametrize("friction", FRICTIONS, ids=lambda f: f.kind)
def test_one_step_is_rk4_of_the_rhs(friction: AnyFriction) -> None:
    rhs = dynamics.leo_rhs(friction)
    step = dynamics.one_step(friction)
    rng = np.random.default_rng(14)
    n = dynamics.state_size(friction)
    for _ in range(3):
        x = np.concatenate([rng.uniform(params.Q_LOWER, params.Q_UPPER), rng.uniform(-3, 3, 4), [30.0] * (n - 8)])
        u = rng.uniform(-5, 5, 4)
        expected = x.copy()
        h = params.SUBSTEP
        for _ in range(params.SUBSTEPS):
            k1 = np.asarray(rhs(expected, u)).ravel()
            k2 = np.asarray(rhs(expected + h / 2 * k1, u)).ravel()
            k3 = np.asarray(rhs(expected + h / 2 * k2, u)).ravel()
            k4 = np.asarray(rhs(expected + h * k3, u)).ravel()
            expected = expected + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(step(x, u), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("friction", FRICTIONS, ids=lambda f: f.kind)
def test_energy_never_increases_without_voltage(friction: AnyFriction) -> None:
    step = dynamics.one_step(friction)
    rng = np.random.default_rng(15)
    n = dynamics.state_size(friction)
    for _ in range(4):
        x = np.concatenate([rng.uniform(params.Q_LOWER, params.Q_UPPER), rng.uniform(-5, 5, 4), [40.0] * (n - 8)])
        energy = dynamics.mechanical_energy(x)
        start = energy
        for _ in range(100):
            x = step(x, np.zeros(4))
            after = dynamics.mechanical_energy(x)
            assert after <= energy + 1e-12
            energy = after
        assert energy < start - 0.1  # the back-EMF damping really dissipates


def test_potential_energy_counts_the_moving_bodies() -> None:
    from mpmlctl.leo import kinematics as kin

    ch = kin.chain(params.STANDING)
    expected = params.GRAVITY * sum(b.mass * c[1] for b, c in zip(params.MOVING_BODIES, ch.com, strict=True))
    assert float(kin.potential_energy(params.STANDING)) == pytest.approx(expected, rel=1e-12)
