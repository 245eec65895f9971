"""Conformance checks for plugin authors, in the spirit of Gymnasium's ``check_env``.

Call them from your own tests, for example ``check_learner(MyLearner)``, or run them on an installed
plugin with ``mpmlctl plugins --check NAME``. Each raises ``AssertionError`` naming the plugin and
what was wrong. Snapshots are checked the way a resume uses them: the component runs a while, is
snapshotted at an episode boundary, and a fresh instance restored from that snapshot must then give
exactly the same outputs as the original.
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import BaseModel

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.errors import ActionError, PluginError
from mpmlctl.leo import params
from mpmlctl.plugin_errors import joint_vector_problem
from mpmlctl.registry import GROUPS, KIND, Group, available, identity, load_plugin, protocol_problems

N = params.N_JOINTS
DT = params.CONTROL_PERIOD
PLANT_VOLTAGES = np.array([1.0, -1.0, 0.5, -0.5])
"""V: a small excitation, so that a plant's persistent state (temperatures) moves during the check."""


def _require(condition: bool, who: str, what: str) -> None:
    if not condition:
        raise AssertionError(f"{who}: {what}")


def _build(cls: type[Any], group: Group, config: BaseModel | None) -> Any:
    who = getattr(cls, "__name__", repr(cls))
    problems = protocol_problems(cls, group)
    _require(not problems, who, "; ".join(problems))
    return cls(config if config is not None else cls.Config())


def _vector(value: object, who: str, what: str) -> FloatArray:
    problem = joint_vector_problem(value)
    _require(problem is None, who, f"{what} returned {problem}")
    return value  # type: ignore[return-value]


def _check_observation(obs: object, who: str, method: str) -> Observation:
    _require(isinstance(obs, Observation), who, f"{method} must return an Observation, got {type(obs).__name__}")
    assert isinstance(obs, Observation)
    _vector(obs.q, who, f"{method}: observation.q")
    _vector(obs.qdot, who, f"{method}: observation.qdot")
    _require(
        np.isfinite(obs.temperature) and np.isfinite(obs.time), who, f"{method}: temperature and time must be finite"
    )
    return obs


def _check_state(state: object, who: str) -> State:
    """A copy of the snapshot (the core copies too: later calls must not change a taken snapshot)."""
    _require(isinstance(state, dict), who, "snapshot() must return a dict of numpy arrays")
    assert isinstance(state, dict)
    for key, value in state.items():
        _require(isinstance(key, str) and isinstance(value, np.ndarray), who, f"snapshot entry {key!r} is not an array")
        _require(value.dtype != object, who, f"snapshot entry {key!r} has dtype object (would need pickle)")
    return {key: np.array(value, copy=True) for key, value in state.items()}


def _same_outputs(expected: list[Any], resumed: list[Any], who: str, what: str) -> None:
    for i, (a, b) in enumerate(zip(expected, resumed, strict=True)):
        _require(
            np.array_equal(a, b),
            who,
            f"a fresh instance restored from snapshot() diverges from the original at {what} {i}"
            f" ({b} instead of {a}): snapshot() leaves out state that later outputs depend on",
        )


def _observation(k: int, offset: float = 0.0) -> Observation:
    """A synthetic state near the standing pose, different at every step k."""
    phase = 0.7 * k + np.arange(N)
    q = params.STANDING + offset + 0.02 * np.sin(phase)
    return Observation(q=q, qdot=0.1 * np.cos(phase), temperature=params.AMBIENT_TEMPERATURE, time=k * DT)


# --- plants ------------------------------------------------------------------------------------


def _plant_episode(plant: Any, who: str, steps: int) -> list[FloatArray]:
    """reset to the standing pose and ``steps`` steps of PLANT_VOLTAGES: every observation, flattened."""
    observations = [_check_observation(plant.reset(params.STANDING.copy()), who, "reset()")]
    observations += [_check_observation(plant.step(PLANT_VOLTAGES.copy()), who, "step()") for _ in range(steps)]
    return [np.concatenate([o.q, o.qdot, (o.temperature, o.time)]) for o in observations]


def check_plant(cls: type[Any], config: BaseModel | None = None) -> None:
    """Reset, step, action validation, close, and snapshots that survive a resume."""
    who = f"plant {cls.__name__}"
    plant = _build(cls, "plants", config)
    try:
        _require(
            plant.dt > 0 and isinstance(plant.realtime, bool) and isinstance(plant.teleports, bool),
            who,
            "dt > 0, realtime and teleports (bool) are required attributes",
        )
        obs = _check_observation(plant.reset(params.STANDING.copy()), who, "reset()")
        _require(obs.time == 0.0, who, "reset() must start the episode clock at 0")
        if plant.teleports:
            _require(np.allclose(obs.q, params.STANDING, atol=1e-9), who, "reset(q) must place the robot at q")
        nxt = _check_observation(plant.step(np.zeros(N)), who, "step()")
        _require(abs(nxt.time - plant.dt) < 1e-9, who, "step() must advance time by dt")
        for bad in (np.full(N, np.nan), np.array([0.0, np.inf, 0.0, 0.0]), np.zeros(3), np.zeros(5)):
            try:
                plant.step(bad)
            except ActionError:
                pass
            else:
                raise AssertionError(f"{who}: step({bad!r}) must raise ActionError")
        again = _check_observation(plant.step(np.zeros(N)), who, "step()")
        _require(abs(again.time - 2 * plant.dt) < 1e-9, who, "a rejected action must leave the state unchanged")
        if plant.realtime:
            _check_round_trip(plant, who)  # real hardware cannot replay an episode bit for bit
        else:
            _check_plant_resume(cls, config, plant, who)
    finally:
        plant.close()
        plant.close()


def _check_round_trip(plant: Any, who: str) -> None:
    state = _check_state(plant.snapshot(), who)
    plant.restore(state)
    again = _check_state(plant.snapshot(), who)
    _require(state.keys() == again.keys(), who, "snapshot() after restore(state) must have the keys of state")
    _same_outputs(list(state.values()), list(again.values()), who, "snapshot entry")


def _check_plant_resume(cls: type[Any], config: BaseModel | None, plant: Any, who: str) -> None:
    _plant_episode(plant, who, 5)
    state = _check_state(plant.snapshot(), who)
    expected = _plant_episode(plant, who, 3)
    twin = _build(cls, "plants", config)
    try:
        twin.restore(state)
        _same_outputs(expected, _plant_episode(twin, who, 3), who, "observation")
    finally:
        twin.close()


# --- controllers -------------------------------------------------------------------------------


def _control_episode(ctrl: Any, who: str, start: int, h_ref: float, steps: int) -> list[FloatArray]:
    """reset and ``steps`` calls of act() along a synthetic trajectory, every action checked."""
    ctrl.reset(_observation(start), h_ref)
    actions = []
    for k in range(start, start + steps):
        u = _vector(ctrl.act(_observation(k), h_ref), who, "act()")
        _require(
            bool(np.all(np.abs(u) <= params.VOLTAGE_LIMIT)),
            who,
            f"act() returned {u}, beyond ±{params.VOLTAGE_LIMIT} V",
        )
        info = ctrl.info
        _require(all(isinstance(v, float) for v in info.values()), who, "info must map names to floats")
        actions.append(u)
    return actions


def check_controller(cls: type[Any], config: BaseModel | None = None) -> None:
    """Finite bounded actions of shape (4,), determinism, info counters, and snapshots that survive a resume."""
    who = f"controller {cls.__name__}"
    first, second = _build(cls, "controllers", config), _build(cls, "controllers", config)
    episode = _control_episode(first, who, 0, params.H_LOW, 5)
    _same_outputs(episode, _control_episode(second, who, 0, params.H_LOW, 5), who, "act() of a second instance, action")
    state = _check_state(first.snapshot(), who)
    expected = _control_episode(first, who, 10, params.H_HIGH, 3)
    twin = _build(cls, "controllers", config)
    twin.restore(state)
    _same_outputs(expected, _control_episode(twin, who, 10, params.H_HIGH, 3), who, "action")


# --- learners ----------------------------------------------------------------------------------


def _nominal(k: int) -> FloatArray:
    """A nominal action, V, different at every step k."""
    u: FloatArray = 0.5 * np.sin(0.3 * k + np.arange(N))
    return u


def _learner_episode(learner: Any, who: str, rng: np.random.Generator | None, start: int, steps: int) -> list[Any]:
    """One episode as the core runs it: reset, act, and (when exploring) update with each transition.

    The setpoint switches half-way. Returns every action, so that two runs can be compared.
    """
    path = "exploring path (rng given)" if rng is not None else "greedy path (rng=None)"

    def act(k: int, h_ref: float) -> FloatArray:
        return _vector(learner.act(_observation(k), h_ref, _nominal(k), rng), who, f"act() in the {path}")

    learner.reset()
    h_ref = params.H_LOW
    a = act(start, h_ref)
    actions = [a]
    for k in range(start, start + steps):
        next_h_ref = params.H_HIGH if k - start >= steps // 2 else params.H_LOW
        a_next = act(k + 1, next_h_ref)
        if rng is not None:
            obs, nxt = _observation(k), _observation(k + 1)
            q_ideal = nxt.q - 0.001 * np.cos(k + np.arange(N))
            mismatch = float(np.linalg.norm(nxt.q - q_ideal))
            cost = 0.5 + 0.1 * np.sin(k)
            step = Transition(obs, h_ref, a, _nominal(k), nxt, next_h_ref, a_next, cost, mismatch, False, q_ideal)
            learner.update(step)
        actions.append(a_next)
        h_ref, a = next_h_ref, a_next
    return actions


def _train(learner: Any, who: str, rng: np.random.Generator, start: int) -> list[Any]:
    """A learning episode, then a greedy test episode, as training alternates them."""
    return _learner_episode(learner, who, rng, start, 8) + _learner_episode(learner, who, None, start, 4)


def check_learner(cls: type[Any], config: BaseModel | None = None) -> None:
    """Actions of shape (4,) when greedy and exploring, updates, and snapshots that survive a resume."""
    who = f"learner {cls.__name__}"
    learner = _build(cls, "learners", config)
    _require(isinstance(learner.needs_controller, bool), who, "needs_controller must be a bool")
    rng = np.random.default_rng(0)
    _train(learner, who, rng, 0)
    _train(learner, who, rng, 20)
    state, rng_at_snapshot = _check_state(learner.snapshot(), who), copy.deepcopy(rng)
    expected = _train(learner, who, rng, 40)
    twin = _build(cls, "learners", config)
    twin.restore(state)
    _same_outputs(expected, _train(twin, who, rng_at_snapshot, 40), who, "action")


CHECKS: dict[Group, Callable[[type[Any]], None]] = {
    "plants": check_plant,
    "controllers": check_controller,
    "learners": check_learner,
}
"""The check of each plugin group."""


def check_installed(name: str) -> list[str]:
    """Run the check of every group holding a plugin called ``name``; the identities of those that passed.

    What fails is a PluginError naming the plugin (entry point, distribution) and what was wrong.
    """
    groups = [group for group in GROUPS if name in available(group)]
    if not groups:
        known = sorted({n for group in GROUPS for n in available(group)})
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise PluginError(f"no plugin named '{name}'; {hint}known: {', '.join(known)} (see 'mpmlctl plugins')")
    passed = []
    for group in groups:
        who = identity(KIND[group], name)
        cls = load_plugin(group, name)
        try:
            CHECKS[group](cls)
        except AssertionError as exc:
            raise PluginError(f"{who} fails the conformance check: {exc}") from exc
        except Exception as exc:  # whatever the plugin's code raised stops the check
            detail = " ".join(str(exc).split())
            raise PluginError(f"{who} raised {type(exc).__name__} during the conformance check: {detail}") from exc
        passed.append(who)
    return passed
