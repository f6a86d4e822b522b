"""MAP solve of the fusion energy: Levenberg-Marquardt on the sparse normal equations.

The Gauss-Newton matrix J^T J of a window is sparse in a known way: inside a frame a joint
couples only to its bone neighbours and (through the lift) to the pelvis; across frames only to
itself, through the smoothness term (``frame_coupling * I``, within the smoothness order).
:func:`solve_skeleton_system` factorises it by eliminating the joints leaves first (head, wrists,
ankles; then elbows, knees; then shoulders, hips; neck and pelvis last), each joint with all its
frames at once as one 3F x 3F block. Eliminating a joint then couples only its parent and the
pelvis, which were coupled already, so there is no fill beyond them; the joints of one tree
level are eliminated together in one batched Cholesky. One damped step costs about a million
multiply-adds at k=6+3, a fraction of the 45x45 block-banded LDL^T over frames
(:func:`solve_block_banded`, kept for general block-banded systems).

Convergence is declared when a step lowers the energy by less than ``rel_tolerance`` (relative)
or moves no joint coordinate by more than ``step_tolerance_m``. The result always says whether it
converged and why not; it never holds NaN (a step that would produce one is rejected).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from service.fusion.energy import EnergyWeights, SkeletonNormalEquations, WindowEnergy, check_poses
from service.fusion.window import WindowData
from service.skeleton import BONES, NUM_JOINTS, PELVIS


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


@dataclass(frozen=True)
class _SkeletonLayout:
    """The elimination order and where each entry of :class:`SkeletonNormalEquations` goes, for F frames.

    The working buffer holds, per joint j (and a sink slot NUM_JOINTS), ``M[j]`` (3F, 6F + 1) =
    [diagonal block | block to the pelvis | right-hand side] (the pelvis keeps its diagonal block
    in the middle slot), then ``P[j]`` (3F, 3F): the block to j's parent (zero for the pelvis's
    children, whose bone sits in the pelvis slot). Variables of a joint are ordered (frame, x/y/z).
    """

    num_frames: int
    levels: tuple[tuple[np.ndarray, np.ndarray, bool], ...]
    """Per tree level, leaves first: (joints, parents with the pelvis replaced by the sink, parents distinct)."""
    root: tuple[int, ...]
    """The joints factorised last as one dense block: children of the pelvis, then the pelvis."""
    entry_index: np.ndarray
    """Flat buffer index of each value in the order of :meth:`_SkeletonFactoriser.solve`'s ``values``."""
    num_positive: int
    """How many of those values (the joints' own blocks) enter with their sign; the rest are negated."""
    kron_index: np.ndarray
    """(15, 3F, 3F) flat buffer index of every joint's diagonal block (where ``frame_coupling (x) I_3`` goes)."""
    diagonal_index: np.ndarray
    """(15 * 3F,) flat buffer index of the diagonal of every joint's diagonal block (where the damping goes)."""
    size: int


@lru_cache(maxsize=32)
def _skeleton_layout(num_frames: int) -> _SkeletonLayout:
    parent = np.full(NUM_JOINTS, -1)
    bone_of = np.full(NUM_JOINTS, -1)
    frontier = [PELVIS]
    while frontier:
        j = frontier.pop()
        for b, pair in enumerate(BONES):
            for near, far in ((pair[0], pair[1]), (pair[1], pair[0])):
                if near == j and far != PELVIS and parent[far] < 0:
                    parent[far], bone_of[far] = j, b
                    frontier.append(far)
    height = np.zeros(NUM_JOINTS, dtype=int)
    for _ in range(NUM_JOINTS):  # 1 + the tallest child's height; leaves 0
        for j in np.flatnonzero(parent >= 0):
            height[parent[j]] = max(height[parent[j]], height[j] + 1)
    top = height[PELVIS]
    root = tuple(int(j) for j in np.flatnonzero(height == top - 1)) + (PELVIS,)
    if any(parent[j] != PELVIS for j in root[:-1]):
        raise AssertionError("skeleton: the joints factorised with the pelvis must be its children")
    sink = NUM_JOINTS
    levels = []
    for h in range(top - 1):
        joints = np.flatnonzero(height == h)
        parents = np.where(parent[joints] == PELVIS, sink, parent[joints])
        levels.append((joints, parents, len(set(parents.tolist())) == len(parents)))

    n = 3 * num_frames
    width = 2 * n + 1
    m_size = (NUM_JOINTS + 1) * n * width

    def m_index(joint, row, col):
        return (joint * n + row) * width + col

    def p_index(joint, row, col):
        return m_size + (joint * n + row) * n + col

    joints = np.arange(NUM_JOINTS)
    diag_offset = np.where(joints == PELVIS, n, 0)  # column of each joint's diagonal block in M
    f, j, k, l = np.meshgrid(np.arange(num_frames), joints, np.arange(3), np.arange(3), indexing="ij")
    joint_entries = m_index(j, 3 * f + k, diag_offset[j] + 3 * f + l)
    f3, j3, k3 = np.meshgrid(np.arange(num_frames), joints, np.arange(3), indexing="ij")
    lift_joint = np.where(j3 == PELVIS, sink, j3)  # the pelvis's own weight is zero; park it in the sink
    lift_entries = m_index(lift_joint, 3 * f3 + k3, n + 3 * f3 + k3)
    rhs_entries = m_index(j3, 3 * f3 + k3, 2 * n)
    child_of_bone = np.empty(len(BONES), dtype=int)
    child_of_bone[bone_of[bone_of >= 0]] = np.flatnonzero(bone_of >= 0)
    fb, b, kb, lb = np.meshgrid(np.arange(num_frames), np.arange(len(BONES)), np.arange(3), np.arange(3), indexing="ij")
    c = child_of_bone[b]
    to_pelvis = parent[c] == PELVIS
    bone_entries = np.where(
        to_pelvis, m_index(c, 3 * fb + kb, n + 3 * fb + lb), p_index(c, 3 * fb + kb, 3 * fb + lb)
    )
    r, s = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    kron_index = m_index(joints[:, None, None], r, diag_offset[:, None, None] + s)
    diagonal_index = m_index(joints[:, None], np.arange(n), diag_offset[:, None] + np.arange(n)).reshape(-1)
    entry_index = np.concatenate(
        [joint_entries.reshape(-1), lift_entries.reshape(-1), bone_entries.reshape(-1), rhs_entries.reshape(-1)]
    )
    return _SkeletonLayout(
        num_frames, tuple(levels), root, entry_index, joint_entries.size, kron_index, diagonal_index, m_size + NUM_JOINTS * n * n
    )


class _SkeletonFactoriser:
    """Solves damped systems ``(J^T J + lam I) x = -J^T r`` of one window size and frame coupling."""

    def __init__(self, num_frames: int, frame_coupling: np.ndarray):
        self.layout = layout = _skeleton_layout(num_frames)
        kron = np.broadcast_to(np.kron(frame_coupling, np.eye(3)), layout.kron_index.shape)
        nonzero = kron != 0.0
        self.base_index = np.concatenate((layout.kron_index[nonzero], layout.diagonal_index))
        self.base_values = kron[nonzero]
        self.eye = np.eye(3 * num_frames)

    def solve(self, ne: SkeletonNormalEquations, damping: float) -> np.ndarray:
        layout = self.layout
        n_frames = layout.num_frames
        n = 3 * n_frames
        width = 2 * n + 1
        values = np.concatenate(
            (ne.joint_blocks.reshape(-1), np.repeat(ne.lift_weights.reshape(-1), 3), ne.bone_blocks.reshape(-1), ne.jtr.reshape(-1))
        )
        values[layout.num_positive :] *= -1.0  # couplings and the right-hand side -J^T r enter negated
        damp = np.full(layout.diagonal_index.size, damping)
        buf = np.bincount(
            np.concatenate((layout.entry_index, self.base_index)),
            weights=np.concatenate((values, self.base_values, damp)), minlength=layout.size,
        )
        m_size = (NUM_JOINTS + 1) * n * width
        blocks = buf[:m_size].reshape(NUM_JOINTS + 1, n, width)
        to_parent = buf[m_size:].reshape(NUM_JOINTS, n, n)
        factors = []
        for joints, parents, distinct in layout.levels:
            own = blocks[joints]
            try:
                chol = torch.linalg.cholesky(torch.from_numpy(np.ascontiguousarray(own[:, :, :n])))
            except torch.linalg.LinAlgError as e:
                raise np.linalg.LinAlgError("a joint block is not positive definite") from e
            # V = L^-1 [to parent | to pelvis | rhs | I]; V^T V is what eliminating the joint takes off its
            # neighbours, and the last n columns (L^-1) serve the back-substitution.
            # (Built transposed: LAPACK wants the right-hand sides column-major.)
            rhs_t = np.concatenate(
                (np.swapaxes(to_parent[joints], 1, 2), np.swapaxes(own[:, :, n:], 1, 2), np.broadcast_to(self.eye, (len(joints), n, n))),
                axis=1,
            )
            v = torch.linalg.solve_triangular(chol, torch.from_numpy(rhs_t).mT, upper=False).numpy()
            g = np.matmul(np.swapaxes(v[:, :, : 2 * n], 1, 2), v[:, :, :width])  # (B, 2n, 2n + 1)
            if distinct:
                blocks[parents] -= g[:, :n]
            else:
                np.subtract.at(blocks, parents, g[:, :n])
            blocks[PELVIS, :, n:] -= g[:, n:, n:].sum(axis=0)
            factors.append(v)
        root = list(layout.root)
        m = len(root)
        dense = np.zeros((m * n, m * n))
        last = slice((m - 1) * n, m * n)
        for i, joint in enumerate(root[:-1]):
            own = slice(i * n, (i + 1) * n)
            dense[own, own] = blocks[joint, :, :n]
            dense[own, last] = blocks[joint, :, n : 2 * n]
            dense[last, own] = blocks[joint, :, n : 2 * n].T
        dense[last, last] = blocks[PELVIS, :, n : 2 * n]
        try:
            chol = torch.linalg.cholesky(torch.from_numpy(dense))
        except torch.linalg.LinAlgError as e:
            raise np.linalg.LinAlgError("the pelvis block is not positive definite") from e
        x = np.zeros((NUM_JOINTS + 1, n))
        x[root] = torch.cholesky_solve(torch.from_numpy(blocks[root, :, 2 * n].reshape(-1, 1)), chol).numpy().reshape(m, n)
        for (joints, parents, _), v in zip(reversed(layout.levels), reversed(factors)):
            neighbours = np.concatenate((x[parents], np.broadcast_to(x[PELVIS], (len(joints), n)), np.full((len(joints), 1), -1.0)), axis=1)
            t = np.matmul(v[:, :, :width], neighbours[:, :, None])  # -(z - V_p x_p - V_q x_q)
            x[joints] = -np.matmul(np.swapaxes(v[:, :, width:], 1, 2), t)[:, :, 0]
        return x[:NUM_JOINTS].reshape(NUM_JOINTS, n_frames, 3).transpose(1, 0, 2)


def solve_skeleton_system(ne: SkeletonNormalEquations, damping: float = 0.0) -> np.ndarray:
    """Solve ``(J^T J + damping I) x = -J^T r`` for the step x (F, 15, 3) by joint elimination.

    ``ne`` holds J^T J in the skeleton's block form (:class:`SkeletonNormalEquations`). The
    system is split into one 3F x 3F block per joint (all frames of that joint); a joint couples
    to its parent and to the pelvis only. Joints are eliminated leaves first, one tree level per
    batched Cholesky, then the pelvis and its remaining children as one dense block.
    Raises ``numpy.linalg.LinAlgError`` when the damped matrix is not positive definite.
    """
    return _SkeletonFactoriser(ne.jtr.shape[0], ne.frame_coupling).solve(ne, damping)


def solve_map(
    data: WindowData, weights: EnergyWeights, initial_poses_m, options: SolverOptions = SolverOptions()
) -> SolveResult:
    """Minimise the energy over the window's poses from ``initial_poses_m`` (F, 15, 3).

    Levenberg-Marquardt with Nielsen's damping update on the Gauss-Newton matrix plus the
    stretched bones' curvature (it lets steps swing a limb about its joint instead of cutting
    through the sphere of its length, which cuts the iterations by about three), damping that starts at
    ``initial_damping`` times the largest diagonal entry of J^T J, so the first steps stay
    short along the energy's flat directions (depth), and relaxes as the quadratic model
    proves accurate (gain ratio of actual to predicted decrease). Each step is solved by
    :func:`solve_skeleton_system`; the energy and its linearisation come from one
    :class:`~service.fusion.energy.WindowEnergy` built for the window.
    """
    x = check_poses(initial_poses_m, data.num_frames, "initial_poses_m").copy()
    model = WindowEnergy(data, weights)
    point = model.evaluate(x)
    initial_cost = point.cost
    if not np.isfinite(initial_cost):
        return SolveResult(_frozen(x), initial_cost, initial_cost, 0, False, "energy is not finite at the initial poses")
    ne = model.linearise(point, bone_curvature=True)
    factoriser = _SkeletonFactoriser(data.num_frames, ne.frame_coupling)
    cost_now = initial_cost
    diagonal = np.diagonal(ne.joint_blocks, axis1=-2, axis2=-1) + np.diag(ne.frame_coupling)[:, None, None]
    scale = max(float(np.max(diagonal)), 1e-300)
    lam = options.initial_damping * scale
    nu = 2.0
    iterations = 0
    while iterations < options.max_iterations:
        iterations += 1
        step = _damped_step(factoriser, ne, lam)
        if step is None:
            lam, nu = lam * nu, nu * 2.0
            continue
        moved = float(np.max(np.abs(step)))
        predicted = -float(np.sum(ne.jtr * step)) + lam * float(np.sum(step * step))
        x_new = x + step
        trial = model.evaluate(x_new)
        cost = trial.cost
        actual = cost_now - cost
        if np.isfinite(cost) and actual > 0.0 and predicted > 0.0:
            rho = actual / predicted
            x, cost_now = x_new, cost
            if actual <= options.rel_tolerance * max(cost, 1e-300) or moved <= options.step_tolerance_m:
                return SolveResult(_frozen(x), cost, initial_cost, iterations, True, "")
            ne = model.linearise(trial, bone_curvature=True)
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
        else:
            if moved <= options.step_tolerance_m:
                return SolveResult(_frozen(x), cost_now, initial_cost, iterations, True, "")
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e8 * scale:
                return SolveResult(_frozen(x), cost_now, initial_cost, iterations, False, "no descent step found (damping exceeded 1e8)")
    return SolveResult(_frozen(x), cost_now, initial_cost, iterations, False, f"not converged after {options.max_iterations} iterations")


def _damped_step(factoriser: _SkeletonFactoriser, ne: SkeletonNormalEquations, lam: float) -> np.ndarray | None:
    try:
        step = factoriser.solve(ne, lam)
    except np.linalg.LinAlgError:
        return None
    return step if np.all(np.isfinite(step)) else None


def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.array(x)
    x.setflags(write=False)
    return x
