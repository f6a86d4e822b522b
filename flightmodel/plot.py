"""Figure of predicted vs logged 3-step trajectories (PNG, drawn on an Agg canvas: no global pyplot state).

Labels in words with units: positions in metres (north/east seen from above, height above the log's
origin), time in seconds into the flight log; the title names the step (the control step, 0.2 s) and
how far ahead the predictions reach.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightmodel.fit import Horizons, predict_horizons
from flightmodel.model import constant_velocity
from flightmodel.params import FlightModelParams


def log_times_s(h: Horizons) -> np.ndarray:
    """(H, S + 1) time of each horizon's start and of its steps in the flight log(s), seconds: the start step's
    index times the step, plus the steps' own durations; several logs one after another (a start index that
    goes back begins the next log, one step after the previous one's last point)."""
    dt = np.where(h.mask, h.dt_s, 0.0)
    step_s = float(np.median(h.dt_s[h.mask])) if h.mask.any() else 0.2
    t0 = np.asarray(h.start, dtype=float) * step_s
    offset, out = 0.0, np.zeros((len(h), h.steps + 1))
    for i in range(len(h)):
        if i and h.start[i] < h.start[i - 1]:
            offset = out[i - 1].max() + step_s
        out[i] = offset + t0[i] + np.concatenate([[0.0], np.cumsum(dt[i])])
    return out


def predictions_figure(params: FlightModelParams, h: Horizons, title: str = "", every: int = 3, max_horizons: int = 120):
    """The figure of :func:`plot_predictions` (a matplotlib Figure on an Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    full = np.flatnonzero(h.mask.all(axis=1))[::every][:max_horizons]
    sub = h.take(full)
    pred = predict_horizons(params, sub)
    cv = constant_velocity(sub.position_m, sub.velocity_m_s, sub.dt_s)
    times = log_times_s(sub)
    steps = sub.steps
    step_s = float(np.median(sub.dt_s)) if len(sub) else params.dt_s
    fig = Figure(figsize=(12, 6.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax_top, ax_up = fig.subplots(1, 2)
    model_label = f"flight model ({params.kind}): predicted"
    for i in range(len(sub)):
        start = sub.position_m[i][None]
        actual = np.vstack([start, sub.target_m[i]])
        model = np.vstack([start, pred[i]])
        const = np.vstack([start, cv[i]])
        first = i == 0
        ax_top.plot(actual[:, 1], actual[:, 0], "k-", lw=1.5, label="logged position" if first else None)
        ax_top.plot(model[:, 1], model[:, 0], "r.-", lw=0.8, ms=3, label=model_label if first else None)
        ax_top.plot(const[:, 1], const[:, 0], "b:", lw=0.8, label="constant velocity: predicted" if first else None)
        ax_up.plot(times[i], -actual[:, 2], "k-", lw=1.5)
        ax_up.plot(times[i], -model[:, 2], "r.-", lw=0.8, ms=3)
        ax_up.plot(times[i], -const[:, 2], "b:", lw=0.8)
        ax_top.plot(start[0, 1], start[0, 0], "k.", ms=4, label="start of a prediction" if first else None)
        ax_up.plot(times[i][:1], -start[:, 2], "k.", ms=4)
    ax_top.set_xlabel("east (m)")
    ax_top.set_ylabel("north (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set_title("Seen from above")
    ax_up.set_xlabel("time in the flight log (s)")
    ax_up.set_ylabel("height above the log's origin (m)")
    ax_up.set_title("Height over time")
    for ax in (ax_top, ax_up):
        ax.grid(True, lw=0.3)
    fig.legend(*ax_top.get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=9, frameon=False)
    what = (f"{steps} steps of {step_s:.1f} s ({steps * step_s:.1f} s ahead) from a logged position and velocity, "
            f"one prediction every {every} control steps")
    fig.suptitle(f"{title}\n{what}" if title else what[0].upper() + what[1:])
    return fig


def plot_predictions(path: str | Path, params: FlightModelParams, h: Horizons, title: str = "", every: int = 3, max_horizons: int = 120) -> None:
    """Top view (north/east) and height over time of the logged positions and of the 3-step predictions
    (flight model and constant velocity) from every ``every``-th horizon, up to ``max_horizons`` of them;
    the title says the step (0.2 s) and how far ahead that is, the legend is below the panels."""
    fig = predictions_figure(params, h, title, every, max_horizons)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, dpi=110, format="png")
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
