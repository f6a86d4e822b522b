"""The offboard hand-shake with PX4: when the daemon may say it is in control, and when PX4 left it.

PX4 acknowledges OFFBOARD at once, but its telemetry shows the new mode only with the next
heartbeat (1 Hz). Until then the daemon is not "streaming offboard" for the failsafes, and a mode
change it asked for itself (take-off, offboard start, hold, land) is not a pilot taking over. A
telemetry mode that changes to anything after the acknowledgement counts as the hand-shake's end
(OFFBOARD shown, or PX4 already elsewhere); one that still shows the old mode
:data:`OFFBOARD_CONFIRM_S` after it means PX4 left offboard before a heartbeat could say so.
"""

from __future__ import annotations

OFFBOARD_CONFIRM_S = 2.5
"""After PX4 acknowledged OFFBOARD its telemetry (1 Hz heartbeat) must show OFFBOARD, or some other
change of mode, within this, seconds; still showing the mode it had at the acknowledgement means
it left offboard again before a heartbeat could say so (a pilot, or PX4's own failsafe)."""


class OffboardHandshake:
    """``mode_change_requested``: the daemon asked PX4 for a mode change that the telemetry has not shown
    yet; ``confirmed``: PX4's telemetry showed offboard since the last :meth:`begin`."""

    def __init__(self) -> None:
        self.mode_change_requested = False
        self.confirmed = False
        self.ack_s: float | None = None
        self.mode_at_ack: str | None = None

    def requested(self) -> None:
        """The daemon asked PX4 for a mode change (take-off, hold, land, return)."""
        self.mode_change_requested = True

    def begin(self) -> None:
        """About to ask for OFFBOARD: not confirmed until the telemetry shows it."""
        self.confirmed = False
        self.mode_change_requested = True
        self.mode_at_ack = None

    def acknowledged(self, flight_mode: str | None, now_s: float) -> None:
        """PX4 acknowledged OFFBOARD at ``now_s``; ``flight_mode``: what its telemetry still shows then."""
        self.mode_at_ack = flight_mode
        self.ack_s = now_s

    def observe(self, flight_mode: str, streaming: bool) -> None:
        """One telemetry sample while the daemon ``streaming`` setpoints: OFFBOARD shown, or left the acknowledged mode."""
        if streaming and (flight_mode == "OFFBOARD" or (self.mode_at_ack is not None and flight_mode != self.mode_at_ack)):
            self.confirmed = True
            self.mode_change_requested = False
            self.mode_at_ack = None

    def never_shown(self, now_s: float, flight_mode: str | None, streaming: bool) -> bool:
        """Streaming, OFFBOARD acknowledged more than OFFBOARD_CONFIRM_S ago, and the telemetry never left the mode it had then."""
        return (streaming and not self.confirmed and self.mode_at_ack is not None and self.ack_s is not None
                and now_s - self.ack_s > OFFBOARD_CONFIRM_S and flight_mode is not None and flight_mode == self.mode_at_ack)
