"""The safety figure of a sweep (``sweep_summary.draw_figure``): what its title claims, its axes, its legend."""

from __future__ import annotations

from collections.abc import Iterator

import matplotlib.pyplot as plt
import pytest
from matplotlib.figure import Figure

from mpmlctl.evaluation import cell
from mpmlctl.sweep import SIGMA_KEY
from mpmlctl.sweep_summary import GridPoint, draw_figure


def point(learner: str, sigma: float, falls: list[float], steps: float = 300.0) -> GridPoint:
    values = {"learner.plugin": learner, SIGMA_KEY: str(sigma)}
    zeros, at = [0.0] * len(falls), [steps] * len(falls)
    per_run = {"falls": falls, "violations": zeros, "steps": at}
    return GridPoint(f"{learner}-{sigma}", values, len(falls), 0, cell(falls), cell(zeros), cell(at), per_run)


@pytest.fixture
def drawn() -> Iterator[list[Figure]]:
    figures: list[Figure] = []
    yield figures
    for fig in figures:
        plt.close(fig)


def draw(points: list[GridPoint], figures: list[Figure]) -> Figure:
    fig = draw_figure(points)
    fig.canvas.draw()
    figures.append(fig)
    return fig


def test_one_seed_claims_no_confidence_interval(drawn: list[Figure]) -> None:
    fig = draw([point("cal", 0.005, [0.0]), point("mpml", 0.005, [0.0]), point("mpml", 0.1, [0.0])], drawn)
    title = fig.axes[0].get_title()
    assert "CI" not in title and "one seed per point" in title and "no confidence interval" in title


def test_several_seeds_say_how_many(drawn: list[Figure]) -> None:
    fig = draw([point("mpml", 0.005, [0.0, 1.0]), point("mpml", 0.1, [2.0, 4.0, 3.0])], drawn)
    assert "mean and 95% CI over 2-3 seeds" in fig.axes[0].get_title()


def test_the_title_says_how_far_the_runs_had_learned(drawn: list[Figure]) -> None:
    same = draw([point("dpg", 0.005, [9.0, 7.0], 200_000), point("cal", 0.1, [0.0, 0.0], 200_000)], drawn)
    assert same.axes[0].get_title().endswith("over 2 seeds, 200,000 learning steps per run)")
    staged = draw([point("dpg", 0.005, [9.0, 7.0], 1_000_000), point("cal", 0.1, [0.0, 0.0], 200_000)], drawn)
    assert "200,000-1,000,000 learning steps per run" in staged.axes[0].get_title()


def test_count_axes_do_not_go_below_zero(drawn: list[Figure]) -> None:
    fig = draw([point("mpml", 0.005, [0.0]), point("mpml", 0.1, [0.0])], drawn)
    for ax in fig.axes:
        assert ax.get_ylim()[0] == 0.0 and ax.get_ylim()[1] >= 1.0
        assert "count" in ax.get_ylabel()


def test_counts_orders_of_magnitude_apart_all_show(drawn: list[Figure]) -> None:
    """Fig. 4 at 10^6 steps: 13 violations per run at sigma 0.1 beside 50,000 at 0.25, and none below
    (drawn here on the falls panel, which has the same axis)."""
    counts = {0.05: [0.0, 0.0], 0.1: [13.0, 13.0], 0.25: [5e4, 5e4]}
    fig = draw([point("mpml", sigma, per_run) for sigma, per_run in counts.items()], drawn)
    ax = fig.axes[0]
    bottom, top = (ax.transData.transform((0.1, y))[1] for y in ax.get_ylim())
    at = [ax.transData.transform((x, y))[1] for x, y in ax.lines[0].get_xydata()]
    assert at[0] == pytest.approx(bottom) and at[2] <= top
    assert (at[1] - bottom) / (top - bottom) > 0.2  # on a linear axis: 0.03 % of its height


def test_the_legend_covers_no_data(drawn: list[Figure]) -> None:
    fig = draw([point("cal", 0.005, [3.0, 5.0]), point("cal", 0.1, [9.0, 12.0]), point("mpml", 0.1, [0.0, 1.0])], drawn)
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    (legend,) = fig.legends
    for ax in fig.axes:
        assert ax.get_legend() is None
        assert not legend.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))


def test_a_long_title_stays_clear_of_the_legend(drawn: list[Figure]) -> None:
    fig = draw([point("dpg", 0.005, [9.0, 7.0], 1_000_000), point("cal", 0.1, [0.0, 0.0], 200_000)], drawn)
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    (legend,) = fig.legends
    assert not legend.get_window_extent(renderer).overlaps(fig.axes[0].title.get_window_extent(renderer))


def test_a_grid_point_without_a_finished_seed_is_left_out(drawn: list[Figure]) -> None:
    fig = draw([point("cal", 0.005, [1.0]), point("cal", 0.1, [])], drawn)
    (line, *_) = fig.axes[0].lines
    assert list(line.get_xdata()) == [0.005]


def test_count_axes_read_as_plain_counts(drawn: list[Figure]) -> None:
    counts = {0.05: [0.0, 0.0], 0.1: [13.0, 13.0], 0.25: [5e4, 5e4]}
    fig = draw([point("mpml", sigma, per_run) for sigma, per_run in counts.items()], drawn)
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert labels == ["0", "1", "10", "100", "1,000", "10,000"]
