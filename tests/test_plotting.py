"""The figures of ``mpmlctl plot``, checked on short runs: labels, markers, legends, nominal lines, axes."""

from __future__ import annotations

import csv
import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.figure import Figure
from typer.testing import CliRunner

from mpmlctl import plotting
from mpmlctl.cli import app
from mpmlctl.evaluation import runs_under
from mpmlctl.leo import params
from mpmlctl.runs import read_csv


def profile_text(fast_learner_toml: str, plant: str = "ideal", test_every: int = 2) -> str:
    return fast_learner_toml.replace('plugin = "ideal"', f'plugin = "{plant}"').replace(
        "test_every_episodes = 2", f"test_every_episodes = {test_every}"
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, fast_learner_toml: str) -> list[plotting.PlotRun]:
    """DPG on two plants (a few test pairs each), and a run with a single test pair."""
    root = tmp_path_factory.mktemp("plot")
    for name, text in [
        ("fast", profile_text(fast_learner_toml)),
        ("bullet", profile_text(fast_learner_toml, plant="pybullet")),
        ("single", profile_text(fast_learner_toml, test_every=1000)),
    ]:
        (root / f"{name}.toml").write_text(text)
        args = ["train", "-p", str(root / f"{name}.toml"), "--steps", "300", "--out", str(root / "runs")]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
    chosen, left = plotting.read_runs(runs_under(root / "runs"))
    assert left == {"dry": [], "untested": []} and sorted(r.name for r in chosen) == ["bullet", "fast", "single"]
    return chosen


@pytest.fixture(scope="module")
def figures(runs: list[plotting.PlotRun]) -> Iterator[dict[str, Figure]]:
    drawn: dict[str, Figure] = {}
    for name, (draw, _) in plotting.FIGURES.items():
        fig = draw(runs)
        assert fig is not None
        fig.canvas.draw()  # lay out, so that extents are final
        drawn[name] = fig
    yield drawn
    plt.close("all")


def lines(fig: Figure) -> dict[str, Any]:
    return {str(line.get_label()): line for ax in fig.axes for line in ax.get_lines()}


def test_y_axes_say_what_they_show(figures: dict[str, Figure]) -> None:
    labels = [ax.get_ylabel() for ax in figures["learning_curves.png"].axes]
    for label, words in zip(
        labels,
        [("$L^u$", "cost", "sitting", "upper setpoint"), ("$L^l$", "cost", "standing", "lower setpoint"),
         ("$E^u$", "mismatch (rad)", "sitting"), ("$E^l$", "mismatch (rad)", "standing"), ("squats per episode",)],
        strict=True,
    ):  # fmt: skip
        assert all(word in label for word in words), label
    knee = {ax.get_ylabel() for ax in figures["knee_control.png"].axes}
    assert knee == {"knee voltage (V)", "learned compensation (V)"}


def test_a_run_with_one_test_point_is_drawn_as_a_marker(figures: dict[str, Figure]) -> None:
    for ax in figures["learning_curves.png"].axes:
        (single,) = [line for line in ax.get_lines() if line.get_label() == "single (1 run)"]
        assert np.size(single.get_xdata()) == 1 and single.get_marker() == "o"
        (several,) = [line for line in ax.get_lines() if line.get_label() == "fast (1 run)"]
        assert np.size(several.get_xdata()) > 1


def test_legends_cover_no_data(figures: dict[str, Figure]) -> None:
    for name, fig in figures.items():
        legends = [*fig.legends, *(legend for ax in fig.axes if (legend := ax.get_legend()) is not None)]
        assert legends, name
        renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
        for legend in legends:
            box = legend.get_window_extent(renderer)
            for ax in fig.axes:
                assert not box.overlaps(ax.get_window_extent(renderer)), f"{name}: the legend covers an axes"


def test_root_height_draws_every_profile_and_fills_up_to_four_lines(runs: list[plotting.PlotRun]) -> None:
    def as_profile(run: plotting.PlotRun, name: str) -> plotting.PlotRun:
        return replace(run, profile=run.profile.model_copy(update={"name": name}))

    five = [as_profile(runs[0], f"p{i}") for i in range(5)]  # five profiles of one run each
    assert [r.name for r in plotting.root_height_runs(five)] == ["p0", "p1", "p2", "p3", "p4"]
    two = [as_profile(runs[0], "a"), as_profile(runs[1], "a"), as_profile(runs[2], "a"), as_profile(runs[0], "b")]
    assert [(r.name, r.path) for r in plotting.root_height_runs(two)] == [
        ("a", runs[0].path), ("b", runs[0].path), ("a", runs[1].path),
    ]  # fmt: skip


def test_one_nominal_line_per_plant(figures: dict[str, Figure]) -> None:
    nominal = [label for label in lines(figures["root_height.png"]) if label.startswith("nominal controller")]
    assert sorted(nominal) == [
        "nominal controller (ideal plant, realistic model)",
        "nominal controller (pybullet plant, realistic model)",
    ]


def test_count_axes_start_at_zero(figures: dict[str, Figure]) -> None:
    squats = figures["learning_curves.png"].axes[-1]
    assert squats.get_ylim()[0] == 0.0 and squats.get_ylim()[1] >= 1.0


def test_knee_compensation_has_its_own_axis(figures: dict[str, Figure]) -> None:
    fig = figures["knee_control.png"]
    for left in [ax for ax in fig.axes if ax.get_ylabel() == "knee voltage (V)"]:
        (right,) = [ax for ax in fig.axes if ax is not left and ax.bbox.bounds == left.bbox.bounds]
        (compensation,) = right.get_lines()
        assert compensation.get_label() == "learned compensation (right axis)"
        assert [line.get_label() for line in left.get_lines()] == [
            "applied knee voltage (left axis)",
            "NMPC on the idealized model (left axis)",
        ]
        peak = float(np.abs(compensation.get_ydata()).max())
        low, high = right.get_ylim()
        assert high == pytest.approx(1.1 * max(peak, 1e-3)) and low == -high  # scaled to the compensation


def test_hardware_runs_have_no_trajectory_figures(runs: list[plotting.PlotRun]) -> None:
    robot = [plotting.PlotRun(r.path, r.profile, hardware=True) for r in runs]
    assert plotting.draw_root_height(robot) is None and plotting.draw_knee_control(robot) is None
    fig = plotting.draw_learning_curves(robot)
    assert fig is not None
    assert not [line for ax in fig.axes for line in ax.get_lines() if line.get_linestyle() == "--"]  # no nominal
    plt.close(fig)


def test_sample_efficiency_is_log_scaled_with_a_line_per_reference(runs: list[plotting.PlotRun]) -> None:
    from mpmlctl.profiles import load_profile

    references = [load_profile("coulomb-nmpc"), load_profile("coulomb-oracle")]
    fig = plotting.draw_sample_efficiency(runs, references)
    assert fig is not None
    (ax,) = fig.axes
    assert ax.get_xscale() == "log" and ax.get_ylim()[0] == 0.0
    drawn = lines(fig)
    assert {"bullet (1 run)", "fast (1 run)", "single (1 run)"} <= set(drawn)
    # coulomb-nmpc squats 0 times on its plant, the oracle 3 times (tests/plugins/controllers/nmpc)
    assert drawn["coulomb-nmpc (learns nothing)"].get_ydata()[0] == 0.0
    assert drawn["coulomb-oracle (learns nothing)"].get_ydata()[0] >= 3.0
    plt.close(fig)


def test_a_plant_that_heats_up_gets_a_temperature_panel(tmp_path: Path, fast_learner_toml: str) -> None:
    profile = tmp_path / "warm.toml"
    profile.write_text(fast_learner_toml.replace('friction = "coulomb"', 'friction = "thermal"'))
    result = CliRunner().invoke(app, ["train", "-p", str(profile), "--steps", "300", "--out", str(tmp_path / "runs")])
    assert result.exit_code == 0, result.output
    (run,) = runs_under(tmp_path / "runs")
    temperatures = [float(row["temperature"]) for row in read_csv(run / "metrics.csv")]
    assert all(t > params.AMBIENT_TEMPERATURE for t in temperatures)
    assert temperatures == sorted(temperatures)  # the motors only warm up within seconds of a 300 s time constant
    chosen, _ = plotting.read_runs([run])
    fig = plotting.draw_learning_curves(chosen)
    assert fig is not None
    *_, last = fig.axes
    assert "temperature" in last.get_ylabel() and len(fig.axes) == len(plotting.CURVES) + 1
    (curve,) = [line for line in last.get_lines() if line.get_label() == "warm (1 run)"]
    assert np.allclose(curve.get_ydata(), np.add(temperatures[0::2], temperatures[1::2]) / 2)
    plt.close(fig)


def test_runs_that_test_at_different_steps_are_drawn_over_their_common_span(
    runs: list[plotting.PlotRun], tmp_path: Path
) -> None:
    """DPG's episodes end at a fall, so its runs test at different steps; a curve is still drawn, each
    run counting with its latest test pair, and it ends where the shortest run ends."""
    (fast,) = [r for r in runs if r.name == "fast"]
    rows = read_csv(fast.path / "metrics.csv")
    assert len(rows) >= 6
    shifted = [{**row, "step": str(int(row["step"]) + 7)} for row in rows[:-2]]  # later, one pair fewer
    copies = []
    for name, content in [("a", rows), ("b", shifted)]:
        shutil.copytree(fast.path, tmp_path / name)
        with (tmp_path / name / "metrics.csv").open("w", newline="") as out:
            writer = csv.DictWriter(out, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(content)
        copies.append(plotting.PlotRun(tmp_path / name, fast.profile, fast.hardware))
    fig = plotting.draw_learning_curves(copies)
    assert fig is not None
    (curve,) = [line for line in fig.axes[0].get_lines() if line.get_label() == "fast (2 runs)"]

    def sitting(table: list[dict[str, str]]) -> list[tuple[int, float]]:
        return [(int(r["step"]), float(r["L_u"])) for r in table if r["pose"] == "sitting"]

    a, b = sitting(rows), sitting(shifted)
    expected_steps = sorted({s for s, _ in a + b if b[0][0] <= s <= b[-1][0]})
    latest = [[v for s, v in run if s <= step][-1] for step in expected_steps for run in (a, b)]
    assert np.array_equal(np.asarray(curve.get_xdata()), expected_steps)
    assert np.allclose(curve.get_ydata(), np.mean(np.reshape(latest, (-1, 2)), axis=1))
    plt.close(fig)


def test_an_interrupted_save_leaves_the_figure_that_was_there(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = tmp_path / "safety.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    plotting.save_figure(fig, before)
    good = before.read_bytes()
    assert good.startswith(b"\x89PNG")

    def interrupted(self: Figure, target: Any, **kwargs: Any) -> None:
        with open(target, "wb") if isinstance(target, (str, Path)) else target as handle:
            handle.write(good[:100])  # the first bytes of a PNG, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", interrupted)
    with pytest.raises(KeyboardInterrupt):
        plotting.save_figure(plt.figure(), before)
    assert before.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["safety.png"]


def test_a_figure_that_cannot_be_written_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from mpmlctl import atomic
    from mpmlctl.errors import RunError

    def full(path: Path, data: bytes) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(atomic, "write_bytes", full)
    with pytest.raises(RunError, match=r"cannot write the figure .*No space left on device.*free some space"):
        plotting.save_figure(plt.figure(), tmp_path / "f.png")
    with pytest.raises(RunError, match=r"cannot write the figure '/proc/x/f.png' \(No such file or directory\)"):
        plotting.save_figure(plt.figure(), Path("/proc/x/f.png"))  # its folder cannot be made
