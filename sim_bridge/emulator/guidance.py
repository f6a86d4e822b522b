"""PX4's position loop for the auto modes (Hold, Takeoff, Land, Return), as pure functions.

PX4 feeds its velocity controller from a jerk-limited trajectory in auto modes. Here that is
a P loop on position (MPC_XY_P, MPC_Z_P) limited to the mode's speeds, followed by an
acceleration limit on the velocity setpoint (MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX);
the jerk limit is left out. Offboard velocity setpoints bypass this, as on PX4.
Vectors are NED ``(3,)`` (or batched ``(..., 3)``), metres and m/s.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.emulator.params import ControllerParams


def position_to_velocity(
    position_ned_m,
    target_ned_m,
    ctrl: ControllerParams,
    speed_xy_m_s: float,
    speed_up_m_s: float,
    speed_down_m_s: float,
    feedforward_ned_m_s=(0.0, 0.0, 0.0),
) -> np.ndarray:
    """Velocity setpoint that closes on ``target_ned_m``: P gains, then speed limits."""
    error = np.asarray(target_ned_m, dtype=float) - np.asarray(position_ned_m, dtype=float)
    vel = np.asarray(feedforward_ned_m_s, dtype=float) + error * np.array([ctrl.xy_p, ctrl.xy_p, ctrl.z_p])
    xy = vel[..., :2]
    norm = np.linalg.norm(xy, axis=-1, keepdims=True)
    xy = np.where(norm > speed_xy_m_s, xy * (speed_xy_m_s / np.maximum(norm, 1e-12)), xy)
    z = np.clip(vel[..., 2:], -speed_up_m_s, speed_down_m_s)
    return np.concatenate([xy, z], axis=-1)


def limit_acceleration(previous_sp_ned_m_s, new_sp_ned_m_s, ctrl: ControllerParams, dt_s: float) -> np.ndarray:
    """``new_sp`` moved from ``previous_sp`` by at most the auto-mode accelerations times ``dt_s``."""
    prev = np.asarray(previous_sp_ned_m_s, dtype=float)
    new = np.asarray(new_sp_ned_m_s, dtype=float)
    delta_xy = new[..., :2] - prev[..., :2]
    max_xy = ctrl.acc_hor_m_s2 * dt_s
    norm = np.linalg.norm(delta_xy, axis=-1, keepdims=True)
    delta_xy = np.where(norm > max_xy, delta_xy * (max_xy / np.maximum(norm, 1e-12)), delta_xy)
    delta_z = np.clip(new[..., 2:] - prev[..., 2:], -ctrl.acc_up_max_m_s2 * dt_s, ctrl.acc_down_max_m_s2 * dt_s)
    return np.concatenate([prev[..., :2] + delta_xy, prev[..., 2:] + delta_z], axis=-1)


def stopping_point(position_ned_m, velocity_ned_m_s, ctrl: ControllerParams) -> np.ndarray:
    """Where the vehicle comes to rest braking at the auto-mode accelerations (the Hold target)."""
    p = np.asarray(position_ned_m, dtype=float)
    v = np.asarray(velocity_ned_m_s, dtype=float)
    decel = np.array([ctrl.acc_hor_m_s2, ctrl.acc_hor_m_s2, ctrl.acc_up_max_m_s2])
    return p + v * np.abs(v) / (2.0 * decel)
