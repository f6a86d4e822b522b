"""PX4's flight-mode logic around the dynamics, without any I/O.

:class:`Vehicle` is what the MAVLink server serves and what a lockstep simulation steps
in-process: commands (``arm``, ``set_mode``, ``takeoff``, ``land``, ``return_to_launch``,
``set_offboard_setpoint``) return a :class:`CommandResult` instead of raising, because every
one of them becomes a COMMAND_ACK; time only moves in :meth:`Vehicle.step`, so the caller's
clock (wall or lockstep) is the vehicle's clock.

PX4 behaviour reproduced (PX4 parameter names in :mod:`sim_bridge.emulator.params`):

* Modes as PX4 encodes them (``custom_mode = main_mode << 16 | sub_mode << 24``): POSCTL,
  AUTO.TAKEOFF, AUTO.LOITER (Hold), AUTO.RTL, AUTO.LAND, OFFBOARD. Manual modes need an RC
  link (``rc_link``), which SITL lacks.
* OFFBOARD is accepted while the last setpoint is younger than COM_OF_LOSS_T: one setpoint is
  enough (PX4's ``offboardCheck``). In OFFBOARD, no setpoint for COM_OF_LOSS_T (+ PX4's ~50 ms
  reaction) is a failsafe: without RC, Return; with RC, COM_OBL_RC_ACT. "Failsafe activated"
  goes out as a status text.
* The user's intended mode: the last mode a client asked for that one can arm in (Hold,
  Position, OFFBOARD). When the vehicle disarms in a mode one cannot arm in (Land, Return,
  after a landing), it goes back to that mode, as PX4 does: after an offboard flight PX4
  reports OFFBOARD on the ground, setpoints or not (measured on PX4 SITL). Disarmed, no
  offboard loss is acted on.
* Arming needs the pre-flight checks to pass (``ready_after_s`` after boot), the vehicle on
  the ground and a mode that can arm. Home is set at arming. A landed vehicle disarms after
  COM_DISARM_LAND (after a flight) or COM_DISARM_PRFLT (never took off).
* Takeoff to MIS_TAKEOFF_ALT (or the command's altitude) then Hold; Land descends at
  MPC_LAND_SPEED and disarms on touchdown; Return climbs to RTL_RETURN_ALT, flies home at
  MPC_XY_CRUISE, descends to RTL_DESCEND_ALT, waits RTL_LAND_DELAY and lands.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.emulator import guidance
from sim_bridge.emulator.dynamics import (
    GustParams,
    MulticopterState,
    Wind,
    attitude_matrix,
    euler_from_matrix,
    quaternion_from_euler,
    step as dynamics_step,
    wrap_pi,
)
from sim_bridge.emulator.params import (
    GRAVITY_M_S2,
    PX4_PARAMETERS,
    AirframeParams,
    ControllerParams,
    controller_params,
    default_parameter_values,
)

log = logging.getLogger(__name__)


class MainMode(enum.IntEnum):
    """PX4_CUSTOM_MAIN_MODE."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(enum.IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    PRECLAND = 9


@dataclass(frozen=True)
class FlightMode:
    """A PX4 mode: main mode and (for AUTO) sub mode."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT ``custom_mode``: ``main << 16 | sub << 24``."""
        return (self.main << 16) | (self.sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "FlightMode":
        return cls((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        try:
            main = MainMode(self.main).name
        except ValueError:
            return f"UNKNOWN({self.main}.{self.sub})"
        if self.main == MainMode.AUTO:
            try:
                return f"AUTO.{AutoSubMode(self.sub).name}"
            except ValueError:
                return f"AUTO.UNKNOWN({self.sub})"
        return main


HOLD = FlightMode(MainMode.AUTO, AutoSubMode.LOITER)
TAKEOFF = FlightMode(MainMode.AUTO, AutoSubMode.TAKEOFF)
LAND = FlightMode(MainMode.AUTO, AutoSubMode.LAND)
RTL = FlightMode(MainMode.AUTO, AutoSubMode.RTL)
OFFBOARD = FlightMode(MainMode.OFFBOARD)
POSCTL = FlightMode(MainMode.POSCTL)


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(enum.IntEnum):
    """MAV_RESULT values a command can end with."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True)
class CommandResult:
    """The outcome of a command: a MAV_RESULT and, when not accepted, why."""

    result: Result
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == Result.ACCEPTED


ACCEPTED = CommandResult(Result.ACCEPTED)

_MAX_SETPOINT_SPEED_M_S = 50.0
_MAX_SETPOINT_DISTANCE_M = 1.0e5
_MAX_YAW_RATE_RAD_S = 20.0


@dataclass(frozen=True)
class OffboardSetpoint:
    """One SET_POSITION_TARGET_LOCAL_NED, decoded. ``None`` means "ignored" in the type_mask.

    ``position_ned_m`` / ``velocity_ned_m_s``: NED metres, m/s; ``yaw_rad`` in radians,
    ``yaw_rate_rad_s`` rad/s. Construction rejects NaN, infinities and absurd magnitudes
    (ValueError naming the field), so a bad setpoint can never reach the vehicle.
    """

    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None

    def __post_init__(self) -> None:
        for name, limit in (("position_ned_m", _MAX_SETPOINT_DISTANCE_M), ("velocity_ned_m_s", _MAX_SETPOINT_SPEED_M_S)):
            value = getattr(self, name)
            if value is None:
                continue
            value = tuple(float(x) for x in value)
            if len(value) != 3 or not all(math.isfinite(x) for x in value):
                raise ValueError(f"OffboardSetpoint.{name} must be three finite numbers, got {value!r}")
            if max(abs(x) for x in value) > limit:
                raise ValueError(f"OffboardSetpoint.{name} {value!r} exceeds {limit}")
            object.__setattr__(self, name, value)
        if self.yaw_rad is not None and not (math.isfinite(self.yaw_rad) and abs(self.yaw_rad) <= 4 * math.pi):
            raise ValueError(f"OffboardSetpoint.yaw_rad must be finite and within +-4 pi, got {self.yaw_rad!r}")
        if self.yaw_rate_rad_s is not None and not (
            math.isfinite(self.yaw_rate_rad_s) and abs(self.yaw_rate_rad_s) <= _MAX_YAW_RATE_RAD_S
        ):
            raise ValueError(f"OffboardSetpoint.yaw_rate_rad_s must be finite and within +-{_MAX_YAW_RATE_RAD_S}")
        if self.position_ned_m is None and self.velocity_ned_m_s is None:
            raise ValueError("OffboardSetpoint needs a position or a velocity (acceleration/attitude are not supported)")


@dataclass(frozen=True)
class VehicleConfig:
    """Emulator settings that are not PX4 parameters. Units in the names.

    ``origin_*``: geodetic position of the NED origin (GLOBAL_POSITION_INT, HOME_POSITION);
    ``start_position_ned_m`` / ``start_yaw_rad``: where the vehicle boots (on the ground);
    ``ready_after_s``: time after boot until the pre-arm checks pass (EKF ready);
    ``rc_link``: whether an RC link is present (SITL: no); ``physics_dt_s``: the fixed step;
    ``takeoff_ramp_s``: time of the takeoff velocity ramp (PX4's MPC_TKO_RAMP_T);
    ``takeoff_delay_s``: extra time on the ground after the takeoff command beyond
    MPC_SPOOLUP_TIME (PX4: none; its wait before lift-off is the thrust ramp);
    ``land_detect_s``: time on the ground before PX4's land detector says landed;
    ``failsafe_reaction_s``: PX4's extra delay after COM_OF_LOSS_T before it acts.
    """

    airframe: AirframeParams = field(default_factory=AirframeParams)
    origin_lat_deg: float = 47.397742
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0
    start_position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    ready_after_s: float = 1.0
    rc_link: bool = False
    physics_dt_s: float = 0.004
    takeoff_ramp_s: float = 3.0
    takeoff_delay_s: float = 0.0
    land_detect_s: float = 1.5
    failsafe_reaction_s: float = 0.05
    wind: GustParams = field(default_factory=GustParams)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.physics_dt_s) and self.physics_dt_s > 0):
            raise ValueError(f"VehicleConfig.physics_dt_s must be finite and > 0, got {self.physics_dt_s!r}")
        for name in ("ready_after_s", "takeoff_ramp_s", "takeoff_delay_s", "land_detect_s", "failsafe_reaction_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"VehicleConfig.{name} must be finite and >= 0, got {value!r}")
        if not (-90 <= self.origin_lat_deg <= 90 and -180 <= self.origin_lon_deg <= 180 and math.isfinite(self.origin_alt_m)):
            raise ValueError("VehicleConfig.origin_lat_deg/lon_deg/alt_m out of range")
        if len(self.start_position_ned_m) != 3 or not all(math.isfinite(x) for x in self.start_position_ned_m):
            raise ValueError("VehicleConfig.start_position_ned_m must be three finite numbers")


def vehicle_config_from(section: dict) -> VehicleConfig:
    """A :class:`VehicleConfig` from the ``[emulator]`` config table (``config.Config.section("emulator")``)."""
    return VehicleConfig(
        physics_dt_s=float(section["physics_dt_s"]),
        ready_after_s=float(section["ready_after_s"]),
        rc_link=bool(section["rc_link"]),
        origin_lat_deg=float(section["origin_lat_deg"]),
        origin_lon_deg=float(section["origin_lon_deg"]),
        origin_alt_m=float(section["origin_alt_m"]),
        wind=GustParams(tuple(float(x) for x in section["wind_mean_ned_m_s"]), float(section["gust_std_m_s"]),
                        float(section["gust_correlation_s"])),
        seed=int(section["seed"]),
    )


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT to send: MAV_SEVERITY (0 emergency .. 7 debug) and at most 50 characters."""

    severity: int
    text: str


@dataclass(frozen=True)
class VehicleSnapshot:
    """Everything telemetry reports, at ``time_s`` (vehicle clock, seconds since boot).

    Vectors are NED ``(3,)`` floats; angles radians; ``quaternion_wxyz`` (4,).
    ``home_ned_m`` is None until home is set.
    """

    time_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    acceleration_ned_m_s2: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    yaw_rate_rad_s: float
    quaternion_wxyz: tuple[float, float, float, float]
    armed: bool
    armable: bool
    mode: FlightMode
    landed_state: LandedState
    failsafe: bool
    home_ned_m: tuple[float, float, float] | None
    thrust: float


class _RtlPhase(enum.Enum):
    CLIMB = "climb"
    RETURN = "return"
    DESCEND = "descend"
    LOITER = "loiter"
    LAND = "land"


class Vehicle:
    """An emulated PX4 quadrotor. Not thread-safe: the server serialises access with a lock."""

    def __init__(self, config: VehicleConfig = VehicleConfig(), parameters: dict[str, float] | None = None):
        self.config = config
        self.airframe = config.airframe
        self._params = default_parameter_values()
        for name, value in (parameters or {}).items():
            self.set_param(name, value)
        start = np.array(config.start_position_ned_m, dtype=float)
        start[2] = min(start[2], self.airframe.ground_down_m)
        self._state = MulticopterState.at_rest(start, yaw_rad=config.start_yaw_rad, on_ground=start[2] >= self.airframe.ground_down_m)
        self._wind = Wind(config.wind, seed=config.seed)
        self._time_s = 0.0
        self._pending_s = 0.0
        self._armed = False
        self._armed_at_s = 0.0
        self._has_flown = False
        self._mode = HOLD
        self._failsafe = False
        self._home: np.ndarray | None = None
        self._status: deque[StatusText] = deque(maxlen=64)
        self._setpoint: OffboardSetpoint | None = None
        self._last_setpoint_s: float | None = None
        self._intended = HOLD
        self._offboard_yaw_rad = config.start_yaw_rad
        self._target = start.copy()
        self._target_yaw_rad = config.start_yaw_rad
        self._auto_vel_sp = np.zeros(3)
        self._mode_entered_s = 0.0
        self._rtl_phase = _RtlPhase.CLIMB
        self._rtl_phase_s = 0.0
        self._rtl_climb_d = 0.0
        self._rtl_xy = np.zeros(2)
        self._ground_since_s: float | None = 0.0
        self._landed = True
        self._delay_xy_steps = int(round(self.airframe.command_delay_s / config.physics_dt_s))
        self._delay_z_steps = int(round(self.airframe.vertical_command_delay_s / config.physics_dt_s))
        n_delay = max(self._delay_xy_steps, self._delay_z_steps) + 1
        self._delay: deque[tuple[np.ndarray, float]] = deque([(np.zeros(3), config.start_yaw_rad)] * n_delay, maxlen=n_delay)

    # ---------------------------------------------------------------- parameters
    @property
    def parameters(self) -> dict[str, float]:
        """A copy of the PX4 parameter table ``{name: value}``."""
        return dict(self._params)

    def get_param(self, name: str) -> float:
        if name not in PX4_PARAMETERS:
            raise KeyError(f"unknown PX4 parameter {name!r}")
        return self._params[name]

    def set_param(self, name: str, value: float) -> float:
        """Set a PX4 parameter; returns the stored value. KeyError / ValueError name the parameter."""
        if name not in PX4_PARAMETERS:
            raise KeyError(f"unknown PX4 parameter {name!r}")
        stored = PX4_PARAMETERS[name].check(float(value))
        self._params[name] = stored
        self._ctrl_cache = None
        return stored

    @property
    def controller(self) -> ControllerParams:
        if getattr(self, "_ctrl_cache", None) is None:
            self._ctrl_cache = controller_params(self._params)
        return self._ctrl_cache

    # ---------------------------------------------------------------- state
    @property
    def time_s(self) -> float:
        return self._time_s

    @property
    def mode(self) -> FlightMode:
        return self._mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def state(self) -> MulticopterState:
        return self._state

    @property
    def mode_entered_s(self) -> float:
        """Vehicle time at which the current mode was entered."""
        return self._mode_entered_s

    @property
    def last_setpoint_s(self) -> float | None:
        """Vehicle time of the last accepted offboard setpoint (None before the first)."""
        return self._last_setpoint_s

    @property
    def home_ned_m(self) -> np.ndarray | None:
        return None if self._home is None else self._home.copy()

    @property
    def ready(self) -> bool:
        return self._time_s >= self.config.ready_after_s

    @property
    def armable(self) -> bool:
        """PX4's pre-arm checks: estimator ready and not in a failsafe."""
        return self.ready and not self._failsafe

    def offboard_signal_ok(self) -> bool:
        """PX4's offboard check: the last setpoint is younger than COM_OF_LOSS_T (one is enough)."""
        if self._last_setpoint_s is None:
            return False
        return self._time_s - self._last_setpoint_s <= self._params["COM_OF_LOSS_T"]

    def drain_status_texts(self) -> list[StatusText]:
        """Status texts raised since the last call, oldest first."""
        out = list(self._status)
        self._status.clear()
        return out

    def _say(self, severity: int, text: str) -> None:
        log.info("vehicle: %s", text)
        self._status.append(StatusText(severity, text[:50]))

    def landed_state(self) -> LandedState:
        if self._landed:
            return LandedState.ON_GROUND
        if self._mode == TAKEOFF:
            return LandedState.TAKEOFF
        if self._mode == LAND or (self._mode == RTL and self._rtl_phase == _RtlPhase.LAND):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def snapshot(self) -> VehicleSnapshot:
        s = self._state
        rot = attitude_matrix(s.body_z_ned, s.yaw_rad)
        roll, pitch, yaw = (float(x) for x in euler_from_matrix(rot))
        q = quaternion_from_euler(roll, pitch, yaw)
        return VehicleSnapshot(
            time_s=self._time_s,
            position_ned_m=tuple(float(x) for x in s.position_ned_m),
            velocity_ned_m_s=tuple(float(x) for x in s.velocity_ned_m_s),
            acceleration_ned_m_s2=tuple(float(x) for x in s.acceleration_ned_m_s2),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            yaw_rate_rad_s=float(s.yaw_rate_rad_s),
            quaternion_wxyz=tuple(float(x) for x in q),
            armed=self._armed,
            armable=self.armable,
            mode=self._mode,
            landed_state=self.landed_state(),
            failsafe=self._failsafe,
            home_ned_m=None if self._home is None else tuple(float(x) for x in self._home),
            thrust=float(s.collective_thrust),
        )

    # ---------------------------------------------------------------- commands
    def arm(self, force: bool = False) -> CommandResult:
        if self._armed:
            return ACCEPTED
        if not force:
            if not self.armable:
                self._say(4, "Arming denied: pre-flight checks failing")
                return CommandResult(Result.DENIED, "pre-flight checks failing")
            if not self._landed:
                return CommandResult(Result.DENIED, "not landed")
            if self._mode in (RTL, LAND) or self._mode.main in (MainMode.MANUAL, MainMode.ALTCTL, MainMode.STABILIZED, MainMode.ACRO):
                return CommandResult(Result.DENIED, f"cannot arm in {self._mode.name}")
            if self._mode == OFFBOARD and not self.offboard_signal_ok():
                return CommandResult(Result.DENIED, "offboard signal lost")
        self._armed = True
        self._armed_at_s = self._time_s
        self._has_flown = False
        self._home = np.array(self._state.position_ned_m, dtype=float)
        self._target = self._home.copy()
        self._target_yaw_rad = float(self._state.yaw_rad)
        self._say(6, "Armed by external command")
        return ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self._armed:
            return ACCEPTED
        if not self._landed and not force:
            self._say(4, "Disarming denied: not landed")
            return CommandResult(Result.DENIED, "not landed")
        self._disarm("Disarmed by external command")
        return ACCEPTED

    def _disarm(self, text: str) -> None:
        self._armed = False
        self._failsafe = False
        self._say(6, text)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """Switch to a PX4 mode (DO_SET_MODE / user intention)."""
        if mode == self._mode and not self._failsafe:
            if mode in (HOLD, POSCTL, OFFBOARD):
                self._intended = mode
            return ACCEPTED
        if mode == OFFBOARD:
            if not self.offboard_signal_ok():
                return CommandResult(Result.DENIED, "no offboard setpoint within COM_OF_LOSS_T")
            self._enter(OFFBOARD)
            self._intended = OFFBOARD
            self._offboard_yaw_rad = float(self._state.yaw_rad)
            return ACCEPTED
        if mode == HOLD:
            self._enter(HOLD)
            self._intended = HOLD
            return ACCEPTED
        if mode == POSCTL:
            if not self.config.rc_link:
                return CommandResult(Result.DENIED, "no RC link: Position mode needs manual control")
            self._enter(POSCTL)
            self._intended = POSCTL
            return ACCEPTED
        if mode == TAKEOFF:
            return self.takeoff()
        if mode == LAND:
            return self.land()
        if mode == RTL:
            return self.return_to_launch()
        if mode.main in (MainMode.MANUAL, MainMode.ALTCTL, MainMode.STABILIZED, MainMode.ACRO):
            if not self.config.rc_link:
                return CommandResult(Result.DENIED, f"no RC link: {mode.name} needs manual control")
            return CommandResult(Result.UNSUPPORTED, f"{mode.name} is not emulated")
        if mode == FlightMode(MainMode.AUTO, AutoSubMode.MISSION):
            return CommandResult(Result.DENIED, "no mission uploaded")
        return CommandResult(Result.UNSUPPORTED, f"mode {mode.name} is not emulated")

    def takeoff(self, altitude_above_home_m: float | None = None) -> CommandResult:
        if not self._armed:
            return CommandResult(Result.DENIED, "takeoff needs an armed vehicle")
        if altitude_above_home_m is None:
            altitude_above_home_m = self._params["MIS_TAKEOFF_ALT"]
        if not (math.isfinite(altitude_above_home_m) and 0.0 < altitude_above_home_m <= 1000.0):
            return CommandResult(Result.DENIED, f"takeoff altitude {altitude_above_home_m!r} m out of range")
        home = self._home if self._home is not None else np.array(self._state.position_ned_m)
        self._enter(TAKEOFF)
        p = np.array(self._state.position_ned_m)
        self._target = np.array([p[0], p[1], home[2] - altitude_above_home_m])
        self._say(6, f"Takeoff to {altitude_above_home_m:.1f} m above home")
        return ACCEPTED

    def land(self) -> CommandResult:
        if not self._armed:
            return CommandResult(Result.DENIED, "land needs an armed vehicle")
        self._enter(LAND)
        self._target = np.array(self._state.position_ned_m)
        return ACCEPTED

    def return_to_launch(self) -> CommandResult:
        if not self._armed:
            return CommandResult(Result.DENIED, "return needs an armed vehicle")
        if self._home is None:
            return CommandResult(Result.DENIED, "no home position")
        self._enter(RTL)
        p = np.array(self._state.position_ned_m)
        self._rtl_climb_d = min(p[2], self._home[2] - self._params["RTL_RETURN_ALT"])
        self._rtl_xy = p[:2].copy()
        self._set_rtl_phase(_RtlPhase.CLIMB)
        return ACCEPTED

    def set_offboard_setpoint(self, setpoint: OffboardSetpoint) -> CommandResult:
        """Record a setpoint arriving now (it keeps the offboard signal alive and, in OFFBOARD, flies)."""
        if not isinstance(setpoint, OffboardSetpoint):
            return CommandResult(Result.DENIED, "not an OffboardSetpoint")
        self._last_setpoint_s = self._time_s
        self._setpoint = setpoint
        return ACCEPTED

    def _enter(self, mode: FlightMode) -> None:
        self._mode = mode
        self._mode_entered_s = self._time_s
        self._failsafe = False
        s = self._state
        self._auto_vel_sp = np.array(s.velocity_ned_m_s)
        self._target_yaw_rad = float(s.yaw_rad)
        if mode in (HOLD, POSCTL):
            target = guidance.stopping_point(s.position_ned_m, s.velocity_ned_m_s, self.controller)
            if self._landed:
                target[2] = s.position_ned_m[2]
            self._target = target

    # ---------------------------------------------------------------- time
    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s`` seconds in fixed physics steps (remainders carry over)."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        h = self.config.physics_dt_s
        self._pending_s += dt_s
        while self._pending_s >= h - 1e-12:
            self._pending_s -= h
            self._substep(h)

    def _substep(self, h: float) -> None:
        if self._home is None and self.ready:
            self._home = np.array(self._state.position_ned_m, dtype=float)  # PX4: home once the EKF is valid
        self._check_offboard_loss()
        vel_sp, yaw_sp, yaw_rate_limit = self._guidance(h)
        self._delay.append((np.asarray(vel_sp, dtype=float), yaw_sp))
        horizontal, yaw_sp = self._delay[-1 - self._delay_xy_steps]
        vel_sp = np.array([horizontal[0], horizontal[1], self._delay[-1 - self._delay_z_steps][0][2]])
        self._state = dynamics_step(
            self._state, vel_sp, yaw_sp, self._armed, self.airframe, self.controller, h,
            wind_ned_m_s=self._wind.step(h), yaw_rate_limit_rad_s=yaw_rate_limit,
        )
        self._time_s = round(self._time_s + h, 9)
        self._land_detector()

    def _check_offboard_loss(self) -> None:
        if self._mode != OFFBOARD or self._last_setpoint_s is None or not self._armed:
            return
        silent = self._time_s - self._last_setpoint_s
        if silent <= self._params["COM_OF_LOSS_T"] + self.config.failsafe_reaction_s:
            return
        action = int(self._params["COM_OBL_RC_ACT"]) if self.config.rc_link else 3
        names = {0: "Position", 1: "Altitude", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}
        self._say(4, f"Failsafe activated: offboard lost, {names.get(action, 'Return')}")
        if action == 4:
            self.land()
        elif action in (0, 1, 2, 5):
            self._enter(POSCTL if (action in (0, 1, 2) and self.config.rc_link) else HOLD)
        elif action in (6, 7):
            self._enter(HOLD)
            if action == 7 or self._landed:
                self._disarm("Disarmed by failsafe")
        else:
            if self.return_to_launch().accepted is False:
                self.land()
        self._failsafe = True

    def _position_loop(self, target, h, speed_xy, speed_up, speed_dn, feedforward=(0.0, 0.0, 0.0)) -> np.ndarray:
        ctrl = self.controller
        sp = guidance.position_to_velocity(self._state.position_ned_m, target, ctrl, speed_xy, speed_up, speed_dn, feedforward)
        self._auto_vel_sp = guidance.limit_acceleration(self._auto_vel_sp, sp, ctrl, h)
        return self._auto_vel_sp

    def _guidance(self, h: float) -> tuple[np.ndarray, float, float | None]:
        """Velocity setpoint (3,), yaw setpoint and yaw-rate limit for the current mode."""
        ctrl = self.controller
        s = self._state
        p = np.array(s.position_ned_m)
        auto_rate = ctrl.yaw_rate_auto_max_rad_s
        if not self._armed:
            self._auto_vel_sp = np.zeros(3)
            return np.zeros(3), float(s.yaw_rad), None
        mode = self._mode
        if mode == OFFBOARD and self._setpoint is not None:
            sp = self._setpoint
            if sp.yaw_rad is not None:
                self._offboard_yaw_rad = float(wrap_pi(sp.yaw_rad))
            elif sp.yaw_rate_rad_s is not None:
                self._offboard_yaw_rad = float(wrap_pi(self._offboard_yaw_rad + sp.yaw_rate_rad_s * h))
            if sp.position_ned_m is not None:
                ff = sp.velocity_ned_m_s or (0.0, 0.0, 0.0)
                vel = guidance.position_to_velocity(
                    p, sp.position_ned_m, ctrl, ctrl.xy_vel_max_m_s, ctrl.z_vel_max_up_m_s, ctrl.z_vel_max_dn_m_s, ff
                )
            else:
                vel = np.array(sp.velocity_ned_m_s)
            self._auto_vel_sp = np.array(s.velocity_ned_m_s)
            return vel, self._offboard_yaw_rad, None
        if mode == TAKEOFF:
            spool = self._params["MPC_SPOOLUP_TIME"] + self.config.takeoff_delay_s
            since = self._time_s - self._mode_entered_s
            if since < spool:
                return np.zeros(3), self._target_yaw_rad, auto_rate
            # PX4's takeoff ramp: the vertical velocity setpoint starts at +g / MPC_Z_VEL_P_ACC
            # (zero thrust) and ramps to -MPC_TKO_SPEED over MPC_TKO_RAMP_T; the vehicle lifts
            # off once the setpoint asks for more than hover thrust.
            ramp = 1.0 if self.config.takeoff_ramp_s <= 0 else min(1.0, (since - spool) / self.config.takeoff_ramp_s)
            ramp_start_m_s = GRAVITY_M_S2 / ctrl.z_vel_p_acc
            ramp_vz = ramp_start_m_s + (-ctrl.takeoff_speed_m_s - ramp_start_m_s) * ramp
            vel = np.array(self._position_loop(self._target, h, ctrl.xy_cruise_m_s, ctrl.takeoff_speed_m_s, ctrl.z_v_auto_dn_m_s))
            vel[2] = max(vel[2], ramp_vz)
            self._auto_vel_sp = vel
            if abs(p[2] - self._target[2]) < 0.05 and not self._landed:
                self._say(6, "Takeoff complete, holding")
                self._enter(HOLD)
                self._target = np.array(self._target)
            return vel, self._target_yaw_rad, auto_rate
        if mode == LAND:
            return self._descend(h, self._target[:2]), self._target_yaw_rad, auto_rate
        if mode == RTL:
            return self._rtl(h, p)
        # Hold / Position with centred sticks.
        return self._position_loop(self._target, h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.z_v_auto_dn_m_s), self._target_yaw_rad, auto_rate

    def _rtl(self, h: float, p: np.ndarray) -> tuple[np.ndarray, float, float | None]:
        ctrl = self.controller
        home = self._home
        auto_rate = ctrl.yaw_rate_auto_max_rad_s
        descend_d = home[2] - self._params["RTL_DESCEND_ALT"]
        phase = self._rtl_phase
        if phase == _RtlPhase.CLIMB:
            target = np.array([self._rtl_xy[0], self._rtl_xy[1], self._rtl_climb_d])
            if p[2] - self._rtl_climb_d < 0.3:
                self._set_rtl_phase(_RtlPhase.RETURN)
            return self._position_loop(target, h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.z_v_auto_dn_m_s), self._target_yaw_rad, auto_rate
        if phase == _RtlPhase.RETURN:
            target = np.array([home[0], home[1], self._rtl_climb_d])
            offset = target[:2] - p[:2]
            if np.linalg.norm(offset) > 2.0:
                self._target_yaw_rad = math.atan2(offset[1], offset[0])
            if np.linalg.norm(offset) < 0.5 and np.linalg.norm(self._state.velocity_ned_m_s[:2]) < 0.5:
                self._set_rtl_phase(_RtlPhase.DESCEND)
            return self._position_loop(target, h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.z_v_auto_dn_m_s), self._target_yaw_rad, auto_rate
        if phase == _RtlPhase.DESCEND:
            target = np.array([home[0], home[1], max(self._rtl_climb_d, descend_d)])
            if abs(p[2] - target[2]) < 0.3:
                self._set_rtl_phase(_RtlPhase.LOITER)
            return self._position_loop(target, h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.z_v_auto_dn_m_s), self._target_yaw_rad, auto_rate
        if phase == _RtlPhase.LOITER:
            delay = self._params["RTL_LAND_DELAY"]
            if delay >= 0 and self._time_s - self._rtl_phase_s >= delay:
                self._set_rtl_phase(_RtlPhase.LAND)
            target = np.array([home[0], home[1], max(self._rtl_climb_d, descend_d)])
            return self._position_loop(target, h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.z_v_auto_dn_m_s), self._target_yaw_rad, auto_rate
        return self._descend(h, home[:2]), self._target_yaw_rad, auto_rate

    def _descend(self, h: float, xy_target: np.ndarray) -> np.ndarray:
        """Land: hold ``xy_target`` and descend at MPC_LAND_SPEED (reached at MPC_ACC_DOWN_MAX)."""
        ctrl = self.controller
        down = min(ctrl.land_speed_m_s, self._auto_vel_sp[2] + ctrl.acc_down_max_m_s2 * h)
        p = np.array(self._state.position_ned_m)
        vel = np.array(self._position_loop(np.array([xy_target[0], xy_target[1], p[2]]), h, ctrl.xy_cruise_m_s, ctrl.z_v_auto_up_m_s, ctrl.land_speed_m_s))
        vel[2] = down
        self._auto_vel_sp = vel
        return vel

    def _set_rtl_phase(self, phase: _RtlPhase) -> None:
        self._rtl_phase = phase
        self._rtl_phase_s = self._time_s
        if phase == _RtlPhase.LAND:
            self._say(6, "Return: landing")

    def _land_detector(self) -> None:
        on_ground = bool(self._state.on_ground)
        if not on_ground:
            self._ground_since_s = None
            if self._landed and self._armed:
                self._landed = False
                self._has_flown = True
            return
        if self._ground_since_s is None:
            self._ground_since_s = self._time_s
        if not self._landed and self._time_s - self._ground_since_s >= self.config.land_detect_s:
            self._landed = True
            self._say(6, "Landing detected")
        if self._landed and self._armed:
            delay = self._params["COM_DISARM_LAND"] if self._has_flown else self._params["COM_DISARM_PRFLT"]
            since = self._time_s - max(self._ground_since_s + self.config.land_detect_s, self._armed_at_s)
            if delay >= 0 and since >= delay and self._mode != TAKEOFF:
                self._disarm("Disarmed by auto preflight disarming" if not self._has_flown else "Disarmed by landing")
                if self._mode in (LAND, RTL):
                    self._enter(self._intended)
