"""What the experiments' top-down trajectory figures share, so a person reads them without the docs.

* :func:`panel_grid`: at most :data:`PANELS_PER_ROW` panels a row, every panel on the same axes
  (the panels compare policies: the same metre is the same length in each, and the same place is
  at the same spot);
* :func:`share_limits`: one square range around everything drawn in any panel;
* :func:`mark_subject`: where the subject starts (a white circle) and which way it walks (an arrow);
* :func:`legend_below`: one legend for the figure, below the panels, never over the data.

North is up and east to the right (NED seen from above): a point (north, east) is drawn at
x = east, y = north. The gids of the marks (:data:`SUBJECT_START_GID`, :data:`SUBJECT_DIRECTION_GID`)
let the tests find them.
"""

from __future__ import annotations

import math

import numpy as np

PANELS_PER_ROW = 3
PANEL_SIZE_IN = (3.6, 3.6)
SUBJECT_START_GID = "subject-start"
SUBJECT_DIRECTION_GID = "subject-direction"
ARROW_MIN_TRAVEL_M = 0.3
"""A subject that moves less than this over the figure's frames gets no direction arrow (it stands), metres."""


def panel_grid(n: int, *, extra_width_in: float = 1.4, extra_height_in: float = 1.5):
    """(figure, the n panels' axes, row by row) on a grid of at most :data:`PANELS_PER_ROW` columns; the axes
    share x and y; the grid's unused cells are removed."""
    import matplotlib.pyplot as plt

    cols = max(1, min(PANELS_PER_ROW, n))
    rows = max(1, math.ceil(n / cols))
    w, h = PANEL_SIZE_IN
    fig, grid = plt.subplots(rows, cols, figsize=(w * cols + extra_width_in, h * rows + extra_height_in), squeeze=False,
                             sharex=True, sharey=True, layout="constrained")
    cells = list(grid.ravel())
    for ax in cells[n:]:
        ax.remove()
    axes = cells[:n]
    for k, ax in enumerate(axes):
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, lw=0.3)
        last_row = k + cols >= n  # nothing below it in its column
        if last_row:
            ax.set_xlabel("east (m)")
            ax.tick_params(labelbottom=True)
        if k % cols == 0:
            ax.set_ylabel("north (m)")
    return fig, axes


def share_limits(axes, points_ne, margin_m: float = 1.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """One square range (east, north) around every (N, 2+) north/east point of ``points_ne`` (a list of arrays),
    set on every axis; returns (xlim, ylim)."""
    pts = np.concatenate([np.asarray(p, dtype=float)[:, :2].reshape(-1, 2) for p in points_ne if len(p)]) \
        if any(len(p) for p in points_ne) else np.zeros((1, 2))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        pts = np.zeros((1, 2))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2.0, float(np.max(hi - lo)) / 2.0 + margin_m
    ylim = (centre[0] - half, centre[0] + half)  # north
    xlim = (centre[1] - half, centre[1] + half)  # east
    for ax in axes:
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
    return xlim, ylim


def mark_subject(ax, pelvis_m, color: str = "k") -> None:
    """The subject's start (a white circle edged in ``color``) and, when it walks, its direction: an arrow from the
    start along its first metre or so (or its whole path, when shorter)."""
    p = np.asarray(pelvis_m, dtype=float)
    if not len(p):
        return
    start = p[0, :2]
    ax.plot(start[1], start[0], "o", ms=8, mfc="white", mec=color, mew=1.5, zorder=5, label="subject's start",
            gid=SUBJECT_START_GID)
    travel = np.linalg.norm(p[:, :2] - start, axis=1)
    if travel.max(initial=0.0) < ARROW_MIN_TRAVEL_M:
        return
    k = int(np.argmax(travel >= min(1.5, travel.max())))
    end = p[k, :2]
    ax.annotate("", xy=(end[1], end[0]), xytext=(start[1], start[0]), zorder=6, gid=SUBJECT_DIRECTION_GID,
                arrowprops=dict(arrowstyle="-|>", color=color, lw=2.0, mutation_scale=16, shrinkA=0, shrinkB=0))


def direction_handle(color: str = "k"):
    """The legend's entry for :func:`mark_subject`'s arrow."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color=color, marker=r"$\rightarrow$", ms=14, linestyle="None", label="subject's walking direction")


def legend_below(fig, axes, extra=(), after: str = "subject's start") -> None:
    """One legend for the whole figure, below the panels (outside every panel's data): each label once, the
    ``extra`` handles (those of marks without one, such as the arrow) right after the label ``after``."""
    handles, labels = [], []
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    at = labels.index(after) + 1 if after in labels else len(labels)
    for handle in extra:
        if handle.get_label() not in labels:
            handles.insert(at, handle)
            labels.insert(at, handle.get_label())
            at += 1
    fig.legend(handles, labels, loc="outside lower center", ncol=min(4, max(1, len(labels))), fontsize=8, frameon=False)
