"""Lock-step training: runs trained together equal the same runs trained alone, and survive a kill."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from processes import start_with_checkpoints
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.errors import ActionError
from mpmlctl.lockstep import Call, drive, run_alone
from mpmlctl.profiles import load_profile
from mpmlctl.runs import RunFolder, load_checkpoint
from mpmlctl.training import Trainer, build_loop, train_together

NMPC_MPML = """description = "MPML on NMPC, compiled model with Coulomb friction, short episodes"
[plant]
plugin = "ideal"
friction = "coulomb"
[controller]
plugin = "nmpc"
[learner]
plugin = "mpml"
ou_sigma = 0.05
[task]
episode_duration = 0.6
randomize_starts = true
[training]
test_every_episodes = 3
checkpoint_every_episodes = 2
"""


@pytest.fixture
def nmpc_profile(write_profile: Callable[[str, str], Path]) -> Path:
    return write_profile("nmpc-mpml", NMPC_MPML)


def trainer(profile: Path, root: Path, seed: int, steps: int) -> Trainer:
    resolved = load_profile(str(profile))
    run = RunFolder.create(root / f"s{seed}-{steps}", resolved.to_toml(), {"profile": resolved.name, "seed": seed})
    return Trainer(resolved, build_loop(resolved), run, seed, steps)


def outcome(run: Path) -> tuple[dict[str, np.ndarray], str, str]:
    final = load_checkpoint(run / "final")
    return final.arrays, (run / "metrics.csv").read_text(), (run / "episodes.csv").read_text()


def assert_same(a: Path, b: Path) -> None:
    arrays_a, metrics_a, episodes_a = outcome(a)
    arrays_b, metrics_b, episodes_b = outcome(b)
    assert metrics_a == metrics_b and episodes_a == episodes_b
    assert arrays_a.keys() == arrays_b.keys()
    assert all(np.array_equal(arrays_a[k], arrays_b[k]) for k in arrays_a), "learner or controller state differs"


def test_runs_of_different_lengths_in_one_batch_equal_each_run_alone(nmpc_profile: Path, tmp_path: Path) -> None:
    budgets = {0: 150, 1: 260, 2: 90}
    batch = [trainer(nmpc_profile, tmp_path / "batch", seed, steps) for seed, steps in budgets.items()]
    results = train_together(batch, [None] * len(batch))
    assert not any(isinstance(r, Exception) for r in results)
    for seed, steps in budgets.items():
        alone = trainer(nmpc_profile, tmp_path / "alone", seed, steps)
        alone.train()
        assert_same(tmp_path / "batch" / f"s{seed}-{steps}", alone.run.path)


def test_a_failing_run_stops_alone_and_the_others_carry_on(nmpc_profile: Path, tmp_path: Path) -> None:
    batch = [trainer(nmpc_profile, tmp_path / "batch", seed, 200) for seed in range(3)]
    learner = batch[1].loop.learner
    assert learner is not None
    real_act = learner.act
    calls = 0

    def nan_after_a_while(*args: Any) -> np.ndarray:
        nonlocal calls
        calls += 1
        return np.full(4, np.nan) if calls > 40 else real_act(*args)

    learner.act = nan_after_a_while  # type: ignore[method-assign]
    results = train_together(batch, [None] * 3)
    assert isinstance(results[1], ActionError) and "non-finite" in str(results[1])
    for seed in (0, 2):
        assert not isinstance(results[seed], Exception)
        alone = trainer(nmpc_profile, tmp_path / "alone", seed, 200)
        alone.train()
        assert_same(batch[seed].run.path, alone.run.path)


def test_cli_seeds_make_one_ordinary_run_folder_each(runner: CliRunner, nmpc_profile: Path, tmp_path: Path) -> None:
    args = ["train", "--profile", str(nmpc_profile), "--steps", "120", "--seeds", "0-1,4"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "batch")])
    assert result.exit_code == 0, result.output
    runs = sorted((tmp_path / "batch" / nmpc_profile.stem).iterdir())
    assert [r.name.rsplit("-s", 1)[1] for r in runs] == ["0", "1", "4"]
    for run in runs:
        seed = run.name.rsplit("-s", 1)[1]
        single = ["train", "--profile", str(nmpc_profile), "--steps", "120", "--seed", seed]
        assert runner.invoke(app, [*single, "--out", str(tmp_path / seed)]).exit_code == 0
        (alone,) = (tmp_path / seed / nmpc_profile.stem).iterdir()
        assert_same(run, alone)


@pytest.mark.parametrize("bad", ["x", "3-1", "-2", "0-100000"])
def test_bad_seeds_are_refused_in_one_line(runner: CliRunner, nmpc_profile: Path, tmp_path: Path, bad: str) -> None:
    result = runner.invoke(app, ["train", "--profile", str(nmpc_profile), "--seeds", bad, "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--seeds" in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / nmpc_profile.stem).exists()


def test_sigkilled_batch_resumes_to_the_uninterrupted_result(
    runner: CliRunner, nmpc_profile: Path, tmp_path: Path
) -> None:
    args = ["train", "--profile", str(nmpc_profile), "--steps", "400", "--seeds", "0-1"]
    assert runner.invoke(app, [*args, "--out", str(tmp_path / "ref")]).exit_code == 0
    out = tmp_path / "killed"
    proc = start_with_checkpoints(args, out, 2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    runs = sorted((out / nmpc_profile.stem).iterdir())
    assert not any((run / "final").exists() for run in runs), "the batch finished before it was killed"
    result = runner.invoke(app, ["train", *[a for run in runs for a in ("--resume", str(run))]])
    assert result.exit_code == 0, result.output
    for run, reference in zip(runs, sorted((tmp_path / "ref" / nmpc_profile.stem).iterdir()), strict=True):
        assert_same(run, reference)


class Doubler:
    batch_calls: ClassVar[list[int]] = []

    def __init__(self, k: float) -> None:
        self.k = k

    def scale(self, x: float) -> float:
        return self.k * x

    @classmethod
    def scale_batch(cls, targets: list[Doubler], xs: tuple[float, ...]) -> list[float]:
        cls.batch_calls.append(len(targets))
        return [t.k * x for t, x in zip(targets, xs, strict=True)]


def twice(target: object, x: float) -> Any:
    y = yield Call(target, "scale", (x,))
    z = yield Call(target, "scale", (y,))
    return z


def test_drive_groups_calls_into_batch_methods_and_keeps_each_runs_order() -> None:
    Doubler.batch_calls.clear()
    runs = [twice(Doubler(k), 1.0) for k in (2.0, 3.0, 5.0)]
    assert drive(runs) == [4.0, 9.0, 25.0]
    assert Doubler.batch_calls == [3, 3]
    assert run_alone(twice(Doubler(7.0), 1.0)) == 49.0


def test_an_error_in_one_run_is_its_result_only() -> None:
    def broken() -> Any:
        yield Call(Doubler(1.0), "scale", (1.0,))
        raise ValueError("run 1 broke")

    results = drive([twice(Doubler(2.0), 1.0), broken()])
    assert results[0] == 4.0 and isinstance(results[1], ValueError)


class Flaky:
    """No batch method: the driver calls each target on its own."""

    def __init__(self, broken: bool) -> None:
        self.broken = broken

    def scale(self, x: float) -> float:
        if self.broken:
            raise ValueError("this target broke")
        return 2.0 * x


def test_an_error_of_a_call_made_on_its_own_stops_its_run_only() -> None:
    results = drive([twice(Flaky(False), 1.0), twice(Flaky(True), 1.0), twice(Flaky(False), 3.0)])
    assert results[0] == 4.0 and results[2] == 12.0
    assert isinstance(results[1], ValueError) and "this target broke" in str(results[1])


def test_drive_passes_over_what_a_run_reports_between_its_calls() -> None:
    def reporting(target: Doubler) -> Any:
        y = yield Call(target, "scale", (1.0,))
        got = yield ("report", y)  # a driver stepping the run by hand reads this; drive resumes with None
        z = yield Call(target, "scale", (y,))
        return z, got

    assert drive([reporting(Doubler(3.0)), twice(Doubler(2.0), 1.0)]) == [(9.0, None), 4.0]


def test_ctrl_c_checkpoints_every_run_of_a_batch_and_one_command_resumes_them(
    runner: CliRunner, nmpc_profile: Path, tmp_path: Path
) -> None:
    args = ["train", "--profile", str(nmpc_profile), "--steps", "400", "--seeds", "0-1"]
    assert runner.invoke(app, [*args, "--out", str(tmp_path / "ref")]).exit_code == 0
    out = tmp_path / "interrupted"
    proc = start_with_checkpoints(args, out, 1)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    hint = stderr.split("Resume with: ", 1)[1].split()
    runs = sorted((out / nmpc_profile.stem).iterdir())
    assert hint[:2] == ["mpmlctl", "train"] and hint[2:] == [a for run in runs for a in ("--resume", str(run))]
    assert all((run / "checkpoints").iterdir() for run in runs)
    assert runner.invoke(app, hint[1:]).exit_code == 0
    for run, reference in zip(runs, sorted((tmp_path / "ref" / nmpc_profile.stem).iterdir()), strict=True):
        assert_same(run, reference)


def test_run_json_records_the_distributions_of_the_profiles_plugins(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    import json
    from importlib.metadata import version

    args = ["train", "--profile", str(fast_profile), "--steps", "30", "--out", str(tmp_path)]
    assert runner.invoke(app, args).exit_code == 0
    (run,) = (tmp_path / fast_profile.stem).iterdir()
    assert json.loads((run / "run.json").read_text())["plugins"] == {"mpmlctl": version("mpmlctl")}
