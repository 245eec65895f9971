"""Run folders: one writer at a time, checksums over all a resume reads, a full disk, leftovers."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from hashlib import sha256
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mpmlctl import atomic
from mpmlctl.cli import app
from mpmlctl.runs import LOCK_FILE, TABLES, RunFolder, _with_sha, load_checkpoint, read_csv, rows_to_csv

STEPS = 600
LONG = 50_000
"""Steps of a run that is still going when the test is done with it (it is killed)."""

Reference = tuple[dict[str, np.ndarray], str]


def train(runner: CliRunner, profile: Path, out: Path, *extra: str) -> Path:
    args = ["train", "--profile", str(profile), "--steps", str(STEPS), "--seed", "3", "--out", str(out), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    (run,) = (out / profile.stem).iterdir()
    return run


def final_state(run: Path) -> Reference:
    return load_checkpoint(run / "final").arrays, (run / "metrics.csv").read_text()


def same(a: Reference, b: Reference) -> bool:
    return a[1] == b[1] and a[0].keys() == b[0].keys() and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, fast_learner_toml: str) -> Reference:
    """The uninterrupted run every resumed one must equal, bit for bit."""
    folder = tmp_path_factory.mktemp("reference")
    profile = folder / "fast.toml"
    profile.write_text(fast_learner_toml, encoding="utf-8")
    return final_state(train(CliRunner(), profile, folder / "runs"))


def one_line_error(result: object, exit_code: int = 2) -> str:
    assert getattr(result, "exit_code", None) == exit_code, getattr(result, "output", "")
    lines = getattr(result, "stderr", "").strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return str(lines[0])


def resume_command(message: str) -> list[str]:
    """The command an error message tells the user to run, as arguments of ``mpmlctl``."""
    words = shlex.split(message.split("resume with: ", 1)[1])
    assert words[0] == "mpmlctl"
    return words[1:]


# -- one writer per run ----------------------------------------------------------------------------


def mpmlctl(*args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "mpmlctl", *args]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_until_locked_by(proc: subprocess.Popen[str], pattern: str, root: Path) -> Path:
    """The run folder whose lock file (``pattern`` under ``root``) ``proc`` holds."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        for lock in root.glob(pattern):
            if lock.read_text().strip() == str(proc.pid):
                return lock.parent
        time.sleep(0.01)
    raise AssertionError(f"process {proc.pid} never locked a run: {proc.poll()}")


def kill(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.stderr is not None
    proc.stderr.close()


def refused_while_held(run: Path, holder: subprocess.Popen[str], *extra: str) -> None:
    cmd = [sys.executable, "-m", "mpmlctl", "train", "--resume", str(run), *extra]
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)  # without a lock: trains for minutes
    assert holder.poll() is None, "the holder ended before the second writer asked"
    assert second.returncode == 2, second.stderr
    (line,) = second.stderr.strip().splitlines()
    assert f"is being trained by another process (PID {holder.pid})" in line, line


def test_a_new_run_is_locked_from_its_creation(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    first = mpmlctl("train", "--profile", str(fast_profile), "--steps", str(LONG), "--out", str(out))
    try:
        run = wait_until_locked_by(first, f"fast/[!.]*/{LOCK_FILE}", out)
        refused_while_held(run, first, "--steps", str(LONG + 9000))
    finally:
        kill(first)
    assert json.loads((run / "run.json").read_text())["steps"] == LONG, "the refused writer changed the run"
    done = RunFolder(run).last_checkpoint_steps() or 0
    result = runner.invoke(app, ["train", "--resume", str(run), "--steps", str(done + 60)])
    assert result.exit_code == 0, result.output  # the kernel dropped the dead holder's lock
    assert load_checkpoint(run / "final").steps == done + 60


def test_a_resumed_run_is_locked(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    first = mpmlctl("train", "--resume", str(run), "--steps", str(LONG))
    try:
        wait_until_locked_by(first, LOCK_FILE, run)
        refused_while_held(run, first)
    finally:
        kill(first)


def test_resuming_with_other_steps_records_them(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run), "--steps", str(STEPS - 60)]))
    assert f"the run is at step {STEPS} already" in line
    assert runner.invoke(app, ["train", "--resume", str(run), "--steps", str(STEPS + 60)]).exit_code == 0
    assert json.loads((run / "run.json").read_text())["steps"] == load_checkpoint(run / "final").steps == STEPS + 60


# -- checksums over everything a resume reads ------------------------------------------------------


def newest_checkpoint(run: Path) -> Path:
    return sorted((run / "checkpoints").iterdir())[-1]


def change_meta(key: str) -> Callable[[dict[str, object]], None]:
    def change(meta: dict[str, object]) -> None:
        if key == "rng":
            state = meta["rng"]["state"]  # type: ignore[index]
            state["state"] += 1  # one digit of the PCG64 state
        else:
            meta[key] = int(meta[key]) + 1  # type: ignore[call-overload]

    return change


@pytest.mark.parametrize("key", ["rng", "episodes", "steps"])
def test_a_changed_checkpoint_meta_is_refused_and_the_hint_works(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, reference: Reference, key: str
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    newest = newest_checkpoint(run)
    meta = json.loads((newest / "meta.json").read_text())
    change_meta(key)(meta)
    (newest / "meta.json").write_text(json.dumps(meta, indent=2))
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run)]))
    assert "meta.json was changed or damaged" in line and str(newest) in line
    assert "resume with" not in line and "move that folder out of the run" in line
    newest.rename(tmp_path / "set-aside")  # what the message says to do
    assert runner.invoke(app, ["train", "--resume", str(run)]).exit_code == 0
    assert same(final_state(run), reference)


def test_a_changed_profile_is_refused_without_a_resume_hint(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    toml = (run / "profile.toml").read_text()
    assert "episode_duration = 0.9" in toml
    (run / "profile.toml").write_text(toml.replace("episode_duration = 0.9", "episode_duration = 0.8"))
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run)]))
    assert "profile.toml differs from the profile the run was started with" in line
    assert "resume with" not in line and "put the original back" in line
    assert json.loads((run / "run.json").read_text())["status"] == "done", "a refusal must not touch the run"


def test_a_profile_swapped_with_its_recorded_checksum_is_refused(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    other = train(runner, fast_profile, tmp_path / "other", "--set", "task.episode_duration=0.8")
    for name in ("profile.toml", "run.json"):  # consistent with each other, not with the checkpoints
        (run / name).write_bytes((other / name).read_bytes())
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run)]))
    assert "another profile.toml than the one of its run" in line


def test_run_json_without_its_profile_is_one_line(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    info = json.loads((run / "run.json").read_text())
    del info["profile"]
    (run / "run.json").write_text(json.dumps(info))
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run)]))
    assert str(run / "run.json") in line and "resume with" not in line


def test_a_damaged_checkpoint_says_what_to_do_instead_of_resuming(
    runner: CliRunner, fast_profile: Path, tmp_path: Path
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    older, newest = sorted((run / "checkpoints").iterdir())
    (newest / "state.npz").write_bytes(b"PK\x03\x04 half")
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run)]))
    assert "resume with" not in line
    assert line.endswith(f"move that folder out of the run to resume from the checkpoint at step {int(older.name)}")


# -- the run's tables: appended to, a checkpoint covers a prefix ---------------------------------------


def test_saving_appends_the_new_rows_and_each_checkpoint_covers_a_prefix(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    replaced: list[str] = []
    real = atomic.write_bytes

    def write_bytes(path: Path, data: bytes) -> None:
        replaced.append(path.name)
        real(path, data)

    monkeypatch.setattr(atomic, "write_bytes", write_bytes)
    run = train(runner, fast_profile, tmp_path / "runs")
    assert replaced.count("metrics.csv") == replaced.count("episodes.csv") == 2  # created once; one copy in final
    for folder in (run / "checkpoints").iterdir():
        assert not list(folder.glob("*.csv"))
        ckpt = load_checkpoint(folder)
        for rows, name in ((ckpt.metrics, "metrics.csv"), (ckpt.episode_rows, "episodes.csv")):
            assert rows == read_csv(run / name)[: len(rows)] and rows
    final = load_checkpoint(run / "final")
    assert (final.metrics, final.episode_rows) == (read_csv(run / "metrics.csv"), read_csv(run / "episodes.csv"))


def test_rows_written_after_the_newest_checkpoint_are_replaced_on_resume(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, reference: Reference
) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    newest_checkpoint(run).rename(tmp_path / "set-aside")  # as if killed after appending, before renaming it
    with (run / "episodes.csv").open("a") as handle:
        handle.write("1,2,half a row")
    assert runner.invoke(app, ["train", "--resume", str(run)]).exit_code == 0
    assert same(final_state(run), reference)
    assert read_csv(run / "episodes.csv") == load_checkpoint(run / "final").episode_rows


def test_a_damaged_table_is_refused_by_name(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    text = (run / "episodes.csv").read_text()
    (run / "episodes.csv").write_text(text.replace("standing", "sitting", 1))
    line = one_line_error(runner.invoke(app, ["train", "--resume", str(run), "--steps", str(STEPS + 60)]))
    assert "the run's episodes.csv is corrupted or truncated" in line and "resume with" not in line


def test_a_checkpoint_holding_copies_of_the_tables_still_resumes(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, reference: Reference
) -> None:
    """Checkpoint format 2 (before 2026-12-17) kept whole copies of both tables in every checkpoint."""
    run = train(runner, fast_profile, tmp_path / "runs")
    older, newest = sorted((run / "checkpoints").iterdir())
    newest.rename(tmp_path / "set-aside")
    ckpt = load_checkpoint(older)
    meta = {k: v for k, v in ckpt.meta.items() if k not in ("tables", "meta_sha256")}
    for rows, name in ((ckpt.metrics, "metrics.csv"), (ckpt.episode_rows, "episodes.csv")):
        (older / name).write_text(rows_to_csv(rows, list(rows[0])))
    meta |= {"format": 2, "tables_sha256": {n: sha256((older / n).read_bytes()).hexdigest() for n in TABLES}}
    (older / "meta.json").write_text(json.dumps(_with_sha(meta, "meta_sha256")))
    for name in TABLES:
        (run / name).write_text("not a prefix of anything\n")
    assert runner.invoke(app, ["train", "--resume", str(run)]).exit_code == 0
    assert same(final_state(run), reference)


# -- a full disk -----------------------------------------------------------------------------------


def fill_disk(
    monkeypatch: pytest.MonkeyPatch, hit: Callable[[Path], bool], nth: int, stays_full: bool, code: int = errno.ENOSPC
) -> None:
    """``code`` (ENOSPC) from the ``nth`` write that ``hit`` selects (and every later one if ``stays_full``):
    atomic replacements, and the appends to a run's CSVs."""
    count = 0

    def failing(real: Callable[[Path, bytes], None]) -> Callable[[Path, bytes], None]:
        def write(path: Path, data: bytes) -> None:
            nonlocal count
            count += hit(path)
            if count >= nth and (hit(path) or stays_full):
                raise OSError(code, os.strerror(code), str(path))
            real(path, data)

        return write

    monkeypatch.setattr(atomic, "write_bytes", failing(atomic.write_bytes))
    monkeypatch.setattr(atomic, "append_bytes", failing(atomic.append_bytes))


def checkpoint_state(path: Path) -> bool:
    return path.name == "state.npz" and path.parent.name != ".final.staging"


def run_metrics(path: Path) -> bool:
    return path.name == "metrics.csv" and not path.parent.name.startswith(".")


@pytest.mark.parametrize(
    ("hit", "nth", "kept"),
    [(checkpoint_state, 1, None), (checkpoint_state, 3, 2), (run_metrics, 2, 1)],
    ids=["first-checkpoint", "later-checkpoint", "metrics"],
)  # metrics: the 2nd checkpoint's rows are appended before it is written, so failing there leaves only the 1st
def test_a_full_disk_keeps_the_run_and_the_hint_resumes_it(
    runner: CliRunner,
    fast_profile: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    reference: Reference,
    hit: Callable[[Path], bool],
    nth: int,
    kept: int | None,
) -> None:
    fill_disk(monkeypatch, hit, nth, stays_full=False)
    args = ["train", "--profile", str(fast_profile), "--steps", str(STEPS), "--seed", "3", "--out", str(tmp_path)]
    line = one_line_error(runner.invoke(app, args))
    (run,) = (tmp_path / "fast").iterdir()
    assert "no space left on device" in line and "free space, then resume with" in line
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "stopped: disk full"
    checkpoints = [p.name for p in (run / "checkpoints").iterdir()]
    assert len(checkpoints) == (kept or 0) and not any(name.startswith(".") for name in checkpoints)
    monkeypatch.undo()  # space is freed
    result = runner.invoke(app, resume_command(line))
    assert result.exit_code == 0, result.output
    assert same(final_state(run), reference)
    assert json.loads((run / "run.json").read_text())["status"] == "done"


def test_a_disk_that_stays_full_still_gives_one_line_and_keeps_the_run(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fill_disk(monkeypatch, checkpoint_state, 3, stays_full=True)
    args = ["train", "--profile", str(fast_profile), "--steps", str(STEPS), "--out", str(tmp_path)]
    line = one_line_error(runner.invoke(app, args))
    (run,) = (tmp_path / "fast").iterdir()
    assert "its status could not be recorded" in line and "free space, then resume with" in line
    assert RunFolder(run).latest_checkpoint() is not None


def test_a_failing_device_gives_one_line_and_keeps_the_run(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fill_disk(monkeypatch, checkpoint_state, 3, stays_full=False, code=errno.EIO)
    args = ["train", "--profile", str(fast_profile), "--steps", str(STEPS), "--out", str(tmp_path)]
    line = one_line_error(runner.invoke(app, args))
    (run,) = (tmp_path / "fast").iterdir()
    assert "Input/output error" in line and "fix the cause first, then resume with" in line
    assert json.loads((run / "run.json").read_text())["status"] == "stopped"
    assert RunFolder(run).latest_checkpoint() is not None


def test_a_full_disk_while_creating_the_run_leaves_nothing(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fill_disk(monkeypatch, lambda path: path.name == "run.json", 1, stays_full=True)
    args = ["train", "--profile", str(fast_profile), "--steps", str(STEPS), "--out", str(tmp_path / "o")]
    line = one_line_error(runner.invoke(app, args))
    assert "no space left on device" in line and "resume" not in line
    assert not (tmp_path / "o").exists()


# -- leftovers of killed writes --------------------------------------------------------------------


def test_a_resume_removes_what_killed_writes_left(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    run = train(runner, fast_profile, tmp_path / "runs")
    leftovers = [
        run / ".metrics.csv.k2j3_x9.tmp",
        run / ".run.json.a8s7d6.tmp",
        run / ".final.staging" / "state.npz",
        run / "checkpoints" / ".000000999.staging" / ".meta.json.zz.tmp",
    ]
    for path in leftovers:
        path.parent.mkdir(exist_ok=True)
        path.write_text("half")
    result = runner.invoke(app, ["train", "--resume", str(run), "--steps", str(STEPS + 60)])
    assert result.exit_code == 0, result.output
    assert not [p for p in run.rglob(".*")], "leftovers survived the resume"


def test_a_new_run_removes_creations_whose_process_died(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    parent = tmp_path / "runs" / "fast"
    abandoned, in_progress = parent / ".20260101-000000-s3.x1.creating", parent / ".20260101-000000-s4.y2.creating"
    for staging in (abandoned, in_progress):
        staging.mkdir(parents=True)
        (staging / LOCK_FILE).write_text("1\n")
    with (in_progress / LOCK_FILE).open() as held:  # its creator is still at work
        fcntl.flock(held, fcntl.LOCK_EX)
        result = runner.invoke(
            app, ["train", "--profile", str(fast_profile), "--steps", "60", "--out", str(parent.parent)]
        )
        assert result.exit_code == 0, result.output
    assert not abandoned.exists() and in_progress.is_dir()
