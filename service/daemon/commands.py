"""The awaited vehicle steps that the mission sequence, the failsafe responses and a stop share.

Each step is one thing a pilot would do (wait for a condition, start offboard, guide along a
velocity field, hand the vehicle to PX4, wait for touchdown), on the daemon's
:class:`~service.daemon.clock.Clock`, so lockstep and real time run the same code.
"""

from __future__ import annotations

import logging

import numpy as np

from service.daemon.clock import Clock, sleep
from service.daemon.envelope import Setpoint
from service.daemon.mission import Mission, State
from service.daemon.offboard import OffboardHandshake
from service.daemon.setpoints import Command, SetpointStreamer

log = logging.getLogger("activemocap.daemon")

OFFBOARD_PRESTREAM_S = 1.3
"""Hover setpoints stream this long before asking for OFFBOARD, seconds. PX4 needs only one younger
than COM_OF_LOSS_T; the stream lets the telemetry and the envelope settle on the hover first."""
POLL_S = 0.05
"""How often a wait looks at the vehicle's state again, seconds."""


class VehicleCommands:
    """The steps on one vehicle link, its setpoint streamer and its offboard hand-shake."""

    def __init__(self, vehicle, clock: Clock, streamer: SetpointStreamer, offboard: OffboardHandshake, mission: Mission):
        self.vehicle = vehicle
        self.clock = clock
        self.streamer = streamer
        self.offboard = offboard
        self.mission = mission

    async def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        """Until ``predicate(vehicle_state)`` holds; TimeoutError naming ``what`` after ``timeout_s``."""
        deadline = self.clock.now_s() + timeout_s
        while True:
            st = self.vehicle.state()
            if st is not None and predicate(st):
                return
            if self.clock.now_s() > deadline:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            await sleep(self.clock, POLL_S)

    async def start_offboard(self) -> None:
        """Pre-stream hover, then ask PX4 for OFFBOARD (VehicleError when it refuses)."""
        st = self.vehicle.state()
        yaw = st.yaw_rad if st is not None else 0.0
        self.offboard.begin()
        hover = Command(np.zeros(3), None, self.clock.now_s(), "hover")
        self.streamer.command(hover)
        self.streamer.enabled = True
        t_end = self.clock.now_s() + OFFBOARD_PRESTREAM_S
        while self.clock.now_s() < t_end:
            # Keep our hover fresh, but never overwrite a newer command: after a link loss the
            # capture resumes during this pre-stream, and its planner must steer from the first frame.
            if self.streamer.latest_command is hover:
                hover = Command(np.zeros(3), None, self.clock.now_s(), "hover")
                self.streamer.command(hover)
            await sleep(self.clock, 0.1)
        await self.vehicle.start_offboard(Setpoint.hover(yaw))
        # PX4 acknowledged OFFBOARD; the telemetry's flight mode follows with the next heartbeat (1 Hz).
        # Remember the mode it still shows, so that a change to anything but OFFBOARD counts as PX4
        # leaving offboard even when it happens before the telemetry ever showed OFFBOARD.
        st = self.vehicle.state()
        self.offboard.acknowledged(st.flight_mode if st is not None else None, self.clock.now_s())

    async def guide(self, state: State, velocity_fn, done_fn, timeout_s: float, rate_hz: float = 10.0) -> bool:
        """Command ``velocity_fn(vehicle_state)`` at ``rate_hz`` while in ``state`` until ``done_fn``; time in HOVER not counted."""
        spent, dt = 0.0, 1.0 / rate_hz
        while spent < timeout_s:
            if self.mission.state is state:
                st = self.vehicle.state()
                if st is not None:
                    if done_fn(st):
                        return True
                    self.streamer.command(Command(velocity_fn(st), None, self.clock.now_s(), state.value))
                spent += dt
            await sleep(self.clock, dt)
        return False

    def landing_blocked(self) -> bool:
        """Whether the column below the vehicle, down to home's ground, comes within ``safety.obstacle_margin_m`` of an
        obstacle of the envelope's scene: PX4's Land comes straight down, outside the envelope, onto whatever is there."""
        envelope = self.streamer.envelope
        st = self.vehicle.state()
        if envelope.scene is None or st is None or not st.in_air:
            return False
        position = np.asarray(st.position_m, dtype=float)
        ground = np.array([position[0], position[1], float(np.asarray(st.home_m, dtype=float)[2])])
        return float(envelope.scene.segment_distance(position, ground)) < envelope.limits.obstacle_margin_m

    async def hand_to_px4(self, action: str, why: str) -> None:
        """Stop streaming setpoints and ask PX4 for ``action`` (hold: offboard stop into Hold, land, return). A land
        above an obstacle (:meth:`landing_blocked`) becomes a return to launch: home, where it took off, is clear."""
        self.streamer.enabled = False
        self.offboard.requested()
        if action == "land" and self.landing_blocked():
            log.warning("%s: an obstacle is below the vehicle (within safety.obstacle_margin_m): returning to launch "
                        "instead of landing here", why)
            action = "return"
        if action == "hold":
            await self.safe_call(self.vehicle.stop_offboard(), f"{why}: offboard stop (Hold)")
        elif action == "land":
            await self.safe_call(self.vehicle.land(), f"{why}: land")
        else:
            await self.safe_call(self.vehicle.return_to_launch(), f"{why}: return to launch")

    async def wait_landed(self, timeout_s: float) -> bool:
        """Until the vehicle is on the ground and disarmed; False (logged) after ``timeout_s``."""
        try:
            await self.wait_for(lambda st: not st.in_air and not st.armed, timeout_s, "touchdown and disarm")
            return True
        except TimeoutError as exc:
            log.warning("%s", exc)
            return False

    @staticmethod
    async def safe_call(coro, what: str) -> bool:
        """Await ``coro``; a failure is logged as ``what`` and returns False (a failsafe step must go on)."""
        try:
            await coro
            return True
        except Exception as exc:  # noqa: BLE001
            log.error("%s failed: %s", what, exc)
            return False
