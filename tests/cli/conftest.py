"""Run folders for the eval and plot tests: short simulated runs, and runs of the real robot written as
``mpmlctl train --profile real-leo`` writes them (no robot needed to read them back)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.cli.app import console
from mpmlctl.episode import EpisodeResult
from mpmlctl.profiles import PluginSection, load_profile
from mpmlctl.runs import Checkpoint, RunFolder, package_versions
from mpmlctl.training import EPISODE_COLUMNS, METRIC_COLUMNS, metric_row

MakeRun = Callable[..., Path]
Refused = Callable[..., str]
NO_PORT = "/nonexistent/mpmlctl-test-port"
"""A serial port that cannot be opened: any attempt to reach the robot fails."""


@pytest.fixture
def no_plants(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """Fail any attempt to build a plant (in this process); yields the plugins asked for."""
    asked: list[str] = []
    original = PluginSection.build

    def build(self: PluginSection, group: Any) -> Any:
        if group == "plants":
            asked.append(self.plugin)
            raise AssertionError(f"a '{self.plugin}' plant was built")
        return original(self, group)

    monkeypatch.setattr(PluginSection, "build", build)
    yield asked


@pytest.fixture
def hardware_run() -> MakeRun:
    """Write a finished real-leo run folder: its final checkpoint holds one greedy test pair."""

    def make(root: Path, name: str = "20260101-000000-s0", dry_run: bool = False, profile_dry: bool = False) -> Path:
        overrides = [f"plant.port={NO_PORT}", *(["plant.dry_run=true"] if profile_dry else [])]
        profile = load_profile("real-leo", overrides)
        info: dict[str, Any] = {
            "profile": profile.name,
            "seed": 0,
            "steps": 600,
            "command": ["mpmlctl", "train", "--profile", "real-leo"],
            "versions": package_versions(),
            "status": "done",
            **({"dry_run": True} if dry_run else {}),
        }
        run = RunFolder.create(root / "real-leo" / name, profile.to_toml(), info)
        # pose, switches, L to the first switch, E to the first switch, summed squared mismatch over 500 steps
        pair = [(0, 7, 0.81, 0.52, 0.9), (1, 6, 0.46, 0.31, 0.8)]
        results = [EpisodeResult(p, 500, s, [], c, e, True, 2 * c, m, 0, 0, 0, 0) for p, s, c, e, m in pair]
        rows = [metric_row(600, 20, r) for r in results]
        ckpt = Checkpoint(600, 20, {"profile": profile.name, "seed": 0}, {}, rows, [])
        run.save_checkpoint(ckpt, METRIC_COLUMNS, EPISODE_COLUMNS, "final")
        run.write_tables(rows, METRIC_COLUMNS, [], EPISODE_COLUMNS)
        return run.path

    return make


@pytest.fixture(scope="module")
def fast_runs(tmp_path_factory: pytest.TempPathFactory, fast_learner_toml: str) -> Path:
    """Two seeds of the fast DPG profile on the compiled model (about a second each)."""
    root = tmp_path_factory.mktemp("fast-runs")
    profile = root / "fast.toml"
    profile.write_text(fast_learner_toml)
    for seed in ("0", "1"):
        args = ["train", "-p", str(profile), "--steps", "300", "--seed", seed, "--out", str(root / "runs")]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
    return root / "runs"


@pytest.fixture
def untested_run(runner: CliRunner, tmp_path: Path, stop_learning_at: Callable[[int], None]) -> Path:
    """A run stopped after checkpoints but before its first test episode, as a sweep's cell just started."""
    stop_learning_at(3)
    args = ["train", "-p", "ideal-mpml", "--steps", "3000", "--out", str(tmp_path / "untested")]
    overrides = ["--set", "training.test_every_episodes=5", "--set", "training.checkpoint_every_episodes=1"]
    assert runner.invoke(app, [*args, *overrides]).exit_code == 1
    (run,) = (tmp_path / "untested" / "ideal-mpml").iterdir()
    assert list((run / "checkpoints").iterdir()) and not (run / "final").exists()
    return run


@pytest.fixture
def refused(runner: CliRunner) -> Refused:
    """Run a command that must fail with one line on stderr holding every fragment, exit 2; returns the line."""

    def check(args: list[str], *fragments: str) -> str:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (result.exit_code, result.output)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in result.output, result.output
        for fragment in fragments:
            assert fragment in lines[0], lines[0]
        return lines[0]

    return check


PACE = ((600, 1000), (1200, 0), (600, 100))
"""(seconds, steps/s): 10 minutes at 1,000 steps/s, a 20-minute pause, 10 minutes at 100 steps/s. The
rate of the last minutes is 100 steps/s; the average since the start, 275."""


@pytest.fixture
def paced_steps(monkeypatch: pytest.MonkeyPatch) -> Callable[[], Iterator[int]]:
    """The console's clock under the test's control: each item is the step count after 10 more seconds of ``PACE``."""
    clock = [0.0]
    monkeypatch.setattr(console, "get_time", lambda: clock[0])

    def steps() -> Iterator[int]:
        done = 0
        for seconds, rate in PACE:
            for _ in range(seconds // 10):
                clock[0] += 10.0
                done += 10 * rate
                yield done

    return steps
