"""Figure of predicted vs logged 3-step trajectories (PNG, drawn on an Agg canvas: no global pyplot state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightmodel.fit import Horizons, predict_horizons
from flightmodel.model import constant_velocity
from flightmodel.params import FlightModelParams


def plot_predictions(path: str | Path, params: FlightModelParams, h: Horizons, title: str = "", every: int = 3, max_horizons: int = 120) -> None:
    """Top view (north/east) and altitude-proxy (down) of the logged positions and of the 3-step predictions
    (flight model and constant velocity) from every ``every``-th horizon, up to ``max_horizons`` of them."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    full = np.flatnonzero(h.mask.all(axis=1))[::every][:max_horizons]
    sub = h.take(full)
    pred = predict_horizons(params, sub)
    cv = constant_velocity(sub.position_m, sub.velocity_m_s, sub.dt_s)
    fig = Figure(figsize=(12, 5.5))
    FigureCanvasAgg(fig)
    ax_top, ax_down = fig.subplots(1, 2)
    for i in range(len(sub)):
        start = sub.position_m[i][None]
        actual = np.vstack([start, sub.target_m[i]])
        model = np.vstack([start, pred[i]])
        const = np.vstack([start, cv[i]])
        label = i == 0
        ax_top.plot(actual[:, 1], actual[:, 0], "k-", lw=1.5, label="logged" if label else None)
        ax_top.plot(model[:, 1], model[:, 0], "r.-", lw=0.8, ms=3, label=f"flight model ({params.kind})" if label else None)
        ax_top.plot(const[:, 1], const[:, 0], "b:", lw=0.8, label="constant velocity" if label else None)
        step_idx = i * 4 + np.arange(4)
        ax_down.plot(step_idx, -actual[:, 2], "k-", lw=1.5, label="logged" if label else None)
        ax_down.plot(step_idx, -model[:, 2], "r.-", lw=0.8, ms=3, label="flight model" if label else None)
        ax_down.plot(step_idx, -const[:, 2], "b:", lw=0.8, label="constant velocity" if label else None)
    ax_top.set_xlabel("east (m)")
    ax_top.set_ylabel("north (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("3-step predictions, top view")
    ax_down.set_xlabel("horizon (4 points each: start + 3 steps)")
    ax_down.set_ylabel("-d (m, up)")
    ax_down.set_title("3-step predictions, vertical")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, dpi=110, format="png")
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
