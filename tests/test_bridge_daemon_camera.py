"""`activemocap sim` and `activemocap run` from one config film and assume the same camera.

The bridge films each frame with a camera pitch; the daemon never sees it and computes the frame's
camera from its own telemetry with its gimbal's pitch, or, where the vehicle reports no gimbal (PX4
SIH, the emulator without ``--gimbal vehicle``), with ``camera.gimbal_pitch_rad``. A bridge that aimed
its pitch at the subject while the daemon assumed the fixed one put every frame's pitch 1-6 degrees
off (9-55 px at f = 512 px): against PX4 SITL the calibration was refused at 13.9 and 15.3 px and
the fused error was 2.1 m (docs/px4.md "Frame and pose times"). A sender that still films with
another pitch, and says so in its messages, is warned about by the daemon.
"""

from __future__ import annotations

import math

import numpy as np

import config
from core.skeleton import PELVIS
from service.daemon.intake import ObservationIntake
from service.daemon.settings import DaemonSettings
from service.daemon.telemetry import PoseHistory
from sim_bridge.world import VehiclePose, world_from_config


class _Telemetry:
    def __init__(self, time_s: float, position_m, yaw_rad: float) -> None:
        self.history = PoseHistory()
        self.history.add(time_s, position_m, yaw_rad)


def test_the_bridges_default_camera_is_the_one_the_daemon_computes_without_a_gimbal():
    cfg = config.load()
    world = world_from_config(cfg, motion="walk", still_s=0.0, num_frames=2)  # as `activemocap sim` builds it
    settings = DaemonSettings.from_config(cfg)
    pelvis = world.subject_at(0.0)[PELVIS]
    # The start viewpoint (7 m south, 2 m up), an orbit point 1.5 m higher, a close viewpoint beside the subject.
    for position, yaw in (([0.0, 0.0, -2.0], 0.0), ([7.0, -7.0, -3.5], math.pi / 2), ([4.0, 1.0, -2.5], -0.3)):
        vehicle = VehiclePose(10.0, position, yaw)
        filmed = world.capture(0, 0.0, vehicle, timestamp_s=10.0).camera
        intake = ObservationIntake(settings, _Telemetry(10.0, position, yaw), clock=None, counters={}, warn=None)
        assumed = intake.camera_for(10.0)
        angle = math.degrees(math.acos(np.clip(filmed.optical_axis @ assumed.optical_axis, -1.0, 1.0)))
        assert angle < 1e-6, f"from {position}: the bridge's camera is {angle:.2f} deg off the daemon's"
        assert np.allclose(filmed.position_m, assumed.position_m) and np.allclose(filmed.rotation, assumed.rotation)
        # and the pitch it would have aimed at the pelvis is not the fixed one: the test means something here
        d = pelvis - np.asarray(position)
        aimed = math.atan2(-d[2], math.hypot(d[0], d[1]))
        assert abs(aimed - settings.gimbal_pitch_rad) > math.radians(1.0)


class _Clock:
    def now_s(self) -> float:
        return 0.0


def _intake_fed(gimbal: str, frames: int):
    """The daemon's intake fed ``frames`` messages of a bridge filming with ``gimbal`` from a still vehicle; (counters, warnings)."""
    from collections import Counter

    from core.messages import ObservationMsg

    cfg = config.load()
    world = world_from_config(cfg, motion="walk", still_s=0.0, num_frames=2, gimbal=gimbal)
    settings = DaemonSettings.from_config(cfg)
    position, yaw = [0.0, 0.0, -2.0], 0.0
    telemetry = _Telemetry(0.0, position, yaw)
    counters, warnings = Counter(), []

    def warn(kind, message, *args):
        counters[kind] += 1
        warnings.append(message % args)

    intake = ObservationIntake(settings, telemetry, _Clock(), counters, warn)
    for k in range(frames):
        t = 0.01 * k
        telemetry.history.add(t, position, yaw)
        capture = world.capture(k, 0.0, VehiclePose(t, position, yaw), timestamp_s=t)
        assert intake.pose(ObservationMsg.from_observation(capture.observation, source="sim_bridge")) is not None
    return counters, warnings


def test_a_sender_filming_with_another_pitch_is_warned_about():
    counters, warnings = _intake_fed("aim", 24)
    assert not warnings  # not before SENDER_PITCH_FRAMES frames: a gimbal's slew is not a wrong camera
    counters, warnings = _intake_fed("aim", 30)
    assert counters["observation.camera_pitch_differs"] == 6 and warnings
    assert "2.9 deg off the daemon's -5.7 deg" in warnings[0] and "--gimbal fixed" in warnings[0]
    counters, warnings = _intake_fed("fixed", 30)
    assert not warnings and not counters
