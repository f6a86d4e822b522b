"""The setpoint streamer: velocity + yaw to the vehicle at a fixed rate, whatever the planner does.

MAVSDK resends the last offboard setpoint by itself, so a planner that stalls would leave
the drone flying its last velocity. The streamer therefore owns the stream: every tick it
takes the newest :class:`Command` (from the planner, or the mission's guidance during
take-off, the flight to the start viewpoint and the calibration orbit), replaces it by a
hover (zero velocity, keep yaw) when it is older than ``hover_after_s``, turns the yaw
towards the subject, runs it through the safety envelope and sends it. Each send is recorded
(time, setpoint, limits applied) so tests can check the gaps and the envelope.

:func:`compose_setpoint` is the pure rule; :class:`SetpointStreamer` is the task around it.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from service.daemon.clock import Clock
from service.daemon.envelope import SafetyEnvelope, Setpoint
from service.daemon.telemetry import VehicleState

log = logging.getLogger("activemocap.setpoints")


@dataclass(frozen=True)
class Command:
    """A requested velocity ``velocity_ned_m_s`` (3,) NED m/s and yaw (None: face the subject), issued at ``time_s``."""

    velocity_ned_m_s: np.ndarray
    yaw_rad: float | None
    time_s: float
    source: str = "planner"


@dataclass(frozen=True)
class SentSetpoint:
    """One setpoint as it left: when (daemon clock, s), what, from where, and the vehicle position then (3,)."""

    time_s: float
    setpoint: Setpoint
    source: str
    position_m: np.ndarray
    subject_m: np.ndarray | None
    segment: int = 0
    """Streaming segment: increments each time the stream is (re-)enabled, so gaps are measured within one."""
    command_id: int = 0
    """Which :class:`Command` this setpoint came from (increments with every new command)."""
    home_m: np.ndarray | None = None
    """The home the envelope was applied around (3,) NED m (it moves when the vehicle disarms elsewhere)."""


def facing_yaw(position_m, subject_m) -> float | None:
    """Yaw (rad) that points the nose from ``position_m`` (3,) at ``subject_m`` (3,), or None if too close or unknown."""
    if subject_m is None:
        return None
    d = np.asarray(subject_m, dtype=float) - np.asarray(position_m, dtype=float)
    if not np.all(np.isfinite(d)) or math.hypot(d[0], d[1]) < 0.3:
        return None
    return math.atan2(d[1], d[0])


def compose_setpoint(
    command: Command | None, state: VehicleState, subject_m: np.ndarray | None, now_s: float,
    hover_after_s: float, envelope: SafetyEnvelope, others_m=None, others_times_s=None,
) -> tuple[Setpoint, str]:
    """The setpoint to send now and its source ("hover:stale", "planner", ...). Pure.

    ``others_m``, ``others_times_s``: the other team members over the envelope's horizon
    (:meth:`~service.daemon.envelope.SafetyEnvelope.apply`); None: a single drone."""
    if command is None or not now_s - command.time_s <= hover_after_s:
        velocity, source = np.zeros(3), "hover:stale" if command is not None else "hover:none"
        yaw = None
    else:
        velocity, source, yaw = command.velocity_ned_m_s, command.source, command.yaw_rad
    if yaw is None:
        yaw = facing_yaw(state.position_m, subject_m)
    if yaw is None:
        yaw = state.yaw_rad
    if others_m is None:
        sp = envelope.apply(state.position_m, state.home_m, subject_m, velocity, yaw, current_yaw_rad=state.yaw_rad,
                            velocity_m_s=state.velocity_m_s)
    else:
        sp = envelope.apply(state.position_m, state.home_m, subject_m, velocity, yaw, current_yaw_rad=state.yaw_rad,
                            others_m=others_m, others_times_s=others_times_s)
    return sp, source


class SetpointStreamer:
    """Streams :func:`compose_setpoint` to ``vehicle.send_setpoint`` at ``rate_hz`` while enabled.

    ``subject`` is a zero-argument callable returning the pelvis estimate (3,) NED m or None; ``others``
    (a team) one of ``now_s`` returning the other members over the envelope's horizon, ``(positions (K, S, 3)
    NED m, offsets (S,) s)`` or ``(None, None)``, so that every setpoint keeps the team's separation.
    """

    def __init__(self, vehicle, clock: Clock, envelope: SafetyEnvelope, rate_hz: float, hover_after_s: float,
                 subject, record: int = 20000, others=None):
        self.vehicle = vehicle
        self.clock = clock
        self.envelope = envelope
        self.period_s = 1.0 / float(rate_hz)
        self.hover_after_s = float(hover_after_s)
        self._subject = subject
        self._others = others
        self._command: Command | None = None
        self._enabled = False
        self.segment = 0
        self.command_id = 0
        self.sent: deque[SentSetpoint] = deque(maxlen=record)
        self.send_errors = 0
        self._last_error = ""

    @property
    def enabled(self) -> bool:
        """Whether setpoints are streamed (only in the mission's offboard states)."""
        return self._enabled

    @enabled.setter
    def enabled(self, value: bool) -> None:
        """Disabling also stops the vehicle link's own re-sending (``VehicleLink.stop_setpoints``)."""
        if value and not self._enabled:
            self.segment += 1
        if not value and self._enabled:
            self.vehicle.stop_setpoints()
        self._enabled = bool(value)

    def command(self, command: Command) -> None:
        self._command = command
        self.command_id += 1

    def hover_now(self) -> None:
        """Drop the current command so the next tick hovers."""
        self._command = None
        self.command_id += 1

    @property
    def latest_command(self) -> Command | None:
        return self._command

    def next_setpoint(self) -> tuple[Setpoint, str] | None:
        state = self.vehicle.state()
        if state is None:
            return None
        now = self.clock.now_s()
        if self._others is None:
            return compose_setpoint(self._command, state, self._subject(), now, self.hover_after_s, self.envelope)
        others_m, others_times_s = self._others(now)
        return compose_setpoint(self._command, state, self._subject(), now, self.hover_after_s, self.envelope,
                                others_m, others_times_s)

    async def tick(self) -> None:
        """Compose and send one setpoint (when enabled and the vehicle state is known)."""
        if not self.enabled:
            return
        out = self.next_setpoint()
        if out is None:
            return
        sp, source = out
        state = self.vehicle.state()
        now = self.clock.now_s()
        try:
            await self.vehicle.send_setpoint(sp)
        except Exception as exc:
            self.send_errors += 1
            if str(exc) != self._last_error:
                log.warning("setpoint send failed: %s", exc)
                self._last_error = str(exc)
            return
        subject = self._subject()
        self.sent.append(SentSetpoint(now, sp, source, state.position_m, None if subject is None else np.array(subject),
                                     self.segment, self.command_id, np.array(state.home_m)))

    async def run(self) -> None:
        """Tick at the fixed rate forever (cancel to stop); deadlines are absolute so jitter does not accumulate."""
        next_s = self.clock.now_s()
        while True:
            await self.tick()
            next_s += self.period_s
            now = self.clock.now_s()
            if next_s < now - self.period_s:
                next_s = now  # fell far behind (a stall): resynchronise instead of bursting
            await self.clock.sleep_until(next_s)

    def gaps_s(self) -> np.ndarray:
        """Seconds between consecutive sends within each streaming segment."""
        sent = list(self.sent)
        return np.asarray([b.time_s - a.time_s for a, b in zip(sent, sent[1:]) if a.segment == b.segment], dtype=float)
