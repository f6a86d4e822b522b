"""benchmarks/team_geometry.py: a second camera 90 degrees from the first cuts the fused error (a short walk)."""

from __future__ import annotations

import math

import numpy as np

import config
from tests.support.benchmarks import load_benchmark


def test_two_cameras_90_degrees_apart_beat_one_and_fuse_every_view():
    bench = load_benchmark("team_geometry")
    setup = bench.episode_setup("walk", config.load(), frames=24)
    first = setup["settings"].mission.start_bearing_rad
    one = bench.run_case(setup, 0, [first], 7.0)
    two = bench.run_case(setup, 0, first + math.radians(90.0) * np.arange(2), 7.0)
    assert one["frames_evaluated"] == two["frames_evaluated"] == 24 - setup["fuser"].past_frames + 1
    assert one["mean_views_per_window"] == 0.0
    # Every observed frame of every window carries the other camera's view of it (k of them once the window is full).
    k = setup["fuser"].past_frames
    assert two["mean_views_per_window"] == np.mean([min(i + 1, k) for i in range(24)])
    # The second camera sees the first one's depth side-on: the pelvis error drops several-fold.
    assert two["mean_error_m"] < 0.7 * one["mean_error_m"]
    assert two["pelvis_error_m"] < 0.5 * one["pelvis_error_m"]


def test_the_phase_of_the_frames_in_the_motion_no_longer_changes_the_error():
    """Frames half a camera frame off the clip's samples: the same motion (loaded at 60 Hz), the same error.
    Interpolated between 5 Hz samples, the walk fused 13 % lower there (docs/motion.md)."""
    bench = load_benchmark("team_geometry")
    setup = bench.episode_setup("walk", config.load(), frames=40)
    bearings = setup["settings"].mission.start_bearing_rad + math.radians(90.0) * np.arange(2)
    on = bench.run_case(setup, 0, bearings, 7.0)
    off = bench.run_case(setup, 0, bearings, 7.0, phase_s=0.5 / setup["exp"].rate_hz)
    assert abs(off["mean_error_m"] - on["mean_error_m"]) < 0.03 * on["mean_error_m"], (on["mean_error_m"], off["mean_error_m"])
