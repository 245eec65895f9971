"""`mpmlctl train`: bounds and refusals before a run exists, what run.json records, what the output says."""

from __future__ import annotations

import json
import sys
import types
from collections.abc import Callable, Iterator
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import pytest
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig
from test_info import fails_with
from typer.testing import CliRunner

from mpmlctl import registry
from mpmlctl.cli import app
from mpmlctl.cli import train as train_module
from mpmlctl.cli.train import LEGEND
from mpmlctl.errors import HardwareError
from mpmlctl.training import Progress as TrainProgress

WriteProfile = Callable[[str, str], Path]
FAKE_MODULE = "mpmlctl_test_train_plants"


class HardwareLikeConfig(IdealPlantConfig):
    dry_run: bool = False


class HardwareLikePlant(IdealPlant):
    """The compiled model with a dry_run setting, standing in for a hardware plant."""

    Config = HardwareLikeConfig


class FailsToStart(IdealPlant):
    def __init__(self, config: Any) -> None:
        raise OSError(2, "No such file or directory", "/dev/ttyUSB0")


class FailsAtFirstReset(IdealPlant):
    def reset(self, q: Any) -> Any:
        raise HardwareError("servo 3 does not answer; torque switched off")


@pytest.fixture
def fake_plants(monkeypatch: pytest.MonkeyPatch) -> None:
    module = types.ModuleType(FAKE_MODULE)
    plants = {"hardware-like": HardwareLikePlant, "fails-to-start": FailsToStart, "fails-at-reset": FailsAtFirstReset}
    for cls in plants.values():
        setattr(module, cls.__name__, cls)
    monkeypatch.setitem(sys.modules, FAKE_MODULE, module)
    real = registry.entry_points

    def entry_points(group: str) -> list[EntryPoint]:
        extra = [EntryPoint(name, f"{FAKE_MODULE}:{cls.__name__}", group) for name, cls in plants.items()]
        return [*real(group=group), *extra] if group == "mpmlctl.plants" else list(real(group=group))

    monkeypatch.setattr(registry, "entry_points", entry_points)


def profile_on(write_profile: WriteProfile, fast_learner_toml: str, plant: str) -> Path:
    return write_profile(plant, fast_learner_toml.replace('plugin = "ideal"', f'plugin = "{plant}"'))


def test_steps_beyond_the_bound_are_refused(
    runner: CliRunner,
    fast_profile: Path,
    write_profile: WriteProfile,
    fast_learner_toml: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def never(profile: object) -> None:
        raise AssertionError("a run of that many steps was started")

    monkeypatch.setattr(train_module, "build_loop", never)
    out = tmp_path / "runs"
    fails_with(
        runner,
        ["train", "--profile", str(fast_profile), "--steps", "100000000000000000000", "--out", str(out)],
        "--steps",
        "10^10",
    )
    huge = write_profile("huge", fast_learner_toml + "steps = 100_000_000_000\n")
    fails_with(runner, ["train", "--profile", str(huge), "--out", str(out)], "training.steps", "10^10")
    assert not out.exists()


def test_an_output_folder_that_cannot_exist_says_so(runner: CliRunner, fast_profile: Path) -> None:
    line = fails_with(runner, ["train", "--profile", str(fast_profile), "--out", "/proc/runs"], "'/proc/runs'")
    assert "cannot be created or written" in line and "MB free" not in line


@pytest.mark.usefixtures("fake_plants")
def test_a_dry_run_is_recorded_in_run_json(
    runner: CliRunner, write_profile: WriteProfile, fast_learner_toml: str, fast_profile: Path, tmp_path: Path
) -> None:
    hardware = profile_on(write_profile, fast_learner_toml, "hardware-like")
    for profile, dry in ((hardware, True), (fast_profile, False)):
        out = tmp_path / profile.stem
        args = ["train", "--profile", str(profile), "--steps", "60", "--out", str(out), *(["--dry-run"] * dry)]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        (run,) = (out / profile.stem).iterdir()
        assert json.loads((run / "run.json").read_text())["dry_run"] is dry


@pytest.mark.usefixtures("fake_plants")
@pytest.mark.parametrize(
    ("plant", "code", "fragment"),
    [("fails-to-start", 2, "plant plugin 'fails-to-start' (entry point mpmlctl_test_train_plants:FailsToStart"),
     ("fails-at-reset", 1, "servo 3 does not answer; torque switched off; nothing was saved yet")],
)  # fmt: skip
def test_a_plant_that_cannot_start_leaves_nothing_behind(
    runner: CliRunner,
    write_profile: WriteProfile,
    fast_learner_toml: str,
    tmp_path: Path,
    plant: str,
    code: int,
    fragment: str,
) -> None:
    profile = profile_on(write_profile, fast_learner_toml, plant)
    result = runner.invoke(app, ["train", "--profile", str(profile), "--steps", "60", "--out", str(tmp_path / "runs")])
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert not (tmp_path / "runs").exists()


def test_the_output_says_what_u_l_and_squats_mean(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--steps", "120", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "squats (mean of pair), L^u" in result.stdout  # the progress line of a log
    assert LEGEND in result.stdout.replace("\n", " ")  # wrapped to the console width
    assert "L^u/E^u from the sitting start to the upper setpoint" in LEGEND
    assert "L^l/E^l from standing to the lower one" in LEGEND


def test_a_runs_log_line_gives_the_rate_of_the_last_minutes(
    capsys: pytest.CaptureFixture[str], paced_steps: Callable[[], Iterator[int]]
) -> None:
    """After ``PACE``, the line at the next test pair says 100 steps/s, not the 275 averaged since the start."""
    total = 10_000_000
    trainer: Any = types.SimpleNamespace(
        profile=types.SimpleNamespace(name="p"), seed=0, total_steps=total, steps=0, episodes=0, metrics=[]
    )
    with train_module._progress_bar() as bar:
        show = train_module._display(bar, trainer, None)
        steps = 0
        for steps in paced_steps():
            show(TrainProgress(steps=steps, total=total, episodes=0, falls=0, violations=0))
        trainer.metrics.append({})  # a test pair was recorded: the log gets its line
        show(TrainProgress(steps=steps, total=total, episodes=0, falls=0, violations=0))
    (line,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("p s0: step")]
    assert line.startswith(f"p s0: step {steps}/{total}  100 steps/s"), line
