"""Block-tridiagonal factorisation and selected inversion equal the dense Cholesky and inverse."""

from __future__ import annotations

import numpy as np

from service.planning import blocktri


def _random_system(rng, lead: tuple, n: int, b: int):
    q = rng.normal(size=lead + (n, b, b))
    blocks = q @ np.swapaxes(q, -1, -2) + 3.0 * b * np.eye(b)
    beta = rng.uniform(-2.0, 2.0, n - 1)
    return blocks, beta


def _dense(blocks: np.ndarray, beta: np.ndarray) -> np.ndarray:
    n, b = blocks.shape[-3], blocks.shape[-1]
    h = np.zeros(blocks.shape[:-3] + (n * b, n * b))
    for i in range(n):
        h[..., i * b : (i + 1) * b, i * b : (i + 1) * b] = blocks[..., i, :, :]
        if i + 1 < n:
            h[..., i * b : (i + 1) * b, (i + 1) * b : (i + 2) * b] = beta[i] * np.eye(b)
            h[..., (i + 1) * b : (i + 2) * b, i * b : (i + 1) * b] = beta[i] * np.eye(b)
    return h


def test_matches_dense_cholesky_and_inverse_batched():
    rng = np.random.default_rng(0)
    blocks, beta = _random_system(rng, (4,), n=4, b=6)
    dense = _dense(blocks, beta)
    factor = blocktri.factorise(blocks, beta)
    sigma, column = blocktri.selected_inverse(factor, last_column=True)
    chol = np.linalg.cholesky(dense)
    inv = np.linalg.inv(dense)
    assert factor.ok.all()
    assert np.allclose(factor.pivots, np.diagonal(chol, axis1=-2, axis2=-1) ** 2, rtol=1e-12)
    assert np.allclose(factor.logdet, np.linalg.slogdet(dense)[1], rtol=1e-12)
    for i in range(4):
        assert np.allclose(sigma[:, i], inv[:, i * 6 : (i + 1) * 6, i * 6 : (i + 1) * 6], rtol=1e-10, atol=1e-14)
        assert np.allclose(column[:, i], inv[:, i * 6 : (i + 1) * 6, 18:], rtol=1e-10, atol=1e-14)


def test_single_block_and_unbatched():
    rng = np.random.default_rng(1)
    blocks, beta = _random_system(rng, (), n=1, b=5)
    factor = blocktri.factorise(blocks, beta)
    sigma, _ = blocktri.selected_inverse(factor)
    assert bool(factor.ok)
    assert np.allclose(sigma[0], np.linalg.inv(blocks[0]), rtol=1e-12)


def test_indefinite_entry_is_flagged_and_stays_finite():
    rng = np.random.default_rng(2)
    blocks, beta = _random_system(rng, (3,), n=3, b=4)
    blocks[1, 2] -= 100.0 * np.eye(4)  # entry 1 is not positive definite (its last block)
    factor = blocktri.factorise(blocks, beta)
    sigma, column = blocktri.selected_inverse(factor, last_column=True)
    assert factor.ok.tolist() == [True, False, True]
    assert np.all(np.isfinite(factor.pivots)) and np.all(np.isfinite(sigma)) and np.all(np.isfinite(column))
    good = _dense(blocks[[0, 2]], beta)
    assert np.allclose(factor.logdet[[0, 2]], np.linalg.slogdet(good)[1], rtol=1e-12)


def _spd(rng, b: int) -> np.ndarray:
    q = rng.normal(size=(b, b))
    return q @ q.T + b * np.eye(b)


def test_inverse_trace_matches_the_dense_weighted_trace():
    rng = np.random.default_rng(3)
    blocks, beta = _random_system(rng, (4,), n=3, b=5)
    weight = _spd(rng, 5)
    dense = _dense(blocks, beta)
    w = np.eye(15)
    w[:5, :5] = weight
    inv = np.linalg.inv(dense)
    expected = np.trace(inv @ w, axis1=-2, axis2=-1)
    result = blocktri.inverse_trace(blocks, beta, first_weight=weight, last_inverse=True)
    assert result.ok.all()
    np.testing.assert_allclose(result.trace, expected, rtol=1e-12)
    np.testing.assert_allclose(result.pivots, np.diagonal(np.linalg.cholesky(dense), axis1=-2, axis2=-1) ** 2, rtol=1e-12)
    # What it hands on: A^-1[n-1, n-1] = P_{n-1}^-1, and P^-1 V P^-1 = (A^-1 W A^-1)[n-1, n-1].
    np.testing.assert_allclose(result.last_inverse, inv[:, 10:, 10:], rtol=1e-10, atol=1e-14)
    handed = result.last_inverse @ result.last_weight @ result.last_inverse
    np.testing.assert_allclose(handed, (inv @ w @ inv)[:, 10:, 10:], rtol=1e-10, atol=1e-14)
    assert np.allclose(blocktri.inverse_trace(blocks, beta).trace, np.trace(inv, axis1=-2, axis2=-1), rtol=1e-12)


def test_inverse_trace_of_one_block_with_a_shared_weight_takes_the_triangular_solve():
    rng = np.random.default_rng(4)
    blocks, beta = _random_system(rng, (6,), n=1, b=7)
    weight = _spd(rng, 7)
    result = blocktri.inverse_trace(blocks, beta, first_weight=weight)
    assert result.last_inverse is None  # no inverse formed
    np.testing.assert_allclose(result.trace, np.trace(np.linalg.inv(blocks[:, 0]) @ weight, axis1=-2, axis2=-1), rtol=1e-12)


def test_inverse_trace_flags_an_indefinite_entry_and_stays_finite():
    rng = np.random.default_rng(5)
    blocks, beta = _random_system(rng, (3,), n=2, b=4)
    blocks[2, 1] -= 100.0 * np.eye(4)
    result = blocktri.inverse_trace(blocks, beta)
    assert result.ok.tolist() == [True, True, False]
    assert np.all(np.isfinite(result.trace)) and np.all(np.isfinite(result.pivots))
    np.testing.assert_allclose(result.trace[:2], np.trace(np.linalg.inv(_dense(blocks[:2], beta)), axis1=-2, axis2=-1), rtol=1e-12)
