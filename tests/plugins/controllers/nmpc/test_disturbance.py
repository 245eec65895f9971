"""The NMPC's estimated input disturbance: offset-free (observer) and learned-model (RLS) NMPC."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from mpmlctl_plugins.controllers.nmpc import NmpcController
from mpmlctl_plugins.controllers.nmpc.disturbance import DisturbanceConfig, DisturbanceEstimator, disturbed_rhs
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig
from pydantic import ValidationError

from mpmlctl.contracts import FloatArray, Observation, Transition
from mpmlctl.leo import params
from mpmlctl.leo.dynamics import leo_rhs, one_step_function
from mpmlctl.leo.friction import CoulombFriction

from .conftest import observation

STANDING = np.r_[params.START_POSES[1], np.zeros(4)]
BIAS = np.array([0.3, -0.2, 0.1, -0.15])
"""A constant input disturbance, V: the plant applies u + BIAS."""
OBSERVER = {"disturbance": {"mode": "observer", "features": ["constant"], "forgetting": 0.9}, "compile": False}
LEARNED = {"disturbance": {"mode": "learned", "features": ["coulomb", "viscous", "constant"], "forgetting": 1.0}}


class BiasedPlant(IdealPlant):
    """The idealized plant with a constant offset on every input voltage."""

    def step(self, u: FloatArray) -> Observation:
        return super().step(np.asarray(u) + BIAS)


def hold(controller: NmpcController, plant: IdealPlant, steps: int) -> FloatArray:
    """Hold the standing setpoint for ``steps`` control steps; the final state."""
    obs = plant.reset(params.START_POSES[1])
    controller.reset(obs, params.H_LOW)
    for _ in range(steps):
        obs = plant.step(controller.act(obs, params.H_LOW))
    return obs.x


def test_observer_converges_on_a_constant_input_disturbance(make_controller: Callable[..., NmpcController]) -> None:
    controller = make_controller(**OBSERVER)
    hold(controller, BiasedPlant(IdealPlantConfig()), 150)
    assert controller.disturbance is not None
    np.testing.assert_allclose(controller.disturbance.theta[0], BIAS, atol=2e-3)


def test_offset_free_nmpc_removes_the_steady_offset(make_controller: Callable[..., NmpcController]) -> None:
    """Under the bias the paper's NMPC settles elsewhere than without it; the offset-free one does not."""
    nominal = make_controller(compile=False)
    reference = hold(nominal, IdealPlant(IdealPlantConfig()), 200)
    offset = np.abs(hold(nominal, BiasedPlant(IdealPlantConfig()), 200) - reference).max()
    corrected = np.abs(hold(make_controller(**OBSERVER), BiasedPlant(IdealPlantConfig()), 200) - reference).max()
    assert offset > 1e-3
    assert corrected < 0.05 * offset


def test_observer_restarts_with_each_episode(make_controller: Callable[..., NmpcController]) -> None:
    controller = make_controller(**OBSERVER)
    hold(controller, BiasedPlant(IdealPlantConfig()), 20)
    assert controller.disturbance is not None and np.abs(controller.disturbance.theta).max() > 0.05
    controller.reset(observation(STANDING), params.H_LOW)
    assert np.all(controller.disturbance.theta == 0.0) and np.all(controller.rti.model_params == 0.0)


def synthetic_steps(friction: CoulombFriction, n: int, seed: int) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """Steps of the model with ``friction`` from random states (rates up to 2 rad/s) and voltages (up to 3 V)."""
    step = one_step_function(friction)
    rng = np.random.default_rng(seed)
    data = []
    for _ in range(n):
        x = np.r_[params.START_POSES[1] + rng.uniform(-0.1, 0.1, 4), rng.uniform(-2.0, 2.0, 4)]
        u = rng.uniform(-3.0, 3.0, 4)
        data.append((x, u, np.asarray(step(x, u)).ravel()))
    return data


def test_learned_fit_recovers_a_known_friction_level() -> None:
    """0.3 V Coulomb friction of the features' own shape: theta (coulomb, viscous, constant) = (-0.3, 0, 0)."""
    config = DisturbanceConfig(mode="learned", features=("coulomb", "viscous", "constant"), forgetting=1.0)
    estimator = DisturbanceEstimator(config, disturbed_rhs(leo_rhs(), config), params.CONTROL_PERIOD, compile=False)
    for x, u, x_next in synthetic_steps(CoulombFriction(voltage=0.3, sharpness=config.sharpness), 300, seed=1):
        estimator.observe(x, u, x_next)
    np.testing.assert_allclose(estimator.theta[0], -0.3, atol=0.01)
    np.testing.assert_allclose(estimator.theta[1:], 0.0, atol=0.01)


def test_learned_mode_learns_only_from_transitions(make_controller: Callable[..., NmpcController]) -> None:
    """act never changes a learned model (test episodes are frozen); update does, and snapshot keeps it."""
    controller = make_controller(**LEARNED, compile=False)
    assert controller.learns
    plant = IdealPlant(IdealPlantConfig(friction=CoulombFriction()))
    obs = plant.reset(params.START_POSES[1])
    controller.reset(obs, params.H_LOW)
    for _ in range(30):
        u = controller.act(obs, params.H_LOW)
        next_obs = plant.step(u)
        zero = np.zeros(4)
        controller.update(Transition(obs, params.H_LOW, zero, u, next_obs, params.H_LOW, zero, 0.0, 0.0, False))
        obs = next_obs
    assert controller.disturbance is not None
    learned = controller.disturbance.theta.copy()
    assert np.abs(learned).max() > 0.01
    np.testing.assert_array_equal(controller.rti.model_params, learned.ravel())
    state = controller.snapshot()
    for _ in range(5):
        obs = plant.step(controller.act(obs, params.H_LOW))
    controller.reset(obs, params.H_HIGH)
    np.testing.assert_array_equal(controller.disturbance.theta, learned)
    fresh = make_controller(**LEARNED, compile=False)
    fresh.restore(state)
    assert fresh.disturbance is not None
    np.testing.assert_array_equal(fresh.disturbance.theta, learned)
    np.testing.assert_array_equal(fresh.rti.model_params, learned.ravel())


def test_act_batch_with_disturbances_equals_acting_alone(make_controller: Callable[..., NmpcController]) -> None:
    """Each controller plans with its own estimate (here of its own plant's friction), in a batch as alone."""
    levels = [0.1, 0.2, 0.3]
    plants = {
        name: [IdealPlant(IdealPlantConfig(friction=CoulombFriction(voltage=v))) for v in levels]
        for name in ("alone", "batch")
    }
    controllers = {name: [make_controller(**OBSERVER) for _ in levels] for name in plants}
    obs = {name: [p.reset(params.START_POSES[1]) for p in plants[name]] for name in plants}
    for _ in range(8):
        want = [c.act(o, params.H_HIGH) for c, o in zip(controllers["alone"], obs["alone"], strict=True)]
        got = NmpcController.act_batch(controllers["batch"], obs["batch"], [params.H_HIGH] * 3)
        for w, g, a, b in zip(want, got, controllers["alone"], controllers["batch"], strict=True):
            np.testing.assert_array_equal(w, g)
            assert a.disturbance is not None and b.disturbance is not None
            np.testing.assert_array_equal(a.disturbance.theta, b.disturbance.theta)
        for name, actions in (("alone", want), ("batch", got)):
            obs[name] = [p.step(u) for p, u in zip(plants[name], actions, strict=True)]
    estimates = [c.disturbance.theta[0, 1] for c in controllers["batch"] if c.disturbance is not None]
    assert len(set(estimates)) == 3


def test_every_command_stays_bounded_under_a_wild_estimate(make_controller: Callable[..., NmpcController]) -> None:
    """A parameter at its cap still gives finite commands within +-u_max (the usual fallback rules)."""
    controller = make_controller(**LEARNED, compile=False)
    assert controller.disturbance is not None
    controller.disturbance.theta[:] = controller.disturbance.cfg.bound
    controller.reset(observation(STANDING), params.H_LOW)
    for k in range(10):
        u = controller.act(observation(STANDING + 0.05 * np.sin(np.arange(8) + k)), params.H_LOW)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= controller.config.u_max)


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"features": ["constant", "constant"]}, "must not repeat"),
        ({"features": []}, "at least 1"),
        ({"forgetting": 1.5}, "less than or equal to 1"),
        ({"mode": "kalman"}, "'observer' or 'learned'"),
    ],
)
def test_bad_disturbance_sections_are_refused(section: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        DisturbanceConfig.model_validate(section)


def test_non_finite_data_leaves_the_estimate_alone() -> None:
    config = DisturbanceConfig()
    estimator = DisturbanceEstimator(config, disturbed_rhs(leo_rhs(), config), params.CONTROL_PERIOD, compile=False)
    x = STANDING.copy()
    estimator.observe(x, np.full(4, np.nan), x)
    estimator.observe(x, np.zeros(4), np.full(8, np.inf))
    assert np.all(estimator.theta == 0.0)
