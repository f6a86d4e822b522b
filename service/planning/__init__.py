"""Next-best-view planning (paper section 3.2): forecast, exact Hessian, uncertainty scores, policies.

See docs/planning.md. The modules: :mod:`~service.planning.forecast` (future poses),
:mod:`~service.planning.hessian` (exact analytic Hessian of the fusion energy),
:mod:`~service.planning.uncertainty` (reference and fast candidate scores),
:mod:`~service.planning.policy` (the policies and their interface),
:mod:`~service.planning.planner` (one decision: forecast + scores).
"""

from service.planning.forecast import ForecastSettings, forecast_poses
from service.planning.planner import PlannerSettings, forecast_window, last_frames, score_decision
from service.planning.policy import (
    POLICY_NAMES,
    Candidates,
    DecisionContext,
    NoValidCandidate,
    Policy,
    bearing_around,
    make_policy,
)
from service.planning.uncertainty import (
    BLOCKS,
    SCORES,
    CandidateScores,
    PlannedViews,
    PlanningWindow,
    UncertaintySettings,
    middle_frame_index,
    planning_window,
    score_candidates,
    score_candidates_reference,
    visible_candidates,
)
