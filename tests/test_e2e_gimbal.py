"""The gimbal path end to end: the emulator carries a pitch gimbal, the daemon finds it through MAVSDK and aims it.

The bridge's camera takes the emulator's gimbal pitch, so the fused error stays small only if the
daemon's commands reach the gimbal and the pitch the daemon assumes for each frame is the one the
camera had: a camera pitch off by the difference between the fixed and the aimed pitch (about
0.3 rad here) puts the subject metres away.

What the daemon should aim at is taken from the geometry it actually had, not from timing: the
loopback's subject stands until the capture starts (``SimSpec.still = "until-capture"``), and the
aimed pitch of each decision is compared with the pitch from the drone's planned position to the
subject's true pelvis at that frame. The start viewpoint is 3.5 m up, so that geometry asks for a
pitch well below the fixed one (about -0.34 rad at the 7 m start) on any machine.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import look_at
from activemocap.loopback import SimProcess, SimSpec
from service.daemon.mission import State
from service.daemon.runner import envelope_violations, mean_joint_error
from tests.support.daemon import fly, free_ports
from core.skeleton import PELVIS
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
                                                          "camera.gimbal_pitch_rad": FIXED_PITCH_RAD,
                                                          "mission.start_altitude_m": 3.5})
    assert result.outcome == "completed", "\n".join(f"{t.target.value}: {t.reason}" for t in result.transitions)
    assert State.CAPTURING in [t.target for t in result.transitions]
    truth = gimballed_loopback.ground_truth()
    aimed_all = np.array([d.gimbal_pitch_rad for d in result.decisions])
    assert aimed_all.size >= 30
    # The pitch that points the planned camera position at the subject's true pelvis, frame by frame
    # (decisions that hover, with no candidate chosen, aim from where the drone is: left out here).
    moving = [d for d in result.decisions if d.chosen_index >= 0 and d.frame_id in truth]
    assert len(moving) >= 20
    aimed = np.array([d.gimbal_pitch_rad for d in moving])
    wanted = np.array([float(look_at(d.positions_m[d.chosen_index, 0], np.asarray(truth[d.frame_id][1])[PELVIS])[1])
                       for d in moving])
    assert np.median(wanted) < FIXED_PITCH_RAD - 0.1, f"the geometry asked for {wanted.min():.2f}..{wanted.max():.2f} rad"
    assert np.median(np.abs(aimed - wanted)) < 0.06, f"aimed {aimed.min():.2f}..{aimed.max():.2f}, wanted {wanted.min():.2f}..{wanted.max():.2f} rad"
    snap = gimballed_loopback.command("snapshot")
    assert snap["gimbal_commands"] >= 30  # one per decision at least
    assert snap["gimbal_pitch_rad"] == pytest.approx(aimed_all[-1], abs=0.02)  # the last aim, held after the capture
    err, n = mean_joint_error(result.decisions, truth)
    assert n >= 30 and err < ERROR_BOUND_M, f"mean per-joint error {err:.3f} m over {n} frames"
    assert envelope_violations(daemon) == 0
