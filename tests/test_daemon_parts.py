"""The units of :class:`~service.daemon.app.Daemon`, each alone: the flight log, the online refit, the
observation intake, the planner hand-off, the offboard hand-shake, the supervisor's decision, the
bone calibration and the guidance (docs/daemon.md "The units of Daemon")."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

import config
from core.messages import ObservationMsg
from core.skeleton import AVERAGE_BONE_LENGTHS_M
from flightmodel.online import RefitStats
from flightmodel.params import FlightModelParams
from service.daemon.flightlog import FlightLog
from service.daemon.handoff import PlannerHandoff
from service.daemon.intake import ObservationIntake
from service.daemon.mission import Mission, State
from service.daemon.refit import OnlineRefit
from service.daemon.settings import DaemonSettings
from service.daemon.telemetry import PoseHistory, VehicleState


def _settings(**overrides) -> DaemonSettings:
    return DaemonSettings.from_config(config.load(overrides=overrides or None))


class _Warnings:
    def __init__(self):
        self.kinds = Counter()

    def __call__(self, kind, message, *args):
        self.kinds[kind] += 1


def _state(t=0.0, position=(0.0, 0.0, -2.0), velocity=(0.0, 0.0, 0.0)):
    return VehicleState(t, np.array(position, float), np.array(velocity, float), 0.0, np.zeros(3), "OFFBOARD", True, True)


def _sent(command_id, velocity, yaw=0.0):
    return SimpleNamespace(command_id=command_id, setpoint=SimpleNamespace(velocity_ned_m_s=np.array(velocity, float), yaw_rad=yaw))


# --- the flight log --------------------------------------------------------------------------------
def test_flight_log_holds_each_command_from_its_first_setpoint(tmp_path):
    log = FlightLog(_settings().loop, tmp_path / "flight.csv")
    assert log.open() == tmp_path / "flight.csv" and log.steps is not None
    log.write_row(_state(0.0), None, "to_start", offboard_confirmed=False)
    log.write_row(_state(0.1), _sent(1, [1.0, 0, 0]), "to_start", offboard_confirmed=False)
    log.write_row(_state(0.2), _sent(1, [9.0, 0, 0]), "capturing", offboard_confirmed=True)  # same command: held
    log.write_row(_state(0.3), _sent(2, [0.0, 2.0, 0]), "capturing", offboard_confirmed=True)
    log.close()
    rows = list(csv.DictReader(line for line in (tmp_path / "flight.csv").read_text().splitlines() if not line.startswith("#")))
    assert [r["phase"] for r in rows] == ["to_start", "offboard_start", "capturing", "capturing"]
    assert rows[0]["cmd_vn"] in ("", "nan", "NaN")
    assert [float(r["cmd_vn"]) for r in rows[1:]] == [1.0, 1.0, 0.0] and float(rows[3]["cmd_ve"]) == 2.0


def test_flight_log_picks_a_stamped_name_and_survives_an_unwritable_folder(tmp_path):
    log = FlightLog(_settings(**{"daemon.flight_log_dir": str(tmp_path)}).loop)
    path = log.open()
    assert path.parent == tmp_path and path.name.startswith("flight_") and path.suffix == ".csv" and log.writer is not None
    log.close()
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    log = FlightLog(_settings().loop, blocked / "flight.csv")
    log.open()  # logged, not raised: a flight never fails for its log
    assert log.writer is None
    log.write_row(_state(), None, "capturing", True)  # a no-op without a writer


def test_flight_log_records_control_steps_for_the_refit(tmp_path):
    log = FlightLog(_settings().loop, tmp_path / "flight.csv")
    log.record_step(_state(0.0), SimpleNamespace(velocity_ned_m_s=np.zeros(3), yaw_rad=0.0))  # before open: ignored
    log.open()
    for k in range(5):
        log.record_step(_state(0.2 * k, (0.1 * k, 0, -2)), SimpleNamespace(velocity_ned_m_s=np.array([0.5, 0, 0]), yaw_rad=0.0))
    log.record_step(_state(1.0), None)  # no setpoint: nothing to learn from
    log.close()
    assert len(log.steps) == 5


# --- the online refit ------------------------------------------------------------------------------
class _Steps:
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def steps(self):
        return ["steps"]


def test_refit_adopts_only_parameters_that_predict_the_held_out_steps_better():
    better, worse = FlightModelParams(alpha_xy=0.4), FlightModelParams(alpha_xy=0.9)
    answers = [(better, RefitStats(True, True, 0.01, 5, 40, 10, 0.20, 0.10)),
               (worse, RefitStats(True, False, 0.01, 5, 40, 10, 0.10, 0.30))]

    class Planner:
        async def refit(self, params, steps, window, holdout):
            assert steps == ["steps"] and (window, holdout) == (20, 6)
            return answers.pop(0)

    refit = OnlineRefit(_settings(**{"daemon.refit_window_steps": 20, "daemon.refit_holdout_steps": 6}).loop, Planner(), _Warnings())
    assert not refit.due(None) and not refit.due(_Steps(19)) and refit.due(_Steps(20))
    current = FlightModelParams()
    assert asyncio.run(refit.attempt(current, _Steps(20))) == better
    assert asyncio.run(refit.attempt(better, _Steps(20))) is better
    assert (refit.attempts, refit.adopted) == (2, 1)


def test_a_failed_refit_is_warned_and_keeps_the_parameters():
    class Planner:
        async def refit(self, *args):
            raise RuntimeError("ipopt")

    warn = _Warnings()
    refit = OnlineRefit(_settings().loop, Planner(), warn)
    current = FlightModelParams()
    assert asyncio.run(refit.attempt(current, _Steps(100))) is current
    assert warn.kinds["flightmodel.refit_failed"] == 1 and refit.attempts == 0


# --- the observation intake ------------------------------------------------------------------------
class _Clock:
    def __init__(self, t=10.0):
        self.t = t

    def now_s(self):
        return self.t


class _Vehicle:
    def __init__(self, until_s=10.0):
        self.history = PoseHistory(span_s=30.0)
        for k in range(int(until_s * 10) + 1):
            self.history.add(0.1 * k, [0.1 * k, 0.0, -2.0], 0.0)

    def state(self):
        return _state(10.0, (1.0, 0, -2))


def _msg(frame_id, t, confident=15):
    conf = np.zeros(15)
    conf[:confident] = 0.9
    return ObservationMsg(frame_id=frame_id, timestamp_s=t, keypoints_px=np.full((15, 2), 100.0), confidence=conf,
                          lift_m=np.zeros((15, 3)), lift_confidence=conf)


def test_intake_poses_each_frame_from_telemetry_at_its_timestamp():
    s = _settings()
    counters, warn = Counter(), _Warnings()
    intake = ObservationIntake(s, _Vehicle(), _Clock(10.0), counters, warn)
    obs = intake.pose(_msg(7, 5.0))
    assert obs is not None and obs.frame_id == 7
    np.testing.assert_allclose(obs.camera.position_m[:2], [5.0, 0.0], atol=0.5)  # the drone at t = 5 s (north 5 m), plus the camera offset
    assert intake.last_seen_s == 10.0 and intake.frame_received_s == {7: 10.0}
    assert intake.pose(_msg(8, 5.0, confident=s.mission.min_confident_joints - 1)) is None
    assert counters["observation.subject_not_seen"] == 1
    assert intake.pose(_msg(9, 25.0)) is None  # far beyond the telemetry: no pose
    assert warn.kinds["observation.no_pose"] == 1 and 9 not in intake.frame_received_s


def test_intake_hands_on_only_the_newest_observation_to_a_busy_planner():
    intake = ObservationIntake(_settings(), _Vehicle(), _Clock(10.0), Counter(), _Warnings())
    handled = []

    class Inputs:
        def __init__(self):
            self.queue = [_msg(k, 1.0 + 0.1 * k) for k in range(5)]

        async def next_observation(self, timeout_s):
            await asyncio.sleep(0)
            return self.queue.pop(0) if self.queue else None

    async def handle(obs):
        handled.append(obs.frame_id)
        await asyncio.sleep(0.05)  # a planner slower than the frames

    async def main():
        task = asyncio.create_task(intake.run(Inputs(), handle))
        await asyncio.sleep(0.2)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    assert intake.skipped() is None
    asyncio.run(main())
    assert handled[0] == 0 and handled[-1] == 4 and len(handled) < 5
    assert intake.skipped() == 5 - len(handled)


# --- the planner hand-off --------------------------------------------------------------------------
class _Streamer:
    def __init__(self):
        self.commands, self.hovered, self.ticks, self.command_id = [], 0, 0, 0

    def command(self, c):
        self.commands.append(c)
        self.command_id += 1

    async def tick(self):
        self.ticks += 1

    def hover_now(self):
        self.hovered += 1

    def next_setpoint(self):
        return SimpleNamespace(velocity_ned_m_s=np.zeros(3), yaw_rad=0.0), "fresh"


def _decision(frame_id, planned=True):
    pelvis = np.array([3.0, 0.0, -1.0])
    return SimpleNamespace(frame_id=frame_id, timestamp_s=1.0 + frame_id, planned=planned, pelvis_m=pelvis,
                           pose_m=np.tile(pelvis, (15, 1)), predicted_pelvis_m=pelvis + np.array([[0.2, 0.0, 0.0]]),
                           velocity_m_s=np.array([1.0, 0, 0]), gimbal_pitch_rad=-0.3, timings_ms={"total": 4.0})


def _handoff(state: State, planner, tmp_path, gimbal=False, capture_frames=0):
    mission = Mission(0.0)
    for s in (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF, State.TO_START, State.CALIBRATING, State.CAPTURING):
        mission.to(s, "", 0.0)
        if s is state:
            break
    vehicle = _Vehicle()
    aimed = []

    async def set_gimbal_pitch(p):
        aimed.append(p)

    vehicle.set_gimbal_pitch = set_gimbal_pitch
    flight_log = FlightLog(_settings().loop, tmp_path / "flight.csv")
    flight_log.open()
    intake = ObservationIntake(_settings(), vehicle, _Clock(), Counter(), _Warnings())
    published = []
    h = PlannerHandoff(mission, planner, vehicle, _Clock(), _Streamer(), params=FlightModelParams,
                       publish=lambda key, msg: published.append(key), intake=intake, flight_log=flight_log,
                       counters=Counter(), warn=_Warnings(), keep_decisions=True, capture_frames=capture_frames)
    h.gimbal = gimbal
    h.publish_fused = lambda d: published.append(("fused", d.frame_id))
    h.publish_decision = lambda d: published.append(("decision", d.frame_id))
    return h, published, aimed, flight_log


def test_handoff_collects_calibration_frames_and_the_subject_while_calibrating(tmp_path):
    class Planner:
        async def calibration_fuse(self, obs):
            return np.array([4.0, 0.0, -1.0])

    h, published, _, log = _handoff(State.CALIBRATING, Planner(), tmp_path)
    asyncio.run(h.handle(SimpleNamespace(frame_id=1, timestamp_s=1.0)))
    log.close()
    assert len(h.calibration_observations) == 1 and h.subject_m[0] == 4.0 and not published and h.frames_captured == 0


def test_handoff_commands_a_planned_decision_at_once_and_only_fuses_the_frames_between(tmp_path):
    class Planner:
        async def start_capture(self, bones, still_pose_m=None):
            self.bones = bones
            return ""

        async def step(self, obs, kin, params):
            assert kin.position_m.shape == (3,)
            return _decision(obs.frame_id, planned=obs.frame_id % 2 == 0)

    h, published, aimed, log = _handoff(State.CAPTURING, Planner(), tmp_path, gimbal=True)
    asyncio.run(h.handle(SimpleNamespace(frame_id=0, timestamp_s=1.0)))
    assert h.frames_captured == 0, "no pipeline yet: the frame is dropped"
    asyncio.run(h.start_capture(np.ones(14)))
    for k in range(3):
        asyncio.run(h.handle(SimpleNamespace(frame_id=k, timestamp_s=1.0 + k)))
    log.close()
    assert h.frames_captured == 3 and len(h.decisions) == 3
    assert published == [("decision", 0), ("fused", 1), ("decision", 2)]
    assert len(h.streamer.commands) == 2 and h.streamer.ticks == 2 and h.command_frames == {1: 0, 2: 2}
    assert aimed == [-0.3, -0.3] and h.intake.gimbal_pitch_rad == -0.3
    assert set(h.frame_planner_s) == {0, 2} and len(log.steps) == 2
    np.testing.assert_array_equal(h.subject_m, [3.0, 0.0, -1.0])
    track = h.subject_track  # from the last planned decision (frame 2): 0.2 m per 0.2 s control step
    assert track.time_s == 3.0 and np.allclose(track.velocity_m_s, [1.0, 0.0, 0.0])
    assert np.allclose(track.pose_at(4.0, max_extrapolation_s=3.0)[0], [4.0, 0.0, -1.0])
    assert np.allclose(track.pose_at(10.0, max_extrapolation_s=3.0)[0], [6.0, 0.0, -1.0])


def test_handoff_counts_no_frame_past_the_capture_target(tmp_path):
    """A frame that comes before the sequence sees the target reached (a loaded machine) is not captured:
    demo and run said ``121 frames captured`` of 120."""
    class Planner:
        async def start_capture(self, bones, still_pose_m=None):
            return ""

        async def step(self, obs, kin, params):
            return _decision(obs.frame_id)

    h, published, _, log = _handoff(State.CAPTURING, Planner(), tmp_path, capture_frames=2)
    asyncio.run(h.start_capture(np.ones(14)))
    for k in range(4):
        asyncio.run(h.handle(SimpleNamespace(frame_id=k, timestamp_s=1.0 + k)))
    log.close()
    assert h.frames_captured == 2 and len(h.decisions) == 2
    assert published == [("decision", 0), ("decision", 1)] and len(h.streamer.commands) == 2


def test_handoff_hovers_when_the_planner_fails(tmp_path):
    class Planner:
        async def start_capture(self, bones, still_pose_m=None):
            return ""

        async def step(self, obs, kin, params):
            raise ValueError("singular")

    h, published, _, log = _handoff(State.CAPTURING, Planner(), tmp_path)
    asyncio.run(h.start_capture(np.ones(14)))
    asyncio.run(h.handle(SimpleNamespace(frame_id=3, timestamp_s=1.0)))
    log.close()
    assert h.planner_failed and h.streamer.hovered == 1 and not published and h.frames_captured == 0


# --- the offboard hand-shake -----------------------------------------------------------------------
def test_offboard_is_confirmed_when_the_telemetry_shows_it_or_leaves_the_acknowledged_mode():
    from service.daemon.offboard import OffboardHandshake

    h = OffboardHandshake()
    h.begin()
    assert h.mode_change_requested and not h.confirmed
    h.acknowledged("HOLD", 10.0)
    h.observe("HOLD", streaming=True)
    assert not h.confirmed, "still the acknowledged mode: the heartbeat has not come"
    h.observe("OFFBOARD", streaming=False)
    assert not h.confirmed, "not streaming: nothing to confirm"
    h.observe("OFFBOARD", streaming=True)
    assert h.confirmed and not h.mode_change_requested and h.mode_at_ack is None
    h.begin()
    h.acknowledged("HOLD", 20.0)
    h.observe("POSCTL", streaming=True)  # PX4 went elsewhere before a heartbeat showed OFFBOARD
    assert h.confirmed
    h.requested()
    assert h.mode_change_requested


def test_offboard_never_shown_only_after_the_confirmation_time_in_the_acknowledged_mode():
    from service.daemon.offboard import OFFBOARD_CONFIRM_S, OffboardHandshake

    h = OffboardHandshake()
    assert not h.never_shown(100.0, "HOLD", streaming=True), "never acknowledged"
    h.begin()
    h.acknowledged("HOLD", 10.0)
    late = 10.0 + OFFBOARD_CONFIRM_S + 0.1
    assert not h.never_shown(10.0 + OFFBOARD_CONFIRM_S - 0.1, "HOLD", streaming=True)
    assert h.never_shown(late, "HOLD", streaming=True)
    assert not h.never_shown(late, "HOLD", streaming=False)
    assert not h.never_shown(late, None, streaming=True)
    h.observe("OFFBOARD", streaming=True)
    assert not h.never_shown(late, "HOLD", streaming=True)


# --- the supervisor's decision ---------------------------------------------------------------------
_PATH = (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF, State.TO_START, State.CALIBRATING, State.CAPTURING,
         State.FINISHING)


def _mission_in(state: State, then=None) -> Mission:
    m = Mission(0.0)
    if state is not State.CONNECTING:
        for s in _PATH:
            m.to(s, "", 0.0)
            if s is state:
                break
    if then is not None:
        m.to(then, "", 0.0)
    return m


def _x(now=100.0, telemetry=99.9, seen=99.9, plan=99.9, mode="OFFBOARD", streaming=True, requested=False, **kw):
    from service.daemon.failsafe import Inputs

    return Inputs(now_s=now, last_telemetry_s=telemetry, flight_mode=mode, streaming_offboard=streaming,
                  mode_change_requested=requested, last_observation_s=seen, last_plan_s=plan, **kw)


@pytest.mark.parametrize("state, then, x, action", [
    (State.CAPTURING, None, _x(), "none"),
    (State.CAPTURING, None, _x(seen=98.0), "hover"),
    (State.CAPTURING, None, _x(seen=90.0), "failsafe_action"),
    (State.CAPTURING, None, _x(telemetry=90.0), "link_lost"),
    (State.CAPTURING, None, _x(mode="POSCTL"), "pilot_takeover"),
    (State.CAPTURING, State.HOVER, _x(seen=98.0), "none"),
    (State.CAPTURING, State.HOVER, _x(), "resume"),
    (State.ARMING, None, _x(seen=None, plan=None), "none"),
    (State.ARMING, None, _x(telemetry=None), "link_lost"),
    (State.CONNECTING, None, _x(telemetry=None), "none"),
    (State.FINISHING, None, _x(telemetry=90.0), "link_lost"),
    (State.FINISHING, None, _x(seen=None, plan=None), "none"),
    (State.CAPTURING, State.LINK_LOST, _x(), "link_lost_wait"),
])
def test_supervisor_decides_by_state_and_verdict(state, then, x, action):
    from service.daemon.failsafe import FailsafeLimits, FailsafeMonitor
    from service.daemon.offboard import OffboardHandshake
    from service.daemon.supervisor import decide, watched

    mission = _mission_in(state, then)
    watching, capturing = watched(mission)
    x = dataclasses.replace(x, watch_observations=watching, watch_planner=capturing)
    step = decide(mission, _state(x.now_s), x, OffboardHandshake(), FailsafeMonitor(FailsafeLimits()), True)
    assert step.action.value == action, step


def test_supervisor_sees_a_pilot_in_a_manual_mode_while_finishing_and_an_offboard_never_shown():
    from service.daemon.failsafe import FailsafeLimits, FailsafeMonitor
    from service.daemon.offboard import OFFBOARD_CONFIRM_S, OffboardHandshake
    from service.daemon.supervisor import Action, decide

    monitor = FailsafeMonitor(FailsafeLimits())
    confirmed = OffboardHandshake()
    confirmed.begin()
    confirmed.observe("OFFBOARD", streaming=True)
    posctl = VehicleState(100.0, np.zeros(3), np.zeros(3), 0.0, np.zeros(3), "POSCTL", True, True)
    step = decide(_mission_in(State.FINISHING), posctl, _x(mode="POSCTL"), confirmed, monitor, streaming=False)
    assert step.action is Action.PILOT_TAKEOVER and "POSCTL" in step.reason
    confirmed.requested()  # the daemon's own land or hold: not a pilot
    assert decide(_mission_in(State.FINISHING), posctl, _x(mode="POSCTL"), confirmed, monitor, False).action is Action.NONE

    stuck = OffboardHandshake()
    stuck.begin()
    stuck.acknowledged("HOLD", 100.0 - OFFBOARD_CONFIRM_S - 0.5)
    hold = VehicleState(100.0, np.zeros(3), np.zeros(3), 0.0, np.zeros(3), "HOLD", True, True)
    step = decide(_mission_in(State.TO_START), hold, _x(mode="HOLD", streaming=False, requested=True), stuck, monitor, True)
    assert step.action is Action.PILOT_TAKEOVER and "still shows HOLD" in step.reason
    assert decide(_mission_in(State.TO_START), hold, _x(), stuck, monitor, streaming=False).action is Action.NONE
    finished = _mission_in(State.FINISHING, State.DONE)
    assert decide(finished, hold, _x(telemetry=None), stuck, monitor, True).action is Action.NONE


# --- the bone calibration --------------------------------------------------------------------------
def _report(ok=True):
    return SimpleNamespace(ok=ok, spread_m=0.1, residual_px=3.0, asymmetry=0.02, summary=lambda: "left/right asymmetry 40%")


def _calibration(bones):
    return SimpleNamespace(bone_lengths_m=bones, num_frames=10, converged=True, reason="", pose_m=np.zeros((15, 3)))


def test_calibration_orbits_again_after_a_refused_fit_then_takes_the_passed_one(tmp_path, caplog):
    from core.skeleton import AVERAGE_BONE_LENGTHS_M
    from service.daemon.calibrate import BoneCalibration

    fitted = AVERAGE_BONE_LENGTHS_M * 1.1
    answers = [(_calibration(fitted), _report(ok=False)), (_calibration(fitted), _report(ok=True))]

    class Planner:
        async def calibrate(self, obs, checks):
            assert len(obs) == 10 and checks == "checks"
            return answers.pop(0)

    frames, orbits = [], []

    async def orbit():
        orbits.append(1)
        frames.extend(range(10))

    counters = Counter()
    mission = _settings(**{"mission.calibration_attempts": 3}).mission
    cal = BoneCalibration(mission, "checks", Planner(), counters)
    saved = []
    cal.save = lambda path, c: saved.append(c)
    with caplog.at_level("WARNING", logger="activemocap.daemon"):
        bones = asyncio.run(cal.by_orbit(orbit, frames))
    np.testing.assert_allclose(bones, fitted)
    assert len(orbits) == 2 and counters == {"calibration.attempts": 2, "calibration.refused": 1}
    assert any("attempt 1 of 3 refused: left/right asymmetry 40%; orbiting again" in r.getMessage() for r in caplog.records)
    assert not saved, "no mission.calibration_file: nothing saved"


def test_calibration_falls_back_to_the_average_bones_and_never_raises(tmp_path):
    from core.skeleton import AVERAGE_BONE_LENGTHS_M
    from service.daemon.calibrate import BoneCalibration

    class Planner:
        calls = 0

        async def calibrate(self, obs, checks):
            Planner.calls += 1
            if Planner.calls == 1:
                raise RuntimeError("singular")
            return _calibration(np.full(3, np.nan)), _report()

    frames = []

    async def orbit():
        frames.extend(range(10))

    mission = _settings(**{"mission.calibration_attempts": 2}).mission
    cal = BoneCalibration(mission, None, Planner(), Counter())
    assert asyncio.run(cal.fit([1, 2])) == (None, None, f"2 usable frames, fewer than mission.calibration_min_frames = "
                                                        f"{mission.calibration_min_frames}")
    np.testing.assert_array_equal(asyncio.run(cal.by_orbit(orbit, frames)), AVERAGE_BONE_LENGTHS_M)
    assert Planner.calls == 2 and cal.counters["calibration.refused"] == 2
    np.testing.assert_array_equal(cal.without_orbit(), AVERAGE_BONE_LENGTHS_M)  # mission.calibration = "orbit": average


# --- the guidance to the start and around the orbit ------------------------------------------------
def test_guidance_flies_to_the_start_viewpoint_and_holds_the_orbit():
    from service.daemon import guidance

    m = _settings().mission
    subject, home = np.array([5.0, 0.0, -1.0]), np.zeros(3)
    target = guidance.start_point(subject, home, m)
    assert np.hypot(*(target[:2] - subject[:2])) == pytest.approx(m.start_radius_m) and target[2] == -m.start_altitude_m
    far = guidance.approach_velocity(target, target + [30.0, 0, 0], m)
    np.testing.assert_allclose(far, [-m.approach_speed_m_s, 0, 0])
    near = guidance.approach_velocity(target, target + [0.1, 0, 0], m)
    np.testing.assert_allclose(near, [-0.08, 0, 0])  # slows down proportionally: 0.8/s * 0.1 m
    on_orbit = _state(position=(subject[0] + m.start_radius_m, 0.0, -m.start_altitude_m))
    v = guidance.orbit_velocity(on_orbit, subject, m)
    np.testing.assert_allclose(v, [0.0, m.calibration_speed_m_s, 0.0], atol=1e-12)  # tangent only, on radius and altitude
    outside = _state(position=(subject[0] + m.start_radius_m + 1.0, 0.0, -m.start_altitude_m - 1.0))
    v = guidance.orbit_velocity(outside, subject, m)
    assert v[0] == pytest.approx(-0.8) and v[2] == pytest.approx(0.8)  # back towards the radius and down to the altitude


# --- the mission sequence and the failsafe responses -----------------------------------------------
class _VirtualClock:
    """Time jumps to the end of every sleep: a phase's seconds pass at once."""

    def __init__(self):
        self.t = 0.0

    def now_s(self):
        return self.t

    async def sleep_until(self, t_s):
        self.t = max(self.t, t_s)
        await asyncio.sleep(0)


class _Craft:
    """A vehicle that does what it is told at once and records the commands."""

    def __init__(self, clock, refuse_takeoff=False):
        self.clock, self.refuse_takeoff, self.calls = clock, refuse_takeoff, []
        self.position_m, self.mode, self.armed, self.in_air, self.telemetry_s = np.zeros(3), "HOLD", False, False, 0.0

    def state(self):
        return VehicleState(self.clock.now_s(), self.position_m.copy(), np.zeros(3), 0.0, np.zeros(3), self.mode,
                            self.armed, self.in_air, armable=True)

    def last_telemetry_s(self):
        return self.telemetry_s

    async def arm(self):
        self.calls.append("arm")
        self.armed = True

    async def takeoff(self, altitude_m):
        from service.daemon.vehicle import VehicleError

        self.calls.append("takeoff")
        if self.refuse_takeoff:
            raise VehicleError("takeoff: COMMAND_DENIED")
        self.position_m, self.in_air, self.mode = np.array([0.0, 0.0, -altitude_m]), True, "TAKEOFF"

    async def start_offboard(self, setpoint):
        self.calls.append("start_offboard")
        self.mode = "OFFBOARD"

    def stop_setpoints(self):
        pass

    async def land(self):
        self.calls.append("land")
        self.position_m, self.in_air, self.armed, self.mode = np.zeros(3), False, False, "LAND"


class _Capture:
    """The hand-off's face to the sequence: a pipeline that captures a frame per 0.2 s once started."""

    def __init__(self, clock):
        self.clock, self.capture_ready, self.bones, self.started_s = clock, False, None, None
        self.last_plan_s, self.planner_failed, self.calibration_observations = None, False, []

    async def start_capture(self, bones, still_pose_m=None):
        self.capture_ready, self.bones, self.started_s = True, bones, self.clock.now_s()

    async def planner_started(self):
        """The planner is ready at once (the take-off waits for it)."""

    @property
    def frames_captured(self):
        return 0 if self.started_s is None else int((self.clock.now_s() - self.started_s) / 0.2)


def _flight(refuse_takeoff=False, **overrides):
    from service.daemon.calibrate import BoneCalibration
    from service.daemon.commands import VehicleCommands
    from service.daemon.envelope import SafetyEnvelope
    from service.daemon.offboard import OffboardHandshake
    from service.daemon.responses import Responses
    from service.daemon.sequence import MissionSequence
    from service.daemon.setpoints import SetpointStreamer

    settings = _settings(**{"mission.calibration": "skip", "mission.capture_frames": 10, "mission.finish_action": "land",
                            "mission.subject_position_m": [6.0, 0.0], **overrides})
    clock = _VirtualClock()
    craft, capture, mission, done, counters = _Craft(clock, refuse_takeoff), _Capture(clock), Mission(0.0), asyncio.Event(), Counter()
    mission.to(State.WAITING_ARMABLE, "connected", 0.0)
    streamer = SetpointStreamer(craft, clock, SafetyEnvelope(settings.safety), 20.0, 1.0, lambda: None)
    commands = VehicleCommands(craft, clock, streamer, OffboardHandshake(), mission)
    to = lambda state, reason: mission.to(state, reason, clock.now_s())  # noqa: E731
    sequence = MissionSequence(settings, mission, craft, clock, commands, BoneCalibration(settings.mission, None, None, counters),
                               capture, lambda: np.array([6.0, 0.0, -0.95]), to, done)
    intake = SimpleNamespace(last_seen_s=None)
    responses = Responses(settings, mission, craft, clock, commands, sequence, capture, intake, counters, to,
                          lambda *a: None, done)
    return SimpleNamespace(clock=clock, craft=craft, capture=capture, mission=mission, done=done, streamer=streamer,
                           sequence=sequence, responses=responses, counters=counters)


def _targets(mission):
    return [t.target for t in mission.history]


def test_sequence_flies_the_phases_in_mission_order():
    f = _flight()
    asyncio.run(f.sequence.run())
    assert _targets(f.mission)[-6:] == [State.ARMING, State.TAKING_OFF, State.TO_START, State.CAPTURING, State.FINISHING, State.DONE]
    assert f.craft.calls == ["arm", "takeoff", "start_offboard", "land"] and f.done.is_set()
    assert f.capture.frames_captured >= 10 and np.array_equal(f.capture.bones, AVERAGE_BONE_LENGTHS_M)
    assert f.sequence.took_off and f.sequence.takeoff_home_m is not None and not f.streamer.enabled


def test_sequence_resumes_at_the_interrupted_phase_without_arming_again():
    f = _flight()
    for state in (State.ARMING, State.TAKING_OFF, State.TO_START, State.CAPTURING, State.LINK_LOST, State.HOVER):
        f.mission.to(state, "", 0.0)
    f.mission.resume_state = State.CAPTURING  # what LINK_LOST -> HOVER keeps when the link comes back mid-capture
    f.craft.in_air, f.craft.armed = True, True

    async def main():
        run = asyncio.create_task(f.sequence.run(resume=True))
        await f.clock.sleep_until(2.0)
        assert not f.capture.capture_ready, "nothing runs while hovering"
        f.mission.resume("inputs fresh again", f.clock.now_s())
        await run

    asyncio.run(main())
    assert f.craft.calls == ["land"], "no second arm, take-off or start"
    assert _targets(f.mission)[-3:] == [State.CAPTURING, State.FINISHING, State.DONE] and f.done.is_set()
    assert f.capture.capture_ready and f.capture.started_s >= 2.0


def test_a_refused_take_off_lands_and_aborts():
    f = _flight(refuse_takeoff=True)
    asyncio.run(f.sequence.run())
    assert f.mission.state is State.ABORTED and f.done.is_set() and "COMMAND_DENIED" in f.sequence.error
    assert f.craft.calls == ["arm", "takeoff", "land"]


@pytest.mark.parametrize("took_off, in_air, mode, then", [
    (False, False, "HOLD", State.WAITING_ARMABLE),   # lost on the ground before take-off: start over
    (True, False, "LAND", State.DONE),                # on the ground after flying: not again
    (True, True, "HOLD", State.HOVER),                # in the air, PX4 holding: hover, then resume
    (True, True, "POSCTL", State.PILOT_TAKEOVER),     # in the air in a pilot's mode: hands off
])
def test_link_back_goes_on_as_the_vehicle_state_allows(took_off, in_air, mode, then):
    f = _flight()

    async def main():
        f.sequence.took_off = took_off
        f.craft.in_air, f.craft.mode = in_air, mode
        f.mission.to(State.LINK_LOST if not took_off else State.ARMING, "", 0.0)
        if took_off:
            for state in (State.TAKING_OFF, State.TO_START, State.CAPTURING):
                f.mission.to(state, "", 0.0)
            f.responses.link_lost("no vehicle telemetry")
        f.clock.t = 10.0
        f.responses.assess(10.0)  # telemetry 10 s old: still lost
        assert f.mission.state is State.LINK_LOST
        f.craft.telemetry_s = 10.0
        f.responses.assess(10.1)
        assert f.mission.state is then
        if f.responses.task is not None:
            await f.responses.task  # the offboard restart, then the sequence waits out the hover
        if f.sequence.task is not None:
            f.sequence.task.cancel()
            await asyncio.gather(f.sequence.task, return_exceptions=True)

    asyncio.run(main())
    if then is State.HOVER:
        assert f.craft.calls == ["start_offboard"] and f.sequence.task is not None, "offboard restarted, then the sequence resumed"
    if then is State.WAITING_ARMABLE:
        assert f.sequence.task is not None, "the sequence started over"


def test_pilot_takeover_cancels_the_sequence_and_stops_commanding():
    f = _flight()

    async def main():
        f.sequence.start()
        while f.mission.state is not State.CAPTURING:
            await asyncio.sleep(0)
        f.responses.pilot_takeover("pilot switched to POSCTL")
        await asyncio.gather(f.sequence.task, return_exceptions=True)

    asyncio.run(main())
    assert f.mission.state is State.PILOT_TAKEOVER and not f.streamer.enabled and f.sequence.task.cancelled()
    assert f.craft.calls == ["arm", "takeoff", "start_offboard"] and f.counters["failsafe.pilot_takeover"] == 1


def test_a_land_above_an_obstacle_becomes_a_return_to_launch():
    from core.scene import Scene
    from service.daemon.commands import VehicleCommands
    from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope
    from service.daemon.offboard import OffboardHandshake
    from service.daemon.setpoints import SetpointStreamer

    class Craft(_Craft):
        async def return_to_launch(self):
            self.calls.append("return")

    hedge = Scene(boxes=[[5.0, 0.0, 10.0, 0.4, 0.0, 1.1]])  # along north at east 0, 1.1 m high
    clock = _VirtualClock()

    def commands_at(position_m, scene):
        craft = Craft(clock)
        craft.position_m, craft.in_air, craft.armed = np.asarray(position_m, dtype=float), True, True
        streamer = SetpointStreamer(craft, clock, SafetyEnvelope(EnvelopeLimits(obstacle_margin_m=1.0), scene), 20.0, 1.0,
                                    lambda: None)
        return craft, VehicleCommands(craft, clock, streamer, OffboardHandshake(), Mission(0.0))

    for position, scene, expected in [([5.0, 0.5, -2.0], hedge, "return"),   # over the hedge's edge: PX4 would land on it
                                      ([5.0, 2.0, -2.0], hedge, "land"),     # 1.8 m beside it: clear
                                      ([5.0, 0.5, -2.0], None, "land")]:     # an open field: as before
        craft, commands = commands_at(position, scene)
        asyncio.run(commands.hand_to_px4("land", "failsafe"))
        assert craft.calls == [expected], (position, scene, craft.calls)
