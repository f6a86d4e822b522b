"""The supervisor's decision, 20 times a second: what the mission does next given the failsafe verdict.

:func:`decide` is pure: from the mission's state, the newest telemetry, the failsafe inputs and the
offboard hand-shake it returns one :class:`Step` (an :class:`Action` and its reason); the daemon's
supervisor task carries it out (transitions, hover, the failsafe action, the link-loss handling).
Which verdicts count in which state:

* finished: nothing.
* OFFBOARD acknowledged but never shown (:meth:`~service.daemon.offboard.OffboardHandshake.never_shown`)
  while the daemon commands: a pilot takeover.
* LINK_LOST: the link-loss handling decides (:data:`Action.LINK_LOST_WAIT`).
* CONNECTING, FINISHING, FAILSAFE_ACTION, PILOT_TAKEOVER: only telemetry loss counts (not while
  connecting), and in FINISHING / FAILSAFE_ACTION a pilot switching to a manual mode.
* WAITING_ARMABLE, ARMING, TAKING_OFF: only a lost link counts.
* otherwise the failsafe verdict: link lost, pilot takeover, the failsafe action, hover; fresh
  inputs again in HOVER resume the interrupted state.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from service.daemon.failsafe import FailsafeMonitor, Inputs, Verdict
from service.daemon.mission import Mission, State
from service.daemon.offboard import OffboardHandshake

MANUAL_MODES = ("POSCTL", "ALTCTL", "MANUAL", "STABILIZED", "ACRO")
"""PX4 modes in which a pilot flies: switching to one is a takeover."""
_NOT_COMMANDING = (State.CONNECTING, State.FINISHING, State.FAILSAFE_ACTION, State.PILOT_TAKEOVER)
_STARTING = (State.WAITING_ARMABLE, State.ARMING, State.TAKING_OFF)


class Action(enum.Enum):
    NONE = "none"
    PILOT_TAKEOVER = "pilot_takeover"
    LINK_LOST = "link_lost"
    LINK_LOST_WAIT = "link_lost_wait"
    """In LINK_LOST already: wait for the link, then decide how to go on (the daemon's link-back handling)."""
    FAILSAFE_ACTION = "failsafe_action"
    HOVER = "hover"
    RESUME = "resume"


@dataclass(frozen=True)
class Step:
    action: Action
    reason: str = ""
    subject_lost: bool = False
    """With HOVER: the cause is the subject unseen for T1 (:attr:`~service.daemon.failsafe.Assessment.subject_lost`)."""


NOTHING = Step(Action.NONE)


def watched(mission: Mission) -> tuple[bool, bool]:
    """(watch the observations, watch the planner): calibrating or capturing, also from HOVER."""
    state, resume = mission.state, mission.resume_state
    capturing = state is State.CAPTURING or (state is State.HOVER and resume is State.CAPTURING)
    watching_subject = state in (State.CALIBRATING, State.CAPTURING) or (
        state is State.HOVER and resume in (State.CALIBRATING, State.CAPTURING))
    return watching_subject, capturing


def decide(mission: Mission, st, x: Inputs, offboard: OffboardHandshake, monitor: FailsafeMonitor,
           streaming: bool) -> Step:
    """The next step. ``st``: the newest vehicle state (None before any); ``x``: the failsafe inputs now;
    ``streaming``: the setpoint streamer is on."""
    state = mission.state
    if mission.finished:
        return NOTHING
    now = x.now_s
    mode = st.flight_mode if st is not None else None
    if offboard.never_shown(now, mode, streaming) and state not in (*_NOT_COMMANDING, State.LINK_LOST):
        return Step(Action.PILOT_TAKEOVER, f"PX4 acknowledged OFFBOARD {now - offboard.ack_s:.1f} s ago and still shows "
                                           f"{mode}: it left offboard before a heartbeat showed it")
    if state is State.LINK_LOST:
        return Step(Action.LINK_LOST_WAIT)
    if state in _NOT_COMMANDING:
        if x.last_telemetry_s is None or now - x.last_telemetry_s > monitor.limits.link_timeout_s:
            if mission.can(State.LINK_LOST) and state is not State.CONNECTING:
                return Step(Action.LINK_LOST, "no vehicle telemetry")
        elif state in (State.FINISHING, State.FAILSAFE_ACTION) and st is not None and offboard.confirmed \
                and not offboard.mode_change_requested and mode in MANUAL_MODES:
            return Step(Action.PILOT_TAKEOVER, f"pilot switched to {mode}")
        return NOTHING
    verdict = monitor.assess(x)
    if state in _STARTING:
        if verdict.verdict is Verdict.LINK_LOST and mission.can(State.LINK_LOST):
            return Step(Action.LINK_LOST, verdict.reason)
        return NOTHING
    v = verdict.verdict
    if v is Verdict.LINK_LOST:
        return Step(Action.LINK_LOST, verdict.reason)
    if v is Verdict.PILOT_TAKEOVER:
        return Step(Action.PILOT_TAKEOVER, verdict.reason)
    if v is Verdict.ACTION:
        return Step(Action.FAILSAFE_ACTION, verdict.reason)
    if v is Verdict.HOVER:
        return Step(Action.HOVER, verdict.reason, verdict.subject_lost) if state is not State.HOVER else NOTHING
    if state is State.HOVER:
        return Step(Action.RESUME, "inputs fresh again")
    return NOTHING
