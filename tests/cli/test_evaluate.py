"""`mpmlctl eval` defaults and output formats, and `mpmlctl plot` on a real run."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.episode import TRAJECTORY_COLUMNS


@pytest.fixture(scope="module")
def default_table(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    folder = tmp_path_factory.mktemp("fresh")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)  # no ./runs here: a new user's first eval
        result = CliRunner().invoke(app, ["eval", "--json", "--jobs", "1", "--save-trajectories", "traj"])
        assert result.exit_code == 0, result.output
        rows = {str(r["profile"]): r for r in json.loads(result.stdout)["rows"]}
        rows["_files"] = {"paths": sorted(str(p.relative_to(folder)) for p in (folder / "traj").rglob("*.csv"))}
        with (folder / "traj" / "ideal-nmpc" / "sitting-0.csv").open() as handle:
            rows["_trajectory"] = {"rows": list(csv.reader(handle))}
    return rows


def test_without_runs_eval_shows_the_nominal_controller(default_table: dict[str, dict[str, object]]) -> None:
    ideal, sim = default_table["ideal-nmpc"], default_table["sim-nmpc"]
    assert ideal["model"] == "idealized" and ideal["method"] == "NMPC"
    assert ideal["squats"] == 3.0 and ideal["rmse"] == 0.0 and ideal["falls"] == 0
    assert sim["model"] == "realistic" and sim["squats"] < 1.0 and not sim["L_u_reached"]


def test_trajectories_are_written_per_episode(default_table: dict[str, dict[str, object]]) -> None:
    paths = default_table["_files"]["paths"]
    assert paths == ["traj/ideal-nmpc/sitting-0.csv", "traj/ideal-nmpc/standing-0.csv",
                     "traj/sim-nmpc/sitting-0.csv", "traj/sim-nmpc/standing-0.csv"]  # fmt: skip
    rows = default_table["_trajectory"]["rows"]
    assert rows[0] == TRAJECTORY_COLUMNS and len(rows) == 501


def test_csv_and_paper_columns(runner: CliRunner) -> None:
    result = runner.invoke(app, ["eval", "--profile", "ideal-nmpc", "--csv"])
    assert result.exit_code == 0, result.output
    (row,) = list(csv.DictReader(io.StringIO(result.stdout)))
    assert row["method"] == "NMPC" and float(row["squats"]) == 3.0
    table = runner.invoke(app, ["eval", "--profile", "ideal-nmpc", "--paper"])
    assert "(5.2)" in table.stdout and "(4.0)" in table.stdout


def test_json_and_csv_together_are_refused(runner: CliRunner) -> None:
    result = runner.invoke(app, ["eval", "--profile", "ideal-nmpc", "--json", "--csv"])
    assert result.exit_code == 2 and "choose one of --json and --csv" in result.stderr


def test_plot_draws_three_figures(runner: CliRunner, fast_profile: Path, tmp_path: Path) -> None:
    assert (
        runner.invoke(app, ["train", "-p", str(fast_profile), "--steps", "300", "--out", str(tmp_path)]).exit_code == 0
    )
    result = runner.invoke(app, ["plot", str(tmp_path), "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0, result.output
    for name in ("learning_curves.png", "root_height.png", "knee_control.png"):
        assert (tmp_path / "figs" / name).stat().st_size > 10_000
    empty = runner.invoke(app, ["plot", str(tmp_path / "figs")])
    assert empty.exit_code == 2 and "no run folders" in empty.stderr


def test_episodes_per_pose(runner: CliRunner) -> None:
    result = runner.invoke(app, ["eval", "--profile", "ideal-nmpc", "--episodes", "2", "--json"])
    assert result.exit_code == 0, result.output
    assert sorted(e["pose"] for e in json.loads(result.stdout)["episodes"]) == [0, 0, 1, 1]
