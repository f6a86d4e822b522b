"""The scene's obstacles in the decision: which candidates keep the margin along their whole predicted path.

A candidate is a predicted path of N control steps from where the drone is now; it may be chosen only when the
polyline from the drone through its N positions stays ``obstacle_margin_m`` from every cylinder, box and no-fly
polygon of the scene (:meth:`core.scene.Scene.path_distance`), not only its end: a path that cuts past a tree
between two steps is out. The safety envelope checks the setpoint the same way over its horizon.
"""

from __future__ import annotations

import numpy as np

from core.scene import Scene


def clear_candidates(positions_m, scene: Scene | None, margin_m: float, drone_m) -> np.ndarray:
    """(C,) bool: the candidates whose paths, ``drone_m`` (3,) then ``positions_m`` (C, N, 3) NED m, keep ``margin_m``
    from every obstacle of ``scene`` (all True without a scene or with an empty one)."""
    positions = np.asarray(positions_m, dtype=float)
    if scene is None or scene.empty:
        return np.ones(positions.shape[0], dtype=bool)
    start = np.broadcast_to(np.asarray(drone_m, dtype=float), (positions.shape[0], 1, 3))
    paths = np.concatenate([start, positions], axis=1)
    return scene.path_distance(paths) >= float(margin_m)
