"""The daemon's pure parts: mission state machine, failsafe verdicts, pose history, setpoint composition,
the streamer's watchdog, settings validation and the CLI's exits on bad input."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import numpy as np
import pytest

import config
from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope
from service.daemon.failsafe import FailsafeLimits, FailsafeMonitor, Inputs, Verdict
from service.daemon.mission import TRANSITIONS, IllegalTransition, Mission, State
from service.daemon.settings import DaemonSettings
from service.daemon.setpoints import Command, SetpointStreamer, compose_setpoint, facing_yaw
from service.daemon.telemetry import PoseHistory, VehicleState


# --- mission -----------------------------------------------------------------------------------
def test_normal_path_is_allowed_and_logged(caplog):
    m = Mission(0.0)
    path = [State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF, State.TO_START, State.CALIBRATING,
            State.CAPTURING, State.FINISHING, State.DONE]
    with caplog.at_level("INFO", logger="activemocap.mission"):
        for i, target in enumerate(path):
            m.to(target, f"step {i}", float(i))
    assert m.finished and m.outcome == "completed"
    assert [t.target for t in m.history[1:]] == path
    assert sum("mission" in r.getMessage() and "->" in r.getMessage() for r in caplog.records) == len(path)


def test_illegal_transitions_are_refused():
    m = Mission()
    with pytest.raises(IllegalTransition, match="connecting -> capturing"):
        m.to(State.CAPTURING, "skip ahead", 0.0)
    m.to(State.WAITING_ARMABLE, "", 0.0)
    m.to(State.DONE, "stop", 1.0)
    for target in State:
        assert not m.can(target)
    assert TRANSITIONS[State.PILOT_TAKEOVER] >= {State.DONE}
    assert State.CAPTURING not in TRANSITIONS[State.PILOT_TAKEOVER], "never resume commanding after a takeover"


def test_hover_resumes_the_interrupted_state():
    m = Mission()
    for s in (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF, State.TO_START, State.CALIBRATING):
        m.to(s, "", 0.0)
    m.to(State.HOVER, "no observation", 1.0)
    m.resume("observations back", 2.0)
    assert m.state is State.CALIBRATING
    m.to(State.CAPTURING, "", 3.0)
    m.to(State.LINK_LOST, "telemetry stopped", 4.0)
    m.to(State.HOVER, "link back", 5.0)
    m.resume("fresh", 6.0)
    assert m.state is State.CAPTURING
    m.to(State.PILOT_TAKEOVER, "mode HOLD", 7.0)
    assert m.outcome == "pilot_takeover"


# --- failsafe ------------------------------------------------------------------------------------
LIM = FailsafeLimits(observation_hover_s=1.0, observation_action_s=5.0, plan_hover_s=1.0, plan_action_s=5.0,
                     link_timeout_s=1.5, action="land")
MON = FailsafeMonitor(LIM)


def _inputs(**kw):
    base = dict(now_s=100.0, last_telemetry_s=99.99, flight_mode="OFFBOARD", streaming_offboard=True,
                mode_change_requested=False, last_observation_s=99.9, last_plan_s=99.9)
    base.update(kw)
    return Inputs(**base)


@pytest.mark.parametrize("kw, verdict", [
    ({}, Verdict.OK),
    ({"last_observation_s": 98.9}, Verdict.HOVER),
    ({"last_observation_s": 94.9}, Verdict.ACTION),
    ({"last_observation_s": None}, Verdict.ACTION),
    ({"last_plan_s": 98.8}, Verdict.HOVER),
    ({"last_plan_s": 94.0}, Verdict.ACTION),
    ({"planner_failed": True}, Verdict.HOVER),
    ({"flight_mode": "HOLD"}, Verdict.PILOT_TAKEOVER),
    ({"flight_mode": "HOLD", "mode_change_requested": True}, Verdict.OK),
    ({"flight_mode": "HOLD", "streaming_offboard": False}, Verdict.OK),
    ({"last_telemetry_s": 98.0}, Verdict.LINK_LOST),
    ({"last_telemetry_s": None}, Verdict.LINK_LOST),
    ({"last_telemetry_s": 98.0, "flight_mode": "HOLD"}, Verdict.LINK_LOST),
    ({"last_observation_s": 90.0, "watch_observations": False, "watch_planner": False}, Verdict.OK),
])
def test_failsafe_verdicts(kw, verdict):
    a = MON.assess(_inputs(**kw))
    assert a.verdict is verdict
    assert (a.reason == "") == (verdict is Verdict.OK)


def test_failsafe_limits_are_validated():
    with pytest.raises(ValueError, match="observation_hover_s"):
        FailsafeLimits(observation_hover_s=6.0, observation_action_s=5.0)
    with pytest.raises(ValueError, match="action"):
        FailsafeLimits(action="fight")


# --- pose history --------------------------------------------------------------------------------
def test_pose_history_interpolates_position_and_yaw_the_short_way():
    h = PoseHistory(span_s=5.0)
    h.add(0.0, [0.0, 0.0, -2.0], math.pi - 0.1, [2.0, 4.0, 0.0])
    h.add(1.0, [2.0, 4.0, -2.0], -math.pi + 0.1, [2.0, 4.0, 0.0])
    p, yaw, gap = h.at(0.25)
    np.testing.assert_allclose(p, [0.5, 1.0, -2.0])
    assert gap == pytest.approx(0.25) and abs(abs(yaw) - (math.pi - 0.05)) < 1e-9 and yaw > 0  # 0.25 s from a sample
    assert h.at(0.0)[2] == 0.0 and h.at(0.9)[2] == pytest.approx(0.1)
    p, yaw, gap = h.at(1.05)  # a frame stamped just after the newest sample: extrapolated along the reported velocity
    np.testing.assert_allclose(p, [2.1, 4.2, -2.0])
    assert gap == pytest.approx(0.05) and yaw == pytest.approx(-math.pi + 0.11)  # +0.2 rad/s, the short way
    p, yaw, gap = h.at(1.5)  # extrapolation stops after MAX_EXTRAPOLATION_S, then the pose is held
    np.testing.assert_allclose(p, [2.0, 4.0, -2.0] + PoseHistory.MAX_EXTRAPOLATION_S * np.array([2.0, 4.0, 0.0]))
    assert gap == pytest.approx(0.5)
    h.add(0.5, [9.0, 9.0, 9.0], 0.0)  # out of order: ignored
    h.add(2.0, [np.nan, 0.0, 0.0], 0.0)  # non-finite: ignored
    h.add(2.0, [0.0, 0.0, 0.0], 0.0, [np.inf, 0.0, 0.0])
    assert len(h) == 2


def test_pose_history_extrapolates_sanely_after_a_burst_of_queued_samples():
    """Telemetry stamped on arrival: after a stall of the event loop, queued samples 20 ms apart in
    flight arrive 0.1 ms apart. A frame 30 ms after the burst must stay within centimetres of the
    drone's path (the finite difference over the burst read as 800 m/s and put it 24 m away)."""
    h = PoseHistory()
    speed_m_s, yaw_rate = 4.0, 0.5
    for k in range(10):  # 50 Hz, evenly stamped: 0 .. 0.18 s
        h.add(0.02 * k, [speed_m_s * 0.02 * k, 0.0, -5.0], yaw_rate * 0.02 * k, [speed_m_s, 0.0, 0.0])
    stall_end_s = 0.5
    for k in range(10, 26):  # the samples of 0.2 .. 0.5 s, delivered in one burst at the stall's end
        h.add(stall_end_s + 1e-4 * (k - 25), [speed_m_s * 0.02 * k, 0.0, -5.0], yaw_rate * 0.02 * k, [speed_m_s, 0.0, 0.0])
    p, yaw, gap = h.at(stall_end_s + 0.03)
    assert gap == pytest.approx(0.03)
    np.testing.assert_allclose(p, [speed_m_s * 0.53, 0.0, -5.0], atol=1e-9)
    assert abs(yaw - yaw_rate * 0.5) < 0.05  # the yaw rate over >= 50 ms of stamps: bounded, never the burst's
    assert abs(h.yaw_rate_rad_s()) < 1.0


def test_pose_history_forgets_old_samples_and_needs_data():
    with pytest.raises(LookupError):
        PoseHistory().at(0.0)
    h = PoseHistory(span_s=1.0)
    for k in range(50):
        h.add(0.1 * k, [k, 0.0, 0.0], 0.0)
    assert len(h) <= 13
    _, _, gap = h.at(0.0)
    assert gap > 3.0


# --- setpoint composition and the streamer -------------------------------------------------------
ENV = SafetyEnvelope(EnvelopeLimits())


def _state(t=0.0, position=(0.0, 0.0, -2.0), yaw=0.3, mode="OFFBOARD"):
    return VehicleState(time_s=t, position_m=np.array(position, float), velocity_m_s=np.zeros(3), yaw_rad=yaw,
                        home_m=np.zeros(3), flight_mode=mode, armed=True, in_air=True, armable=True)


def test_fresh_command_passes_and_faces_the_subject():
    subject = np.array([7.0, 7.0, -1.0])
    sp, source = compose_setpoint(Command(np.array([1.0, 0.0, 0.0]), None, 10.0), _state(), subject, 10.1, 1.0, ENV)
    np.testing.assert_allclose(sp.velocity_ned_m_s, [1.0, 0.0, 0.0])
    assert sp.yaw_rad == pytest.approx(math.pi / 4) and source == "planner"


def test_stale_or_missing_command_hovers_and_keeps_yaw_without_subject():
    sp, source = compose_setpoint(Command(np.array([3.0, 0.0, 0.0]), 1.0, 10.0), _state(yaw=0.3), None, 11.5, 1.0, ENV)
    assert np.all(sp.velocity_ned_m_s == 0) and sp.yaw_rad == pytest.approx(0.3) and source == "hover:stale"
    sp, source = compose_setpoint(None, _state(yaw=0.3), None, 0.0, 1.0, ENV)
    assert np.all(sp.velocity_ned_m_s == 0) and source == "hover:none"


def test_facing_yaw_is_undefined_right_above_the_subject():
    assert facing_yaw([0.0, 0.0, -3.0], [0.1, 0.0, -1.0]) is None
    assert facing_yaw([0.0, 0.0, -3.0], None) is None


class _Clock:
    def __init__(self):
        self.t = 0.0

    def now_s(self):
        return self.t

    async def sleep_until(self, t_s):
        self.t = max(self.t, t_s)
        await asyncio.sleep(0)


class _Vehicle:
    def __init__(self, clock):
        self.clock = clock
        self.sent = []

    def state(self):
        return _state(self.clock.t)

    async def send_setpoint(self, sp):
        self.sent.append((self.clock.t, sp))

    def stop_setpoints(self):
        self.stopped = getattr(self, "stopped", 0) + 1


async def _run_until(coro, done) -> None:
    """Run ``coro`` as a task until ``done()``, then cancel it and wait for it to end."""
    task = asyncio.create_task(coro)
    while not done():
        await asyncio.sleep(0)
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        pass


def test_streamer_streams_at_its_rate_and_hovers_when_the_planner_stalls():
    async def main():
        clock = _Clock()
        vehicle = _Vehicle(clock)
        streamer = SetpointStreamer(vehicle, clock, ENV, rate_hz=20.0, hover_after_s=0.5, subject=lambda: np.array([7.0, 0.0, -1.0]))
        streamer.enabled = True
        streamer.command(Command(np.array([0.0, 2.0, 0.0]), None, 0.0))
        await _run_until(streamer.run(), lambda: clock.t >= 2.0)
        return vehicle.sent, streamer

    sent, streamer = asyncio.run(main())
    times = np.array([t for t, _ in sent])
    assert np.allclose(np.diff(times), 0.05)
    moving = [sp for t, sp in sent if t <= 0.5]
    hovering = [sp for t, sp in sent if t > 0.5]
    assert all(sp.velocity_ned_m_s[1] == pytest.approx(2.0) for sp in moving)
    assert hovering and all(np.all(sp.velocity_ned_m_s == 0) for sp in hovering)
    assert np.allclose(streamer.gaps_s(), 0.05)


def test_streamer_sends_nothing_while_disabled():
    async def main():
        clock = _Clock()
        vehicle = _Vehicle(clock)
        streamer = SetpointStreamer(vehicle, clock, ENV, 20.0, 0.5, subject=lambda: None)
        await streamer.tick()
        streamer.enabled = True
        await streamer.tick()
        streamer.enabled = False
        await streamer.tick()
        streamer.enabled = True
        await streamer.tick()
        return vehicle.sent, streamer

    sent, streamer = asyncio.run(main())
    assert len(sent) == 2 and [s.segment for s in streamer.sent] == [1, 2]
    assert streamer.gaps_s().size == 0


# --- settings ------------------------------------------------------------------------------------
def test_default_settings_are_consistent():
    s = DaemonSettings.from_config(config.load())
    assert s.vehicle.connection_url.startswith("udpin://")
    assert s.safety.ceiling_m == 4.0 and s.failsafe.action == "land"
    assert 1.0 / s.loop.setpoint_rate_hz < s.loop.offboard_loss_fraction * 1.0


@pytest.mark.parametrize("text, key", [
    ("[safety]\nmax_horizontal_speed_m_s = 99.0\n", "safety.max_horizontal_speed_m_s"),
    ("[daemon]\nsetpoint_hz = 20.0\n", "daemon.setpoint_hz"),
    ("[failsafe]\naction = 'flip'\n", "failsafe.action"),
    ("[mission]\ntakeoff_altitude_m = 8.0\n", "mission.takeoff_altitude_m"),
    ("[mission]\ntop_speed_m_s = 6.0\n", "mission.top_speed_m_s"),
    ("[mission]\ncalibration = 'load'\n", "mission.calibration_file"),
])
def test_bad_configs_name_the_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        DaemonSettings.from_config(config.load(path))


def test_run_with_a_bad_config_exits_2_naming_the_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[safety]\ngeofence_radius_m = -1.0\n")
    out = subprocess.run([sys.executable, "-m", "activemocap", "run", "--config", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "safety.geofence_radius_m" in out.stderr


@pytest.mark.network
def test_run_with_an_unreachable_vehicle_exits_1(tmp_path, udp_port, tcp_port):
    path = tmp_path / "daemon.toml"
    path.write_text(f'[vehicle]\nconnection_url = "udpin://127.0.0.1:{udp_port}"\nconnect_timeout_s = 1.0\n'
                    f'[zenoh]\nconnect = ["tcp/127.0.0.1:{tcp_port}"]\n[daemon]\nflight_log_dir = "{tmp_path}"\n')
    out = subprocess.run([sys.executable, "-m", "activemocap", "run", "--config", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    assert f"no autopilot heard on udpin://127.0.0.1:{udp_port}" in out.stdout
    assert "level=ERROR" in out.stdout


# --- online refit adoption -------------------------------------------------------------------------
def test_refit_is_adopted_only_when_it_predicts_the_held_out_steps_better(caplog):
    from flightmodel.online import RefitStats, StepBuffer
    from flightmodel.params import FlightModelParams
    from service.daemon.app import Daemon
    from service.daemon.io import MemoryInputs, MemoryOutputs

    better = FlightModelParams(alpha_xy=0.4)
    worse = FlightModelParams(alpha_xy=0.9)

    class Planner:
        calls = 0

        async def refit(self, params, steps, window, holdout):
            Planner.calls += 1
            if Planner.calls == 1:
                return better, RefitStats(True, True, 0.01, 5, 40, 10, 0.20, 0.10)
            return worse, RefitStats(True, False, 0.01, 5, 40, 10, 0.10, 0.30)

    settings = DaemonSettings.from_config(config.load(overrides={"daemon.refit_window_steps": 20, "daemon.refit_holdout_steps": 6,
                                                                 "daemon.refit_interval_s": 1.0}))
    clock = _Clock()

    async def main():
        d = Daemon(settings, _Vehicle(clock), clock, MemoryInputs(), MemoryOutputs(), planner=Planner(),
                   flight_params=FlightModelParams())
        d.capture_ready = True
        d.flight_log.steps = StepBuffer(capacity=30)
        for k in range(25):
            d.flight_log.steps.append(0.2 * k, [0.1 * k, 0, -2], [0.5, 0, 0], 0.0, [1.0, 0, 0], 0.0)
        await _run_until(d._refit(), lambda: Planner.calls >= 3)
        return d

    with caplog.at_level("INFO", logger="activemocap.daemon"):
        d = asyncio.run(main())
    assert d.flight_params == better and d.health_counters()["flightmodel.refits_adopted"] == 1
    assert sum("refit adopted" in r.getMessage() for r in caplog.records) == 1
