"""plugin_call and checked_action: what plugin code raises or returns, reported in one line naming the plugin."""

from __future__ import annotations

import numpy as np
import pytest

from mpmlctl.errors import ActionError, HardwareError, PluginError
from mpmlctl.plugin_errors import checked_action, plugin_call
from mpmlctl.registry import identity

LEARNER = identity("learner", "mpml")


def test_exception_in_plugin_code_becomes_one_line_naming_plugin_and_method() -> None:
    original = ValueError("weights\nexploded")
    with pytest.raises(PluginError) as caught, plugin_call("learner", "mpml", "act"):
        raise original
    assert str(caught.value) == f"{LEARNER} raised ValueError in act: weights exploded"
    assert "distribution mpmlctl" in str(caught.value)
    assert caught.value.__cause__ is original  # --debug shows its traceback


def test_the_tools_own_errors_and_interrupts_pass_unchanged() -> None:
    call = plugin_call("plant", "dynamixel", "step")
    with pytest.raises(HardwareError, match=r"^torque off$"), call:
        raise HardwareError("torque off")
    with pytest.raises(KeyboardInterrupt), call:
        raise KeyboardInterrupt
    with call:
        pass  # no exception: nothing happens, and the same instance serves every call


def test_a_valid_action_is_returned_as_is() -> None:
    action = np.array([0.1, -0.2, 0.0, 1.0])
    assert checked_action("learner", "mpml", "act", action) is action


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        (np.zeros(1), "returned shape (1,), expected exactly (4,)"),  # would broadcast silently
        (np.zeros(3), "returned shape (3,), expected exactly (4,)"),
        (np.zeros((4, 1)), "returned shape (4, 1), expected exactly (4,)"),
        (np.array([0.0, np.nan, 0.0, 0.0]), "returned a non-finite value"),
        (np.zeros(4, dtype=int), "returned dtype int64, expected a float dtype"),
        ([0.0, 0.0, 0.0, 0.0], "returned a list, expected a numpy float array of shape (4,)"),
    ],
)
def test_a_wrong_action_names_plugin_and_method(value: object, problem: str) -> None:
    with pytest.raises(ActionError) as caught:
        checked_action("learner", "mpml", "act", value)
    assert str(caught.value).startswith(f"{LEARNER}: act() {problem}")


def test_a_controller_action_of_shape_5() -> None:
    with pytest.raises(ActionError, match=r"^controller plugin 'nmpc' .*: act\(\) returned shape \(5,\)"):
        checked_action("controller", "nmpc", "act", np.zeros(5))
