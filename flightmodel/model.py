"""The alpha-blended acceleration model of ActiveMoCap (section 3.3), vectorised.

Over each control step of ``dt`` seconds the acceleration is constant:

    x' = x + v dt + 0.5 a dt^2,    v' = v + a dt,    a = alpha * a_input + (1 - alpha) * a_prev

with ``alpha`` and the input strength separate for the horizontal (north, east) and vertical
(down) axes. ``a_input`` is ``gain * (v_cmd - v)`` (``kind="gain"``) or
``magnitude * v_cmd / top_speed`` (``kind="magnitude"``); the vertical component of the
command is first clamped to the autopilot's limits, as PX4 does. The axes never mix, so the
model is three independent scalar recursions.

Pure numpy, no I/O; everything broadcasts over leading dimensions (candidates, horizons).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightmodel.params import FlightModelParams


@dataclass(frozen=True)
class Prediction:
    """Predicted states after each of the next S steps, for a batch of commands.

    positions_m, velocities_m_s, accelerations_m_s2: (..., S, 3) NED; the acceleration of step
    s is the one held during that step (so ``accelerations_m_s2[..., -1, :]`` is the
    ``prev_accel`` of the step after).
    """

    positions_m: np.ndarray
    velocities_m_s: np.ndarray
    accelerations_m_s2: np.ndarray

    def __post_init__(self) -> None:
        for name in ("positions_m", "velocities_m_s", "accelerations_m_s2"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


def axis_params(params: FlightModelParams) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (3,), input strength (3,)) per NED axis."""
    alpha = np.array([params.alpha_xy, params.alpha_xy, params.alpha_z])
    strength = np.array([params.input_xy, params.input_xy, params.input_z])
    return alpha, strength


def clamp_command(params: FlightModelParams, commanded_velocity_m_s) -> np.ndarray:
    """The command (..., 3) with its down component clamped to [-max_climb, max_descent], as PX4 does."""
    cmd = np.array(commanded_velocity_m_s, dtype=float)
    cmd[..., 2] = np.clip(cmd[..., 2], -params.max_climb_m_s, params.max_descent_m_s)
    return cmd


def rollout(params: FlightModelParams, position_m, velocity_m_s, prev_accel_m_s2, commands_m_s, dt_s=None) -> Prediction:
    """Roll the model over S steps with a per-step command.

    position_m, velocity_m_s, prev_accel_m_s2: (..., 3); commands_m_s: (..., S, 3);
    dt_s: step durations broadcast to (..., S), default ``params.dt_s``.
    The loop runs over the S steps only; everything else is vectorised.
    """
    commands = clamp_command(params, commands_m_s)
    steps = commands.shape[-2]
    dt = np.broadcast_to(np.asarray(params.dt_s if dt_s is None else dt_s, dtype=float), commands.shape[:-1])
    alpha, strength = axis_params(params)
    batch = np.broadcast_shapes(np.shape(position_m), np.shape(velocity_m_s), np.shape(prev_accel_m_s2), commands.shape[:-2] + (3,))
    x = np.broadcast_to(np.asarray(position_m, dtype=float), batch).copy()
    v = np.broadcast_to(np.asarray(velocity_m_s, dtype=float), batch).copy()
    a = np.broadcast_to(np.asarray(prev_accel_m_s2, dtype=float), batch).copy()
    positions = np.empty(batch[:-1] + (steps, 3))
    velocities = np.empty_like(positions)
    accelerations = np.empty_like(positions)
    for s in range(steps):
        cmd = commands[..., s, :]
        if params.kind == "gain":
            a_input = strength * (cmd - v)
        else:
            a_input = strength * cmd / params.top_speed_m_s
        a = alpha * a_input + (1.0 - alpha) * a
        h = dt[..., s, None]
        x = x + v * h + 0.5 * a * h * h
        v = v + a * h
        positions[..., s, :] = x
        velocities[..., s, :] = v
        accelerations[..., s, :] = a
    return Prediction(positions, velocities, accelerations)


def predict(params: FlightModelParams, position_m, velocity_m_s, prev_accel_m_s2, commanded_velocity_m_s, steps: int = 3) -> Prediction:
    """Next ``steps`` states for each of C commands held constant: the candidate forecast.

    position_m, velocity_m_s, prev_accel_m_s2: (3,) current state; commanded_velocity_m_s: (C, 3).
    Returns a :class:`Prediction` with arrays (C, steps, 3).
    """
    if steps < 1:
        raise ValueError(f"predict: steps must be >= 1, got {steps}")
    cmd = np.asarray(commanded_velocity_m_s, dtype=float)
    if cmd.ndim != 2 or cmd.shape[1] != 3:
        raise ValueError(f"predict: commanded_velocity_m_s must have shape (C, 3), got {cmd.shape}")
    for name, arr in (("position_m", position_m), ("velocity_m_s", velocity_m_s), ("prev_accel_m_s2", prev_accel_m_s2)):
        if np.shape(arr) != (3,):
            raise ValueError(f"predict: {name} must have shape (3,), got {np.shape(arr)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"predict: {name} must be finite")
    if not np.all(np.isfinite(cmd)):
        raise ValueError("predict: commanded_velocity_m_s must be finite")
    commands = np.broadcast_to(cmd[:, None, :], (cmd.shape[0], steps, 3))
    return rollout(params, position_m, velocity_m_s, prev_accel_m_s2, commands)


def constant_velocity(position_m, velocity_m_s, dt_s) -> np.ndarray:
    """Baseline: positions (..., S, 3) after S steps of durations ``dt_s`` (..., S) at constant velocity (..., 3)."""
    elapsed = np.cumsum(np.asarray(dt_s, dtype=float), axis=-1)
    return np.asarray(position_m, dtype=float)[..., None, :] + np.asarray(velocity_m_s, dtype=float)[..., None, :] * elapsed[..., None]
