"""Top-down trajectory plots of the flight experiment: one PNG per clip, one panel per policy (matplotlib Agg).

North is up and east to the right (NED seen from above). Each panel draws the drone's path over
the capture (dots coloured by captured frame, colour bar), its start (black triangle), the
subject's pelvis path (grey), and a few sight lines from the drone to the subject, for the first
seed of that clip and policy; every mark is in the legend. Files are written atomically.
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


def plot_trajectories(results, out_dir: str | Path) -> list[Path]:
    """One PNG per motion (``trajectories_<motion>.png``) under ``out_dir``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    motions = list(dict.fromkeys(r.motion for r in results))
    for motion in motions:
        first: dict[str, object] = {}
        for r in sorted((r for r in results if r.motion == motion), key=lambda r: r.seed):
            first.setdefault(r.policy, r)
        n = len(first)
        fig, axes = plt.subplots(1, n, figsize=(3.3 * n + 1.2, 3.9), squeeze=False, sharey=True, layout="constrained")
        sc = None
        for ax, (policy, r) in zip(axes[0], first.items()):
            drone, pelvis = r.drone_m, r.pelvis_m
            if len(drone):
                t = np.arange(len(drone))
                ax.plot(pelvis[:, 1], pelvis[:, 0], color="0.6", lw=1.5, label="subject (pelvis)")
                sc = ax.scatter(drone[:, 1], drone[:, 0], c=t, cmap="viridis", s=6, label="drone")
                ax.plot(drone[0, 1], drone[0, 0], "k^", ms=6, label="drone at the capture's start")
                for j, i in enumerate(range(0, len(drone), max(1, len(drone) // 8))):
                    ax.plot([drone[i, 1], pelvis[i, 1]], [drone[i, 0], pelvis[i, 0]], color="0.85", lw=0.6,
                            label="sight line" if j == 0 else None)
            ax.set_title(f"{policy}\n{r.mean_error_m:.3f} m (seed {r.seed})", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("east (m)")
            ax.grid(True, lw=0.3)
        axes[0][0].set_ylabel("north (m)")
        axes[0][0].legend(fontsize=7, loc="best")
        if sc is not None:
            fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.8, label="captured frame")
        fig.suptitle(f"Flight experiment, {motion}: top-down trajectories over the capture "
                     f"(title: mean middle-frame error)", fontsize=10)
        path = out_dir / f"trajectories_{motion}.png"
        _atomic_savefig(fig, path)
        plt.close(fig)
        written.append(path)
    return written
