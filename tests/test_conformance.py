"""Every registered plugin, built-in or third-party, passes the conformance check of its group."""

from __future__ import annotations

import pytest

from mpmlctl.conformance import check_controller, check_learner, check_plant
from mpmlctl.registry import GROUPS, available, load_plugin

CHECKS = {"plants": check_plant, "controllers": check_controller, "learners": check_learner}
NEEDS_HARDWARE = {("plants", "dynamixel")}
"""Checked against the servo-bus emulator in tests/plugins/plants/dynamixel instead."""

PLUGINS = [(g, n) for g in GROUPS for n in sorted(available(g)) if (g, n) not in NEEDS_HARDWARE]


@pytest.mark.parametrize(("group", "name"), PLUGINS, ids=[f"{g}:{n}" for g, n in PLUGINS])
def test_registered_plugin_conforms(group: str, name: str) -> None:
    CHECKS[group](load_plugin(group, name))  # type: ignore[arg-type]
