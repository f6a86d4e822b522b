"""A PX4-dialect MAVLink 2 endpoint over UDP for an emulated :class:`~sim_bridge.emulator.vehicle.Vehicle`.

Speaks as system 1 (``system_id``: another for each vehicle of a team), component 1 (the
autopilot), what MAVSDK's action, offboard, telemetry and param plugins use against PX4:
HEARTBEAT (MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR, PX4 custom_mode, SAFETY_ARMED), COMMAND_LONG /
COMMAND_INT with a COMMAND_ACK for every command, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL,
SET_POSITION_TARGET_LOCAL_NED, the PARAM protocol with PX4's byte-wise encoding, TIMESYNC, and the
telemetry streams; optionally a pitch gimbal that it manages (gimbal protocol v2,
:mod:`sim_bridge.emulator.gimbal`).

Like PX4 SITL it sends to ``udpout://HOST:PORT`` (a client listens there with ``udpin://``) and
replies to wherever the client's packets come from; ``udpin://HOST:PORT`` binds instead and
waits for the first packet. The vehicle is stepped on the wall clock (times ``time_scale``)
from the server's own thread; :meth:`MavlinkServer.start` / :meth:`stop` (or ``with``) bound
its life. Bad input (garbage bytes, unknown messages, other targets, NaN setpoints) is counted
in :attr:`MavlinkServer.counters`, logged and dropped; commands get a denying ACK.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_bridge.emulator.gimbal import GIMBAL_COMPONENT_ID, GimbalEndpoint, GimbalModel  # noqa: E402
from sim_bridge.emulator.params import PX4_PARAMETERS  # noqa: E402
from sim_bridge.emulator.vehicle import (  # noqa: E402
    HOLD,
    CommandResult,
    FlightMode,
    MainMode,
    OffboardSetpoint,
    Result,
    Vehicle,
    VehicleSnapshot,
)

log = logging.getLogger(__name__)

SYSTEM_ID = 1
COMPONENT_ID = 1
_EARTH_RADIUS_M = 6_378_137.0
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS
)
_PX4_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release, PX4's encoding
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
_IGNORE_POS = 0b0000_0000_0111
_IGNORE_VEL = 0b0000_0011_1000
_IGNORE_ACC = 0b0001_1100_0000
_IGNORE_YAW = 0b0100_0000_0000
_IGNORE_YAW_RATE = 0b1000_0000_0000

DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
}
"""Telemetry streams and their default rates (Hz); SET_MESSAGE_INTERVAL changes them."""


@dataclass(frozen=True)
class UdpAddress:
    """A parsed ``udpout://HOST:PORT`` or ``udpin://HOST:PORT``."""

    mode: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> "UdpAddress":
        scheme, sep, rest = url.partition("://")
        if not sep or scheme not in ("udpout", "udpin"):
            raise ValueError(f"MAVLink address {url!r}: expected udpout://HOST:PORT or udpin://HOST:PORT")
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit() or not (0 < int(port) < 65536):
            raise ValueError(f"MAVLink address {url!r}: bad port")
        return cls(scheme, host or "127.0.0.1", int(port))

    def __str__(self) -> str:
        return f"{self.mode}://{self.host}:{self.port}"


def encode_param_value(value: float, type_: str) -> tuple[float, int]:
    """PX4's byte-wise PARAM_VALUE encoding: INT32 bits carried in the float field."""
    if type_ == "INT32":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_REAL32


def decode_param_value(raw: float, param_type: int) -> float:
    """Inverse of :func:`encode_param_value` for a PARAM_SET's value and declared type."""
    if param_type in (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                      mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT16,
                      mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def ned_to_geodetic(north_m: float, east_m: float, down_m: float, lat0_deg: float, lon0_deg: float, alt0_m: float) -> tuple[float, float, float]:
    """Flat-earth NED offset from an origin to (lat deg, lon deg, alt AMSL m); fine within kilometres."""
    lat = lat0_deg + math.degrees(north_m / _EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat, lon, alt0_m - down_m


class MavlinkServer:
    """Serve one :class:`Vehicle` over MAVLink 2 / UDP from a background thread.

    ``with MavlinkServer(Vehicle(), "udpout://127.0.0.1:PORT") as server: ...`` starts it and
    stops it (joining the thread and closing the socket). ``time_scale`` > 1 runs the vehicle
    faster than the wall clock (MAVSDK's timeouts stay on the wall clock). Access the vehicle
    from other threads only through :meth:`snapshot` or :meth:`call`. With a ``gimbal``
    (:class:`~sim_bridge.emulator.gimbal.GimbalModel`) it is also that gimbal's manager, as PX4 is
    of a gimbal attached to it; :meth:`gimbal_pitch_rad` reads its pitch.
    """

    def __init__(self, vehicle: Vehicle, address: str, time_scale: float = 1.0, tick_hz: float = 250.0, gimbal: GimbalModel | None = None,
                 system_id: int = SYSTEM_ID):
        if not (math.isfinite(time_scale) and 0.0 < time_scale <= 20.0):
            raise ValueError(f"time_scale must be in (0, 20], got {time_scale!r}")
        if isinstance(system_id, bool) or not isinstance(system_id, int) or not 1 <= system_id <= 254:
            raise ValueError(f"system_id must be an integer in [1, 254], got {system_id!r}")
        self.system_id = system_id
        self.vehicle = vehicle
        self.address = UdpAddress.parse(address)
        self.time_scale = time_scale
        self.tick_s = 1.0 / tick_hz
        self.counters: Counter[str] = Counter()
        self._unsupported: Counter[tuple[int, str]] = Counter()
        self._refusals_lock = threading.Lock()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=COMPONENT_ID)
        self._mav.robust_parsing = True
        self.gimbal = gimbal
        self._gimbal: GimbalEndpoint | None = None
        if gimbal is not None:
            device = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=GIMBAL_COMPONENT_ID)
            self._gimbal = GimbalEndpoint(gimbal, mavlink, self._mav, self._send, device, self._send_packed(device))
        self._rates_hz = dict(DEFAULT_RATES_HZ)
        self._next_send_s: dict[int, float] = {}
        self._sent_home: tuple | None = None
        self._param_names = list(PX4_PARAMETERS)
        self.drop_setpoints = False
        """Fault injection: when True, incoming setpoints are discarded, as if the client hung."""

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "MavlinkServer":
        if self._thread is not None:
            raise RuntimeError("MavlinkServer already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self.address.mode == "udpin":
            sock.bind((self.address.host, self.address.port))
        else:
            sock.bind(("0.0.0.0" if self.address.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            self._peer = (self.address.host, self.address.port)
        sock.setblocking(False)
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-emulator {self.address}", daemon=True)
        self._thread.start()
        log.info("MAVLink emulator serving %s from %s", self.address, sock.getsockname())
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self._thread.is_alive():
            log.error("MAVLink emulator thread did not stop")
        self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None if self._sock is None else self._sock.getsockname()

    def __enter__(self) -> "MavlinkServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def snapshot(self) -> VehicleSnapshot:
        with self._lock:
            return self.vehicle.snapshot()

    def gimbal_pitch_rad(self) -> float | None:
        """The gimbal's current pitch (radians, positive up), or None without a gimbal."""
        if self.gimbal is None:
            return None
        with self._lock:
            return self.gimbal.pitch_rad

    def call(self, fn, *args, **kwargs):
        """Run ``fn(vehicle, *args, **kwargs)`` under the server's lock (e.g. to set a parameter)."""
        with self._lock:
            return fn(self.vehicle, *args, **kwargs)

    # ------------------------------------------------------------ loop
    def _run(self) -> None:
        wall_prev = time.monotonic()
        try:
            while not self._stop.is_set():
                self._receive()
                wall = time.monotonic()
                dt = min(wall - wall_prev, 0.1) * self.time_scale
                wall_prev = wall
                with self._lock:
                    self.vehicle.step(dt)
                    if self.gimbal is not None:
                        self.gimbal.step(dt)
                    self._send_due()
                remaining = self.tick_s - (time.monotonic() - wall)
                if remaining > 0:
                    select.select([self._sock], [], [], remaining)
        except Exception:  # the emulator must say why it died, not vanish
            log.exception("MAVLink emulator loop failed")
            self.counters["loop_failures"] += 1

    def _receive(self) -> None:
        for _ in range(200):
            try:
                data, peer = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.counters["socket_errors"] += 1
                log.debug("recvfrom failed: %s", exc)
                return
            if self.address.mode == "udpin" or self._peer is None:
                self._peer = peer
            else:
                self._peer = peer  # like PX4: answer whoever talks to us
            try:
                messages = self._mav.parse_buffer(data) or []
            except Exception as exc:
                self.counters["bad_packets"] += 1
                log.warning("dropped undecodable MAVLink (%s)", exc)
                continue
            for msg in messages:
                if msg.get_type() == "BAD_DATA":
                    self.counters["bad_packets"] += 1
                    log.warning("dropped bad MAVLink data")
                    continue
                with self._lock:
                    try:
                        self._handle(msg)
                    except Exception as exc:
                        self.counters["handler_errors"] += 1
                        log.warning("dropped %s: %s", msg.get_type(), exc)

    def _send(self, msg, encoder=None) -> None:
        if self._peer is None or self._sock is None:
            return
        try:
            self._sock.sendto(msg.pack(encoder or self._mav), self._peer)
        except OSError as exc:
            self.counters["send_errors"] += 1
            log.debug("sendto failed: %s", exc)

    def _send_packed(self, encoder):
        """A send function that packs with ``encoder`` (another component's sequence and ids)."""
        return lambda msg: self._send(msg, encoder)

    # ------------------------------------------------------------ incoming
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", self.system_id)
        tc = getattr(msg, "target_component", COMPONENT_ID)
        if ts not in (0, self.system_id) or tc not in (0, COMPONENT_ID):
            self.counters["wrong_target"] += 1
            return False
        return True

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return
        if not self._for_us(msg):
            return
        handler = {
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "GIMBAL_MANAGER_SET_ATTITUDE": self._on_gimbal_attitude,
        }.get(kind)
        if handler is None:
            self.counters[f"ignored_{kind}"] += 1
            return
        handler(msg)

    def _ack(self, msg, result: CommandResult) -> None:
        if not result.accepted:
            self._log_refusal(int(msg.command), result)
        self._send(self._mav.command_ack_encode(msg.command, int(result.result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _log_refusal(self, command: int, result: CommandResult) -> None:
        """Log a refused command at INFO. An UNSUPPORTED answer is logged the first time only and its
        repeats counted (:meth:`unsupported_answers`): a client that probes for what the vehicle lacks
        (MAVSDK asks for GIMBAL_MANAGER_INFORMATION, message 280, about 25 times in a flight without a
        gimbal) does not fill the log, while every other command or reason still shows once; a denied
        or failed command is logged every time."""
        if result.result is not Result.UNSUPPORTED:
            log.info("command %d -> %s (%s)", command, result.result.name, result.reason)
            return
        key = (command, result.reason)
        with self._refusals_lock:
            self._unsupported[key] += 1
            first = self._unsupported[key] == 1
        if first:
            log.info("command %d -> %s (%s); repeats are counted, not logged", command, result.result.name, result.reason)
        else:
            log.debug("command %d -> %s (%s), again", command, result.result.name, result.reason)

    def unsupported_answers(self) -> list[tuple[int, str, int]]:
        """(command, reason, times) of every command answered UNSUPPORTED, in the order first seen."""
        with self._refusals_lock:
            return [(command, reason, n) for (command, reason), n in self._unsupported.items()]

    def _on_command(self, msg) -> None:
        self.counters["commands"] += 1
        try:
            result = self._dispatch(msg)
        except Exception as exc:
            log.warning("command %s failed: %s", msg.command, exc)
            result = CommandResult(Result.FAILED, str(exc))
        if result is not None:
            self._ack(msg, result)

    def _dispatch(self, msg) -> CommandResult | None:
        c = msg.command
        v = self.vehicle
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return CommandResult(Result.DENIED, "param1 not finite")
            force = abs(p[1] - 21196.0) < 0.5
            return v.arm(force) if p[0] >= 0.5 else v.disarm(force)
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]) or not (int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return CommandResult(Result.DENIED, "only PX4 custom modes are supported")
            return v.set_mode(FlightMode(int(p[1]), int(p[2]) if int(p[1]) == MainMode.AUTO else 0))
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z
            altitude = None
            if math.isfinite(alt_amsl) and v.home_ned_m is not None:
                altitude = alt_amsl - (v.config.origin_alt_m - v.home_ned_m[2])
            return v.takeoff(altitude)
        if c == mavlink.MAV_CMD_NAV_LAND:
            return v.land()
        if c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.return_to_launch()
        if c == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return v.set_mode(HOLD)
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(p[0]) if math.isfinite(p[0]) else -1)
        if c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, CommandResult(Result.ACCEPTED))
            self._send_autopilot_version()
            return None
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if c == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW and self._gimbal is not None:
            params = p + [msg.param5, msg.param6, msg.param7] if msg.get_type() == "COMMAND_LONG" else p + [msg.x, msg.y, msg.z]
            return self._gimbal.pitch_yaw_command(params, (msg.get_srcSystem(), msg.get_srcComponent()))
        if c == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p[1]) and 0 < p[1] <= 20):
                return CommandResult(Result.DENIED, "speed out of range")
            v.set_param("MPC_XY_CRUISE", max(3.0, p[1]))
            return CommandResult(Result.ACCEPTED)
        return CommandResult(Result.UNSUPPORTED, f"command {c} not emulated")

    def _request_message(self, msg_id: int) -> CommandResult:
        if self._gimbal is not None:
            answered = self._gimbal.request_message(msg_id, self.vehicle.time_s)
            if answered is not None:
                return answered
        senders = {
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._send_origin,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: self._send_stream(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, self.vehicle.snapshot()),
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda: self._send_stream(mavlink.MAVLINK_MSG_ID_SYS_STATUS, self.vehicle.snapshot()),
        }
        sender = senders.get(msg_id)
        if sender is None:
            return CommandResult(Result.UNSUPPORTED, f"message {msg_id} not available")
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION and self.vehicle.home_ned_m is None:
            return CommandResult(Result.TEMPORARILY_REJECTED, "no home yet")
        sender()
        return CommandResult(Result.ACCEPTED)

    def _set_interval(self, msg_id_f: float, interval_us: float) -> CommandResult:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return CommandResult(Result.DENIED, "non-finite parameters")
        msg_id = int(msg_id_f)
        if msg_id not in DEFAULT_RATES_HZ:
            return CommandResult(Result.UNSUPPORTED, f"message {msg_id} not streamed")
        if interval_us < -0.5:
            self._rates_hz[msg_id] = 0.0
        elif interval_us < 0.5:
            self._rates_hz[msg_id] = DEFAULT_RATES_HZ[msg_id]
        else:
            self._rates_hz[msg_id] = min(1e6 / interval_us, 250.0)
        self._next_send_s.pop(msg_id, None)
        return CommandResult(Result.ACCEPTED)

    def _on_setpoint(self, msg) -> None:
        if self.drop_setpoints:
            self.counters["dropped_setpoints"] += 1
            return
        mask = msg.type_mask
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.counters["rejected_setpoints"] += 1
            log.warning("setpoint rejected: frame %d not supported (LOCAL_NED only)", msg.coordinate_frame)
            return
        try:
            setpoint = OffboardSetpoint(
                position_ned_m=None if (mask & _IGNORE_POS) == _IGNORE_POS else (msg.x, msg.y, msg.z),
                velocity_ned_m_s=None if (mask & _IGNORE_VEL) == _IGNORE_VEL else (msg.vx, msg.vy, msg.vz),
                yaw_rad=None if mask & _IGNORE_YAW else msg.yaw,
                yaw_rate_rad_s=None if mask & _IGNORE_YAW_RATE else msg.yaw_rate,
            )
        except ValueError as exc:
            self.counters["rejected_setpoints"] += 1
            log.warning("setpoint rejected: %s", exc)
            return
        self.counters["setpoints"] += 1
        self.vehicle.set_offboard_setpoint(setpoint)

    def _on_gimbal_attitude(self, msg) -> None:
        if self._gimbal is None or not self._gimbal.set_attitude(msg):
            self.counters["rejected_gimbal_setpoints"] += 1
            return
        self.counters["gimbal_setpoints"] += 1

    def _param_value(self, name: str) -> None:
        spec = PX4_PARAMETERS[name]
        raw, ptype = encode_param_value(self.vehicle.get_param(name), spec.type)
        self._send(self._mav.param_value_encode(name.encode(), raw, ptype, len(self._param_names), self._param_names.index(name)))

    def _on_param_read(self, msg) -> None:
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                self.counters["unknown_params"] += 1
                return
            name = self._param_names[msg.param_index]
        else:
            name = _param_id(msg.param_id)
        if name not in PX4_PARAMETERS:
            self.counters["unknown_params"] += 1
            log.info("PARAM_REQUEST_READ for unknown %r", name)
            return
        self._param_value(name)

    def _on_param_list(self, msg) -> None:
        for name in self._param_names:
            self._param_value(name)

    def _on_param_set(self, msg) -> None:
        name = _param_id(msg.param_id)
        if name not in PX4_PARAMETERS:
            self.counters["unknown_params"] += 1
            log.info("PARAM_SET for unknown %r", name)
            return
        try:
            self.vehicle.set_param(name, decode_param_value(msg.param_value, msg.param_type))
        except ValueError as exc:
            self.counters["rejected_params"] += 1
            log.warning("PARAM_SET rejected: %s", exc)
            self._statustext(4, f"Param {name} rejected")
        self._param_value(name)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._send(self._mav.timesync_encode(int(self.vehicle.time_s * 1e9), msg.ts1))

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self._send(self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    # ------------------------------------------------------------ outgoing
    def _statustext(self, severity: int, text: str) -> None:
        self._send(self._mav.statustext_encode(severity, text.encode()[:50]))

    def _send_autopilot_version(self) -> None:
        self._send(self._mav.autopilot_version_encode(
            _CAPABILITIES, _PX4_VERSION, _PX4_VERSION, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0x4150_4D45_4D55_0001
        ))

    def _send_origin(self) -> None:
        c = self.vehicle.config
        self._send(self._mav.gps_global_origin_encode(int(c.origin_lat_deg * 1e7), int(c.origin_lon_deg * 1e7), int(c.origin_alt_m * 1e3)))

    def _send_home(self) -> None:
        home = self.vehicle.home_ned_m
        if home is None:
            return
        c = self.vehicle.config
        lat, lon, alt = ned_to_geodetic(*home, c.origin_lat_deg, c.origin_lon_deg, c.origin_alt_m)
        self._send(self._mav.home_position_encode(
            int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), float(home[0]), float(home[1]), float(home[2]),
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.vehicle.time_s * 1e6)
        ))
        self._sent_home = tuple(home)

    def _send_due(self) -> None:
        now = self.vehicle.time_s
        snap = self.vehicle.snapshot()
        for text in self.vehicle.drain_status_texts():
            self._statustext(text.severity, text.text)
        if snap.home_ned_m is not None and snap.home_ned_m != self._sent_home:
            self._send_home()
        if self._gimbal is not None:
            self._gimbal.send_due(now)
        for msg_id, rate in self._rates_hz.items():
            if rate <= 0.0:
                continue
            due = self._next_send_s.get(msg_id, 0.0)
            if now + 1e-9 >= due:
                self._send_stream(msg_id, snap)
                self._next_send_s[msg_id] = max(due + 1.0 / rate, now)

    def _send_stream(self, msg_id: int, s: VehicleSnapshot) -> None:
        m = self._mav
        t_ms = int(s.time_s * 1000) & 0xFFFFFFFF
        c = self.vehicle.config
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if s.mode.main in (MainMode.AUTO, MainMode.OFFBOARD):
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            elif s.mode.main == MainMode.POSCTL:
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if s.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_CRITICAL if s.failsafe else (
                mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY)
            if not self.vehicle.ready:
                status = mavlink.MAV_STATE_BOOT
            self._send(m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, s.mode.custom_mode, status))
        elif msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self._send(m.local_position_ned_encode(t_ms, *s.position_ned_m, *s.velocity_ned_m_s))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            self._send(m.attitude_encode(t_ms, s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, s.yaw_rate_rad_s))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self._send(m.attitude_quaternion_encode(t_ms, *s.quaternion_wxyz, 0.0, 0.0, s.yaw_rate_rad_s))
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = ned_to_geodetic(*s.position_ned_m, c.origin_lat_deg, c.origin_lon_deg, c.origin_alt_m)
            home_d = s.home_ned_m[2] if s.home_ned_m is not None else c.airframe.ground_down_m
            heading = int(round(math.degrees(s.yaw_rad) % 360.0 * 100)) % 36000
            v = s.velocity_ned_m_s
            self._send(m.global_position_int_encode(
                t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), int((home_d - s.position_ned_m[2]) * 1e3),
                _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), heading))
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS | (_PREARM if s.armable else 0)
            present = _SENSORS | _PREARM
            self._send(m.sys_status_encode(present, present, health, 200, 16200, -1, 100, 0, 0, 0, 0, 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(s.landed_state)))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = ned_to_geodetic(*s.position_ned_m, c.origin_lat_deg, c.origin_lon_deg, c.origin_alt_m)
            speed = math.hypot(*s.velocity_ned_m_s[:2])
            self._send(m.gps_raw_int_encode(int(s.time_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(lat * 1e7), int(lon * 1e7),
                                            int(alt * 1e3), 70, 90, int(speed * 100), 65535, 12))


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]
