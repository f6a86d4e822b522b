"""A :class:`~service.daemon.vehicle.VehicleLink` over an in-process emulated PX4 (no sockets).

For lockstep experiments and fast tests: the daemon commands ``sim_bridge.emulator.vehicle.Vehicle``
directly, and whoever owns the clock (``sim_bridge.lockstep.LockstepSim``) steps its dynamics.
Every command maps to the PX4 command the MAVSDK wrapper would send and raises the same
:class:`~service.daemon.vehicle.VehicleError` when PX4 (the emulator) refuses it. Telemetry is
read on demand from the vehicle's snapshot; each read also feeds the pose history.
"""

from __future__ import annotations

import numpy as np

from service.daemon.envelope import Setpoint
from service.daemon.telemetry import PoseHistory, VehicleState
from service.daemon.vehicle import VehicleConnectionError, VehicleError

_MODE_NAMES = {
    "AUTO.LOITER": "HOLD", "AUTO.TAKEOFF": "TAKEOFF", "AUTO.LAND": "LAND", "AUTO.RTL": "RETURN_TO_LAUNCH",
    "AUTO.MISSION": "MISSION", "OFFBOARD": "OFFBOARD", "POSCTL": "POSCTL", "ALTCTL": "ALTCTL", "MANUAL": "MANUAL",
}


def mavsdk_mode_name(emulator_mode_name: str) -> str:
    """The emulator's PX4 mode name ("AUTO.LOITER") as MAVSDK's FlightMode names it ("HOLD")."""
    return _MODE_NAMES.get(emulator_mode_name, "UNKNOWN")


class InProcessVehicle:
    """``vehicle``: an emulator ``Vehicle``; ``clock``: the daemon's clock (its ``now_s`` stamps the telemetry);
    ``gimbal``: its pitch gimbal (:class:`~sim_bridge.emulator.gimbal.GimbalModel`, stepped by whoever steps the
    vehicle), which the daemon finds and aims as MAVSDK's gimbal plugin would; None: a vehicle without one."""

    url = "in-process emulator"

    def __init__(self, vehicle, clock, history_s: float = 5.0, mode_period_s: float = 0.0, gimbal=None):
        self._vehicle = vehicle
        self._gimbal = gimbal
        self._clock = clock
        self.history = PoseHistory(history_s)
        self.connected = False
        self.link_up = True
        self.sent: list[Setpoint] = []
        self.mode_period_s = float(mode_period_s)
        """> 0: the flight mode is reported as it was at the last tick of this period, as PX4's 1 Hz
        HEARTBEAT reports it (0: at once)."""
        self._shown_mode: str | None = None
        self._next_mode_s = -float("inf")

    def _reported_mode(self, mode: str, now: float) -> str:
        if self.mode_period_s <= 0.0:
            return mode
        if now >= self._next_mode_s:
            self._shown_mode = mode
            self._next_mode_s = now + self.mode_period_s
        return self._shown_mode

    def _check(self, what: str, result) -> None:
        if not result.accepted:
            raise VehicleError(f"vehicle: {what} failed: {result.result.name} {result.reason}".rstrip())

    def _require_link(self, what: str) -> None:
        if not (self.connected and self.link_up):
            raise VehicleError(f"vehicle: {what}: no link")

    async def connect(self, timeout_s: float) -> None:
        if not self.link_up:
            raise VehicleConnectionError(f"vehicle: no autopilot heard within {timeout_s:.1f} s (in-process link down)")
        self.connected = True

    def state(self) -> VehicleState | None:
        if not self.connected:
            return None
        snap = self._vehicle.snapshot()
        now = self._clock.now_s()
        position = np.array(snap.position_ned_m, dtype=float)
        if self.link_up:
            self.history.add(now, position, float(snap.yaw_rad), snap.velocity_ned_m_s)
        home = np.array(snap.home_ned_m if snap.home_ned_m is not None else (position[0], position[1], self._vehicle.airframe.ground_down_m))
        return VehicleState(
            time_s=now, position_m=position, velocity_m_s=np.array(snap.velocity_ned_m_s, dtype=float),
            yaw_rad=float(snap.yaw_rad), home_m=home, flight_mode=self._reported_mode(mavsdk_mode_name(snap.mode.name), now),
            armed=bool(snap.armed),
            in_air=int(snap.landed_state) in (2, 3, 4), armable=bool(snap.armable), connected=self.link_up,
        )

    def last_telemetry_s(self) -> float | None:
        return self._clock.now_s() if (self.connected and self.link_up) else None

    async def arm(self) -> None:
        self._require_link("arm")
        self._check("arm", self._vehicle.arm())

    async def takeoff(self, altitude_m: float) -> None:
        self._require_link("takeoff")
        self._vehicle.set_param("MIS_TAKEOFF_ALT", float(altitude_m))
        self._check("takeoff", self._vehicle.takeoff(float(altitude_m)))

    async def land(self) -> None:
        self._require_link("land")
        self._check("land", self._vehicle.land())

    async def hold(self) -> None:
        from sim_bridge.emulator.vehicle import HOLD

        self._require_link("hold")
        self._check("hold", self._vehicle.set_mode(HOLD))

    async def return_to_launch(self) -> None:
        self._require_link("return to launch")
        self._check("return to launch", self._vehicle.return_to_launch())

    async def send_setpoint(self, setpoint: Setpoint) -> None:
        from sim_bridge.emulator.vehicle import OffboardSetpoint

        self._require_link("offboard velocity setpoint")
        sp = OffboardSetpoint(velocity_ned_m_s=tuple(float(x) for x in setpoint.velocity_ned_m_s), yaw_rad=float(setpoint.yaw_rad))
        self._check("offboard velocity setpoint", self._vehicle.set_offboard_setpoint(sp))
        self.sent.append(setpoint)

    def stop_setpoints(self) -> None:
        """Nothing to stop: setpoints reach the emulator only when the daemon sends them."""

    async def start_offboard(self, setpoint: Setpoint) -> None:
        from sim_bridge.emulator.vehicle import OFFBOARD

        await self.send_setpoint(setpoint)
        self._check("offboard start", self._vehicle.set_mode(OFFBOARD))

    async def stop_offboard(self) -> None:
        await self.hold()

    async def get_param_float(self, name: str) -> float:
        self._require_link(f"read parameter {name}")
        try:
            return float(self._vehicle.get_param(name))
        except KeyError as exc:
            raise VehicleError(f"vehicle: read parameter {name} failed: {exc}") from None

    async def has_gimbal(self) -> bool:
        return self._gimbal is not None

    async def set_gimbal_pitch(self, pitch_rad: float) -> None:
        if self._gimbal is None:
            raise VehicleError("vehicle: gimbal pitch failed: no gimbal")
        self._require_link("gimbal pitch")
        self._check("gimbal pitch", self._gimbal.command_pitch(float(pitch_rad)))

    async def close(self) -> None:
        self.connected = False
