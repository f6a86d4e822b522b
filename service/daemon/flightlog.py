"""The flight log: one CSV row per telemetry sample with the command in force, and the step buffer of the online refit.

The log's command changes only at the control steps (flightmodel's format): a row carries the first
setpoint sent for the newest command, held until the next command, so ``activemocap flightmodel fit``
reads the daemon's own flights. The step buffer keeps the latest control steps (state + setpoint) for
:class:`~service.daemon.refit.OnlineRefit`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

log = logging.getLogger("activemocap.daemon")


class FlightLog:
    """``path``: the CSV to write (None: a new ``flight_<UTC stamp>.csv`` in ``loop.flight_log_dir``).

    ``warn(kind, message, *args)``: where a failed row is reported (the daemon's once-per-kind warning).
    """

    def __init__(self, loop, path: str | Path | None = None, warn=None):
        self.loop = loop
        self.path = None if path is None else Path(path)
        self.writer = None
        self.steps = None
        """The refit's :class:`~flightmodel.online.StepBuffer`, from :meth:`open` on."""
        self._warn = warn or (lambda kind, message, *args: log.warning(message, *args))
        self._command_id = -1
        self._command = None

    def open(self) -> Path:
        """Start the step buffer and the CSV; returns the path chosen (also when it cannot be written: logged)."""
        from flightmodel.logs import FlightLogWriter
        from flightmodel.online import StepBuffer

        self.steps = StepBuffer(capacity=self.loop.refit_window_steps + 5, dt_s=1.0 / self.loop.frame_rate_hz)
        path = self.path
        if path is None:
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = Path(self.loop.flight_log_dir) / f"flight_{stamp}.csv"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = FlightLogWriter(path)
            self.path = path
            log.info("flight log: %s", path)
        except (OSError, FileExistsError) as exc:
            log.warning("cannot write the flight log %s: %s", path, exc)
        return path

    def write_row(self, st, sent, phase: str, offboard_confirmed: bool) -> None:
        """One telemetry row. ``sent``: the newest setpoint sent while streaming (None when not streaming);
        ``phase``: the mission state's name, written as ``offboard_start`` until PX4 shows OFFBOARD."""
        if self.writer is None:
            return
        if sent is not None and sent.command_id != self._command_id:
            self._command_id = sent.command_id
            self._command = (sent.setpoint.velocity_ned_m_s, sent.setpoint.yaw_rad)
        if sent is not None and not offboard_confirmed:
            phase = "offboard_start"
        try:
            if sent is None or self._command is None:
                self.writer.append(st.time_s, st.position_m, st.velocity_m_s, st.yaw_rad, None, None, phase)
            else:
                v, yaw = self._command
                self.writer.append(st.time_s, st.position_m, st.velocity_m_s, st.yaw_rad, v, yaw, phase)
        except (ValueError, OSError) as exc:
            self._warn("flight_log.failed", "flight log row failed: %s", exc)

    def record_step(self, st, setpoint) -> None:
        """A control step for the refit: the vehicle state and the setpoint about to be flown from it."""
        if st is None or self.steps is None or setpoint is None:
            return
        try:
            self.steps.append(st.time_s, st.position_m, st.velocity_m_s, st.yaw_rad, setpoint.velocity_ned_m_s,
                              setpoint.yaw_rad)
        except ValueError:
            pass

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
