"""Cholesky and selected inversion of block-tridiagonal SPD matrices whose off-diagonal blocks are scalar x I.

The decision Hessian with first-difference smoothness has this shape over frames: a dense
(45, 45) block per frame and ``K[i, i+1] I_45`` between neighbouring frames. Eliminating frame
by frame (the block Cholesky in frame order),

    P_0 = T_0,    P_i = T_i - beta_{i-1}^2 P_{i-1}^-1,    L_ii = chol(P_i),

gives exactly the pivots of the dense Cholesky (the diagonal of L_ii) and
``logdet = sum_i logdet P_i``. The diagonal blocks of the inverse follow backwards
(Takahashi's recursion, specialised to scalar couplings)::

    Sigma_{n-1,n-1} = P_{n-1}^-1,
    Sigma_ii        = P_i^-1 + beta_i^2 P_i^-1 Sigma_{i+1,i+1} P_i^-1,
    Sigma_{i,n-1}   = -beta_i P_i^-1 Sigma_{i+1,n-1}            (the last block column).

The trace needs no backward sweep. With the block LDL^T factorisation (L_{i+1,i} = beta_i P_i^-1),
``tr(H^-1 W) = sum_i tr(P_i^-1 V_i)`` for W = diag(V_0, I, ..., I), where V_i is the diagonal
block of L^-1 diag(V_0, I, ...) L^-T, which the elimination carries forward::

    V_{i+1} = I + beta_i^2 P_i^-1 V_i P_i^-1          (:func:`inverse_trace`).

A few (b, b) products per frame replace a dense (n b)^3 factorisation and inverse, and every
step is batched over leading dimensions (the candidates). Pure numerics; the LAPACK calls go
through torch (batched Cholesky and triangular solves).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["BlockTridiagonalFactor", "InverseTrace", "factorise", "inverse_trace", "selected_inverse"]


@dataclass(frozen=True)
class BlockTridiagonalFactor:
    """The frame-by-frame factorisation of a batch (...,) of block-tridiagonal matrices (n blocks of size b).

    * ``ok`` (...,) bool: positive definite (every P_i had a Cholesky factor). Where False the
      other fields of that batch entry are meaningless (finite placeholders).
    * ``pivots`` (..., n b): squared diagonal of the Cholesky factor, in frame order.
    * ``logdet`` (...,): log-determinant.
    * ``p_inv`` (..., n, b, b): P_i^-1; ``couplings`` (n - 1,): the beta_i.
    """

    ok: np.ndarray
    pivots: np.ndarray
    logdet: np.ndarray
    p_inv: np.ndarray
    couplings: np.ndarray


def factorise(diagonal_blocks: np.ndarray, couplings: np.ndarray) -> BlockTridiagonalFactor:
    """Factorise matrices with diagonal blocks (..., n, b, b) and off-diagonal blocks ``couplings[i] I`` on (i, i+1), (i+1, i)."""
    t, beta = _blocks_and_couplings(diagonal_blocks, couplings)
    n, b, lead = t.shape[-3], t.shape[-1], t.shape[:-3]
    ok = np.ones(lead, dtype=bool)
    pivots = np.empty(lead + (n, b))
    p_inv = np.empty_like(t)
    eye = _eye(b)
    p = np.ascontiguousarray(t[..., 0, :, :])
    for i in range(n):
        upper = _pivot_cholesky(p, ok, eye)
        pivots[..., i, :] = np.diagonal(upper.numpy(), axis1=-2, axis2=-1)
        inv = _inverse_from_cholesky(upper, eye).numpy()
        p_inv[..., i, :, :] = inv
        if i + 1 < n:
            p = t[..., i + 1, :, :] - beta[i] ** 2 * inv
    pivots *= pivots
    pivots = pivots.reshape(lead + (n * b,))
    return BlockTridiagonalFactor(ok, pivots, np.sum(np.log(pivots), axis=-1), p_inv, beta)


def _blocks_and_couplings(diagonal_blocks, couplings) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(diagonal_blocks, dtype=float)
    beta = np.asarray(couplings, dtype=float).reshape(-1)
    n = t.shape[-3]
    if beta.shape != (n - 1,):
        raise ValueError(f"blocktri: expected {n - 1} couplings for {n} blocks, got {beta.shape}")
    return t, beta


def _pivot_cholesky(p: np.ndarray, ok: np.ndarray, eye):
    """Upper Cholesky factors U (torch, P = U^T U) of pivots p (..., b, b); entries that are not positive
    definite are flagged in ``ok`` (in place) and continue on the identity, so that nothing non-finite appears.

    The upper factor, because torch computes it faster here and the solves below take it as it is."""
    import torch

    upper, info = torch.linalg.cholesky_ex(torch.from_numpy(p), upper=True)
    info = info.numpy()
    if info.any():
        good = np.asarray(info == 0)
        ok &= good
        upper = torch.where(torch.from_numpy(good)[..., None, None], upper, eye)
    return upper


@dataclass(frozen=True)
class InverseTrace:
    """``tr(H^-1 W)`` of a batch (...,) of block-tridiagonal matrices by one forward sweep (:func:`inverse_trace`).

    * ``ok`` (...,) bool, ``pivots`` (..., n b): as in :class:`BlockTridiagonalFactor`.
    * ``trace`` (...,): tr(H^-1 W), W = diag(V_0, I, ..., I).
    * ``last_inverse`` (..., b, b): P_{n-1}^-1 (the Schur complement's inverse for the frames after these),
      or None where it was not asked for; ``last_weight`` (..., b, b): V_{n-1}.
    """

    ok: np.ndarray
    pivots: np.ndarray
    trace: np.ndarray
    last_inverse: np.ndarray | None
    last_weight: np.ndarray


def inverse_trace(diagonal_blocks: np.ndarray, couplings: np.ndarray, first_weight: np.ndarray | None = None,
                  last_inverse: bool = False) -> InverseTrace:
    """tr(H^-1 W) for matrices as in :func:`factorise`, W = diag(``first_weight`` (b, b) SPD, default I; I, ..., I).

    Where the last V is shared by the whole batch (one block and an unbatched ``first_weight``) its
    term is ``|L^-1 R|_F^2`` with R R^T = V: one triangular solve instead of an inverse.
    """
    import torch

    t, beta = _blocks_and_couplings(diagonal_blocks, couplings)
    n, b, lead = t.shape[-3], t.shape[-1], t.shape[:-3]
    eye = _eye(b)
    ok = np.ones(lead, dtype=bool)
    pivots = np.empty(lead + (n, b))
    trace = np.zeros(lead)
    weight = None if first_weight is None else np.asarray(first_weight, dtype=float)  # None: the identity
    p = np.ascontiguousarray(t[..., 0, :, :])
    inv = None
    for i in range(n):
        upper = _pivot_cholesky(p, ok, eye)
        pivots[..., i, :] = np.diagonal(upper.numpy(), axis1=-2, axis2=-1)
        if i == n - 1 and not last_inverse and (weight is None or weight.ndim == 2):
            # tr(P^-1 V) = |R^T U^-1|_F^2 with V = R R^T: a solve from the right with U, as it is
            rhs_t = eye if weight is None else torch.linalg.cholesky(torch.from_numpy(weight), upper=True)  # R^T; reads one triangle
            x = torch.linalg.solve_triangular(upper, rhs_t.expand(upper.shape), upper=True, left=False).numpy()
            trace = trace + np.einsum("...ij,...ij->...", x, x)
            break
        inv = _inverse_from_cholesky(upper, eye).numpy()
        trace = trace + (np.einsum("...ii->...", inv) if weight is None else np.einsum("...ij,...ij->...", inv, weight))
        if i + 1 < n:
            p = t[..., i + 1, :, :] - beta[i] ** 2 * inv
            weight = _np_eye(b) + beta[i] ** 2 * (inv @ inv if weight is None else inv @ weight @ inv)
    pivots *= pivots
    if weight is None:
        weight = _np_eye(b)
    return InverseTrace(ok, pivots.reshape(lead + (n * b,)), trace, inv if last_inverse else None, weight)


@functools.lru_cache(maxsize=4)
def _eye(size: int):
    import torch

    return torch.eye(size, dtype=torch.float64)


@functools.lru_cache(maxsize=4)
def _np_eye(size: int) -> np.ndarray:
    eye = np.eye(size)
    eye.setflags(write=False)
    return eye


def _inverse_from_cholesky(upper, eye):
    """P^-1 = U^-1 U^-T from the upper factor U (torch, (..., b, b)): one triangular solve and one product.

    At these sizes this is ~3x faster than LAPACK's potri (torch.cholesky_inverse).
    """
    import torch

    x = torch.linalg.solve_triangular(upper, eye.expand(upper.shape), upper=True, left=False)  # U^-1
    return x @ x.mT


def selected_inverse(factor: BlockTridiagonalFactor, last_column: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Diagonal blocks (..., n, b, b) of the inverse and, if asked, its last block column Sigma_{i, n-1} (..., n, b, b)."""
    p_inv, beta = factor.p_inv, factor.couplings
    n = p_inv.shape[-3]
    sigma = np.empty_like(p_inv)
    sigma[..., n - 1, :, :] = p_inv[..., n - 1, :, :]
    column = None
    if last_column:
        column = np.empty_like(p_inv)
        column[..., n - 1, :, :] = p_inv[..., n - 1, :, :]
    for i in range(n - 2, -1, -1):
        pi = p_inv[..., i, :, :]
        x = pi @ sigma[..., i + 1, :, :]
        s = pi + beta[i] ** 2 * (x @ pi)
        sigma[..., i, :, :] = 0.5 * (s + np.swapaxes(s, -1, -2))
        if last_column:
            column[..., i, :, :] = -beta[i] * (pi @ column[..., i + 1, :, :])
    return sigma, column
