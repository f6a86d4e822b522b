"""The gimbal in the plan: the candidates' aimed pitch within the gimbal's limits, the framing hold with it, the
clearance from a runner over the braking horizon, the config keys, and the lockstep flight with a gimbal."""

from __future__ import annotations

import math

import numpy as np
import pytest

import config
from config import ConfigError
from core.camera import Intrinsics, camera_pose_from_drone, project, world_to_camera
from core.observation import Observation
from core.skeleton import PELVIS, bone_lengths
from flightmodel.model import rollout
from flightmodel.params import FlightModelParams
from service.daemon.capture import _STANDING_M, CapturePipeline, Kinematics, PipelineSettings
from service.daemon.settings import DaemonSettings
from service.fusion.fuser import FuserSettings
from flightmodel.braking import braking_paths
from service.planning.clearance import closest_approach, subject_carried_on
from service.planning.framing import framed_for_s
from service.planning.policy import make_policy
from service.planning.uncertainty import UncertaintySettings

WIDE_RAD = (-1.5708, 0.5236)
MARGIN_PX = 50.0


def _pipeline(limits, hold_s: float = 0.0, pitch=None) -> CapturePipeline:
    bones = bone_lengths(np.array([0.0, 0.0, -0.95]) + _STANDING_M)
    settings = PipelineSettings(fuser=FuserSettings(past_frames=6, future_frames=3),
                                uncertainty=UncertaintySettings(visibility_margin_px=MARGIN_PX, framing_hold_s=hold_s),
                                fixed_pitch_rad=pitch, gimbal_pitch_limits_rad=limits)
    return CapturePipeline(bones, make_policy("active"), FlightModelParams(), settings)


def _film(pipe: CapturePipeline, drone_m, limits, start_m: float, speed_m_s: float = 0.0, frames: int = 7):
    """Frames of a standing pose ``start_m`` north of a hovering drone (sliding in at ``speed_m_s``), each
    filmed with the gimbal aimed at its pelvis within ``limits``; the last decision."""
    k = Intrinsics()
    for i in range(frames):
        pelvis = np.array([start_m - speed_m_s * 0.2 * i, 0.0, -0.95])
        joints = pelvis + _STANDING_M
        pitch = float(np.clip(math.atan2(drone_m[2] - pelvis[2], pelvis[0] - drone_m[0]), *limits))
        camera = camera_pose_from_drone(drone_m, 0.0, pitch)
        obs = Observation(timestamp_s=0.2 * i, keypoints_px=project(joints, camera, k), confidence=np.ones(15),
                          lift_m=world_to_camera(joints - joints[PELVIS] + camera.position_m, camera), camera=camera,
                          intrinsics=k, frame_id=i)
        decision = pipe.step(obs, Kinematics(drone_m, np.zeros(3), np.zeros(3), 0.0, np.zeros(3)))
    return decision


def test_the_candidates_pitch_is_clamped_to_the_gimbal_and_the_visibility_check_uses_it():
    # 4 m from the subject, 2 m up: aimed, every candidate frames it; a gimbal that cannot look down past
    # -0.05 rad loses the ankles under the image from the climbing candidates, and is commanded to its limit.
    drone = np.array([0.0, 0.0, -2.0])
    wide = _film(_pipeline(WIDE_RAD), drone, WIDE_RAD, 4.0)
    assert wide.valid.all() and wide.gimbal_pitch_rad < -0.2
    narrow_rad = (-0.05, 0.5236)
    narrow = _film(_pipeline(narrow_rad), drone, narrow_rad, 4.0)
    names = list(narrow.candidate_names)
    climbing = [names.index(n) for n in ("up", "left_up", "right_up")]
    assert not narrow.valid[climbing].any() and narrow.valid[names.index("center")]
    assert narrow.gimbal_pitch_rad == -0.05


def test_the_framing_hold_follows_the_gimbal():
    # The fixed camera's case (tests/test_planning_framing.py): a subject walking in at 1.3 m/s at a drone 2 m up
    # leaves the fixed image under a climbing candidate within the 2 s hold; an aimed gimbal keeps it.
    drone = np.array([0.0, 0.0, -2.0])
    fixed = _film(_pipeline(WIDE_RAD, hold_s=2.0, pitch=-0.1), drone, (-0.1, -0.1 + 1e-9), 7.0, speed_m_s=1.3)
    names = list(fixed.candidate_names)
    climbing = [names.index(n) for n in ("up", "left_up", "right_up")]
    assert not fixed.valid[climbing].any()
    aimed = _film(_pipeline(WIDE_RAD, hold_s=2.0), drone, WIDE_RAD, 7.0, speed_m_s=1.3)
    assert aimed.valid.all()
    # Coming in at 2 m/s, the subject ends up 1-2 m from a stopped drone: too close for the image from 2 m up
    # even aimed; from higher up, the gimbal looking down, the whole body fits.
    close = _film(_pipeline(WIDE_RAD, hold_s=2.0), drone, WIDE_RAD, 8.0, speed_m_s=2.0)
    assert close.valid[climbing].all() and not close.valid.all()
    assert _film(_pipeline(WIDE_RAD, hold_s=0.0), drone, WIDE_RAD, 8.0, speed_m_s=2.0).valid.all()


def test_framed_for_s_with_a_gimbal_is_the_fixed_camera_at_the_clamped_pitch():
    pose = np.array([3.0, 0.0, -0.95]) + _STANDING_M
    ends = np.array([[0.0, 0.0, -a] for a in (1.5, 2.5, 3.5)])
    walk = np.array([-0.5, 0.0, 0.0])
    aimed = framed_for_s(ends, pose, walk, None, Intrinsics(), MARGIN_PX, 2.0, pitch_limits_rad=WIDE_RAD)
    np.testing.assert_array_equal(aimed, [2.0, 2.0, 2.0])  # 2 m away at the end, still all in view
    pinned = framed_for_s(ends, pose, walk, None, Intrinsics(), MARGIN_PX, 2.0, pitch_limits_rad=(-0.1, -0.1))
    np.testing.assert_array_equal(pinned, framed_for_s(ends, pose, walk, -0.1, Intrinsics(), MARGIN_PX, 2.0))
    assert pinned.min() < 2.0


def test_braking_paths_continue_the_flight_model_commanded_to_a_hover():
    params = FlightModelParams()
    drone, velocity, accel = np.array([0.0, 0.0, -2.0]), np.array([3.0, 0.0, 0.0]), np.zeros(3)
    commands = np.array([[4.0, 0.0, 0.0], [0.0, -4.0, 0.0]])
    positions = np.stack([rollout(params, drone, velocity, accel, np.repeat(c[None], 3, axis=0)).positions_m for c in commands])
    assert braking_paths(params, drone, velocity, accel, commands, positions, 0.0).shape == (2, 0, 3)
    braking = braking_paths(params, drone, velocity, accel, commands, positions, 2.0)
    assert braking.shape == (2, 10, 3)
    by_hand = rollout(params, drone, velocity, accel, np.concatenate([np.repeat(commands[:1], 3, axis=0), np.zeros((10, 3))]))
    np.testing.assert_allclose(braking[0], by_hand.positions_m[3:], atol=1e-12)
    assert np.linalg.norm(by_hand.velocities_m_s[-1]) < 0.15 * np.linalg.norm(by_hand.velocities_m_s[2])  # nearly stopped
    shifted = braking_paths(params, drone, velocity, accel, commands, positions + 1.0, 2.0)  # placed at the candidate's end
    np.testing.assert_allclose(shifted, braking + 1.0, atol=1e-12)
    with pytest.raises(ValueError, match="horizon_s"):
        braking_paths(params, drone, velocity, accel, commands, positions, -1.0)


def test_the_clearance_over_the_braking_horizon_sees_a_runner_that_the_steps_do_not():
    # A drone flying north at 2 m/s has two candidates: hover, or on north at 4 m/s. A runner 5 m north and 9 m
    # west runs east at 3 m/s. Over the 0.6 s of the steps both keep 8 m; but the fast one cannot stop before
    # the runner's line (its braking path ends 4 m north) and the runner passes within 2 m of it, while the
    # braking hover keeps 3 m.
    params = FlightModelParams()
    drone, velocity, accel = np.array([0.0, 0.0, -2.0]), np.array([2.0, 0.0, 0.0]), np.zeros(3)
    commands = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    positions = np.stack([rollout(params, drone, velocity, accel, np.repeat(c[None], 3, axis=0)).positions_m for c in commands])
    runner_now = np.array([5.0, -9.0, -0.95])
    pelvis = runner_now + np.array([[0.0, 0.6 * i, 0.0] for i in range(1, 4)])  # 3 m/s east, 0.2 s steps
    braking = braking_paths(params, drone, velocity, accel, commands, positions, 2.0)
    after = subject_carried_on(pelvis[-1], np.array([0.0, 3.0, 0.5]), braking.shape[1], params.dt_s)
    np.testing.assert_allclose(after[-1], pelvis[-1] + np.array([0.0, 6.0, 0.0]))  # horizontal only
    short = closest_approach(drone - runner_now, positions, pelvis)
    assert short.min() > 8.0
    long = closest_approach(drone - runner_now, positions, pelvis, braking, after)
    assert long[0] > 3.0 and long[1] < 2.0
    np.testing.assert_array_equal(closest_approach(drone - runner_now, positions, pelvis, braking[:, :0], after[:0]), short)


@pytest.mark.parametrize("limits, says", [([0.2, -0.3], "min < max"), ([0.1], "min < max"), ([-2.0, 0.2], "outside its bounds")])
def test_the_gimbal_limits_key_is_checked(limits, says):
    assert DaemonSettings.from_config(config.load()).gimbal_pitch_limits_rad == WIDE_RAD
    with pytest.raises(ConfigError, match=rf"camera.gimbal_pitch_limits_rad.*{says}"):
        DaemonSettings.from_config(config.load().with_overrides({"camera.gimbal_pitch_limits_rad": limits}))


def test_the_clearance_horizon_key_is_checked_and_reaches_the_pipeline():
    from service.daemon.runner import pipeline_settings

    with pytest.raises(ConfigError, match="planning.clearance_horizon_s"):
        config.load().with_overrides({"planning.clearance_horizon_s": -1.0})
    cfg = config.load().with_overrides({"planning.clearance_horizon_s": 2.0, "camera.gimbal_pitch_limits_rad": [-1.0, 0.25]})
    settings = pipeline_settings(cfg, DaemonSettings.from_config(cfg))
    assert settings.clearance_horizon_s == 2.0 and settings.gimbal_pitch_limits_rad == (-1.0, 0.25)
    with pytest.raises(ValueError, match="clearance_horizon_s"):
        PipelineSettings(clearance_horizon_s=float("nan"))
    with pytest.raises(ValueError, match="gimbal_pitch_limits_rad"):
        PipelineSettings(gimbal_pitch_limits_rad=(0.3, 0.1))


def test_a_runner_lost_by_the_fixed_camera_is_kept_by_the_gimbal_in_lockstep():
    # run_circle seed 2 at 5 Hz: the fixed camera loses the runner passing under it and the failsafe ends the
    # capture after 31 frames; the daemon aiming the vehicle's gimbal captures them all, its camera model right.
    from activemocap.experiments import flight

    fixed = flight.run_episode("run_circle", "active", 2, flight.FlightExperimentSettings(frames=45))
    assert fixed.outcome == "failsafe" and fixed.frames_captured < 45
    aimed = flight.run_episode("run_circle", "active", 2, flight.FlightExperimentSettings(frames=45, gimbal=True))
    assert aimed.outcome == "completed" and aimed.frames_captured == 45
    assert float(aimed.camera_errors[:, 1].max()) < 0.05  # the daemon's pitch is the gimbal's, within its slew
    assert aimed.mean_error_m < 0.08


def test_eval_flight_gimbal_flag_and_key(tmp_path, capsys):
    from activemocap.cli import main
    from activemocap.experiments import flight

    assert flight.FlightExperimentSettings.from_config(config.load()).gimbal is False
    assert flight.FlightExperimentSettings.from_config(config.load(), gimbal=True).gimbal is True
    with pytest.raises(ConfigError, match="flight_experiment.gimbal"):
        config.load().with_overrides({"flight_experiment.gimbal": "yes"})
    assert main(["eval", "flight", "--gimbal", "--drones", "2", "--policies", "coordinated", "--out", str(tmp_path / "t")]) == 2
    assert "--gimbal: team episodes" in capsys.readouterr().err


def test_a_hover_with_a_gimbal_holds_and_aims_it_at_the_subject_carried_on():
    # The capture aims the gimbal only at its decisions; a runner lost under the drone stops the plans, and
    # the gimbal stayed looking down where it had been (15 Hz run_circle, failsafe after 290 frames).
    import asyncio
    from types import SimpleNamespace

    from service.daemon.handoff import SubjectTrack
    from service.daemon.mission import State
    from service.daemon.reacquire import Reacquisition

    def hover(limits):
        settings = DaemonSettings.from_config(config.load().with_overrides({"camera.gimbal_pitch_limits_rad": limits}))
        mission = SimpleNamespace(state=State.HOVER)
        aimed, commands = [], []

        class Handoff:
            gimbal = True
            subject_track = SubjectTrack(0.0, np.array([2.0, 0.0, -0.95]) + _STANDING_M, np.array([1.0, 0.0, 0.0]))

            async def aim_gimbal(self, pitch_rad):
                aimed.append(pitch_rad)

        class Clock:
            t = 1.0

            def now_s(self):
                return self.t

            async def sleep_until(self, t_s):
                self.t = t_s
                mission.state = State.CAPTURING if self.t > 1.15 else State.HOVER  # a frame showed it again

        drone = SimpleNamespace(position_m=np.array([0.0, 0.0, -3.0]), altitude_m=3.0, home_m=np.zeros(3))
        reacquisition = Reacquisition(settings, mission, SimpleNamespace(state=lambda: drone), Clock(),
                                      SimpleNamespace(command=commands.append), Handoff())
        assert reacquisition.applies()
        asyncio.run(reacquisition.run())
        assert all(np.all(c.velocity_ned_m_s == 0.0) and c.yaw_rad == pytest.approx(0.0) for c in commands) and commands
        return aimed

    # the pelvis carried on at 1 m/s: 3 m then 3.1 m ahead of the drone, 2.05 m below it
    np.testing.assert_allclose(hover([-1.5708, 0.5236]), [math.atan2(-2.05, 3.0), math.atan2(-2.05, 3.1)])
    assert hover([-0.5, 0.5]) == [-0.5, -0.5]
