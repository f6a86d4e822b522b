"""Helpers for the bridge tests: a small world on a procedural motion."""

from __future__ import annotations

import math

from core.camera import Intrinsics
from sim_bridge.observe import ObservationNoise
from sim_bridge.world import World, load_clip


def small_world(still_s: float = 1.0, rate_hz: float = 5.0, motion: str = "walk", seed: int = 0, gimbal: str = "aim") -> World:
    clip = load_clip(motion, rate_hz=rate_hz, still_s=still_s, subject_position_m=(7.0, 0.0),
                     subject_heading_rad=math.pi, seed=seed)
    return World(clip, still_s=still_s, intrinsics=Intrinsics(), noise=ObservationNoise(std_2d_px=3.0, std_3d_m=0.05),
                 gimbal=gimbal, fixed_pitch_rad=-0.1, seed=seed)
