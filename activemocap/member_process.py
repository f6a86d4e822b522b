"""One daemon of a several-drone loopback in its own process: ``python -m activemocap.member_process CONFIG RESULT_JSON``.

Each drone's daemon flies in its own process, as ``activemocap run --config droneK.toml`` does beside
each vehicle: its own MAVSDK link, its own Zenoh session, its own CPU. When the flight ends it
writes what the parent scores (the outcome, the setpoint stream's figures, per decision the
fused pose the error protocol reads and the planner's time, and the frame-to-setpoint latencies) to RESULT_JSON; the parent matches those against the
bridge's ground truth of that drone (:func:`member_error`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace


def _estimates(decisions) -> list[list]:
    """Per decision: [[t_middle, joints], [t_current, joints]], the middle frame as the error protocol reads it
    (the current one where the middle frame is a forecast)."""
    out = []
    for d in decisions:
        f = d.fused
        middle = f.middle_index if f.middle_index <= f.current_index else f.current_index
        out.append([[float(f.times_s[middle]), f.poses_m[middle].tolist()],
                    [float(f.times_s[f.current_index]), f.poses_m[f.current_index].tolist()]])
    return out


def member_error(result: dict, truth: dict, frame: str = "middle") -> tuple[float | None, int]:
    """The mean per-joint error of a member's fused poses (its RESULT_JSON) against its ground truth, m, and the frames counted."""
    import numpy as np

    from service.daemon.runner import mean_joint_error

    decisions = [SimpleNamespace(fused=SimpleNamespace(times_s=[m[0], c[0]], poses_m=np.array([m[1], c[1]]),
                                                       middle_index=0, current_index=1))
                 for m, c in result.get("estimates", [])]
    return mean_joint_error(decisions, truth, frame=frame)


def _child(config_path: str, result_path: str) -> int:
    import asyncio

    import config
    from service.daemon.runner import envelope_violations, run_async
    from service.daemon.settings import DaemonSettings
    from service.threads import limit_numeric_threads

    from core import logs

    logs.configure(sys.stderr)  # into the member's log file, as `activemocap run` logs (core/logs.py)
    limit_numeric_threads(1)
    cfg = config.load(config_path)
    settings = DaemonSettings.from_config(cfg)
    holder = {}
    result = asyncio.run(run_async(cfg, settings, keep_decisions=True, on_daemon=lambda d: holder.setdefault("d", d)))
    daemon = holder["d"]
    gaps = daemon.streamer.gaps_s()
    out = {
        "prefix": settings.zenoh.key_prefix,
        "outcome": result.outcome,
        "stop_reason": result.stop_reason,
        "frames_captured": result.frames_captured,
        "setpoints_sent": len(daemon.streamer.sent),
        "max_setpoint_gap_s": float(gaps.max()) if gaps.size else 0.0,
        "setpoints_outside_envelope": envelope_violations(daemon),
        "transitions": [{"time_s": t.time_s, "from": t.source.value, "to": t.target.value, "reason": t.reason}
                        for t in result.transitions],
        "counters": result.counters,
        "flight_log": str(daemon.flight_log_path) if daemon.flight_log_path else None,
        "estimates": _estimates(result.decisions),
        "decision_ms": [float(d.timings_ms["total"]) for d in result.decisions if d.planned],
        "decision_cpu_ms": [float(d.timings_ms["cpu"]) for d in result.decisions if d.planned],
        "frame_to_setpoint_ms": [float(v) * 1e3 for v in daemon.frame_to_setpoint_latencies_s()],
    }
    Path(result_path).write_text(json.dumps(out))
    return 0 if result.outcome == "completed" else 1


@dataclass
class MemberProcess:
    """The parent's handle of one member's daemon process; its log goes to ``log_path``."""

    config_path: Path
    result_path: Path
    log_path: Path
    proc: subprocess.Popen | None = None

    def start(self) -> "MemberProcess":
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "activemocap.member_process", str(self.config_path),
                                          str(self.result_path)], stdout=log, stderr=subprocess.STDOUT, env=env)
        return self

    def wait(self, timeout_s: float) -> int | None:
        """The exit status, or None when it is still running after ``timeout_s``."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def interrupt(self) -> None:
        """SIGINT, as a Ctrl-C gives it: the daemon stops offboard and lands or holds (it may have had it already)."""
        import signal

        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)

    def terminate(self) -> None:
        """SIGTERM, if it still runs: the daemon stops offboard and lands or holds, as on a user's Ctrl-C."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()

    def stop(self, wait_s: float = 30.0) -> None:
        """SIGTERM (the daemon stops offboard and lands or holds, as on a user's Ctrl-C), then SIGKILL after ``wait_s``."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        if self.wait(wait_s) is None:
            self.proc.kill()
            self.proc.wait()

    def result(self) -> dict | None:
        try:
            return json.loads(self.result_path.read_text())
        except (OSError, ValueError):
            return None

    def log_tail(self, chars: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], sys.argv[2]))
