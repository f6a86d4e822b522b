"""Vehicle and controller parameters of the emulated PX4 quadrotor, in plain data.

Two kinds of parameters live here:

* :class:`AirframeParams`: the physical vehicle (PX4's SIH quadrotor ``sihsim_quadx``) and the
  emulator's own timing constants. SI units, named in the field names.
* :data:`PX4_PARAMETERS`: the PX4 parameters a MAVLink client may read or write (names, MAVLink
  types, defaults and ranges exactly as PX4 spells them). :class:`ControllerParams` is the
  typed, SI view of that table the controllers use; :func:`controller_params` builds it from the
  live table, so a PARAM_SET of ``MPC_XY_VEL_MAX`` changes the flight at once, as on PX4.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class AirframeParams:
    """The airframe and the emulator's timing. Defaults: PX4 SIH quadrotor, calibrated to PX4 SITL.

    The physical values are SIH's defaults (``SIH_MASS`` 1 kg, ``SIH_T_MAX`` 5 N per rotor,
    ``SIH_KDV`` 1 N per m/s, ``SIH_T_TAU`` 0.05 s motor lag). The two paths from a velocity
    setpoint to an acceleration have different latencies on PX4, as its ULogs show: the
    vertical one only goes through the motors (collective thrust, ``SIH_T_TAU``), the
    horizontal one must first tilt the airframe through the attitude and rate loops
    (``MC_ROLL_P`` 4, rate PID, rotor torques, inertia), which the tilt lag and the longer
    horizontal delay stand for. Those two are not PX4 parameters; they were fitted to the
    PX4 SITL logs (see docs/emulator.md).
    """

    mass_kg: float = 1.0
    rotor_count: int = 4
    max_thrust_per_rotor_n: float = 5.0
    linear_drag_n_per_m_s: float = 1.0
    """SIH_KDV: drag force = -linear_drag * (velocity - wind)."""
    tilt_time_constant_s: float = 0.12
    """First-order lag of the thrust axis behind the controller's attitude setpoint."""
    thrust_time_constant_s: float = 0.05
    """First-order lag of the collective thrust (motor spin-up): SIH_T_TAU."""
    yaw_rate_time_constant_s: float = 0.05
    """First-order lag of the yaw rate behind the attitude controller's yaw-rate setpoint."""
    command_delay_s: float = 0.1
    """Latency from a setpoint's arrival to the horizontal response (and yaw): uORB, the 50 Hz
    position loop and the dead time of the attitude/rate cascade before the airframe tilts."""
    vertical_command_delay_s: float = 0.02
    """Latency from a setpoint's arrival to the collective thrust: uORB and the 50 Hz position
    loop only (PX4's thrust setpoint moves within one loop period of the new setpoint)."""
    velocity_derivative_cutoff_hz: float = 5.0
    """MPC_VELD_LP: low-pass on the velocity derivative used by the D term."""
    ground_down_m: float = 0.0
    """Down coordinate of the ground plane (NED); the vehicle cannot go below it."""

    def __post_init__(self) -> None:
        for name in (
            "mass_kg",
            "max_thrust_per_rotor_n",
            "tilt_time_constant_s",
            "thrust_time_constant_s",
            "yaw_rate_time_constant_s",
            "velocity_derivative_cutoff_hz",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"AirframeParams.{name} must be finite and > 0, got {value!r}")
        if self.rotor_count < 1:
            raise ValueError(f"AirframeParams.rotor_count must be >= 1, got {self.rotor_count!r}")
        for name in ("linear_drag_n_per_m_s", "command_delay_s", "vertical_command_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"AirframeParams.{name} must be finite and >= 0, got {value!r}")
        if not math.isfinite(self.ground_down_m):
            raise ValueError("AirframeParams.ground_down_m must be finite")

    @property
    def max_thrust_n(self) -> float:
        return self.rotor_count * self.max_thrust_per_rotor_n

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust (0..1) that balances gravity: PX4's converged hover-thrust estimate."""
        return self.mass_kg * GRAVITY_M_S2 / self.max_thrust_n


ParamType = Literal["INT32", "REAL32"]


@dataclass(frozen=True)
class Px4Param:
    """One PX4 parameter: its name, MAVLink type, default, allowed range and unit."""

    name: str
    type: ParamType
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str

    def check(self, value: float) -> float:
        """The value as PX4 would store it (ints rounded); raises ValueError naming the parameter."""
        if not math.isfinite(value):
            raise ValueError(f"{self.name}: value must be finite, got {value!r}")
        if self.type == "INT32":
            if value != int(value):
                raise ValueError(f"{self.name}: INT32 parameter, got non-integer {value!r}")
            value = float(int(value))
        if not (self.minimum <= value <= self.maximum):
            raise ValueError(f"{self.name}: {value!r} outside [{self.minimum}, {self.maximum}] {self.unit}")
        return value


def _p(name, type_, default, lo, hi, unit, description) -> Px4Param:
    return Px4Param(name, type_, float(default), float(lo), float(hi), unit, description)


PX4_PARAMETERS: dict[str, Px4Param] = {
    p.name: p
    for p in (
        _p("COM_OF_LOSS_T", "REAL32", 1.0, 0.0, 60.0, "s", "offboard setpoint timeout before the failsafe"),
        _p("COM_OBL_RC_ACT", "INT32", 0, 0, 7, "enum",
           "offboard-loss action with RC: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
        _p("COM_DISARM_LAND", "REAL32", 2.0, -1.0, 20.0, "s", "auto-disarm delay after landing (<0: off)"),
        _p("COM_DISARM_PRFLT", "REAL32", 10.0, -1.0, 20.0, "s", "auto-disarm delay when armed but never took off (<0: off)"),
        _p("MIS_TAKEOFF_ALT", "REAL32", 2.5, 0.0, 100.0, "m", "takeoff altitude above home"),
        _p("RTL_RETURN_ALT", "REAL32", 60.0, 0.0, 150.0, "m", "return altitude above home"),
        _p("RTL_DESCEND_ALT", "REAL32", 30.0, 2.0, 100.0, "m", "altitude above home to descend to before landing"),
        _p("RTL_LAND_DELAY", "REAL32", 0.0, -1.0, 300.0, "s", "hover time above home before landing (<0: stay)"),
        _p("MPC_XY_VEL_P_ACC", "REAL32", 1.8, 1.2, 5.0, "1/s", "horizontal velocity P gain"),
        _p("MPC_XY_VEL_I_ACC", "REAL32", 0.4, 0.0, 60.0, "1/s^2", "horizontal velocity I gain"),
        _p("MPC_XY_VEL_D_ACC", "REAL32", 0.2, 0.0, 2.0, "-", "horizontal velocity D gain"),
        _p("MPC_Z_VEL_P_ACC", "REAL32", 4.0, 2.0, 15.0, "1/s", "vertical velocity P gain"),
        _p("MPC_Z_VEL_I_ACC", "REAL32", 2.0, 0.2, 3.0, "1/s^2", "vertical velocity I gain"),
        _p("MPC_Z_VEL_D_ACC", "REAL32", 0.0, 0.0, 2.0, "-", "vertical velocity D gain"),
        _p("MPC_XY_P", "REAL32", 0.95, 0.0, 2.0, "1/s", "horizontal position P gain"),
        _p("MPC_Z_P", "REAL32", 1.0, 0.1, 1.5, "1/s", "vertical position P gain"),
        _p("MPC_XY_VEL_MAX", "REAL32", 12.0, 0.0, 20.0, "m/s", "maximum horizontal velocity"),
        _p("MPC_XY_CRUISE", "REAL32", 5.0, 3.0, 20.0, "m/s", "horizontal speed in auto modes (Hold, Return)"),
        _p("MPC_Z_VEL_MAX_UP", "REAL32", 3.0, 0.5, 8.0, "m/s", "maximum ascent velocity"),
        _p("MPC_Z_VEL_MAX_DN", "REAL32", 1.5, 0.5, 4.0, "m/s", "maximum descent velocity"),
        _p("MPC_Z_V_AUTO_UP", "REAL32", 3.0, 0.5, 8.0, "m/s", "ascent velocity in auto modes"),
        _p("MPC_Z_V_AUTO_DN", "REAL32", 1.5, 0.5, 4.0, "m/s", "descent velocity in auto modes"),
        _p("MPC_TKO_SPEED", "REAL32", 1.5, 1.0, 5.0, "m/s", "takeoff climb rate"),
        _p("MPC_LAND_SPEED", "REAL32", 0.7, 0.6, 4.0, "m/s", "landing descent rate"),
        _p("MPC_ACC_HOR", "REAL32", 3.0, 2.0, 15.0, "m/s^2", "horizontal acceleration in auto modes"),
        _p("MPC_ACC_UP_MAX", "REAL32", 4.0, 2.0, 15.0, "m/s^2", "maximum upward acceleration in auto modes"),
        _p("MPC_ACC_DOWN_MAX", "REAL32", 3.0, 2.0, 15.0, "m/s^2", "maximum downward acceleration in auto modes"),
        _p("MPC_TILTMAX_AIR", "REAL32", 45.0, 20.0, 89.0, "deg", "maximum tilt in the air"),
        _p("MPC_THR_MIN", "REAL32", 0.12, 0.05, 0.5, "norm", "minimum collective thrust in the air"),
        _p("MPC_THR_MAX", "REAL32", 1.0, 0.0, 1.0, "norm", "maximum collective thrust"),
        _p("MPC_THR_XY_MARG", "REAL32", 0.3, 0.0, 0.5, "norm", "horizontal thrust margin kept when vertical thrust saturates"),
        _p("MPC_SPOOLUP_TIME", "REAL32", 1.0, 0.0, 30.0, "s", "motor spool-up time after arming before takeoff"),
        _p("MPC_YAWRAUTO_MAX", "REAL32", 60.0, 5.0, 360.0, "deg/s", "yaw rate limit in auto modes"),
        _p("MC_YAW_P", "REAL32", 2.8, 0.0, 5.0, "1/s", "yaw attitude P gain"),
        _p("MC_YAWRATE_MAX", "REAL32", 200.0, 0.0, 1800.0, "deg/s", "maximum yaw rate"),
        _p("NAV_ACC_RAD", "REAL32", 2.0, 0.05, 200.0, "m", "acceptance radius of auto waypoints (home in Return)"),
    )
}
"""The PX4 parameters the emulator serves, by name (order = PARAM_VALUE index order)."""


def default_parameter_values() -> dict[str, float]:
    """A fresh ``{name: default}`` table of :data:`PX4_PARAMETERS`."""
    return {name: p.default for name, p in PX4_PARAMETERS.items()}


@dataclass(frozen=True)
class ControllerParams:
    """The PX4 controller parameters in SI units (angles in radians, rates in rad/s).

    Field ``xy_vel_p_acc`` is ``MPC_XY_VEL_P_ACC`` and so on; see :data:`PX4_PARAMETERS`.
    """

    xy_vel_p_acc: float = 1.8
    xy_vel_i_acc: float = 0.4
    xy_vel_d_acc: float = 0.2
    z_vel_p_acc: float = 4.0
    z_vel_i_acc: float = 2.0
    z_vel_d_acc: float = 0.0
    xy_p: float = 0.95
    z_p: float = 1.0
    xy_vel_max_m_s: float = 12.0
    xy_cruise_m_s: float = 5.0
    z_vel_max_up_m_s: float = 3.0
    z_vel_max_dn_m_s: float = 1.5
    z_v_auto_up_m_s: float = 3.0
    z_v_auto_dn_m_s: float = 1.5
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.7
    acc_hor_m_s2: float = 3.0
    acc_up_max_m_s2: float = 4.0
    acc_down_max_m_s2: float = 3.0
    tilt_max_rad: float = math.radians(45.0)
    thrust_min: float = 0.12
    thrust_max: float = 1.0
    thrust_xy_margin: float = 0.3
    yaw_p: float = 2.8
    yaw_rate_max_rad_s: float = math.radians(200.0)
    yaw_rate_auto_max_rad_s: float = math.radians(60.0)


def controller_params(values: Mapping[str, float] | None = None) -> ControllerParams:
    """The controller view of a PX4 parameter table (missing names take PX4's defaults)."""
    v = default_parameter_values()
    if values:
        v.update(values)
    return ControllerParams(
        xy_vel_p_acc=v["MPC_XY_VEL_P_ACC"],
        xy_vel_i_acc=v["MPC_XY_VEL_I_ACC"],
        xy_vel_d_acc=v["MPC_XY_VEL_D_ACC"],
        z_vel_p_acc=v["MPC_Z_VEL_P_ACC"],
        z_vel_i_acc=v["MPC_Z_VEL_I_ACC"],
        z_vel_d_acc=v["MPC_Z_VEL_D_ACC"],
        xy_p=v["MPC_XY_P"],
        z_p=v["MPC_Z_P"],
        xy_vel_max_m_s=v["MPC_XY_VEL_MAX"],
        xy_cruise_m_s=v["MPC_XY_CRUISE"],
        z_vel_max_up_m_s=v["MPC_Z_VEL_MAX_UP"],
        z_vel_max_dn_m_s=v["MPC_Z_VEL_MAX_DN"],
        z_v_auto_up_m_s=v["MPC_Z_V_AUTO_UP"],
        z_v_auto_dn_m_s=v["MPC_Z_V_AUTO_DN"],
        takeoff_speed_m_s=v["MPC_TKO_SPEED"],
        land_speed_m_s=v["MPC_LAND_SPEED"],
        acc_hor_m_s2=v["MPC_ACC_HOR"],
        acc_up_max_m_s2=v["MPC_ACC_UP_MAX"],
        acc_down_max_m_s2=v["MPC_ACC_DOWN_MAX"],
        tilt_max_rad=math.radians(v["MPC_TILTMAX_AIR"]),
        thrust_min=v["MPC_THR_MIN"],
        thrust_max=v["MPC_THR_MAX"],
        thrust_xy_margin=v["MPC_THR_XY_MARG"],
        yaw_p=v["MC_YAW_P"],
        yaw_rate_max_rad_s=math.radians(v["MC_YAWRATE_MAX"]),
        yaw_rate_auto_max_rad_s=math.radians(v["MPC_YAWRAUTO_MAX"]),
    )
