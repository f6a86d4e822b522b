"""The daemon refuses a nonsense calibration (lockstep: simulated time, in-process emulated PX4).

The subject starts walking 8 s into the mission, during the first calibration orbit (as in the
issue: the still phase ran from the bridge's start, not the daemon's): the still-pose fit gives
bones of 1e-5 m and metres. The daemon must refuse it, say which checks failed and by how much,
orbit again (the subject now stands at the end of the walk), and capture with human-sized bones;
with one attempt only it must fall back to the average bones.
"""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

import config
from activemocap.lockstep import make_episode, run_episode
from service.daemon.settings import DaemonSettings
from core.skeleton import AVERAGE_BONE_LENGTHS_M

pytestmark = pytest.mark.slow


def _fly(tmp_path, attempts: int):
    cfg = config.load(overrides={"mission.capture_frames": 5, "mission.calibration": "orbit",
                                 "mission.calibration_attempts": attempts, "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path)})
    settings = DaemonSettings.from_config(cfg)

    async def main():
        ep = make_episode(cfg, settings, motion="walk", still_s=8.0)
        return ep, await run_episode(ep, max_time_s=400.0)

    return asyncio.run(main())


def test_a_subject_walking_during_the_orbit_is_refused_then_calibrated_on_the_next_orbit(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="activemocap.daemon"):
        ep, result = _fly(tmp_path, attempts=2)
    assert result.outcome == "completed"
    assert result.counters["calibration.attempts"] == 2 and result.counters["calibration.refused"] == 1
    refused = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 1 and refused[0].startswith("calibration attempt 1 of 2 refused: ")
    assert "below its" in refused[0] and "calibration.bone_min_m" in refused[0]
    assert "the subject moved" in refused[0] and "orbiting again" in refused[0]
    bones = ep.daemon.bone_lengths_m
    checks = ep.daemon.s.calibration_checks
    assert np.all(bones >= checks.bone_min_m) and np.all(bones <= checks.bone_max_m)
    assert not np.allclose(bones, AVERAGE_BONE_LENGTHS_M)


def test_with_one_attempt_a_refused_calibration_falls_back_to_the_average_bones(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="activemocap.daemon"):
        ep, result = _fly(tmp_path, attempts=1)
    assert result.outcome == "completed"
    assert result.counters["calibration.refused"] == 1
    assert np.array_equal(ep.daemon.bone_lengths_m, AVERAGE_BONE_LENGTHS_M)
    assert any("calibration attempt 1 of 1 refused" in r.getMessage() and "using the average bone lengths" in r.getMessage()
               for r in caplog.records)
