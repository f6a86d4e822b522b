"""PX4-dialect vehicle emulator: quadrotor dynamics, PX4 flight-mode logic, a MAVLink 2 UDP server.

Layers, each usable without the next:

* :mod:`~sim_bridge.emulator.dynamics` (+ :mod:`~sim_bridge.emulator.params`): pure, batched
  quadrotor + PX4 velocity-controller step.
* :mod:`~sim_bridge.emulator.vehicle`: PX4 modes, offboard rules, failsafes; ``Vehicle.step(dt_s)``
  for lockstep use in-process (no sockets).
* :mod:`~sim_bridge.emulator.mavlink_server`: ``MavlinkServer(vehicle, "udpout://HOST:PORT")``,
  what MAVSDK needs to take it for PX4 SITL.
"""

from sim_bridge.emulator.params import PX4_PARAMETERS, AirframeParams, ControllerParams, controller_params
from sim_bridge.emulator.vehicle import (
    HOLD,
    LAND,
    OFFBOARD,
    POSCTL,
    RTL,
    TAKEOFF,
    CommandResult,
    FlightMode,
    LandedState,
    OffboardSetpoint,
    Result,
    Vehicle,
    VehicleConfig,
    VehicleSnapshot,
)

__all__ = [
    "PX4_PARAMETERS", "AirframeParams", "ControllerParams", "controller_params",
    "HOLD", "LAND", "OFFBOARD", "POSCTL", "RTL", "TAKEOFF",
    "CommandResult", "FlightMode", "LandedState", "OffboardSetpoint", "Result",
    "Vehicle", "VehicleConfig", "VehicleSnapshot",
]
