"""A real PX4 SITL as a vehicle to fly against: the ``px4-sih`` launcher and a raw MAVLink client.

``px4-sih`` (../shared/px4_sitl, see its README) runs PX4's own flight stack with its SIH
quadrotor. :func:`start_px4` starts one instance on the given ports; :class:`Px4Sitl` stops it.
:class:`MavlinkClient` is a plain pymavlink client (no MAVSDK) of PX4 or of the emulator that
records what the autopilot reports, stamped with both clocks: the wall clock of arrival and
the vehicle's own ``time_boot_ms``. PX4's lockstep clock runs at 0.7-1.0x real time on a
loaded machine, so dynamics are measured on the vehicle's clock, and only what a user sees
(the 1 Hz heartbeat) on the wall clock. The tests and ``benchmarks/emulator_vs_px4.py`` fly
the same commanded sequences through it.
"""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil  # at import: it writes MAVLINK_DIALECT into os.environ the first time


class Px4SitlError(RuntimeError):
    """px4-sih is missing or PX4 did not start; the message says which and why."""


@dataclass
class Px4Sitl:
    """One running PX4 SITL instance: where it sends its two MAVLink links, and its run folder."""

    launcher: Path
    instance: int
    api_port: int
    gcs_port: int
    run_dir: Path
    params: dict = field(default_factory=dict)

    @property
    def system_id(self) -> int:
        return self.instance + 1

    @property
    def api_url(self) -> str:
        """MAVSDK's address for PX4's API/offboard link (the daemon's ``vehicle.connection_url``)."""
        return f"udpin://127.0.0.1:{self.api_port}"

    @property
    def gcs_url(self) -> str:
        """The address of PX4's ground-station link (LOCAL_POSITION_NED, ATTITUDE at 50 Hz)."""
        return f"udpin://127.0.0.1:{self.gcs_port}"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "px4.log"

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        """Stop this instance (px4-sih ends only the PX4 it started, by its pid); idempotent."""
        subprocess.run([str(self.launcher), "stop", "-w", str(self.run_dir)], capture_output=True, text=True, timeout=30)


def start_px4(launcher: Path, instance: int, api_port: int, gcs_port: int, run_dir: Path,
              params: dict | None = None) -> Px4Sitl:
    """Start PX4 SIH instance ``instance`` sending its API link to ``api_port`` and its GCS link to
    ``gcs_port`` (127.0.0.1); ``params`` are PX4 parameters set at start. Px4SitlError when it fails."""
    launcher = Path(launcher)
    if not os.access(launcher, os.X_OK):
        raise Px4SitlError(f"px4-sih not found at {launcher}")
    env = dict(os.environ, PX4_API_PORT=str(int(api_port)), PX4_GCS_PORT=str(int(gcs_port)))
    env.update({f"PX4_PARAM_{k}": str(v) for k, v in (params or {}).items()})
    sitl = Px4Sitl(launcher, int(instance), int(api_port), int(gcs_port), Path(run_dir), dict(params or {}))
    done = subprocess.run([str(launcher), "start", "-i", str(int(instance)), "-w", str(run_dir)],
                          env=env, capture_output=True, text=True, timeout=60)
    if done.returncode != 0 or "PX4 SIH quadx instance" not in done.stdout:
        sitl.stop()
        raise Px4SitlError(f"px4-sih instance {instance}: {(done.stderr or done.stdout).strip()[-300:]}")
    return sitl


# ------------------------------------------------------------------------------------- MAVLink client
_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 9: "PRECLAND"}
MODES = {"HOLD": (4, 3), "OFFBOARD": (6, 0), "LAND": (4, 6), "RTL": (4, 5), "TAKEOFF": (4, 2)}


def mode_name(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = _MAIN_NAMES.get(main, f"UNKNOWN({main})")
    return f"AUTO.{_AUTO_NAMES.get(sub, sub)}" if main == 4 else name


@dataclass(frozen=True)
class Heartbeat:
    wall_s: float
    vehicle_s: float | None
    mode: str
    armed: bool


@dataclass(frozen=True)
class PositionSample:
    vehicle_s: float
    wall_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]


class MavlinkClient:
    """A raw MAVLink client of one autopilot over UDP (``udpin`` on the port the vehicle sends to).

    It sends a GCS heartbeat at 1 Hz (as MAVSDK does), records HEARTBEAT, LOCAL_POSITION_NED,
    EXTENDED_SYS_STATE, SYS_STATUS and STATUSTEXT, and streams offboard velocity setpoints at
    20 Hz from its own thread while :meth:`stream` is on. Use as a context manager.
    """

    def __init__(self, port: int, source_system: int = 246, source_component: int = 191):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                               source_component=source_component)
        self.target_system: int | None = None
        self.heartbeats: list[Heartbeat] = []
        self.positions: deque[PositionSample] = deque(maxlen=200_000)
        self.status_texts: list[tuple[float, str]] = []
        self.landed_state = 0
        self.prearm_ok = False
        self._acks: deque = deque()
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._setpoint: tuple[float, float, float, float] | None = None
        self.setpoints_sent: list[tuple[float, float | None]] = []
        self._threads = [threading.Thread(target=self._receive, daemon=True, name="mavlink-client-rx"),
                         threading.Thread(target=self._periodic, daemon=True, name="mavlink-client-tx")]
        for t in self._threads:
            t.start()

    # --- receiving --------------------------------------------------------------------------
    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception:  # noqa: BLE001 - a bad datagram must not end the test client
                continue
            if msg is None or msg.get_srcComponent() != 1:
                continue
            now = time.time()
            kind = msg.get_type()
            with self._lock:
                if kind == "HEARTBEAT" and msg.autopilot == 12:  # MAV_AUTOPILOT_PX4
                    self.target_system = self.target_system or msg.get_srcSystem()
                    armed = bool(msg.base_mode & 128)
                    self.heartbeats.append(Heartbeat(now, self._vehicle_now_locked(now), mode_name(msg.custom_mode), armed))
                elif kind == "LOCAL_POSITION_NED" and math.isfinite(msg.x):
                    self.positions.append(PositionSample(msg.time_boot_ms / 1000.0, now, (msg.x, msg.y, msg.z),
                                                         (msg.vx, msg.vy, msg.vz)))
                elif kind == "EXTENDED_SYS_STATE":
                    self.landed_state = int(msg.landed_state)
                elif kind == "SYS_STATUS":
                    self.prearm_ok = bool(msg.onboard_control_sensors_health & 0x10000000)
                elif kind == "STATUSTEXT":
                    self.status_texts.append((now, msg.text))
                elif kind == "COMMAND_ACK":
                    self._acks.append(msg)

    def _vehicle_now_locked(self, wall_s: float) -> float | None:
        if not self.positions:
            return None
        last = self.positions[-1]
        return last.vehicle_s + (wall_s - last.wall_s)

    def vehicle_now_s(self) -> float | None:
        """The vehicle's clock now: the newest LOCAL_POSITION_NED's time_boot_ms plus the time since it arrived."""
        with self._lock:
            return self._vehicle_now_locked(time.time())

    @property
    def mode(self) -> str | None:
        with self._lock:
            return self.heartbeats[-1].mode if self.heartbeats else None

    @property
    def armed(self) -> bool:
        with self._lock:
            return bool(self.heartbeats) and self.heartbeats[-1].armed

    def latest_position(self) -> PositionSample | None:
        with self._lock:
            return self.positions[-1] if self.positions else None

    def wait(self, predicate, timeout_s: float, what: str, period_s: float = 0.02) -> float:
        """Poll ``predicate()`` until true; returns the wall time it became true (AssertionError on timeout)."""
        deadline = time.time() + timeout_s
        while not predicate():
            if time.time() > deadline:
                raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} "
                                     f"(mode {self.mode}, armed {self.armed}, modes seen {self.mode_sequence()})")
            time.sleep(period_s)
        return time.time()

    def mode_sequence(self, since_wall_s: float = 0.0) -> list[str]:
        """Heartbeat modes (armed ones plain, disarmed ones with ``/disarmed``), consecutive repeats merged."""
        out: list[str] = []
        with self._lock:
            for hb in self.heartbeats:
                if hb.wall_s < since_wall_s:
                    continue
                name = hb.mode if hb.armed else f"{hb.mode}/disarmed"
                if not out or out[-1] != name:
                    out.append(name)
        return out

    # --- sending ----------------------------------------------------------------------------
    def _periodic(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.time()
            with self._send_lock:
                if now >= next_hb:
                    self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, active
                    next_hb = now + 1.0
                if self._setpoint is not None and self.target_system is not None:
                    self._send_setpoint_locked(*self._setpoint)
            self._stop.wait(0.05)

    def _send_setpoint_locked(self, vn: float, ve: float, vd: float, yaw_rad: float) -> None:
        mask = 0b0000_1001_1100_0111  # ignore position, acceleration, yaw rate: velocity + yaw
        self.conn.mav.set_position_target_local_ned_send(
            0, self.target_system, 1, 1, mask, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, yaw_rad, 0.0)
        self.setpoints_sent.append((time.time(), self.vehicle_now_s()))

    def send_setpoint(self, vn: float, ve: float, vd: float, yaw_rad: float) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (velocity + yaw) now."""
        with self._send_lock:
            self._send_setpoint_locked(vn, ve, vd, yaw_rad)

    def stream(self, setpoint: tuple[float, float, float, float] | None) -> None:
        """Stream ``(vn, ve, vd, yaw_rad)`` at 20 Hz from now on (None: stop streaming)."""
        with self._send_lock:
            self._setpoint = setpoint
            if setpoint is not None:
                self._send_setpoint_locked(*setpoint)

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> int:
        """COMMAND_LONG to the autopilot; returns the MAV_RESULT of its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        with self._lock:
            self._acks.clear()
        with self._send_lock:
            self.conn.mav.command_long_send(self.target_system, 1, command, 0, *p)
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            with self._lock:
                for ack in list(self._acks):
                    if ack.command == command and ack.result != 5:  # 5: IN_PROGRESS
                        return int(ack.result)
            time.sleep(0.01)
        raise AssertionError(f"no COMMAND_ACK for command {command} within {timeout_s} s")

    def set_mode(self, name: str) -> int:
        main, sub = MODES[name]
        return self.command(176, 1.0, float(main), float(sub))  # MAV_CMD_DO_SET_MODE, custom mode enabled

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.conn.close()

    def __enter__(self) -> "MavlinkClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
