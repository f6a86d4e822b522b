"""Quadrotor dynamics under PX4's velocity controller: the physical core of the emulator.

Pure numerics, no I/O: :func:`step` maps a :class:`MulticopterState` and a velocity + yaw
setpoint to the state ``dt_s`` later. Every array has any number of leading batch dimensions
(``(..., 3)`` vectors, ``(...)`` scalars), so one call steps one vehicle or a thousand
(the log-replay benchmark steps every horizon at once).

The controller follows PX4's ``PositionControl::_velocityControl`` and ``_accelerationControl``
(MPC_ parameters in :class:`~sim_bridge.emulator.params.ControllerParams`): a PID on velocity
giving an acceleration setpoint, tilt-limited attitude from it, thrust in hover-normalised
units with vertical priority and PX4's anti-windup. The plant is SIH's: mass, per-rotor thrust
limit, linear drag, gravity; the thrust axis follows the controller's attitude with a
first-order lag, the collective thrust with a faster one; a flat ground stops the vehicle.
This is deliberately not the alpha-blended flight model of ``flightmodel``: fitting that model
to this one's output is a real test of it.

Frames: NED world, metres; yaw about down, 0 = north, positive clockwise from above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from sim_bridge.emulator.params import GRAVITY_M_S2, AirframeParams, ControllerParams

_DOWN = np.array([0.0, 0.0, 1.0])


def _ro(value) -> np.ndarray:
    array = np.array(value, dtype=float)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class MulticopterState:
    """Vehicle and controller state. Shapes: vectors ``(..., 3)``, scalars ``(...)``; arrays read-only.

    Fields:
        position_ned_m: position, NED, metres.
        velocity_ned_m_s: velocity, NED, m/s.
        acceleration_ned_m_s2: acceleration of the last step, NED, m/s^2.
        body_z_ned: unit body z axis (FRD down) in NED; thrust acts along ``-body_z_ned``.
        collective_thrust: thrust magnitude, normalised to the maximum total thrust (0..1).
        yaw_rad: heading, radians in [-pi, pi).
        yaw_rate_rad_s: yaw rate, rad/s.
        velocity_integral_m_s2: PX4's velocity-controller integrator, m/s^2.
        velocity_derivative_m_s2: low-passed velocity derivative for the D term, m/s^2.
        on_ground: True where the vehicle rests on the ground plane.
    """

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray
    body_z_ned: np.ndarray
    collective_thrust: np.ndarray
    yaw_rad: np.ndarray
    yaw_rate_rad_s: np.ndarray
    velocity_integral_m_s2: np.ndarray
    velocity_derivative_m_s2: np.ndarray
    on_ground: np.ndarray

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "on_ground":
                array = np.array(value, dtype=bool)
                array.flags.writeable = False
            else:
                array = _ro(value)
                if not np.all(np.isfinite(array)):
                    raise ValueError(f"MulticopterState.{f.name} is not finite")
            object.__setattr__(self, f.name, array)

    @classmethod
    def at_rest(
        cls,
        position_ned_m=(0.0, 0.0, 0.0),
        yaw_rad=0.0,
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        on_ground: bool | np.ndarray = True,
        hover_thrust: float = 0.0,
    ) -> "MulticopterState":
        """A level vehicle at ``position_ned_m`` (batch shape from the arguments' broadcast).

        ``hover_thrust`` > 0 starts it trimmed in flight (thrust = weight, integrator at zero);
        this is how a replay starts a horizon from a logged in-flight state.
        """
        position = np.asarray(position_ned_m, dtype=float)
        velocity = np.broadcast_to(np.asarray(velocity_ned_m_s, dtype=float), position.shape)
        batch = position.shape[:-1]
        yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), batch)
        return cls(
            position_ned_m=position,
            velocity_ned_m_s=velocity,
            acceleration_ned_m_s2=np.zeros(batch + (3,)),
            body_z_ned=np.broadcast_to(_DOWN, batch + (3,)),
            collective_thrust=np.full(batch, hover_thrust),
            yaw_rad=yaw,
            yaw_rate_rad_s=np.zeros(batch),
            velocity_integral_m_s2=np.zeros(batch + (3,)),
            velocity_derivative_m_s2=np.zeros(batch + (3,)),
            on_ground=np.broadcast_to(np.asarray(on_ground, dtype=bool), batch),
        )


def wrap_pi(angle_rad):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def limit_velocity_setpoint(velocity_sp_ned_m_s: np.ndarray, ctrl: ControllerParams) -> np.ndarray:
    """PX4's offboard velocity limits: horizontal norm to MPC_XY_VEL_MAX, vertical to the Z limits.

    Only the vertical component is clamped separately, so the flown direction can differ from
    the commanded one (as on PX4). Shape ``(..., 3)``.
    """
    v = np.array(velocity_sp_ned_m_s, dtype=float)
    xy_norm = np.linalg.norm(v[..., :2], axis=-1, keepdims=True)
    scale = np.where(xy_norm > ctrl.xy_vel_max_m_s, ctrl.xy_vel_max_m_s / np.maximum(xy_norm, 1e-12), 1.0)
    v[..., :2] *= scale
    v[..., 2] = np.clip(v[..., 2], -ctrl.z_vel_max_up_m_s, ctrl.z_vel_max_dn_m_s)
    return v


def delayed_velocity_setpoint(airframe: AirframeParams, velocity_at, time_s) -> np.ndarray:
    """The velocity setpoint ``(..., 3)`` PX4's controller acts on at ``time_s``.

    ``velocity_at(t)`` returns the setpoint that had arrived by time ``t`` (``(..., 3)``). The
    horizontal components come ``airframe.command_delay_s`` back (the attitude cascade's
    dead time), the vertical one ``airframe.vertical_command_delay_s`` back (thrust only).
    """
    horizontal = np.array(velocity_at(time_s - airframe.command_delay_s), dtype=float)
    vertical = np.asarray(velocity_at(time_s - airframe.vertical_command_delay_s), dtype=float)
    horizontal[..., 2] = vertical[..., 2]
    return horizontal


def _limit_tilt(body_z: np.ndarray, tilt_max_rad: float) -> np.ndarray:
    """Rotate unit ``body_z`` (..., 3) towards down so its angle to down is at most ``tilt_max_rad``."""
    cos_tilt = np.clip(body_z[..., 2], -1.0, 1.0)
    angle = np.arccos(cos_tilt)
    horizontal = body_z[..., :2]
    h_norm = np.linalg.norm(horizontal, axis=-1, keepdims=True)
    direction = horizontal / np.maximum(h_norm, 1e-12)
    limited_angle = np.minimum(angle, tilt_max_rad)[..., None]
    out = np.concatenate([direction * np.sin(limited_angle), np.cos(limited_angle)], axis=-1)
    return np.where((angle > tilt_max_rad)[..., None], out, body_z)


def velocity_control(
    state: MulticopterState,
    velocity_sp_ned_m_s: np.ndarray,
    airframe: AirframeParams,
    ctrl: ControllerParams,
    dt_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One PX4 velocity-controller update.

    Returns ``(thrust_sp (..., 3), integral (..., 3))``: the thrust setpoint in NED,
    normalised to the maximum total thrust (negative down = up), and the updated integrator.
    """
    hover = airframe.hover_thrust
    p_gain = np.array([ctrl.xy_vel_p_acc, ctrl.xy_vel_p_acc, ctrl.z_vel_p_acc])
    i_gain = np.array([ctrl.xy_vel_i_acc, ctrl.xy_vel_i_acc, ctrl.z_vel_i_acc])
    d_gain = np.array([ctrl.xy_vel_d_acc, ctrl.xy_vel_d_acc, ctrl.z_vel_d_acc])

    integral = np.array(state.velocity_integral_m_s2)
    integral[..., 2] = np.clip(integral[..., 2], -GRAVITY_M_S2, GRAVITY_M_S2)
    vel_error = velocity_sp_ned_m_s - state.velocity_ned_m_s
    acc_sp = vel_error * p_gain + integral - state.velocity_derivative_m_s2 * d_gain

    # _accelerationControl, with horizontal and vertical acceleration decoupled (MPC_ACC_DECOUPLE).
    body_z = np.stack(
        [-acc_sp[..., 0], -acc_sp[..., 1], np.full(acc_sp.shape[:-1], GRAVITY_M_S2)], axis=-1
    )
    body_z = body_z / np.linalg.norm(body_z, axis=-1, keepdims=True)
    body_z = _limit_tilt(body_z, ctrl.tilt_max_rad)
    thrust_ned_z = acc_sp[..., 2] * (hover / GRAVITY_M_S2) - hover
    collective = np.minimum(thrust_ned_z / body_z[..., 2], -ctrl.thrust_min)
    thrust_sp = body_z * collective[..., None]

    # Vertical anti-windup.
    ez = vel_error[..., 2]
    tz = thrust_sp[..., 2]
    stop_z = ((tz >= -ctrl.thrust_min) & (ez >= 0.0)) | ((tz <= -ctrl.thrust_max) & (ez <= 0.0))
    vel_error = np.array(vel_error)
    vel_error[..., 2] = np.where(stop_z, 0.0, ez)

    # Vertical priority with a horizontal margin, then saturate horizontally.
    thrust_xy = thrust_sp[..., :2]
    thrust_xy_norm = np.linalg.norm(thrust_xy, axis=-1)
    allocated_xy = np.minimum(thrust_xy_norm, ctrl.thrust_xy_margin)
    thrust_z_max = np.sqrt(np.maximum(ctrl.thrust_max**2 - allocated_xy**2, 0.0))
    thrust_z = np.maximum(thrust_sp[..., 2], -thrust_z_max)
    thrust_max_xy = np.sqrt(np.maximum(ctrl.thrust_max**2 - thrust_z**2, 0.0))
    xy_scale = np.where(thrust_xy_norm > thrust_max_xy, thrust_max_xy / np.maximum(thrust_xy_norm, 1e-12), 1.0)
    thrust_xy = thrust_xy * xy_scale[..., None]
    thrust_sp = np.concatenate([thrust_xy, thrust_z[..., None]], axis=-1)

    # Horizontal tracking anti-windup (Rundqwist).
    acc_produced_xy = thrust_xy * (GRAVITY_M_S2 / hover)
    acc_sp_xy = acc_sp[..., :2]
    saturated = np.sum(acc_sp_xy**2, axis=-1) > np.sum(acc_produced_xy**2, axis=-1)
    acc_limited_xy = np.where(saturated[..., None], acc_produced_xy, acc_sp_xy)
    vel_error[..., :2] -= (2.0 / ctrl.xy_vel_p_acc) * (acc_sp_xy - acc_limited_xy)

    integral = integral + vel_error * i_gain * dt_s
    return thrust_sp, integral


def yaw_rate_setpoint(yaw_rad, yaw_sp_rad, ctrl: ControllerParams, rate_limit_rad_s: float | None = None):
    """PX4's yaw attitude loop: P on the wrapped yaw error, limited to MC_YAWRATE_MAX."""
    limit = ctrl.yaw_rate_max_rad_s if rate_limit_rad_s is None else rate_limit_rad_s
    return np.clip(ctrl.yaw_p * wrap_pi(np.asarray(yaw_sp_rad) - yaw_rad), -limit, limit)


def step(
    state: MulticopterState,
    velocity_sp_ned_m_s,
    yaw_sp_rad,
    armed,
    airframe: AirframeParams,
    ctrl: ControllerParams,
    dt_s: float,
    wind_ned_m_s=(0.0, 0.0, 0.0),
    yaw_rate_limit_rad_s: float | None = None,
) -> MulticopterState:
    """The state ``dt_s`` later under a velocity + yaw setpoint.

    Args:
        velocity_sp_ned_m_s: ``(..., 3)`` velocity setpoint, NED, m/s (limited as PX4 does).
        yaw_sp_rad: ``(...)`` yaw setpoint, radians.
        armed: ``(...)`` bool; disarmed motors give no thrust and reset the controller.
        wind_ned_m_s: ``(..., 3)`` air velocity, NED, m/s (drag acts on the airspeed).
        yaw_rate_limit_rad_s: yaw-rate limit for this step (auto modes use MPC_YAWRAUTO_MAX).
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    velocity_sp = np.asarray(velocity_sp_ned_m_s, dtype=float)
    yaw_sp = np.asarray(yaw_sp_rad, dtype=float)
    if not (np.all(np.isfinite(velocity_sp)) and np.all(np.isfinite(yaw_sp))):
        raise ValueError("velocity_sp_ned_m_s and yaw_sp_rad must be finite")
    armed = np.asarray(armed, dtype=bool)
    wind = np.asarray(wind_ned_m_s, dtype=float)
    velocity_sp = limit_velocity_setpoint(velocity_sp, ctrl)

    thrust_sp, integral = velocity_control(state, velocity_sp, airframe, ctrl, dt_s)
    collective_sp = np.linalg.norm(thrust_sp, axis=-1)
    body_z_sp = -thrust_sp / np.maximum(collective_sp, 1e-12)[..., None]
    # Resting on the ground and not asked to climb: PX4 keeps its integrators reset.
    idle = ~armed | (state.on_ground & (velocity_sp[..., 2] >= 0.0))
    integral = np.where(idle[..., None], 0.0, integral)
    collective_sp = np.where(armed, collective_sp, 0.0)
    body_z_sp = np.where(armed[..., None] & ~state.on_ground[..., None], body_z_sp, _DOWN)

    a_tilt = 1.0 - math.exp(-dt_s / airframe.tilt_time_constant_s)
    a_thrust = 1.0 - math.exp(-dt_s / airframe.thrust_time_constant_s)
    body_z = state.body_z_ned + (body_z_sp - state.body_z_ned) * a_tilt
    body_z = body_z / np.linalg.norm(body_z, axis=-1, keepdims=True)
    collective = state.collective_thrust + (collective_sp - state.collective_thrust) * a_thrust

    thrust_force = -body_z * (collective * airframe.max_thrust_n)[..., None]
    drag_force = -airframe.linear_drag_n_per_m_s * (state.velocity_ned_m_s - wind)
    acceleration = (thrust_force + drag_force) / airframe.mass_kg + GRAVITY_M_S2 * _DOWN

    velocity = state.velocity_ned_m_s + acceleration * dt_s
    position = state.position_ned_m + (state.velocity_ned_m_s + velocity) * (0.5 * dt_s)

    ground = airframe.ground_down_m
    pressing = (position[..., 2] >= ground) & (velocity[..., 2] >= 0.0)
    on_ground = pressing | (state.on_ground & (acceleration[..., 2] >= 0.0))
    position = np.where(on_ground[..., None], np.concatenate([position[..., :2], np.full(position.shape[:-1] + (1,), ground)], axis=-1), position)
    velocity = np.where(on_ground[..., None], 0.0, velocity)
    acceleration = np.where(on_ground[..., None], 0.0, acceleration)

    a_deriv = 1.0 - math.exp(-dt_s * 2.0 * math.pi * airframe.velocity_derivative_cutoff_hz)
    derivative = state.velocity_derivative_m_s2 + (acceleration - state.velocity_derivative_m_s2) * a_deriv

    rate_sp = yaw_rate_setpoint(state.yaw_rad, yaw_sp, ctrl, yaw_rate_limit_rad_s)
    rate_sp = np.where(armed & ~state.on_ground, rate_sp, 0.0)
    a_yaw = 1.0 - math.exp(-dt_s / airframe.yaw_rate_time_constant_s)
    yaw_rate = state.yaw_rate_rad_s + (rate_sp - state.yaw_rate_rad_s) * a_yaw
    yaw = wrap_pi(state.yaw_rad + yaw_rate * dt_s)

    return MulticopterState(
        position_ned_m=position,
        velocity_ned_m_s=velocity,
        acceleration_ned_m_s2=acceleration,
        body_z_ned=body_z,
        collective_thrust=collective,
        yaw_rad=yaw,
        yaw_rate_rad_s=yaw_rate,
        velocity_integral_m_s2=integral,
        velocity_derivative_m_s2=derivative,
        on_ground=on_ground,
    )


def attitude_matrix(body_z_ned: np.ndarray, yaw_rad) -> np.ndarray:
    """``R_world_from_body`` (..., 3, 3) from the body z axis and the yaw (PX4's bodyzToAttitude)."""
    z_b = np.asarray(body_z_ned, dtype=float)
    yaw = np.asarray(yaw_rad, dtype=float)
    y_c = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=-1)
    x_b = np.cross(y_c, z_b)
    x_b = x_b / np.maximum(np.linalg.norm(x_b, axis=-1, keepdims=True), 1e-12)
    y_b = np.cross(z_b, x_b)
    return np.stack([x_b, y_b, z_b], axis=-1)


def euler_from_matrix(rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) radians, ZYX aerospace convention, from ``R_world_from_body`` (..., 3, 3)."""
    r = np.asarray(rotation)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return roll, pitch, yaw


def quaternion_from_euler(roll, pitch, yaw) -> np.ndarray:
    """Hamilton quaternion (..., 4) as ``[w, x, y, z]`` (MAVLink's ATTITUDE_QUATERNION order)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy],
        axis=-1,
    )


@dataclass(frozen=True)
class GustParams:
    """Wind: a mean plus Ornstein-Uhlenbeck gusts. NED m/s; zero std means steady wind."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    correlation_time_s: float = 2.0

    def __post_init__(self) -> None:
        if len(self.mean_ned_m_s) != 3 or not all(math.isfinite(x) for x in self.mean_ned_m_s):
            raise ValueError("GustParams.mean_ned_m_s must be three finite numbers")
        if not (math.isfinite(self.gust_std_m_s) and self.gust_std_m_s >= 0.0):
            raise ValueError("GustParams.gust_std_m_s must be finite and >= 0")
        if not (math.isfinite(self.correlation_time_s) and self.correlation_time_s > 0.0):
            raise ValueError("GustParams.correlation_time_s must be finite and > 0")


class Wind:
    """Deterministic gusty wind for a seed: call :meth:`step` once per dynamics step."""

    def __init__(self, params: GustParams = GustParams(), seed: int = 0):
        self.params = params
        self._rng = np.random.default_rng(seed)
        self._gust = np.zeros(3)

    def step(self, dt_s: float) -> np.ndarray:
        """The wind (3,) NED m/s for the next ``dt_s``."""
        p = self.params
        if p.gust_std_m_s > 0.0:
            decay = math.exp(-dt_s / p.correlation_time_s)
            self._gust = self._gust * decay + self._rng.normal(0.0, p.gust_std_m_s * math.sqrt(1 - decay**2), 3)
        return np.asarray(p.mean_ned_m_s) + self._gust


def with_position(state: MulticopterState, position_ned_m) -> MulticopterState:
    """A copy of ``state`` moved to ``position_ned_m`` (used to re-seat a vehicle)."""
    return replace(state, position_ned_m=position_ned_m)
