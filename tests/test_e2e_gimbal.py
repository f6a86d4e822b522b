"""The gimbal path end to end: the emulator carries a pitch gimbal, the daemon finds it through MAVSDK and aims it.

The bridge's camera takes the emulator's gimbal pitch, so the fused error stays small only if the
daemon's commands reach the gimbal and the pitch the daemon assumes for each frame is the one the
camera had: a camera pitch off by the difference between the fixed and the aimed pitch (about
0.3 rad here) puts the subject metres away.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.daemon.loopback import SimProcess, SimSpec
from service.daemon.mission import State
from service.daemon.runner import envelope_violations, mean_joint_error
from tests.conftest_daemon import fly, free_ports
from tests.test_e2e_loopback import ERROR_BOUND_M

pytestmark = [pytest.mark.slow, pytest.mark.network]

FIXED_PITCH_RAD = -0.1


@pytest.fixture
def gimballed_loopback():
    mav, zen = free_ports()
    sim = SimProcess(SimSpec(mavlink_port=mav, zenoh_port=zen, still_s=30.0, gimbal=True, gimbal_pitch_rad=FIXED_PITCH_RAD)).start()
    try:
        yield sim
    finally:
        sim.stop()


def test_daemon_aims_the_emulated_gimbal_at_the_subject(gimballed_loopback, tmp_path):
    result, daemon = fly(gimballed_loopback, tmp_path, **{"mission.capture_frames": 30, "vehicle.gimbal": "auto",
                                                          "camera.gimbal_pitch_rad": FIXED_PITCH_RAD})
    assert result.outcome == "completed", "\n".join(f"{t.target.value}: {t.reason}" for t in result.transitions)
    assert State.CAPTURING in [t.target for t in result.transitions]
    aimed = np.array([d.gimbal_pitch_rad for d in result.decisions])
    assert aimed.size >= 30
    assert np.median(aimed) < FIXED_PITCH_RAD - 0.1, f"aimed pitches {aimed.min():.2f}..{aimed.max():.2f} rad"
    snap = gimballed_loopback.command("snapshot")
    assert snap["gimbal_commands"] >= 30  # one per decision at least
    assert snap["gimbal_pitch_rad"] == pytest.approx(aimed[-1], abs=0.02)  # the last aim, held after the capture
    err, n = mean_joint_error(result.decisions, gimballed_loopback.ground_truth())
    assert n >= 30 and err < ERROR_BOUND_M, f"mean per-joint error {err:.3f} m over {n} frames"
    assert envelope_violations(daemon) == 0
