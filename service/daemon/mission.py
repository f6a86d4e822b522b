"""The mission lifecycle as an explicit state machine: states, the allowed transitions, a log of each.

Normal path::

    CONNECTING -> WAITING_ARMABLE -> ARMING -> TAKING_OFF -> TO_START -> CALIBRATING -> CAPTURING
      -> FINISHING -> DONE

Failsafe states, entered from any airborne state:

* HOVER: zero velocity, keep yaw (no observation for T1, a stale or failed planner);
  returns to the state it interrupted when the cause clears.
* FAILSAFE_ACTION: the configured action (hold, land, return) is running; ends in DONE.
* PILOT_TAKEOVER: PX4 left offboard without the daemon asking; the daemon stops commanding.
* LINK_LOST: no telemetry from the vehicle; the daemon keeps reconnecting and resumes only
  from a safe state (see :mod:`service.daemon.responses`).

Any state may go to DONE (stop requested, fatal error) and to ABORTED (a start-up failure).
:class:`Mission` holds the current state, refuses transitions not in :data:`TRANSITIONS`
with :class:`IllegalTransition`, and logs every transition with its reason.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

log = logging.getLogger("activemocap.mission")


class State(enum.Enum):
    CONNECTING = "connecting"
    WAITING_ARMABLE = "waiting_armable"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    TO_START = "to_start"
    CALIBRATING = "calibrating"
    CAPTURING = "capturing"
    FINISHING = "finishing"
    DONE = "done"
    ABORTED = "aborted"
    HOVER = "hover"
    FAILSAFE_ACTION = "failsafe_action"
    PILOT_TAKEOVER = "pilot_takeover"
    LINK_LOST = "link_lost"


S = State
OFFBOARD_STATES = frozenset({S.TO_START, S.CALIBRATING, S.CAPTURING, S.HOVER})
"""States in which the daemon streams offboard setpoints."""
AIRBORNE_STATES = frozenset({S.TAKING_OFF, S.TO_START, S.CALIBRATING, S.CAPTURING, S.HOVER, S.FINISHING})
_RESUMABLE = frozenset({S.TO_START, S.CALIBRATING, S.CAPTURING})
_FAILSAFE_ENTRY = {S.FAILSAFE_ACTION, S.PILOT_TAKEOVER, S.LINK_LOST}

TRANSITIONS: dict[State, frozenset[State]] = {
    S.CONNECTING: frozenset({S.WAITING_ARMABLE}),
    S.WAITING_ARMABLE: frozenset({S.ARMING, S.LINK_LOST}),
    S.ARMING: frozenset({S.TAKING_OFF, S.LINK_LOST}),
    S.TAKING_OFF: frozenset({S.TO_START} | _FAILSAFE_ENTRY),
    S.TO_START: frozenset({S.CALIBRATING, S.CAPTURING, S.HOVER, S.FINISHING} | _FAILSAFE_ENTRY),
    S.CALIBRATING: frozenset({S.CAPTURING, S.HOVER, S.FINISHING} | _FAILSAFE_ENTRY),
    S.CAPTURING: frozenset({S.FINISHING, S.HOVER} | _FAILSAFE_ENTRY),
    S.HOVER: frozenset({S.TO_START, S.CALIBRATING, S.CAPTURING, S.FINISHING} | _FAILSAFE_ENTRY),
    S.FINISHING: frozenset({S.PILOT_TAKEOVER, S.LINK_LOST}),
    S.FAILSAFE_ACTION: frozenset({S.PILOT_TAKEOVER, S.LINK_LOST}),
    S.PILOT_TAKEOVER: frozenset({S.LINK_LOST}),
    S.LINK_LOST: frozenset({S.HOVER, S.FAILSAFE_ACTION, S.PILOT_TAKEOVER, S.WAITING_ARMABLE}),
    S.DONE: frozenset(),
    S.ABORTED: frozenset(),
}
for _state in State:
    if _state not in (S.DONE, S.ABORTED):
        TRANSITIONS[_state] = TRANSITIONS[_state] | {S.DONE, S.ABORTED}


class IllegalTransition(RuntimeError):
    """A transition not in :data:`TRANSITIONS` was requested."""


@dataclass(frozen=True)
class Transition:
    """One logged transition; ``time_s`` on the daemon's clock."""

    time_s: float
    source: State
    target: State
    reason: str


class Mission:
    """The current state, the state a HOVER interrupted, and the transition history."""

    def __init__(self, time_s: float = 0.0):
        self.state = S.CONNECTING
        self.resume_state: State | None = None
        self.history: list[Transition] = [Transition(time_s, S.CONNECTING, S.CONNECTING, "start")]

    @property
    def finished(self) -> bool:
        return self.state in (S.DONE, S.ABORTED)

    def can(self, target: State) -> bool:
        return target in TRANSITIONS[self.state]

    def to(self, target: State, reason: str, time_s: float) -> Transition:
        """Move to ``target``; log and record it. Raises IllegalTransition if not allowed."""
        if not self.can(target):
            raise IllegalTransition(f"mission: {self.state.value} -> {target.value} is not allowed ({reason})")
        if target in (S.HOVER, S.LINK_LOST) and self.state in _RESUMABLE:
            self.resume_state = self.state
        step = Transition(float(time_s), self.state, target, reason)
        log.info("mission %s -> %s: %s", self.state.value, target.value, reason)
        self.state = target
        self.history.append(step)
        return step

    def resume(self, reason: str, time_s: float) -> Transition:
        """Leave HOVER for the state it interrupted (CAPTURING if unknown)."""
        if self.state is not S.HOVER:
            raise IllegalTransition(f"mission: resume from {self.state.value}, not hover")
        target = self.resume_state or S.CAPTURING
        self.resume_state = None
        return self.to(target, reason, time_s)

    @property
    def outcome(self) -> str:
        """One word for how the mission ended: the state DONE was reached from.

        "completed" (from FINISHING), "failsafe" (FAILSAFE_ACTION), "pilot_takeover", "link_lost",
        "stopped" (a stop request from elsewhere), "aborted"; while running, the current state's name.
        """
        if self.state is S.ABORTED:
            return "aborted"
        if self.state is not S.DONE:
            return self.state.value
        last = self.history[-1].source
        return {S.FINISHING: "completed", S.FAILSAFE_ACTION: "failsafe", S.PILOT_TAKEOVER: "pilot_takeover",
                S.LINK_LOST: "link_lost"}.get(last, "stopped")
