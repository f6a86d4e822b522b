"""The emulator's gimbal: the model alone, then the daemon's MAVSDK vehicle link finding and aiming it over loopback UDP."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from tests.support.env import free_udp_port

from service.daemon.vehicle import MavsdkVehicle
from sim_bridge.emulator.gimbal import GimbalLimits, GimbalModel
from sim_bridge.emulator.mavlink_server import MavlinkServer
from sim_bridge.emulator.vehicle import Vehicle, VehicleConfig


def test_gimbal_slews_at_its_rate_and_clamps_to_its_limits():
    model = GimbalModel(GimbalLimits(pitch_min_rad=-1.5, pitch_max_rad=0.5, max_rate_rad_s=1.0))
    assert model.command_pitch(-0.6).accepted
    model.step(0.25)
    assert model.pitch_rad == pytest.approx(-0.25)
    model.step(1.0)
    assert model.pitch_rad == pytest.approx(-0.6)
    model.command_pitch(2.0)
    assert model.target_pitch_rad == 0.5
    assert not model.command_pitch(math.nan).accepted
    assert model.target_pitch_rad == 0.5
    with pytest.raises(ValueError, match="gimbal limits"):
        GimbalLimits(pitch_min_rad=0.2, pitch_max_rad=0.1)


@pytest.mark.network
@pytest.mark.timeout(60)
def test_daemon_vehicle_link_finds_the_gimbal_and_aims_it():
    """MAVSDK's ``System.has_gimbal`` (the gimbal device's heartbeat), the gimbal list (manager
    information) and ``set_angles`` (DO_GIMBAL_MANAGER_PITCHYAW) against the emulator."""
    port = free_udp_port()
    server = MavlinkServer(Vehicle(VehicleConfig(ready_after_s=0.0)), f"udpout://127.0.0.1:{port}", gimbal=GimbalModel())

    async def scenario() -> tuple[bool, list, float]:
        link = MavsdkVehicle(f"udpin://127.0.0.1:{port}", time.monotonic)
        try:
            await link.connect(10.0)
            found = False
            deadline = time.monotonic() + 15.0
            while not found and time.monotonic() < deadline:
                found = await link.has_gimbal()
                if not found:
                    await asyncio.sleep(0.2)
            listed = []
            while found and not listed and time.monotonic() < deadline:  # the list fills on the next heartbeats
                listed = [(g.gimbal_id, g.model_name) for g in (await link.gimbal.gimbal_list()).gimbals]
                await asyncio.sleep(0.2)
            if found:
                await link.set_gimbal_pitch(-0.4)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and abs(server.gimbal_pitch_rad() + 0.4) > 1e-3:
                await asyncio.sleep(0.05)
            return found, listed, server.gimbal_pitch_rad()
        finally:
            await link.close()

    with server:
        found, listed, pitch = asyncio.run(scenario())
    assert found, "MAVSDK did not report the emulator's gimbal"
    assert listed == [(1, "emulated pitch gimbal")]
    assert pitch == pytest.approx(-0.4, abs=1e-3)
    assert server.gimbal.commands >= 1
    assert not server.running


def test_emulator_without_a_gimbal_reports_none():
    server = MavlinkServer(Vehicle(), "udpout://127.0.0.1:9")
    assert server.gimbal_pitch_rad() is None
