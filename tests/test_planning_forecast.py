"""The forecast continues the motion at constant velocity and keeps bone lengths."""

from __future__ import annotations

import numpy as np
import pytest

from core.observation import InputError
from service.planning.forecast import forecast_poses
from core.skeleton import bone_lengths
from tests.support.planning import _T_POSE


def test_rigid_translation_continues_exactly():
    v = np.array([0.3, -0.1, 0.0])
    past = _T_POSE + v * np.arange(3)[:, None, None]
    future = forecast_poses(past, bone_lengths(_T_POSE), 3)
    expected = _T_POSE + v * np.arange(3, 6)[:, None, None]
    assert np.allclose(future, expected, atol=1e-9)


def test_rotating_limb_keeps_bone_lengths():
    """Constant joint velocities would stretch a swinging arm; the bone term keeps it near length."""
    lengths = bone_lengths(_T_POSE)
    past = np.stack([_T_POSE, _T_POSE])
    wrist = 4
    elbow = past[0, 3]
    for i, angle in enumerate((0.0, 0.5)):
        r = np.linalg.norm(_T_POSE[wrist] - elbow)
        past[i, wrist] = elbow + r * np.array([np.sin(angle), np.cos(angle), 0.0])
    future = forecast_poses(past, lengths, 2)
    naive = past[1] + (past[1] - past[0]) * np.arange(1, 3)[:, None, None]
    err_naive = np.abs(bone_lengths(naive) - lengths).max()
    err = np.abs(bone_lengths(future) - lengths).max()
    assert err < 0.5 * err_naive
    assert np.all(np.isfinite(future))


def test_one_past_frame_stays_in_place():
    future = forecast_poses(_T_POSE[None], bone_lengths(_T_POSE), 2)
    assert np.allclose(future, _T_POSE, atol=1e-9)


def test_bad_inputs_name_the_field():
    with pytest.raises(InputError, match="past_poses_m"):
        forecast_poses(np.full((2, 15, 3), np.nan), bone_lengths(_T_POSE), 1)
    with pytest.raises(InputError, match="num_future"):
        forecast_poses(_T_POSE[None], bone_lengths(_T_POSE), 0)


def _forecast_energy(future_flat, past, lengths, m, wa=1.0, wb=1.0):
    z = np.concatenate([past[-2:], future_flat.reshape(m, 15, 3)])
    acc = z[2:] - 2.0 * z[1:-1] + z[:-2]
    from core.skeleton import BONES

    v = z[2:, BONES[:, 0]] - z[2:, BONES[:, 1]]
    d = np.sqrt(np.sum(v * v, axis=-1) + 1e-12)
    return wa * np.sum(acc**2) + wb * np.sum((d - lengths) ** 2)


@pytest.mark.parametrize(("m", "tolerance_m"), [(1, 1e-5), (3, 1e-5), (3, 1e-9)])
def test_converges_to_a_minimum_of_the_forecast_energy(m, tolerance_m):
    """A walking-like state with swinging limbs: the result is stationary to the tolerance (central differences), below the start."""
    from service.planning.forecast import ForecastSettings

    rng = np.random.default_rng(m)
    lengths = bone_lengths(_T_POSE)
    step = np.array([0.25, 0.05, 0.0]) + rng.normal(scale=0.08, size=(15, 3))  # per-joint velocity, limbs out of step
    past = np.stack([_T_POSE, _T_POSE + step])
    future = forecast_poses(past, lengths, m, ForecastSettings(tolerance_m=tolerance_m))
    x = future.reshape(-1)
    h = 1e-6
    grad = np.array([(_forecast_energy(x + h * e, past, lengths, m) - _forecast_energy(x - h * e, past, lengths, m)) / (2 * h) for e in np.eye(x.size)])
    start = (past[-1] + step * np.arange(1, m + 1)[:, None, None]).reshape(-1)
    assert np.max(np.abs(grad)) < max(10.0 * tolerance_m, 1e-8)  # |grad| ~ |H step| with the last step below the tolerance
    assert _forecast_energy(x, past, lengths, m) < _forecast_energy(start, past, lengths, m)


@pytest.mark.parametrize("m", [1, 3])
def test_default_tolerance_holds_against_a_tight_solve(m):
    """The early stop (quadratic convergence) leaves the forecast within the tolerance of the minimiser."""
    from service.planning.forecast import ForecastSettings

    lengths = bone_lengths(_T_POSE)
    settings = ForecastSettings()
    tight = ForecastSettings(tolerance_m=1e-12, max_iterations=60)
    worst = 0.0
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        step = np.array([0.25, 0.05, 0.0]) + rng.normal(scale=0.08, size=(15, 3))
        past = np.stack([_T_POSE, _T_POSE + step])
        diff = forecast_poses(past, lengths, m, settings) - forecast_poses(past, lengths, m, tight)
        worst = max(worst, float(np.max(np.abs(diff))))
    assert worst <= settings.tolerance_m


def test_a_step_that_raises_the_cost_is_halved_without_a_new_factorisation(monkeypatch):
    """Swinging limbs where full Newton steps overshoot: halving them (cost evaluations only) reaches the
    same minimiser as the damping fallback alone, with fewer Cholesky factorisations."""
    import torch

    from service.planning import forecast

    lengths = bone_lengths(_T_POSE)
    calls = {"n": 0}
    cholesky = torch.linalg.cholesky_ex

    def counted(*args, **kwargs):
        calls["n"] += 1
        return cholesky(*args, **kwargs)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", counted)
    settings = forecast.ForecastSettings(tolerance_m=1e-6)
    results, counts, default = {}, {}, forecast._BACKTRACKING_HALVINGS
    for halvings in (default, 0):
        monkeypatch.setattr(forecast, "_BACKTRACKING_HALVINGS", halvings)
        calls["n"], out = 0, []
        for seed in (2, 3, 7, 8):  # states whose first full Newton step raises the cost
            rng = np.random.default_rng(seed)
            step = np.array([0.25, 0.05, 0.0]) + rng.normal(scale=0.08, size=(15, 3))
            out.append(forecast_poses(np.stack([_T_POSE, _T_POSE + step]), lengths, 3, settings))
        results[halvings], counts[halvings] = np.array(out), calls["n"]
    assert np.max(np.abs(results[default] - results[0])) < 1e-5
    assert counts[default] < counts[0]
