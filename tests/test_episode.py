"""The closed loop checks what plugins return and names the plugin when its code fails."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpmlctl.contracts import Transition
from mpmlctl.episode import Loop, StepReport
from mpmlctl.errors import ActionError, PluginError
from mpmlctl.lockstep import make_call
from mpmlctl.profiles import load_profile
from mpmlctl.training import build_loop

NMPC_DPG = """description = "NMPC with a learner on the compiled model"
[plant]
plugin = "ideal"
[controller]
plugin = "nmpc"
[learner]
plugin = "cal"
[task]
episode_duration = 0.3
"""


@pytest.fixture
def loop(write_profile: Callable[[str, str], Path]) -> Loop:
    return build_loop(load_profile(str(write_profile("loop", NMPC_DPG))))


@pytest.mark.parametrize(
    ("returned", "problem"),
    [(np.zeros(1), "shape (1,)"), (np.zeros(3), "shape (3,)"), (np.full(4, np.nan), "non-finite"), ([0.0] * 4, "list")],
)
def test_a_bad_learner_action_is_refused_naming_the_plugin(loop: Loop, returned: Any, problem: str) -> None:
    loop.learner.act = lambda *args: returned  # type: ignore[method-assign, union-attr]
    with pytest.raises(ActionError, match=rf"learner plugin 'cal' .*act\(\) returned .*{re.escape(problem)}"):
        loop.episode(0, rng=None, learn=False)


def test_a_bad_controller_action_is_refused_naming_the_plugin(loop: Loop, monkeypatch: pytest.MonkeyPatch) -> None:
    def five_volts(cls: type, controllers: list[object], *columns: object) -> list[np.ndarray]:
        return [np.zeros(5) for _ in controllers]

    monkeypatch.setattr(type(loop.controller), "act_batch", classmethod(five_volts))  # what the loop calls
    with pytest.raises(ActionError, match=r"controller plugin 'nmpc' .*act\(\) returned shape \(5,\)"):
        loop.episode(0, rng=None, learn=False)


@pytest.mark.parametrize(("kind", "method"), [("plant", "step"), ("learner", "update"), ("controller", "reset")])
def test_an_exception_in_plugin_code_names_plugin_and_method(loop: Loop, kind: str, method: str) -> None:
    def broken(*args: Any) -> Any:
        raise ZeroDivisionError("inside the plugin")

    setattr(getattr(loop, kind), method, broken)
    with pytest.raises(PluginError, match=rf"{kind} plugin '.*' .*raised ZeroDivisionError in {method}") as info:
        loop.episode(np.random.default_rng(0), rng=np.random.default_rng(1), learn=True)
    assert isinstance(info.value.__cause__, ZeroDivisionError)


def test_transitions_carry_the_idealized_prediction(loop: Loop) -> None:
    seen: list[Transition] = []
    loop.learner.update = seen.append  # type: ignore[method-assign, union-attr]
    loop.episode(0, rng=np.random.default_rng(0), learn=True)
    assert seen
    for t in seen:
        predicted = loop.predict(t.obs.x, t.u_nominal)[:4]
        assert t.q_ideal is not None and np.array_equal(t.q_ideal, predicted)
        assert t.mismatch == pytest.approx(float(np.linalg.norm(t.next_obs.q - predicted)), rel=1e-15)


def test_each_step_is_reported_before_the_learner_acts_on_it(loop: Loop) -> None:
    """What ``mpmlctl.gym`` reads: the transition the learner will learn from (but its next action), and the totals."""
    episode = loop.episode_steps(0, rng=np.random.default_rng(0), learn=True)
    updates: list[Transition] = []
    loop.learner.update = updates.append  # type: ignore[method-assign, union-attr]
    reports, value, calls = [], None, []
    try:
        while True:
            item = episode.send(value)
            if isinstance(item, StepReport):
                reports.append(item)
                value = None
            else:
                calls.append((item.method, len(reports)))
                value = make_call(item)
    except StopIteration as stop:
        result = stop.value
    assert len(reports) == len(updates) == result.steps == 10
    others = [f.name for f in fields(Transition) if f.name != "next_action"]
    for report, update in zip(reports, updates, strict=True):
        assert all(getattr(report.transition, name) is getattr(update, name) for name in others)
        assert not report.transition.next_action.any()
    assert reports[-1].so_far is result
    assert calls[:3] == [("act", 0), ("act", 0), ("step", 0)], "nominal and learner act, then the plant steps"
    assert calls[3:6] == [("act", 1), ("act", 1), ("step", 1)], "the first step is reported before anyone acts again"
