"""How the emulator logs the commands it refuses: a client probing for what it lacks does not fill the log."""

from __future__ import annotations

import logging

# Imported here: the MAVLink server sets MAVLINK20 in os.environ on import (pymavlink's switch), which
# the global-state guard forbids inside a test.
from sim_bridge.emulator.mavlink_server import MavlinkServer, mavlink
from sim_bridge.emulator.vehicle import Vehicle

LOGGER = "sim_bridge.emulator.mavlink_server"


def _commands(*commands):
    """COMMAND_LONG messages as the server receives them (packed by a client, parsed back)."""
    client = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    parser = mavlink.MAVLink(None)
    out = []
    for command, param1 in commands:
        packed = client.command_long_encode(1, 1, command, 0, param1, 0, 0, 0, 0, 0, 0).pack(client)
        out.append(parser.parse_char(packed))
    return out


def _refusals(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and "->" in r.getMessage()]


def test_repeated_gimbal_probes_are_logged_once_and_counted(caplog):
    """MAVSDK asks a vehicle without a gimbal for GIMBAL_MANAGER_INFORMATION (message 280) again and again:
    the first answer is logged, the other 24 counted; another unsupported command still shows, once."""
    server = MavlinkServer(Vehicle(), "udpout://127.0.0.1:9")  # never started: no socket, nothing sent
    probe = (mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION))
    with caplog.at_level(logging.INFO, logger=LOGGER):
        for msg in _commands(*[probe] * 25, (31337, 0.0), probe, (31337, 0.0)):
            server._handle(msg)
    lines = _refusals(caplog)
    assert sum("command 512 -> UNSUPPORTED (message 280 not available)" in line for line in lines) == 1, lines
    assert sum("command 31337 -> UNSUPPORTED (command 31337 not emulated)" in line for line in lines) == 1, lines
    assert len(lines) == 2
    assert server.unsupported_answers() == [(512, "message 280 not available", 26), (31337, "command 31337 not emulated", 2)]


def test_a_denied_command_is_logged_every_time(caplog):
    """Only UNSUPPORTED answers are folded: a refusal the pilot must see (arming denied) is logged each time."""
    server = MavlinkServer(Vehicle(), "udpout://127.0.0.1:9")
    arm = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)  # the vehicle is not ready to arm yet
    with caplog.at_level(logging.INFO, logger=LOGGER):
        for msg in _commands(arm, arm, arm):
            server._handle(msg)
    lines = _refusals(caplog)
    assert len(lines) == 3 and all("command 400 -> DENIED" in line for line in lines), lines
    assert server.unsupported_answers() == []
