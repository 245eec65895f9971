"""Conformance checks for plugin authors, in the spirit of Gymnasium's ``check_env``.

Call them from your own tests, for example ``check_controller(MyController)``. Each raises
``AssertionError`` naming the plugin and what was wrong.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.errors import ActionError
from mpmlctl.leo import params
from mpmlctl.registry import Group, protocol_problems

N = params.N_JOINTS


def _require(condition: bool, who: str, what: str) -> None:
    if not condition:
        raise AssertionError(f"{who}: {what}")


def _build(cls: type[Any], group: Group, config: BaseModel | None) -> Any:
    who = getattr(cls, "__name__", repr(cls))
    problems = protocol_problems(cls, group)
    _require(not problems, who, "; ".join(problems))
    return cls(config if config is not None else cls.Config())


def _is_action(value: object) -> bool:
    return isinstance(value, np.ndarray) and value.shape == (N,) and bool(np.all(np.isfinite(value)))


def _check_observation(obs: object, who: str) -> Observation:
    _require(isinstance(obs, Observation), who, f"expected an Observation, got {type(obs).__name__}")
    assert isinstance(obs, Observation)
    for field in ("q", "qdot"):
        value = getattr(obs, field)
        _require(_is_action(value), who, f"observation.{field} must be a finite float array of shape (4,)")
    _require(np.isfinite(obs.temperature) and np.isfinite(obs.time), who, "temperature and time must be finite")
    return obs


def _check_state(state: object, who: str) -> State:
    _require(isinstance(state, dict), who, "snapshot() must return a dict of numpy arrays")
    assert isinstance(state, dict)
    for key, value in state.items():
        _require(isinstance(key, str) and isinstance(value, np.ndarray), who, f"snapshot entry {key!r} is not an array")
        _require(value.dtype != object, who, f"snapshot entry {key!r} has dtype object (would need pickle)")
    return state


def check_plant(cls: type[Any], config: BaseModel | None = None) -> None:
    """Reset, step, action validation, snapshot and close of a simulated or real plant."""
    who = f"plant {cls.__name__}"
    plant = _build(cls, "plants", config)
    try:
        _require(
            plant.dt > 0 and isinstance(plant.realtime, bool) and isinstance(plant.teleports, bool),
            who,
            "dt > 0, realtime and teleports (bool) are required attributes",
        )
        obs = _check_observation(plant.reset(params.STANDING.copy()), who)
        _require(obs.time == 0.0, who, "reset() must start the episode clock at 0")
        if plant.teleports:
            _require(np.allclose(obs.q, params.STANDING, atol=1e-9), who, "reset(q) must place the robot at q")
        nxt = _check_observation(plant.step(np.zeros(N)), who)
        _require(abs(nxt.time - plant.dt) < 1e-9, who, "step() must advance time by dt")
        for bad in (np.full(N, np.nan), np.array([0.0, np.inf, 0.0, 0.0]), np.zeros(3)):
            try:
                plant.step(bad)
            except ActionError:
                pass
            else:
                raise AssertionError(f"{who}: step({bad!r}) must raise ActionError")
        again = _check_observation(plant.step(np.zeros(N)), who)
        _require(abs(again.time - 2 * plant.dt) < 1e-9, who, "a rejected action must leave the state unchanged")
        plant.restore(_check_state(plant.snapshot(), who))
    finally:
        plant.close()
        plant.close()


def _observation(q: FloatArray, time: float = 0.0) -> Observation:
    return Observation(q=q.copy(), qdot=np.zeros(N), temperature=params.AMBIENT_TEMPERATURE, time=time)


def check_controller(cls: type[Any], config: BaseModel | None = None) -> None:
    """Finite bounded actions, determinism, info counters and snapshot/restore of a controller."""
    who = f"controller {cls.__name__}"
    first, second = _build(cls, "controllers", config), _build(cls, "controllers", config)
    obs = _observation(params.STANDING)
    actions = []
    for ctrl in (first, second):
        ctrl.reset(obs, params.H_LOW)
        actions.append(ctrl.act(obs, params.H_LOW))
    _require(_is_action(actions[0]), who, "act() must return a finite float array of shape (4,)")
    _require(bool(np.all(np.abs(actions[0]) <= params.VOLTAGE_LIMIT)), who, "act() exceeds the voltage limit")
    _require(np.array_equal(actions[0], actions[1]), who, "act() must be deterministic for the same input")
    info = first.info
    _require(all(isinstance(v, float) for v in info.values()), who, "info must map names to floats")
    state = _check_state(first.snapshot(), who)
    later = _observation(params.STANDING, params.CONTROL_PERIOD)
    expected = first.act(later, params.H_LOW)
    second.restore(state)
    _require(
        np.array_equal(second.act(later, params.H_LOW), expected),
        who,
        "restore(snapshot()) must reproduce the next action exactly",
    )


def check_learner(cls: type[Any], config: BaseModel | None = None) -> None:
    """Actions, exploration, updates and exact snapshot/restore of a learner."""
    who = f"learner {cls.__name__}"
    learner = _build(cls, "learners", config)
    _require(isinstance(learner.needs_controller, bool), who, "needs_controller must be a bool")
    learner.reset()
    obs, u0 = _observation(params.STANDING), np.zeros(N)
    greedy = learner.act(obs, params.H_LOW, u0, None)
    _require(_is_action(greedy), who, "act() must return a finite float array of shape (4,)")
    rng = np.random.default_rng(0)
    a = learner.act(obs, params.H_LOW, u0, rng)
    nxt = _observation(params.STANDING + 0.01, params.CONTROL_PERIOD)
    a_next = learner.act(nxt, params.H_LOW, u0, rng)
    step = Transition(obs, params.H_LOW, a, u0, nxt, params.H_LOW, a_next, cost=0.5, mismatch=0.01, failed=False)
    state = _check_state(learner.snapshot(), who)
    learner.update(step)
    after = learner.act(nxt, params.H_LOW, u0, None)
    twin = _build(cls, "learners", config)
    twin.restore(state)
    twin.update(step)
    _require(
        np.array_equal(twin.act(nxt, params.H_LOW, u0, None), after),
        who,
        "restore(snapshot()) then the same update must reproduce the greedy action exactly",
    )
