"""The team decision Hessian (issue 20): other members' planned views folded into every candidate's Hessian.

Ours (shared blocks with the planned views + the candidate's projection blocks) equals torch
autograd of the decision energy with all the virtual views; the fast scores equal the reference
ones; without planned views the scores are today's exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import CameraPose, Intrinsics, camera_looking_at
from core.observation import InputError
from core.skeleton import PELVIS
from service.fusion.energy import EnergyWeights
from service.fusion.window import ExtraViews, with_virtual_views
from service.planning import hessian as hz
from service.planning.planner import PlannerSettings, score_decision
from service.planning.uncertainty import (
    BLOCKS,
    SCORES,
    PlannedViews,
    UncertaintySettings,
    candidate_projection_blocks,
    planning_window,
    reference_hessians,
    score_candidates,
    scores_from_hessians,
    shared_frame_blocks,
    visible_candidates,
)
from tests.support.planning import random_state

WIDE = Intrinsics(width_px=1280, height_px=720, focal_px=640.0)
DEFAULT = Intrinsics()


def _rel(a, b) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def _planned(window, bearings_rad, intrinsics=(DEFAULT, WIDE), away: bool = False) -> PlannedViews:
    """Members at ``bearings_rad`` from the forecast pelvis, 7 m out, each looking at it over the M future frames;
    ``away``: the last member's camera turned around (its views see nothing, so they bring only the virtual lift)."""
    future = window.poses_m[window.num_past :, PELVIS]
    b = np.asarray(bearings_rad)
    offsets = 7.0 * np.stack([np.cos(b), np.sin(b), np.full(b.shape, -0.2)], -1)
    positions = future[None] + offsets[:, None, :]
    cams = camera_looking_at(positions, np.broadcast_to(future[None], positions.shape))
    if away:
        rot = np.array(cams.rotation)
        rot[-1] = rot[-1] @ np.diag([-1.0, 1.0, -1.0])
        cams = CameraPose(cams.position_m, rot)
    return PlannedViews.from_plans(cams, intrinsics[: len(b)])


def _with_past_views(window, seed: int):
    """The window with two other members' real (noisy) observations of its past frames as extra views."""
    rng = np.random.default_rng(seed)
    k = window.num_past
    past = window.past
    cams = camera_looking_at(window.poses_m[:k, PELVIS] + np.array([0.0, 7.0, -1.0]), window.poses_m[:k, PELVIS])
    virtual = with_virtual_views(past, window.poses_m[:k], np.arange(k), cams, WIDE)
    views = virtual.extra_views
    noisy = ExtraViews(
        views.keypoints_px + rng.normal(0.0, 3.0, views.keypoints_px.shape), rng.uniform(0.5, 1.0, views.confidence.shape),
        views.lift_world_m + rng.normal(0.0, 0.05, views.lift_world_m.shape), np.ones(views.confidence.shape),
        views.camera, views.slot, views.intrinsics,
    )
    return planning_window(past.with_extra_views(noisy), window.poses_m[:k], window.poses_m[k:], window.future_times_s)


def _ours(window, cams, settings, planned) -> np.ndarray:
    """Our dense Hessian per candidate (C, n, n): shared blocks (planned views included) + the candidate's projection blocks."""
    blocks, coupling = shared_frame_blocks(window, settings, planned)
    u, _ = candidate_projection_blocks(window, cams, settings)
    m = window.num_future
    out = []
    for c in range(u.shape[0]):
        b = blocks.copy()
        hz.add_view_blocks(b, u[c], window.num_past + np.arange(m))
        out.append(hz.assemble_dense(b, coupling))
    return np.stack(out)


CASES = [(2, 1, 1, False), (3, 3, 1, True), (2, 2, 2, False), (3, 2, 2, True)]
CASE_IDS = ["k2-m1-order1", "k3-m3-order1-past-views", "k2-m2-order2", "k3-m2-order2-past-views"]


@pytest.mark.parametrize(("k", "m", "order", "past_views"), CASES, ids=CASE_IDS)
def test_team_hessian_matches_autograd(k, m, order, past_views):
    window, cams = random_state(20 + k + m + order, k=k, m=m, num_candidates=3)
    if past_views:
        window = _with_past_views(window, seed=k + m)
    planned = _planned(window, [0.7, 2.6], away=past_views)
    settings = UncertaintySettings(weights=EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order))
    autograd = reference_hessians(window, cams, settings, planned)
    ours = _ours(window, cams, settings, planned)
    np.testing.assert_allclose(ours, autograd, rtol=0, atol=1e-10 * np.abs(autograd).max())
    alone = reference_hessians(window, cams, settings)
    assert np.abs(autograd - alone).max() > 1e-3 * np.abs(alone).max()  # the team's views do count


@pytest.mark.parametrize(("k", "m", "order", "past_views"), CASES, ids=CASE_IDS)
def test_fast_team_scores_equal_the_reference_for_every_block_and_score(k, m, order, past_views):
    window, cams = random_state(30 + k + m + order, k=k, m=m, num_candidates=3)
    if past_views:
        window = _with_past_views(window, seed=k + m)
    planned = _planned(window, [1.1, 3.0], away=not past_views)
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order)
    hessians = reference_hessians(window, cams, UncertaintySettings(weights=weights), planned)
    visible = visible_candidates(window, cams)
    for block in BLOCKS:
        for score in SCORES:
            settings = UncertaintySettings(weights=weights, block=block, score=score)
            ref = scores_from_hessians(hessians, window, visible, settings)
            fast = score_candidates(window, cams, settings, planned)
            assert _rel(fast.scores, ref.scores) <= 1e-6, (block, score)
            assert np.array_equal(fast.visible, visible) and not fast.regularised.any()


def test_the_team_scores_with_the_ground_term_equal_the_reference():
    window, cams = random_state(41, k=3, m=2, num_candidates=3)
    planned = _planned(window, [0.4])
    settings = UncertaintySettings(weights=EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=1, ground=0.5), contact_d_m=-0.1)
    hessians = reference_hessians(window, cams, settings, planned)
    ref = scores_from_hessians(hessians, window, visible_candidates(window, cams), settings)
    assert _rel(score_candidates(window, cams, settings, planned).scores, ref.scores) <= 1e-6


def test_other_views_make_every_candidate_more_certain():
    window, cams = random_state(5, k=3, m=3, num_candidates=5)
    alone = score_candidates(window, cams)
    team = score_candidates(window, cams, planned_views=_planned(window, [0.3, 2.2]))
    assert np.all(team.scores < alone.scores)


def test_without_planned_views_the_scores_are_todays():
    window, cams = random_state(6, k=3, m=2, num_candidates=4)
    none = PlannedViews(CameraPose(np.zeros((0, 3)), np.zeros((0, 3, 3))), np.zeros(0, dtype=int))
    for block in BLOCKS:
        for score in SCORES:
            settings = UncertaintySettings(block=block, score=score)
            today = score_candidates(window, cams, settings)
            for other in (score_candidates(window, cams, settings, None), score_candidates(window, cams, settings, none)):
                for name in ("scores", "visible", "regularised", "condition_estimate"):
                    assert np.array_equal(getattr(today, name), getattr(other, name)), (block, score, name)
    blocks, _ = shared_frame_blocks(window, UncertaintySettings())
    assert np.array_equal(blocks, shared_frame_blocks(window, UncertaintySettings(), none)[0])


def test_the_planner_passes_the_planned_views_on():
    window, cams = random_state(8, k=2, m=1, num_candidates=3)
    planned = _planned(window, [1.5])
    settings = PlannerSettings()
    fast = score_decision(window, cams, settings, planned_views=planned)
    ref = score_decision(window, cams, settings, reference=True, planned_views=planned)
    assert _rel(fast.scores, ref.scores) <= 1e-6
    assert np.array_equal(score_decision(window, cams, settings).scores, score_candidates(window, cams, settings.uncertainty).scores)


def test_planned_views_from_plans_and_bad_input():
    window, _ = random_state(9, k=2, m=3, num_candidates=2)
    planned = _planned(window, [0.0, 1.0])
    np.testing.assert_array_equal(planned.frame, [0, 1, 2, 0, 1, 2])
    assert planned.intrinsics == (Intrinsics(),) * 3 + (WIDE,) * 3 and planned.num_views == 6
    cams = planned.camera
    with pytest.raises(InputError, match="planned_views.frame"):
        score_candidates(window, _cands(window), planned_views=PlannedViews(cams[:1], [3]))
    with pytest.raises(InputError, match="planned_views.frame"):
        PlannedViews(cams[:2], [0.5, 1])
    with pytest.raises(InputError, match="planned_views.camera"):
        PlannedViews(CameraPose(np.zeros(3), np.eye(3)), [0])
    with pytest.raises(InputError, match="planned_views.intrinsics"):
        PlannedViews(cams[:2], [0, 1], (Intrinsics(),) * 3)
    with pytest.raises(InputError, match="planned_views"):
        score_candidates(window, _cands(window), planned_views="plans")


def _cands(window):
    future = window.poses_m[window.num_past :, PELVIS]
    positions = future[None] + np.array([7.0, 0.0, -1.0])
    return camera_looking_at(positions, np.broadcast_to(future[None], positions.shape))
