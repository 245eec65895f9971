"""Ornstein-Uhlenbeck exploration (FACTS section 5) and greedy acting."""

from __future__ import annotations

import numpy as np
from mpmlctl_plugins.learners.mpml import MpmlLearner
from mpmlctl_plugins.learners.noise import OuNoise

from mpmlctl.contracts import Observation
from mpmlctl.leo import params


def test_stationary_std_and_correlation_match_theory() -> None:
    noise = OuNoise(theta=0.5, sigma=0.005, scale=10.7745, dims=4)
    rng = np.random.default_rng(7)
    samples = np.array([noise.sample(rng) for _ in range(40_000)])[100:]
    expected = 10.7745 * 0.005 / np.sqrt(1 - 0.5**2)  # 0.0622 V
    assert noise.stationary_std() == expected
    np.testing.assert_allclose(samples.std(axis=0), expected, rtol=0.03)
    lag1 = [np.corrcoef(samples[:-1, i], samples[1:, i])[0, 1] for i in range(4)]
    np.testing.assert_allclose(lag1, 0.5, atol=0.03)  # 1 - theta
    np.testing.assert_allclose(samples.mean(axis=0), 0.0, atol=5 * expected / np.sqrt(len(samples) / 3))


def test_reset_restarts_the_process_at_zero() -> None:
    noise = OuNoise(theta=0.5, sigma=0.1, scale=1.0, dims=4)
    rng = np.random.default_rng(0)
    noise.sample(rng)
    noise.reset()
    assert not noise.state.any()
    first = noise.sample(np.random.default_rng(3))
    np.testing.assert_array_equal(first, 0.1 * np.random.default_rng(3).standard_normal(4))


def test_greedy_act_has_no_noise_and_leaves_the_process_alone() -> None:
    learner = MpmlLearner(MpmlLearner.Config(ou_sigma=0.1))
    obs = Observation(q=params.STANDING.copy(), qdot=np.zeros(4), temperature=25.0, time=0.0)
    rng = np.random.default_rng(0)
    explored = learner.act(obs, params.H_LOW, np.zeros(4), rng)
    assert np.abs(explored).max() > 0  # mu is 0, so this is the noise
    state = learner.noise.state.copy()
    for _ in range(3):
        assert not learner.act(obs, params.H_LOW, np.zeros(4), None).any()
    np.testing.assert_array_equal(learner.noise.state, state)
    learner.reset()
    assert not learner.noise.state.any()


def test_behaviour_action_is_clipped_to_the_voltage_limit() -> None:
    learner = MpmlLearner(MpmlLearner.Config(ou_sigma=1.0))
    obs = Observation(q=params.STANDING.copy(), qdot=np.zeros(4), temperature=25.0, time=0.0)
    rng = np.random.default_rng(0)
    actions = np.array([learner.act(obs, params.H_LOW, np.zeros(4), rng) for _ in range(50)])
    assert np.abs(actions).max() == params.VOLTAGE_LIMIT
