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
from service.daemon.runner import mean_joint_error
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


@pytest.mark.parametrize("from_calibration", [True, False])
def test_the_orbit_measures_where_the_subject_stands_and_the_capture_uses_it(tmp_path, caplog, from_calibration):
    # The procedural walk's ankle stands 0.08 m over the ground, the config says 0.1 m: an error that the
    # ground term turns into depth. The orbit's still pose triangulates the lower ankle where it is;
    # with fusion.ground.from_calibration the capture's fusion and decision energies take it.
    from sim_bridge.world import load_clip

    cfg = config.load(overrides={"mission.capture_frames": 40, "mission.calibration": "orbit", "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path), "fusion.ground.from_calibration": from_calibration})
    settings = DaemonSettings.from_config(cfg)
    true_d_m = -load_clip("walk", rate_hz=5.0, still_s=0.0, num_frames=200).ankle_contact_height_m

    async def main():
        ep = make_episode(cfg, settings, motion="walk", still_s=40.0)
        return ep, await run_episode(ep, max_time_s=400.0)

    with caplog.at_level(logging.INFO, logger="activemocap.daemon"):
        ep, result = asyncio.run(main())
    assert result.outcome == "completed" and result.counters.get("calibration.refused", 0) == 0
    measured = float(np.max(ep.daemon.calibration.still_pose_m[[10, 13], 2]))
    assert abs(measured - true_d_m) < 0.015, (measured, true_d_m)
    notes = [r.getMessage() for r in caplog.records if r.getMessage().startswith("ground contact from the calibration")]
    assert len(notes) == (1 if from_calibration else 0)
    if from_calibration:
        assert f"lower ankle at down {measured:.3f} m" in notes[0]
    err, n = mean_joint_error(result.decisions, ep.truth)
    # Measured: 0.053 m with the measured contact, 0.084 m with the configured one.
    assert n == 40 and (err < 0.06 if from_calibration else err > 0.07), err
