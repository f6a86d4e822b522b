"""The MAP solver's sparse path: the joint-elimination solve and the window energy it evaluates."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.fusion import orbit_scene
from service.fusion.energy import EnergyWeights, WindowEnergy, energy
from service.fusion.solver import solve_map, solve_skeleton_system
from service.fusion.window import window_from_observations
from core.skeleton import bone_lengths


@pytest.fixture(scope="module")
def scene():
    return orbit_scene("walk", num_frames=12, seed=4)


def _window(scene, past: int, future: int, rng: np.random.Generator):
    joints, cams, obs = scene
    data = window_from_observations(
        obs[2 : 2 + past], bone_lengths(joints[0]), num_future=future, lift_noise_std_m=0.05, anchor_poses_m=joints[:2]
    )
    conf = rng.uniform(0, 1, data.confidence.shape) * (rng.uniform(size=data.confidence.shape) > 0.2)
    # Shorter target bones, so the stretched-bone curvature is exercised too.
    data = data.replace(confidence=conf, bone_lengths_m=0.8 * data.bone_lengths_m)
    poses = joints[2 : 2 + past + future] + rng.normal(0, 0.05, (past + future, 15, 3))
    return data, poses


@pytest.mark.parametrize("past,future", [(6, 3), (2, 1), (1, 0)])
@pytest.mark.parametrize("order", [1, 2])
def test_skeleton_solve_matches_the_dense_solve(scene, past, future, order):
    data, poses = _window(scene, past, future, np.random.default_rng(past + 10 * order))
    weights = EnergyWeights(smoothness_order=order)
    model = WindowEnergy(data, weights)
    point = model.evaluate(poses)
    assert point.cost == pytest.approx(energy(poses, data, weights), rel=1e-12)
    ne = model.linearise(point, bone_curvature=True)
    banded = ne.block_banded()
    n = data.num_frames
    dense = np.kron(banded.frame_coupling, np.eye(45))
    for f in range(n):
        dense[f * 45 : (f + 1) * 45, f * 45 : (f + 1) * 45] = banded.jtj_diag[f]
    damping = 1e-3
    expected = np.linalg.solve(dense + damping * np.eye(n * 45), -banded.jtr.reshape(-1))
    step = solve_skeleton_system(ne, damping)
    assert step.shape == (n, 15, 3)
    np.testing.assert_allclose(step.reshape(-1), expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


def test_skeleton_solve_rejects_an_indefinite_system(scene):
    data, poses = _window(scene, 2, 1, np.random.default_rng(0))
    model = WindowEnergy(data, EnergyWeights())
    ne = model.linearise(model.evaluate(poses))
    with pytest.raises(np.linalg.LinAlgError):
        solve_skeleton_system(ne, -1e3)


def test_solve_map_lowers_the_energy_and_converges(scene):
    data, poses = _window(scene, 6, 3, np.random.default_rng(1))
    data = data.replace(bone_lengths_m=data.bone_lengths_m / 0.8)
    weights = EnergyWeights()
    result = solve_map(data, weights, poses)
    assert result.converged, result.reason
    assert result.cost == pytest.approx(energy(result.poses_m, data, weights), rel=1e-12)
    assert result.cost < result.initial_cost
    assert np.all(np.isfinite(result.poses_m))
