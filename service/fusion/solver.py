"""MAP solve of the fusion energy: Levenberg-Marquardt on the sparse normal equations.

Each damped step is solved by banded Cholesky over frames (:mod:`service.fusion.banded`, the
default, ``linear_solver = "banded"``), or by the hub-and-chain elimination below
(``"reference"``, kept for the side-by-side benchmark and the agreement tests).

The Gauss-Newton matrix J^T J of a window is sparse in a known way: inside a frame a joint
couples only to its bone neighbours and (through the lift) to the pelvis; across frames only to
itself, through the smoothness term (``frame_coupling * I``, within the smoothness order).
:func:`solve_skeleton_system` takes the two hubs out (the pelvis, which every lift term touches,
and the neck); the rest falls apart into five unbranched chains (head; two arms; two legs), each
with all its frames one dense block. One batched Cholesky eliminates the chains onto the hubs,
one dense 6F x 6F Cholesky solves the hubs, and a batched triangular solve gives the chains back:
a fixed handful of LAPACK calls per step, which at these sizes (3F x 3F per joint) is what costs,
more than the flops (:func:`solve_block_banded`, the 45x45 block-banded LDL^T over frames, is
kept for general block-banded systems).

Convergence is declared when a step lowers the energy by less than ``rel_tolerance`` (relative)
or moves no joint coordinate by more than ``step_tolerance_m``. The result always says whether it
converged and why not; it never holds NaN (a step that would produce one is rejected).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from service.fusion.banded import solve_banded
from service.fusion.energy import EnergyWeights, SkeletonNormalEquations, WindowEnergy, check_poses
from service.fusion.window import WindowData
from core.skeleton import BONES, NUM_JOINTS, PELVIS


LINEAR_SOLVERS = ("banded", "reference")
"""The choices of :attr:`SolverOptions.linear_solver` (config ``fusion.linear_solver``)."""


@dataclass(frozen=True)
class SolverOptions:
    """Levenberg-Marquardt settings (config ``[fusion]``)."""

    max_iterations: int = 30
    rel_tolerance: float = 0.3
    step_tolerance_m: float = 1e-3
    initial_damping: float = 1e-5
    """Initial damping, relative to the largest diagonal entry of J^T J."""
    linear_solver: str = "banded"
    """How each damped step is solved: ``"banded"``, banded Cholesky over frames
    (:func:`service.fusion.banded.solve_banded`, linear in the window's frames), or ``"reference"``,
    the hub-and-chain elimination :func:`solve_skeleton_system` (dense per-limb blocks, cubic in
    the frames). The same system: the iterates agree to rounding."""

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("solver options: max_iterations must be >= 1")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"solver options: linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}")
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
            linear_solver=str(section["linear_solver"]),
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
    """Where each entry of :class:`SkeletonNormalEquations` goes in the factoriser's buffer, for F frames.

    The skeleton minus its two hubs (the pelvis, which every lift term couples to, and the neck)
    falls apart into chains (head; shoulder-elbow-wrist; hip-knee-ankle), each of at most
    ``chain_length`` joints; shorter chains are padded with identity slots. Variables of a joint
    are ordered (frame, x/y/z), n = 3F per joint. The flat buffer holds, in order:

    * ``chains`` (C, L n, L n): each chain's own block of the damped matrix;
    * ``coupling`` (C, L n, 2 n): each chain's block to the hubs [neck | pelvis];
    * ``chain_rhs`` (C, L n);
    * ``hub`` (2 n, 2 n) and ``hub_rhs`` (2 n).
    """

    num_frames: int
    chains: np.ndarray
    """(C, L) joint of each chain slot, -1 for a padding slot."""
    hubs: tuple[int, int]
    entry_index: np.ndarray
    """Flat buffer index of each value in the order of :meth:`_SkeletonFactoriser.solve`'s ``values``; -1 = not stored."""
    num_positive: int
    """How many of those values (the joints' own blocks) enter with their sign; the rest are negated."""
    kron_index: np.ndarray
    """(15, 3F, 3F) flat buffer index of every joint's diagonal block (where ``frame_coupling (x) I_3`` goes)."""
    diagonal_index: np.ndarray
    """(15 * 3F,) flat buffer index of the diagonal of every joint's diagonal block (where the damping goes)."""
    padding_index: np.ndarray
    """Flat buffer index of the diagonal of the padding slots (set to 1)."""
    offsets: tuple[int, int, int, int, int]
    """Start of coupling, chain_rhs, hub, hub_rhs, and the total size."""


def _chains_of_skeleton() -> tuple[np.ndarray, tuple[int, int]]:
    """The chains left when the pelvis and the neck are taken out of the bone tree, each ordered from its hub outward."""
    from core.skeleton import NECK

    hubs = (NECK, PELVIS)
    neighbours: dict[int, set[int]] = {j: set() for j in range(NUM_JOINTS)}
    for a, b in BONES:
        neighbours[int(a)].add(int(b))
        neighbours[int(b)].add(int(a))
    chains = []
    for hub in hubs:
        for first in sorted(neighbours[hub] - set(hubs)):
            chain, previous = [first], hub
            while True:
                onward = neighbours[chain[-1]] - {previous}
                if len(onward) > 1 or onward & set(hubs):
                    raise AssertionError("skeleton: every limb off the neck and pelvis must be an unbranched chain")
                if not onward:
                    break
                previous = chain[-1]
                chain.append(onward.pop())
            chains.append(chain)
    if sorted(j for c in chains for j in c) != sorted(set(range(NUM_JOINTS)) - set(hubs)):
        raise AssertionError("skeleton: the chains must cover every joint but the hubs exactly once")
    length = max(len(c) for c in chains)
    table = np.full((len(chains), length), -1)
    for i, c in enumerate(chains):
        table[i, : len(c)] = c
    return table, hubs


@lru_cache(maxsize=32)
def _skeleton_layout(num_frames: int) -> _SkeletonLayout:
    chains, hubs = _chains_of_skeleton()
    n_chains, length = chains.shape
    n = 3 * num_frames
    ln = length * n
    o_coupling = n_chains * ln * ln
    o_chain_rhs = o_coupling + n_chains * ln * 2 * n
    o_hub = o_chain_rhs + n_chains * ln
    o_hub_rhs = o_hub + 4 * n * n
    size = o_hub_rhs + 2 * n
    chain_of = np.full(NUM_JOINTS, -1)
    slot_of = np.full(NUM_JOINTS, -1)
    for c in range(n_chains):
        for s in range(length):
            if chains[c, s] >= 0:
                chain_of[chains[c, s]], slot_of[chains[c, s]] = c, s
    hub_of = np.full(NUM_JOINTS, -1)
    hub_of[list(hubs)] = [0, 1]

    def matrix_index(a, b, row, col):
        """Flat index of the entry (joint a, variable row) x (joint b, variable col); -1 where its mirror is stored instead."""
        a, b, row, col = np.broadcast_arrays(a, b, row, col)
        ca, cb = chain_of[a], chain_of[b]
        same_chain = (ca >= 0) & (ca == cb)
        to_hub = (ca >= 0) & (cb < 0)
        both_hubs = (ca < 0) & (cb < 0)
        r_chain = slot_of[a] * n + row
        idx = np.full(a.shape, -1)
        idx = np.where(same_chain, (ca * ln + r_chain) * ln + slot_of[b] * n + col, idx)
        idx = np.where(to_hub, o_coupling + (ca * ln + r_chain) * 2 * n + hub_of[b] * n + col, idx)
        idx = np.where(both_hubs, o_hub + (hub_of[a] * n + row) * 2 * n + hub_of[b] * n + col, idx)
        return idx

    def rhs_index(a, row):
        a, row = np.broadcast_arrays(a, row)
        return np.where(chain_of[a] >= 0, o_chain_rhs + chain_of[a] * ln + slot_of[a] * n + row, o_hub_rhs + hub_of[a] * n + row)

    joints = np.arange(NUM_JOINTS)
    f, j, k, l = np.meshgrid(np.arange(num_frames), joints, np.arange(3), np.arange(3), indexing="ij")
    joint_entries = matrix_index(j, j, 3 * f + k, 3 * f + l)
    f3, j3, k3 = np.meshgrid(np.arange(num_frames), joints, np.arange(3), indexing="ij")
    # The lift couples each joint to the pelvis (the pelvis's own weight is zero); both orientations are offered.
    lift_entries = np.concatenate([matrix_index(j3, PELVIS, 3 * f3 + k3, 3 * f3 + k3), matrix_index(PELVIS, j3, 3 * f3 + k3, 3 * f3 + k3)])
    fb, b, kb, lb = np.meshgrid(np.arange(num_frames), np.arange(len(BONES)), np.arange(3), np.arange(3), indexing="ij")
    a0, a1 = BONES[b, 0], BONES[b, 1]
    bone_entries = np.concatenate([matrix_index(a0, a1, 3 * fb + kb, 3 * fb + lb), matrix_index(a1, a0, 3 * fb + lb, 3 * fb + kb)])
    rhs_entries = rhs_index(j3, 3 * f3 + k3)
    r, s = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    kron_index = matrix_index(joints[:, None, None], joints[:, None, None], r, s)
    diagonal_index = matrix_index(joints[:, None], joints[:, None], np.arange(n), np.arange(n)).reshape(-1)
    pad_c, pad_s = np.nonzero(chains < 0)
    padding_index = ((pad_c[:, None] * ln + pad_s[:, None] * n + np.arange(n)) * ln + pad_s[:, None] * n + np.arange(n)).reshape(-1)
    entry_index = np.concatenate(
        [joint_entries.reshape(-1), lift_entries.reshape(-1), bone_entries.reshape(-1), rhs_entries.reshape(-1)]
    )
    return _SkeletonLayout(
        num_frames, chains, hubs, entry_index, joint_entries.size, kron_index, diagonal_index, padding_index,
        (o_coupling, o_chain_rhs, o_hub, o_hub_rhs, size),
    )


class _SkeletonFactoriser:
    """Solves damped systems ``(J^T J + lam I) x = -J^T r`` of one window size and frame coupling.

    Eliminates the chains (one batched Cholesky of C blocks of L x 3F rows) onto the two hubs
    (neck and pelvis, one dense 6F x 6F Cholesky), then back-substitutes: a fixed handful of
    LAPACK calls per step whatever the window size, which at these sizes costs less than the
    flops a finer elimination would save.
    """

    def __init__(self, num_frames: int, frame_coupling: np.ndarray):
        self.layout = layout = _skeleton_layout(num_frames)
        kron = np.broadcast_to(np.kron(frame_coupling, np.eye(3)), layout.kron_index.shape)
        nonzero = kron != 0.0
        keep = layout.entry_index >= 0
        self.entry_keep = keep
        self.index = np.concatenate((layout.entry_index[keep], layout.kron_index[nonzero], layout.padding_index, layout.diagonal_index))
        self.base_values = np.concatenate((kron[nonzero], np.ones(layout.padding_index.size)))
        self.sign = np.where(np.arange(layout.entry_index.size) < layout.num_positive, 1.0, -1.0)[keep]
        for shared in (self.entry_keep, self.index, self.base_values, self.sign):  # cached and shared (_factoriser)
            shared.setflags(write=False)

    def solve(self, ne: SkeletonNormalEquations, damping: float) -> np.ndarray:
        layout = self.layout
        n_frames = layout.num_frames
        n = 3 * n_frames
        n_chains, length = layout.chains.shape
        ln = length * n
        o_coupling, o_chain_rhs, o_hub, o_hub_rhs, size = layout.offsets
        lift = np.repeat(ne.lift_weights.reshape(-1), 3)
        bone = ne.bone_blocks.reshape(-1)
        values = np.concatenate((ne.joint_blocks.reshape(-1), lift, lift, bone, bone, ne.jtr.reshape(-1)))[self.entry_keep]
        values *= self.sign  # couplings and the right-hand side -J^T r enter negated
        buf = np.bincount(
            self.index,
            weights=np.concatenate((values, self.base_values, np.full(layout.diagonal_index.size, damping))),
            minlength=size,
        )
        chains = torch.from_numpy(buf[:o_coupling].reshape(n_chains, ln, ln))
        right = np.concatenate(
            (buf[o_coupling:o_chain_rhs].reshape(n_chains, ln, 2 * n), buf[o_chain_rhs:o_hub].reshape(n_chains, ln, 1)), axis=2
        )
        chol, info = torch.linalg.cholesky_ex(chains)
        if info.any():
            raise np.linalg.LinAlgError("a limb block is not positive definite")
        v = torch.linalg.solve_triangular(chol, torch.from_numpy(right), upper=False)  # L^-1 [to hubs | rhs]
        taken = (v[:, :, : 2 * n].mT @ v).sum(0).numpy()  # what eliminating the chains takes off the hubs
        hub = buf[o_hub:o_hub_rhs].reshape(2 * n, 2 * n) - taken[:, : 2 * n]
        hub_rhs = buf[o_hub_rhs:] - taken[:, 2 * n]
        hub_chol, info = torch.linalg.cholesky_ex(torch.from_numpy(hub))
        if int(info) != 0:
            raise np.linalg.LinAlgError("the neck and pelvis block is not positive definite")
        x_hub = torch.cholesky_solve(torch.from_numpy(hub_rhs[:, None]), hub_chol)
        chain_part = v[:, :, 2 * n :] - v[:, :, : 2 * n] @ x_hub
        x_chain = torch.linalg.solve_triangular(chol.mT, chain_part, upper=True).numpy().reshape(n_chains * length, n)
        x = np.empty((NUM_JOINTS, n))
        slots = layout.chains.reshape(-1)
        x[slots[slots >= 0]] = x_chain[slots >= 0]
        x[list(layout.hubs)] = x_hub.numpy().reshape(2, n)
        return x.reshape(NUM_JOINTS, n_frames, 3).transpose(1, 0, 2)


def _factoriser(frame_coupling: np.ndarray) -> _SkeletonFactoriser:
    """The factoriser for a frame coupling (F, F); windows of one size and weights share one."""
    coupling = np.ascontiguousarray(frame_coupling, dtype=float)
    return _cached_factoriser(coupling.shape[0], coupling.tobytes())


@lru_cache(maxsize=32)
def _cached_factoriser(num_frames: int, coupling_bytes: bytes) -> _SkeletonFactoriser:
    coupling = np.frombuffer(coupling_bytes, dtype=float).reshape(num_frames, num_frames)
    return _SkeletonFactoriser(num_frames, coupling)


def solve_skeleton_system(ne: SkeletonNormalEquations, damping: float = 0.0) -> np.ndarray:
    """Solve ``(J^T J + damping I) x = -J^T r`` for the step x (F, 15, 3) by joint elimination.

    ``ne`` holds J^T J in the skeleton's block form (:class:`SkeletonNormalEquations`). The
    system is split into one 3F x 3F block per joint (all frames of that joint); a joint couples
    to its bone neighbours and to the pelvis only. The limbs (chains between the neck or pelvis
    and an extremity) are eliminated in one batched Cholesky, then the neck and pelvis as one
    dense block (:class:`_SkeletonFactoriser`).
    Raises ``numpy.linalg.LinAlgError`` when the damped matrix is not positive definite.
    """
    return _factoriser(ne.frame_coupling).solve(ne, damping)


def solve_map(
    data: WindowData, weights: EnergyWeights, initial_poses_m, options: SolverOptions = SolverOptions()
) -> SolveResult:
    """Minimise the energy over the window's poses from ``initial_poses_m`` (F, 15, 3).

    Levenberg-Marquardt with Nielsen's damping update on the Gauss-Newton matrix plus the
    stretched bones' curvature (it lets steps swing a limb about its joint instead of cutting
    through the sphere of its length, which cuts the iterations by about three), damping that starts at
    ``initial_damping`` times the largest diagonal entry of J^T J and follows the gain ratio
    of actual to predicted decrease. The warm-started window is close to its minimum, so the
    default starts almost undamped (1e-5: about 4 iterations per update at k=6+3 to a relative
    tolerance of 3e-3, against 6.5 from 1e-2, with the same error; 2.3 at the default 0.3, which
    docs/fusion.md shows costs no accuracy, since the next windows solve each frame again); a bad
    step only raises the damping. Each step is solved by
    :func:`~service.fusion.banded.solve_banded` (or, with ``linear_solver = "reference"``,
    :func:`solve_skeleton_system`: the same system); the energy and its linearisation come from one
    :class:`~service.fusion.energy.WindowEnergy` built for the window.
    """
    x = check_poses(initial_poses_m, data.num_frames, "initial_poses_m").copy()
    model = WindowEnergy(data, weights)
    point = model.evaluate(x)
    initial_cost = point.cost
    if not np.isfinite(initial_cost):
        return SolveResult(_frozen(x), initial_cost, initial_cost, 0, False, "energy is not finite at the initial poses")
    ne = model.linearise(point, bone_curvature=True)
    solve = solve_banded if options.linear_solver == "banded" else _factoriser(ne.frame_coupling).solve
    cost_now = initial_cost
    diagonal = np.diagonal(ne.joint_blocks, axis1=-2, axis2=-1) + np.diag(ne.frame_coupling)[:, None, None]
    scale = max(float(np.max(diagonal)), 1e-300)
    lam = options.initial_damping * scale
    nu = 2.0
    iterations = 0
    while iterations < options.max_iterations:
        iterations += 1
        step = _damped_step(solve, ne, lam)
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


def _damped_step(solve, ne: SkeletonNormalEquations, lam: float) -> np.ndarray | None:
    try:
        step = solve(ne, lam)
    except np.linalg.LinAlgError:
        return None
    return step if np.all(np.isfinite(step)) else None


def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.array(x)
    x.setflags(write=False)
    return x
