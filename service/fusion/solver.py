"""MAP solve of the fusion energy: Levenberg-Marquardt on the block-banded normal equations.

Frames couple only to their neighbours within the smoothness order (1 or 2 frames), so J^T J is
block-banded with 45x45 blocks and off-diagonal blocks ``c * I``; one damped step costs F small
45x45 inversions (block LDL^T) instead of one (45F)^3 solve.

Convergence is declared when a step lowers the energy by less than ``rel_tolerance`` (relative)
or moves no joint coordinate by more than ``step_tolerance_m``. The result always says whether it
converged and why not; it never holds NaN (a step that would produce one is rejected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from service.fusion.energy import FRAME_VARS, EnergyWeights, NormalEquations, check_poses, energy, normal_equations
from service.fusion.window import WindowData


@dataclass(frozen=True)
class SolverOptions:
    """Levenberg-Marquardt settings (config ``[fusion]``)."""

    max_iterations: int = 30
    rel_tolerance: float = 1e-3
    step_tolerance_m: float = 1e-3
    initial_damping: float = 1e-2
    """Initial damping, relative to the largest diagonal entry of J^T J."""

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("solver options: max_iterations must be >= 1")
        for name in ("rel_tolerance", "step_tolerance_m", "initial_damping"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"solver options: {name} must be positive and finite, got {v!r}")

    @classmethod
    def from_config(cls, section: dict) -> "SolverOptions":
        return cls(
            max_iterations=int(section["max_iterations"]),
            rel_tolerance=float(section["rel_tolerance"]),
            step_tolerance_m=float(section["step_tolerance_m"]),
            initial_damping=float(section["initial_damping"]),
        )


@dataclass(frozen=True)
class SolveResult:
    """A MAP solve: ``poses_m`` (F, 15, 3), final ``cost`` (= E), ``initial_cost``, ``iterations``
    (cost evaluations after the first), ``converged`` and, when not, ``reason``."""

    poses_m: np.ndarray
    cost: float
    initial_cost: float
    iterations: int
    converged: bool
    reason: str


def solve_block_banded(diag: np.ndarray, coupling: np.ndarray, bandwidth: int, rhs: np.ndarray) -> np.ndarray:
    """Solve the symmetric positive-definite block-banded system A x = rhs by a block LDL^T factorisation.

    ``diag`` (F, n, n): diagonal blocks; the block (f, g), f != g, is ``coupling[f, g] * I_n`` and
    zero when |f - g| > ``bandwidth``; ``rhs`` (F, n). Costs F Cholesky-based n x n inversions
    (torch's, about twice as fast as numpy's LU inverse at n = 45). Raises
    ``numpy.linalg.LinAlgError`` when a pivot block is not positive definite.
    """
    n_frames, n = rhs.shape
    diag_t = torch.from_numpy(np.ascontiguousarray(diag))
    rhs_t = torch.from_numpy(np.ascontiguousarray(rhs))
    eye = torch.eye(n, dtype=diag_t.dtype)
    d_inv: list[torch.Tensor] = []
    # u[(i, j)] = L[i, j] D[j] for 0 < i - j <= bandwidth, kept as a float while it is still
    # the scalar identity c * I (always so at i - j == bandwidth); w[(i, j)] = u[(i, j)] D[j]^-1 = L[i, j].
    u: dict[tuple[int, int], torch.Tensor | float] = {}
    w: dict[tuple[int, int], torch.Tensor] = {}

    def times_ut(left: torch.Tensor, right: torch.Tensor | float) -> torch.Tensor:
        return left * right if isinstance(right, float) else left @ right.T

    for j in range(n_frames):
        dj = diag_t[j]
        for k in range(max(0, j - bandwidth), j):
            dj = dj - times_ut(w[(j, k)], u[(j, k)])
        chol, info = torch.linalg.cholesky_ex(dj)
        if int(info) != 0:
            raise np.linalg.LinAlgError(f"pivot block {j} is not positive definite")
        d_inv.append(torch.cholesky_inverse(chol))
        for i in range(j + 1, min(n_frames, j + bandwidth + 1)):
            a: torch.Tensor | float = float(coupling[i, j])
            for k in range(max(0, i - bandwidth), j):
                a = (a * eye if isinstance(a, float) else a) - times_ut(w[(i, k)], u[(j, k)])
            u[(i, j)] = a
            w[(i, j)] = a * d_inv[j] if isinstance(a, float) else a @ d_inv[j]
    y = [rhs_t[i] for i in range(n_frames)]
    for i in range(n_frames):
        for k in range(max(0, i - bandwidth), i):
            y[i] = y[i] - w[(i, k)] @ y[k]
    x: list[torch.Tensor] = [None] * n_frames  # type: ignore[list-item]
    for i in range(n_frames - 1, -1, -1):
        z = d_inv[i] @ y[i]
        for k in range(i + 1, min(n_frames, i + bandwidth + 1)):
            z = z - w[(k, i)].T @ x[k]
        x[i] = z
    return torch.stack(x).numpy()


def solve_map(
    data: WindowData, weights: EnergyWeights, initial_poses_m, options: SolverOptions = SolverOptions()
) -> SolveResult:
    """Minimise the energy over the window's poses from ``initial_poses_m`` (F, 15, 3).

    Levenberg-Marquardt with Nielsen's damping update on the Gauss-Newton matrix plus the
    stretched bones' curvature (it lets steps swing a limb about its joint instead of cutting
    through the sphere of its length, which cuts the iterations by about three), damping that starts at
    ``initial_damping`` times the largest diagonal entry of J^T J, so the first steps stay
    short along the energy's flat directions (depth), and relaxes as the quadratic model
    proves accurate (gain ratio of actual to predicted decrease).
    """
    x = check_poses(initial_poses_m, data.num_frames, "initial_poses_m").copy()
    ne = normal_equations(x, data, weights, bone_curvature=True)
    initial_cost = ne.cost
    if not np.isfinite(initial_cost):
        return SolveResult(_frozen(x), initial_cost, initial_cost, 0, False, "energy is not finite at the initial poses")
    idx = np.arange(FRAME_VARS)
    scale = max(float(np.max(ne.jtj_diag[:, idx, idx])), 1e-300)
    lam = options.initial_damping * scale
    nu = 2.0
    iterations = 0
    while iterations < options.max_iterations:
        iterations += 1
        step = _damped_step(ne, lam)
        if step is None:
            lam, nu = lam * nu, nu * 2.0
            continue
        moved = float(np.max(np.abs(step)))
        predicted = -float(np.sum(ne.jtr * step)) + lam * float(np.sum(step * step))
        x_new = x + step.reshape(x.shape)
        cost = energy(x_new, data, weights)
        actual = ne.cost - cost
        if np.isfinite(cost) and actual > 0.0 and predicted > 0.0:
            rho = actual / predicted
            x = x_new
            ne = normal_equations(x, data, weights, bone_curvature=True)
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if actual <= options.rel_tolerance * max(ne.cost, 1e-300) or moved <= options.step_tolerance_m:
                return SolveResult(_frozen(x), ne.cost, initial_cost, iterations, True, "")
        else:
            if moved <= options.step_tolerance_m:
                return SolveResult(_frozen(x), ne.cost, initial_cost, iterations, True, "")
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e8 * scale:
                return SolveResult(_frozen(x), ne.cost, initial_cost, iterations, False, "no descent step found (damping exceeded 1e8)")
    return SolveResult(_frozen(x), ne.cost, initial_cost, iterations, False, f"not converged after {options.max_iterations} iterations")


def _damped_step(ne: NormalEquations, lam: float) -> np.ndarray | None:
    idx = np.arange(FRAME_VARS)
    diag = ne.jtj_diag.copy()
    diag[:, idx, idx] += lam
    try:
        step = solve_block_banded(diag, ne.frame_coupling, ne.bandwidth, -ne.jtr)
    except np.linalg.LinAlgError:
        return None
    return step if np.all(np.isfinite(step)) else None


def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.array(x)
    x.setflags(write=False)
    return x
