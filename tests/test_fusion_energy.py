"""The fusion energy: analytic Jacobians and gradients against finite differences, numpy against torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.support.fusion import fd_jacobian, orbit_scene
from core.camera import project
from service.fusion.energy import (
    EnergyWeights,
    energy,
    energy_terms,
    gradient,
    normal_equations,
    projection_jacobian,
    residuals_and_jacobian,
)
from service.fusion.solver import solve_block_banded
from service.fusion.torch_energy import energy_terms_torch, energy_torch
from service.fusion.window import lift_scale, window_from_observations, with_virtual_observations
from core.observation import InputError
from core.skeleton import bone_lengths

WEIGHT_CASES = [
    EnergyWeights(),
    EnergyWeights(smoothness_order=1),
    EnergyWeights(projection=1e-3, lift=0.3, smoothness=2.0, bone=0.5, normalisation="sum"),
]
TORCH_CASES = WEIGHT_CASES + [EnergyWeights(normalisation="coordinate")]


@pytest.fixture(scope="module")
def scene():
    joints, cams, obs = orbit_scene("walk", num_frames=8, seed=3)
    return joints, cams, obs


def _window(scene, anchors: bool, rng: np.random.Generator):
    joints, cams, obs = scene
    bones = bone_lengths(joints[0])
    data = window_from_observations(
        obs[2:6], bones, future_cameras=cams[6:8], lift_noise_std_m=0.05, anchor_poses_m=joints[:2] if anchors else None
    )
    # Random confidences in [0, 1] with some exact zeros, so masking and weighting are exercised.
    conf = rng.uniform(0, 1, data.confidence.shape) * (rng.uniform(size=data.confidence.shape) > 0.2)
    lconf = rng.uniform(0, 1, data.confidence.shape) * (rng.uniform(size=data.confidence.shape) > 0.2)
    data = data.replace(confidence=conf, lift_confidence=lconf)
    poses = joints[2:8] + rng.normal(0, 0.05, joints[2:8].shape)
    return data, poses


@pytest.mark.parametrize("weights", WEIGHT_CASES, ids=["default", "order1", "sum"])
@pytest.mark.parametrize("anchors", [False, True], ids=["no-anchor", "anchor"])
def test_jacobian_matches_finite_differences(scene, weights, anchors):
    data, poses = _window(scene, anchors, np.random.default_rng(1))
    r, jac = residuals_and_jacobian(poses, data, weights)
    assert r @ r == pytest.approx(energy(poses, data, weights), rel=1e-12)
    jac_fd = fd_jacobian(lambda x: residuals_and_jacobian(x, data, weights)[0], poses)
    np.testing.assert_allclose(jac, jac_fd, atol=1e-7 * max(1.0, np.abs(jac).max()))


@pytest.mark.parametrize("term", ["projection", "lift", "smoothness", "bone"])
def test_each_term_gradient_matches_finite_differences(scene, term):
    data, poses = _window(scene, True, np.random.default_rng(2))
    only = {t: (1.0 if t == term else 0.0) for t in ("projection", "lift", "smoothness", "bone")}
    weights = EnergyWeights(**only)
    g = gradient(poses, data, weights)
    g_fd = fd_jacobian(lambda x: np.array(energy(x, data, weights)), poses)
    assert np.abs(g).max() > 0
    np.testing.assert_allclose(g, g_fd.reshape(g.shape), rtol=1e-5, atol=1e-6 * max(1.0, np.abs(g).max()))


@pytest.mark.parametrize("weights", TORCH_CASES, ids=["default", "order1", "sum", "coordinate"])
def test_numpy_energy_and_gradient_equal_torch(scene, weights):
    data, poses = _window(scene, True, np.random.default_rng(3))
    x = torch.tensor(poses, dtype=torch.float64, requires_grad=True)
    e_t = energy_torch(x, data, weights)
    e_t.backward()
    assert e_t.item() == pytest.approx(energy(poses, data, weights), rel=1e-12)
    np.testing.assert_allclose(x.grad.numpy(), gradient(poses, data, weights), rtol=1e-10, atol=1e-14)
    terms_np = energy_terms(poses, data, weights)
    terms_t = energy_terms_torch(torch.tensor(poses), data, weights)
    for name in ("projection", "lift", "smoothness", "bone"):
        assert terms_t[name].item() == pytest.approx(getattr(terms_np, name), rel=1e-12, abs=1e-300)


def test_torch_energy_broadcasts_over_a_batch(scene):
    data, poses = _window(scene, False, np.random.default_rng(4))
    batch = np.stack([poses, poses + 0.01])
    e = energy_torch(torch.tensor(batch), data, EnergyWeights())
    assert e.shape == (2,)
    assert e[1].item() == pytest.approx(energy(batch[1], data, EnergyWeights()), rel=1e-12)


def test_projection_jacobian_matches_finite_differences(scene):
    joints, cams, _ = scene
    points = joints[:3] + np.random.default_rng(5).normal(0, 0.2, joints[:3].shape)
    cam = cams[:3]
    from core.camera import Intrinsics

    intr = Intrinsics()
    jac = projection_jacobian(points, cam, intr)
    assert jac.shape == (3, 15, 2, 3)
    for i in range(3):
        fd = fd_jacobian(lambda p: project(p, cam[i], intr), points[i])  # (15, 2, 15*3)
        fd = fd.reshape(15, 2, 15, 3)[np.arange(15), :, np.arange(15), :]
        np.testing.assert_allclose(jac[i], fd, rtol=1e-6, atol=1e-6)


def test_normal_equations_are_the_dense_gauss_newton_products(scene):
    data, poses = _window(scene, True, np.random.default_rng(6))
    w = EnergyWeights()
    r, jac = residuals_and_jacobian(poses, data, w)
    ne = normal_equations(poses, data, w)
    n = data.num_frames
    dense = np.zeros((n * 45, n * 45))
    for f in range(n):
        for g in range(n):
            dense[f * 45 : (f + 1) * 45, g * 45 : (g + 1) * 45] = ne.jtj_diag[f] if f == g else ne.frame_coupling[f, g] * np.eye(45)
    np.testing.assert_allclose(dense, jac.T @ jac, atol=1e-12)
    np.testing.assert_allclose(ne.jtr.reshape(-1), jac.T @ r, atol=1e-12)
    assert ne.cost == pytest.approx(r @ r)
    assert np.all(ne.frame_coupling[np.abs(np.subtract.outer(np.arange(n), np.arange(n))) > ne.bandwidth] == 0)


@pytest.mark.parametrize("bandwidth", [1, 2])
def test_block_banded_solver_matches_dense_solve(bandwidth):
    rng = np.random.default_rng(7)
    n, size = 7, 45
    diag = rng.normal(size=(n, size, size))
    diag = diag @ np.swapaxes(diag, 1, 2) + 50 * np.eye(size)
    coupling = np.zeros((n, n))
    for k in range(1, bandwidth + 1):
        v = rng.normal(size=n - k)
        coupling += np.diag(v, k) + np.diag(v, -k)
    rhs = rng.normal(size=(n, size))
    dense = np.kron(coupling, np.eye(size))
    for f in range(n):
        dense[f * size : (f + 1) * size, f * size : (f + 1) * size] = diag[f]
    x = solve_block_banded(diag, coupling, bandwidth, rhs)
    np.testing.assert_allclose(x.reshape(-1), np.linalg.solve(dense, rhs.reshape(-1)), rtol=1e-9, atol=1e-12)


def test_lift_scale_recovers_the_scale_of_a_clean_lift(scene):
    joints, _, _ = scene
    rel = joints[0] - joints[0, 14]
    bones = bone_lengths(joints[0])
    assert lift_scale(rel / 3.0, bones) == pytest.approx(3.0)
    assert lift_scale(np.zeros((15, 3)), bones) == 0.0


def test_debiased_lift_scale_is_unbiased_under_noise(scene):
    joints, _, _ = scene
    rel = joints[0] - joints[0, 14]
    bones = bone_lengths(joints[0])
    noise = np.random.default_rng(8).normal(0, 0.05, (2000, 15, 3))
    noise[:, 14] = 0.0
    plain = lift_scale(rel + noise, bones).mean()
    debiased = lift_scale(rel + noise, bones, noise_std_m=0.05).mean()
    assert plain < 0.95  # the least-squares scale shrinks a noisy lift...
    assert abs(debiased - 1.0) < abs(plain - 1.0)  # ...the errors-in-variables correction removes most of it


def test_virtual_observations_make_the_data_terms_vanish(scene):
    data, poses = _window(scene, False, np.random.default_rng(9))
    future = ~data.observed
    virtual = with_virtual_observations(data, poses, future)
    assert np.all(virtual.confidence[future] > 0)
    only_future = virtual.replace(confidence=virtual.confidence * future[:, None], lift_confidence=virtual.lift_confidence * future[:, None])
    terms = energy_terms(poses, only_future, EnergyWeights())
    assert terms.projection == pytest.approx(0.0, abs=1e-18)
    assert terms.lift == pytest.approx(0.0, abs=1e-18)


def test_bad_poses_raise_input_error_naming_the_field(scene):
    data, poses = _window(scene, False, np.random.default_rng(10))
    bad = poses.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="poses_m"):
        energy(bad, data, EnergyWeights())
    with pytest.raises(InputError, match="poses_m"):
        energy(poses[:-1], data, EnergyWeights())
    with pytest.raises(InputError, match="lift_world_m"):
        data.replace(lift_world_m=np.full(data.lift_world_m.shape, np.inf))
    with pytest.raises(InputError, match="confidence"):
        data.replace(confidence=data.confidence + 2.0)
    with pytest.raises(ValueError, match="smoothness_order"):
        EnergyWeights(smoothness_order=3)


def test_stretched_bone_curvature_completes_the_bone_hessian(scene):
    data, poses = _window(scene, False, np.random.default_rng(11))
    w = EnergyWeights(projection=0.0, lift=0.0, smoothness=0.0, bone=1.0)
    stretched = data.replace(bone_lengths_m=0.5 * data.bone_lengths_m)  # every bone longer than its target
    plain = normal_equations(poses, stretched, w)
    full = normal_equations(poses, stretched, w, bone_curvature=True)
    x = torch.tensor(poses, dtype=torch.float64)
    exact = torch.autograd.functional.hessian(lambda p: energy_torch(p, stretched, w), x).reshape(poses.size, poses.size).numpy()
    n = data.num_frames
    for f in range(n):
        blk = slice(f * 45, (f + 1) * 45)
        np.testing.assert_allclose(2 * full.jtj_diag[f], exact[blk, blk], atol=1e-9)
        assert np.linalg.eigvalsh(full.jtj_diag[f] - plain.jtj_diag[f]).min() > -1e-12
    compressed = data.replace(bone_lengths_m=10.0 * data.bone_lengths_m)  # no bone stretched: plain Gauss-Newton
    np.testing.assert_allclose(normal_equations(poses, compressed, w, bone_curvature=True).jtj_diag,
                               normal_equations(poses, compressed, w).jtj_diag)


# --- uneven frame steps: divided differences -------------------------------------------------------
UNEVEN_TIMES_S = np.array([0.0, 0.2, 0.6, 0.8, 1.2, 1.4])  # two dropped frames in a 5 Hz window


def test_divided_differences_are_exact_on_polynomials_and_plain_for_even_steps():
    from service.fusion.energy import difference_matrix

    t = UNEVEN_TIMES_S
    h, dt = np.diff(t), 0.2
    # Order 1 on x = 3 t: each row is the velocity 3 times sqrt(dt h_f) (sqrt of the time it stands for, scaled).
    np.testing.assert_allclose(difference_matrix(6, 1, t) @ (3.0 * t), 3.0 * np.sqrt(dt * h), rtol=1e-12)
    # Order 2 on x = t^2 (acceleration 2) and on x = 5 t (none): the divided differences see through the gaps.
    a, b = h[:-1], h[1:]
    np.testing.assert_allclose(difference_matrix(6, 2, t) @ t ** 2, 2.0 * np.sqrt((a + b) / 2.0) * dt ** 1.5, rtol=1e-12)
    np.testing.assert_allclose(difference_matrix(6, 2, t) @ (5.0 * t), 0.0, atol=1e-12)
    plain = difference_matrix(6, 2)
    assert np.abs(plain @ (5.0 * t)).max() > 0.5, "plain differences read a dropped frame as an acceleration"
    even = 0.2 * np.arange(6) + 1e-9 * np.array([0, 1, -1, 0, 1, 0])  # float noise in the stamps: still even
    for order in (1, 2):
        assert np.array_equal(difference_matrix(6, order, even), difference_matrix(6, order))


@pytest.mark.parametrize("order", [1, 2])
def test_uneven_steps_keep_numpy_torch_and_the_hessian_consistent(scene, order):
    from service.planning.hessian import energy_hessian
    from service.fusion.energy import smoothness_operator

    joints, cams, obs = scene
    data, poses = _window(scene, anchors=True, rng=np.random.default_rng(4))
    data = data.replace(times_s=UNEVEN_TIMES_S + 3.0)
    weights = EnergyWeights(smoothness_order=order)
    d_x, _ = smoothness_operator(data, order)
    assert not np.allclose(d_x, smoothness_operator(data.replace(times_s=3.0 + 0.2 * np.arange(6)), order)[0])
    r, jac = residuals_and_jacobian(poses, data, weights)
    assert r @ r == pytest.approx(energy(poses, data, weights), rel=1e-12)
    np.testing.assert_allclose(jac, fd_jacobian(lambda x: residuals_and_jacobian(x, data, weights)[0], poses), atol=1e-5)
    x = torch.tensor(poses, dtype=torch.float64, requires_grad=True)
    e = energy_torch(x, data, weights)
    e.backward()
    assert float(e.detach()) == pytest.approx(energy(poses, data, weights), rel=1e-10)
    np.testing.assert_allclose(x.grad.numpy(), gradient(poses, data, weights), rtol=1e-8, atol=1e-10)
    h_torch = torch.autograd.functional.hessian(lambda p: energy_torch(p, data, weights), torch.tensor(poses, dtype=torch.float64))
    n = poses.size
    np.testing.assert_allclose(energy_hessian(poses, data, weights), h_torch.reshape(n, n).numpy(), rtol=1e-6, atol=1e-8)


def test_a_constant_velocity_walk_costs_no_smoothness_across_dropped_frames(scene):
    from service.fusion.energy import energy_terms

    joints, cams, obs = scene
    data, _ = _window(scene, anchors=False, rng=np.random.default_rng(5))
    t = data.replace(times_s=UNEVEN_TIMES_S)
    walk = joints[2][None] + np.array([1.3, 0.0, 0.0]) * UNEVEN_TIMES_S[:, None, None]  # (6, 15, 3) at 1.3 m/s
    assert energy_terms(walk, t, EnergyWeights()).smoothness == pytest.approx(0.0, abs=1e-20)
    # The same poses stamped as if no frame had been dropped: the gaps read as accelerations.
    assert energy_terms(walk, data.replace(times_s=0.2 * np.arange(6)), EnergyWeights()).smoothness > 1e-3
