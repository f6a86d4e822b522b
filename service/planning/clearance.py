"""Clearance from a runner beyond the candidates' own horizon: does a candidate end in the subject's path?

A candidate is predicted for N control steps (0.6 s). A runner closes in faster than that horizon
shows: on run_circle every candidate's 0.6 s kept its distance to the forecast, and the runner ran
through the drone 1-2 s later (docs/planning.md "Clearance from the forecast subject"). What the
drone can still do after a candidate is limited by its flight model: from the velocity it ends
with it needs about 2 s to stop (the built-in model: 4 m/s to 0.3 m/s in 2 s, 3.5 m). So each
candidate's path is carried on by its *braking path* (the flight model commanded to a hover from
the candidate's last state) for ``horizon_s`` more seconds, and the forecast subject by its
last forecast velocity over the same times (it keeps running; horizontally: it stays on the
ground). A candidate whose braking path (:func:`flightmodel.braking.braking_paths`) the subject
comes through is one the drone could not get out of the way from. Pure numpy, vectorised over
candidates.
"""

from __future__ import annotations

import numpy as np

from service.planning.separation import path_min_distance


def subject_carried_on(last_pelvis_m, velocity_m_s, steps: int, dt_s: float) -> np.ndarray:
    """(K, 3) NED m: the pelvis ``last_pelvis_m`` (3,) moved on at the horizontal part of ``velocity_m_s`` (3,)
    for K = ``steps`` control steps of ``dt_s``."""
    v = np.asarray(velocity_m_s, dtype=float) * np.array([1.0, 1.0, 0.0])
    return np.asarray(last_pelvis_m, dtype=float) + dt_s * np.arange(1, steps + 1)[:, None] * v


def closest_approach(now_relative_m, candidate_positions_m, predicted_pelvis_m, braking_m=None, pelvis_after_m=None) -> np.ndarray:
    """(C,) each candidate's closest approach to the forecast subject, metres: along the relative polyline from
    now (``now_relative_m`` (3,), drone minus pelvis) through its N steps (``candidate_positions_m`` (C, N, 3)
    against ``predicted_pelvis_m`` (N, 3)) and, when given, its braking path (``braking_m`` (C, K, 3)) against
    the subject carried on (``pelvis_after_m`` (K, 3))."""
    ahead = np.asarray(candidate_positions_m, dtype=float) - np.asarray(predicted_pelvis_m, dtype=float)[None]
    parts = [np.broadcast_to(np.asarray(now_relative_m, dtype=float), (len(ahead), 1, 3)), ahead]
    if braking_m is not None and np.shape(braking_m)[1]:
        parts.append(np.asarray(braking_m, dtype=float) - np.asarray(pelvis_after_m, dtype=float)[None])
    return path_min_distance(np.concatenate(parts, axis=1))


__all__ = ["closest_approach", "subject_carried_on"]
