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
