"""Rotation helpers: Euler products, quaternion round trips, slerp."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.motion.rotations import axis_rotation, euler_matrix, matrix_to_quaternion, quaternion_to_matrix, slerp


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return quaternion_to_matrix(q)


def test_axis_rotation_right_handed():
    np.testing.assert_allclose(axis_rotation("z", np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(axis_rotation("x", np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(axis_rotation("y", np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_euler_order_is_left_to_right():
    a = np.array([0.3, -0.7, 1.1])
    expected = axis_rotation("z", 0.3) @ axis_rotation("x", -0.7) @ axis_rotation("y", 1.1)
    np.testing.assert_allclose(euler_matrix(a, "zxy"), expected, atol=1e-15)
    with pytest.raises(ValueError, match="3 angles"):
        euler_matrix(np.zeros(2), "zxy")


def test_quaternion_round_trip_including_half_turns():
    rots = np.concatenate([_random_rotations(500), [axis_rotation(ax, np.pi) for ax in "xyz"], [np.eye(3)]])
    back = quaternion_to_matrix(matrix_to_quaternion(rots))
    np.testing.assert_allclose(back, rots, atol=1e-12)


def test_slerp_endpoints_midpoint_and_shortest_arc():
    r0, r1 = _random_rotations(2, seed=3)
    q0, q1 = matrix_to_quaternion(np.stack([r0, r1]))
    np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, q1, 0.0)), r0, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, q1, 1.0)), r1, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, -q1, 1.0)), r1, atol=1e-12)
    a = matrix_to_quaternion(axis_rotation("z", 0.2))
    b = matrix_to_quaternion(axis_rotation("z", 1.0))
    np.testing.assert_allclose(quaternion_to_matrix(slerp(a, b, 0.25)), axis_rotation("z", 0.4), atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(slerp(a, a, 0.5)), axis_rotation("z", 0.2), atol=1e-12)
