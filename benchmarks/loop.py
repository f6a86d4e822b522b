"""Frame-to-setpoint latency through the daemon's loop, and its resident memory; prints JSON.

A real-time flight over the SITL loopback (emulator + bridge in a child process, real MAVSDK,
real Zenoh, the planner in its worker process). Latency per commanded frame: from the
observation's arrival at the daemon (Zenoh sample handed to the loop; no detector) to the first
20 Hz setpoint sent for the command that frame produced: the camera pose lookup, the hand-over
to the worker process, fusion + forecast + candidates + scoring + policy (also reported alone as
``pipeline_ms_in_worker``), and the send of the new setpoint (at once, not at the next tick). Memory: resident set of the daemon process plus
its planner worker (the loopback child is the simulator, not the daemon, and is excluded).

    python benchmarks/loop.py [--frames N] [--calibration orbit|skip]

Targets: p99 latency under 50 ms; memory under 600 MB.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import logging
import os
import socket
import tempfile
import time
from pathlib import Path


def _rss_bytes(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def _free_port(kind) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--calibration", default="skip", choices=("orbit", "skip"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import numpy as np

    import config
    from service.daemon.loopback import SimProcess, SimSpec
    from service.daemon.runner import run_async
    from service.daemon.settings import DaemonSettings

    load_at_start = os.getloadavg()[0]
    mav, zen = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    logs = tempfile.mkdtemp(prefix="activemocap-bench-")
    cfg = config.load(overrides={
        "vehicle.connection_url": f"udpin://127.0.0.1:{mav}", "zenoh.connect": [f"tcp/127.0.0.1:{zen}"],
        "daemon.flight_log_dir": logs, "mission.capture_frames": args.frames, "mission.calibration": args.calibration,
        "mission.calibration_duration_s": 5.0,
    })
    settings = DaemonSettings.from_config(cfg)
    holder, peak = {}, {"rss": 0}
    gc_pauses_ms, gc_start = [], [0.0]

    def on_gc(phase, info):  # garbage-collector pauses of the daemon's process (the event loop's thread)
        if phase == "start":
            gc_start[0] = time.perf_counter()
        else:
            gc_pauses_ms.append((info["generation"], 1e3 * (time.perf_counter() - gc_start[0]), time.time()))

    gc.callbacks.append(on_gc)

    async def flight():
        async def sample_memory():
            while True:
                pids = [os.getpid()] + [c for c in _children(os.getpid())
                                        if "service.daemon.loopback" not in Path(f"/proc/{c}/cmdline").read_text(errors="ignore")]
                peak["rss"] = max(peak["rss"], sum(_rss_bytes(p) for p in pids))
                await asyncio.sleep(0.5)

        sampler = asyncio.create_task(sample_memory())
        try:
            return await run_async(cfg, settings, install_signals=False, keep_decisions=True,
                                   on_daemon=lambda d: holder.setdefault("d", d))
        finally:
            sampler.cancel()

    with SimProcess(SimSpec(mavlink_port=mav, zenoh_port=zen, still_s=30.0)):
        result = asyncio.run(flight())
    daemon = holder["d"]
    lat = daemon.frame_to_setpoint_latencies_s() * 1e3
    gaps = daemon.streamer.gaps_s() * 1e3
    pipeline = np.array([d.timings_ms["total"] for d in result.decisions])
    stages = {stage: np.array([d.timings_ms[stage] for d in result.decisions])
              for stage in ("fuse", "forecast", "score", "choose")} if result.decisions else {}
    received = list(daemon.frame_received_s.values())
    capture_gc = [(g, ms) for g, ms, at in gc_pauses_ms if received and received[0] <= at <= received[-1] + 1.0]
    breakdown = {name: {"p50": float(np.percentile(v * 1e3, 50)), "p99": float(np.percentile(v * 1e3, 99)),
                        "max": float(v.max() * 1e3)} for name, v in daemon.latency_breakdown_s().items() if v.size}
    print(json.dumps({
        "frames_captured": result.frames_captured,
        "outcome": result.outcome,
        "latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                       "p99": float(np.percentile(lat, 99)) if lat.size else None,
                       "max": float(lat.max()) if lat.size else None, "samples": int(lat.size)},
        "latency_breakdown_ms": breakdown,
        "pipeline_ms_in_worker": {"p50": float(np.percentile(pipeline, 50)) if pipeline.size else None,
                                  "p99": float(np.percentile(pipeline, 99)) if pipeline.size else None,
                                  "stages_p50_p99": {stage: [float(np.percentile(v, 50)), float(np.percentile(v, 99))]
                                                     for stage, v in stages.items()}},
        "setpoint_gap_ms": {"p50": float(np.percentile(gaps, 50)) if gaps.size else None,
                            "max": float(gaps.max()) if gaps.size else None},
        "daemon_gc_pauses_during_capture": {"count_by_generation": [sum(1 for g, _ in capture_gc if g == k) for k in range(3)],
                                            "max_ms": max((ms for _, ms in capture_gc), default=0.0)},
        "resident_memory_mb": {"daemon_plus_worker_peak": peak["rss"] / 2**20},
        "observations_skipped_by_planner": result.counters.get("observation.skipped_by_planner", 0),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "load_average_at_start_1min": load_at_start,
        "targets": {"latency_p99_ms": 50.0, "memory_mb": 600.0},
    }, indent=2))


if __name__ == "__main__":
    main()
