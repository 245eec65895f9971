"""`mpmlctl eval`: defaults, output formats, records against re-runs, hardware and dry runs; `mpmlctl plot`."""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.episode import TRAJECTORY_COLUMNS
from mpmlctl.policy_file import write_policy
from mpmlctl.profiles import load_profile

MakeRun = Callable[..., Path]
Refused = Callable[..., str]
NO_PORT = "/nonexistent/mpmlctl-test-port"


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


# -- runs are shown from their records; a robot is never touched unless named with --rerun-hardware --------------


def eval_json(runner: CliRunner, *args: str) -> dict[str, Any]:
    result = runner.invoke(app, ["eval", *args, "--json", "--jobs", "1"])
    assert result.exit_code == 0, result.output
    data: dict[str, Any] = json.loads(result.stdout)
    return data


def test_a_run_is_shown_from_its_record_without_building_a_plant(
    runner: CliRunner, fast_runs: Path, no_plants: list[str]
) -> None:
    data = eval_json(runner, str(fast_runs))
    assert no_plants == []
    assert all(e["recorded"] for e in data["episodes"]) and len(data["episodes"]) == 4
    for run in sorted((fast_runs / "fast").iterdir()):
        with (run / "metrics.csv").open() as handle:
            last = list(csv.DictReader(handle))[-2:]
        mine = [e for e in data["episodes"] if e["source"] == str(run)]
        assert [e["cost_to_switch"] for e in mine] == [float(last[0]["L_u"]), float(last[1]["L_l"])]
        assert [e["switches"] for e in mine] == [int(r["switches"]) for r in last]


def test_a_record_is_read_without_the_learners_weights_which_a_rerun_still_verifies(
    runner: CliRunner, fast_runs: Path, tmp_path: Path
) -> None:
    """The record is the checkpoint's verified tables; state.npz (tens of MB at 10^6 steps) is not read."""
    copy = tmp_path / "runs"
    shutil.copytree(fast_runs, copy)
    weights = sorted((copy / "fast").iterdir())[0] / "final" / "state.npz"
    weights.write_bytes(weights.read_bytes()[:100])
    assert eval_json(runner, str(copy))["rows"] == eval_json(runner, str(fast_runs))["rows"]
    result = runner.invoke(app, ["eval", str(copy), "--rerun", "--jobs", "1"])
    assert result.exit_code == 2 and "state.npz is corrupted or truncated" in result.stderr


def test_a_run_named_twice_or_found_under_two_targets_is_one_run_of_its_row(
    runner: CliRunner, fast_runs: Path, no_plants: list[str]
) -> None:
    first = sorted((fast_runs / "fast").iterdir())[0]
    data = eval_json(runner, str(fast_runs), str(first), str(first.parent / "." / first.name), str(fast_runs / "fast"))
    (row,) = data["rows"]
    assert row["runs"] == 2 and len(data["episodes"]) == 4


def test_rerun_gives_the_recorded_numbers(runner: CliRunner, fast_runs: Path) -> None:
    recorded, rerun = eval_json(runner, str(fast_runs)), eval_json(runner, str(fast_runs), "--rerun")
    assert not any(e["recorded"] for e in rerun["episodes"])
    assert recorded["rows"] == rerun["rows"]
    keep = ("source", "pose", "switches", "cost_to_switch", "mismatch_to_switch", "reached", "rmse", "falls")
    assert [{k: e[k] for k in keep} for e in recorded["episodes"]] == [
        {k: e[k] for k in keep} for e in rerun["episodes"]
    ]


def test_a_newcomer_gets_table_i_of_a_real_leo_run_without_a_robot(
    runner: CliRunner, tmp_path: Path, hardware_run: MakeRun, no_plants: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    hardware_run(tmp_path / "runs")
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["eval", "--paper"])
    assert result.exit_code == 0, result.output
    assert no_plants == []
    row = next(line for line in result.stdout.splitlines() if "real robot" in line)
    assert "MPML" in row and "8.10" in row and "(7.9)" in row and "4.60" in row and "(4.4)" in row
    (data,) = eval_json(runner, "--paper")["rows"]
    assert data["model"] == "real robot" and data["L_u"] == 0.81 and data["squats"] == 3.25


def test_a_hardware_run_is_not_re_run_unless_named_with_rerun_hardware(
    runner: CliRunner, refused: Refused, tmp_path: Path, hardware_run: MakeRun, no_plants: list[str], fast_runs: Path
) -> None:
    run = hardware_run(tmp_path / "runs")
    refused(["eval", str(tmp_path / "runs"), "--rerun"], str(run), "--rerun-hardware")
    refused(["eval", str(run), "--rerun"], str(run), "--rerun-hardware")
    refused(["eval", str(tmp_path / "runs"), "--rerun-hardware"], str(run), "named on the command line")
    refused(["eval", str(fast_runs), str(tmp_path), "--rerun"], str(run))  # refused before any episode runs
    assert no_plants == []
    named = runner.invoke(app, ["eval", str(run), "--rerun-hardware", "--jobs", "1"])
    assert no_plants == ["dynamixel"] and "a 'dynamixel' plant was built" in str(named.exception)


def test_a_policy_of_a_hardware_profile_needs_rerun_hardware(
    refused: Refused, tmp_path: Path, no_plants: list[str]
) -> None:
    policy = tmp_path / "robot.policy"
    write_policy(policy, load_profile("real-leo", [f"plant.port={NO_PORT}"]), {"format": np.array(1)}, "a run")
    refused(["eval", str(policy)], f"policy file '{policy}' runs on the robot", "--rerun-hardware")
    assert no_plants == []


def test_dry_runs_are_left_out_with_a_note(
    runner: CliRunner, refused: Refused, tmp_path: Path, hardware_run: MakeRun, fast_runs: Path
) -> None:
    marked = hardware_run(tmp_path, "20260101-000001-s0", dry_run=True)
    in_profile = hardware_run(tmp_path, "20260101-000002-s0", profile_dry=True)
    data = eval_json(runner, str(fast_runs), str(tmp_path))
    assert [r["profile"] for r in data["rows"]] == ["fast"] and data["skipped_dry_runs"] == [
        str(marked),
        str(in_profile),
    ]
    table = runner.invoke(app, ["eval", str(fast_runs), str(tmp_path)])
    assert "left out 2 dry run(s)" in table.stdout
    refused(["eval", str(tmp_path)], "nothing to evaluate", "2 dry run(s)")


def test_runs_not_tested_yet_are_left_out_with_a_note(
    runner: CliRunner, refused: Refused, fast_runs: Path, untested_run: Path
) -> None:
    """A sweep's cell that has checkpoints but no test episode yet has nothing to show; the others are shown."""
    data = eval_json(runner, str(fast_runs), str(untested_run.parent))
    assert [r["profile"] for r in data["rows"]] == ["fast"] and data["skipped_untested_runs"] == [str(untested_run)]
    text = " ".join(runner.invoke(app, ["eval", str(fast_runs), str(untested_run.parent)]).stdout.split())
    assert f"left out 1 run(s) with no test episode yet (train them longer, or resume them): {untested_run}" in text
    refused(["eval", str(untested_run.parent)], "nothing to evaluate", "no test episode yet", str(untested_run))


def test_trajectories_and_more_episodes_need_rerun(
    runner: CliRunner, refused: Refused, fast_runs: Path, tmp_path: Path
) -> None:
    refused(["eval", str(fast_runs), "--save-trajectories", str(tmp_path / "t")], "add --rerun")
    refused(["eval", str(fast_runs), "--episodes", "2"], "add --rerun")
    result = runner.invoke(
        app, ["eval", str(fast_runs), "--rerun", "--jobs", "1", "--save-trajectories", str(tmp_path / "t")]
    )
    assert result.exit_code == 0, result.output
    assert len(list((tmp_path / "t").rglob("*.csv"))) == 4


def test_save_trajectories_into_an_impossible_folder(refused: Refused, fast_runs: Path, tmp_path: Path) -> None:
    refused(["eval", str(fast_runs), "--rerun", "--save-trajectories", "/proc/x"], "/proc/x", "cannot create")
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    refused(["eval", "-p", "ideal-nmpc", "--save-trajectories", str(a_file)], "is a file, not a folder")


# -- what the table says -------------------------------------------------------------------------------------------


def test_the_footer_explains_only_what_is_shown(runner: CliRunner, fast_runs: Path) -> None:
    one = runner.invoke(app, ["eval", "--profile", "ideal-nmpc"]).stdout
    assert "±" not in one and "confidence interval" not in one
    two = runner.invoke(app, ["eval", str(fast_runs)]).stdout
    assert "±" in two and "95% confidence interval" in two
    for text in (one, two):
        flat = " ".join(text.split())
        assert "L^u, E^u: cost and mismatch from the sitting start until the upper setpoint" in flat
        assert "L^l, E^l: from the standing start until the lower setpoint" in flat


def test_paper_values_are_in_the_json(runner: CliRunner) -> None:
    (row,) = eval_json(runner, "--profile", "ideal-nmpc", "--paper")["rows"]
    assert row["paper"] == {"L_u": 0.52, "L_l": 0.40, "squats": 3.0, "rmse": 0.0}
    (plain,) = eval_json(runner, "--profile", "ideal-nmpc")["rows"]
    assert "paper" not in plain
    (thermal,) = eval_json(runner, "--profile", "sim-thermal-nmpc", "--paper")["rows"]
    assert thermal["paper"] is None  # the paper has no thermal row


def test_an_unfinished_run_is_marked_with_the_steps_it_is_shown_at(
    runner: CliRunner, fast_runs: Path, fast_profile: Path, tmp_path: Path, stop_learning_at: Callable[[int], None]
) -> None:
    """A run that stopped (or is still training) is shown at its newest checkpoint, and the table says so."""
    from mpmlctl.runs import RunFolder

    stop_learning_at(4)
    args = ["train", "-p", str(fast_profile), "--steps", "300", "--out", str(tmp_path / "runs")]
    assert runner.invoke(app, args).exit_code == 1
    (stopped,) = (tmp_path / "runs" / "fast").iterdir()
    newest = RunFolder(stopped).latest_checkpoint()
    assert newest is not None and 0 < newest.steps < 300

    (row,) = eval_json(runner, str(tmp_path / "runs"), str(fast_runs))["rows"]
    assert row["runs"] == 3 and row["unfinished_runs"] == 1 and row["unfinished_at_steps"] == [newest.steps]
    text = " ".join(runner.invoke(app, ["eval", str(tmp_path / "runs"), str(fast_runs), "--jobs", "1"]).stdout.split())
    assert f"unfinished: 1 of 3 runs of fast, shown at their newest checkpoint ({newest.steps:,} learning" in text
    (done,) = eval_json(runner, str(fast_runs))["rows"]
    assert done["unfinished_runs"] == 0
    assert "unfinished" not in runner.invoke(app, ["eval", str(fast_runs), "--jobs", "1"]).stdout


# -- the per-run view: each run's final squats and its steps to the first test pair with 3 squats ----------------


def test_per_run_view_gives_each_runs_squats_and_its_steps_to_three_squats(
    runner: CliRunner, fast_runs: Path, tmp_path: Path
) -> None:
    """The idealized model's NMPC squats 3 times from the first test on (MPML starts at zero); the fast DPG
    runs never do. A profile has no learning history."""
    args = ["train", "-p", "ideal-mpml", "--steps", "333", "--set", "training.test_every_episodes=1"]
    assert runner.invoke(app, [*args, "--out", str(tmp_path)]).exit_code == 0
    data = eval_json(runner, str(tmp_path), str(fast_runs), "--profile", "ideal-nmpc")
    rows = {r["profile"]: r for r in data["rows"]}
    assert rows["ideal-mpml"]["steps_to_3_squats_per_run"] == [333] and rows["ideal-mpml"]["runs_with_3_squats"] == 1
    assert rows["ideal-mpml"]["squats_per_run"] == [3.0] and rows["ideal-mpml"]["squats_min"] == 3.0
    fast = rows["fast"]
    assert fast["steps_to_3_squats_per_run"] == [None, None] and fast["steps_to_3_squats"] is None
    mean_of_pairs = [np.mean([e["switches"] / 2 for e in data["episodes"] if e["source"] == s]) for s in
                     sorted(str(p) for p in (fast_runs / "fast").iterdir())]  # fmt: skip
    assert sorted(fast["squats_per_run"]) == sorted(mean_of_pairs)
    assert rows["ideal-nmpc"]["steps_to_3_squats_per_run"] is None and rows["ideal-nmpc"]["runs_with_3_squats"] is None
    text = " ".join(
        runner.invoke(app, ["eval", str(tmp_path), str(fast_runs), "--per-run", "--jobs", "1"]).stdout.split()
    )
    assert "│ 333 │ 1/1 │" in text and "│ never │ 0/2 │" in text


def test_a_damaged_final_checkpoint_names_its_repair_but_never_for_a_robot(
    refused: Refused, tmp_path: Path, hardware_run: MakeRun, fast_runs: Path
) -> None:
    runs = tmp_path / "runs"
    shutil.copytree(fast_runs, runs)
    robot = hardware_run(tmp_path / "robot")
    for run in (next(runs.glob("*/*")), robot):
        table = run / "final" / "metrics.csv"
        table.write_text(table.read_text()[:40])
    line = refused(["eval", str(next(runs.glob("*/*")))], "corrupted or truncated")
    assert f"'mpmlctl train --resume {next(runs.glob('*/*'))}' writes it again" in line
    line = refused(["eval", str(robot)], "corrupted or truncated")
    assert "--resume" not in line
