"""Fixtures: an emulated servo bus in a child process per test."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from dxl_emulated import EmulatorProcess, Launcher, launcher


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Launcher]:
    started: list[EmulatorProcess] = []
    yield launcher(tmp_path, started)
    for emu in started:
        emu.stop()
