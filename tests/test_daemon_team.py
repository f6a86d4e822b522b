"""TeamView (service.daemon.team): the other members' plans and states, staleness, drop-out and return, bad samples."""

from __future__ import annotations

import numpy as np
import pytest

from core.messages import Keys, MissionMsg, TeamPlanMsg, VehicleMsg
from service.daemon.envelope import EnvelopeLimits, SafetyEnvelope
from service.daemon.settings import TeamSettings
from service.daemon.team import TeamView

SETTINGS = TeamSettings(members=("drone1", "drone2", "drone3"), id="drone1", plan_stale_s=1.0, member_timeout_s=3.0)
OWN = Keys("activemocap/drone1")
D2 = Keys("activemocap/drone2")


def _view() -> TeamView:
    return TeamView(SETTINGS, OWN)


def _plan(t0=10.0, member="drone2", start=(0.0, 0.0, -2.0)) -> TeamPlanMsg:
    """drone2 flying east at 5 m/s: 1 m per 0.2 s step."""
    start = np.array(start)
    times = t0 + 0.2 * np.arange(1, 4)
    return TeamPlanMsg(member, t0, start, [0.0, 5.0, 0.0], times, start + np.outer(np.arange(1, 4), [0.0, 1.0, 0.0]))


def _state(t, position) -> VehicleMsg:
    return VehicleMsg(t, position, [0.0, 0.0, 0.0], 0.0, "OFFBOARD", True)


def test_it_listens_to_the_other_members_only():
    view = _view()
    assert set(view.keys) == {f"activemocap/{m}/{k}" for m in ("drone2", "drone3") for k in ("team_plan", "vehicle", "mission")}
    assert view.members(0.0) == () and len(view.tracks(0.0)) == 0
    assert TeamView(TeamSettings(), OWN).keys == ()  # a single drone hears no team


def test_a_fresh_plan_is_interpolated_and_held_after_its_end():
    view = _view()
    assert view.receive(D2.team_plan, _plan().encode(), 10.05)
    ids, at = view.positions_at(10.1, [10.0, 10.1, 10.3, 10.6, 11.0])
    assert ids == ("drone2",)
    np.testing.assert_allclose(at[0], [[0, 0, -2], [0, 0.5, -2], [0, 1.5, -2], [0, 3, -2], [0, 3, -2]])
    ids, now = view.current(10.1)
    np.testing.assert_allclose(now, [[0.0, 0.5, -2.0]])
    assert view.counters["team.plan.received"] == 1 and view.counters["team.member.joined"] == 1


def test_a_stale_plan_means_the_member_holds_its_last_position():
    view = _view()
    view.receive(D2.team_plan, _plan().encode(), 10.05)
    _, at = view.positions_at(11.2, [11.2, 11.6])  # received 1.15 s ago: stale
    np.testing.assert_allclose(at[0], [[0.0, 0.0, -2.0]] * 2)  # the plan's own position, the last it knows
    view.receive(D2.vehicle, _state(10.5, [0.0, 2.0, -2.0]).encode(), 10.55)
    _, at = view.positions_at(11.2, [11.2, 11.6])
    np.testing.assert_allclose(at[0], [[0.0, 2.0, -2.0]] * 2)  # a newer vehicle state
    hold = TeamPlanMsg("drone2", 12.0, [1.0, 1.0, -3.0], [0.0, 0.0, 0.0], [], np.zeros((0, 3)))
    view.receive(D2.team_plan, hold.encode(), 12.0)  # no candidate chosen: it holds
    _, at = view.positions_at(12.1, [12.1, 13.0])
    np.testing.assert_allclose(at[0], [[1.0, 1.0, -3.0]] * 2)


def test_a_silent_member_drops_out_and_returns_when_heard_again():
    view = _view()
    view.receive(D2.team_plan, _plan().encode(), 10.05)
    view.receive("activemocap/drone3/vehicle", _state(10.0, [9.0, 0.0, -2.0]).encode(), 10.0)
    assert view.members(12.0) == ("drone2", "drone3")
    view.receive(D2.vehicle, _state(12.5, [0.0, 3.0, -2.0]).encode(), 12.5)
    assert view.members(13.04) == ("drone2",)  # drone3 unheard for 3.04 s > member_timeout_s
    assert view.tracks(13.04).member_ids == ("drone2",)
    assert view.counters["team.member.dropped_out"] == 1
    view.receive("activemocap/drone3/team_plan", _plan(15.6, "drone3", (9.0, 0.0, -2.0)).encode(), 15.6)
    ids, at = view.positions_at(15.7, [15.8])
    assert ids == ("drone3",)  # drone2 unheard since 12.5 is gone too; drone3 is back, flying its new plan
    np.testing.assert_allclose(at[0, 0], [9.0, 1.0, -2.0])
    assert view.counters["team.member.returned"] == 1 and view.counters["team.member.dropped_out"] == 2


def _mission(t, state, previous="capturing") -> MissionMsg:
    return MissionMsg(t, state, previous, "test")


def test_a_member_that_finished_is_parked_where_it_was_last_heard_and_films_nothing():
    """Its daemon exits after announcing ``done``: the others keep clear of it however long it is silent."""
    view = _view()
    view.receive(D2.team_plan, _plan().encode(), 10.05)
    view.receive(D2.vehicle, _state(10.5, [0.0, 2.0, -2.0]).encode(), 10.5)
    assert view.receive(D2.mission, _mission(10.6, "done", "finishing").encode(), 10.6)
    assert view.finished(10.7) == ("drone2",) and view.counters["team.member.finished"] == 1
    for now in (10.7, 60.0, 3600.0):  # never drops out, holds where it was last heard (its plan is ignored)
        ids, at = view.positions_at(now, [now, now + 1.0])
        assert ids == ("drone2",)
        np.testing.assert_allclose(at[0], [[0.0, 2.0, -2.0]] * 2)
    assert "team.member.dropped_out" not in view.counters
    # It comes back: a new mission (a restarted daemon) makes it a member like the others.
    view.receive(D2.mission, _mission(4000.0, "connecting", "").encode(), 4000.0)
    assert view.finished(4000.0) == ()
    assert view.members(4000.0 + 3.5) == ()  # and silent again for longer than member_timeout_s: dropped out


def test_a_member_heard_only_on_its_mission_key_has_no_track():
    view = _view()
    view.receive(D2.mission, _mission(10.0, "aborted").encode(), 10.0)
    assert view.finished(10.0) == ("drone2",) and len(view.tracks(10.0)) == 0


def test_member_tracks_without_the_parked_ones():
    """What the capture step plans with (tests/test_daemon_teamwire.py checks the step itself)."""
    from service.planning.separation import MemberTracks

    tracks = MemberTracks.from_paths({"drone2": (np.array([1.0]), np.zeros((1, 3))),
                                      "drone3": (np.array([1.0]), np.ones((1, 3)))})
    rest = tracks.without(("drone2",))
    assert rest.member_ids == ("drone3",)
    np.testing.assert_array_equal(rest.at([1.0]), np.ones((1, 1, 3)))
    assert tracks.without(("drone9",)) is tracks and len(tracks.without(("drone2", "drone3"))) == 0


@pytest.mark.parametrize("key, payload, counter", [
    (D2.team_plan, b"not json", "team.plan.malformed"),
    (D2.team_plan, b'{"schema": "activemocap.team_plan", "version": 1}', "team.plan.malformed"),
    (D2.team_plan, _state(10.0, [0.0, 0.0, -2.0]).encode(), "team.plan.malformed"),  # a vehicle message on the plan key
    (D2.vehicle, _plan().encode(), "team.vehicle.malformed"),
    (D2.team_plan, _plan(member="drone3").encode(), "team.plan.wrong_id"),
    (OWN.team_plan, _plan(member="drone1").encode(), "team.unknown_key"),  # its own echo
    ("activemocap/drone9/team_plan", _plan(member="drone9").encode(), "team.unknown_key"),
    (D2.team_plan, _plan(t0=20.0).encode(), "team.plan.clock"),  # stamped 10 s from its arrival
    (D2.vehicle, _state(4.0, [0.0, 0.0, -2.0]).encode(), "team.vehicle.clock"),
    (D2.mission, _state(10.0, [0.0, 0.0, -2.0]).encode(), "team.mission.malformed"),
    (D2.mission, MissionMsg(2.0, "done").encode(), "team.mission.clock"),
])
def test_bad_samples_are_counted_and_dropped(key, payload, counter):
    view = _view()
    assert view.receive(key, payload, 10.05) is False
    assert view.counters == {counter: 1}
    assert view.members(10.1) == () and len(view.tracks(10.1)) == 0


def test_old_and_repeated_samples_are_dropped_and_the_direct_calls_never_raise():
    view = _view()
    assert view.receive(D2.team_plan, _plan(10.2).encode(), 10.25)
    assert not view.receive(D2.team_plan, _plan(10.0).encode(), 10.3)
    assert not view.receive(D2.team_plan, _plan(10.2).encode(), 10.3)
    assert view.counters["team.plan.out_of_order"] == 2
    assert not view.on_plan("drone2", "not a message", 10.3)
    assert not view.on_state("drone2", _state(10.3, [0.0, 0.0, -2.0]), float("nan"))
    assert not view.on_state("nobody", _state(10.3, [0.0, 0.0, -2.0]), 10.3)
    rng = np.random.default_rng(0)
    for key in view.keys + ("elsewhere",):
        for _ in range(50):
            view.receive(key, rng.bytes(int(rng.integers(0, 200))), 10.3)
    assert view.members(10.3) == ("drone2",)


def test_its_tracks_feed_the_envelope():
    """A member 4.5 m east flying east at 5 m/s lets the drone follow at 4 m/s; once its plan is stale it holds, and brakes it."""
    view = _view()
    view.receive(D2.team_plan, _plan(start=(7.0, 4.5, -2.0)).encode(), 10.0)
    env = SafetyEnvelope(EnvelopeLimits())
    drone = np.array([7.0, 0.0, -2.0])
    positions, offsets = view.tracks(10.0).horizon(10.0, env.limits.horizon_s)
    assert positions.shape == (1, offsets.size, 3) and offsets[0] == 0.0
    sp = env.apply(drone, np.zeros(3), None, [0.0, 4.0, 0.0], 0.0, others_m=positions, others_times_s=offsets)
    np.testing.assert_allclose(sp.velocity_ned_m_s, [0.0, 4.0, 0.0])
    positions, offsets = view.tracks(11.5).horizon(11.5, env.limits.horizon_s)  # stale: held at (7, 4.5)
    sp = env.apply(drone, np.zeros(3), None, [0.0, 4.0, 0.0], 0.0, others_m=positions, others_times_s=offsets)
    assert "separation" in sp.limited_by and sp.velocity_ned_m_s[1] <= np.sqrt(2 * 1.5 * 1.5) + 1e-9
