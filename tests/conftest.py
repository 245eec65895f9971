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


@pytest.fixture
def stop_learning_at(monkeypatch: pytest.MonkeyPatch) -> Callable[[int], None]:
    """``stop_learning_at(n)``: training then stops when a run has made n learning episodes, as at a fall on
    the robot (a HardwareError), keeping the run and its checkpoints. ``monkeypatch.undo()`` lifts it."""
    from mpmlctl.errors import HardwareError
    from mpmlctl.training import Trainer

    real = Trainer.learning_episode

    def stop_at(episode: int) -> None:
        def learning_episode(self: Trainer) -> object:
            if self.episodes == episode:
                raise HardwareError("fall: torso pitch 1.2 rad beyond 1.0 rad; torque switched off")
            return real(self)

        monkeypatch.setattr(Trainer, "learning_episode", learning_episode)

    return stop_at
