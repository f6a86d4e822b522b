"""The window's damped normal equations as one banded matrix over frames, solved by banded Cholesky.

Variables ordered frame-major (frame, joint, x/y/z): a frame's 45 variables couple among
themselves (its joints, bones, lift and ground blocks) and to the same variable of the frames
within the smoothness order (``frame_coupling * I_45``), so J^T J + lam I is a band matrix of
half-bandwidth ``45 * order`` (90 at the default order 2). LAPACK's banded Cholesky (``dpbtrf``,
through scipy) factors it in about ``N * kd^2`` flops, N = 45 F, linear in the window's frames,
where :func:`service.fusion.solver.solve_skeleton_system`'s dense per-limb blocks grow as F^3
(docs/fusion.md "Speed"). Without scipy the same system is solved by
:func:`service.fusion.solver.solve_block_banded` (a frame-by-frame block LDL^T), or for short
windows by the chain solver.

:class:`BandedLayout` holds, per window size and order, where each value of
:class:`~service.fusion.energy.SkeletonNormalEquations` lands in LAPACK's upper band storage
(column-major, ``ab[kd + i - j, j] = A[i, j]`` for ``i <= j``), so a step is one ``bincount``
scatter, one factorisation and one triangular solve pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core.skeleton import BONES, NUM_JOINTS, PELVIS
from service.fusion.energy import FRAME_VARS, SkeletonNormalEquations

try:  # scipy's LAPACK wrappers; optional (the block LDL^T below is the same solve, slower)
    from scipy.linalg.lapack import dpbtrf as _dpbtrf, dpbtrs as _dpbtrs
except ImportError:  # pragma: no cover - depends on the environment
    _dpbtrf = _dpbtrs = None

HAVE_LAPACK_BANDED = _dpbtrf is not None
"""Whether LAPACK's banded Cholesky (scipy) is available; otherwise :func:`solve_banded` solves the same
system by the reference chain solver (short windows) or the torch block LDL^T (longer ones)."""

FALLBACK_CHAIN_MAX_FRAMES = 12
"""Without scipy, windows of at most this many frames go to the chain solver, which is faster there
than the frame-by-frame block LDL^T (one Python step per frame); longer ones to the block LDL^T."""


@dataclass(frozen=True)
class BandedLayout:
    """Flat indices into the column-major upper band storage (kd + 1, N) of one window size and order.

    The values scattered, in order (as :func:`solve_banded` concatenates them): the joints' own
    blocks (upper triangle, ``joint_keep`` selects them from ``joint_blocks`` flattened), the bone
    blocks (negated; a bone whose parent has the higher index is stored as its mirror entry), the
    lift couplings to the pelvis (negated, 3 per joint and frame; the pelvis is the last joint, so
    they lie above the diagonal), the frame coupling at ``coupling_frames``, then the damping on
    the diagonal.
    """

    num_frames: int
    kd: int
    """Half-bandwidth of the band, variables."""
    joint_keep: np.ndarray
    """(F * 15 * 9,) bool: the joint-block entries on or above the diagonal."""
    index: np.ndarray
    """Flat band index of each scattered value but the damping (joints, bones, lift, coupling)."""
    diagonal_index: np.ndarray
    """(N,) flat band index of the diagonal."""
    coupling_frames: tuple[np.ndarray, np.ndarray]
    """(f, g) frame pairs, g - f = 0..order, whose ``frame_coupling`` multiplies I_45, each repeated per variable."""

    @property
    def size(self) -> int:
        return (self.kd + 1) * self.num_frames * FRAME_VARS


def _band_index(row: np.ndarray, col: np.ndarray, kd: int) -> np.ndarray:
    """Flat index of A[row, col] (row <= col <= row + kd) in column-major (kd + 1, N) upper band storage."""
    if np.any(row > col) or np.any(col - row > kd):
        raise AssertionError("banded layout: an entry outside the upper band")
    return col * (kd + 1) + kd + row - col


@lru_cache(maxsize=32)
def banded_layout(num_frames: int, order: int) -> BandedLayout:
    """The band layout of a window of ``num_frames`` frames whose frames couple within ``order`` frames."""
    n_vars = num_frames * FRAME_VARS
    kd = max(0, min(FRAME_VARS * order, n_vars - 1))
    f, j, k, l = np.meshgrid(np.arange(num_frames), np.arange(NUM_JOINTS), np.arange(3), np.arange(3), indexing="ij")
    row, col = FRAME_VARS * f + 3 * j + k, FRAME_VARS * f + 3 * j + l
    joint_keep = (row <= col).reshape(-1)
    joint_index = _band_index(row.reshape(-1)[joint_keep], col.reshape(-1)[joint_keep], kd)
    fb, b, kb, lb = np.meshgrid(np.arange(num_frames), np.arange(len(BONES)), np.arange(3), np.arange(3), indexing="ij")
    bone_flip = BONES[:, 0] > BONES[:, 1]
    a0, a1 = BONES[b, 0], BONES[b, 1]
    r_bone = FRAME_VARS * fb + 3 * a0 + kb  # entry (parent k, child l) = -bone[f, b, k, l]
    c_bone = FRAME_VARS * fb + 3 * a1 + lb
    flip = bone_flip[b]
    bone_index = _band_index(np.where(flip, c_bone, r_bone).reshape(-1), np.where(flip, r_bone, c_bone).reshape(-1), kd)
    f3, j3, k3 = np.meshgrid(np.arange(num_frames), np.arange(NUM_JOINTS), np.arange(3), indexing="ij")
    others = j3 != PELVIS
    if PELVIS != NUM_JOINTS - 1:
        raise AssertionError("banded layout: the pelvis must be the last joint (its lift couplings lie above the diagonal)")
    lift_index = _band_index(
        (FRAME_VARS * f3 + 3 * j3 + k3)[others], (FRAME_VARS * f3 + 3 * PELVIS + k3)[others], kd
    )
    pairs_f, pairs_g = [], []
    for d in range(0, min(order, num_frames - 1) + 1):
        frames = np.arange(num_frames - d)
        pairs_f.append(np.repeat(frames, FRAME_VARS))
        pairs_g.append(np.repeat(frames + d, FRAME_VARS))
    cf, cg = np.concatenate(pairs_f), np.concatenate(pairs_g)
    var = np.tile(np.arange(FRAME_VARS), cf.size // FRAME_VARS)
    coupling_index = _band_index(FRAME_VARS * cf + var, FRAME_VARS * cg + var, kd)
    diagonal = np.arange(n_vars)
    index = np.concatenate((joint_index, bone_index, lift_index, coupling_index))
    layout = BandedLayout(
        num_frames, kd, joint_keep, index, _band_index(diagonal, diagonal, kd), (cf, cg)
    )
    for shared in (joint_keep, index, layout.diagonal_index, cf, cg):  # cached and shared
        shared.setflags(write=False)
    return layout


def banded_matrix(ne: SkeletonNormalEquations, damping: float) -> np.ndarray:
    """``J^T J + damping I`` of ``ne`` in LAPACK's upper band storage, (kd + 1, N) Fortran-ordered."""
    n_frames = ne.jtr.shape[0]
    layout = banded_layout(n_frames, int(ne.bandwidth))
    cf, cg = layout.coupling_frames
    values = np.concatenate((
        ne.joint_blocks.reshape(-1)[layout.joint_keep],
        -ne.bone_blocks.reshape(-1),
        -np.repeat(ne.lift_weights[:, :PELVIS].reshape(-1), 3),
        ne.frame_coupling[cf, cg],
        np.full(layout.diagonal_index.size, float(damping)),
    ))
    buf = np.bincount(np.concatenate((layout.index, layout.diagonal_index)), weights=values, minlength=layout.size)
    return buf.reshape(n_frames * FRAME_VARS, layout.kd + 1).T


def solve_banded(ne: SkeletonNormalEquations, damping: float = 0.0) -> np.ndarray:
    """Solve ``(J^T J + damping I) x = -J^T r`` for the step x (F, 15, 3) by banded Cholesky over frames.

    The same system as :func:`service.fusion.solver.solve_skeleton_system`. Raises
    ``numpy.linalg.LinAlgError`` when the damped matrix is not positive definite.
    """
    n_frames = ne.jtr.shape[0]
    if not HAVE_LAPACK_BANDED:
        from service.fusion.solver import solve_block_banded, solve_skeleton_system

        if n_frames <= FALLBACK_CHAIN_MAX_FRAMES:
            return solve_skeleton_system(ne, damping)
        banded = ne.block_banded()
        diag = banded.jtj_diag.copy()
        diag[:, np.arange(FRAME_VARS), np.arange(FRAME_VARS)] += damping
        return solve_block_banded(diag, ne.frame_coupling, ne.bandwidth, -banded.jtr).reshape(n_frames, NUM_JOINTS, 3)
    ab = banded_matrix(ne, damping)
    chol, info = _dpbtrf(ab, lower=0, overwrite_ab=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"banded normal equations: not positive definite (LAPACK dpbtrf info {info})")
    x, info = _dpbtrs(chol, -ne.jtr.reshape(-1), lower=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"banded normal equations: solve failed (LAPACK dpbtrs info {info})")
    return x.reshape(n_frames, NUM_JOINTS, 3)
