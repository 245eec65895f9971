"""docs/examples/replay_episode.py: a learning episode trained again to the run's own totals, its violations listed."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.episode import TRAJECTORY_COLUMNS

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "replay_episode.py"
spec = importlib.util.spec_from_file_location("replay_episode", SCRIPT)
assert spec is not None and spec.loader is not None
replay_episode = importlib.util.module_from_spec(spec)
spec.loader.exec_module(replay_episode)


@pytest.fixture
def run(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> Path:
    """A DPG run without NMPC: it falls and violates constraints, so its episodes differ in length."""
    out = tmp_path / "runs"
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--steps", "600", "--out", str(out)])
    assert result.exit_code == 0, result.output
    (folder,) = (out / fast_profile.stem).iterdir()
    return folder


def episodes(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_a_replayed_episode_has_the_runs_totals_and_its_violations_are_the_counted_ones(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows = episodes(run)
    target = max(range(2, len(rows)), key=lambda i: int(rows[i]["violations"])) + 1  # not the first episode
    assert int(rows[target - 1]["violations"]) > 0
    trajectory = tmp_path / "episode.csv"
    replay_episode.main([str(run), "--episode", str(target), "--trajectory", str(trajectory)])
    printed = capsys.readouterr().out
    assert "the run's totals exactly" in printed
    assert f"{rows[target - 1]['violations']} steps with a violated constraint" in printed
    with trajectory.open() as handle:
        written = list(csv.reader(handle))
    assert written[0] == TRAJECTORY_COLUMNS and len(written) - 1 == int(rows[target - 1]["steps"])


def test_a_replay_that_differs_from_the_record_is_refused_at_the_first_episode_that_differs(run: Path) -> None:
    rows = episodes(run)
    rows[1]["cost"] = repr(float(rows[1]["cost"]) + 1e-9)
    with (run / "episodes.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(SystemExit, match="differs from the run's record at episode 2:"):
        replay_episode.main([str(run), "--episode", "4"])


def test_an_extended_run_is_replayed_through_the_episode_cut_at_its_old_step_count(
    runner: CliRunner, fast_profile: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs"
    result = runner.invoke(app, ["train", "--profile", str(fast_profile), "--steps", "301", "--out", str(out)])
    assert result.exit_code == 0, result.output
    (run,) = (out / fast_profile.stem).iterdir()
    result = runner.invoke(app, ["train", "--resume", str(run), "--steps", "600"])
    assert result.exit_code == 0, result.output
    rows = episodes(run)
    cut = next(i for i, r in enumerate(rows) if int(r["step"]) == 301)  # the episode that ended at 301
    last = len(rows)
    assert cut + 1 < last
    replay_episode.main([str(run), "--episode", str(last)])
    assert "the run's totals exactly" in capsys.readouterr().out


def test_an_episode_the_run_does_not_have_is_named(run: Path) -> None:
    with pytest.raises(SystemExit, match="has no learning episode 999"):
        replay_episode.main([str(run), "--episode", "999"])
