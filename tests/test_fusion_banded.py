"""The banded solver (service.fusion.banded) against the dense solve and the reference chain solver.

Random windows at the full 1.2 s + 0.6 s window of 5, 15 and 30 Hz (9, 27 and 54 frames), every
term on: projection and lift with their Huber branches, smoothness, bones (stretched and not),
ground contact, anchors, another camera's views, and a dropped frame (uneven steps).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.camera import Intrinsics
from core.skeleton import PELVIS, bone_lengths
from service.fusion import banded
from service.fusion.energy import EnergyWeights, WindowEnergy, joint_huber
from service.fusion.solver import SolverOptions, solve_map, solve_skeleton_system
from service.fusion.window import ExtraViews, prepare_frame, window_from_observations
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observations

RATES = {5.0: (6, 3), 15.0: (18, 9), 30.0: (36, 18)}
"""rate_hz -> (past, future) frames of the 1.2 s + 0.6 s window."""

ALL_TERMS = EnergyWeights(smoothness=0.01, ground=0.3, ground_huber_m=0.03, projection_huber_px=4.0, lift_huber_m=0.08)
"""Every term on (the config's weights), Huber thresholds near the noise so both branches occur."""


def _observations(clip, seed: int, phase_rad: float = 0.0):
    """One camera's noisy observations of the clip, the camera circling the pelvis at 7 m from bearing ``phase_rad``."""
    cams = orbit_cameras(clip.joints_m[:, PELVIS], clip.times_s, 7.0, 1.5, 0.7, phase_rad=phase_rad)
    return simulate_observations(clip.joints_m, cams, Intrinsics(), ObservationNoise(), np.random.default_rng(seed), clip.times_s)


def _window(rate_hz: float, seed: int, anchors: int = 2, views: bool = True, drop_frame: bool = True):
    """A noisy window (data, start poses) of the walk at ``rate_hz`` with every term on."""
    past, future = RATES[rate_hz]
    total = anchors + past + 1 + future
    clip = load_motion("walk", rate_hz=rate_hz, num_frames=total, seed=seed)
    joints, obs = clip.joints_m, _observations(clip, seed)
    rng = np.random.default_rng(seed + 100)
    bones = bone_lengths(joints[0])
    frames = list(range(anchors, anchors + past + 1))
    if drop_frame:
        del frames[past // 2]  # a dropped frame: uneven steps, divided differences
    else:
        frames = frames[:past]
    extra = None
    if views:
        other = _observations(clip, seed + 1, phase_rad=1.9)
        slots = rng.choice(past, size=max(2, past // 3), replace=False)
        extra = ExtraViews.from_frames([prepare_frame(other[frames[s]], bones, 0.05) for s in slots], slots)
    data = window_from_observations(
        [obs[f] for f in frames], bones, num_future=future, lift_noise_std_m=0.05,
        anchor_poses_m=joints[:anchors] if anchors else None, extra_views=extra,
    )
    conf = rng.uniform(0, 1, data.confidence.shape) * (rng.uniform(size=data.confidence.shape) > 0.2)
    conf[past:] = 0.0  # future frames carry no observation
    contact = np.full(data.num_frames, -0.08)
    weight = np.concatenate([np.ones(past), np.zeros(future)])
    # Shorter target bones, so the stretched-bone curvature is exercised too.
    data = data.replace(confidence=conf, bone_lengths_m=0.9 * data.bone_lengths_m).with_ground_contact(contact, weight)
    truth = joints[frames + list(range(frames[-1] + 1, frames[-1] + 1 + future))]
    return data, truth + rng.normal(0, 0.05, truth.shape)


def _dense(ne) -> np.ndarray:
    bb = ne.block_banded()
    n = bb.jtr.shape[0]
    dense = np.kron(bb.frame_coupling, np.eye(45))
    for f in range(n):
        dense[f * 45 : (f + 1) * 45, f * 45 : (f + 1) * 45] = bb.jtj_diag[f]
    return dense


@pytest.mark.parametrize("rate_hz", sorted(RATES))
@pytest.mark.parametrize("order", [1, 2])
def test_banded_solve_matches_the_dense_solve(rate_hz, order):
    data, poses = _window(rate_hz, seed=int(rate_hz) + order)
    model = WindowEnergy(data, dataclasses.replace(ALL_TERMS, smoothness_order=order))
    ne = model.linearise(model.evaluate(poses), bone_curvature=True)
    damping = 1e-4
    expected = np.linalg.solve(_dense(ne) + damping * np.eye(ne.jtr.size), -ne.jtr.reshape(-1))
    step = banded.solve_banded(ne, damping)
    assert step.shape == (data.num_frames, 15, 3)
    np.testing.assert_allclose(step.reshape(-1), expected, rtol=1e-8, atol=1e-10 * np.abs(expected).max())
    reference = solve_skeleton_system(ne, damping)
    np.testing.assert_allclose(step, reference, rtol=1e-8, atol=1e-10 * np.abs(expected).max())


def test_the_banded_matrix_is_the_normal_matrix_in_lapack_band_storage():
    data, poses = _window(5.0, seed=3)
    model = WindowEnergy(data, ALL_TERMS)
    ne = model.linearise(model.evaluate(poses), bone_curvature=True)
    ab = banded.banded_matrix(ne, 0.5)
    dense = _dense(ne) + 0.5 * np.eye(ne.jtr.size)
    kd = ab.shape[0] - 1
    assert kd == 90
    rebuilt = np.zeros_like(dense)
    for j in range(dense.shape[0]):
        for i in range(max(0, j - kd), j + 1):
            rebuilt[i, j] = rebuilt[j, i] = ab[kd + i - j, j]
    np.testing.assert_allclose(rebuilt, dense, rtol=1e-14, atol=1e-14 * np.abs(dense).max())


@pytest.mark.parametrize("rate_hz", [5.0, 15.0])  # the chain solver's window size, the block LDL^T's
def test_the_solve_without_lapack_is_the_same(monkeypatch, rate_hz):
    data, poses = _window(rate_hz, seed=5)
    model = WindowEnergy(data, ALL_TERMS)
    ne = model.linearise(model.evaluate(poses), bone_curvature=True)
    expected = np.linalg.solve(_dense(ne) + 1e-3 * np.eye(ne.jtr.size), -ne.jtr.reshape(-1))
    monkeypatch.setattr(banded, "HAVE_LAPACK_BANDED", False)
    step = banded.solve_banded(ne, 1e-3)
    np.testing.assert_allclose(step.reshape(-1), expected, rtol=1e-8, atol=1e-10 * np.abs(expected).max())


@pytest.mark.parametrize("lapack", [True, False])
def test_the_banded_solve_rejects_an_indefinite_system(monkeypatch, lapack):
    if lapack and not banded.HAVE_LAPACK_BANDED:
        pytest.skip("scipy (LAPACK's banded Cholesky) is not installed")
    monkeypatch.setattr(banded, "HAVE_LAPACK_BANDED", lapack)
    data, poses = _window(5.0, seed=1)
    model = WindowEnergy(data, ALL_TERMS)
    ne = model.linearise(model.evaluate(poses))
    with pytest.raises(np.linalg.LinAlgError):
        banded.solve_banded(ne, -1e3)


@pytest.mark.parametrize("rate_hz", sorted(RATES))
@pytest.mark.parametrize("tight", [False, True])
def test_banded_and_reference_solvers_reach_the_same_poses(rate_hz, tight):
    """Same window, same start: the same Levenberg-Marquardt iterates, within 1e-6 m (rounding in practice)."""
    data, poses = _window(rate_hz, seed=int(rate_hz) + 7 * tight)
    model = WindowEnergy(data, ALL_TERMS)
    point = model.evaluate(poses)
    for residual, threshold in ((point.projection_residual, 4.0), (point.lift_residual, 0.08)):
        weight = joint_huber(residual, threshold)[1]
        assert np.any(weight < 1.0) and np.any(weight == 1.0), "both Huber branches must occur"
    assert point.ground is not None and np.any(point.ground[2] == 1.0)
    options = SolverOptions(max_iterations=12, rel_tolerance=1e-12, step_tolerance_m=1e-9) if tight else SolverOptions()
    fast = solve_map(data, ALL_TERMS, poses, options)
    reference = solve_map(data, ALL_TERMS, poses, dataclasses.replace(options, linear_solver="reference"))
    assert fast.iterations == reference.iterations
    assert fast.converged == reference.converged
    assert np.max(np.abs(fast.poses_m - reference.poses_m)) < 1e-6
    assert fast.cost == pytest.approx(reference.cost, rel=1e-9)
    assert fast.cost < fast.initial_cost


def test_the_linear_solver_is_a_checked_choice():
    import config
    from config import ConfigError

    with pytest.raises(ValueError, match="linear_solver"):
        SolverOptions(linear_solver="dense")
    with pytest.raises(ConfigError, match="fusion.linear_solver"):
        config.load(overrides={"fusion.linear_solver": "dense"})
    assert SolverOptions.from_config(config.load().section("fusion")).linear_solver == "banded"
    section = {"max_iterations": 30, "rel_tolerance": 0.3, "step_tolerance_m": 1e-3, "initial_damping": 1e-5, "linear_solver": "reference"}
    assert SolverOptions.from_config(section).linear_solver == "reference"
    assert SolverOptions().linear_solver == "banded"


def test_a_fuser_at_30_hz_fuses_the_same_poses_with_either_solver():
    """The full window at 30 Hz (36 + 18 frames), warm start after warm start: the two solvers' fusers
    stay together (errors would compound over the updates if the steps differed)."""
    from service.fusion.fuser import FuserSettings, PoseFuser

    clip = load_motion("walk", rate_hz=30.0, num_frames=38, seed=2)
    obs = _observations(clip, seed=2)
    base = FuserSettings(past_frames=36, future_frames=18, weights=ALL_TERMS)
    fusers = [PoseFuser(bone_lengths(clip.joints_m[0]), dataclasses.replace(
        base, solver=SolverOptions(linear_solver=name))) for name in ("banded", "reference")]
    worst = 0.0
    for o in obs:
        fast, reference = (f.update(o) for f in fusers)
        assert fast.iterations == reference.iterations
        worst = max(worst, float(np.max(np.abs(fast.poses_m - reference.poses_m))))
    assert fast.window.num_frames == 54
    assert worst < 1e-6
