"""The figures a person reads without the docs: each is rendered to a PNG in tmp_path, and what makes it readable
is checked on the figure that was saved: the legend outside every panel's data, at most three panels a row,
the panels that compare on the same axes, the subject's start and walking direction marked, labels in words
with units and the step in the title."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from activemocap.experiments.figures import SUBJECT_DIRECTION_GID, SUBJECT_START_GID

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def saved(monkeypatch):
    """Every matplotlib figure saved while the test runs, drawn (so its artists have their places)."""
    from matplotlib.figure import Figure

    figures = []
    savefig = Figure.savefig

    def spy(self, *args, **kwargs):
        figures.append(self)
        return savefig(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return figures


def _panels(fig) -> list:
    """The figure's data panels (not its colour bars)."""
    return [ax for ax in fig.axes if not hasattr(ax, "_colorbar") and ax.get_label() != "<colorbar>"]


def _legend_outside_the_data(fig) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)  # pyplot's figures lose theirs when closed
    canvas.draw()
    renderer = canvas.get_renderer()
    panels = _panels(fig)
    assert not [ax for ax in panels if ax.get_legend() is not None], "a legend inside a panel"
    assert len(fig.legends) == 1
    box = fig.legends[0].get_window_extent(renderer)
    for ax in panels:
        assert not box.overlaps(ax.get_window_extent(renderer)), (box, ax.get_title())


def _same_axes_and_at_most_three_a_row(panels) -> None:
    assert len({round(ax.get_position().x0, 3) for ax in panels}) <= 3
    assert len({tuple(np.round(ax.get_xlim(), 6)) for ax in panels}) == 1, [ax.get_xlim() for ax in panels]
    assert len({tuple(np.round(ax.get_ylim(), 6)) for ax in panels}) == 1, [ax.get_ylim() for ax in panels]


def _subject_marked(ax, pelvis_m) -> None:
    start = [a for a in ax.get_children() if a.get_gid() == SUBJECT_START_GID]
    assert len(start) == 1 and np.allclose(start[0].get_xydata()[0], [pelvis_m[0, 1], pelvis_m[0, 0]])
    (arrow,) = [a for a in ax.texts if a.get_gid() == SUBJECT_DIRECTION_GID]
    assert arrow.arrow_patch is not None
    tail, head = np.asarray(arrow.xyann, dtype=float), np.asarray(arrow.xy, dtype=float)
    walked = pelvis_m[-1, [1, 0]] - pelvis_m[0, [1, 0]]
    assert np.allclose(tail, pelvis_m[0, [1, 0]]) and np.dot(head - tail, walked) > 0  # it points the way it walks


def _walk(n: int, start=(-2.0, 1.0), heading_rad: float = 0.3) -> np.ndarray:
    """A subject walking 1.2 m/s at 5 Hz: (n, 3) NED."""
    t = np.arange(n) / 5.0
    north = start[0] + 1.2 * t * np.cos(heading_rad)
    east = start[1] + 1.2 * t * np.sin(heading_rad)
    return np.stack([north, east, np.full(n, -0.95)], axis=1)


def _ring(pelvis: np.ndarray, radius_m: float, turn_rad: float) -> np.ndarray:
    bearing = np.linspace(0.0, turn_rad, len(pelvis))
    return pelvis + radius_m * np.stack([np.cos(bearing), np.sin(bearing), np.full(len(pelvis), -0.2)], axis=1)


def test_the_teleport_figure_has_three_panels_a_row_on_shared_axes_a_legend_below_and_the_subject_marked(tmp_path, saved):
    """Before: five panels in one row, each on its own east range, the legend over the first panel's data, and
    nothing said where the subject started or which way it walked."""
    from activemocap.experiments.report import plot_trajectories

    pelvis = _walk(12)
    policies = ["active", "random", "rotation", "angle", "oracle"]
    episodes = [SimpleNamespace(clip="walk", seed=0, policy=p, mean_error_m=0.05 * (k + 1), pelvis_m=pelvis,
                                camera_positions_m=_ring(pelvis, 7.0, 0.5 * (k + 1))) for k, p in enumerate(policies)]
    result = SimpleNamespace(seeds=[0], episodes=episodes)
    path = tmp_path / "trajectories_walk.png"
    plot_trajectories(result, "walk", path)
    assert path.read_bytes()[:8] == PNG
    (fig,) = saved
    panels = _panels(fig)
    assert len(panels) == 5
    _same_axes_and_at_most_three_a_row(panels)
    _legend_outside_the_data(fig)
    for ax in panels:
        _subject_marked(ax, pelvis)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "subject's start" in labels and "subject's walking direction" in labels


def test_the_flight_figure_marks_the_subjects_start_and_direction_on_shared_axes_with_the_legend_below(tmp_path, saved):
    """Before: the subject's start and walking direction were not marked, each panel had its own east range,
    and the legend covered the first panel's drone path."""
    from activemocap.experiments import flight
    from activemocap.experiments.flight_plots import plot_trajectories

    pelvis = _walk(20, start=(6.8, 0.0), heading_rad=np.pi)  # walks south, at the drone
    results = [flight.EpisodeResult(motion="walk", policy=p, seed=0, mean_error_m=0.07, errors_m=np.array([0.07]),
                                    frames_captured=20, frames_evaluated=14, outcome="completed",
                                    drone_m=_ring(pelvis, 7.0, turn), pelvis_m=pelvis, chosen=("right",),
                                    sim_time_s=1.0, wall_time_s=1.0)
               for p, turn in (("active", 0.4), ("rotation-cw", -1.5), ("random", 0.1), ("angle", 0.0))]
    (path,) = plot_trajectories(results, tmp_path)
    assert path == tmp_path / "trajectories_walk.png" and path.read_bytes()[:8] == PNG
    (fig,) = saved
    panels = _panels(fig)
    assert len(panels) == 4
    _same_axes_and_at_most_three_a_row(panels)
    _legend_outside_the_data(fig)
    for ax in panels:
        _subject_marked(ax, pelvis)
        # everything drawn lies inside the shared range
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        for line in ax.get_lines():
            xy = line.get_xydata()
            assert np.all((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)), line.get_label()
    assert [ax.get_title() for ax in panels][:2] == ["Ours (Active): 0.070 m (seed 0)", "Constant rotation (CW): 0.070 m (seed 0)"]


def test_the_flight_model_fit_figure_speaks_in_words_with_units_and_names_the_step(tmp_path, saved):
    """Before: "horizon (4 points each: start + 3 steps)" and "-d (m, up)" on the axes, a title without the
    0.2 s step, and the legend over the top view's data."""
    from activemocap.cli import main
    from tests.support.flightmodel import write_synthetic_log

    log = write_synthetic_log(tmp_path / "flight.csv", n_steps=120)
    png = tmp_path / "fit.png"
    assert main(["flightmodel", "fit", str(log), "--out", str(tmp_path / "params.toml"), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG
    (fig,) = saved
    top, up = _panels(fig)
    assert (top.get_xlabel(), top.get_ylabel()) == ("east (m)", "north (m)")
    assert (up.get_xlabel(), up.get_ylabel()) == ("time in the flight log (s)", "height above the log's origin (m)")
    words = " ".join([fig.get_suptitle(), top.get_title(), up.get_title(), up.get_xlabel(), up.get_ylabel()])
    assert "horizon" not in words and "-d" not in words
    assert "3 steps of 0.2 s (0.6 s ahead)" in fig.get_suptitle()
    _legend_outside_the_data(fig)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:3] == ["logged position", "flight model (gain): predicted", "constant velocity: predicted"]
    times = np.concatenate([line.get_xdata() for line in up.get_lines()])
    assert np.all(np.diff(np.unique(times)) > 0.0) and times.max() - times.min() > 5.0  # seconds of the log
