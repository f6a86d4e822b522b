"""The daemon's own loop in lockstep (simulated time, in-process emulated PX4, real fusion and planning).

The same :class:`service.daemon.app.Daemon` code as in real time, driven by a discrete-event
clock, so the failsafe timings can be checked exactly and deterministically.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

import config
from service.daemon.clock import sleep
from activemocap.lockstep import make_episode, run_episode
from service.daemon.mission import State
from service.daemon.runner import envelope_violations, mean_joint_error
from service.daemon.settings import DaemonSettings

pytestmark = pytest.mark.slow


def _episode(tmp_path, frames: int, calibration: str = "skip", **overrides):
    base = {"mission.capture_frames": frames, "mission.calibration": calibration, "mission.calibration_duration_s": 5.0,
            "daemon.online_refit": False, "daemon.flight_log_dir": str(tmp_path)}
    base.update(overrides)
    cfg = config.load(overrides=base)
    settings = DaemonSettings.from_config(cfg)
    return make_episode(cfg, settings, still_s=20.0, flight_log_path=tmp_path / "flight.csv"), settings


def _when_capturing(frames: int):
    async def wait(ep):
        while not (ep.daemon.mission.state is State.CAPTURING and ep.daemon.frames_captured >= frames):
            await sleep(ep.clock, 0.05)
    return wait


def _times(result, target: State) -> list[float]:
    return [t.time_s for t in result.transitions if t.target is target]


def test_capture_completes_inside_the_envelope_and_logs_the_flight(tmp_path):
    from flightmodel.logs import read_log
    from core.messages import FusedPoseMsg, PlanMsg

    ep, settings = _episode(tmp_path, frames=12, calibration="orbit")
    result = asyncio.run(run_episode(ep, max_time_s=200.0))
    assert result.outcome == "completed", result.transitions
    assert result.frames_captured == 12
    states = [t.target for t in result.transitions]
    for s in (State.ARMING, State.TAKING_OFF, State.TO_START, State.CALIBRATING, State.CAPTURING, State.FINISHING, State.DONE):
        assert s in states
    err, n = mean_joint_error(result.decisions, ep.truth)
    # The same bound as the real-time end-to-end test (see ERROR_BOUND_M there): a working loop, not a
    # good one; a wrong camera pose or time base gives metres.
    assert n == 12 and err < 0.6
    assert envelope_violations(ep.daemon) == 0
    gaps = ep.daemon.streamer.gaps_s()
    assert gaps.size > 100 and gaps.max() < 0.05 + 1e-6
    snap = ep.sim.vehicle.snapshot()
    assert not snap.armed and int(snap.landed_state) == 1
    steps = read_log(tmp_path / "flight.csv", min_steps=5)
    assert len(steps) >= 10
    fused = [FusedPoseMsg.decode(m.encode()) for m in ep.daemon.outputs.messages["fused_pose"]]
    plans = [PlanMsg.decode(m.encode()) for m in ep.daemon.outputs.messages["plan"]]
    from flightmodel.candidates import CANDIDATE_NAMES, RADIAL_NAMES

    count = len(CANDIDATE_NAMES) + len(RADIAL_NAMES)  # the defaults offer the two distance candidates
    assert len(fused) == len(plans) == 12 and all(p.uncertainty.shape == (count,) for p in plans)


def test_observation_stream_stops_hover_then_failsafe(tmp_path):
    ep, settings = _episode(tmp_path, frames=1000, **{"failsafe.observation_hover_s": 0.5, "failsafe.observation_action_s": 2.0})
    marks = {}

    async def during(ep):
        await _when_capturing(4)(ep)
        ep.feed["on"] = False
        marks["stop"] = ep.clock.now_s()

    result = asyncio.run(run_episode(ep, max_time_s=120.0, during=during))
    stop = marks["stop"]
    hover = _times(result, State.HOVER)
    action = _times(result, State.FAILSAFE_ACTION)
    assert hover and action and result.outcome == "failsafe"
    # The last frame seen is at most one frame period (0.2 s) before the stream is cut.
    assert hover[0] - stop <= 0.5 + 0.05
    assert 2.0 - 0.2 <= action[0] - stop <= 2.0 + 0.1
    after = [s for s in ep.daemon.streamer.sent if s.time_s > hover[0]]
    assert after and all(np.all(s.setpoint.velocity_ned_m_s == 0) for s in after)
    snap = ep.sim.vehicle.snapshot()
    assert not snap.armed


def test_pilot_takeover_stops_commanding(tmp_path):
    from sim_bridge.emulator.vehicle import HOLD

    ep, settings = _episode(tmp_path, frames=1000)
    marks = {}

    async def during(ep):
        await _when_capturing(3)(ep)
        assert ep.sim.vehicle.set_mode(HOLD).accepted
        marks["takeover"] = ep.clock.now_s()
        while ep.daemon.mission.state is not State.PILOT_TAKEOVER:
            await sleep(ep.clock, 0.05)
        await sleep(ep.clock, 3.0)
        ep.daemon.request_stop("test over")

    result = asyncio.run(run_episode(ep, max_time_s=120.0, during=during))
    takeover = _times(result, State.PILOT_TAKEOVER)
    assert takeover and result.outcome == "pilot_takeover"
    assert takeover[0] - marks["takeover"] < 0.2
    assert not [s for s in ep.daemon.streamer.sent if s.time_s > takeover[0]]
    assert ep.sim.vehicle.mode.name == "AUTO.LOITER", "the daemon must not change the pilot's mode"


def test_pilot_takeover_before_a_heartbeat_showed_offboard(tmp_path):
    """PX4 is in Hold when the take-off ends; the pilot switches back to Hold the moment OFFBOARD is
    acknowledged, before a 1 Hz heartbeat could show OFFBOARD: the reported mode never changes, yet
    it is a takeover."""
    from service.daemon.offboard import OFFBOARD_CONFIRM_S
    from sim_bridge.emulator.vehicle import HOLD

    ep, settings = _episode(tmp_path, frames=1000)
    ep.link.mode_period_s = 1.0
    marks = {}
    acknowledged = ep.link.start_offboard

    async def start_offboard_then_pilot(setpoint):
        await acknowledged(setpoint)
        assert ep.sim.vehicle.set_mode(HOLD).accepted  # the pilot, before the next heartbeat
        marks["takeover"] = ep.clock.now_s()

    ep.link.start_offboard = start_offboard_then_pilot

    async def during(ep):
        while ep.daemon.mission.state is not State.TAKING_OFF or ep.link.state().altitude_m < 0.9 * settings.mission.takeoff_altitude_m:
            await sleep(ep.clock, 0.01)
        assert ep.sim.vehicle.set_mode(HOLD).accepted  # the take-off ends in Hold, as PX4's does
        while "takeover" not in marks:
            await sleep(ep.clock, 0.01)
        marks["shown"] = ep.link.state().flight_mode
        while ep.daemon.mission.state is not State.PILOT_TAKEOVER and ep.clock.now_s() < marks["takeover"] + 10.0:
            await sleep(ep.clock, 0.05)
        ep.daemon.request_stop("test over")

    result = asyncio.run(run_episode(ep, max_time_s=200.0, during=during))
    assert marks["shown"] == "HOLD"  # the case: the telemetry never showed OFFBOARD
    takeover = _times(result, State.PILOT_TAKEOVER)
    assert takeover and result.outcome == "pilot_takeover", [(t.target.value, t.reason) for t in result.transitions]
    assert takeover[0] - marks["takeover"] < OFFBOARD_CONFIRM_S + 0.2
    assert not [s for s in ep.daemon.streamer.sent if s.time_s > takeover[0]]
    assert ep.sim.vehicle.mode.name == "AUTO.LOITER"


def test_planner_exception_hovers_and_keeps_running(tmp_path):
    from service.planning.policy import ActivePolicy

    class Flaky(ActivePolicy):
        calls = 0

        def choose(self, context):
            Flaky.calls += 1
            if Flaky.calls in (3, 4):
                raise RuntimeError("injected planner failure")
            return super().choose(context)

    cfg = config.load(overrides={"mission.capture_frames": 8, "mission.calibration": "skip", "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path)})
    settings = DaemonSettings.from_config(cfg)
    ep = make_episode(cfg, settings, policy=Flaky(), flight_log_path=tmp_path / "f.csv")
    result = asyncio.run(run_episode(ep, max_time_s=120.0))
    assert result.outcome == "completed" and result.frames_captured >= 8
    assert result.counters["planner.failed"] == 2
    assert State.HOVER in [t.target for t in result.transitions]


def test_link_loss_and_return_resumes_from_a_safe_state(tmp_path):
    ep, settings = _episode(tmp_path, frames=8)
    marks = {}

    async def during(ep):
        await _when_capturing(3)(ep)
        ep.link.link_up = False
        marks["lost"] = ep.clock.now_s()
        await sleep(ep.clock, 0.6)  # shorter than PX4's COM_OF_LOSS_T: the vehicle stays in offboard
        ep.link.link_up = True

    result = asyncio.run(run_episode(ep, max_time_s=150.0, during=during))
    states = [t.target for t in result.transitions]
    i = states.index(State.LINK_LOST)
    assert states[i + 1] is State.HOVER and State.CAPTURING in states[i + 1:]
    assert result.frames_captured >= 8 and result.outcome == "completed"
    # The capture resumes while offboard is being restarted; from its first planner setpoint on, the
    # restart's pre-stream of hover commands must not overwrite the planner (it did for 1.3 s, and a
    # subject walking towards a hovering drone left the image).
    resumed_s = next(t.time_s for t in result.transitions[i + 1:] if t.target is State.CAPTURING)
    sent = [s for s in ep.daemon.streamer.sent if s.time_s >= resumed_s]
    first = next(k for k, s in enumerate(sent) if s.source == "planner")
    assert first < settings.loop.setpoint_rate_hz  # the planner steers within 1 s of resuming
    assert not [s for s in sent[first:] if s.source == "hover"]


def test_stop_request_mid_capture_lands_and_finishes(tmp_path):
    ep, settings = _episode(tmp_path, frames=1000)

    async def during(ep):
        await _when_capturing(3)(ep)
        ep.daemon.request_stop("SIGTERM")

    result = asyncio.run(run_episode(ep, max_time_s=120.0, during=during))
    assert result.transitions[-1].target is State.DONE and "SIGTERM" in result.transitions[-1].reason
    assert result.outcome == "stopped"
    snap = ep.sim.vehicle.snapshot()
    assert not snap.armed and int(snap.landed_state) == 1


@pytest.mark.parametrize("reacquire", [False, True])
def test_a_subject_lost_under_the_fixed_camera_after_a_hold_is_found_again(tmp_path, reacquire):
    # The case behind docs/planning.md "Framing that survives a stop": with the default decision
    # energy the active drone climbs; a 3 s link loss leaves it in PX4's Hold while the subject
    # walks on, and after the link comes back the subject is under the fixed camera's image. Hovering
    # (turning to face it) never sees it again and T2 lands; the re-acquisition flies back to a
    # viewpoint that frames it and the capture completes.
    from sim_bridge.emulator.vehicle import VehicleConfig

    overrides = {"mission.capture_frames": 30, "mission.calibration": "skip", "daemon.online_refit": False,
                 "daemon.flight_log_dir": str(tmp_path), "failsafe.link_timeout_s": 1.0, "failsafe.reacquire": reacquire}
    cfg = config.load(overrides=overrides)
    settings = DaemonSettings.from_config(cfg)
    ep = make_episode(cfg, settings, still_s=8.0, seed=1, flight_log_path=tmp_path / "f.csv",
                      vehicle_config=VehicleConfig(rc_link=True))
    ep.sim.vehicle.set_param("COM_OBL_RC_ACT", 5)  # offboard lost: Hold

    async def during(ep):
        await _when_capturing(5)(ep)
        ep.link.link_up = False
        await sleep(ep.clock, 3.0)
        ep.link.link_up = True

    result = asyncio.run(run_episode(ep, max_time_s=200.0, during=during))
    hovers = [t for t in result.transitions if t.target is State.HOVER and "no observation" in t.reason]
    assert hovers, "the subject must be lost after the hold for this test to mean anything"
    if not reacquire:
        assert result.outcome == "failsafe"
        return
    assert result.outcome == "completed" and result.frames_captured == 30
    assert result.counters["failsafe.reacquire"] >= 1
    lost_s = hovers[0].time_s
    sent = [s for s in ep.daemon.streamer.sent if s.source == "reacquire"]
    assert sent and sent[0].time_s >= lost_s and envelope_violations(ep.daemon) == 0


def test_a_stop_request_lands_without_chasing_the_subject_and_counts_the_frames_before_it(tmp_path):
    """A stop means land (or hold), never fly towards the subject: the landing drone loses the subject from its
    fixed camera, and that must start no hover and no re-acquisition; the frames captured are those before the
    stop. Before: "subject lost: flying to ... to see it again" during the landing, and frames counted after."""
    ep, settings = _episode(tmp_path, frames=1000)
    marks = {}

    async def during(ep):
        await _when_capturing(10)(ep)
        marks["frames"], marks["time_s"] = ep.daemon.frames_captured, ep.clock.now_s()
        ep.daemon.request_stop("signal SIGINT")
        await sleep(ep.clock, 1.0)  # frames still come for a while: not counted
        ep.feed["on"] = False  # then the descending drone's fixed camera loses the subject

    result = asyncio.run(run_episode(ep, max_time_s=200.0, during=during))
    assert result.outcome == "stopped" and result.stop_reason == "signal SIGINT"
    after = [(t.target.value, t.reason) for t in result.transitions if t.time_s > marks["time_s"]]
    assert [state for state, _ in after] == ["done"], after
    assert not [s for s in ep.daemon.streamer.sent if s.time_s > marks["time_s"]]  # PX4 lands it, nobody steers
    assert result.counters.get("failsafe.reacquire", 0) == 0 and result.counters.get("failsafe.hover", 0) == 0
    assert result.frames_captured == marks["frames"] == len(result.decisions)
    snap = ep.sim.vehicle.snapshot()
    assert not snap.armed and int(snap.landed_state) == 1


def test_the_planner_starts_while_the_vehicle_takes_off_and_offboard_waits_for_it(tmp_path):
    """A worker's start takes seconds (a process, its imports, the warm-up): the vehicle arms and takes off meanwhile,
    and offboard starts only once the planner is ready."""
    ep, _ = _episode(tmp_path, frames=5)
    marks = {}

    async def slow_start():
        marks["start"] = (ep.clock.now_s(), ep.daemon.mission.state)
        await sleep(ep.clock, 12.0)
        marks["ready"] = ep.clock.now_s()

    ep.daemon.planner.start = slow_start
    result = asyncio.run(run_episode(ep, max_time_s=200.0))
    assert result.outcome == "completed" and result.frames_captured >= 5
    started_s, state = marks["start"]
    assert state in (State.CONNECTING, State.WAITING_ARMABLE)
    assert started_s < _times(result, State.TAKING_OFF)[0] < marks["ready"]  # the take-off did not wait
    assert _times(result, State.TO_START)[0] >= marks["ready"]  # offboard did


def test_a_planner_that_cannot_start_lands_the_vehicle_and_aborts(tmp_path):
    ep, _ = _episode(tmp_path, frames=5)

    async def broken_start():
        await sleep(ep.clock, 1.0)
        raise RuntimeError("the worker process exited (exit code 1)")

    ep.daemon.planner.start = broken_start
    result = asyncio.run(run_episode(ep, max_time_s=200.0))
    states = [t.target for t in result.transitions]
    assert result.outcome == "aborted" and State.TO_START not in states, states
    assert "planner worker did not start: the worker process exited" in result.transitions[-1].reason
    assert not ep.daemon.streamer.sent, "no offboard setpoint without a planner"
    assert ep.sim.vehicle.mode.name == "AUTO.LAND", ep.sim.vehicle.mode.name
