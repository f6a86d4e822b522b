"""The same mission, motion and seed flown in lockstep and in real time over UDP; both fused errors; prints JSON.

Per seed, two flights of the real daemon with the demo's config (``activemocap demo``: the user's
``--config`` with the loopback's choices over it, ``activemocap.demo.demo_config``):

* **lockstep**: :func:`activemocap.lockstep.make_episode` + :func:`~activemocap.lockstep.run_episode`:
  the in-process emulator, the inline planner (time stands still while it computes), the
  discrete-event clock. Deterministic.
* **real time**: :func:`activemocap.demo.run_demo`: the emulator and the bridge in a child process
  over real UDP MAVLink and Zenoh, the daemon in this process with its planner in a worker process,
  on the wall clock. ``--burn-cores K`` keeps K more cores busy during it (K processes spinning in
  a loop, started by this tool and stopped whatever happens).

What is made equal: the config and its overrides (frames, motion, seed, calibration), the mission
(the demo's: take-off, start viewpoint, calibration orbit, capture, finish), the vehicle (the
emulator's default ``VehicleConfig`` in both), the world (motion loaded the same way, fixed camera
pitch, observation noise seeded with the seed) and the still phase: the demo's default
``sim.still = "until-capture"`` (the subject stands until the daemon's mission says capturing,
then the motion plays from its start and the noise restarts from the seed,
``sim_bridge.bridge.run_bridges``) is reproduced in lockstep by the same rule on the lockstep
frames (``UntilCapture``), where ``make_episode`` alone has a fixed ``still_s`` from time 0 and
noise drawn from the start. What cannot be equal is reported under ``setup``: the clocks (simulated
vs wall), the planner (inline, every frame planned at once, vs a worker whose frames arrive while it
computes and are dropped), the vehicle link (in-process state vs MAVSDK telemetry), and any key of
the user's config the demo's simulation child does not read (it loads the built-in defaults).

Metric (both runs): :func:`service.daemon.runner.mean_joint_error` of the decisions against the
truth, the mean per-joint error at the window's middle frame. Per frame: the same error per
decision, keyed by the evaluated frame's index since the motion started (frame 0: the first frame
of the motion), so frame k of both runs shows the subject in the same pose; the frames where real
time is more than 50 % worse than lockstep are listed with what the real-time daemon was doing
then (mission state, hover setpoints, the age of the plan in force, frames dropped before the
decision, the lag of its decision, its camera pose from telemetry against the true camera, how far
its viewpoint was from the lockstep run's). ``flight_wide`` gives what touches every frame: the
calibrated bones against the true ones, the camera poses' optical-axis and heading error, the mean
viewpoint gap, dropped frames and hovers, each with a sentence in ``why`` where it is large enough
to matter. ``truth_alignment`` checks that frame k shows the same pose in both runs.

Targets (issue 25): mean real-time error over the seeds within 25 % of lockstep on a quiet
machine, within 50 % with one more core kept busy (``--burn-cores 1``).

    python benchmarks/realtime_vs_lockstep.py [--motion M] [--frames N] [--seeds 0,1,2] [--config FILE]
        [--calibration-s S] [--burn-cores K] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter

import numpy as np

WORSE_FACTOR = 1.5
"""A frame is flagged where its real-time error exceeds this times its lockstep error."""
TARGET_QUIET = 1.25
TARGET_BURN = 1.5


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not v.size:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def _num(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


# --- the CPU burners -------------------------------------------------------------------------

@contextlib.contextmanager
def burners(count: int):
    """``count`` processes spinning in a busy loop while the block runs; terminated (then killed) however it ends."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(int(count)):
            procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# --- the two runs -----------------------------------------------------------------------------

def _config(config_path, motion, frames, seed, calibration_s, flight_log_dir):
    """The demo's config and settings (``demo_config``; the ports are unused in lockstep)."""
    from activemocap.demo import _free_port, demo_config

    return demo_config(config_path, motion=motion, frames=frames, calibration_s=calibration_s, seed=seed,
                       mavlink_port=_free_port(2), zenoh_port=_free_port(1), flight_log_dir=flight_log_dir)


class UntilCapture:
    """The loopback bridge's ``sim.still = "until-capture"`` on a lockstep episode's world.

    The rule of :func:`sim_bridge.bridge.run_bridges`, frame by frame: the subject stands in the
    clip's first pose (episode time 0) until the daemon's mission has entered capturing; at the first
    frame after that the motion starts (episode time 0 there, the time since then afterwards) and
    the observation noise restarts from the seed. The episode must be made with ``still_s=0``.
    """

    def __init__(self, episode) -> None:
        self.world = episode.sim.world
        self.mission = episode.daemon.mission
        self._capture = self.world.capture
        self.moving_since_s: float | None = None
        self.first_moving_frame: int | None = None
        self.world.capture = self.capture

    def _capturing(self) -> bool:
        from service.daemon.mission import State

        return any(t.target is State.CAPTURING for t in self.mission.history)

    def capture(self, frame_id, episode_time_s, vehicle, timestamp_s=None):
        now = float(episode_time_s if timestamp_s is None else timestamp_s)
        if self.moving_since_s is None and self._capturing():
            self.moving_since_s, self.first_moving_frame = now, int(frame_id)
            self.world.restart_noise()
        episode_s = 0.0 if self.moving_since_s is None else now - self.moving_since_s
        return self._capture(frame_id, episode_s, vehicle, timestamp_s=now)


def lockstep_run(config_path, motion, frames, seed, calibration_s) -> dict:
    """The lockstep flight: its result, daemon, truth and the still phase it used."""
    from activemocap.lockstep import make_episode, run_episode

    logs = tempfile.mkdtemp(prefix="activemocap-rt-vs-ls-")
    cfg, settings = _config(config_path, motion, frames, seed, calibration_s, logs)
    still = cfg.get_key("sim.still")
    # The demo's fixed still phase (sim.still = "fixed"): from the child's start there, from time 0 here.
    still_s = 0.0 if still == "until-capture" else settings.mission.calibration_duration_s + 25.0
    ep = make_episode(cfg, settings, motion=cfg.get_key("sim.motion"), still_s=still_s, seed=int(cfg.get_key("sim.seed")),
                      flight_log_path=os.path.join(logs, "lockstep.csv"))
    follower = UntilCapture(ep) if still == "until-capture" else None
    cameras: dict = {}
    ep.sim.on_capture(lambda c: cameras.__setitem__(round(float(c.observation.timestamp_s), 6),
                                                    (np.asarray(c.camera.position_m), np.asarray(c.camera.rotation))))
    frames_n = settings.mission.capture_frames or 0
    budget = 300.0 + 3.0 * settings.mission.calibration_duration_s * settings.mission.calibration_attempts \
        + 3.0 * frames_n / settings.loop.frame_rate_hz
    t0 = time.perf_counter()
    try:
        result = asyncio.run(run_episode(ep, max_time_s=budget))
    finally:
        shutil.rmtree(logs, ignore_errors=True)  # the flight log is not read: leave nothing behind
    return {"result": result, "daemon": ep.daemon, "truth": ep.truth, "cameras": cameras, "settings": settings, "cfg": cfg,
            "true_bones_m": np.asarray(ep.sim.world.clip.bone_lengths_m, dtype=float),
            "wall_s": time.perf_counter() - t0, "still": still, "still_s": still_s,
            "motion_start_frame": None if follower is None else follower.first_moving_frame,
            "motion_start_s": None if follower is None else follower.moving_since_s}


@contextlib.contextmanager
def _true_camera_listener(cameras: dict, cfg, settings):
    """While the daemon flies, a Zenoh client of the loopback's router keeps the true camera of every frame
    (``ground_truth``; the child's own truth store has the joints only), for the daemon's camera-pose error."""
    from core.zenoh_io import close_quietly, undeclare_quietly

    session, subscriber = _true_cameras(settings, cameras)
    try:
        yield
    finally:
        undeclare_quietly(subscriber)
        close_quietly(session)


def _true_cameras(settings, cameras: dict):
    """A Zenoh client session on the loopback's router filling ``cameras`` {timestamp: (position, rotation)}
    from the bridge's ground truth (on Zenoh's thread)."""
    from core.messages import GroundTruthMsg, Keys
    from core.zenoh_io import open_session

    session = open_session(connect=list(settings.zenoh.connect), mode="client")

    def on_sample(sample) -> None:
        try:
            msg = GroundTruthMsg.from_sample(sample.payload.to_bytes())
            cameras[round(float(msg.timestamp_s), 6)] = (np.asarray(msg.camera.position_m), np.asarray(msg.camera.rotation))
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise; a missing camera only shortens the figures
            pass

    return session, session.declare_subscriber(Keys(settings.zenoh.key_prefix).ground_truth, on_sample)


def realtime_run(config_path, motion, frames, seed, calibration_s, burn_cores: int) -> dict:
    """The real-time flight (``run_demo``) with ``burn_cores`` busy processes beside it."""
    from activemocap.demo import run_demo

    holder: dict = {"cameras": {}}
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with burners(burn_cores) as pids:
        out = run_demo(config_path=config_path, motion=motion, frames=frames, calibration_s=calibration_s, seed=seed,
                       watch=lambda cfg, settings: _true_camera_listener(holder["cameras"], cfg, settings), keep=holder,
                       out=None)  # the flight log in a temporary folder, removed: the figures come from `keep`
    holder.update(out=out, wall_s=time.perf_counter() - t0, load_at_start=load, load_at_end=os.getloadavg()[0],
                  burner_pids=pids)
    return holder


# --- per-frame errors and their context -------------------------------------------------------

def decision_errors(decisions, truth: dict) -> list[dict]:
    """Per decision, the error :func:`service.daemon.runner.mean_joint_error` averages (middle frame, else the
    current one; matched to the truth by timestamp), with the evaluated frame's time and camera position."""
    by_time = {round(float(t), 6): np.asarray(j) for t, j in truth.values()}
    rows = []
    for d in decisions:
        fused = d.fused
        index = fused.current_index
        if fused.middle_index <= fused.current_index:
            index = fused.middle_index
        t = round(float(fused.times_s[index]), 6)
        joints = by_time.get(t)
        if joints is None:
            continue
        camera = np.asarray(fused.window.camera.position_m, dtype=float).reshape(-1, 3)
        axes = np.asarray(fused.window.camera.rotation, dtype=float).reshape(-1, 3, 3)[..., :, 2]
        rows.append({"decision": d, "time_s": float(fused.times_s[index]),
                     "error_m": float(np.mean(np.linalg.norm(fused.poses_m[index] - joints, axis=-1))),
                     "camera_m": camera[index] if index < len(camera) else None,
                     "axis": axes[index] if index < len(axes) else None})
    return rows


def camera_error(row: dict, cameras: dict) -> tuple[float | None, float | None, float | None]:
    """The daemon's camera at an evaluated frame against the true one: (position error m, optical-axis angle deg,
    signed heading error of the optical axis deg: daemon minus truth, clockwise seen from above)."""
    true = cameras.get(round(row["time_s"], 6))
    if true is None or row.get("camera_m") is None:
        return None, None, None
    position, rotation = true
    mine, theirs = np.asarray(row["axis"], dtype=float), rotation[:, 2]
    axis = np.clip(float(np.dot(mine, theirs)), -1.0, 1.0)
    heading = math.atan2(mine[1], mine[0]) - math.atan2(theirs[1], theirs[0])
    heading = math.degrees(math.atan2(math.sin(heading), math.cos(heading)))
    return float(np.linalg.norm(row["camera_m"] - position)), math.degrees(math.acos(axis)), heading


def motion_start(truth: dict, transitions, rate_hz: float) -> tuple[float | None, str]:
    """The timestamp of the motion's first frame (episode time 0 of the motion), and how it was found.

    Until the motion starts every frame shows the clip's first pose; the motion's first frame still
    does (episode time 0), the next one no longer: the start is the frame before the first changed
    pose. A motion that never changes: the first frame at or after the daemon's entry into capturing."""
    items = sorted(truth.items())
    if not items:
        return None, "none"
    still = np.asarray(items[0][1][1], dtype=float)
    for i, (_, (t, joints)) in enumerate(items):
        if i > 0 and np.max(np.abs(np.asarray(joints, dtype=float) - still)) > 1e-9:
            return float(items[i - 1][1][0]), "pose"
    capturing = [t.time_s for t in transitions if t.target.value == "capturing"]
    if capturing:
        after = [float(t) for _, (t, _) in items if float(t) >= capturing[0] - 0.5 / rate_hz]
        if after:
            return after[0], "transition"
    return None, "none"


def frame_index(t_s: float, start_s: float, rate_hz: float) -> int:
    return int(round((float(t_s) - start_s) * rate_hz))


def _state_at(transitions, t_s: float) -> tuple[str, str]:
    state, reason = "connecting", ""
    for tr in transitions:
        if tr.time_s <= t_s:
            state, reason = tr.target.value, tr.reason
        else:
            break
    return state, reason


def _plan_times(daemon) -> list[tuple[float, float, int]]:
    """(frame timestamp, decision back, frame id) of every planned frame, by decision time."""
    stamps = {d.frame_id: d.timestamp_s for d in daemon.decisions}
    out = [(stamps.get(fid, math.nan), back, fid) for fid, (_, back, _) in daemon.handoff.frame_planner_s.items()]
    return sorted(out, key=lambda x: x[1])


def _capture_span(result) -> tuple[float, float]:
    """(the first entry into capturing, the first end of the capture after it) on the daemon's clock."""
    starts = [t.time_s for t in result.transitions if t.target.value == "capturing"]
    start = starts[0] if starts else math.inf
    ends = [t.time_s for t in result.transitions if t.time_s >= start and t.target.value in _CAPTURE_ENDS]
    return start, ends[0] if ends else math.inf


_CAPTURE_ENDS = ("finishing", "done", "aborted", "failsafe_action", "pilot_takeover", "link_lost")


def timing_facts(run: dict) -> dict:
    """What can explain a gap: decision CPU/wall ms, the plan's lag and staleness, setpoint gaps, hovers, drops."""
    daemon, result, s = run["daemon"], run["result"], run["settings"]
    planned = [d for d in result.decisions if d.planned]
    plans = _plan_times(daemon)
    lag = [back - stamp for stamp, back, _ in plans]
    interval = list(np.diff([back for _, back, _ in plans])) if len(plans) > 1 else []
    back_of = {fid: back for _, back, fid in plans}
    start, end = _capture_span(result)
    in_capture = [x for x in daemon.streamer.sent if start <= x.time_s <= end]
    sources = Counter(x.source for x in in_capture)
    ages = []
    for x in in_capture:
        fid = daemon.handoff.command_frames.get(x.command_id)
        if fid is not None and fid in back_of:
            ages.append(x.time_s - back_of[fid])
    gaps = daemon.streamer.gaps_s()
    stamps = sorted(d.timestamp_s for d in result.decisions)
    period = 1.0 / s.loop.frame_rate_hz
    dropped_between = [int(round((b - a) / period)) - 1 for a, b in zip(stamps, stamps[1:])]
    lat = daemon.frame_to_setpoint_latencies_s()
    return {
        "decision_cpu_ms": _stats([d.timings_ms.get("cpu") for d in planned]),
        "decision_wall_ms": _stats([d.timings_ms.get("total") for d in planned]),
        "plan_lag_s": _stats(lag),
        "plan_lag_note": "decision back in the daemon minus its frame's timestamp (0 in lockstep: time stands while it plans)",
        "plan_interval_s": _stats(interval),
        "command_age_at_setpoint_s": _stats(ages),
        "plan_hover_s": s.loop.plan_hover_s,
        "setpoint_sources_during_capture": dict(sources),
        "max_setpoint_gap_s": float(gaps.max()) if gaps.size else 0.0,
        "setpoint_gap_p50_s": float(np.percentile(gaps, 50)) if gaps.size else None,
        "frame_to_setpoint_s": _stats(lat),
        "frames_dropped_between_decisions": int(sum(x for x in dropped_between if x > 0)),
        "observations_skipped_by_planner": int(result.counters.get("observation.skipped_by_planner", 0)),
        "observation_counters": {k: v for k, v in sorted(result.counters.items()) if k.startswith("observation.")},
        "observation_counters_note": "over the whole flight (take-off and calibration too); no_pose: a frame with no "
                                     "telemetry near its stamp, dropped",
        "hovers_during_capture": [{"time_s": t.time_s - start, "reason": t.reason} for t in result.transitions
                                  if t.target.value == "hover" and start <= t.time_s <= end],
        "refits": {"attempts": daemon.refitter.attempts, "adopted": daemon.refitter.adopted},
        "calibration": {k: v for k, v in result.counters.items() if k.startswith("calibration.")},
    }


def per_frame(run: dict) -> tuple[dict[int, dict], dict]:
    """{frame index since the motion's start: row} of a run's evaluated frames, and how the start was found."""
    result, truth, rate = run["result"], run["truth"], run["settings"].loop.frame_rate_hz
    start, how = motion_start(truth, result.transitions, rate)
    if run.get("motion_start_s") is not None:  # lockstep: known exactly; the detection is checked against it
        detected = start
        start, how = run["motion_start_s"], "exact"
        check = None if detected is None else frame_index(detected, start, rate)
    else:
        check = None
    rows: dict[int, dict] = {}
    if start is None:
        return rows, {"method": how, "start_s": None}
    for row in decision_errors(result.decisions, truth):
        k = frame_index(row["time_s"], start, rate)
        row["decision_frame"] = frame_index(row["decision"].timestamp_s, start, rate)
        row["camera_error_m"], row["camera_angle_deg"], row["camera_heading_deg"] = camera_error(row, run.get("cameras", {}))
        if k in rows:  # the first, short windows can share their middle frame: keep both in the mean
            prev = rows[k]
            prev.setdefault("errors", [prev["error_m"]]).append(row["error_m"])
            prev["error_m"] = float(np.mean(prev["errors"]))
            continue
        rows[k] = row
    return rows, {"method": how, "start_s": start, **({"detected_offset_frames": check} if check is not None else {})}


def frame_context(run: dict, row: dict, lockstep_row: dict | None, start_s: float) -> dict:
    """What the real-time daemon was doing around an evaluated frame, and the likely reasons for its error."""
    daemon, result, s = run["daemon"], run["result"], run["settings"]
    period = 1.0 / s.loop.frame_rate_hz
    t = row["time_s"]
    d = row["decision"]
    state, reason = _state_at(result.transitions, t)
    sent = [x for x in daemon.streamer.sent if t - period < x.time_s <= t]
    sources = Counter(x.source for x in sent)
    plans = _plan_times(daemon)
    before = [back for _, back, _ in plans if back <= t]
    plan_age = t - before[-1] if before else None
    stamps = sorted(x.timestamp_s for x in result.decisions)
    i = stamps.index(d.timestamp_s) if d.timestamp_s in stamps else -1
    dropped = int(round((stamps[i] - stamps[i - 1]) / period)) - 1 if i > 0 else 0
    entry = daemon.handoff.frame_planner_s.get(d.frame_id)
    lag = None if entry is None else entry[1] - d.timestamp_s
    view_gap = None
    if lockstep_row is not None and row.get("camera_m") is not None and lockstep_row.get("camera_m") is not None:
        view_gap = float(np.linalg.norm(row["camera_m"] - lockstep_row["camera_m"]))
    reasons: list[tuple[str, str]] = []  # (kind, what)
    cam, angle = row.get("camera_error_m"), row.get("camera_angle_deg")
    if cam is not None and (cam > 0.05 or angle > 0.5):
        base = "" if lockstep_row is None or lockstep_row.get("camera_error_m") is None else \
            f" (lockstep {lockstep_row['camera_error_m']:.3f} m, {lockstep_row['camera_angle_deg']:.2f} deg)"
        reasons.append(("camera pose", f"camera pose from telemetry {cam:.3f} m and {angle:.2f} deg off the true camera{base}"))
    if state != "capturing":
        reasons.append(("not capturing", f"mission {state}" + (f" ({reason})" if reason else "")))
    hovering = sum(n for src, n in sources.items() if src.startswith("hover"))
    if hovering:
        reasons.append(("hover", f"{hovering} of {len(sent)} setpoints in the frame's period were hover ({', '.join(sorted(sources))})"))
    if plan_age is None:
        reasons.append(("no plan", "no planned decision yet"))
    elif plan_age > s.loop.plan_hover_s:
        reasons.append(("stale plan", f"the plan in force was {plan_age:.2f} s old (plan_hover_s {s.loop.plan_hover_s:g})"))
    if dropped > 0:
        reasons.append(("frames dropped", f"{dropped} frame(s) dropped before the decision (planner busy)"))
    if lag is not None and lag > period:
        reasons.append(("late decision", f"the decision came {lag * 1e3:.0f} ms after its frame"))
    if view_gap is not None and view_gap > 0.5:
        reasons.append(("viewpoint", f"viewpoint {view_gap:.2f} m from the lockstep run's (the flight paths diverged)"))
    if not reasons:
        reasons.append(("other", "no timing fault and no camera-pose error found at this frame: another viewpoint"
                        + (f" ({view_gap:.2f} m apart)" if view_gap is not None else "") + " and its own fusion window"))
    return {"mission_state": state, "setpoint_sources": dict(sources), "plan_age_s": _num(plan_age),
            "camera_error_m": cam, "camera_angle_deg": angle,
            "frames_dropped_before_decision": dropped, "decision_lag_s": _num(lag),
            "decision_frame": frame_index(d.timestamp_s, start_s, s.loop.frame_rate_hz), "planned": bool(d.planned),
            "viewpoint_gap_m": view_gap, "causes": [kind for kind, _ in reasons], "why": [what for _, what in reasons]}


def _run_summary(run: dict, err, n, rows: dict) -> dict:
    result = run["result"]
    return {"outcome": result.outcome, "error": result.error or None, "mean_joint_error_m": _num(err) if err is not None else None,
            "frames_captured": int(result.frames_captured), "frames_evaluated": int(n), "wall_s": run["wall_s"],
            "camera_pose_error": {
                "position_m": _stats([r["camera_error_m"] for r in rows.values()]),
                "optical_axis_deg": _stats([r["camera_angle_deg"] for r in rows.values()]),
                "note": "the daemon's camera (telemetry interpolated to the frame stamp) at each evaluated frame against "
                        "the world's true camera"}}


def compare_seed(config_path, motion, frames, seed, calibration_s=None, burn_cores: int = 0) -> dict:
    """One seed: the lockstep flight, then the real-time one; both errors, their ratio, timing facts, per frame."""
    from service.daemon.runner import mean_joint_error

    ls = lockstep_run(config_path, motion, frames, seed, calibration_s)
    rt = realtime_run(config_path, motion, frames, seed, calibration_s, burn_cores)
    ls_err, ls_n = mean_joint_error(ls["result"].decisions, ls["truth"])
    rt_err, rt_n = mean_joint_error(rt["result"].decisions, rt["truth"])
    out = rt["out"]
    if (rt_err is None) != (out["mean_joint_error_m"] is None) or (rt_err is not None and not math.isclose(rt_err, out["mean_joint_error_m"])):
        raise RuntimeError(f"seed {seed}: the caught decisions give {rt_err}, the demo reported {out['mean_joint_error_m']}")
    ls_rows, ls_start = per_frame(ls)
    rt_rows, rt_start = per_frame(rt)
    for rows, err in ((ls_rows, ls_err), (rt_rows, rt_err)):  # the per-frame errors are the metric's, frame by frame
        values = [e for r in rows.values() for e in r.get("errors", [r["error_m"]])]
        if err is not None and values and not math.isclose(float(np.mean(values)), err, rel_tol=1e-9):
            raise RuntimeError(f"seed {seed}: per-frame errors average {np.mean(values)}, mean_joint_error {err}")
    frames_all = sorted(set(ls_rows) | set(rt_rows))

    def cell(rows, k, key):
        return _num(rows[k][key]) if k in rows and rows[k].get(key) is not None else None

    table = [[k, cell(ls_rows, k, "error_m"), cell(rt_rows, k, "error_m"), cell(ls_rows, k, "camera_error_m"),
              cell(rt_rows, k, "camera_error_m"), cell(rt_rows, k, "camera_angle_deg")] for k in frames_all]
    worse, missing = [], []
    for k in frames_all:
        a, b = ls_rows.get(k), rt_rows.get(k)
        if a is not None and b is None:
            missing.append(k)
        if a is None or b is None or not b["error_m"] > WORSE_FACTOR * a["error_m"]:
            continue
        worse.append({"frame": k, "lockstep_m": a["error_m"], "realtime_m": b["error_m"], "ratio": b["error_m"] / a["error_m"],
                      **frame_context(rt, b, a, rt_start["start_s"])})
    ratio = rt_err / ls_err if rt_err is not None and ls_err else None
    cause_counts = Counter(kind for item in worse for kind in item["causes"])
    return {
        "seed": int(seed),
        "motion": ls["cfg"].get_key("sim.motion"),
        "frames": int(ls["settings"].mission.capture_frames),
        "calibration_s": float(ls["settings"].mission.calibration_duration_s),
        "lockstep": {**_run_summary(ls, ls_err, ls_n, ls_rows), "timing": timing_facts(ls),
                     "motion_start": ls_start},
        "realtime": {**_run_summary(rt, rt_err, rt_n, rt_rows), "timing": timing_facts(rt), "motion_start": rt_start,
                     "max_setpoint_gap_s": out["max_setpoint_gap_s"], "setpoints_outside_envelope": out["setpoints_outside_envelope"],
                     "load_average_at_start": rt["load_at_start"], "load_average_at_end": rt["load_at_end"],
                     "burn_cores": int(burn_cores)},
        "ratio": ratio,
        "per_frame": {"columns": ["frame", "lockstep_m", "realtime_m", "lockstep_camera_error_m", "realtime_camera_error_m",
                                  "realtime_camera_angle_deg"], "rows": table,
                      "frame_note": "index of the evaluated (middle) frame since the motion's first frame; null: no decision evaluated it",
                      "realtime_missing": missing,
                      "realtime_worse": worse, "worse_factor": WORSE_FACTOR,
                      "realtime_worse_causes": dict(cause_counts)},
        "truth_alignment": truth_alignment(ls, ls_start["start_s"], rt, rt_start["start_s"]),
        "flight_wide": flight_wide(ls, rt, ls_rows, rt_rows, len(worse)),
        "setup": setup_facts(ls),
    }


def flight_wide(ls: dict, rt: dict, ls_rows: dict, rt_rows: dict, worse: int) -> dict:
    """The differences that touch every frame of the capture, and a sentence for each that is large enough to matter.

    The calibrated bone lengths (both fits against the clip's true bones: the same clip in both runs), the
    camera poses from telemetry against the true cameras, how far the flight paths diverged, the frames the
    real-time daemon dropped or hovered through."""
    true = ls["true_bones_m"]
    bones = {name: run["daemon"].sequence.bone_lengths_m for name, run in (("lockstep", ls), ("realtime", rt))}

    def bone_error(b):
        return None if b is None else float(np.mean(np.abs(np.asarray(b, dtype=float) - true)))

    calibration = {f"{name}_bone_error_m": bone_error(b) for name, b in bones.items()}
    calibration["between_runs_m"] = (None if any(b is None for b in bones.values()) else
                                     float(np.mean(np.abs(np.asarray(bones["lockstep"]) - np.asarray(bones["realtime"])))))
    calibration["note"] = "mean absolute difference of the 14 bone lengths the capture used from the clip's true ones"
    common = [k for k in sorted(set(ls_rows) & set(rt_rows))
              if ls_rows[k].get("camera_m") is not None and rt_rows[k].get("camera_m") is not None]
    gaps = [float(np.linalg.norm(rt_rows[k]["camera_m"] - ls_rows[k]["camera_m"])) for k in common]
    axis = {name: _stats([r["camera_angle_deg"] for r in rows.values()]) for name, rows in (("lockstep", ls_rows), ("realtime", rt_rows))}
    heading = {name: _stats([abs(r["camera_heading_deg"]) for r in rows.values() if r["camera_heading_deg"] is not None])
               for name, rows in (("lockstep", ls_rows), ("realtime", rt_rows))}
    signed = [r["camera_heading_deg"] for r in rt_rows.values() if r["camera_heading_deg"] is not None]
    rt_t = timing_facts(rt)
    why = []
    ls_b, rt_b = calibration["lockstep_bone_error_m"], calibration["realtime_bone_error_m"]
    if ls_b is not None and rt_b is not None and rt_b > ls_b + 0.005:
        why.append(f"calibration: the real-time orbit's bones are {1e3 * rt_b:.0f} mm off the true ones on average "
                   f"(lockstep {1e3 * ls_b:.0f} mm); every captured frame inherits it")
    if axis["realtime"]["p50"] is not None and axis["lockstep"]["p50"] is not None and axis["realtime"]["p50"] > axis["lockstep"]["p50"] + 0.1:
        text = (f"camera pose: the real-time camera from telemetry is {axis['realtime']['p50']:.2f} deg off the true optical "
                f"axis at the median, {axis['realtime']['max']:.2f} at most (lockstep {axis['lockstep']['p50']:.2f})")
        if signed:
            share = max(np.mean(np.asarray(signed) > 0), np.mean(np.asarray(signed) < 0))
            text += (f"; in heading {heading['realtime']['p50']:.2f} deg at the median, signed mean {np.mean(signed):+.2f}, "
                     f"{100 * share:.0f} % of the frames of one sign"
                     + (" (a steady offset while the drone turns one way: consistent with telemetry stamped on arrival, later "
                        "than the state it carries)" if share >= 0.9 else ""))
        why.append(text)
    if gaps and float(np.mean(gaps)) > 0.5:
        why.append(f"flight path: the two drones' viewpoints are {np.mean(gaps):.2f} m apart on average over the evaluated "
                   f"frames, {max(gaps):.2f} m at most")
    if rt_t["frames_dropped_between_decisions"]:
        why.append(f"frames dropped: {rt_t['frames_dropped_between_decisions']} frame slots had no real-time decision")
    if rt_t["hovers_during_capture"]:
        why.append(f"hover: {len(rt_t['hovers_during_capture'])} hover(s) during the capture")
    if worse:
        why.append(f"{worse} frame(s) more than {100 * (WORSE_FACTOR - 1):.0f} % worse in real time (per_frame.realtime_worse)")
    return {"calibration": calibration, "camera_optical_axis_error_deg": axis, "camera_heading_error_deg": heading,
            "realtime_camera_heading_error_signed_mean_deg": float(np.mean(signed)) if signed else None,
            "viewpoint_gap_m": _stats(gaps), "why": why}


def truth_alignment(ls: dict, ls_start, rt: dict, rt_start) -> dict:
    """How well frame k of one run shows the subject as frame k of the other: the mean per-joint distance
    between the two truths at each frame index since the motion's start (the frames' instants differ by the
    real-time bridge's jitter; metres apart means the motion starts are misaligned)."""
    if ls_start is None or rt_start is None:
        return {"frames": 0, "mean_joint_distance_m": _stats([])}
    rate = ls["settings"].loop.frame_rate_hz

    def by_index(truth, start):
        return {frame_index(t, start, rate): np.asarray(j, dtype=float) for t, j in truth.values() if t >= start - 0.5 / rate}

    a, b = by_index(ls["truth"], ls_start), by_index(rt["truth"], rt_start)
    common = sorted(set(a) & set(b))
    distance = [float(np.mean(np.linalg.norm(a[k] - b[k], axis=-1))) for k in common]
    return {"frames": len(common), "mean_joint_distance_m": _stats(distance)}


def setup_facts(ls: dict) -> dict:
    """How the two flights were set up: what is aligned, what differs by construction, what differs by the config."""
    import config

    cfg, child = ls["cfg"], config.load()
    unread = {}
    for key in ("sim.subject_position_m", "sim.subject_heading_rad"):
        if cfg.get_key(key) != child.get_key(key):
            unread[key] = {"config": cfg.get_key(key), "simulation_child": child.get_key(key)}
    for section in ("camera", "observation"):
        mine, theirs = dict(cfg.section(section)), dict(child.section(section))
        for key in sorted(set(mine) | set(theirs)):
            if mine.get(key) != theirs.get(key):
                unread[f"{section}.{key}"] = {"config": mine.get(key), "simulation_child": theirs.get(key)}
    s = ls["settings"]
    if np.any(np.asarray(s.camera_offset_body_m, dtype=float)):
        unread["camera.offset_body_m (the child's World films with none)"] = {
            "config": [float(x) for x in s.camera_offset_body_m], "simulation_child": [0.0, 0.0, 0.0]}
    return {
        "aligned": {
            "config": "activemocap.demo.demo_config for both (the same file, motion, frames, seed, calibration)",
            "mission": f"the demo's: calibration {s.mission.calibration} {s.mission.calibration_duration_s:g} s, "
                       f"{s.mission.capture_frames} frames, finish {s.mission.finish_action}",
            "still_phase": ("until-capture in both (lockstep: UntilCapture, the bridge's rule: the motion starts at the "
                            "first frame after the mission enters capturing, the noise restarts from the seed)"
                            if ls["still"] == "until-capture" else
                            f"fixed {ls['still_s']:g} s in both, but from the child's start in real time and from time 0 in "
                            "lockstep: NOT aligned (the real-time connection and take-off take wall time)"),
            "noise_seed": ("World(seed=sim.seed) in both, restarted from the seed at the motion's start"
                           if ls["still"] == "until-capture" else
                           "World(seed=sim.seed) in both, drawn from the world's start (not restarted with a fixed still phase: "
                           "the real-time frames before the motion are not the lockstep ones, so the noise of frame k differs)"),
            "vehicle": "the emulator's default VehicleConfig in both (physics step 4 ms, no wind)",
            "camera": "fixed pitch camera.gimbal_pitch_rad in both (no gimbal)",
        },
        "by_construction": {
            "clock": "lockstep: simulated time from 0; real time: Unix time (the bridge's and the daemon's)",
            "planner": "lockstep: inline, time stands still while it plans (every frame planned, no lag); real time: a "
                       "worker process, frames that arrive while it computes are dropped (newest only) and its command "
                       "lands one compute later",
            "vehicle_link": "lockstep: the in-process vehicle's snapshot, read on demand on the lockstep clock; real time: "
                            "MAVSDK telemetry over UDP (position and attitude at 50 Hz) stamped on arrival and interpolated "
                            "to the frame stamps (its error against the true camera: camera_pose_error)",
            "online_refit": f"daemon.online_refit = {s.loop.online_refit}: lockstep inline at simulated intervals, real "
                            "time in the worker at wall-clock intervals (adoptions differ)",
        },
        "config_keys_the_simulation_child_does_not_read": unread,
    }


def summarise(seeds: list[dict], burn_cores: int) -> dict:
    ls = [x["lockstep"]["mean_joint_error_m"] for x in seeds]
    rt = [x["realtime"]["mean_joint_error_m"] for x in seeds]
    ok = all(v is not None for v in ls + rt)
    mean_ls = float(np.mean(ls)) if ok and ls else None
    mean_rt = float(np.mean(rt)) if ok and rt else None
    ratio = mean_rt / mean_ls if mean_ls else None
    target = TARGET_BURN if burn_cores >= 1 else TARGET_QUIET
    return {"seeds": [x["seed"] for x in seeds], "burn_cores": int(burn_cores),
            "lockstep_mean_m": mean_ls, "realtime_mean_m": mean_rt, "ratio": ratio,
            "target_ratio": target, "target": "quiet: within 25 %" if burn_cores < 1 else "one core busy: within 50 %",
            "within_target": None if ratio is None else bool(ratio <= target),
            "both_completed": all(x["lockstep"]["outcome"] == "completed" and x["realtime"]["outcome"] == "completed" for x in seeds),
            "per_seed_ratio": [x["ratio"] for x in seeds],
            "per_seed_within_target": [None if x["ratio"] is None else bool(x["ratio"] <= target) for x in seeds],
            "realtime_worse_frames": {str(x["seed"]): [w["frame"] for w in x["per_frame"]["realtime_worse"]] for x in seeds},
            "realtime_worse_causes": dict(sum((Counter(x["per_frame"]["realtime_worse_causes"]) for x in seeds), Counter())),
            "realtime_camera_error_p50_m": [x["realtime"]["camera_pose_error"]["position_m"]["p50"] for x in seeds],
            "lockstep_camera_error_p50_m": [x["lockstep"]["camera_pose_error"]["position_m"]["p50"] for x in seeds]}


def run(motion=None, frames=None, seeds=(0, 1, 2), config_path=None, burn_cores: int = 0, calibration_s=None) -> dict:
    """The tool's core: every seed compared, and the summary."""
    t0 = time.perf_counter()
    results = [compare_seed(config_path, motion, frames, seed, calibration_s, burn_cores) for seed in seeds]
    first = results[0]
    setup = first["setup"]
    for x in results:
        x.pop("setup")
    return {"motion": first["motion"], "frames": first["frames"], "config": config_path, "calibration_s": first["calibration_s"],
            "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()), "wall_s": time.perf_counter() - t0,
            "metric": "service.daemon.runner.mean_joint_error: mean per-joint error at the window's middle frame, m",
            "summary": summarise(results, burn_cores), "per_seed": results, "setup": setup}


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--seeds {text}: comma-separated integers expected") from None
    if not seeds or any(s < 0 for s in seeds):
        raise SystemExit(f"--seeds {text}: at least one seed, each >= 0")
    return seeds


def main() -> None:
    from service.threads import limit_numeric_threads

    limit_numeric_threads(1)
    import config

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--motion", default=None, help="procedural motion or .amc/.bvh file (default the demo's sim.motion)")
    parser.add_argument("--frames", type=int, default=None, help="frames to capture (default the demo's mission.capture_frames)")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (sim.seed), default 0,1,2")
    parser.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults (as `activemocap demo --config`)")
    parser.add_argument("--calibration-s", type=float, default=None, help="calibration orbit, seconds (default mission.calibration_duration_s)")
    parser.add_argument("--burn-cores", type=int, default=0, metavar="K",
                        help="K busy-loop processes beside the real-time flight (default 0: a quiet machine)")
    parser.add_argument("--json", metavar="FILE", help="also write the JSON to FILE (atomically)")
    args = parser.parse_args()
    if args.frames is not None and args.frames < 1:
        parser.error(f"--frames {args.frames}: must be >= 1")
    if args.burn_cores < 0:
        parser.error(f"--burn-cores {args.burn_cores}: must be >= 0")
    try:
        cfg = config.load(args.config)
    except (OSError, ValueError) as exc:
        parser.error(f"--config {args.config}: {exc}")
    motion = args.motion if args.motion is not None else cfg.get_key("sim.motion")
    frames = args.frames if args.frames is not None else int(cfg.get_key("mission.capture_frames"))
    import logging

    logging.basicConfig(level=logging.WARNING)
    report = run(motion=motion, frames=frames, seeds=_seeds(args.seeds), config_path=args.config,
                 burn_cores=args.burn_cores, calibration_s=args.calibration_s)
    text = json.dumps(report, indent=2)
    if args.json:
        from flightmodel.params import atomic_write_text

        atomic_write_text(args.json, text + "\n")
    print(text)


if __name__ == "__main__":
    main()
