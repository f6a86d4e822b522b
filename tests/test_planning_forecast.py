"""The forecast continues the motion at constant velocity and keeps bone lengths."""

from __future__ import annotations

import numpy as np
import pytest

from service.observation import InputError
from service.planning.forecast import forecast_poses
from service.skeleton import bone_lengths
from tests.conftest_planning import _T_POSE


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
