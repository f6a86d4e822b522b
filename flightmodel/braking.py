"""Where a candidate's drone would get to if it braked after its last step: the flight model commanded to a hover.

A candidate is predicted for N control steps (0.6 s); what the drone can still do after it is
limited by its flight model: from the velocity it ends with it needs about 2 s to stop (the
built-in model: 4 m/s to 0.3 m/s in 2 s, 3.5 m). :func:`braking_paths` carries each candidate's
path on by that braking path, for the planner's clearance from a runner
(:mod:`service.planning.clearance`). Pure numpy, vectorised over candidates.
"""

from __future__ import annotations

import math

import numpy as np

from flightmodel.model import rollout
from flightmodel.params import FlightModelParams


def braking_paths(params: FlightModelParams, position_m, velocity_m_s, prev_accel_m_s2, commands_m_s,
                  positions_m, horizon_s: float) -> np.ndarray:
    """(C, K, 3) NED m: where each candidate's drone would be at the K = ceil(horizon_s / dt_s) control steps
    after its last one if it were commanded to a hover there (the flight model), K = 0 for ``horizon_s`` 0.

    The drone's state (3,) each now, the candidates' held ``commands_m_s`` (C, 3) and their predicted
    ``positions_m`` (C, N, 3): the flight model is rolled over the N steps of each command, then K steps
    of a zero command; the braking part is placed at the candidate's own last position (so candidates
    predicted otherwise, the uniform ablation's, brake from where they are said to end).
    """
    if not (math.isfinite(horizon_s) and horizon_s >= 0):
        raise ValueError(f"clearance horizon_s must be finite and >= 0, got {horizon_s!r}")
    positions = np.asarray(positions_m, dtype=float)
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions_m: expected shape (C, N, 3), got {positions.shape}")
    c, n = positions.shape[:2]
    k = int(math.ceil(horizon_s / params.dt_s - 1e-9))
    if k == 0:
        return np.zeros((c, 0, 3))
    commands = np.asarray(commands_m_s, dtype=float)
    if commands.shape != (c, 3):
        raise ValueError(f"commands_m_s: expected shape ({c}, 3), got {commands.shape}")
    steps = np.concatenate([np.repeat(commands[:, None], n, axis=1), np.zeros((c, k, 3))], axis=1)
    rolled = rollout(params, position_m, velocity_m_s, prev_accel_m_s2, steps).positions_m  # (C, N + K, 3)
    return rolled[:, n:] - rolled[:, n - 1 : n] + positions[:, -1:]


def stopping_distances(params: FlightModelParams, speeds_m_s, below_m_s: float = 0.3, max_s: float = 4.0) -> np.ndarray:
    """(K,) m: how far the model's drone, flying steadily level at each of ``speeds_m_s`` (K,) m/s, travels once it is
    commanded to a hover, until its speed falls below ``below_m_s`` (or ``max_s`` seconds have passed).

    What the safety envelope keeps clear beyond a request's horizon near an obstacle: the vehicle does not
    stop where a constant deceleration says (PX4 SIH from 2.2 m/s: 1.4 m in the first second, then a slow
    tail), and the model, fitted to such flights, knows how it does.
    """
    speeds = np.asarray(speeds_m_s, dtype=float).reshape(-1)
    if not (np.all(np.isfinite(speeds)) and np.all(speeds >= 0)):
        raise ValueError(f"speeds_m_s: must be finite and >= 0, got {speeds}")
    steps = max(1, int(math.ceil(max_s / params.dt_s - 1e-9)))
    velocity = np.zeros((len(speeds), 3))
    velocity[:, 0] = speeds
    prediction = rollout(params, np.zeros((len(speeds), 3)), velocity, np.zeros((len(speeds), 3)), np.zeros((len(speeds), steps, 3)))
    travelled = prediction.positions_m[..., 0]  # (K, S)
    slow = np.linalg.norm(prediction.velocities_m_s, axis=-1) < below_m_s  # (K, S)
    first = np.where(slow.any(axis=1), slow.argmax(axis=1), steps - 1)
    return np.where(speeds < below_m_s, 0.0, np.maximum(travelled[np.arange(len(speeds)), first], 0.0))
