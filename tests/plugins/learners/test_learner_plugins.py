"""The dpg, cal and mpml plugins: rewards, configuration, determinism, checkpoints, export, learning."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from mpmlctl_plugins.learners.base import TileDpgLearner
from mpmlctl_plugins.learners.cal import CalLearner
from mpmlctl_plugins.learners.dpg import DpgLearner
from mpmlctl_plugins.learners.mpml import MpmlLearner
from mpmlctl_plugins.learners.policy import GreedyPolicy
from pydantic import ValidationError

from mpmlctl.conformance import check_learner
from mpmlctl.contracts import Observation, SignalLearner, Transition
from mpmlctl.errors import ActionError, RunError
from mpmlctl.leo import params
from mpmlctl.registry import load_plugin

PLUGINS = {"dpg": DpgLearner, "cal": CalLearner, "mpml": MpmlLearner}
ZERO = np.zeros(4)


def observation(k: int, temperature: float = 25.0) -> Observation:
    phase = 0.05 * k + np.arange(4)
    return Observation(q=params.STANDING + 0.2 * np.sin(phase), qdot=np.cos(phase), temperature=temperature,
                       time=params.CONTROL_PERIOD * k)  # fmt: skip


def transition(cost: float = 0.3, mismatch: float = 0.02, failed: bool = False) -> Transition:
    return Transition(observation(0), params.H_LOW, ZERO, ZERO, observation(1), params.H_LOW, ZERO, cost,
                      mismatch, failed)  # fmt: skip


def setpoint(k: int) -> float:
    """The setpoint switches every 70 steps."""
    return params.H_LOW if (k // 70) % 2 == 0 else params.H_HIGH


def episode(learner: TileDpgLearner, rng: np.random.Generator, start: int, steps: int,
            first_action: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray]:  # fmt: skip
    """Act and learn along a fixed path; returns the actions and the last (pending) action."""
    if first_action is None:
        first_action = learner.act(observation(start), setpoint(start), ZERO, rng)
    action = first_action
    actions = [action]
    for k in range(start, start + steps):
        nxt = learner.act(observation(k + 1), setpoint(k + 1), ZERO, rng)
        cost = float(np.sum((action - 0.5) ** 2))
        step = Transition(observation(k), setpoint(k), action, ZERO, observation(k + 1), setpoint(k + 1), nxt,
                          cost, 0.1 * cost, False)  # fmt: skip
        learner.update(step)
        action = nxt
        actions.append(action)
    return actions, action


@pytest.mark.parametrize("cls", PLUGINS.values(), ids=PLUGINS.keys())
def test_conformance(cls: type) -> None:
    check_learner(cls)


@pytest.mark.parametrize("name", PLUGINS)
def test_entry_points_resolve_to_the_plugins(name: str) -> None:
    assert load_plugin("learners", name) is PLUGINS[name]


def test_needs_controller() -> None:
    assert (DpgLearner.needs_controller, CalLearner.needs_controller, MpmlLearner.needs_controller) == (
        False, True, True,
    )  # fmt: skip


def test_rewards() -> None:
    dpg, cal, mpml = (cls(cls.Config()) for cls in (DpgLearner, CalLearner, MpmlLearner))
    assert dpg.reward(transition(cost=0.3)) == -0.3
    assert dpg.reward(transition(failed=True)) == -100.0
    assert cal.reward(transition(cost=0.3)) == -0.3
    assert cal.reward(transition(failed=True)) == -100.0
    assert mpml.reward(transition(mismatch=0.02)) == -0.02
    assert mpml.reward(transition(mismatch=0.02, failed=True)) == -0.02
    paper_cal = CalLearner(CalLearner.Config(failure_reward="signal"))  # paper V.C: R_a not used
    assert paper_cal.reward(transition(cost=0.3, failed=True)) == -0.3
    assert MpmlLearner(MpmlLearner.Config(failure_reward=-5.0)).reward(transition(failed=True)) == -5.0


def test_the_reward_reaches_the_critic() -> None:
    cases: list[tuple[type[TileDpgLearner], bool, float]] = [
        (DpgLearner, True, -100.0), (CalLearner, False, -0.3), (MpmlLearner, False, -0.02),
    ]  # fmt: skip
    for cls, failed, expected in cases:
        learner = cls(cls.Config())
        t = transition(cost=0.3, mismatch=0.02, failed=failed)
        learner.update(t)  # all values 0 before: delta = r
        value = learner.core.values(learner.state_input(t.obs, t.h_ref))[0]
        assert value == pytest.approx(0.1 * expected, rel=1e-12)  # beta_v * delta


def test_config_defaults_and_validation() -> None:
    cfg = CalLearner.Config(gamma=0.99)
    assert (cfg.gamma, cfg.ou_theta, cfg.ou_sigma, cfg.use_temperature, cfg.failure_reward) == (
        0.99, 0.5, 0.005, False, -100.0,
    )  # fmt: skip
    for bad in ({"gamma": 1.0}, {"gamma": -0.1}, {"alpha": 0.0}, {"beta_v": -1.0}, {"ou_sigma": -0.1},
                {"angle_tile": 0.0}, {"trace_decay": 1.5}, {"alpha": float("nan")}, {"lambda": 0.5},
                {"failure_reward": "none"}):  # fmt: skip
        with pytest.raises(ValidationError):
            MpmlLearner.Config(**bad)
    with pytest.raises(ValidationError):
        cfg.gamma = 0.5  # type: ignore[misc]
    for field in MpmlLearner.Config.model_fields.values():
        assert field.description, field


def test_temperature_enters_the_state_only_when_asked() -> None:
    hot = observation(0, temperature=38.0)
    assert MpmlLearner(MpmlLearner.Config()).state_input(hot, 0.28)[8] == 25.0
    assert MpmlLearner(MpmlLearner.Config(use_temperature=True)).state_input(hot, 0.28)[8] == 38.0
    learner = MpmlLearner(MpmlLearner.Config(use_temperature=True, beta_a=1.0, alpha=1.0))
    a = np.full(4, 0.5)
    for _ in range(2):
        learner.update(Transition(hot, 0.28, a, ZERO, hot, 0.28, a, 0.0, -1.0, True))
    cold = observation(0, temperature=18.0)  # a different temperature tile: nothing learned there
    assert learner.act(hot, 0.28, ZERO, None).any() and not learner.act(cold, 0.28, ZERO, None).any()


@pytest.mark.parametrize("use_temperature", [False, True])
@pytest.mark.parametrize("cls", PLUGINS.values(), ids=PLUGINS.keys())
def test_each_lends_its_state_bounds_and_action_limit_to_an_outside_agent(cls: type, use_temperature: bool) -> None:
    learner = cls(cls.Config(use_temperature=use_temperature))
    assert isinstance(learner, SignalLearner) and learner.action_limit == params.VOLTAGE_LIMIT
    low, high = learner.state_bounds(params.H_LOW, params.H_HIGH)
    for k, h_ref in ((0, params.H_LOW), (40, params.H_HIGH)):
        state = learner.state_input(observation(k, temperature=61.0), h_ref)
        assert state.shape == low.shape == high.shape == (10,) and np.all((low <= state) & (state <= high))
    assert (low[9], high[9]) == (params.H_LOW, params.H_HIGH)
    assert (low[8] == high[8] == 25.0) != use_temperature, "a fixed temperature input is one value"


def test_same_seed_same_actions() -> None:
    runs = []
    for _ in range(2):
        learner = MpmlLearner(MpmlLearner.Config(ou_sigma=0.05))
        runs.append(np.array(episode(learner, np.random.default_rng(42), 0, 150)[0]))
    np.testing.assert_array_equal(runs[0], runs[1])
    other = episode(MpmlLearner(MpmlLearner.Config(ou_sigma=0.05)), np.random.default_rng(43), 0, 150)[0]
    assert not np.array_equal(runs[0], np.array(other))


@pytest.mark.parametrize("cls", PLUGINS.values(), ids=PLUGINS.keys())
def test_restore_mid_episode_continues_bit_identically(cls: type[TileDpgLearner]) -> None:
    config = cls.Config(ou_sigma=0.05)
    straight = cls(config)
    rng = np.random.default_rng(5)
    _, pending = episode(straight, rng, 0, 120)
    snap = straight.snapshot()
    rng_state = rng.bit_generator.state
    rest, _ = episode(straight, rng, 120, 120, first_action=pending)

    resumed = cls(config)
    resumed.restore({k: v.copy() for k, v in snap.items()})
    rng2 = np.random.default_rng()
    rng2.bit_generator.state = rng_state
    again, _ = episode(resumed, rng2, 120, 120, first_action=pending)
    np.testing.assert_array_equal(np.array(again), np.array(rest))
    for name, value in straight.snapshot().items():
        np.testing.assert_array_equal(resumed.snapshot()[name], value, err_msg=name)
    assert straight.core.active_traces > 0  # the checkpoint really was mid-episode


def test_snapshot_is_plain_float_arrays_that_survive_npz(tmp_path: Path) -> None:
    learner = CalLearner(CalLearner.Config(ou_sigma=0.05))
    episode(learner, np.random.default_rng(0), 0, 50)
    snap = learner.snapshot()
    assert all(v.dtype == np.float64 for v in snap.values())
    np.savez(tmp_path / "ckpt.npz", **cast(dict[str, Any], snap))
    with np.load(tmp_path / "ckpt.npz", allow_pickle=False) as loaded:
        twin = CalLearner(CalLearner.Config(ou_sigma=0.05))
        twin.restore(dict(loaded))
    obs = observation(17)
    expected = learner.act(obs, params.H_LOW, ZERO, None)
    np.testing.assert_array_equal(twin.act(obs, params.H_LOW, ZERO, None), expected)


def test_restore_rejects_a_foreign_checkpoint() -> None:
    learner = MpmlLearner(MpmlLearner.Config())
    episode(learner, np.random.default_rng(0), 0, 10)
    snap = learner.snapshot()
    with pytest.raises(RunError, match="ou_noise"):
        learner.restore({k: v for k, v in snap.items() if k != "ou_noise"})
    with pytest.raises(RunError, match="tile widths"):
        MpmlLearner(MpmlLearner.Config(angle_tile=0.3)).restore(snap)
    with pytest.raises(RunError, match="tile_coords"):
        learner.restore({**snap, "tile_coords": snap["tile_coords"][:-1]})


@pytest.mark.parametrize("ends", [True, False])
def test_a_setpoint_switch_ends_the_sub_episode_as_in_the_original(ends: bool) -> None:
    learner = MpmlLearner(MpmlLearner.Config(switch_ends_episode=ends))
    low, high = observation(0), observation(1)
    a = np.full(4, 0.2)
    for _ in range(2):  # give the high-setpoint state a value and an advantage
        learner.update(Transition(high, params.H_HIGH, a, ZERO, high, params.H_HIGH, a, 0.0, 1.0, True))
    learner.reset()
    s, s_next = learner.state_input(low, params.H_LOW), learner.state_input(high, params.H_HIGH)
    v_next, q_next, mu_next = learner.core.values(s_next)
    assert v_next != 0.0
    switch = Transition(low, params.H_LOW, a, ZERO, high, params.H_HIGH, ZERO, 0.0, 0.5, False)
    learner.update(switch)
    bootstrap = 0.0 if ends else 0.97 * (v_next + float(q_next @ (ZERO - mu_next)))
    assert learner.core.values(s)[0] == pytest.approx(0.1 * (-0.5 + bootstrap), rel=1e-12)
    assert (learner.core.active_traces == 0) == ends


@pytest.mark.parametrize("ends", [True, False])
def test_exploration_noise_restarts_at_a_setpoint_switch(ends: bool) -> None:
    learner = MpmlLearner(MpmlLearner.Config(switch_ends_episode=ends, ou_sigma=0.1))
    rng = np.random.default_rng(0)
    for k in range(5):
        learner.act(observation(k), params.H_LOW, ZERO, rng)
    before = learner.noise.state.copy()
    draw = np.random.default_rng(1)
    learner.act(observation(5), params.H_HIGH, ZERO, np.random.default_rng(1))
    innovation = 0.1 * draw.standard_normal(4)
    expected = innovation if ends else 0.5 * before + innovation
    np.testing.assert_allclose(learner.noise.state, expected, rtol=1e-12)


def test_update_rejects_wrong_action_shapes() -> None:
    learner = MpmlLearner(MpmlLearner.Config())
    t = transition()
    with pytest.raises(ActionError, match="shape"):
        learner.update(Transition(t.obs, t.h_ref, np.zeros(3), ZERO, t.next_obs, t.h_ref, ZERO, 0, 0, False))


def test_exported_policy_matches_the_greedy_action(tmp_path: Path) -> None:
    learner = MpmlLearner(MpmlLearner.Config(ou_sigma=0.05, beta_a=0.5, alpha=0.5, use_temperature=True))
    episode(learner, np.random.default_rng(0), 0, 400)
    arrays = learner.policy_arrays()
    assert 0 < len(arrays["keys"]) <= learner.core.touched
    np.savez(tmp_path / "policy.npz", **cast(dict[str, Any], arrays))
    with np.load(tmp_path / "policy.npz", allow_pickle=False) as loaded:
        policy = GreedyPolicy(dict(loaded))
    for k in [0, 3, 100, 399, 5000]:  # visited states and one far away
        obs = observation(k, temperature=30.0)
        x = policy.input(obs.q, obs.qdot, obs.temperature, params.H_LOW)
        np.testing.assert_array_equal(policy(x), learner.act(obs, params.H_LOW, ZERO, None))
    assert np.abs(policy(policy.input(observation(3).q, observation(3).qdot, 30.0, params.H_LOW))).max() > 0


def test_the_policy_module_needs_numpy_only() -> None:
    code = (
        "import sys; import mpmlctl_plugins.learners.policy; "
        "bad = [m for m in ('mpmlctl', 'pydantic', 'casadi', 'pybullet') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def offset_task(learner: TileDpgLearner, steps: int, seed: int) -> np.ndarray:
    """A toy mismatch: the plant lags the model by 0.01 rad per V of uncompensated offset c."""
    c = np.array([1.0, -0.6, 0.3, 0.0])
    rng = np.random.default_rng(seed)
    learner.reset()
    obs = observation(0)
    action = learner.act(obs, params.H_LOW, ZERO, rng)
    for k in range(steps):
        nxt = observation(k % 20 + 1)
        next_action = learner.act(nxt, params.H_LOW, ZERO, rng)
        mismatch = 0.01 * float(np.linalg.norm(action - c))
        learner.update(Transition(obs, params.H_LOW, action, ZERO, nxt, params.H_LOW, next_action, 0.0,
                                  mismatch, False))  # fmt: skip
        obs, action = nxt, next_action
    greedy = np.array([learner.act(observation(k), params.H_LOW, ZERO, None) for k in range(1, 21)])
    errors: np.ndarray = greedy - c
    return errors


def test_mpml_learns_to_compensate_a_constant_offset() -> None:
    # gamma 0: the mismatch can be driven to zero step by step (paper, Corollary 1).
    fast = MpmlLearner.Config(ou_sigma=0.05, alpha=0.5, beta_a=0.5, gamma=0.0)
    errors = offset_task(MpmlLearner(fast), 3000, seed=0)
    assert np.abs(errors).max() < 0.3  # from 1.0 V at the start
    discounted = MpmlLearner.Config(ou_sigma=0.05, alpha=0.5, beta_a=0.5)
    errors = offset_task(MpmlLearner(discounted), 4000, seed=0)
    assert np.linalg.norm(errors, axis=1).max() < 0.5  # from 1.2 V at the start
