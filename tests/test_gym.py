"""mpmlctl/Leo-v0: Gymnasium's API, the core loop's transitions exactly, seeding, and bad input refused."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpmlctl.gym  # noqa: F401 (registers the id)
from mpmlctl.contracts import FloatArray, Observation, Transition
from mpmlctl.errors import ConfigError, RunError
from mpmlctl.gym import InvalidActionError, LeoEnv
from mpmlctl.leo import params
from mpmlctl.profiles import load_profile
from mpmlctl.task import SquatTask
from mpmlctl.training import build_loop

SHORT = ["task.episode_duration=0.6"]
"""20 steps an episode."""


def unwrapped(env: gymnasium.Env[Any, Any]) -> LeoEnv:
    leo = env.unwrapped
    assert isinstance(leo, LeoEnv)
    return leo


@pytest.fixture(scope="module")
def nmpc_env() -> Iterator[LeoEnv]:
    """MPML on the compiled plant with Coulomb friction, short episodes (made once: the NMPC takes a second)."""
    env = gymnasium.make("mpmlctl/Leo-v0", profile="coulomb-mpml", overrides=SHORT)
    yield unwrapped(env)
    env.close()


@pytest.fixture
def dpg_profile(write_profile: Callable[[str, str], Path], fast_learner_toml: str) -> str:
    """DPG alone (no nominal controller, failure reward -100) on the compiled Coulomb plant, 30-step episodes."""
    return str(write_profile("fast", fast_learner_toml))


class Replay:
    """A learner stub for the core loop: plays ``actions`` in order and keeps the transitions it is given."""

    needs_controller = False

    def __init__(self, actions: list[FloatArray]) -> None:
        self.actions = iter(actions)
        self.transitions: list[Transition] = []

    def reset(self) -> None: ...

    def act(self, obs: Observation, h_ref: float, u_nominal: FloatArray, rng: object) -> FloatArray:
        return next(self.actions, np.zeros(4))

    def update(self, transition: Transition) -> None:
        self.transitions.append(transition)


def core_episode(profile: str, overrides: list[str], pose: int, actions: list[FloatArray]) -> tuple[Any, ...]:
    """The core loop's episode with ``actions`` as the learner's: its transitions, the plant state after each
    step, its result, and the profile's own learner (whose reward the environment gives)."""
    loop = build_loop(load_profile(profile, overrides))
    own, replay = loop.learner, Replay(actions)
    loop.learner = replay  # type: ignore[assignment]
    plant, real_step, states = loop.plant, loop.plant.step, []

    def step(u: FloatArray) -> Observation:
        obs = real_step(u)
        states.append(plant.state)  # type: ignore[attr-defined]
        return obs

    plant.step = step  # type: ignore[method-assign]
    result = loop.episode(pose, rng=None, learn=True)
    plant.close()
    return replay.transitions, states, result, own


def env_episode(env: LeoEnv, pose: int, actions: list[FloatArray]) -> list[tuple[Any, ...]]:
    """(obs, reward, terminated, truncated, info, plant state) of each step until the episode ends."""
    env.reset(options={"pose": pose})
    steps = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        steps.append((obs, reward, terminated, truncated, info, env.loop.plant.state))  # type: ignore[attr-defined]
        if terminated or truncated:
            break
    return steps


def same_as_the_core_loop(
    env: LeoEnv, profile: str, overrides: list[str], pose: int, actions: list[FloatArray]
) -> list[tuple[Any, ...]]:
    """Assert the environment's episode equals the core loop's under the same actions; return its steps."""
    steps = env_episode(env, pose, actions)
    transitions, states, result, learner = core_episode(profile, overrides, pose, actions)
    assert len(steps) == len(transitions) == len(states) == result.steps
    for (obs, reward, terminated, _, _, state), t, plant_state in zip(steps, transitions, states, strict=True):
        assert np.array_equal(obs, learner.state_input(t.next_obs, t.next_h_ref))
        assert reward == learner.reward(t)
        assert terminated == t.failed
        assert np.array_equal(state, plant_state)
    assert steps[-1][2] or steps[-1][3], "the last step ends the episode"
    assert steps[-1][4]["episode_result"] == result
    return steps


def test_passes_gymnasiums_env_checker(nmpc_env: LeoEnv) -> None:
    check_env(nmpc_env)


@pytest.mark.parametrize("pose", [0, 1])
def test_transitions_equal_the_core_loops_under_the_nominal_controller(nmpc_env: LeoEnv, pose: int) -> None:
    actions = list(np.random.default_rng(pose).uniform(-1.0, 1.0, size=(20, 4)))
    steps = same_as_the_core_loop(nmpc_env, "coulomb-mpml", SHORT, pose, actions)
    assert len(steps) == 20 and steps[-1][3] and not any(s[2] for s in steps), "truncated at 0.6 s, never terminated"


def test_a_fall_terminates_with_the_learners_failure_reward_as_in_the_core_loop(dpg_profile: str) -> None:
    env = LeoEnv(dpg_profile)
    steps = same_as_the_core_loop(env, dpg_profile, [], 0, [np.array([-8.0, 8.0, 8.0, 0.0])] * 30)
    assert steps[-1][2] and not steps[-1][3] and len(steps) < 30, "the robot fell before the time limit"
    assert steps[-1][1] == -100.0, "dpg's failure_reward"
    with pytest.raises(gymnasium.error.ResetNeeded, match="call reset"):
        env.step(np.zeros(4))
    env.close()


def test_info_carries_the_steps_and_the_episodes_counts(nmpc_env: LeoEnv) -> None:
    steps = env_episode(nmpc_env, 0, [np.zeros(4)] * 20)
    info = steps[-1][4]
    assert {"cost", "mismatch", "switched", "violation", "switches", "violations", "fallbacks"} <= info.keys()
    result = info["episode_result"]
    assert (info["switches"], info["violations"], info["fallbacks"]) == (
        result.switches, result.violations, result.fallbacks)  # fmt: skip
    assert sum(s[4]["cost"] for s in steps) == pytest.approx(result.cost, rel=1e-12)
    assert "u_nominal" in steps[0][4] and "u_nominal" not in info


def test_an_action_beyond_the_bound_is_clipped_to_it_as_the_learners_clip_theirs(nmpc_env: LeoEnv) -> None:
    limit = params.VOLTAGE_LIMIT
    beyond = env_episode(nmpc_env, 1, [np.array([30.0, -30.0, 0.5, -0.5])] * 3)
    at = env_episode(nmpc_env, 1, [np.array([limit, -limit, 0.5, -0.5])] * 3)
    assert all(np.array_equal(x[5], y[5]) for x, y in zip(beyond, at, strict=True))


def test_same_seed_same_rollout_and_the_start_drawn_as_training_draws_it(dpg_profile: str) -> None:
    env = LeoEnv(dpg_profile, ["task.randomize_starts=true"])
    actions = list(np.random.default_rng(9).uniform(-2.0, 2.0, size=(30, 4)))

    def rollout(seed: int) -> list[FloatArray]:
        obs, _ = env.reset(seed=seed)
        seen = [obs]
        for a in actions:
            obs, reward, terminated, truncated, _ = env.step(a)
            seen.append(np.append(obs, reward))
            if terminated or truncated:
                break
        return seen

    first = rollout(3)
    assert all(np.array_equal(x, y) for x, y in zip(first, rollout(3), strict=True))
    assert not np.array_equal(first[0], rollout(4)[0])
    q0, h_ref = SquatTask(env.profile.task).start(np.random.default_rng(3))
    assert np.array_equal(first[0][:4], q0) and first[0][9] == h_ref
    env.close()


@pytest.mark.parametrize(
    ("action", "problem"),
    [(np.zeros(3), r"shape \(3,\)"), (np.array([0.0, np.nan, 0.0, 0.0]), "non-finite"), ("four", "4 voltages")],
)
def test_a_bad_action_is_refused_and_nothing_reaches_the_plant(nmpc_env: LeoEnv, action: Any, problem: str) -> None:
    nmpc_env.reset(options={"pose": 0})
    before = nmpc_env.loop.plant.state  # type: ignore[attr-defined]
    with pytest.raises(InvalidActionError, match=problem) as info:
        nmpc_env.step(action)
    assert isinstance(info.value, gymnasium.error.InvalidAction)
    assert np.array_equal(nmpc_env.loop.plant.state, before)  # type: ignore[attr-defined]
    obs, *_ = nmpc_env.step(np.zeros(4))  # the episode goes on
    assert obs[9] == params.H_HIGH


@pytest.mark.parametrize("options", [{"pose": 2}, {"start": 0}])
def test_bad_reset_options_are_refused(nmpc_env: LeoEnv, options: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="pose"):
        nmpc_env.reset(options=options)


def test_an_unknown_profile_or_one_without_a_learner_is_refused_in_one_line() -> None:
    with pytest.raises(ConfigError, match="unknown profile 'coulomb-mpmll'; did you mean 'coulomb-mpml'"):
        gymnasium.make("mpmlctl/Leo-v0", profile="coulomb-mpmll")
    with pytest.raises(ConfigError, match=r"'coulomb-nmpc': no \[learner\] section.*learner.plugin=mpml"):
        gymnasium.make("mpmlctl/Leo-v0", profile="coulomb-nmpc")


def test_overrides_reach_the_profile_and_close_closes_the_plant(dpg_profile: str) -> None:
    env = gymnasium.make("mpmlctl.gym:mpmlctl/Leo-v0", profile=dpg_profile, overrides=["plant.friction.voltage=0.3"])
    leo = unwrapped(env)
    assert leo.profile.resolved()["plant"]["friction"]["voltage"] == 0.3
    env.reset(seed=0)
    env.close()
    env.close()
    with pytest.raises(RunError, match="closed"):
        leo.loop.plant.reset(params.SITTING)
