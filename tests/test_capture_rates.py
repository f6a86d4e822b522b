"""The capture pipeline fuses every frame and plans once per control step of the flight model."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.fusion import orbit_scene
from flightmodel.params import FlightModelParams
from service.daemon.capture import CapturePipeline, Kinematics, PipelineSettings, observed_window
from service.fusion.fuser import FuserSettings
from service.planning.policy import make_policy
from core.skeleton import bone_lengths
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observations
from core.camera import Intrinsics
from core.skeleton import PELVIS


def _observations(rate_hz: float, frames: int):
    clip = load_motion("walk", rate_hz=rate_hz, num_frames=frames)
    cams = orbit_cameras(clip.joints_m[:, PELVIS], clip.times_s, 7.0, 1.5, 0.5)
    obs = simulate_observations(clip.joints_m, cams, Intrinsics(), ObservationNoise(), np.random.default_rng(0), clip.times_s)
    return clip, cams, obs


@pytest.mark.parametrize(("rate_hz", "stride"), [(5.0, 1), (15.0, 3), (30.0, 6)])
def test_plans_once_per_control_step_on_the_window_taken_at_that_step(rate_hz, stride):
    clip, cams, obs = _observations(rate_hz, 8 * stride + 1)
    k = 6 * stride
    settings = PipelineSettings(fuser=FuserSettings(past_frames=k, future_frames=3 * stride))
    pipe = CapturePipeline(bone_lengths(clip.joints_m[0]), make_policy("active"), FlightModelParams(), settings)
    planned = []
    for i, o in enumerate(obs):
        kin = Kinematics(cams.position_m[i], np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
        d = pipe.step(o, kin)
        planned.append(d.planned)
        assert d.fused.current_pose_m is not None and d.frame_id == o.frame_id
        np.testing.assert_allclose(d.pose_m, d.fused.current_pose_m)
        if d.planned:
            past, poses = observed_window(d.fused, stride)
            assert past.times_s[-1] == o.timestamp_s and poses.shape[0] == past.num_frames
            np.testing.assert_allclose(np.diff(past.times_s), 0.2, atol=1e-9)  # the window at the control step
        else:
            np.testing.assert_array_equal(d.velocity_m_s, last.velocity_m_s)
            assert d.chosen_index == last.chosen_index
        last = d
    expected = [i % stride == 0 for i in range(len(obs))]
    assert planned == expected


def test_a_frame_clock_that_jumps_back_plans_at_once():
    """After the fuser starts over (a failed window, a link that came back with another time base),
    a frame stamped before the last plan is planned, never answered with that stale plan."""
    clip, cams, obs = _observations(15.0, 12)
    pipe = CapturePipeline(bone_lengths(clip.joints_m[0]), make_policy("active"), FlightModelParams(),
                           PipelineSettings(fuser=FuserSettings(past_frames=9, future_frames=3)))
    kin = lambda i: Kinematics(cams.position_m[i], np.zeros(3), np.zeros(3), 0.0, np.zeros(3))  # noqa: E731
    for i in range(8, 12):
        pipe.step(obs[i], kin(i))
    pipe.fuser.reset()
    assert pipe.step(obs[2], kin(2)).planned
