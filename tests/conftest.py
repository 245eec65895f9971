"""Shared fixtures: a CLI runner and profile files written into a temporary folder."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

FAST_LEARNER = """description = "fast learner profile for tests"
[plant]
plugin = "ideal"
friction = "coulomb"
[learner]
plugin = "dpg"
[task]
episode_duration = 0.9
[training]
test_every_episodes = 2
checkpoint_every_episodes = 2
"""
"""DPG on the compiled model with short episodes: a run of a few hundred steps takes about a second."""


@pytest.fixture(scope="session")
def fast_learner_toml() -> str:
    return FAST_LEARNER


@pytest.fixture
def fast_profile(write_profile: Callable[[str, str], Path]) -> Path:
    return write_profile("fast", FAST_LEARNER)


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture
def write_profile(tmp_path: Path) -> Callable[[str, str], Path]:
    def write(name: str, text: str) -> Path:
        path = tmp_path / f"{name}.toml"
        path.write_text(text, encoding="utf-8")
        return path

    return write
