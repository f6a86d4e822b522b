"""One planning decision: forecast the future poses, then score every candidate camera.

This is what the teleport experiment and the flight loop call between a fusion update and a
policy's choice. A decision takes the fuser's window (its last k observed frames are used),
forecasts M poses (:mod:`service.planning.forecast`) and scores the candidates' cameras with
the fast scorer (or the reference one, for tests and benchmarks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.camera import CameraPose
from service.fusion.energy import EnergyWeights
from service.fusion.window import WindowData
from core.observation import InputError
from service.planning.forecast import ForecastSettings, forecast_poses
from service.planning.uncertainty import (
    CandidateScores,
    PlannedViews,
    PlanningWindow,
    UncertaintySettings,
    planning_window,
    score_candidates,
    score_candidates_reference,
)


@dataclass(frozen=True)
class PlannerSettings:
    """Window sizes (k observed frames used, M forecast frames), forecast and uncertainty settings."""

    past_frames: int = 2
    future_frames: int = 1
    forecast: ForecastSettings = ForecastSettings()
    uncertainty: UncertaintySettings = field(default_factory=UncertaintySettings)

    def __post_init__(self) -> None:
        if self.past_frames < 1:
            raise ValueError(f"planner: past_frames must be >= 1, got {self.past_frames}")
        if self.future_frames < 1:
            raise ValueError(f"planner: future_frames must be >= 1, got {self.future_frames}")

    @classmethod
    def from_config(cls, cfg, past_frames: int, future_frames: int) -> "PlannerSettings":
        """From a :class:`config.Config`: ``[planning]``, ``[planning.forecast]``, ``fusion.decision_weights`` and
        ``fusion.normalisation``; the smoothness order of the decision energy is ``planning.decision_smoothness_order``."""
        fusion = cfg.section("fusion")
        planning = cfg.section("planning")
        weights = EnergyWeights.from_config(
            fusion["decision_weights"], fusion["normalisation"], int(planning["decision_smoothness_order"])
        )
        from service.fusion.ground import GroundSettings

        ground = GroundSettings.from_config(fusion["ground"])
        return cls(
            past_frames=past_frames,
            future_frames=future_frames,
            forecast=ForecastSettings.from_config(planning["forecast"]),
            uncertainty=UncertaintySettings.from_config(planning, weights, ground.ankle_d_m if ground.enabled else None),
        )


def last_frames(data: WindowData, poses_m, count: int) -> tuple[WindowData, np.ndarray]:
    """The last ``count`` observed frames of a window (data, poses (count, 15, 3)); future frames are dropped."""
    observed = np.flatnonzero(data.observed)
    if observed.size == 0:
        raise InputError("window: has no observed frame")
    last = int(observed[-1]) + 1
    first = max(0, last - count)
    sl = slice(first, last)
    sub = data if (first, last) == (0, data.num_frames) and data.num_anchor_frames == 0 else data.frames(sl)
    return sub, np.asarray(poses_m, dtype=float)[sl]


def forecast_window(data: WindowData, poses_m, settings: PlannerSettings) -> PlanningWindow:
    """The planning window: the last k observed frames of a fused window (data, MAP poses (F, 15, 3)) + the forecast."""
    past, past_poses = last_frames(data, poses_m, settings.past_frames)
    future = forecast_poses(past_poses, past.bone_lengths_m, settings.future_frames, settings.forecast)
    return planning_window(past, past_poses, future)


def score_decision(window: PlanningWindow, cameras: CameraPose, settings: PlannerSettings, reference: bool = False,
                   planned_views: PlannedViews | None = None) -> CandidateScores:
    """Scores of the candidate cameras (C, M) (or (C,) when M = 1) for a planning window, with the other
    members' ``planned_views`` (:class:`~service.planning.uncertainty.PlannedViews`; None: a lone drone)."""
    scorer = score_candidates_reference if reference else score_candidates
    return scorer(window, cameras, settings.uncertainty, planned_views)
