"""Faults over the real loopback (emulator + bridge child process, real MAVSDK, real Zenoh):
the observation stream stops, the emulator disappears and comes back, PX4 leaves offboard on its
own, and SIGTERM mid-capture. (Malformed and oversized Zenoh samples: test_e2e_loopback, test_daemon_io.)"""

from __future__ import annotations

import asyncio

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from service.daemon.offboard import OFFBOARD_CONFIRM_S
from service.daemon.mission import State
from tests.support.daemon import LoopLag, fly, loopback, wait_until  # noqa: F401  (fixture)

pytestmark = [pytest.mark.slow, pytest.mark.network]


def _times(result, target: State) -> list[float]:
    return [t.time_s for t in result.transitions if t.target is target]


def _capturing(daemon, frames: int):
    return lambda: daemon.mission.state is State.CAPTURING and daemon.frames_captured >= frames


def test_observation_stream_stops_hover_then_failsafe(loopback, tmp_path):
    marks = {}

    async def during(daemon):
        await wait_until(_capturing(daemon, 3), 90.0, "the capture")
        await asyncio.to_thread(loopback.command, "pause_bridge")
        marks["stop"] = time.time()

    lag = LoopLag()
    result, daemon = fly(loopback, tmp_path, during=during, lag=lag, **{
        "mission.calibration": "skip", "mission.capture_frames": 1000,
        "failsafe.observation_hover_s": 0.3, "failsafe.observation_action_s": 2.0})
    hover, action = _times(result, State.HOVER), _times(result, State.FAILSAFE_ACTION)
    assert hover and action and result.outcome == "failsafe", [(t.target.value, t.reason) for t in result.transitions]
    # T1 = 0.3 s after the last frame seen (at most one 0.2 s frame period before the cut): hover within 0.5 s,
    # plus whatever the machine stalled the loop for (LoopLag).
    assert hover[0] - marks["stop"] < 0.5 + lag.max_s, (hover[0] - marks["stop"], lag.max_s)
    assert 2.0 - 0.25 <= action[0] - marks["stop"] <= 2.0 + 0.3 + lag.max_s, (action[0] - marks["stop"], lag.max_s)
    after = [s for s in daemon.streamer.sent if s.time_s > hover[0] + 0.06 + lag.max_s]
    # Hover: no horizontal motion; vertically at most the envelope's return speed, which brings a drone
    # that overshot the altitude band (an active policy climbing for elevation) back inside. The
    # subject walks on while the feed is cut: where its carried-on pose leaves the fixed camera's
    # view, the re-acquisition flies towards a framing viewpoint, at the approach speed at most.
    held = [s for s in after if s.source != "reacquire"]
    flown = [s for s in after if s.source == "reacquire"]
    assert after and all(np.all(s.setpoint.velocity_ned_m_s[:2] == 0) for s in held)
    assert all(abs(s.setpoint.velocity_ned_m_s[2]) <= daemon.s.safety.return_speed_m_s + 1e-9 for s in held)
    assert all(np.linalg.norm(s.setpoint.velocity_ned_m_s) <= daemon.s.mission.approach_speed_m_s + 1e-9 for s in flown)
    snap = loopback.command("snapshot")
    assert not snap["armed"], snap


def test_px4_leaving_offboard_is_not_fought(loopback, tmp_path):
    marks = {}

    async def during(daemon):
        await wait_until(_capturing(daemon, 3), 90.0, "the capture")
        reply = await asyncio.to_thread(loopback.command, "set_mode", "HOLD")
        assert reply.startswith("ACCEPTED"), reply
        marks["mode"] = time.time()
        await wait_until(lambda: daemon.mission.state is State.PILOT_TAKEOVER, 5.0, "the takeover")
        await asyncio.sleep(3.0)
        marks["snap"] = await asyncio.to_thread(loopback.command, "snapshot")
        daemon.request_stop("test over")

    lag = LoopLag()
    result, daemon = fly(loopback, tmp_path, during=during, lag=lag,
                         **{"mission.calibration": "skip", "mission.capture_frames": 1000})
    takeover = _times(result, State.PILOT_TAKEOVER)
    assert takeover and result.outcome == "pilot_takeover", [(t.target.value, t.reason) for t in result.transitions]
    # PX4 reports its mode in the 1 Hz heartbeat; a switch before any heartbeat showed OFFBOARD is
    # recognised OFFBOARD_CONFIRM_S after the acknowledgement (test_daemon_lockstep.py makes that case)
    assert takeover[0] - marks["mode"] < OFFBOARD_CONFIRM_S + 0.5 + lag.max_s
    assert not [s for s in daemon.streamer.sent if s.time_s > takeover[0] + 0.06 + lag.max_s]
    assert marks["snap"]["mode"] == "AUTO.LOITER" and marks["snap"]["armed"]
    assert loopback.command("snapshot")["mode"] == "AUTO.LOITER", "the daemon must leave the pilot's mode alone"


def test_emulator_disappears_and_comes_back(loopback, tmp_path):
    marks = {}

    async def during(daemon):
        await wait_until(_capturing(daemon, 3), 90.0, "the capture")
        await asyncio.to_thread(loopback.command, "pause_vehicle")
        marks["pause"] = time.time()
        await wait_until(lambda: daemon.mission.state is State.LINK_LOST, 10.0, "the link loss")
        await asyncio.sleep(1.0)
        await asyncio.to_thread(loopback.command, "resume_vehicle")
        marks["resume"] = time.time()

    result, daemon = fly(loopback, tmp_path, during=during, **{
        "mission.calibration": "skip", "mission.capture_frames": 12, "failsafe.link_timeout_s": 1.0})
    states = [t.target for t in result.transitions]
    assert State.LINK_LOST in states, [(t.target.value, t.reason) for t in result.transitions]
    after = states[states.index(State.LINK_LOST) + 1:]
    # Back in the air in OFFBOARD or HOLD: hover, then carry on; in PX4's own failsafe: stand aside.
    assert after[0] in (State.HOVER, State.PILOT_TAKEOVER)
    if after[0] is State.HOVER:
        assert State.CAPTURING in after and result.outcome == "completed"
    snap = loopback.command("snapshot")
    assert snap["mode"] in ("AUTO.LAND", "AUTO.LOITER", "AUTO.RTL") or not snap["armed"]


def test_sigterm_mid_capture_lands_and_exits_0(loopback, tmp_path):
    cfg_path = tmp_path / "daemon.toml"
    cfg_path.write_text(
        f'[vehicle]\nconnection_url = "{loopback.mavlink_url}"\nconnect_timeout_s = 20.0\n'
        f'[zenoh]\nconnect = ["{loopback.zenoh_endpoint}"]\nmode = "peer"\n'
        f'[daemon]\nflight_log_dir = "{tmp_path}"\nonline_refit = false\n'
        '[mission]\ncalibration = "skip"\ncapture_frames = 1000\n'
        '[failsafe]\nstop_action = "land"\n')
    proc = subprocess.Popen([sys.executable, "-m", "activemocap", "run", "--config", str(cfg_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 120.0
        while time.time() < deadline:
            snap = loopback.command("snapshot")
            if snap["mode"] == "OFFBOARD":
                break
            time.sleep(0.5)
        assert snap["mode"] == "OFFBOARD", "the daemon never reached offboard control"
        time.sleep(4.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert "level=INFO" in out and ("mission capturing -> " in out or "mission hover -> " in out)
    assert "signal SIGTERM" in out
    assert "logger=activemocap.progress msg=progress: " in out and " of 1000 frames captured, " in out  # every 10 s
    snap = loopback.command("snapshot")
    assert not snap["armed"] and snap["landed_state"] == 1, snap

