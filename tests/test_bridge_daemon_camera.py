"""`activemocap sim` and `activemocap run` from one config film and assume the same camera.

The bridge films each frame with a camera pitch; the daemon never sees it and computes the frame's
camera from its own telemetry with its gimbal's pitch, or, where the vehicle reports no gimbal (PX4
SIH, the emulator without ``--gimbal vehicle``), with ``camera.gimbal_pitch_rad``. A bridge that aimed
its pitch at the subject while the daemon assumed the fixed one put every frame's pitch 1-6 degrees
off (9-55 px at f = 512 px): against PX4 SITL the calibration was refused at 13.9 and 15.3 px and
the fused error was 2.1 m (docs/px4.md "Frame and pose times").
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
