"""Forecast the subject's next M poses from the estimated past ones (paper section 3.2).

The future poses Y_1..Y_M minimise, with the observed poses fixed,

    E_forecast = w_acc * sum_i || Z_{i+1} - 2 Z_i + Z_{i-1} ||^2 + w_bone * sum_{m, b} (|Y_m,b1 - Y_m,b2|_eps - L_b)^2

where Z is the sequence of the last (at most two) observed poses followed by Y, and the
acceleration sum runs over the triples that contain a future pose. Second differences (not
first) make the minimiser a constant-velocity continuation; the bone term keeps the limbs at
their calibrated lengths. With one observed frame there is no velocity, and the forecast is
the last pose (bones corrected).

Start: the constant-velocity extrapolation with its bones rescaled to length, then a few cheap
local-global sweeps (:func:`_local_global`). Solved by damped Newton (Levenberg-Marquardt with
the exact bone curvature, Cholesky solves); the problem is small (45*M variables) and converges
in a few iterations (typically 1 Cholesky solve for M = 1 and 3-4 for M = 3 at 5 Hz walking; Gauss-Newton
alone converges only linearly here: the residuals stay nonzero).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from service.fusion.energy import BONE_EPS_M2, FRAME_VARS
from core.observation import InputError, checked_array
from service.planning.hessian import bone_hessian_blocks_from_vectors
from core.skeleton import BONE_INCIDENCE as INCIDENCE
from core.skeleton import BONES, NUM_BONES, NUM_JOINTS, PELVIS

_INCIDENCE_T = INCIDENCE.T  # (15, 14): joint j's share of bone b's gradient
_NON_PELVIS = np.flatnonzero(np.arange(NUM_JOINTS) != PELVIS)
_PATH = np.zeros((NUM_JOINTS, NUM_BONES))  # X_j - X_pelvis = _PATH[j] @ v (bone vectors v (14, 3)): the tree path
_PATH[_NON_PELVIS] = np.linalg.inv(INCIDENCE[:, _NON_PELVIS])


@dataclass(frozen=True)
class ForecastSettings:
    """Weights (dimensionless, on metres^2) and solver limits of the forecast."""

    acceleration_weight: float = 1.0
    bone_weight: float = 1.0
    max_iterations: int = 20
    tolerance_m: float = 1e-3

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


@functools.lru_cache(maxsize=16)
def _operators(num_past: int, num_future: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The second-difference operator's past and future parts and ``kron(D_f^T D_f, I_45)`` (read-only, cached)."""
    d_past, d_future = _second_difference(num_past, num_future)
    h = np.kron(d_future.T @ d_future, np.eye(FRAME_VARS))
    for a in (d_past, d_future, h):
        a.setflags(write=False)
    return d_past, d_future, h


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
    y0 = _local_global(past[-1] + velocity * np.arange(1, m + 1)[:, None, None], past, bones, settings, _LOCAL_GLOBAL_ITERATIONS)
    out = _solve(y0, past, bones, settings)
    if not np.isfinite(out).all():
        raise FloatingPointError("forecast_poses: the solver produced non-finite poses")
    return out


class _ForecastProblem:
    """Half the cost, its gradient and its exact Hessian (all scaled by 1/2 alike), vectorised over frames."""

    def __init__(self, past: np.ndarray, bones: np.ndarray, num_future: int, settings: ForecastSettings) -> None:
        k, m = past.shape[0], num_future
        d_past, d_future, h_acc_unit = _operators(k, m)
        self.m, self.bones = m, bones
        self.wa, self.wb = settings.acceleration_weight, settings.bone_weight
        self.d_future = d_future
        self.acc_const = d_past @ past.reshape(k, FRAME_VARS)  # (rows, 45): r_acc = d_future @ Y + acc_const
        self.h_acc = self.wa * h_acc_unit
        self.frames = np.arange(m)

    def cost(self, y: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Cost at y (M, 15, 3), with the bone vectors (M, 14, 3), lengths and residuals (M, 14) for the derivatives."""
        r_acc = self.d_future @ y.reshape(self.m, FRAME_VARS) + self.acc_const
        v = INCIDENCE @ y  # (M, 14, 3) bone vectors
        length = np.sqrt(np.einsum("mbi,mbi->mb", v, v) + BONE_EPS_M2)
        r_b = length - self.bones
        return self.wa * float(np.vdot(r_acc, r_acc)) + self.wb * float(np.vdot(r_b, r_b)), r_acc, v, length

    def derivatives(self, r_acc: np.ndarray, v: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient (45 M,) and Hessian (45 M, 45 M) at the point whose cost() gave these terms."""
        g_bone = _INCIDENCE_T @ ((self.wb * (length - self.bones) / length)[..., None] * v)  # (M, 15, 3)
        grad = self.wa * (self.d_future.T @ r_acc).reshape(-1) + g_bone.reshape(-1)
        # The exact bone curvature (half of it, like grad), so the solve converges quadratically.
        hb = bone_hessian_blocks_from_vectors(v, length, self.bones, 0.5 * self.wb)
        if self.m == 1:
            return grad, self.h_acc + hb[0]
        hess = self.h_acc.copy()
        hess.reshape(self.m, FRAME_VARS, self.m, FRAME_VARS)[self.frames, :, self.frames, :] += hb
        return grad, hess


def _with_bone_lengths(poses_m: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """Poses (M, 15, 3) with every bone rescaled to its calibrated length along the tree from the (fixed) pelvis.

    The solver's start: the constant-velocity extrapolation stretches swinging limbs, and
    starting with the bones at length saves Newton iterations in the worst cases. A bone of
    (near) zero length keeps its vector.
    """
    v = poses_m[:, BONES[:, 0], :] - poses_m[:, BONES[:, 1], :]
    norm = np.sqrt(np.einsum("mbi,mbi->mb", v, v))
    scale = np.where(norm > 1e-9, bones / np.maximum(norm, 1e-300), 1.0)
    return poses_m[:, PELVIS : PELVIS + 1, :] + _PATH @ (scale[..., None] * v)


_BACKTRACKING_HALVINGS = 4
"""How often a Newton step that raises the cost is halved before the solve falls back to damping."""

_LOCAL_GLOBAL_ITERATIONS = 8
"""Local-global sweeps before Newton: they halve the Newton iterations for M = 1 (4 -> 2) at a tenth of their cost."""


@functools.lru_cache(maxsize=16)
def _local_global_matrices(num_past: int, num_future: int, wa: float, wb: float) -> tuple[np.ndarray, ...] | None:
    """The sweeps' constant maps, read-only and cached, or None where A is singular.

    ``A = wa kron(D_f^T D_f, I_15) + wb kron(I_M, E^T E)`` with E the incidence of every future
    frame. Returned: the start without the bone pull ``A^-1 kron(-wa D_f^T D_p, I_15)`` from the
    past joints (15 k,) to the future joints (15 M,), the same to the future bones (14 M,), and
    the bone pull's maps ``A^-1 E^T`` (15 M, 14 M) and ``E A^-1 E^T`` (14 M, 14 M).
    """
    d_past, d_future, _ = _operators(num_past, num_future)
    incidence = np.kron(np.eye(num_future), INCIDENCE)
    a = wa * np.kron(d_future.T @ d_future, np.eye(NUM_JOINTS)) + wb * incidence.T @ incidence
    if np.linalg.matrix_rank(a) < a.shape[0]:
        return None  # one past frame (no acceleration on the first future frame) or no acceleration weight
    inv = np.linalg.inv(a)
    from_past = inv @ np.kron(-wa * (d_future.T @ d_past), np.eye(NUM_JOINTS))
    to_joints = inv @ incidence.T
    matrices = (from_past, incidence @ from_past, to_joints, incidence @ to_joints)
    for matrix in matrices:
        matrix.setflags(write=False)
    return matrices


def _local_global(y: np.ndarray, past: np.ndarray, bones: np.ndarray, settings: ForecastSettings, iterations: int) -> np.ndarray:
    """A few local-global (ARAP-style) sweeps from y (M, 15, 3): a cheap way closer to the minimum before Newton.

    Where the sweeps do not apply (see :func:`_local_global_matrices`) the start is y with its bones
    rescaled to length (the sweeps only use y's bone directions, which that rescaling keeps).

    With unit bone directions u as extra variables, ``|v_b| - L_b`` becomes ``|v_b - L_b u_b|`` at the
    best u (u = v / |v|): fixing u the energy is quadratic in Y with a constant matrix A
    (prefactored, the same for x, y, z): ``Y = A^-1 (acc + wb E^T (L u))``; fixing Y the best u is
    the normalised bone. The sweeps run on the bone vectors ``v = E Y`` alone (``E A^-1 E^T``
    prefactored too), and Y is formed once at the end. Each sweep lowers the energy but converges
    only linearly (a ratio of about 0.75 per sweep for M = 1 and 0.9 for M = 3 at 5 Hz), so Newton
    finishes (and decides convergence).
    """
    m, k = y.shape[0], past.shape[0]
    wa, wb = settings.acceleration_weight, settings.bone_weight
    matrices = _local_global_matrices(k, m, wa, wb) if iterations > 0 else None
    if matrices is None:
        return _with_bone_lengths(y, bones)
    from_past, from_past_to_bones, to_joints, to_bones = matrices
    joints = past.reshape(k * NUM_JOINTS, 3)
    base, base_bones = from_past @ joints, from_past_to_bones @ joints  # Y and its bones without the bone pull
    scaled = (wb * bones)[None].repeat(m, axis=0).reshape(-1)  # (14 M,): the pull wb L_b per unit direction
    to_bones, to_joints = to_bones * scaled, to_joints * scaled
    v = (INCIDENCE @ y).reshape(m * NUM_BONES, 3)
    for i in range(iterations):
        direction = v * (np.maximum(np.einsum("bi,bi->b", v, v), 1e-24) ** -0.5)[:, None]
        if i + 1 < iterations:
            v = base_bones + to_bones @ direction
    return (base + to_joints @ direction).reshape(m, NUM_JOINTS, 3)


def _solve(y0: np.ndarray, past: np.ndarray, bones: np.ndarray, settings: ForecastSettings) -> np.ndarray:
    """Damped Newton (Levenberg-Marquardt) from y0 (M, 15, 3), to within ``tolerance_m`` of the minimiser.

    Newton steps are tried undamped first (the problem is nearly quadratic near the start). A step
    that raises the cost is halved along its direction (a descent direction while the Hessian is
    positive definite: cost evaluations only, no new factorisation) up to
    :data:`_BACKTRACKING_HALVINGS` times; a Hessian that is not positive definite, or a direction
    that halving does not save, is retried with damping (tenfold each time, from 1e-6 of the
    diagonal), and an accepted step lowers it a hundredfold (back to none below 1e-4). The linear
    solves are Cholesky (torch's LAPACK).

    It stops when a step moves no coordinate more than the tolerance, or after an accepted
    undamped full step s with ``|s|^2 <= tolerance * 0.1 * shortest bone``: Newton converges
    quadratically here (the error after a step is about |s|^2 / R, R the radius of the bone
    spheres, at least the shortest bone), so the step that would follow is below the tolerance
    and is not computed (saves one Cholesky of 45 M in most forecasts; tests hold the result
    within the tolerance of a tight solve).
    """
    import torch

    problem = _ForecastProblem(past, bones, y0.shape[0], settings)
    quadratic_scale_m = 0.1 * float(bones.min())
    y = y0
    cost, r_acc, v, length = problem.cost(y)
    grad, hess = problem.derivatives(r_acc, v, length)
    damping = 0.0
    diag = np.arange(y.size)
    for _ in range(settings.max_iterations):
        lhs = hess.copy() if damping > 0.0 else hess
        if damping > 0.0:
            lhs[diag, diag] += damping * (np.abs(hess[diag, diag]) + 1.0)
        chol, info = torch.linalg.cholesky_ex(torch.from_numpy(lhs))
        if int(info) != 0:  # not positive definite (a compressed bone curves negatively; one past frame is singular)
            damping = max(10.0 * damping, 1e-6)
            if damping > 1e8:
                break
            continue
        step = torch.cholesky_solve(torch.from_numpy(-grad)[:, None], chol).numpy()[:, 0].reshape(y.shape)
        moved = float(np.abs(step).max())
        if moved < settings.tolerance_m:
            y = y + step  # already computed; it leaves about |step|^2 / R of the distance
            break
        fraction = 1.0
        for _ in range(_BACKTRACKING_HALVINGS + 1):
            new = problem.cost(y + fraction * step)
            if new[0] <= cost or fraction * moved < settings.tolerance_m:
                break
            fraction *= 0.5
        if new[0] <= cost:
            y, (cost, r_acc, v, length) = y + fraction * step, new
            if damping == 0.0 and fraction == 1.0 and moved * moved <= settings.tolerance_m * quadratic_scale_m:
                break  # in Newton's quadratic regime the next step would be below the tolerance
            grad, hess = problem.derivatives(r_acc, v, length)
            damping = 0.0 if damping < 1e-4 else 0.01 * damping
        else:
            damping = max(10.0 * damping, 1e-6)
            if damping > 1e8:
                break
    return y
