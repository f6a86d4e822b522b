"""The daemon's team wiring (issue 20): the team frame, team intake, the capture step's team inputs, and
N real daemons flying one subject in lockstep (separation, a member dropping out, team off == today)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

import config
from activemocap.lockstep import make_team_episode, run_team_episode, stop_member, team_member_config
from core.camera import camera_pose_from_drone
from core.messages import Keys, ObservationMsg, TeamPlanMsg, VehicleMsg
from service.daemon.capture import CapturePipeline, Kinematics, TeamStep
from service.daemon.clock import sleep
from service.daemon.io import MemoryBus, MemoryInputs, MemoryOutputs
from service.daemon.mission import State
from service.daemon.settings import DaemonSettings
from service.daemon.teamlink import TeamFrame, TeamLink
from service.planning.separation import MemberTracks

HOME2 = (14.0, 0.0, 0.0)
"""drone2's home in the team frame: under its start viewpoint, 7 m north of the subject (drone1's home is the origin)."""


def _settings(member: str = "drone1", home=(0.0, 0.0, 0.0), **overrides) -> DaemonSettings:
    cfg = config.load(overrides={"team.members": ["drone1", "drone2"], "team.id": member, "team.mode": "coordinated",
                                 "zenoh.key_prefix": f"activemocap/{member}", "team.home_ned_m": list(home), **overrides})
    return DaemonSettings.from_config(cfg)


def _observation(t: float, camera) -> ObservationMsg:
    return ObservationMsg(frame_id=int(round(5 * t)), timestamp_s=t, keypoints_px=np.full((15, 2), 300.0),
                          confidence=np.ones(15), lift_m=np.zeros((15, 3)), lift_confidence=np.ones(15), camera=camera)


# --- the frame and the intake ----------------------------------------------------------------------

def test_shared_positions_are_converted_in_the_team_frame_both_ways():
    """drone2's camera, sent in the team frame, arrives in drone1's local frame where drone1 sees it."""
    one, two = TeamLink(_settings("drone1", (0.0, 0.0, 0.0))), TeamLink(_settings("drone2", HOME2))
    camera_local2 = camera_pose_from_drone(np.array([0.0, 0.0, -2.0]), math.pi, -0.1)  # above drone2's home
    sent = two.observation_msg(_observation(10.0, camera_local2).to_observation())
    np.testing.assert_allclose(sent.camera.position_m, camera_local2.position_m + np.array(HOME2))
    assert one.receive(Keys("activemocap/drone2").team_observation, sent.encode(), 10.01)
    view = one.step_inputs(10.01).views[0]
    np.testing.assert_allclose(view.camera.position_m, [14.0, 0.0, -2.0])  # drone1's home is the team origin
    np.testing.assert_allclose(view.camera.rotation, camera_local2.rotation)
    frame = TeamFrame(np.array([1.0, -2.0, 0.5]))
    p = np.array([[3.0, 4.0, -2.0]])
    np.testing.assert_allclose(frame.to_local(frame.to_team(p)), p)


def test_the_plan_and_the_vehicle_state_go_out_in_the_team_frame_and_come_back_local():
    one, two = TeamLink(_settings("drone1")), TeamLink(_settings("drone2", HOME2))

    class D:
        timestamp_s, chosen_index = 10.0, 0
        positions_m = np.array([[[-7.0, 1.0, -2.0], [-7.0, 2.0, -2.0], [-7.0, 3.0, -2.0]]])

    plan = two.plan_msg(D, np.array([-7.0, 0.0, -2.0]), np.zeros(3), 0.2)
    np.testing.assert_allclose(plan.position_m, [7.0, 0.0, -2.0])
    np.testing.assert_allclose(plan.times_s, [10.2, 10.4, 10.6])
    assert one.receive("activemocap/drone2/team_plan", plan.encode(), 10.05)
    tracks = one.tracks(10.1)
    np.testing.assert_allclose(tracks.at([10.4])[0, 0], [7.0, 2.0, -2.0])
    state = two.vehicle_msg(VehicleMsg(10.0, [-7.0, 0.0, -2.0], [0.0, 0.0, 0.0], 0.0, "OFFBOARD", True))
    np.testing.assert_allclose(state.position_m, [7.0, 0.0, -2.0])
    D.chosen_index = -1
    assert two.plan_msg(D, np.zeros(3), np.zeros(3), 0.2).times_s.size == 0  # none chosen: it holds


@pytest.mark.parametrize("payload, counter", [
    (b"junk", "team.observation.malformed"),
    (b'{"schema": "activemocap.observation", "version": 1}', "team.observation.malformed"),
    (_observation(10.0, None).encode(), "team.observation.malformed"),  # no camera pose: useless to the team
    (_observation(30.0, camera_pose_from_drone(np.zeros(3), 0.0, 0.0)).encode(), "team.observation.clock"),
])
def test_malformed_team_observations_are_counted_and_dropped(payload, counter):
    link = TeamLink(_settings())
    assert not link.receive("activemocap/drone2/team_observation", payload, 10.0)
    assert link.counters() == {counter: 1} and link.step_inputs(10.0).views == ()


def test_team_samples_through_the_port_are_counted_never_raised():
    """Junk on every team key, a repeated frame, a plan from the wrong member: counted; the good ones kept."""
    link = TeamLink(_settings())
    inputs = MemoryInputs()
    keys = Keys("activemocap/drone2")
    good = _observation(10.0, camera_pose_from_drone(np.array([14.0, 0.0, -2.0]), math.pi, -0.1)).encode()
    for key in link.keys:
        inputs.put_team(key, b"\x00\xff not a message", 10.0)
    inputs.put_team(keys.team_observation, good, 10.0)
    inputs.put_team(keys.team_observation, good, 10.01)  # delivered twice
    inputs.put_team(keys.team_plan, TeamPlanMsg("drone3", 10.0, np.zeros(3), np.zeros(3), [10.2], np.zeros((1, 3))).encode(), 10.0)
    link.poll(inputs, 10.05)
    c = link.counters()
    assert c["team.observation.malformed"] == 1 and c["team.plan.malformed"] == 1 and c["team.vehicle.malformed"] == 1
    assert c["team.mission.malformed"] == 1
    assert c["team.observation.received"] == 1 and c["team.observation.out_of_order"] == 1
    assert c["team.plan.wrong_id"] == 1
    assert len(link.step_inputs(10.05).views) == 1
    assert inputs.counters()["team.samples.received"] == 7


def test_the_memory_bus_delivers_by_key_and_not_to_the_sender():
    class Clock:
        def now_s(self):
            return 3.0

    bus = MemoryBus(Clock())
    one, two = MemoryInputs(), MemoryInputs()
    bus.subscribe(TeamLink(_settings("drone1")).keys, one)
    bus.subscribe(TeamLink(_settings("drone2", HOME2)).keys, two)
    out2 = MemoryOutputs(bus=bus, keys=Keys("activemocap/drone2"))
    out2.publish("vehicle", VehicleMsg(3.0, [0.0, 0.0, -2.0], [0.0, 0.0, 0.0], 0.0, "OFFBOARD", True))
    out2.publish("fused_pose_like_kind", object())  # not a team kind: stays in memory, not on the bus
    assert [(k, t) for k, _, t in one.team_samples()] == [("activemocap/drone2/vehicle", 3.0)]
    assert two.team_samples() == []
    with pytest.raises(ValueError, match="bus and keys"):
        MemoryOutputs(bus=bus)


# --- the capture step ----------------------------------------------------------------------------

def _frames(n: int, second_camera: bool):
    """A subject standing 7 m north of the drone, filmed at 5 Hz; with ``second_camera`` also from 7 m east of it."""
    from core.camera import Intrinsics, project, world_to_camera
    from core.observation import Observation
    from service.daemon.capture import _STANDING_M

    pelvis = np.array([7.0, 0.0, -0.95])
    joints = pelvis + _STANDING_M
    out = []
    for k in range(n):
        views = []
        for drone in ([np.array([0.0, 0.0, -2.0])] + ([np.array([7.0, 7.0, -2.0])] if second_camera else [])):
            yaw = float(np.arctan2(pelvis[1] - drone[1], pelvis[0] - drone[0]))
            cam = camera_pose_from_drone(drone, yaw, -0.1)
            rng = np.random.default_rng(k)
            px = project(joints, cam, Intrinsics()) + rng.normal(0, 2.0, (15, 2))
            views.append(Observation(timestamp_s=0.2 * k, keypoints_px=px, confidence=np.ones(15),
                                     lift_m=world_to_camera(joints - joints[0] + cam.position_m, cam), camera=cam,
                                     intrinsics=Intrinsics(), frame_id=k))
        out.append(views)
    return out


def test_an_empty_team_step_is_todays_step():
    from flightmodel.params import FlightModelParams
    from service.planning.policy import make_policy
    from core.skeleton import AVERAGE_BONE_LENGTHS_M

    alone = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    team = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    kin = Kinematics(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
    for (own,) in _frames(10, False):
        a = alone.step(own, kin)
        b = team.step(own, kin, team=TeamStep(plan_together=True))
        assert a.chosen_index == b.chosen_index
        np.testing.assert_array_equal(a.uncertainty, b.uncertainty)
        np.testing.assert_array_equal(a.pose_m, b.pose_m)


def test_the_team_step_fuses_the_others_views_and_plans_with_their_cameras():
    from flightmodel.params import FlightModelParams
    from service.planning.policy import make_policy
    from core.skeleton import AVERAGE_BONE_LENGTHS_M

    alone = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    team = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    kin = Kinematics(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
    holds = MemberTracks.from_paths({"drone2": (np.array([0.0]), np.array([[7.0, 7.0, -2.0]]))})
    for own, other in _frames(10, True):
        a = alone.step(own, kin)
        b = team.step(own, kin, team=TeamStep(views=(other,), tracks=holds, plan_together=True))
    assert b.fused.window.extra_views is not None  # the other camera's frames are in the window
    assert np.all(b.uncertainty[b.valid] < a.uncertainty[b.valid])  # its planned views make every candidate more certain
    assert team.fuser.view_counts["used"] > 0


def test_a_parked_member_is_kept_clear_of_but_adds_no_planned_views():
    """A member that finished holds where it stopped: its candidates-in-the-way are dropped, and the
    scores are those of a drone alone (its camera films nothing any more)."""
    from flightmodel.params import FlightModelParams
    from service.planning.policy import make_policy
    from core.skeleton import AVERAGE_BONE_LENGTHS_M

    alone = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    team = CapturePipeline(AVERAGE_BONE_LENGTHS_M, make_policy("active"), FlightModelParams())
    kin = Kinematics(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
    parked = MemberTracks.from_paths({"drone2": (np.array([0.0]), np.array([[0.0, 1.5, -2.0]]))})  # 1.5 m east of it
    for (own,) in _frames(10, False):
        a = alone.step(own, kin)
        b = team.step(own, kin, team=TeamStep(tracks=parked, plan_together=True, parked=("drone2",)))
        np.testing.assert_array_equal(a.uncertainty, b.uncertainty)
    first = b.positions_m[:, 0]
    assert np.any(a.valid & ~b.valid)  # the separation still drops candidates
    assert np.all(np.linalg.norm(first[b.valid] - [0.0, 1.5, -2.0], axis=1) > np.linalg.norm(first[a.valid & ~b.valid] - [0.0, 1.5, -2.0], axis=1).min())


# --- N daemons in lockstep -----------------------------------------------------------------------

def _team(tmp_path, frames: int, min_separation_m: float = 3.0, mode: str = "coordinated"):
    from core.camera import Intrinsics
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.world import World, load_clip

    base = config.load(overrides={"mission.capture_frames": frames, "mission.calibration": "skip",
                                  "daemon.online_refit": False, "daemon.flight_log_dir": str(tmp_path),
                                  "team.min_separation_m": min_separation_m})
    members = ("drone1", "drone2")
    cfgs = [team_member_config(base, members, 0, home_ned_m=(0.0, 0.0, 0.0), start_bearing_rad=math.pi,
                               subject_ne_m=(7.0, 0.0), mode=mode),
            team_member_config(base, members, 1, home_ned_m=HOME2, start_bearing_rad=0.0, subject_ne_m=(7.0, 0.0), mode=mode)]
    s = DaemonSettings.from_config(cfgs[0])
    clip = load_clip("walk", rate_hz=s.loop.frame_rate_hz, still_s=20.0)
    world = World(clip, still_s=20.0, intrinsics=Intrinsics.from_config(base.section("camera")),
                  noise=ObservationNoise.from_config(base.section("observation")), gimbal="fixed",
                  fixed_pitch_rad=s.gimbal_pitch_rad, camera_offset_body_m=s.camera_offset_body_m, seed=0)
    return make_team_episode(cfgs, world, rate_hz=s.loop.frame_rate_hz, physics_dt_s=0.02, flight_log_dir=str(tmp_path))


def _watch_positions(samples: list):
    """A ``during`` task recording both members' true positions (team frame) every 50 ms of simulated time."""
    async def watch(ep):
        while True:
            samples.append((ep.clock.now_s(), np.array([ep.sim.world_position_m(i) for i in range(len(ep.daemons))])))
            await sleep(ep.clock, 0.05)
    return watch


@pytest.mark.slow
def test_two_daemons_capture_and_land_and_never_come_closer_than_the_separation(tmp_path):
    sep = 5.0
    ep = _team(tmp_path, frames=20, min_separation_m=sep)
    samples: list = []
    results = asyncio.run(run_team_episode(ep, max_time_s=200.0, during=_watch_positions(samples)))
    assert [r.outcome for r in results] == ["completed", "completed"], [r.transitions for r in results]
    assert all(r.frames_captured == 20 for r in results)
    for link in ep.links:  # landed and disarmed
        snap = link._vehicle.snapshot()
        assert not snap.armed and int(snap.landed_state) == 1
    times = np.array([t for t, _ in samples])
    where = np.array([p for _, p in samples])  # (T, 2, 3)
    assert np.linalg.norm(where[:, 0] - where[:, 1], axis=-1).min() >= sep - 0.05
    homes = ep.sim.homes_m
    for i, daemon in enumerate(ep.daemons):  # every sent setpoint, from where the member was, against the other's truth
        sent = list(daemon.streamer.sent)
        assert len(sent) > 100
        idx = np.clip(np.searchsorted(times, [x.time_s for x in sent]), 0, len(times) - 1)
        own = np.array([x.position_m for x in sent]) + homes[i]
        other = where[idx, 1 - i]
        assert np.linalg.norm(own - other, axis=-1).min() >= sep - 0.1
    counters = results[0].counters
    assert counters["team.plan.received"] >= 15 and counters["team.observation.received"] >= 15
    assert counters.get("team.observation.malformed", 0) == 0 and counters.get("team.plan.malformed", 0) == 0
    d = ep.daemons[0].decisions[-1]
    assert d.fused.window.extra_views is not None  # drone2's views in drone1's window


@pytest.mark.slow
def test_a_member_that_drops_out_mid_capture_leaves_the_other_to_complete(tmp_path):
    ep = _team(tmp_path, frames=30)

    async def drop(ep):
        while ep.daemons[1].frames_captured < 8:
            await sleep(ep.clock, 0.05)
        stop_member(ep, 1, "test: drone2 disappears")

    results = asyncio.run(run_team_episode(ep, max_time_s=250.0, during=drop))
    assert results[0].outcome == "completed" and results[0].frames_captured == 30
    assert results[1].frames_captured < 30 and results[1].outcome != "completed"
    c = results[0].counters
    assert c["team.member.dropped_out"] == 1
    assert ep.daemons[0].team.view.members(ep.clock.now_s()) == ()
    states = [t.target for t in results[1].transitions]
    assert State.DONE in states  # the stopped member landed and finished


@pytest.mark.slow
def test_without_a_team_the_daemon_decides_as_before(tmp_path):
    """A single-drone lockstep flight: the decisions of main before the team wiring, under today's defaults
    (recorded at 23585ab with the flight-accuracy settings as defaults: chosen candidates, sums)."""
    from activemocap.lockstep import make_episode, run_episode

    cfg = config.load(overrides={"mission.capture_frames": 15, "mission.calibration": "skip", "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path)})
    settings = DaemonSettings.from_config(cfg)
    ep = make_episode(cfg, settings, still_s=20.0)
    result = asyncio.run(run_episode(ep, max_time_s=200.0))
    assert ep.daemon.team is None and ep.daemon.streamer._others is None
    assert [d.chosen_index for d in result.decisions] == [3, 10, 1, 3, 3, 9, 0, 0, 0, 9, 0, 2, 6, 6, 10]
    v = np.array([d.velocity_m_s for d in result.decisions])
    p = np.array([d.pose_m for d in result.decisions])
    assert float(v.sum()) == pytest.approx(4.697667830950039, rel=1e-7)
    assert float(np.abs(p).sum()) == pytest.approx(1794.3031849946242, rel=1e-7)
    assert not any(k.startswith("team.") for k in result.counters)
    assert "team_plan" not in ep.daemon.outputs.messages and "team_observation" not in ep.daemon.outputs.messages


@pytest.mark.slow
def test_a_lockstep_team_reproduces_exactly_and_plans_in_the_teams_order(tmp_path):
    """Two runs give the same decisions to the last bit; within each frame drone1 decides before drone2,
    so drone2 always holds drone1's plan of the same frame (the sequential best response)."""
    from service.daemon import teamlink

    runs = []
    for k in range(2):
        ep = _team(tmp_path / str(k), frames=10)
        heard: dict = {}
        receive = teamlink.TeamLink.receive

        def spy(self, key, payload, received_s, heard=heard, receive=receive, ep=ep):
            if self.settings.id == "drone2" and key.endswith("drone1/team_plan"):
                mine = ep.daemons[1].decisions
                heard[TeamPlanMsg.decode(payload).timestamp_s] = mine[-1].timestamp_s if mine else -1.0
            return receive(self, key, payload, received_s)

        teamlink.TeamLink.receive = spy
        try:
            asyncio.run(run_team_episode(ep, max_time_s=200.0))
        finally:
            teamlink.TeamLink.receive = receive
        one = {round(d.timestamp_s, 6) for d in ep.daemons[0].decisions if d.planned}
        both = [d.timestamp_s for d in ep.daemons[1].decisions if d.planned and round(d.timestamp_s, 6) in one]
        assert len(both) >= 5
        for t in both:  # drone1's plan of frame t reached drone2 before drone2 decided on frame t
            assert heard[t] < t
        runs.append([(d.chosen_index, d.velocity_m_s.tobytes(), d.pose_m.tobytes()) for dm in ep.daemons for d in dm.decisions])
    assert runs[0] == runs[1]
