"""Per-daemon decision time and frame-to-setpoint latency with 1, 2, 3 and 5 team members; prints JSON.

Real-time flights over the several-drone loopback (activemocap/team_demo.py): N emulators and the
bridge in one child process behind one Zenoh router, N daemons each in its own process with the
config ``activemocap sim --write-configs`` writes (``[team]`` members and id, its own prefix). Per
daemon: the planner's decision time (``timings_ms["total"]`` of every decision: fusion, forecast,
candidates, scoring, policy, in its worker process) and the frame-to-setpoint latency (observation
arrival to the first setpoint of the command it produced), p50 and p99.

Every daemon runs its team's ``team.mode`` (the default, ``coordinated``: the other members'
observations fused, their plans folded into the decision). ``decision_cpu_ms``: the same decisions'
CPU time on the worker's thread (the compute is single-threaded), which is what a decision costs on
a core of its own, the issue's measure; the wall time adds the wait for a core on a shared machine.
``cpu_count`` says how many cores the N daemons and the simulator shared (the issue's target is one
core per daemon; on a smaller machine the p99 measures the scheduler as well).

    python benchmarks/team.py [--members 1,2,3,5] [--frames N] [--calibration-s S]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def run_members(n: int, frames: int, calibration_s: float, work: Path) -> dict:
    import config
    from activemocap.demo import _free_port
    from activemocap.loopback import SimProcess
    from activemocap.team_demo import fly_team, team_spec
    from service.daemon.settings import DaemonSettings

    base = {"daemon": {"online_refit": False}, "vehicle": {"connect_timeout_s": 30.0},
            "mission": {"calibration_duration_s": calibration_s, "capture_frames": frames}}
    cfg = config.load(overrides={"mission.calibration_duration_s": calibration_s})
    settings = DaemonSettings.from_config(cfg)
    ports = []
    while len(ports) < n:
        port = _free_port(2)
        if port not in ports:
            ports.append(port)
    members, spec = team_spec(n, cfg, settings, mavlink_ports=ports, zenoh_port=_free_port(1), still_s=30.0)
    with SimProcess(spec) as sim:  # a stop (SIGINT, SIGTERM) kills the daemons after 1 s: a benchmark need not land
        drones = fly_team(sim, members, work / f"n{n}", mavlink_urls=sim.mavlink_urls, base_tables=base,
                          subject_position_m=cfg.get_key("sim.subject_position_m"), timeout_s=600.0, stop_wait_s=1.0)
    return {"members": n, "daemons": [{
        "drone": d["drone"], "outcome": d.get("outcome"), "frames_captured": d.get("frames_captured"),
        "mean_joint_error_m": d.get("mean_joint_error_m"),
        "decision_ms": _stats(d.get("decision_ms", [])), "decision_cpu_ms": _stats(d.get("decision_cpu_ms", [])),
        "frame_to_setpoint_ms": _stats(d.get("frame_to_setpoint_ms", [])),
    } for d in drones]}


def main() -> int:
    """The JSON on stdout; a SIGINT or SIGTERM stops it within seconds, every member daemon and the simulation
    ended, one line on stderr, exit status 130 or 143."""
    from activemocap.experiments.sweep import SweepStopped, stop_on_signals

    with stop_on_signals():
        try:
            return _main()
        except SweepStopped as stop:
            print(f"benchmarks/team.py: stopped by {stop.by}; no figures", file=sys.stderr, flush=True)
            return stop.exit_status


def _main() -> int:
    import config

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", default="1,2,3,5", help="team sizes to fly, comma-separated (default 1,2,3,5)")
    parser.add_argument("--frames", type=int, default=30, help="frames each daemon captures (default 30)")
    parser.add_argument("--calibration-s", type=float, default=5.0, help="calibration orbit, seconds (default 5)")
    args = parser.parse_args()
    sizes = [int(x) for x in args.members.split(",") if x.strip()]
    work = Path(tempfile.mkdtemp(prefix="activemocap-bench-team-"))
    runs = [run_members(n, args.frames, args.calibration_s, work) for n in sizes]
    for run in runs:
        d = [x["decision_ms"]["p99"] for x in run["daemons"] if x["decision_ms"]["p99"] is not None]
        cpu = [x["decision_cpu_ms"]["p99"] for x in run["daemons"] if x["decision_cpu_ms"]["p99"] is not None]
        lat = [x["frame_to_setpoint_ms"]["p99"] for x in run["daemons"] if x["frame_to_setpoint_ms"]["p99"] is not None]
        run["worst_daemon"] = {"decision_ms_p99": max(d) if d else None, "decision_cpu_ms_p99": max(cpu) if cpu else None,
                               "frame_to_setpoint_ms_p99": max(lat) if lat else None}
    print(json.dumps({"cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()), "frames": args.frames,
                      "team_mode": config.load().get_key("team.mode"),
                      "targets": {"decision_ms_at_3_members": 20.0}, "runs": runs, "work_dir": str(work)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
