"""Occlusion in the decision: a joint an obstacle hides from a candidate's camera gives it no information."""

from __future__ import annotations

import dataclasses

import numpy as np

from core.scene import Scene
from core.skeleton import PELVIS
from service.planning.uncertainty import UncertaintySettings, candidate_projection_blocks, score_candidates
from tests.support.planning import random_state


def _tree_before_candidate(window, cameras, c: int) -> Scene:
    """A thin tree half-way between candidate ``c``'s first camera and the forecast pelvis, hiding part of the body."""
    pelvis = window.poses_m[window.num_past, PELVIS]
    mid = 0.5 * (cameras.position_m[c, 0] + pelvis)
    return Scene(cylinders=[[mid[0], mid[1], 0.12, 8.0]], ground_d_m=0.5)


def test_the_hidden_joints_blocks_are_zero_and_every_other_block_is_unchanged():
    window, cameras = random_state(0, 4, 2, 8)
    tree = _tree_before_candidate(window, cameras, 0)
    settings = UncertaintySettings()
    u_open, visible_open = candidate_projection_blocks(window, cameras, settings)
    u_hidden, visible_hidden = candidate_projection_blocks(window, cameras, dataclasses.replace(settings, occluders=tree))
    future = window.poses_m[window.num_past:]
    blocked = tree.sight_blocked(cameras.position_m[..., None, :], future[None])  # (C, M, 15)
    assert 0 < blocked[0].sum() < blocked[0].size
    # The Hessian of the occluded candidate is that of the candidate without those joints: their blocks are zero.
    assert np.array_equal(u_hidden, np.where(blocked[..., None, None], 0.0, u_open))
    assert np.array_equal(visible_hidden, visible_open)  # still in frame: the candidate stays valid


def test_an_occluded_candidate_scores_worse_and_the_others_score_the_same():
    window, cameras = random_state(1, 4, 2, 8)
    tree = _tree_before_candidate(window, cameras, 3)
    open_scores = score_candidates(window, cameras, UncertaintySettings()).scores
    hidden_scores = score_candidates(window, cameras, UncertaintySettings(occluders=tree)).scores
    future = window.poses_m[window.num_past:]
    blocked = tree.sight_blocked(cameras.position_m[..., None, :], future[None]).any(axis=(1, 2))
    assert blocked[3]
    assert hidden_scores[3] > open_scores[3]
    assert np.array_equal(hidden_scores[~blocked], open_scores[~blocked])
    assert np.array_equal(score_candidates(window, cameras, UncertaintySettings(occluders=Scene())).scores, open_scores)
