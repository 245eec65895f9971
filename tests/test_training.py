"""Training runs: run folders, exact resume after SIGKILL, damaged checkpoints, refused resumes."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import types
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import start_with_checkpoints
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.interrupts import Interrupted
from mpmlctl.profiles import load_profile
from mpmlctl.runs import RunFolder, load_checkpoint
from mpmlctl.training import SAVE_SHARE, SLOW_SAVE_S, Trainer, build_loop, train_together

STEPS = 600


def train(runner: CliRunner, profile: Path, out: Path, *extra: str) -> Path:
    result = runner.invoke(
        app, ["train", "--profile", str(profile), "--steps", str(STEPS), "--seed", "3", "--out", str(out), *extra]
    )
    assert result.exit_code == 0, result.output
    (run,) = (out / profile.stem).iterdir()
    return run


def start_and_wait_for_checkpoint(profile: Path, out: Path) -> subprocess.Popen[str]:
    """``mpmlctl train`` in its own process, returned once its first checkpoint is on disk."""
    return start_with_checkpoints(["train", "--profile", str(profile), "--steps", str(STEPS), "--seed", "3"], out)


def kill_and_resume(runner: CliRunner, profile: Path, out: Path) -> Path:
    """Train, SIGKILL after the first checkpoint, resume to the end; the run folder."""
    proc = start_and_wait_for_checkpoint(profile, out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    (run,) = (out / profile.stem).iterdir()
    assert not (run / "final").exists(), "the run finished before it was killed"
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 0, result.output
    return run


def final_state(run: Path) -> tuple[dict[str, np.ndarray], str]:
    ckpt = load_checkpoint(run / "final")
    return ckpt.arrays, (run / "metrics.csv").read_text()


def test_run_folder_holds_profile_metrics_and_final_state(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    assert {"run.json", "profile.toml", "metrics.csv", "episodes.csv", "final", "checkpoints"} <= {
        p.name for p in run.iterdir()
    }
    metrics = (run / "metrics.csv").read_text().splitlines()
    assert metrics[0].startswith("step,episode,pose,switches,squats,L_u,L_l,E_u,E_l")
    assert len(metrics) > 2
    for npz in run.rglob("*.npz"):
        with zipfile.ZipFile(npz) as archive:  # every entry is a plain .npy, loadable without pickle
            assert all(name.endswith(".npy") for name in archive.namelist())
        np.load(npz, allow_pickle=False)


def test_a_run_keeps_its_newest_checkpoints_or_all_of_them(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    def kept(out: str, *extra: str) -> tuple[Path, list[str]]:
        checkpoints = train(runner, fast_profile, tmp_path / out, *extra) / "checkpoints"
        return checkpoints, sorted(p.name for p in checkpoints.iterdir())

    folder, every = kept("all", "--set", "training.keep_checkpoints=all")  # a seed writes the same ones
    assert len(every) >= 5 and every[-1] == f"{STEPS:09d}"
    assert kept("default")[1] == every[-2:]
    assert kept("three", "--set", "training.keep_checkpoints=3")[1] == every[-3:]
    for name in every:  # each one verified and readable on its own, as a later study reads it
        assert load_checkpoint(folder / name).steps == int(name)


def test_same_seed_same_run(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    a, metrics_a = final_state(train(runner, fast_profile, tmp_path / "a"))
    b, metrics_b = final_state(train(runner, fast_profile, tmp_path / "b"))
    assert metrics_a == metrics_b
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_sigkill_then_resume_matches_uninterrupted(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    reference, reference_metrics = final_state(train(runner, fast_profile, tmp_path / "ref"))
    resumed, resumed_metrics = final_state(kill_and_resume(runner, fast_profile, tmp_path / "killed"))
    assert resumed_metrics == reference_metrics
    assert resumed.keys() == reference.keys()
    assert all(np.array_equal(resumed[k], reference[k]) for k in reference)


LEARNED_MODEL = """description = "learned-model NMPC (no learner) with short episodes, for tests"
[plant]
plugin = "ideal"
friction = "coulomb"
[controller]
plugin = "nmpc"
compile = false
[controller.disturbance]
mode = "learned"
features = ["coulomb", "viscous", "constant"]
forgetting = 1.0
[task]
episode_duration = 0.9
[training]
test_every_episodes = 2
checkpoint_every_episodes = 2
"""


def test_a_learning_controller_trains_without_a_learner_and_resumes_exactly(
    runner: CliRunner, write_profile: Callable[[str, str], Path], tmp_path: Path
) -> None:
    """What the controller learned is checkpointed: SIGKILL and resume equal the uninterrupted run."""
    profile = write_profile("learned-model", LEARNED_MODEL)
    reference, reference_metrics = final_state(train(runner, profile, tmp_path / "ref"))
    theta = reference["controller.disturbance.theta"]
    assert np.abs(theta).max() > 0.01
    resumed, resumed_metrics = final_state(kill_and_resume(runner, profile, tmp_path / "killed"))
    assert resumed_metrics == reference_metrics
    assert all(np.array_equal(resumed[k], reference[k]) for k in reference)


def test_a_profile_that_learns_nothing_is_refused(
    runner: CliRunner, write_profile: Callable[[str, str], Path], tmp_path: Path
) -> None:
    profile = write_profile("observer", LEARNED_MODEL.replace('mode = "learned"', 'mode = "observer"'))
    result = runner.invoke(app, ["train", "--profile", str(profile), "--out", str(tmp_path / "runs")])
    assert result.exit_code != 0
    assert "learns nothing" in result.output and "mpmlctl eval" in result.output
    assert not (tmp_path / "runs").exists()


def test_corrupted_checkpoint_is_rejected(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    newest = sorted((run / "checkpoints").iterdir())[-1]
    blob = (newest / "state.npz").read_bytes()
    (newest / "state.npz").write_bytes(blob[: len(blob) // 2])
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 2
    assert "corrupted or truncated" in result.stderr and str(newest) in result.stderr


def test_resume_of_another_profile_is_refused(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    result = runner.invoke(app, ["train", "--profile", "sim-mpml", "--resume", str(run)])
    assert result.exit_code == 2
    assert "is of profile 'fast', not 'sim-mpml'" in result.stderr


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seed", "3"], "--seed is for a new run; a resumed run keeps its seed and its folder"),
        (["--out", "elsewhere"], "--out is for a new run; a resumed run keeps its seed and its folder"),
        (["--resume", "RUN"], "twice; give each run once"),
    ],
)
def test_a_resume_with_a_new_runs_option_or_the_same_run_twice_is_refused_and_changes_nothing(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    result = runner.invoke(app, ["train", "--resume", str(run), *[str(run) if a == "RUN" else a for a in extra]])
    assert result.exit_code == 2 and message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before and not (tmp_path / "elsewhere").exists()


def test_seed_and_seeds_together_are_refused(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["train", "-p", str(fast_profile), "--seed", "1", "--seeds", "0-1", "--out", str(tmp_path / "runs")]
    )
    assert result.exit_code == 2 and "--seed and --seeds both name the seeds" in result.stderr
    assert not (tmp_path / "runs").exists()


def test_unwritable_output_is_detected_before_training(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--out", str(blocker / "runs")])
    assert result.exit_code == 2 and "not writable" in result.stderr


def test_full_output_folder_is_detected_before_training(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    from mpmlctl import runs

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(runs.shutil, "disk_usage", lambda _: usage._replace(free=1024))
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--out", str(tmp_path / "runs")])
    assert result.exit_code == 2 and "MB free" in result.stderr
    assert not (tmp_path / "runs").exists()


def test_sigkill_during_checkpoint_write_leaves_previous_valid(
    fast_profile: Path, tmp_path: Path, runner: CliRunner
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    newest = sorted((run / "checkpoints").iterdir())[-1]
    staging = run / "checkpoints" / ".999999999.staging"  # what a kill mid-write leaves behind
    staging.mkdir()
    (staging / "state.npz").write_bytes(b"PK\x03\x04 half")
    assert load_checkpoint(newest).steps == STEPS
    result = runner.invoke(app, ["train", "--resume", str(run), "--steps", str(STEPS + 60)])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(run / "final").steps == STEPS + 60


def test_ctrl_c_checkpoints_and_says_how_to_resume(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    reference, reference_metrics = final_state(train(runner, fast_profile, tmp_path / "ref"))
    out = tmp_path / "interrupted"
    proc = start_and_wait_for_checkpoint(fast_profile, out)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    (run,) = (out / fast_profile.stem).iterdir()
    assert f"Resume with: mpmlctl train --resume {run}" in stderr
    assert "Traceback" not in stderr
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 0, result.output
    resumed, resumed_metrics = final_state(run)
    assert resumed_metrics == reference_metrics
    assert all(np.array_equal(resumed[k], reference[k]) for k in reference)


def test_dry_run_is_refused_for_a_simulated_plant(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--dry-run", "--out", str(out)])
    assert result.exit_code == 2 and "--dry-run is for hardware plants" in result.stderr
    assert not out.exists()


def test_a_stop_mid_run_keeps_the_run_and_says_how_to_resume(
    runner: CliRunner,
    fast_profile: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    stop_learning_at: Callable[[int], None],
) -> None:
    import json

    stop_learning_at(4)  # after the first checkpoint
    result = runner.invoke(
        app, ["train", "--profile", str(fast_profile), "--steps", str(STEPS), "--out", str(tmp_path)]
    )
    assert result.exit_code == 1
    (run,) = (tmp_path / fast_profile.stem).iterdir()
    assert f"the run is kept, resume with: mpmlctl train --resume {run}" in result.stderr
    assert json.loads((run / "run.json").read_text())["status"] == "stopped"
    monkeypatch.undo()
    assert runner.invoke(app, ["train", "--resume", str(run)]).exit_code == 0


def test_a_learning_controllers_record_equals_its_rerun(
    runner: CliRunner, write_profile: Callable[[str, str], Path], tmp_path: Path
) -> None:
    """eval --rerun restores what the controller learned; test episodes never change it."""
    import json

    run = train(runner, write_profile("learned-model", LEARNED_MODEL), tmp_path / "runs")
    episodes = []
    for extra in ([], ["--rerun"]):
        result = runner.invoke(app, ["eval", str(run), "--json", *extra])
        assert result.exit_code == 0, result.output
        episodes.append([(e["switches"], e["cost_to_switch"]) for e in json.loads(result.stdout)["episodes"]])
    assert episodes[0] == episodes[1]


def test_an_interrupt_before_a_batch_run_began_reports_the_checkpoint_it_resumed_from(
    fast_profile: Path, tmp_path: Path
) -> None:
    """The interrupt message names each run's saved step: for a run whose turn had not come yet, the step of
    the checkpoint it was resumed from (it was reported as 0)."""
    profile = load_profile(str(fast_profile))
    trainers = []
    for seed in (0, 1):
        run = RunFolder.create(tmp_path / f"s{seed}", profile.to_toml(), {"profile": profile.name, "seed": seed})
        trainers.append(Trainer(profile, build_loop(profile), run, seed=seed, total_steps=STEPS))
    trainers[1].steps = 240  # as restored from a checkpoint at step 240

    def interrupted(q0: np.ndarray) -> None:
        raise KeyboardInterrupt

    trainers[0].loop.plant.reset = interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        train_together(trainers, [None, None])
    assert [t.saved_steps for t in trainers] == [0, 240]
    assert trainers[1].boundary is None  # nothing of it ran, so nothing of it was written


def test_a_signal_after_the_last_step_ends_finished_runs_as_done_without_a_resume_hint(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def signalled_as_the_runs_end(*args: Any) -> Any:
        train_together(*args)
        raise Interrupted(signal.SIGTERM)  # what drive raises for a signal noted in its last round

    monkeypatch.setattr("mpmlctl.cli.train.train_together", signalled_as_the_runs_end)
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--steps", "60", "--out", str(tmp_path)])
    assert result.exit_code == 143
    assert result.stderr.strip() == "interrupted by SIGTERM"
    (run,) = (tmp_path / fast_profile.stem).iterdir()
    assert json.loads((run / "run.json").read_text())["status"] == "done"
    assert load_checkpoint(run / "final").steps == 60


def _on_simulated_clock(
    profile: Any, folder: Path, monkeypatch: pytest.MonkeyPatch, episode_s: float, slowed: str, cost_s: float
) -> tuple[Any, list[tuple[int, float]]]:
    """Train seed 3 on a simulated clock, so that the timing does not depend on the machine's load:
    each learning episode takes ``episode_s``, each call of ``trainer.<slowed>`` ``cost_s``. Returns
    the result and (episodes, clock) at every call of ``slowed``."""
    clock = [0.0]
    monkeypatch.setattr("mpmlctl.training.time", types.SimpleNamespace(monotonic=lambda: clock[0]))
    run = RunFolder.create(folder, profile.to_toml(), {"profile": profile.name, "seed": 3})
    trainer = Trainer(profile, build_loop(profile), run, seed=3, total_steps=STEPS)
    calls: list[tuple[int, float]] = []
    real, episode = getattr(trainer, slowed), trainer.learning_episode

    def slow(*args: Any) -> Any:
        calls.append((trainer.episodes, clock[0]))
        clock[0] += cost_s
        return real(*args)

    def timed_episode() -> Any:
        result = yield from episode()
        clock[0] += episode_s
        return result

    setattr(trainer, slowed, slow)
    trainer.learning_episode = timed_episode  # type: ignore[method-assign]
    return trainer.train(), calls


def test_a_state_slow_to_copy_is_copied_at_fewer_episode_ends_and_the_run_is_the_same(
    fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An interrupt saves the last copy of the state at an episode end; copies cost at most 5 % of the
    time (10 ms per learning episode)."""
    profile = load_profile(str(fast_profile), ["training.checkpoint_every_episodes=1000"])
    quick, quick_copies = _on_simulated_clock(profile, tmp_path / "quick", monkeypatch, 0.01, "checkpoint", 0.0)
    slow, slow_copies = _on_simulated_clock(profile, tmp_path / "slow", monkeypatch, 0.01, "checkpoint", 0.05)
    assert [e for e, _ in quick_copies] == list(range(quick.episodes + 1))  # a free copy: at every episode end
    assert [e for e, _ in slow_copies] == [0, slow.episodes]  # 1 s between copies; the whole run takes less
    assert slow.metrics == quick.metrics and slow.episode_rows == quick.episode_rows
    assert all(np.array_equal(slow.arrays[k], quick.arrays[k]) for k in quick.arrays)


def test_a_slow_checkpoint_is_written_at_fewer_episode_ends_and_the_run_is_the_same(
    fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Checkpoints are due at every episode end; one that takes longer than SLOW_SAVE_S is spaced out so
    that writing costs at most SAVE_SHARE of the time (1 s per learning episode)."""
    profile = load_profile(str(fast_profile), ["training.checkpoint_every_episodes=1"])
    quick, quick_saves = _on_simulated_clock(profile, tmp_path / "quick", monkeypatch, 1.0, "save", SLOW_SAVE_S / 2)
    slow, slow_saves = _on_simulated_clock(profile, tmp_path / "slow", monkeypatch, 1.0, "save", 0.2)
    quick_saves, slow_saves = quick_saves[:-2], slow_saves[:-2]  # the last two are the end's: newest and final
    assert [e for e, _ in quick_saves] == list(range(1, quick.episodes))  # at every due episode end
    assert slow_saves[0][0] == 1 and len(slow_saves) <= len(quick_saves) / 3
    gaps = [b - a for (_, a), (_, b) in itertools.pairwise(slow_saves)]
    assert gaps and min(gaps) >= 0.2 / SAVE_SHARE  # at most 5 % of the time goes into writing
    assert slow.metrics == quick.metrics and slow.episode_rows == quick.episode_rows
    assert all(np.array_equal(slow.arrays[k], quick.arrays[k]) for k in quick.arrays)
