"""A one-axis (pitch) camera gimbal for the emulated vehicle, and what PX4 says about it over MAVLink.

PX4 is the gimbal manager of a gimbal attached to it (gimbal protocol v2): it answers
REQUEST_MESSAGE for GIMBAL_MANAGER_INFORMATION and GIMBAL_DEVICE_INFORMATION, takes
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW and GIMBAL_MANAGER_SET_ATTITUDE from its clients, and
streams GIMBAL_MANAGER_STATUS and GIMBAL_DEVICE_ATTITUDE_STATUS; the gimbal device itself
sends a heartbeat as component MAV_COMP_ID_GIMBAL, which is how MAVSDK's ``System.has_gimbal``
finds it. :class:`GimbalModel` is the device (pure state, stepped with the vehicle);
:class:`GimbalEndpoint` is that MAVLink dialect, used by
:class:`~sim_bridge.emulator.mavlink_server.MavlinkServer` when it is given a gimbal.

Only pitch moves: roll is held level and yaw follows the vehicle (``GIMBAL_MANAGER_FLAGS`` roll
and pitch lock, yaw follow), which is what a camera aimed at a person from a yawing drone needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge.emulator.vehicle import CommandResult, Result

GIMBAL_COMPONENT_ID = 154
"""MAV_COMP_ID_GIMBAL: the component the gimbal device's heartbeat comes from."""
GIMBAL_DEVICE_ID = 1
"""The manager's device id for its one gimbal (1-6: a gimbal without its own MAVLink id)."""


@dataclass(frozen=True)
class GimbalLimits:
    """Pitch range (radians, positive up) and slew rate (rad/s) of the emulated gimbal."""

    pitch_min_rad: float = -math.pi / 2
    pitch_max_rad: float = math.radians(30.0)
    max_rate_rad_s: float = math.radians(120.0)

    def __post_init__(self) -> None:
        values = (self.pitch_min_rad, self.pitch_max_rad, self.max_rate_rad_s)
        if not all(math.isfinite(v) for v in values) or self.pitch_min_rad >= self.pitch_max_rad or self.max_rate_rad_s <= 0:
            raise ValueError(f"gimbal limits: need finite pitch_min_rad < pitch_max_rad and max_rate_rad_s > 0, got {values}")


class GimbalModel:
    """The gimbal device: its pitch slews towards the commanded pitch at ``limits.max_rate_rad_s``."""

    def __init__(self, limits: GimbalLimits = GimbalLimits(), pitch_rad: float = 0.0) -> None:
        self.limits = limits
        self.pitch_rad = self._clamp(pitch_rad)
        self.target_pitch_rad = self.pitch_rad
        self.commands = 0

    def _clamp(self, pitch_rad: float) -> float:
        return min(max(float(pitch_rad), self.limits.pitch_min_rad), self.limits.pitch_max_rad)

    def command_pitch(self, pitch_rad: float) -> CommandResult:
        """Aim at ``pitch_rad`` (clamped to the limits); a non-finite pitch is denied."""
        if not math.isfinite(pitch_rad):
            return CommandResult(Result.DENIED, "gimbal pitch is not finite")
        self.target_pitch_rad = self._clamp(pitch_rad)
        self.commands += 1
        return CommandResult(Result.ACCEPTED)

    def step(self, dt_s: float) -> None:
        reach = self.limits.max_rate_rad_s * max(dt_s, 0.0)
        error = self.target_pitch_rad - self.pitch_rad
        self.pitch_rad += max(-reach, min(reach, error))


def _pitch_of_quaternion(q) -> float:
    """Pitch (radians) of a w, x, y, z quaternion (aerospace Z-Y-X Euler angles)."""
    w, x, y, z = (float(v) for v in q)
    return math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))


def _quaternion_of_pitch(pitch_rad: float) -> list[float]:
    return [math.cos(pitch_rad / 2.0), 0.0, math.sin(pitch_rad / 2.0), 0.0]


class GimbalEndpoint:
    """The gimbal-manager part of the emulator's MAVLink dialect for one :class:`GimbalModel`.

    ``mavlink`` is the pymavlink dialect module; ``autopilot`` the server's encoder (system 1,
    component 1: PX4 is the manager) with ``send`` putting its messages on the wire; ``device``
    an encoder as component 154 with ``send_as_device`` for the device's heartbeat.
    """

    STATUS_PERIOD_S = 1.0
    ATTITUDE_PERIOD_S = 0.1

    def __init__(self, model: GimbalModel, mavlink, autopilot, send, device, send_as_device) -> None:
        self.model = model
        self._mavlink = mavlink
        self._autopilot = autopilot
        self._send = send
        self._device = device
        self._send_as_device = send_as_device
        self._next_status_s = 0.0
        self._next_attitude_s = 0.0
        self._primary: tuple[int, int] = (0, 0)

    @property
    def flags(self) -> int:
        m = self._mavlink
        return m.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | m.GIMBAL_MANAGER_FLAGS_PITCH_LOCK

    def request_message(self, msg_id: int, now_s: float) -> CommandResult | None:
        """Send the requested gimbal message; None when ``msg_id`` is not a gimbal message."""
        m = self._mavlink
        lim = self.model.limits
        t_ms = int(now_s * 1000) & 0xFFFFFFFF
        if msg_id == m.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION:
            caps = m.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | m.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_FOLLOW
            self._send(self._autopilot.gimbal_manager_information_encode(
                t_ms, caps, GIMBAL_DEVICE_ID, 0.0, 0.0, lim.pitch_min_rad, lim.pitch_max_rad, -math.pi, math.pi))
            return CommandResult(Result.ACCEPTED)
        if msg_id == m.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION:
            caps = m.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS | m.GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_FOLLOW
            self._send(self._autopilot.gimbal_device_information_encode(
                t_ms, b"activemocap", b"emulated pitch gimbal", b"", 1, 1, 0, caps, 0, 0.0, 0.0,
                lim.pitch_min_rad, lim.pitch_max_rad, -math.pi, math.pi, GIMBAL_DEVICE_ID))
            return CommandResult(Result.ACCEPTED)
        return None

    def pitch_yaw_command(self, params, source: tuple[int, int]) -> CommandResult:
        """MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: param1 pitch (deg), param7 device id (0 = all)."""
        device = params[6]
        if math.isfinite(device) and int(device) not in (0, GIMBAL_DEVICE_ID, GIMBAL_COMPONENT_ID):
            return CommandResult(Result.DENIED, f"no gimbal device {int(device)}")
        pitch_deg = params[0]
        if not math.isfinite(pitch_deg):
            return CommandResult(Result.ACCEPTED)  # NaN: keep the current pitch (rate-only commands are not emulated)
        self._primary = source
        return self.model.command_pitch(math.radians(pitch_deg))

    def set_attitude(self, msg) -> bool:
        """GIMBAL_MANAGER_SET_ATTITUDE: the quaternion's pitch; False when it was not usable."""
        if msg.gimbal_device_id not in (0, GIMBAL_DEVICE_ID, GIMBAL_COMPONENT_ID) or not all(math.isfinite(v) for v in msg.q):
            return False
        self._primary = (msg.get_srcSystem(), msg.get_srcComponent())
        return self.model.command_pitch(_pitch_of_quaternion(msg.q)).accepted

    def send_due(self, now_s: float) -> None:
        """The device heartbeat and manager status (1 Hz) and the device attitude (10 Hz)."""
        m = self._mavlink
        t_ms = int(now_s * 1000) & 0xFFFFFFFF
        if now_s + 1e-9 >= self._next_status_s:
            self._next_status_s = now_s + self.STATUS_PERIOD_S
            self._send_as_device(self._device.heartbeat_encode(m.MAV_TYPE_GIMBAL, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE))
            self._send(self._autopilot.gimbal_manager_status_encode(
                t_ms, self.flags, GIMBAL_DEVICE_ID, self._primary[0], self._primary[1], 0, 0))
        if now_s + 1e-9 >= self._next_attitude_s:
            self._next_attitude_s = now_s + self.ATTITUDE_PERIOD_S
            flags = m.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | m.GIMBAL_DEVICE_FLAGS_PITCH_LOCK | m.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
            self._send(self._autopilot.gimbal_device_attitude_status_encode(
                0, 0, t_ms, flags, _quaternion_of_pitch(self.model.pitch_rad), math.nan, math.nan, math.nan, 0,
                math.nan, math.nan, GIMBAL_DEVICE_ID))
