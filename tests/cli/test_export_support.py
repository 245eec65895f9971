"""`mpmlctl export` of a run whose learner plugin has no export support says what the plugin must add."""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpmlctl import registry
from mpmlctl.cli import app


@pytest.fixture
def momentum_learner(monkeypatch: pytest.MonkeyPatch) -> None:
    def fake(group: str) -> list[EntryPoint]:
        extra = [EntryPoint("momentum", "fake_plugins:MomentumLearner", group)] if group == "mpmlctl.learners" else []
        return [*entry_points(group=group), *extra]

    monkeypatch.setattr(registry, "entry_points", fake)


@pytest.mark.usefixtures("momentum_learner")
def test_export_without_policy_arrays_says_what_to_add(
    runner: CliRunner, write_profile: Callable[[str, str], Path], tmp_path: Path
) -> None:
    profile = write_profile(
        "momentum", '[plant]\nplugin = "ideal"\n[learner]\nplugin = "momentum"\n[task]\nepisode_duration = 0.3\n'
    )
    trained = runner.invoke(app, ["train", "--profile", str(profile), "--steps", "20", "--out", str(tmp_path / "runs")])
    assert trained.exit_code == 0, trained.output
    (run,) = (tmp_path / "runs" / "momentum").iterdir()
    result = runner.invoke(app, ["export", str(run), "-o", str(tmp_path / "m.policy")])
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert "learner plugin 'momentum' cannot export a policy" in line
    assert "add policy_arrays() -> dict[str, numpy.ndarray]" in line and "load_policy(arrays)" in line
    assert not (tmp_path / "m.policy").exists()
