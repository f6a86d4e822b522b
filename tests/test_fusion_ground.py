"""The ground-contact term and the rate-invariant smoothness: derivatives, the solver, the fuser over a long episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.support.fusion import fd_jacobian, orbit_scene
from service.fusion.energy import (
    ANKLES,
    EnergyWeights,
    energy,
    energy_terms,
    gradient,
    ground_contact_residual,
    normal_equations,
    residuals_and_jacobian,
)
from service.fusion.fuser import FuserSettings, PoseFuser
from service.fusion.ground import GroundSettings, with_ground_contact
from service.fusion.torch_energy import energy_terms_torch, energy_torch
from service.fusion.window import window_from_observations
from core.observation import InputError
from service.planning.hessian import assemble_dense, energy_hessian
from core.skeleton import PELVIS, bone_lengths

GROUND = EnergyWeights(ground=0.5, ground_huber_m=0.05)


@pytest.fixture(scope="module")
def scene():
    return orbit_scene("walk", num_frames=8, seed=4)


def _window(scene, rng: np.random.Generator):
    """A window of 4 observed + 2 future frames with the ground on, at poses whose lower ankles sit
    inside and beyond the Huber threshold (both branches are exercised)."""
    joints, cams, obs = scene
    data = window_from_observations(obs[2:6], bone_lengths(joints[0]), future_cameras=cams[6:8], lift_noise_std_m=0.05)
    data = with_ground_contact(data, GroundSettings(ankle_height_m=0.08))
    poses = joints[2:8] + rng.normal(0, 0.03, joints[2:8].shape)
    poses[1, ANKLES, 2] -= 0.2  # frame 1's feet 0.2 m up: the linear branch
    return data, poses


def test_contact_targets_the_observed_frames_only(scene):
    data, _ = _window(scene, np.random.default_rng(0))
    np.testing.assert_array_equal(data.contact_weight, [1, 1, 1, 1, 0, 0])
    np.testing.assert_allclose(data.contact_d_m[:4], -0.08)
    assert with_ground_contact(data, GroundSettings(enabled=False)) is data
    with pytest.raises(InputError, match="contact_weight"):
        data.with_ground_contact(np.zeros(6), np.full(6, 2.0))


def test_ground_residual_picks_the_lower_ankle_and_both_huber_branches(scene):
    data, poses = _window(scene, np.random.default_rng(1))
    lower, res = ground_contact_residual(poses, data)
    d = poses[:, ANKLES, 2]
    np.testing.assert_array_equal(lower, np.argmax(d, axis=1))
    assert abs(res[1]) > GROUND.ground_huber_m and np.all(np.abs(res[[0, 2, 3]]) < GROUND.ground_huber_m)


def test_ground_gradient_matches_autograd_and_finite_differences(scene):
    data, poses = _window(scene, np.random.default_rng(2))
    only = EnergyWeights(projection=0.0, lift=0.0, smoothness=0.0, bone=0.0, ground=0.5, ground_huber_m=0.05)
    g = gradient(poses, data, only)
    x = torch.tensor(poses, requires_grad=True)
    energy_torch(x, data, only).backward()
    np.testing.assert_allclose(g, x.grad.numpy(), rtol=1e-12, atol=1e-15)
    g_fd = fd_jacobian(lambda p: np.array(energy(p, data, only)), poses).reshape(g.shape)
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-9)
    assert np.count_nonzero(g) == 4  # one ankle's down coordinate in each observed frame
    assert energy_terms(poses, data, only).ground == pytest.approx(energy(poses, data, only), rel=1e-14)


def test_full_energy_with_ground_matches_torch_and_its_dense_jacobian(scene):
    data, poses = _window(scene, np.random.default_rng(3))
    e = energy(poses, data, GROUND)
    terms_t = energy_terms_torch(torch.tensor(poses), data, GROUND)
    assert terms_t["ground"].item() == pytest.approx(energy_terms(poses, data, GROUND).ground, rel=1e-12)
    assert energy_torch(torch.tensor(poses), data, GROUND).item() == pytest.approx(e, rel=1e-12)
    r, jac = residuals_and_jacobian(poses, data, GROUND)
    assert r @ r == pytest.approx(e, rel=1e-12)
    jac_fd = fd_jacobian(lambda p: residuals_and_jacobian(p, data, GROUND)[0], poses)
    np.testing.assert_allclose(jac, jac_fd, atol=1e-7 * max(1.0, np.abs(jac).max()))


def test_normal_equations_hold_the_irls_ground_blocks(scene):
    """Inside the Huber threshold the solver's blocks are the Gauss-Newton product of the dense Jacobian."""
    data, poses = _window(scene, np.random.default_rng(4))
    poses[1, ANKLES, 2] += 0.2  # all frames inside the threshold
    r, jac = residuals_and_jacobian(poses, data, GROUND)
    ne = normal_equations(poses, data, GROUND)
    dense = assemble_dense(ne.jtj_diag, ne.frame_coupling)
    np.testing.assert_allclose(dense, jac.T @ jac, rtol=1e-9, atol=1e-12 * np.abs(dense).max())
    np.testing.assert_allclose(ne.jtr.reshape(-1), jac.T @ r, rtol=1e-9, atol=1e-12 * np.abs(ne.jtr).max())


def test_exact_hessian_with_ground_matches_autograd(scene):
    data, poses = _window(scene, np.random.default_rng(5))
    ref = torch.autograd.functional.hessian(lambda x: energy_torch(x, data, GROUND), torch.tensor(poses))
    ours = energy_hessian(poses, data, GROUND)
    ref = ref.reshape(ours.shape).numpy()
    assert np.max(np.abs(ours - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_smoothness_is_the_same_prior_at_any_frame_rate():
    """The squared second differences, rescaled by the rate, approximate the integral of the
    squared acceleration: the same motion costs the same at 5, 15 and 30 Hz."""
    from core.camera import CameraPose
    from service.fusion.window import WindowData

    def smooth_energy(rate_hz: float) -> float:
        t = np.arange(0.0, 3.0 + 1e-9, 1.0 / rate_hz)
        n = t.size
        x = np.zeros((n, 15, 3))
        x[..., 0] = (0.5 * 2.0 * t**2 - 0.125 * np.sin(2.0 * t))[:, None]  # acceleration 2 + 0.5 sin(2 t) m/s^2
        data = WindowData(
            np.zeros((n, 15, 2)), np.zeros((n, 15)), np.zeros((n, 15, 3)), np.zeros((n, 15)),
            CameraPose(np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3))), _intrinsics(),
            np.ones(14), np.ones(n, bool), t,
        )
        w = EnergyWeights(projection=0.0, lift=0.0, smoothness=1.0, bone=0.0, normalisation="sum")
        return energy_terms(x, data, w).smoothness

    e5, e15, e30 = smooth_energy(5.0), smooth_energy(15.0), smooth_energy(30.0)
    assert e15 == pytest.approx(e5, rel=0.1) and e30 == pytest.approx(e5, rel=0.1)
    plain = [e * (r / 5.0) ** -3 for e, r in ((e15, 15.0), (e30, 30.0))]  # without the rate scaling
    assert plain[0] < 0.05 * e5 and plain[1] < 0.01 * e5


def _intrinsics():
    from core.camera import Intrinsics

    return Intrinsics()


@pytest.mark.slow
def test_ground_contact_keeps_the_depth_bounded_over_a_two_minute_episode():
    """600 frames (2 min at 5 Hz) of a looped CMU-like procedural walk seen from an orbiting camera:
    the pelvis stays within a few decimetres of the truth from the first minute to the last, and
    the ground term removes most of the depth error of the plain estimate."""
    joints, _, obs = orbit_scene("walk", num_frames=600, seed=1)
    bones = bone_lengths(joints[0])

    def pelvis_errors(weights: EnergyWeights) -> np.ndarray:
        fuser = PoseFuser(bones, FuserSettings(weights=weights, ground=GroundSettings(ankle_height_m=0.08)))
        errors = []
        for i, o in enumerate(obs):
            r = fuser.update(o)
            m = min(r.middle_index, r.current_index)
            errors.append(np.linalg.norm(r.poses_m[m, PELVIS] - joints[i - r.current_index + m, PELVIS]))
        return np.array(errors[10:])

    ground = pelvis_errors(EnergyWeights(ground=0.3, smoothness=0.01))
    plain = pelvis_errors(EnergyWeights())
    assert ground.max() < 0.35
    assert np.mean(ground[-150:]) < 0.1 and np.mean(ground[-150:]) < 1.5 * np.mean(ground[:150]) + 0.02
    assert np.mean(ground) < 0.6 * np.mean(plain)


ROBUST = EnergyWeights(projection_huber_px=6.0, lift_huber_m=0.1, ground=0.5, ground_huber_m=0.05)


def _outlier_window(scene, rng):
    """The ground window with two joints' 2D detections and one joint's lift far off (beyond the thresholds)."""
    data, poses = _window(scene, rng)
    kp = np.array(data.keypoints_px)
    kp[0, 4] += (40.0, -25.0)
    kp[2, 9] += (-30.0, 10.0)
    lift = np.array(data.lift_world_m)
    lift[1, 7] += (0.4, -0.2, 0.1)
    return data.replace(keypoints_px=kp, lift_world_m=lift), poses


def test_robust_terms_match_autograd_finite_differences_and_their_dense_jacobian(scene):
    data, poses = _outlier_window(scene, np.random.default_rng(6))
    e = energy(poses, data, ROBUST)
    x = torch.tensor(poses, requires_grad=True)
    e_t = energy_torch(x, data, ROBUST)
    e_t.backward()
    assert e_t.item() == pytest.approx(e, rel=1e-12)
    g = gradient(poses, data, ROBUST)
    np.testing.assert_allclose(g, x.grad.numpy(), rtol=1e-10, atol=1e-14)
    g_fd = fd_jacobian(lambda p: np.array(energy(p, data, ROBUST)), poses).reshape(g.shape)
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-9)
    r, jac = residuals_and_jacobian(poses, data, ROBUST)
    assert r @ r == pytest.approx(e, rel=1e-12)
    jac_fd = fd_jacobian(lambda p: residuals_and_jacobian(p, data, ROBUST)[0], poses)
    np.testing.assert_allclose(jac, jac_fd, atol=1e-7 * max(1.0, np.abs(jac).max()))
    plain = EnergyWeights(ground=0.5, ground_huber_m=0.05)
    assert e < energy(poses, data, plain)  # the outliers cost less than their squares


def test_one_bad_joint_does_not_drag_the_frame():
    """A 2D detection 60 px off on one wrist in every other frame: with the Huber terms the other
    joints stay where the clean fusion puts them; with squares the whole pose is pulled."""
    joints, _, obs = orbit_scene("walk", num_frames=20, seed=2)
    bones = bone_lengths(joints[0])
    from core.observation import Observation

    bad = []
    for i, o in enumerate(obs):
        kp = np.array(o.keypoints_px)
        if i % 2 == 0:
            kp[4] += (60.0, 0.0)
        bad.append(Observation(timestamp_s=o.timestamp_s, keypoints_px=kp, confidence=o.confidence, lift_m=o.lift_m,
                               camera=o.camera, intrinsics=o.intrinsics, lift_confidence=o.lift_confidence, frame_id=o.frame_id))

    def errors(weights, observations):
        fuser = PoseFuser(bones, FuserSettings(weights=weights, ground=GroundSettings(ankle_height_m=0.08)))
        out = []
        for i, o in enumerate(observations):
            r = fuser.update(o)
            others = np.delete(np.arange(15), 4)
            out.append(np.mean(np.linalg.norm(r.current_pose_m[others] - joints[i, others], axis=-1)))
        return np.array(out[5:])

    base = EnergyWeights(ground=0.3, smoothness=0.01)
    robust = base.replace(projection_huber_px=10.0, lift_huber_m=0.25)
    clean = errors(robust, obs)
    assert np.mean(errors(robust, bad)) < np.mean(clean) + 0.01
    assert np.mean(errors(base, bad)) > np.mean(errors(robust, bad)) + 0.005


def test_the_decision_energy_refuses_robust_terms():
    from service.planning.uncertainty import UncertaintySettings

    with pytest.raises(ValueError, match="robust"):
        UncertaintySettings(weights=EnergyWeights(projection_huber_px=10.0))


def test_a_calibrations_still_pose_sets_the_ground_contact_within_its_bound():
    from service.daemon.capture import PipelineSettings
    from service.fusion.ground import GroundSettings

    pose = np.zeros((15, 3))
    pose[10, 2], pose[13, 2] = -0.35, -0.07  # right ankle lifted, left foot on the ground
    ground = GroundSettings(ground_d_m=0.0, ankle_height_m=0.1)
    measured, note = ground.calibrated(pose)
    assert measured.ankle_d_m == -0.07 and measured.configured_ankle_d_m == pytest.approx(-0.1)
    assert note.startswith("ground contact from the calibration") and "+0.030 m" in note
    far = pose.copy()
    far[[10, 13], 2] = -0.6  # on a box, or a calibration that is off: 0.5 m from the configured contact
    kept, note = ground.calibrated(far)
    assert kept is ground and "kept the configured one" in note
    nan = pose.copy()
    nan[13, 2] = np.nan
    assert ground.calibrated(nan)[0] is ground
    for off in (GroundSettings(enabled=False), GroundSettings(from_calibration=False)):
        assert off.calibrated(pose) == (off, "")
    settings = PipelineSettings()
    settings = type(settings)(fuser=settings.fuser, uncertainty=type(settings.uncertainty)(contact_d_m=ground.ankle_d_m))
    calibrated, _ = settings.with_calibrated_ground(pose)
    assert calibrated.fuser.ground.ankle_d_m == -0.07 and calibrated.uncertainty.contact_d_m == -0.07
    with pytest.raises(ValueError, match="max_calibration_offset_m"):
        GroundSettings(max_calibration_offset_m=-1.0)
