"""The vehicle, seen by the daemon: one protocol, and its implementation over native MAVSDK 4.x (asyncio).

:class:`VehicleLink` is what the mission and the setpoint streamer call; the MAVSDK class here
drives PX4 (or the emulator) over MAVLink, and an in-process vehicle for lockstep experiments
implements the same protocol. Every command is awaited and fails with a typed
:class:`VehicleError` whose message says what was asked and why it failed.

Telemetry follows the MAVSDK examples: one long-lived task per stream, each caching the
newest value (position + velocity, attitude, flight mode, armed, in-air, health, connection).
Positions also go into a :class:`PoseHistory` so a frame's camera pose comes from the
vehicle's own telemetry interpolated to the frame's timestamp.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from service.daemon.envelope import Setpoint
from service.daemon.telemetry import PoseHistory, VehicleState

log = logging.getLogger("activemocap.vehicle")


class VehicleError(RuntimeError):
    """A vehicle command or query failed; the message names it and the reason."""


class VehicleConnectionError(VehicleError):
    """No vehicle answered at the connection URL in time."""


class VehicleLink(Protocol):
    """What the daemon needs from a vehicle. Times are on the daemon's clock, seconds."""

    history: PoseHistory

    async def connect(self, timeout_s: float) -> None: ...
    def state(self) -> VehicleState | None: ...
    def last_telemetry_s(self) -> float | None: ...
    async def arm(self) -> None: ...
    async def takeoff(self, altitude_m: float) -> None: ...
    async def land(self) -> None: ...
    async def hold(self) -> None: ...
    async def return_to_launch(self) -> None: ...
    async def start_offboard(self, setpoint: Setpoint) -> None: ...
    async def stop_offboard(self) -> None: ...
    async def send_setpoint(self, setpoint: Setpoint) -> None: ...
    def stop_setpoints(self) -> None: ...
    async def get_param_float(self, name: str) -> float: ...
    async def has_gimbal(self) -> bool: ...
    async def set_gimbal_pitch(self, pitch_rad: float) -> None: ...
    async def close(self) -> None: ...


_mavsdk_log = logging.getLogger("mavsdk")
_LOG_ROUTED = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines (C++ side) to the ``mavsdk`` Python logger instead of raw stdout."""
    global _LOG_ROUTED
    if _LOG_ROUTED:
        return
    from mavsdk.logging import log_subscribe

    levels = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}

    def handler(level, message, file, line) -> bool:
        _mavsdk_log.log(levels.get(int(level), logging.INFO), "%s", message)
        return True

    log_subscribe(handler)
    _LOG_ROUTED = True


def _yaw_deg(yaw_rad: float) -> float:
    return math.degrees(math.atan2(math.sin(yaw_rad), math.cos(yaw_rad)))


class MavsdkVehicle:
    """:class:`VehicleLink` over ``mavsdk.asyncio`` (the native MAVSDK 4.x binding).

    ``url`` as MAVSDK takes it (``udpin://0.0.0.0:PORT`` listens for PX4 SITL or the emulator).
    ``now_s`` is the daemon's clock; telemetry is stamped with it on arrival.
    """

    def __init__(self, url: str, now_s: Callable[[], float], history_s: float = 5.0, command_timeout_s: float = 10.0):
        self.url = url
        self._now_s = now_s
        self.history = PoseHistory(history_s)
        self.command_timeout_s = float(command_timeout_s)
        self._mavsdk = None
        self._system = None
        self._tasks: list[asyncio.Task] = []
        self._pos: np.ndarray | None = None
        self._vel = np.zeros(3)
        self._yaw = 0.0
        self._home: np.ndarray | None = None
        self._mode = "UNKNOWN"
        self._armed = False
        self._in_air = False
        self._armable = False
        self._connected = False
        self._last_s: float | None = None
        self._gimbal_id: int | None = None

    # --- connection and telemetry ------------------------------------------------------------
    async def connect(self, timeout_s: float) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.gimbal import GimbalAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        route_mavsdk_logs()
        if self._mavsdk is None:
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            self._mavsdk = Mavsdk(config)
            try:
                await self._mavsdk.add_any_connection(self.url)
            except MavsdkError as exc:
                raise VehicleConnectionError(f"vehicle: cannot open MAVLink connection {self.url!r}: {exc}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=float(timeout_s))
        if system is None:
            raise VehicleConnectionError(f"vehicle: no autopilot heard on {self.url} within {timeout_s:.1f} s")
        if self._system is None:
            self._system = system
            self.telemetry = TelemetryAsync(system)
            self.action = ActionAsync(system)
            self.offboard = OffboardAsync(system)
            self.param = ParamAsync(system)
            self.gimbal = GimbalAsync(system)
            self._start_streams()
        self._connected = True
        log.info("vehicle connected on %s", self.url)

    def _start_streams(self) -> None:
        t = self.telemetry
        streams = {
            "position_velocity_ned": (t.subscribe_position_velocity_ned, self._on_position),
            "attitude_euler": (t.subscribe_attitude_euler, self._on_attitude),
            "flight_mode": (t.subscribe_flight_mode, self._on_mode),
            "armed": (t.subscribe_armed, self._on_armed),
            "in_air": (t.subscribe_in_air, self._on_in_air),
            "health": (t.subscribe_health, self._on_health),
            "connection": (self._system.is_connected_state, self._on_connection),
        }
        for name, (subscribe, handler) in streams.items():
            self._tasks.append(asyncio.create_task(self._consume(name, subscribe, handler), name=f"telemetry-{name}"))

    async def _consume(self, name: str, subscribe, handler) -> None:
        while True:
            try:
                async for value in subscribe():
                    handler(value)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a stream must never die silently: log and resubscribe
                log.warning("telemetry stream %s failed (%s); resubscribing", name, exc)
                await asyncio.sleep(0.5)

    def _on_position(self, pv) -> None:
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m], dtype=float)
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s], dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return
        now = self._now_s()
        self._pos, self._vel, self._last_s = p, v, now
        if self._home is None or (not self._armed and not self._in_air):
            self._home = p.copy()
        self.history.add(now, p, self._yaw, v)

    def _on_attitude(self, att) -> None:
        if math.isfinite(att.yaw_deg):
            self._yaw = math.radians(att.yaw_deg)

    def _on_mode(self, mode) -> None:
        name = getattr(mode, "name", str(mode))
        if name != self._mode:
            log.info("vehicle flight mode %s -> %s", self._mode, name)
        self._mode = name

    def _on_armed(self, armed) -> None:
        self._armed = bool(armed)

    def _on_in_air(self, in_air) -> None:
        self._in_air = bool(in_air)

    def _on_health(self, health) -> None:
        self._armable = bool(health.is_armable)

    def _on_connection(self, connected) -> None:
        if bool(connected) != self._connected:
            log.warning("vehicle link %s", "up" if connected else "lost")
        self._connected = bool(connected)

    def last_telemetry_s(self) -> float | None:
        return self._last_s if self._connected else None

    def state(self) -> VehicleState | None:
        if self._pos is None or self._last_s is None:
            return None
        return VehicleState(
            time_s=self._last_s, position_m=self._pos.copy(), velocity_m_s=self._vel.copy(), yaw_rad=self._yaw,
            home_m=(self._home if self._home is not None else self._pos).copy(), flight_mode=self._mode,
            armed=self._armed, in_air=self._in_air, armable=self._armable, connected=self._connected,
        )

    # --- commands ----------------------------------------------------------------------------
    async def _call(self, what: str, coro) -> object:
        from mavsdk.asyncio import MavsdkError

        if self._system is None:
            coro.close()
            raise VehicleError(f"vehicle: {what}: not connected")
        try:
            return await asyncio.wait_for(coro, self.command_timeout_s)
        except MavsdkError as exc:
            result = getattr(exc, "result", None)
            detail = getattr(result, "result_str", None) or getattr(result, "name", None) or str(exc)
            raise VehicleError(f"vehicle: {what} failed: {detail}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"vehicle: {what} timed out after {self.command_timeout_s:.1f} s") from None

    async def arm(self) -> None:
        await self._call("arm", self.action.arm())

    async def takeoff(self, altitude_m: float) -> None:
        await self._call(f"set take-off altitude {altitude_m:.2f} m", self.action.set_takeoff_altitude(float(altitude_m)))
        await self._call("takeoff", self.action.takeoff())

    async def land(self) -> None:
        await self._call("land", self.action.land())

    async def hold(self) -> None:
        await self._call("hold", self.action.hold())

    async def return_to_launch(self) -> None:
        await self._call("return to launch", self.action.return_to_launch())

    async def send_setpoint(self, setpoint: Setpoint) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        v = setpoint.velocity_ned_m_s
        await self._call("offboard velocity setpoint",
                         self.offboard.set_velocity_ned(VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), _yaw_deg(setpoint.yaw_rad))))

    def stop_setpoints(self) -> None:
        """Stop every offboard setpoint going out, without asking PX4 for any mode.

        MAVSDK's offboard plugin re-sends the last setpoint at 20 Hz until ``offboard.stop()``
        (which switches PX4 to Hold); ending the plugin ends that stream, so a landing, a pilot's
        mode or a lost link is not followed by setpoints PX4 would take as an offboard client
        still present (PX4 then reports OFFBOARD again on the ground after a landing). A new
        plugin takes the next setpoint.
        """
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        if self._system is None:
            return
        self.offboard.destroy()
        self.offboard = OffboardAsync(self._system)

    async def start_offboard(self, setpoint: Setpoint) -> None:
        await self.send_setpoint(setpoint)
        await self._call("offboard start", self.offboard.start())

    async def stop_offboard(self) -> None:
        await self._call("offboard stop (to Hold)", self.offboard.stop())

    async def get_param_float(self, name: str) -> float:
        return float(await self._call(f"read parameter {name}", self.param.get_param_float(name)))

    async def has_gimbal(self) -> bool:
        if self._system is None or not await self._system.has_gimbal():
            return False
        try:
            listing = await asyncio.wait_for(self.gimbal.gimbal_list(), 2.0)
            self._gimbal_id = int(listing.gimbals[0].gimbal_id) if listing.gimbals else 0
        except Exception:
            self._gimbal_id = 0
        return True

    async def set_gimbal_pitch(self, pitch_rad: float) -> None:
        from mavsdk.plugins.gimbal import GimbalMode, SendMode

        await self._call(
            "gimbal pitch",
            self.gimbal.set_angles(self._gimbal_id or 0, 0.0, math.degrees(pitch_rad), 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE),
        )

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self._system = None
        self._connected = False
