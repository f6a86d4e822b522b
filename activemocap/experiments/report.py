"""Outputs of the teleport experiment: results.json, the Table-1 markdown, trajectory and uncertainty plots.

Every file is written atomically (a temporary file in the same folder, then a rename), so an
interrupted run never leaves a half-written result.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from activemocap.experiments.teleport import EpisodeResult, ExperimentResult

POLICY_LABELS = {
    "oracle": "Oracle",
    "oracle-expected": "Oracle (expected error)",
    "active": "Ours (Active)",
    "random": "Random",
    "rotation-cw": "Constant Rotation (CW)",
    "rotation-ccw": "Constant Rotation (CCW)",
    "angle": "Constant Angle",
}


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def episode_document(e: EpisodeResult, key: str) -> dict:
    """An episode's entry in results.json: its key (``--resume``) and everything :func:`episode_from_document` needs
    to give the episode back (its tables and plots); NaN as null."""
    return _json_safe({
        "key": key,
        "clip": e.clip,
        "policy": e.policy,
        "seed": e.seed,
        "mean_error_m": e.mean_error_m,
        "frame_errors_m": e.frame_errors_m.tolist(),
        "evaluated_frames": e.evaluated_frames.tolist(),
        "chosen": e.chosen.tolist(),
        "rank_correlation_mean": float(e.rank_correlations.mean()) if e.rank_correlations.size else None,
        "rank_correlations": e.rank_correlations.tolist(),
        "camera_positions_m": e.camera_positions_m.tolist(),
        "pelvis_m": e.pelvis_m.tolist(),
        "candidate_scores": e.candidate_scores.tolist(),
        "candidate_errors_m": e.candidate_errors_m.tolist(),
        "snapshot": e.snapshot,
    })


def episode_from_document(doc: dict) -> EpisodeResult:
    """The episode of a results.json entry (:func:`episode_document`)."""
    def array(name, dtype=float, width=0):
        a = np.array(_nan_for_none(doc.get(name, [])), dtype=dtype)
        return a.reshape(0, width) if a.size == 0 and width else a

    return EpisodeResult(
        clip=doc["clip"], policy=doc["policy"], seed=int(doc["seed"]), frame_errors_m=array("frame_errors_m"),
        evaluated_frames=array("evaluated_frames", int), chosen=array("chosen", int),
        camera_positions_m=array("camera_positions_m", width=3), pelvis_m=array("pelvis_m", width=3),
        rank_correlations=array("rank_correlations"), snapshot=doc.get("snapshot"),
        candidate_scores=array("candidate_scores"), candidate_errors_m=array("candidate_errors_m"))


def _nan_for_none(value):
    if isinstance(value, (list, tuple)):
        return [_nan_for_none(v) for v in value]
    return np.nan if value is None else value


def results_document(result: ExperimentResult, settings: dict, docs: list[dict] | None = None,
                     completeness: dict | None = None, failures=()) -> dict:
    """The results.json content: ``complete``, the settings, every episode (``docs``: their entries as written
    or read back, default :func:`episode_document` without a key), the failures, the summary and the rank correlations."""
    completeness = completeness or {"complete": True, "episodes_finished": len(result.episodes),
                                    "episodes_planned": len(result.episodes), "episodes_failed": 0, "episodes_resumed": 0}
    return _json_safe({
        "complete": bool(completeness["complete"]),
        "settings": {**settings, **completeness},
        "episodes": docs if docs is not None else [episode_document(e, "") for e in result.episodes],
        "failed": list(failures),
        "summary": result.summary(),
        "rank_correlation": result.rank_correlation(),
    })


def markdown_table(result: ExperimentResult, completeness: dict | None = None) -> str:
    """Mean +/- std (metres, over seeds) per policy (rows) and clip (columns) that ran, like the paper's Table 1;
    a cell of one seed shows the mean alone; an incomplete run says how many episodes of how many it holds."""
    from activemocap.experiments.tables import completeness_line, summary_table

    summary = summary_table((e.policy, e.clip, e.seed, e.mean_error_m) for e in result.episodes)
    corr = result.rank_correlation()
    clips = [c for c in result.clips if any(c in row for row in summary.values())]
    lines = []
    if completeness is not None:
        note = completeness_line(completeness["episodes_finished"], completeness["episodes_planned"],
                                 completeness["episodes_failed"], completeness["episodes_resumed"])
        lines += [note, ""] if note else []
    if not clips:
        return "\n".join(lines + ["No episode finished."]) + "\n"
    lines += ["| policy | " + " | ".join(Path(c).name for c in clips) + " |", "|---|" + "---|" * len(clips)]
    order = [p for p in ("oracle", "oracle-expected", "active", "random", "rotation-cw", "rotation-ccw", "angle")
             if p in result.policies]
    order += [p for p in result.policies if p not in order]
    for policy in (p for p in order if p in summary):
        cells = [summary[policy][c].text() if c in summary[policy] else "–" for c in clips]
        lines.append(f"| {POLICY_LABELS.get(policy, policy)} | " + " | ".join(cells) + " |")
    if corr:
        cells = [f"{corr[c]['mean']:+.2f}" if c in corr else "–" for c in clips]
        lines.append("| Spearman(uncertainty, error) | " + " | ".join(cells) + " |")
    seeds = sorted({e.seed for e in result.episodes})
    lines.append("")
    lines.append(f"Mean per-joint position error (m) at the middle frame of the window, mean ± std over {len(seeds)} "
                 f"seed(s) ({', '.join(map(str, seeds))}; one seed: the mean alone).")
    return "\n".join(lines) + "\n"


def _save_figure(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())


def trajectory_figure(result: ExperimentResult, clip: str, seed: int | None = None):
    """The figure of :func:`plot_trajectories` (None without episodes of ``clip`` and ``seed``); the caller closes it."""
    import matplotlib

    matplotlib.use("Agg")

    from activemocap.experiments import figures

    seed = result.seeds[0] if seed is None else seed
    episodes = [e for e in result.episodes if e.clip == clip and e.seed == seed]
    if not episodes:
        return None
    fig, axes = figures.panel_grid(len(episodes))
    sc, walks = None, False
    for ax, e in zip(axes, episodes):
        ax.plot(e.pelvis_m[:, 1], e.pelvis_m[:, 0], "k-", lw=1.5, label="subject (true pelvis)")
        figures.mark_subject(ax, e.pelvis_m)
        walks = walks or any(t.get_gid() == figures.SUBJECT_DIRECTION_GID for t in ax.texts)
        ax.plot(e.camera_positions_m[:, 1], e.camera_positions_m[:, 0], "-", color="tab:blue", lw=0.6, alpha=0.6,
                label="camera path (teleports)")
        sc = ax.scatter(e.camera_positions_m[:, 1], e.camera_positions_m[:, 0], c=np.arange(len(e.camera_positions_m)),
                        cmap="viridis", s=10, label="camera viewpoint (colour: frame)")
        ax.set_title(f"{POLICY_LABELS.get(e.policy, e.policy)}: {e.mean_error_m:.3f} m", fontsize=9)
    figures.share_limits(axes, [e.pelvis_m for e in episodes] + [e.camera_positions_m for e in episodes])
    figures.legend_below(fig, axes, extra=[figures.direction_handle()] if walks else [])
    fig.colorbar(sc, ax=axes, shrink=0.8, label="frame")
    fig.suptitle(f"Teleport experiment, {Path(clip).name}, seed {seed}: the camera's viewpoints seen from above, "
                 f"one panel per policy (title: its mean middle-frame error)", fontsize=10)
    return fig


def plot_trajectories(result: ExperimentResult, clip: str, path: Path, seed: int | None = None) -> None:
    """Top-down (east right, north up) subject and camera trajectories, one panel per policy (at most three a row,
    all on the same axes), for one seed.

    The subject's pelvis is the black line, its start a white circle and its walking direction an
    arrow; the camera's ring viewpoints are dots coloured by frame (colour bar), joined in order by
    a thin blue line; the legend is below the panels.
    """
    import matplotlib.pyplot as plt

    fig = trajectory_figure(result, clip, seed)
    if fig is None:
        return
    _save_figure(fig, path)
    plt.close(fig)


def plot_uncertainty_vs_error(snapshot: dict, clip: str, path: Path) -> None:
    """For one decision: predicted uncertainty (left) and actual error (right) of every candidate, top-down."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.asarray(snapshot["candidate_positions_m"])
    subject = np.asarray(snapshot["subject_m"])
    unc = np.asarray(snapshot["uncertainty"], dtype=float)
    err = np.asarray([np.nan if v is None else v for v in snapshot["actual_error_m"]], dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 4.4), layout="constrained")
    for ax, values, title, unit in ((axes[0], unc, "predicted uncertainty", "policy score (lower is better)"),
                                    (axes[1], err, "actual error", "middle-frame error (m)")):
        ok = np.isfinite(values)
        sc = ax.scatter(pos[ok, 1], pos[ok, 0], c=values[ok], cmap="coolwarm", s=90, label="candidate")
        if (~ok).any():
            ax.scatter(pos[~ok, 1], pos[~ok, 0], marker="x", color="grey", s=40, label="invalid candidate")
        best = int(np.nanargmin(values))
        ax.scatter(pos[best, 1], pos[best, 0], s=300, facecolors="none", edgecolors="k", lw=2, label="lowest")
        ax.plot(subject[1], subject[0], "k*", ms=14, label="subject (forecast pelvis)")
        fig.colorbar(sc, ax=ax, shrink=0.8, label=unit)
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=8)
    rho = snapshot.get("spearman")
    title = f"Teleport experiment, {Path(clip).name}: the ring of candidates at frame {snapshot['frame']}"
    fig.suptitle(title + (f" (Spearman of uncertainty and error {rho:+.2f})" if rho is not None else ""), fontsize=10)
    _save_figure(fig, path)
    plt.close(fig)


def write_outputs(result: ExperimentResult, out_dir: Path, settings: dict, plots: bool = True, *,
                  docs: list[dict] | None = None, completeness: dict | None = None, failures=()) -> list[Path]:
    """results.json, tables.md and (``plots``) trajectories_<clip>.png, uncertainty_<clip>.png in ``out_dir`` (the
    flight experiment's names); returns the paths. Two clips of one name get a numeric suffix. ``docs``,
    ``completeness``, ``failures``: as :func:`results_document`."""
    out_dir = Path(out_dir)
    written = []
    doc = results_document(result, settings, docs, completeness, failures)
    atomic_write_bytes(out_dir / "results.json", (json.dumps(doc, indent=1) + "\n").encode())
    written.append(out_dir / "results.json")
    atomic_write_bytes(out_dir / "tables.md", markdown_table(result, doc["settings"]).encode())
    written.append(out_dir / "tables.md")
    if not plots:
        return written
    stems: list[str] = []
    for clip in result.clips:
        stem = Path(clip).stem
        stem = stem if stem not in stems else f"{stem}_{stems.count(stem) + 1}"
        stems.append(Path(clip).stem)
        p = out_dir / f"trajectories_{stem}.png"
        if any(e.clip == clip and e.seed == result.seeds[0] for e in result.episodes):
            plot_trajectories(result, clip, p)
            written.append(p)
        snaps = [e.snapshot for e in result.episodes if e.clip == clip and e.snapshot is not None]
        if snaps:
            p = out_dir / f"uncertainty_{stem}.png"
            plot_uncertainty_vs_error(snaps[0], clip, p)
            written.append(p)
    return written
