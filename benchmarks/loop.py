"""Frame-to-setpoint latency through the daemon's loop, and its resident memory; prints JSON.

A real-time flight over the SITL loopback (emulator + bridge in a child process, real MAVSDK,
real Zenoh, the planner in its worker process). Latency per commanded frame: from the
observation's arrival at the daemon (Zenoh sample handed to the loop; no detector) to the first
20 Hz setpoint sent for the command that frame produced: the camera pose lookup, the hand-over
to the worker process, fusion + forecast + candidates + scoring + policy (also reported alone as
``pipeline_ms_in_worker``), and the send of the new setpoint (at once, not at the next tick). Memory: resident set of the daemon process plus
its planner worker (the loopback child is the simulator, not the daemon, and is excluded).
``pipeline_ms_in_worker.cpu_p50_p99`` is the worker thread's CPU time for the same work: what
the pipeline costs without the waits a loaded machine adds.

    python benchmarks/loop.py [--frames N] [--rate-hz R] [--calibration orbit|skip] [--no-recording-flight]

``--rate-hz`` sets the camera rate of the bridge and ``daemon.frame_rate_hz`` (default 5); the
fusion window is the config's 1.2 s + 0.6 s at every rate (54 frames at 30 Hz, docs/fusion.md);
above 5 Hz the daemon fuses every frame and plans once per 0.2 s control step; the latency is
over the frames that produced a command.

Two flights in one run: without and with ``daemon.record_mcap`` (the daemon records its own flight
to MCAP, docs/viewer.md). For the second, ``recording`` reports what the recorder costs the daemon's
process per captured frame: the event loop's CPU time in the recorder's ``write`` (enqueueing) and
the sender thread's CPU time (``time.thread_time``; the most GIL time it can take from the loop)
turning that frame's messages
(observation, fused pose, plan, window, and the vehicle, health and mission messages of the frame
period) into samples for the recording process, and their sum (``total_cpu_ms_per_frame``, the
figure held to 2 ms at the p99). Wall times are given too: on a loaded machine they measure the
scheduler more than the recorder (a thread that waits for a core). Then the recording process's own CPU
per frame (it decodes, derives the Foxglove channels, compresses: a share of a core, not of the
daemon's GIL); and the file's size per minute.

Targets: p99 latency under 50 ms; memory under 600 MB; recording under 2 ms p99 per frame.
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


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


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


class RecorderTimer:
    """Times the recorder's calls per captured frame: on the event loop (enqueue) and on the sender thread."""

    def __init__(self) -> None:
        import threading

        from service.recording.process import ProcessRecorder

        self.enqueue_s: list[tuple[float, float]] = []
        self.enqueue_wall_s: list[tuple[float, float]] = []
        self.write_s: list[tuple[float, float]] = []
        self.write_wall_s: list[tuple[float, float]] = []
        self._lock = threading.Lock()
        timer = self
        real_enqueue, real_send = ProcessRecorder.write, ProcessRecorder._send_one

        def enqueue(self, key, msg):
            t0, c0 = time.perf_counter(), time.thread_time()
            real_enqueue(self, key, msg)
            c1, t1 = time.thread_time(), time.perf_counter()
            timer.enqueue_s.append((float(msg.timestamp_s), c1 - c0))
            timer.enqueue_wall_s.append((float(msg.timestamp_s), t1 - t0))

        def write(self, key, msg):
            t0, c0 = time.perf_counter(), time.thread_time()
            real_send(self, key, msg)
            c1, t1 = time.thread_time(), time.perf_counter()
            with timer._lock:
                timer.write_s.append((float(msg.timestamp_s), c1 - c0))
                timer.write_wall_s.append((float(msg.timestamp_s), t1 - t0))

        ProcessRecorder.write, ProcessRecorder._send_one = enqueue, write

    def per_frame_ms(self, frame_times_s) -> dict:
        """p50/p99/max of the loop's and the writer's milliseconds per frame period (each message to the last frame at or before it)."""
        import numpy as np

        edges = np.sort(np.asarray(frame_times_s, dtype=float))
        if edges.size == 0:
            return {}

        def per_frame(samples):
            out = np.zeros(edges.size)
            for t, dt in samples:
                i = np.searchsorted(edges, t, side="right") - 1
                if 0 <= i < edges.size:
                    out[i] += dt
            return out * 1e3

        with self._lock:
            loop, writer = per_frame(self.enqueue_s), per_frame(self.write_s)
            loop_wall, writer_wall = per_frame(self.enqueue_wall_s), per_frame(self.write_wall_s)
        stats = lambda v: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}  # noqa: E731
        return {"event_loop_cpu_ms_per_frame": stats(loop), "sender_thread_cpu_ms_per_frame": stats(writer),
                "total_cpu_ms_per_frame": stats(loop + writer),
                "event_loop_wall_ms_per_frame": stats(loop_wall), "sender_thread_wall_ms_per_frame": stats(writer_wall),
                "frames": int(edges.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--rate-hz", type=float, default=5.0, help="camera rate of the bridge and the daemon, Hz (default 5)")
    parser.add_argument("--calibration", default="skip", choices=("orbit", "skip"))
    parser.add_argument("--no-recording-flight", action="store_true", help="fly once, without daemon.record_mcap")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    flights = {"without_recording": flight_report(args, record=False)}
    if not args.no_recording_flight:
        flights["with_recording"] = flight_report(args, record=True)
        a, b = (flights[k]["latency_ms"]["p99"] for k in ("without_recording", "with_recording"))
        flights["latency_p99_difference_ms"] = None if a is None or b is None else b - a
    flights["targets"] = {"latency_p99_ms": 50.0, "memory_mb": 600.0, "recording_total_cpu_ms_per_frame_p99": 2.0}
    print(json.dumps(flights, indent=2))


def flight_report(args, record: bool) -> dict:
    """One real-time loopback flight; its latency, memory and (with ``record``) recording figures. Its flight log
    (and recording) go to a temporary folder, removed once the figures are read: nothing is left behind."""
    with tempfile.TemporaryDirectory(prefix="activemocap-bench-") as logs:
        return _flight_report(args, record, logs)


def _flight_report(args, record: bool, logs: str) -> dict:
    import numpy as np

    import config
    from activemocap.loopback import SimProcess, SimSpec
    from service.daemon.runner import run_async
    from service.daemon.settings import DaemonSettings

    load_at_start = os.getloadavg()[0]
    mav, zen = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    cfg = config.load(overrides={
        "vehicle.connection_url": f"udpin://127.0.0.1:{mav}", "zenoh.connect": [f"tcp/127.0.0.1:{zen}"],
        "daemon.flight_log_dir": logs, "mission.capture_frames": args.frames, "mission.calibration": args.calibration,
        "mission.calibration_duration_s": 5.0, "daemon.record_mcap": record,
        "daemon.frame_rate_hz": args.rate_hz,
    })
    timer = RecorderTimer() if record else None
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
                                        if "activemocap.loopback" not in Path(f"/proc/{c}/cmdline").read_text(errors="ignore")]
                peak["rss"] = max(peak["rss"], sum(_rss_bytes(p) for p in pids))
                rec = getattr(holder.get("d"), "recorder", None)
                if rec is not None and rec.pid is not None:
                    peak["recorder_cpu_s"] = max(peak.get("recorder_cpu_s", 0.0), _cpu_seconds(rec.pid))
                await asyncio.sleep(0.5)

        sampler = asyncio.create_task(sample_memory())
        try:
            return await run_async(cfg, settings, install_signals=False, keep_decisions=True,
                                   on_daemon=lambda d: holder.setdefault("d", d))
        finally:
            sampler.cancel()

    with SimProcess(SimSpec(mavlink_port=mav, zenoh_port=zen, still_s=30.0, rate_hz=args.rate_hz)):
        result = asyncio.run(flight())
    daemon = holder["d"]
    lat = daemon.frame_to_setpoint_latencies_s() * 1e3
    gaps = daemon.streamer.gaps_s() * 1e3
    pipeline = np.array([d.timings_ms["total"] for d in result.decisions])
    pipeline_cpu = np.array([d.timings_ms.get("cpu", np.nan) for d in result.decisions])
    stages = {stage: np.array([d.timings_ms[stage] for d in result.decisions])
              for stage in ("fuse", "forecast", "score", "choose")} if result.decisions else {}
    received = list(daemon.frame_received_s.values())
    capture_gc = [(g, ms) for g, ms, at in gc_pauses_ms if received and received[0] <= at <= received[-1] + 1.0]
    breakdown = {name: {"p50": float(np.percentile(v * 1e3, 50)), "p99": float(np.percentile(v * 1e3, 99)),
                        "max": float(v.max() * 1e3)} for name, v in daemon.latency_breakdown_s().items() if v.size}
    gc.callbacks.remove(on_gc)
    recording = None
    if record:
        path = Path(daemon.flight_log_path).with_suffix(".mcap")
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            stats = make_reader(f).get_summary().statistics
        minutes = (stats.message_end_time - stats.message_start_time) / 60e9
        recording = {**timer.per_frame_ms([d.timestamp_s for d in result.decisions]),
                     "file_bytes": path.stat().st_size, "messages": stats.message_count, "minutes": minutes,
                     "mb_per_minute": path.stat().st_size / 2**20 / minutes if minutes > 0 else None,
                     "failed_writes": daemon.recorder.failed if daemon.recorder is not None else None,
                     "recording_process_cpu_ms_per_frame_mean": 1e3 * peak.get("recorder_cpu_s", 0.0) / max(1, len(result.decisions)),
                     "recording_process_note": "the whole process's CPU (start-up imports included, sampled every 0.5 s) over the captured frames"}
    return {
        "rate_hz": args.rate_hz,
        "frames_captured": result.frames_captured,
        "outcome": result.outcome,
        "latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                       "p99": float(np.percentile(lat, 99)) if lat.size else None,
                       "max": float(lat.max()) if lat.size else None, "samples": int(lat.size)},
        "latency_breakdown_ms": breakdown,
        "pipeline_ms_in_worker": {"p50": float(np.percentile(pipeline, 50)) if pipeline.size else None,
                                  "p99": float(np.percentile(pipeline, 99)) if pipeline.size else None,
                                  "stages_p50_p99": {stage: [float(np.percentile(v, 50)), float(np.percentile(v, 99))]
                                                     for stage, v in stages.items()},
                                  "cpu_p50_p99": [float(np.nanpercentile(pipeline_cpu, 50)), float(np.nanpercentile(pipeline_cpu, 99))]
                                  if pipeline_cpu.size and not np.all(np.isnan(pipeline_cpu)) else None},
        "setpoint_gap_ms": {"p50": float(np.percentile(gaps, 50)) if gaps.size else None,
                            "max": float(gaps.max()) if gaps.size else None},
        "daemon_gc_pauses_during_capture": {"count_by_generation": [sum(1 for g, _ in capture_gc if g == k) for k in range(3)],
                                            "max_ms": max((ms for _, ms in capture_gc), default=0.0)},
        "resident_memory_mb": {"daemon_plus_worker_peak": peak["rss"] / 2**20},
        "observations_skipped_by_planner": result.counters.get("observation.skipped_by_planner", 0),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "load_average_at_start_1min": load_at_start,
        "recording": recording,
    }


if __name__ == "__main__":
    main()
