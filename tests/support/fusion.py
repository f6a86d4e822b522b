"""Helpers for the fusion and observation tests: a small scene (motion, cameras, noisy observations)."""

from __future__ import annotations

import numpy as np

from core.camera import Intrinsics
from core.skeleton import PELVIS
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observations

ORBIT_RADIUS_M = 7.0
ORBIT_RATE_RAD_S = 0.7
CAMERA_HEIGHT_M = 1.5


def orbit_scene(spec: str = "walk", num_frames: int = 12, seed: int = 0, noise: ObservationNoise | None = None):
    """(joints (T, 15, 3), cameras (T,), observations) of ``spec`` at 5 Hz seen from a camera circling the pelvis at 7 m."""
    clip = load_motion(spec, rate_hz=5.0, num_frames=num_frames, seed=seed)
    cams = orbit_cameras(clip.joints_m[:, PELVIS], clip.times_s, ORBIT_RADIUS_M, CAMERA_HEIGHT_M, ORBIT_RATE_RAD_S)
    noise = ObservationNoise() if noise is None else noise
    obs = simulate_observations(clip.joints_m, cams, Intrinsics(), noise, np.random.default_rng(seed), clip.times_s)
    return clip.joints_m, cams, obs


def fd_jacobian(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central finite differences of ``fun`` (array -> array) at ``x``: (..., x.size), the last axis over x.reshape(-1)."""
    cols = []
    for i in range(x.size):
        dx = np.zeros(x.size)
        dx[i] = eps
        cols.append((fun(x + dx.reshape(x.shape)) - fun(x - dx.reshape(x.shape))) / (2 * eps))
    return np.stack(cols, axis=-1)
