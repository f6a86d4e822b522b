"""The emulator against the real MAVSDK 4.x client (mavsdk.asyncio) over loopback UDP.

Each test starts a fresh emulator (``udpout://127.0.0.1:PORT``, a free port) and a MAVSDK
instance listening there (``udpin://``), and checks both are gone afterwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
import time

import pytest
from tests.support.env import free_udp_port
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.emulator.mavlink_server import MavlinkServer
from sim_bridge.emulator.vehicle import Vehicle, VehicleConfig

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(120)]

TIME_SCALE = 2.0
"""The vehicle runs at twice the wall clock: MAVSDK's 20 Hz setpoints are still 10 Hz of vehicle time."""


def _emulator_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("mavlink-emulator")]


@pytest.fixture
def emulator():
    """A started emulator (fast-boot vehicle, no takeoff wait) on a free port; stopped on teardown."""
    assert not _emulator_threads(), "an emulator from another test is still running"
    port = free_udp_port()
    vehicle = Vehicle(VehicleConfig(ready_after_s=0.5, takeoff_delay_s=0.0, takeoff_ramp_s=1.0))
    server = MavlinkServer(vehicle, f"udpout://127.0.0.1:{port}", time_scale=TIME_SCALE)
    server.start()
    try:
        yield server, port
    finally:
        server.stop()
        assert not server.running
        assert not _emulator_threads()


@contextlib.asynccontextmanager
async def connected(port: int):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    mavsdk = Mavsdk(config)
    try:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the emulator"
        yield system
    finally:
        mavsdk.destroy()


async def wait_until(predicate, timeout_s: float, poll_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if await predicate():
            return True
        await asyncio.sleep(poll_s)
    return False


async def ready_and_airborne(system, altitude_m: float = 2.5):
    telemetry, action = TelemetryAsync(system), ActionAsync(system)
    assert await wait_until(lambda: _healthy(telemetry), 10.0), "never armable with home"
    await action.set_takeoff_altitude(altitude_m)
    await action.arm()
    assert await wait_until(telemetry.armed, 3.0)
    await action.takeoff()
    assert await wait_until(lambda: _mode_is(telemetry, FlightMode.TAKEOFF), 2.0)
    assert await wait_until(lambda: _mode_is(telemetry, FlightMode.HOLD), 15.0), "takeoff did not end in Hold"
    position = (await telemetry.position_velocity_ned()).position
    assert position.down_m == pytest.approx(-altitude_m, abs=0.15)
    return telemetry, action


async def _healthy(telemetry) -> bool:
    h = await telemetry.health()
    return h.is_armable and h.is_home_position_ok and h.is_local_position_ok and h.is_global_position_ok


async def _mode_is(telemetry, mode) -> bool:
    return await telemetry.flight_mode() == mode


async def start_offboard(system, telemetry):
    offboard = OffboardAsync(system)
    await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await offboard.start()  # as MAVSDK's examples do: PX4 takes one setpoint younger than COM_OF_LOSS_T
    assert await wait_until(lambda: _mode_is(telemetry, FlightMode.OFFBOARD), 2.0)
    return offboard


def test_connect_arm_takeoff_offboard_failsafe_return_land(emulator):
    server, port = emulator

    async def flight():
        async with connected(port) as system:
            param = ParamAsync(system)
            await param.set_param_float("RTL_RETURN_ALT", 3.0)
            await param.set_param_float("RTL_DESCEND_ALT", 2.0)
            telemetry, _ = await ready_and_airborne(system, 2.5)
            offboard = await start_offboard(system, telemetry)
            await offboard.set_velocity_ned(VelocityNedYaw(1.5, 0.0, 0.0, 90.0))
            await asyncio.sleep(3.0 / TIME_SCALE)
            pv = await telemetry.position_velocity_ned()
            assert pv.position.north_m > 2.0, "offboard velocity did not move the vehicle north"
            assert pv.velocity.north_m_s > 1.0
            assert abs(pv.position.east_m) < 0.2
            yaw = (await telemetry.attitude_euler()).yaw_deg
            assert yaw == pytest.approx(90.0, abs=5.0)

            texts: list[str] = []

            async def collect():
                async for text in telemetry.subscribe_status_text():
                    texts.append(text.text)

            collector = asyncio.create_task(collect())
            # MAVSDK resends the last setpoint at 20 Hz while offboard is active, so make the
            # setpoints stop as a hung client would: the emulator discards them from now on.
            server.drop_setpoints = True
            assert await wait_until(lambda: _mode_is(telemetry, FlightMode.RETURN_TO_LAUNCH), 3.0), "no failsafe Return"
            failsafe_after_s = server.call(lambda v: v.mode_entered_s - v.last_setpoint_s)
            assert failsafe_after_s == pytest.approx(1.05, abs=0.02)  # COM_OF_LOSS_T + PX4's reaction
            assert server.counters["dropped_setpoints"] > 0
            assert await wait_until(lambda: _landed_and_disarmed(telemetry), 40.0), "Return did not land and disarm"
            home = (await telemetry.home())
            pv = await telemetry.position_velocity_ned()
            assert math.hypot(pv.position.north_m, pv.position.east_m) < 0.6, "did not land at home"
            collector.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await collector
            assert any(t.startswith("Failsafe activated") for t in texts), texts
            assert home.relative_altitude_m == pytest.approx(0.0, abs=0.1)

    asyncio.run(flight())


async def _landed_and_disarmed(telemetry) -> bool:
    return (not await telemetry.armed()) and await telemetry.landed_state() == LandedState.ON_GROUND


def test_offboard_stop_holds_and_land_disarms(emulator):
    server, port = emulator

    async def flight():
        async with connected(port) as system:
            telemetry, action = await ready_and_airborne(system, 2.0)
            offboard = await start_offboard(system, telemetry)
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
            await asyncio.sleep(1.0)
            await offboard.stop()
            assert await wait_until(lambda: _mode_is(telemetry, FlightMode.HOLD), 2.0)
            await asyncio.sleep(2.0)
            v = (await telemetry.position_velocity_ned()).velocity
            assert math.hypot(v.north_m_s, v.east_m_s) < 0.2, "Hold did not stop the vehicle"
            with pytest.raises(ActionError):
                await action.disarm()  # PX4 refuses to disarm in the air
            await action.land()
            assert await wait_until(lambda: _landed_and_disarmed(telemetry), 20.0)

    asyncio.run(flight())


def test_param_round_trip_and_refusals(emulator):
    server, port = emulator

    async def session():
        async with connected(port) as system:
            param, action = ParamAsync(system), ActionAsync(system)
            assert await param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
            assert await param.get_param_float("MPC_XY_VEL_P_ACC") == pytest.approx(1.8)
            assert await param.get_param_int("COM_OBL_RC_ACT") == 0
            await param.set_param_int("COM_OBL_RC_ACT", 5)
            assert await param.get_param_int("COM_OBL_RC_ACT") == 5
            await param.set_param_float("COM_OF_LOSS_T", 2.5)
            assert await param.get_param_float("COM_OF_LOSS_T") == pytest.approx(2.5)
            await action.set_takeoff_altitude(4.0)
            assert await action.get_takeoff_altitude() == pytest.approx(4.0)
            all_params = await param.get_all_params()
            names = {p.name for p in all_params.float_params} | {p.name for p in all_params.int_params}
            assert {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX", "COM_OBL_RC_ACT"} <= names
            with pytest.raises(ActionError):
                await action.takeoff()  # not armed
            assert server.call(lambda v: v.get_param("COM_OBL_RC_ACT")) == 5

    asyncio.run(session())


def test_bad_mavlink_is_ignored(emulator):
    server, port = emulator
    # Talk to the emulator directly with pymavlink, from a socket it answers to.
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(3.0)
    try:
        _, emulator_addr = sock.recvfrom(65535)
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        nan = float("nan")
        sock.sendto(b"\xfd\x09garbage\x00\xff" * 20, emulator_addr)
        sock.sendto(mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1111_1100_0111,
                                                             0, 0, 0, nan, 0.0, 0.0, 0, 0, 0, 0.0, 0).pack(mav), emulator_addr)
        sock.sendto(mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1111_1100_0111,
                                                             0, 0, 0, 1e9, 0.0, 0.0, 0, 0, 0, 0.0, 0).pack(mav), emulator_addr)
        sock.sendto(mav.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav), emulator_addr)
        sock.sendto(mav.command_long_encode(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav), emulator_addr)
        sock.sendto(mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, nan, 6, 0, 0, 0, 0, 0).pack(mav), emulator_addr)
        sock.sendto(mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", nan, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav), emulator_addr)
        sock.sendto(mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav), emulator_addr)
        sock.sendto(mav.system_time_encode(0, 0).pack(mav), emulator_addr)
        acks: dict[int, int] = {}
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and len(acks) < 2:
            data, _ = sock.recvfrom(65535)
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_ACK":
                    acks[msg.command] = msg.result
        assert acks.get(31337) == mavlink.MAV_RESULT_UNSUPPORTED
        assert acks.get(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_DENIED
    finally:
        sock.close()
    time.sleep(0.3)
    assert server.running, "the emulator died on bad input"
    c = server.counters
    assert c["rejected_setpoints"] == 2 and c["setpoints"] == 0
    assert c["wrong_target"] == 1
    assert c["rejected_params"] == 1 and c["unknown_params"] == 1
    assert c["ignored_SYSTEM_TIME"] == 1
    snap = server.snapshot()
    assert not snap.armed
    assert snap.velocity_ned_m_s == (0.0, 0.0, 0.0)
    assert server.call(lambda v: v.get_param("MPC_XY_VEL_MAX")) == 12.0


def test_daemon_vehicle_link_stops_mavsdks_own_setpoint_stream(emulator):
    """MAVSDK re-sends the last offboard setpoint at 20 Hz; ``stop_setpoints`` ends that without a mode change."""
    from service.daemon.envelope import Setpoint
    from service.daemon.vehicle import MavsdkVehicle

    server, port = emulator

    def silent_s() -> float:
        return server.call(lambda v: v.time_s - v.last_setpoint_s)

    async def main():
        link = MavsdkVehicle(f"udpin://127.0.0.1:{port}", time.time)
        try:
            await link.connect(10.0)
            await link.send_setpoint(Setpoint.hover(0.0))
            await asyncio.sleep(0.5)
            assert silent_s() < 0.2, "MAVSDK should keep re-sending the setpoint"
            link.stop_setpoints()
            await asyncio.sleep(1.0)
            assert silent_s() > 1.0, "setpoints still arriving after stop_setpoints"  # 2 s of vehicle time
            await link.send_setpoint(Setpoint.hover(0.0))  # a fresh plugin takes the next one
            await asyncio.sleep(0.3)
            assert silent_s() < 0.2
        finally:
            await link.close()

    asyncio.run(main())
