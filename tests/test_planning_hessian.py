"""The analytic Hessian equals torch autograd of the fusion's reference energy (energy_torch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.camera import Intrinsics, camera_looking_at, project
from service.fusion.energy import EnergyWeights
from service.fusion.torch_energy import energy_torch
from service.fusion.window import WindowData
from service.planning.hessian import energy_hessian, frame_hessian_blocks, smoothness_coupling
from core.skeleton import AVERAGE_BONE_LENGTHS_M, PELVIS


def _window(seed: int, frames: int) -> tuple[WindowData, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.4, size=(15, 3)) + rng.normal(scale=0.05, size=(frames, 15, 3)) + [0.0, 0.0, -1.0]
    bearings = rng.uniform(0, 2 * np.pi, frames)
    cams = camera_looking_at(poses[:, PELVIS] + 6.0 * np.stack([np.cos(bearings), np.sin(bearings), 0 * bearings], -1), poses[:, PELVIS])
    kp = project(poses, cams, Intrinsics()) + rng.normal(scale=8.0, size=(frames, 15, 2))  # large residuals: curvature matters
    data = WindowData(
        kp, rng.uniform(0, 1, (frames, 15)), rng.normal(scale=0.3, size=(frames, 15, 3)), rng.uniform(0, 1, (frames, 15)),
        cams, Intrinsics(), AVERAGE_BONE_LENGTHS_M * rng.uniform(0.5, 1.5, 14), np.ones(frames, bool), 0.2 * np.arange(frames),
    )
    return data, poses


def _autograd(poses, data, weights) -> np.ndarray:
    n = poses.size
    h = torch.autograd.functional.hessian(lambda x: energy_torch(x, data, weights), torch.tensor(poses), vectorize=True)
    return h.reshape(n, n).numpy()


@pytest.mark.parametrize(("seed", "normalisation", "order"), [(0, "mean", 2), (1, "mean", 1), (2, "sum", 2), (3, "sum", 1)])
def test_exact_hessian_matches_autograd(seed, normalisation, order):
    data, poses = _window(seed, frames=3)
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, normalisation=normalisation, smoothness_order=order)
    ours = energy_hessian(poses, data, weights)
    ref = _autograd(poses, data, weights)
    assert np.max(np.abs(ours - ref)) <= 1e-9 * np.max(np.abs(ref))
    assert np.allclose(ours, ours.T, rtol=0, atol=1e-14 * np.max(np.abs(ref)))


def test_depth_clamped_joint_matches_autograd():
    """A joint behind the camera (depth clamped) has no depth derivatives, like torch's clamp."""
    data, poses = _window(3, frames=2)
    poses = poses.copy()
    cam = data.camera[0]
    poses[0, 4] = cam.position_m - 0.5 * cam.optical_axis  # behind the first camera
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0)
    assert np.allclose(energy_hessian(poses, data, weights), _autograd(poses, data, weights), rtol=1e-9, atol=1e-12)


def test_projection_frames_mask_leaves_out_projection():
    data, poses = _window(4, frames=3)
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0)
    full = frame_hessian_blocks(poses, data, weights)
    masked = frame_hessian_blocks(poses, data, weights, projection_frames=np.array([True, True, False]))
    no_proj = frame_hessian_blocks(poses, data, weights.replace(projection=0.0))
    assert np.allclose(masked[:2], full[:2]) and np.allclose(masked[2], no_proj[2])
    assert not np.allclose(full[2], no_proj[2])


def test_smoothness_coupling_is_difference_operator():
    k = smoothness_coupling(EnergyWeights(smoothness=1.0, normalisation="sum", smoothness_order=2), 4)
    assert np.allclose(k, 2.0 * np.array([[1, -2, 1, 0], [-2, 5, -4, 1], [1, -4, 5, -2], [0, 1, -2, 1]]))


def test_hessian_with_anchor_frames_matches_autograd():
    """Fixed anchor frames before the window enter the smoothness (and its normalisation) only."""
    data, poses = _window(5, frames=3)
    rng = np.random.default_rng(9)
    anchored = data.replace(anchor_poses_m=poses[:2] + rng.normal(scale=0.05, size=(2, 15, 3)))
    for order in (1, 2):
        weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order)
        ref = _autograd(poses, anchored, weights)
        assert np.max(np.abs(energy_hessian(poses, anchored, weights) - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_the_cached_smoothness_coupling_is_read_only():
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=1)
    coupling = smoothness_coupling(weights, 3, 1)
    assert smoothness_coupling(weights, 3, 1) is coupling
    with pytest.raises(ValueError, match="read-only"):
        coupling[0, 0] = 0.0
