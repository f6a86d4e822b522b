"""service/fusion/swap.py: the left/right swap test, alone and in the fuser."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.skeleton import L_WRIST, NUM_JOINTS, R_WRIST
from service.fusion.fuser import FuserSettings, PoseFuser
from service.fusion.swap import MIRROR, swap_test, swapped
from sim_bridge.motion import load_motion
from tests.support.fusion import orbit_scene


def test_mirror_exchanges_the_sides_only():
    assert MIRROR[R_WRIST] == L_WRIST and MIRROR[L_WRIST] == R_WRIST
    assert np.array_equal(MIRROR[MIRROR], np.arange(NUM_JOINTS))
    assert int(np.sum(MIRROR != np.arange(NUM_JOINTS))) == 12


def test_a_swapped_frame_is_exchanged_back_and_a_right_one_kept():
    joints, _, obs = orbit_scene("walk", num_frames=4, seed=1)
    right = obs[2]
    kept, exchanged = swap_test(right, joints[2])
    assert not exchanged and kept is right
    back, exchanged = swap_test(swapped(right), joints[2])
    assert exchanged
    np.testing.assert_array_equal(back.keypoints_px, right.keypoints_px)
    np.testing.assert_array_equal(back.lift_m, right.lift_m)


def test_too_few_confident_joints_or_no_forecast_decide_nothing():
    joints, _, obs = orbit_scene("walk", num_frames=3, seed=2)
    few = replace(obs[1], confidence=np.where(np.arange(NUM_JOINTS) < 3, 1.0, 0.0))
    assert not swap_test(swapped(few), joints[1])[1]
    assert not swap_test(swapped(obs[1]), np.full((NUM_JOINTS, 3), np.nan))[1]
    with pytest.raises(ValueError, match="swap_ratio"):
        swap_test(obs[1], joints[1], ratio=0.0)


def _fused_wrist_error(swap_ratio: float):
    joints, _, obs = orbit_scene("walk", num_frames=12, seed=3)
    bones = load_motion("walk", rate_hz=5.0, num_frames=12, seed=3).bone_lengths_m
    fuser = PoseFuser(bones, FuserSettings(swap_ratio=swap_ratio))
    errors = []
    for t, o in enumerate(obs):
        result = fuser.update(swapped(o) if t == 7 else o)
        current = result.poses_m[result.current_index]
        errors.append(np.linalg.norm(current[[R_WRIST, L_WRIST]] - joints[t][[R_WRIST, L_WRIST]], axis=-1).mean())
    return fuser.swaps, np.array(errors)


def test_the_fuser_undoes_a_swapped_frame():
    swaps_off, off = _fused_wrist_error(0.0)
    swaps_on, on = _fused_wrist_error(0.5)
    assert swaps_off == 0 and swaps_on == 1  # the frame seen from where its sides lie 10-40 px apart
    assert on[7] < 0.5 * off[7]
    np.testing.assert_allclose(on[:7], off[:7])  # the frames before it are fused alike
