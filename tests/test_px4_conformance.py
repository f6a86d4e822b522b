"""One conformance flight, the same test code on the emulator and on the real PX4 SITL.

A raw MAVLink client (``sim_bridge.px4_sitl.MavlinkClient``) arms, takes off, starts OFFBOARD
after a single setpoint (as MAVSDK's own examples do), flies a 3 m/s velocity step, stops
offboard (Hold), starts it again and goes silent (PX4's offboard-loss failsafe), lands and
waits for the disarm, with setpoints streaming again on the ground as a client that never
stopped them would. The mode sequence and the timings must fall in bands that contain what
PX4 was measured to do (../shared/px4_sitl/README.md): the emulator passes as PX4 does.

Dynamics are timed on the vehicle's own clock (``time_boot_ms``; PX4's lockstep clock runs at
0.7-1.0x on a loaded machine); what a user sees through the 1 Hz heartbeat on the wall clock.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from sim_bridge.px4_sitl import MavlinkClient
from tests.support.env import free_udp_port
from tests.support.px4 import px4_factory  # noqa: F401  (fixture)

pytestmark = [pytest.mark.slow, pytest.mark.network]

MAV_CMD_ARM = 400
MAV_CMD_TAKEOFF = 22
MAV_CMD_LAND = 21
ACCEPTED = 0
STEP_M_S = 3.0

# Bands (PX4's measured figures in brackets, README of ../shared/px4_sitl and docs/emulator.md).
TAKEOFF_VEHICLE_S = (4.0, 16.0)     # arm command -> 95 % of MIS_TAKEOFF_ALT, vehicle clock [6.7-12 s wall; 12.0 here]
STEP_63_S = (0.75, 1.45)            # 63 % of the 3 m/s step [0.90-1.24 s PX4 time]
STEP_AT_5_S = (2.1, 2.9)            # speed 5 s into the step [2.27-2.56 m/s]
LOSS_VEHICLE_S = (0.95, 1.25)       # last setpoint -> failsafe, vehicle clock [1.04-1.08 s in PX4's log]
LOSS_SEEN_WALL_S = (0.9, 3.2)       # last setpoint -> a heartbeat shows Return [1.0-2.7 s]


@dataclass
class Vehicle:
    kind: str
    port: int
    px4: object | None = None
    server: object | None = None


@pytest.fixture(params=["emulator", pytest.param("px4", marks=pytest.mark.px4)])
def vehicle(request, px4_factory):  # noqa: F811
    if request.param == "px4":
        sitl = px4_factory()
        yield Vehicle("px4", sitl.api_port, px4=sitl)
        return
    from sim_bridge.emulator import Vehicle as Emulated, VehicleConfig
    from sim_bridge.emulator.mavlink_server import MavlinkServer

    port = free_udp_port()
    with MavlinkServer(Emulated(VehicleConfig(seed=1)), f"udpout://127.0.0.1:{port}") as server:
        yield Vehicle("emulator", port, server=server)


def _speed_north_after(samples, t0_s: float) -> list[tuple[float, float]]:
    return [(s.vehicle_s - t0_s, s.velocity_ned_m_s[0]) for s in samples if s.vehicle_s >= t0_s]


def _first_crossing(series, level: float) -> float:
    for t, v in series:
        if v >= level:
            return t
    return math.inf


def _transition_bracket(client: MavlinkClient, after_wall_s: float, mode: str) -> tuple[float, float, float]:
    """(vehicle time of the last heartbeat before ``mode``, of the first with it, wall time of the first)."""
    before = first = None
    for hb in client.heartbeats:
        if hb.wall_s < after_wall_s:
            continue
        if hb.mode == mode:
            first = hb
            break
        before = hb
    assert first is not None and before is not None, client.mode_sequence(after_wall_s)
    return before.vehicle_s, first.vehicle_s, first.wall_s


def fly_conformance(client: MavlinkClient) -> dict:
    """The scenario; returns what was measured (asserting only what the next step needs)."""
    out: dict = {}
    client.wait(lambda: client.target_system is not None and client.latest_position() is not None, 30.0, "the vehicle")
    deadline = time.time() + 40.0
    while client.command(MAV_CMD_ARM, 1.0) != ACCEPTED:  # PX4 refuses until EKF2 has aligned (5-10 s)
        assert time.time() < deadline, "the vehicle never accepted the arm command"
        time.sleep(1.0)
    t_arm = client.vehicle_now_s()
    ground_d = client.latest_position().position_ned_m[2]
    assert client.command(MAV_CMD_TAKEOFF, -1.0, 0, 0, math.nan, math.nan, math.nan, math.nan) == ACCEPTED
    client.wait(lambda: ground_d - client.latest_position().position_ned_m[2] >= 0.95 * 2.5, 40.0, "the take-off")
    out["takeoff_vehicle_s"] = client.latest_position().vehicle_s - t_arm
    client.wait(lambda: client.mode == "AUTO.LOITER", 20.0, "Hold after the take-off")

    # OFFBOARD after a single setpoint: PX4 wants its last setpoint younger than COM_OF_LOSS_T.
    yaw = 0.0
    client.send_setpoint(0.0, 0.0, 0.0, yaw)
    out["offboard_single_setpoint"] = client.set_mode("OFFBOARD")
    assert out["offboard_single_setpoint"] == ACCEPTED, "OFFBOARD refused after a single setpoint"
    client.stream((0.0, 0.0, 0.0, yaw))
    client.wait(lambda: client.mode == "OFFBOARD", 5.0, "OFFBOARD in the heartbeat")
    time.sleep(2.0)

    t_step = client.vehicle_now_s()
    client.stream((STEP_M_S, 0.0, 0.0, yaw))
    client.wait(lambda: client.latest_position().vehicle_s >= t_step + 5.2, 20.0, "5 s of the step")
    series = _speed_north_after(list(client.positions), t_step)
    out["step_63_s"] = _first_crossing(series, 0.63 * STEP_M_S)
    out["step_at_5_s"] = float(np.interp(5.0, [t for t, _ in series], [v for _, v in series]))
    client.stream((0.0, 0.0, 0.0, yaw))
    client.wait(lambda: client.latest_position().vehicle_s >= t_step + 9.0, 20.0, "the brake")

    out["offboard_stop"] = client.set_mode("HOLD")  # MAVSDK's offboard.stop()
    client.stream(None)
    client.wait(lambda: client.mode == "AUTO.LOITER", 5.0, "Hold after offboard stop")

    client.send_setpoint(0.0, 0.0, 0.0, yaw)
    out["offboard_restart"] = client.set_mode("OFFBOARD")
    client.stream((0.0, 0.0, 0.0, yaw))
    client.wait(lambda: client.mode == "OFFBOARD", 5.0, "OFFBOARD again")
    time.sleep(1.5)
    client.stream(None)
    last_wall, last_vehicle = client.setpoints_sent[-1]
    client.wait(lambda: client.mode == "AUTO.RTL", 10.0, "Return after the offboard loss")
    before_s, first_s, first_wall = _transition_bracket(client, last_wall, "AUTO.RTL")
    out["loss_bracket_vehicle_s"] = (before_s - last_vehicle, first_s - last_vehicle)
    out["loss_seen_wall_s"] = first_wall - last_wall

    out["land"] = client.command(MAV_CMD_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    t_land_wall = time.time()
    client.stream((0.0, 0.0, 0.0, yaw))  # a client that still streams setpoints while it lands
    client.wait(lambda: not client.armed, 60.0, "the disarm after landing")
    t_disarm = time.time()
    time.sleep(2.5)
    out["ground_mode_streaming"] = client.mode
    client.stream(None)
    out["modes"] = client.mode_sequence()
    out["landing_modes"] = client.mode_sequence(t_land_wall)
    out["land_to_disarm_wall_s"] = t_disarm - t_land_wall
    return out


def test_conformance_scenario(vehicle):
    with MavlinkClient(vehicle.port) as client:
        m = fly_conformance(client)
    print(vehicle.kind, m)
    assert m["offboard_stop"] == ACCEPTED and m["offboard_restart"] == ACCEPTED and m["land"] == ACCEPTED, m
    assert TAKEOFF_VEHICLE_S[0] <= m["takeoff_vehicle_s"] <= TAKEOFF_VEHICLE_S[1], m
    assert STEP_63_S[0] <= m["step_63_s"] <= STEP_63_S[1], m
    assert STEP_AT_5_S[0] <= m["step_at_5_s"] <= STEP_AT_5_S[1], m
    # The failsafe's instant lies between the last heartbeat without it and the first with it.
    lo, hi = m["loss_bracket_vehicle_s"]
    assert lo <= LOSS_VEHICLE_S[1] and hi >= LOSS_VEHICLE_S[0] and hi <= LOSS_VEHICLE_S[1] + 1.1, m
    assert LOSS_SEEN_WALL_S[0] <= m["loss_seen_wall_s"] <= LOSS_SEEN_WALL_S[1], m
    expected = ["AUTO.LOITER/disarmed", "AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD", "AUTO.LOITER", "OFFBOARD",
                "AUTO.RTL", "AUTO.LAND", "OFFBOARD/disarmed"]
    modes = list(m["modes"])
    if modes[:2] == ["AUTO.LOITER/disarmed", "AUTO.LOITER"]:
        del modes[1]  # armed in Hold until the take-off command lands: a heartbeat may fall in between
    assert modes == expected, m["modes"]
