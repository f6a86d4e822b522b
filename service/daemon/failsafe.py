"""Failsafe decisions, pure: from the ages of the daemon's inputs and the vehicle's mode to one verdict.

Rules, checked in this order each control tick (``FailsafeMonitor.assess``):

1. Link: no telemetry for ``link_timeout_s`` -> LINK_LOST (log, keep reconnecting).
2. Pilot: PX4's flight mode left OFFBOARD while the daemon was streaming and did not ask
   for it -> PILOT_TAKEOVER (stop commanding; never fight the pilot or PX4's own failsafe).
3. Subject: no usable observation for ``observation_action_s`` (T2) -> ACTION (the configured
   hold / land / return); for ``observation_hover_s`` (T1) -> HOVER.
4. Planner: its last output older than ``plan_action_s`` -> ACTION; older than ``plan_hover_s``
   (or the last cycle raised) -> HOVER.

Otherwise OK. Times are seconds on the daemon's clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Verdict(enum.Enum):
    OK = "ok"
    HOVER = "hover"
    ACTION = "action"
    PILOT_TAKEOVER = "pilot_takeover"
    LINK_LOST = "link_lost"


@dataclass(frozen=True)
class FailsafeLimits:
    """Thresholds in seconds; ``action`` is "hold", "land" or "return"; ``reacquire``: while hovering for a
    lost subject, a fixed camera flies back to a viewpoint that frames it, every joint ``reacquire_margin_px``
    inside the image (:mod:`service.daemon.reacquire`)."""

    observation_hover_s: float = 1.0
    observation_action_s: float = 5.0
    plan_hover_s: float = 1.0
    plan_action_s: float = 5.0
    link_timeout_s: float = 1.5
    action: str = "land"
    reacquire: bool = True
    reacquire_margin_px: float = 40.0

    def __post_init__(self) -> None:
        if not 0 < self.observation_hover_s < self.observation_action_s:
            raise ValueError("failsafe: need 0 < observation_hover_s < observation_action_s")
        if not 0 < self.plan_hover_s < self.plan_action_s:
            raise ValueError("failsafe: need 0 < plan_hover_s < plan_action_s")
        if self.link_timeout_s <= 0:
            raise ValueError("failsafe: link_timeout_s must be positive")
        if self.action not in ("hold", "land", "return"):
            raise ValueError(f"failsafe: action must be hold, land or return, got {self.action!r}")
        if not isinstance(self.reacquire, bool):
            raise ValueError(f"failsafe: reacquire must be true or false, got {self.reacquire!r}")
        if not 0 <= self.reacquire_margin_px < 200:
            raise ValueError(f"failsafe: reacquire_margin_px must lie in [0, 200) pixels, got {self.reacquire_margin_px!r}")


@dataclass(frozen=True)
class Assessment:
    verdict: Verdict
    reason: str
    subject_lost: bool = False
    """HOVER because no frame showed the subject for T1 (a fixed camera may fly to see it again)."""


@dataclass(frozen=True)
class Inputs:
    """What the monitor looks at, on the daemon's clock (seconds); None = never happened."""

    now_s: float
    last_telemetry_s: float | None
    flight_mode: str
    streaming_offboard: bool
    mode_change_requested: bool
    last_observation_s: float | None
    last_plan_s: float | None
    planner_failed: bool = False
    watch_observations: bool = True
    watch_planner: bool = True


class FailsafeMonitor:
    """Applies :class:`FailsafeLimits` to :class:`Inputs`; stateless, so the lockstep loop can call it as is."""

    def __init__(self, limits: FailsafeLimits):
        self.limits = limits

    def assess(self, x: Inputs) -> Assessment:
        lim = self.limits
        if x.last_telemetry_s is None or x.now_s - x.last_telemetry_s > lim.link_timeout_s:
            age = "never" if x.last_telemetry_s is None else f"{x.now_s - x.last_telemetry_s:.2f} s ago"
            return Assessment(Verdict.LINK_LOST, f"no vehicle telemetry (last {age})")
        if x.streaming_offboard and x.flight_mode != "OFFBOARD" and not x.mode_change_requested:
            return Assessment(Verdict.PILOT_TAKEOVER, f"PX4 left offboard on its own (mode {x.flight_mode})")
        if x.watch_observations:
            age = _age(x.now_s, x.last_observation_s)
            if age > lim.observation_action_s:
                return Assessment(Verdict.ACTION, f"no observation of the subject for {_fmt(age)} (T2 {lim.observation_action_s} s)")
            if age > lim.observation_hover_s:
                return Assessment(Verdict.HOVER, f"no observation of the subject for {_fmt(age)} (T1 {lim.observation_hover_s} s)",
                                  subject_lost=True)
        if x.watch_planner:
            age = _age(x.now_s, x.last_plan_s)
            if age > lim.plan_action_s:
                return Assessment(Verdict.ACTION, f"no planner output for {_fmt(age)}")
            if x.planner_failed:
                return Assessment(Verdict.HOVER, "the planner raised an exception")
            if age > lim.plan_hover_s:
                return Assessment(Verdict.HOVER, f"planner output is {_fmt(age)} old")
        return Assessment(Verdict.OK, "")


def _age(now_s: float, then_s: float | None) -> float:
    return float("inf") if then_s is None else now_s - then_s


def _fmt(age_s: float) -> str:
    return "ever" if age_s == float("inf") else f"{age_s:.2f} s"
