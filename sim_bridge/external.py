"""The pose of an external vehicle (real PX4 SITL or a hardware-in-the-loop autopilot), read over MAVLink.

PX4 SITL sends its ground-station stream to UDP 14550 and its offboard/API stream to the
offboard port; the bridge listens on the first (``udpin://0.0.0.0:14550`` by default) while the
daemon flies through the second, so the same daemon is tested against real PX4. The reader is
passive: it never sends anything (a heartbeat from it would make PX4 count a ground station,
whose loss could then trigger PX4's data-link failsafe when the bridge stops).

A thread receives LOCAL_POSITION_NED (position and velocity, NED) and ATTITUDE (yaw) from one
system and keeps the latest :class:`~sim_bridge.world.VehiclePose`, stamped with this machine's
``time.time()`` when the position arrived. Messages with non-finite values are counted and ignored.
The autopilot's HEARTBEAT (PX4 custom mode, armed) is kept too (:meth:`ExternalVehicle.heartbeat`).
:meth:`ExternalVehicle.send_command` is the one way it talks: a test acting as the pilot's ground
station on this link (a mode change from another MAVLink client than the daemon's).
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time

import numpy as np

from sim_bridge.world import VehiclePose

log = logging.getLogger(__name__)

_URL = re.compile(r"^(?P<scheme>udpin|udpout|udp|tcp|tcpin):(?://)?(?P<host>[^:/]+):(?P<port>\d+)$")


class ExternalVehicleError(ValueError):
    """The MAVLink address is malformed or cannot be opened; the message names it."""


def pymavlink_address(url: str) -> str:
    """MAVSDK-style ``udpin://0.0.0.0:14550`` (or pymavlink's ``udpin:0.0.0.0:14550``) as pymavlink's form."""
    match = _URL.match(url.strip()) if isinstance(url, str) else None
    if match is None:
        raise ExternalVehicleError(f"sim.external_mavlink: {url!r} is not like 'udpin://0.0.0.0:14550'")
    port = int(match["port"])
    if not 0 < port < 65536:
        raise ExternalVehicleError(f"sim.external_mavlink: port {port} out of range")
    scheme = {"udp": "udpin", "tcpin": "tcpin"}.get(match["scheme"], match["scheme"])
    return f"{scheme}:{match['host']}:{port}"


class ExternalVehicle:
    """Latest pose of MAVLink system ``system_id`` (None = the first system heard) from ``url``.

    Use as a context manager, or call :meth:`start` and :meth:`stop`. :meth:`latest_pose` is
    thread-safe and returns None until both a position and an attitude have arrived.
    """

    def __init__(self, url: str = "udpin://0.0.0.0:14550", *, system_id: int | None = None) -> None:
        self.url = url
        self.address = pymavlink_address(url)
        self.system_id = system_id
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connection = None
        self._position: tuple[np.ndarray, np.ndarray, float] | None = None
        self._yaw_rad: float | None = None
        self.received = {"LOCAL_POSITION_NED": 0, "ATTITUDE": 0}
        self.rejected = 0
        self.last_boot_ms: int | None = None
        self._heartbeat: tuple[int, bool, float] | None = None

    def start(self) -> "ExternalVehicle":
        from pymavlink import mavutil

        if self._thread is not None:
            return self
        try:
            # No dialect argument: pymavlink would write it into os.environ; its default ("all") has these messages.
            self._connection = mavutil.mavlink_connection(self.address, source_system=255, source_component=190)
        except OSError as exc:
            raise ExternalVehicleError(f"sim.external_mavlink: cannot open {self.url}: {exc}") from None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="external-vehicle", daemon=True)
        self._thread.start()
        log.info("external vehicle: listening for MAVLink on %s", self.url)
        return self

    def _run(self) -> None:
        conn = self._connection
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"], blocking=True, timeout=0.1)
            except Exception:  # noqa: BLE001 - a bad datagram must not end the reader
                log.debug("external vehicle: receive error", exc_info=True)
                continue
            if msg is None:
                continue
            self._handle(msg)

    def _handle(self, msg) -> None:
        sysid = msg.get_srcSystem()
        if self.system_id is None:
            self.system_id = sysid
        if sysid != self.system_id:
            return
        kind = msg.get_type()
        now = time.time()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() == 1:
                with self._lock:
                    self._heartbeat = (int(msg.custom_mode), bool(msg.base_mode & 128), now)
            return
        if kind == "LOCAL_POSITION_NED":
            pos = np.array([msg.x, msg.y, msg.z], dtype=float)
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
                self.rejected += 1
                return
            with self._lock:
                self._position = (pos, vel, now)
                self.received[kind] += 1
                self.last_boot_ms = int(msg.time_boot_ms)
        elif kind == "ATTITUDE":
            if not math.isfinite(msg.yaw):
                self.rejected += 1
                return
            with self._lock:
                self._yaw_rad = float(msg.yaw)
                self.received[kind] += 1

    def latest_pose(self) -> VehiclePose | None:
        with self._lock:
            if self._position is None or self._yaw_rad is None:
                return None
            pos, vel, stamp = self._position
            return VehiclePose(stamp, pos, self._yaw_rad, vel)

    def heartbeat(self) -> tuple[int, bool, float] | None:
        """The autopilot's latest HEARTBEAT: (PX4 ``custom_mode``, armed, arrival ``time.time()``), or None."""
        with self._lock:
            return self._heartbeat

    def send_command(self, command: int, *params: float) -> None:
        """Send a COMMAND_LONG to the vehicle (component 1) from this link, e.g. a pilot's MAV_CMD_DO_SET_MODE.

        PX4 then sends this link's stream to this reader's socket (it already does: the reader
        listens where PX4 sends). Raises ExternalVehicleError before the vehicle has been heard.
        """
        if self._connection is None or self.system_id is None:
            raise ExternalVehicleError(f"sim.external_mavlink: no vehicle heard on {self.url} yet")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._connection.mav.command_long_send(self.system_id, 1, int(command), 0, *p)

    def wait_for_pose(self, timeout_s: float) -> VehiclePose | None:
        """Block until a pose is known (or ``timeout_s`` passes); the pose or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            pose = self.latest_pose()
            if pose is not None:
                return pose
            time.sleep(0.02)
        return self.latest_pose()

    def stop(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        _stop_reader(self)

    def __enter__(self) -> "ExternalVehicle":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _stop_reader(owner) -> None:
    """Stop ``owner``'s reader thread and close its MAVLink connection (idempotent; a close that fails is ignored)."""
    owner._stop.set()
    if owner._thread is not None:
        owner._thread.join(timeout=2.0)
        owner._thread = None
    if owner._connection is not None:
        try:
            owner._connection.close()
        except Exception:  # noqa: BLE001
            pass
        owner._connection = None


class ExternalLink:
    """Several autopilots on one ground-station link: one socket, one :class:`ExternalVehicle` per system id.

    PX4 instances started side by side (``px4-sih start -i K``, system id K + 1) all send their
    ground-station stream to UDP 14550 unless told otherwise; the bridge then reads them all from
    one port and tells them apart by system id. Passive like :class:`ExternalVehicle`.
    """

    def __init__(self, url: str, system_ids) -> None:
        ids = [int(s) for s in system_ids]
        if not ids or len(set(ids)) != len(ids) or not all(1 <= s <= 255 for s in ids):
            raise ExternalVehicleError(f"--system-id: distinct MAVLink system ids in [1, 255] expected, got {ids}")
        self.url = url
        self.address = pymavlink_address(url)
        self.vehicles = [ExternalVehicle(url, system_id=s) for s in ids]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connection = None

    def start(self) -> "ExternalLink":
        from pymavlink import mavutil

        if self._thread is not None:
            return self
        try:
            self._connection = mavutil.mavlink_connection(self.address, source_system=255, source_component=190)
        except OSError as exc:
            raise ExternalVehicleError(f"sim.external_mavlink: cannot open {self.url}: {exc}") from None
        for v in self.vehicles:
            v._connection = self._connection
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="external-link", daemon=True)
        self._thread.start()
        log.info("external vehicles %s: listening for MAVLink on %s", [v.system_id for v in self.vehicles], self.url)
        return self

    def _run(self) -> None:
        conn = self._connection
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"], blocking=True, timeout=0.1)
            except Exception:  # noqa: BLE001 - a bad datagram must not end the reader
                log.debug("external link: receive error", exc_info=True)
                continue
            if msg is not None:
                for v in self.vehicles:
                    v._handle(msg)

    def stop(self) -> None:
        """Stop the thread and close the one socket (idempotent)."""
        for v in self.vehicles:
            v._connection = None
        _stop_reader(self)

    def __enter__(self) -> "ExternalLink":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
