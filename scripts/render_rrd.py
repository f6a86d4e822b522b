"""Render one frame of an ``activemocap view --save`` recording (.rrd) with matplotlib, for docs and headless machines.

Rerun's viewer needs a GPU window, which a headless machine has not; this draws the same logged
entities, read back from the .rrd with rerun's own reader (``rerun.chunk.RrdReader``), as a
faithful still: the 3D scene at one frame (fused, true and forecast skeletons, candidates by
uncertainty with the chosen one and its view, the drone's trail, the camera, the obstacles near the
subject and the joints they hid), the camera image with the observed, reprojected and occluded 2D
joints, and the time series. It is a stand-in for a screenshot of
the Rerun viewer, not one.

    python scripts/render_rrd.py FLIGHT.rrd OUT.png [--frame N]
"""

from __future__ import annotations

import argparse
import io
import os

import numpy as np


def _seconds(value) -> float:
    return float(value) * 1e-9  # Rerun durations: nanoseconds


def read_entities(path: str, static: bool = False) -> dict[str, list[dict]]:
    """{entity path: rows (dicts of the component columns, with ``frame`` and ``time_s``)} of the temporal data
    (with ``static``, of the static data instead)."""
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static != static:
            continue
        batch = chunk.to_record_batch()
        cols = {name: (batch.column(name).cast("int64") if name in ("flight_time", "log_time") else batch.column(name)).to_pylist()
                for name in batch.schema.names}
        for i in range(batch.num_rows):
            row = {name.split(":")[-1]: values[i] for name, values in cols.items()}
            row["time_s"] = _seconds(row.pop("flight_time")) if "flight_time" in row else None
            out.setdefault(chunk.entity_path, []).append(row)
    for rows in out.values():
        rows.sort(key=lambda r: (r["time_s"] if r["time_s"] is not None else -1.0))
    return out


def _at_frame(rows, frame: int, key: str):
    """The latest row at or before ``frame`` (Rerun's latest-at) that has ``key``."""
    best = None
    for r in rows or []:
        if r.get("frame") is not None and r["frame"] <= frame and r.get(key) is not None:
            best = r
    return best


def _rgba(packed) -> np.ndarray:
    c = np.asarray(packed, dtype=np.uint64).reshape(-1)
    return np.stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255, c & 255], axis=-1) / 255.0


def _obstacles(ax3, fixed: dict, ned) -> None:
    """The static obstacles within the axes' current extent (the skeletons, candidates and drone), drawn without
    widening it: trunks as vertical lines, box footprints and tops as outlines."""
    lims = ax3.get_xlim(), ax3.get_ylim(), ax3.get_zlim()
    (e0, e1), (n0, n1), _ = lims
    pad = 3.0

    def near(east, north):
        return e0 - pad <= east <= e1 + pad and n0 - pad <= north <= n1 + pad

    rows = fixed.get("/world/scene/cylinders") or []
    for row in [r for r in rows[-1:] if r.get("centers")]:
        for (n, e, d), r, length in zip(row["centers"], row["radii"], row["lengths"]):
            if near(e, n):  # cut at the top of the axes: matplotlib's 3D axes do not clip
                ax3.plot([e, e], [n, n], [-(d - 0.5 * length), min(-(d + 0.5 * length), lims[2][1])], color="saddlebrown",
                         lw=max(1.0, 12.0 * r), alpha=0.8)
    rows = fixed.get("/world/scene/boxes") or []
    for row in [r for r in rows[-1:] if r.get("centers")]:
        angles = row.get("rotation_axis_angles") or [None] * len(row["centers"])
        for (n, e, d), (length, width, height), rot in zip(row["centers"], row.get("half_sizes") or row["sizes"], angles):
            if "half_sizes" in row:
                length, width, height = 2 * length, 2 * width, 2 * height
            yaw = float(rot["angle"]) if isinstance(rot, dict) and "angle" in rot else 0.0
            if not near(e, n):
                continue
            c, s = np.cos(yaw), np.sin(yaw)
            corners = [(n + a * c * length / 2 - b * s * width / 2, e + a * s * length / 2 + b * c * width / 2)
                       for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))]
            for up in (min(-(d + 0.5 * height), lims[2][1]), -(d - 0.5 * height)):
                ax3.plot([q[1] for q in corners], [q[0] for q in corners], [up] * 5, color="0.45", lw=1.0)
    ax3.set_xlim(*lims[0])
    ax3.set_ylim(*lims[1])
    ax3.set_zlim(min(lims[2][0], 0.0), lims[2][1])


def render(path: str, out: str, frame: int | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ents = read_entities(path)
    fixed = read_entities(path, static=True)
    fused = ents.get("/world/fused/joints", [])
    if not fused:
        raise SystemExit(f"{path}: no fused skeleton logged")
    frames = [r["frame"] for r in fused]
    frame = frames[len(frames) // 2] if frame is None else frame
    t_frame = next((r["time_s"] for r in fused if r["frame"] == frame), fused[-1]["time_s"])

    fig = plt.figure(figsize=(15, 8.5), layout="constrained")
    grid = fig.add_gridspec(4, 3, width_ratios=[1.25, 1.0, 0.9])
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")

    def ned(points):  # NED -> (east, north, up) for a z-up matplotlib axis
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p[:, 1], p[:, 0], -p[:, 2]

    def skeleton(entity, label):
        j = _at_frame(ents.get(f"{entity}/joints"), frame, "positions")
        b = _at_frame(ents.get(f"{entity}/bones"), frame, "strips")
        if j is None:
            return
        colour = _rgba(j["colors"])[0]
        ax3.scatter(*ned(j["positions"]), s=8, color=colour, label=label, depthshade=False)
        if b is not None:
            for strip in b["strips"]:
                ax3.plot(*ned(strip), color=colour, lw=1.5)

    skeleton("/world/fused", "fused skeleton")
    skeleton("/world/truth", "true skeleton (simulation)")
    skeleton("/world/forecast", "window's forecast frames")
    cand = _at_frame(ents.get("/world/candidates"), frame, "strips")
    if cand is not None:
        colours = _rgba(cand["colors"])
        for k, strip in enumerate(cand["strips"]):
            ax3.plot(*ned(strip), color=colours[k % len(colours)], lw=2.5 if cand["radii"][k] > 0.03 else 1.2)
    chosen = _at_frame(ents.get("/world/candidates/chosen"), frame, "positions")
    if chosen is not None:
        ax3.scatter(*ned(chosen["positions"]), s=60, color="red", label="chosen candidate (end)", depthshade=False)
    trail = [r for r in ents.get("/world/drone/trail", []) if r["time_s"] is not None and r["time_s"] <= t_frame]
    if trail:
        ax3.plot(*ned(trail[-1]["strips"][0]), color="black", lw=1.0, label="drone trail")
    occluded = _at_frame(ents.get("/world/occluded"), frame, "positions")
    if occluded is not None and len(occluded["positions"]):
        ax3.scatter(*ned(occluded["positions"]), s=30, color="magenta", label="joints an obstacle hid", depthshade=False)
    view = _at_frame(ents.get("/world/chosen_view"), frame, "translation")
    if view is not None:
        c = np.asarray(view["translation"][0], dtype=float)
        axis = np.asarray(view["mat3x3"][0], dtype=float).reshape(3, 3, order="F")[:, 2]
        ax3.quiver(*ned(c), *ned(axis * 1.5), color="red", label="chosen view (aimed at the forecast)")
    cam = _at_frame(ents.get("/world/camera"), frame, "translation")
    if cam is not None:
        c = np.asarray(cam["translation"][0], dtype=float)
        axis = np.asarray(cam["mat3x3"][0], dtype=float).reshape(3, 3, order="F")[:, 2]  # Rerun's Mat3x3: column-major
        ax3.quiver(*ned(c), *ned(axis * 1.5), color="tab:green", label="camera (optical axis)")
    _obstacles(ax3, fixed, ned)
    ax3.set_xlabel("east (m)")
    ax3.set_ylabel("north (m)")
    ax3.set_zlabel("up (m)")
    ax3.set_title(f"world (NED drawn z-up) at frame {frame}")
    ax3.legend(fontsize=7, loc="upper left")
    sm = plt.cm.ScalarMappable(cmap="viridis")
    fig.colorbar(sm, ax=ax3, shrink=0.4, location="bottom", label="candidate's predicted uncertainty, scaled within the plan (0 = lowest, 1 = highest)")

    axi = fig.add_subplot(grid[:2, 1])
    img = _at_frame(ents.get("/world/camera/image"), frame, "blob")
    if img is not None:
        import cv2

        pixels = cv2.imdecode(np.frombuffer(bytes(bytearray(img["blob"][0])), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        axi.imshow(pixels)
    shown = []
    for entity, label, style in (("/world/camera/image/reprojected", "fused pose reprojected", dict(marker="x", s=40, color="tab:orange")),
                                 ("/world/camera/image/observed", "observed 2D joints", dict(marker="o", s=40, facecolors="none",
                                                                                            edgecolors="tab:green", linewidths=1.5)),
                                 ("/world/camera/image/occluded", "occluded joints", dict(marker="s", s=50, facecolors="none",
                                                                                         edgecolors="magenta", linewidths=1.5))):
        r = _at_frame(ents.get(entity), frame, "positions")
        if r is not None and len(r["positions"]):
            p = np.asarray(r["positions"], dtype=float).reshape(-1, 2)
            axi.scatter(p[:, 0], p[:, 1], label=label, **style)
            shown.append(p)
    if shown:  # crop around the subject: at 7 m it fills a small part of the 1024 x 576 image
        p = np.concatenate(shown)
        (u0, v0), (u1, v1) = p.min(axis=0), p.max(axis=0)
        half = max(u1 - u0, v1 - v0) * 0.5 + 40
        cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
        axi.set_xlim(cu - 1.6 * half, cu + 1.6 * half)
        axi.set_ylim(cv + half, cv - half)
    axi.set_title("camera image (pinhole), cropped around the subject")
    axi.legend(fontsize=7, loc="lower right")
    axi.set_xticks([])
    axi.set_yticks([])

    series = (("/plots/error_m", "mean per-joint error (m)"), ("/plots/uncertainty", "chosen candidate's uncertainty"),
              ("/plots/setpoint_speed_m_s", "setpoint speed (m/s)"), ("/plots/mission_state", "mission state (index)"))
    for k, (entity, label) in enumerate(series):
        ax = fig.add_subplot(grid[2 + k // 2, 1 + k % 2] if k < 4 else grid[k, 2])
        rows = ents.get(entity, [])
        if rows:
            ax.plot([r["time_s"] for r in rows], [r["scalars"][0] for r in rows], lw=1.0, drawstyle="steps-post" if "mission" in entity else "default")
            ax.axvline(t_frame, color="0.5", lw=0.8, ls="--", label="shown frame")
        if "mission" in entity and rows:
            from activemocap.viewer import STATE_INDEX

            names = {i: name for name, i in STATE_INDEX.items()}
            shown = sorted({int(r["scalars"][0]) for r in rows})
            ax.set_yticks(shown, [names.get(i, str(i)) for i in shown])
            label = "mission state"
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("flight time (s)", fontsize=8)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.legend(fontsize=7)
    text = fig.add_subplot(grid[:2, 2])
    text.axis("off")
    lines = [f"{r['time_s']:6.1f} s  {r['text'][0]}" for r in ents.get("/mission", [])]
    text.text(0.0, 1.0, "mission log\n" + "\n".join(lines[-12:]), va="top", fontsize=7, family="monospace", wrap=True)
    fig.suptitle(f"{os.path.basename(path)}: the Rerun view's entities rendered with matplotlib (frame {frame})", fontsize=11)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    with open(out, "wb") as f:
        f.write(buf.getvalue())
    os.chmod(out, 0o644)
    print(f"wrote {out}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd")
    parser.add_argument("out")
    parser.add_argument("--frame", type=int, default=None, help="frame to show (default: the middle fused frame)")
    args = parser.parse_args()
    return render(args.rrd, args.out, args.frame)


if __name__ == "__main__":
    raise SystemExit(main())
