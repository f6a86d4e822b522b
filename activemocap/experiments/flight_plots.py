"""Top-down trajectory plots of the flight experiment: one PNG per clip, one panel per policy (matplotlib Agg).

North is up and east to the right (NED seen from above). Each panel draws the drone's path over
the capture (dots coloured by captured frame, colour bar), its start (black triangle), the
subject's pelvis path (grey) with its start (white circle) and walking direction (arrow), and a
few sight lines from the drone to the subject, for the first seed of that clip and policy. The
panels (at most three a row) share their axes, so they compare at a glance; every mark is in the
one legend below them (activemocap/experiments/figures.py). Files are written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np


def _atomic_savefig(fig, path: Path) -> None:
    from activemocap.experiments.report import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def trajectory_figure(results, motion: str):
    """The figure of one motion (one panel per policy, the first seed of each); the caller closes it."""
    import matplotlib

    matplotlib.use("Agg")

    from activemocap.experiments import figures
    from activemocap.experiments.flight import ROW_NAMES

    first: dict[str, object] = {}
    for r in sorted((r for r in results if r.motion == motion), key=lambda r: r.seed):
        first.setdefault(r.policy, r)
    fig, axes = figures.panel_grid(len(first))
    sc, walks = None, False
    for ax, (policy, r) in zip(axes, first.items()):
        drone, pelvis = r.drone_m, r.pelvis_m
        if len(drone):
            t = np.arange(len(drone))
            ax.plot(pelvis[:, 1], pelvis[:, 0], color="0.45", lw=1.5, label="subject (pelvis)")
            figures.mark_subject(ax, pelvis)
            walks = walks or any(a.get_gid() == figures.SUBJECT_DIRECTION_GID for a in ax.texts)
            for j, i in enumerate(range(0, len(drone), max(1, len(drone) // 8))):
                ax.plot([drone[i, 1], pelvis[i, 1]], [drone[i, 0], pelvis[i, 0]], color="0.85", lw=0.6, zorder=1,
                        label="sight line (drone to subject)" if j == 0 else None)
            sc = ax.scatter(drone[:, 1], drone[:, 0], c=t, cmap="viridis", s=8, zorder=3, label="drone (colour: frame)")
            ax.plot(drone[0, 1], drone[0, 0], "k^", ms=7, zorder=4, label="drone at the capture's start")
        ax.set_title(f"{ROW_NAMES.get(policy, policy)}: {r.mean_error_m:.3f} m (seed {r.seed})", fontsize=9)
    figures.share_limits(axes, [r.drone_m for r in first.values()] + [r.pelvis_m for r in first.values()])
    figures.legend_below(fig, axes, extra=[figures.direction_handle()] if walks else [])
    if sc is not None:
        fig.colorbar(sc, ax=axes, shrink=0.8, label="captured frame")
    fig.suptitle(f"Flight experiment, {motion}: the drone's path over the capture seen from above, one panel per "
                 f"policy (title: its mean middle-frame error)", fontsize=10)
    return fig


def plot_trajectories(results, out_dir: str | Path) -> list[Path]:
    """One PNG per motion (``trajectories_<motion>.png``) under ``out_dir``; returns the paths written."""
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for motion in dict.fromkeys(r.motion for r in results):
        fig = trajectory_figure(results, motion)
        path = out_dir / f"trajectories_{motion}.png"
        _atomic_savefig(fig, path)
        plt.close(fig)
        written.append(path)
    return written
