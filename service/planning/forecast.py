"""Forecast the subject's next M poses from the estimated past ones (paper section 3.2).

The future poses Y_1..Y_M minimise, with the observed poses fixed,

    E_forecast = w_acc * sum_i || Z_{i+1} - 2 Z_i + Z_{i-1} ||^2 + w_bone * sum_{m, b} (|Y_m,b1 - Y_m,b2|_eps - L_b)^2

where Z is the sequence of the last (at most two) observed poses followed by Y, and the
acceleration sum runs over the triples that contain a future pose. Second differences (not
first) make the minimiser a constant-velocity continuation; the bone term keeps the limbs at
their calibrated lengths. With one observed frame there is no velocity, and the forecast is
the last pose (bones corrected).

Solved by damped Newton (Levenberg-Marquardt with the exact bone curvature) from the
constant-velocity extrapolation; the problem is small (45*M variables) and converges in a few
iterations (Gauss-Newton alone converges only linearly here: the residuals stay nonzero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.fusion.energy import BONE_EPS_M2, FRAME_VARS
from service.observation import InputError, checked_array
from service.planning.hessian import bone_hessian_blocks
from service.skeleton import BONES, NUM_BONES, NUM_JOINTS


@dataclass(frozen=True)
class ForecastSettings:
    """Weights (dimensionless, on metres^2) and solver limits of the forecast."""

    acceleration_weight: float = 1.0
    bone_weight: float = 1.0
    max_iterations: int = 20
    tolerance_m: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("acceleration_weight", "bone_weight", "tolerance_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"forecast: {name} must be finite and >= 0, got {v!r}")
        if self.max_iterations < 1:
            raise ValueError(f"forecast: max_iterations must be >= 1, got {self.max_iterations}")

    @classmethod
    def from_config(cls, section: dict) -> "ForecastSettings":
        """From the ``[planning.forecast]`` table."""
        return cls(
            acceleration_weight=float(section["acceleration_weight"]),
            bone_weight=float(section["bone_weight"]),
            max_iterations=int(section["max_iterations"]),
            tolerance_m=float(section["tolerance_m"]),
        )


def _second_difference(num_past: int, num_future: int) -> tuple[np.ndarray, np.ndarray]:
    """Second-difference operator rows over [past (num_past), future]: (rows, past coeffs), (rows, future coeffs)."""
    n = num_past + num_future
    rows = [i for i in range(1, n - 1) if i + 1 >= num_past]  # triples (i-1, i, i+1) touching the future
    d = np.zeros((len(rows), n))
    for r, i in enumerate(rows):
        d[r, i - 1 : i + 2] = (1.0, -2.0, 1.0)
    return d[:, :num_past], d[:, num_past:]


def forecast_poses(past_poses_m, bone_lengths_m, num_future: int, settings: ForecastSettings = ForecastSettings()) -> np.ndarray:
    """Future poses (M, 15, 3) NED metres continuing past poses (k, 15, 3) (oldest first) with bones (14,)."""
    past = checked_array("past_poses_m", past_poses_m, (None, NUM_JOINTS, 3))
    if past.shape[0] < 1:
        raise InputError("past_poses_m: need at least one past pose")
    bones = checked_array("bone_lengths_m", bone_lengths_m, (NUM_BONES,))
    if num_future < 1:
        raise InputError(f"num_future: must be >= 1, got {num_future}")
    past = past[-2:]
    k, m = past.shape[0], num_future
    velocity = past[-1] - past[-2] if k == 2 else np.zeros_like(past[-1])
    y = past[-1] + velocity * np.arange(1, m + 1)[:, None, None]

    d_past, d_future = _second_difference(k, m)
    wa, wb = settings.acceleration_weight, settings.bone_weight
    # Acceleration residuals are linear: r = d_future @ Y + d_past @ P (per coordinate).
    acc_const = np.einsum("rp,pv->rv", d_past, past.reshape(k, FRAME_VARS))
    h_acc = wa * np.kron(d_future.T @ d_future, np.eye(FRAME_VARS))

    def cost_and_normal(y_flat: np.ndarray):
        yy = y_flat.reshape(m, NUM_JOINTS, 3)
        r_acc = d_future @ y_flat.reshape(m, FRAME_VARS) + acc_const  # (rows, 45)
        v = yy[:, BONES[:, 0], :] - yy[:, BONES[:, 1], :]
        length = np.sqrt(np.sum(v * v, axis=-1) + BONE_EPS_M2)
        r_b = length - bones  # (M, 14)
        cost = wa * float(np.sum(r_acc**2)) + wb * float(np.sum(r_b**2))
        unit = v / length[..., None]
        jb = np.zeros((m, NUM_BONES, m, NUM_JOINTS, 3))
        frames, idx = np.arange(m), np.arange(NUM_BONES)
        jb[frames[:, None], idx[None, :], frames[:, None], BONES[None, :, 0], :] = unit
        jb[frames[:, None], idx[None, :], frames[:, None], BONES[None, :, 1], :] = -unit
        jb = jb.reshape(m * NUM_BONES, m * FRAME_VARS)
        grad = wa * (d_future.T @ r_acc).reshape(-1) + wb * jb.T @ r_b.reshape(-1)
        # Newton: the exact bone curvature (half of it, like grad), so the solve converges quadratically.
        hb = bone_hessian_blocks(yy, bones, 0.5 * wb)
        hess = h_acc.copy()
        for f in range(m):
            hess[f * FRAME_VARS : (f + 1) * FRAME_VARS, f * FRAME_VARS : (f + 1) * FRAME_VARS] += hb[f]
        return cost, grad, hess

    x = y.reshape(-1)
    cost, grad, hess = cost_and_normal(x)
    damping = 1e-2  # relative to the Hessian's diagonal; rejected steps raise it tenfold
    eye = np.eye(x.size)
    for _ in range(settings.max_iterations):
        step = np.linalg.solve(hess + damping * (np.diag(np.diag(hess)) + eye), -grad)
        if np.max(np.abs(step)) < settings.tolerance_m:
            break
        new_cost, new_grad, new_hess = cost_and_normal(x + step)
        if new_cost <= cost:
            x, cost, grad, hess = x + step, new_cost, new_grad, new_hess
            damping = max(damping * 0.1, 1e-12)
        else:
            damping *= 10.0
            if damping > 1e8:
                break
    out = x.reshape(m, NUM_JOINTS, 3)
    if not np.all(np.isfinite(out)):
        raise FloatingPointError("forecast_poses: the solver produced non-finite poses")
    return out
