"""Fast candidate scores equal the torch-autograd reference (1e-6 relative), for every block and score."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import CameraPose
from service.fusion.energy import EnergyWeights
from service.planning.uncertainty import (
    BLOCKS,
    SCORES,
    UncertaintySettings,
    reference_hessians,
    score_candidates,
    score_candidates_reference,
    scores_from_hessians,
    visible_candidates,
)
from tests.support.planning import random_state


def _rel(a, b) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_equals_reference_all_blocks_and_scores(seed):
    window, cams = random_state(seed, k=2, m=1, num_candidates=3)
    base = UncertaintySettings()
    hessians = reference_hessians(window, cams, base)  # once per seed; every setting below scores them
    visible = visible_candidates(window, cams)
    for block in BLOCKS:
        for score in SCORES:
            settings = UncertaintySettings(block=block, score=score)
            ref = scores_from_hessians(hessians, window, visible, settings)
            fast = score_candidates(window, cams, settings)
            assert np.all(np.isfinite(fast.scores))
            assert _rel(fast.scores, ref.scores) <= 1e-6, (block, score)
            assert int(np.argmin(fast.scores)) == int(np.argmin(ref.scores)), (block, score)
            assert np.array_equal(fast.visible, ref.visible)
            assert not fast.regularised.any()


def test_reference_function_matches_fast_with_m2_and_order2():
    window, cams = random_state(7, k=2, m=2, num_candidates=3)
    settings = UncertaintySettings(weights=EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=2), block="middle")
    ref = score_candidates_reference(window, cams, settings)
    fast = score_candidates(window, cams, settings)
    assert _rel(fast.scores, ref.scores) <= 1e-6
    assert np.allclose(fast.condition_estimate, ref.condition_estimate, rtol=1e-6)


@pytest.mark.parametrize(("k", "m", "order"), [(2, 3, 1), (3, 2, 1), (2, 2, 2)])
def test_fast_equals_reference_several_future_frames(k, m, order):
    """Frame-by-frame path (order 1: M > 1, middle frame past or future) and dense Schur path (order 2), every block x score."""
    window, cams = random_state(10 + k + m + order, k=k, m=m, num_candidates=3)
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order)
    hessians = reference_hessians(window, cams, UncertaintySettings(weights=weights))
    visible = visible_candidates(window, cams)
    for block in BLOCKS:
        for score in SCORES:
            settings = UncertaintySettings(weights=weights, block=block, score=score)
            ref = scores_from_hessians(hessians, window, visible, settings)
            fast = score_candidates(window, cams, settings)
            assert _rel(fast.scores, ref.scores) <= 1e-6, (block, score)
            assert int(np.argmin(fast.scores)) == int(np.argmin(ref.scores)), (block, score)
            assert np.allclose(fast.condition_estimate, ref.condition_estimate, rtol=1e-6), (block, score)
            assert not fast.regularised.any()


@pytest.mark.parametrize(("k", "m", "order"), [(2, 1, 1), (3, 3, 1), (2, 2, 2)])
def test_fast_equals_reference_with_the_ground_term(k, m, order):
    """The ground contact on every frame (observed and forecast): both paths agree, and it lowers every score."""
    from core.skeleton import L_ANKLE, R_ANKLE

    window, cams = random_state(30 + k + m + order, k=k, m=m, num_candidates=3)
    target = float(np.max(window.poses_m[:, [R_ANKLE, L_ANKLE], 2], axis=1).mean())  # near every frame's lower ankle
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order, ground=0.3, ground_huber_m=1.0)
    settings = UncertaintySettings(weights=weights, contact_d_m=target)
    ref = score_candidates_reference(window, cams, settings)
    fast = score_candidates(window, cams, settings)
    assert _rel(fast.scores, ref.scores) <= 1e-6
    without = score_candidates(window, cams, UncertaintySettings(weights=weights))
    assert np.all(fast.scores < without.scores)


def test_candidate_blocks_equal_the_hessian_modules():
    """The fused per-candidate projection blocks equal projection_gauss_newton_blocks with the virtual visibility."""
    from core.camera import in_front, in_image, project
    from service.fusion.energy import term_scales
    from service.planning.hessian import projection_gauss_newton_blocks
    from service.planning.uncertainty import candidate_projection_blocks

    window, cams = random_state(11, k=2, m=2, num_candidates=5)
    settings = UncertaintySettings(visibility_margin_px=40.0)
    u, visible = candidate_projection_blocks(window, cams, settings)
    future = np.broadcast_to(window.poses_m[window.future_frames], (5, 2, 15, 3))
    expected_visible = in_front(future, cams) & in_image(project(future, cams, window.data.intrinsics), window.data.intrinsics, 40.0)
    a_p = term_scales(settings.weights, window.num_frames).projection
    expected = projection_gauss_newton_blocks(future, cams, window.data.intrinsics, expected_visible.astype(float), a_p)
    assert np.array_equal(visible, expected_visible)
    assert np.allclose(u, expected, rtol=1e-12, atol=1e-15 * np.abs(expected).max())


@pytest.mark.slow
def test_fast_equals_reference_flight_size():
    window, cams = random_state(3, k=6, m=3, num_candidates=3)
    for block in BLOCKS:
        settings = UncertaintySettings(block=block)
        ref = score_candidates_reference(window, cams, settings)
        assert _rel(score_candidates(window, cams, settings).scores, ref.scores) <= 1e-6


def test_opposite_view_is_more_informative_than_same_view():
    """A view orthogonal to the past ones constrains depth: lower trace than repeating the last view."""
    window, _ = random_state(4, k=2, m=1, num_candidates=4)
    last = window.data.camera[window.num_past - 1]
    pelvis = window.poses_m[window.num_past, 14]
    d = last.position_m - pelvis
    orth = pelvis + np.array([-d[1], d[0], d[2]])
    from core.camera import camera_looking_at

    cams = camera_looking_at(np.stack([pelvis + d, orth]), np.stack([pelvis, pelvis]))
    scores = score_candidates(window, CameraPose(cams.position_m, cams.rotation)).scores
    assert scores[1] < scores[0]


def test_singular_hessian_gives_finite_flagged_result():
    """No measurement, no lift, no bones: only smoothness -> singular; the result stays finite."""
    window, cams = random_state(5, k=2, m=1, num_candidates=3)
    data = window.data.replace(confidence=np.zeros_like(window.data.confidence), lift_confidence=np.zeros_like(window.data.lift_confidence))
    from service.planning.uncertainty import PlanningWindow

    bare = PlanningWindow.from_data(data, window.poses_m, 1)
    settings = UncertaintySettings(weights=EnergyWeights(0.0, 0.0, 1.0, 0.0))
    for score in SCORES:
        s = UncertaintySettings(weights=settings.weights, score=score)
        fast = score_candidates(bare, cams, s)
        ref = score_candidates_reference(bare, cams, s)
        assert np.all(np.isfinite(fast.scores)) and np.all(np.isfinite(ref.scores))
        assert np.all(fast.condition_estimate > 1e6) and np.all(ref.condition_estimate > 1e6)
        normal = score_candidates(window, cams, UncertaintySettings(score=score)).scores
        assert np.all(fast.scores > normal.max() + (10.0 if score == "logdet" else 1e3 * abs(normal.max())))


def test_indefinite_hessian_is_clamped_and_flagged_identically():
    """Bones squeezed far below their length make the bone Hessian indefinite: both scorers flag it and agree."""
    window, cams = random_state(6, k=2, m=1, num_candidates=3)
    data = window.data.replace(bone_lengths_m=window.data.bone_lengths_m * 30.0)
    from service.planning.uncertainty import PlanningWindow

    squeezed = PlanningWindow.from_data(data, window.poses_m, 1)
    fast = score_candidates(squeezed, cams)
    ref = score_candidates_reference(squeezed, cams)
    assert fast.regularised.all() and ref.regularised.all()
    assert np.all(np.isfinite(fast.scores))
    assert _rel(fast.scores, ref.scores) <= 1e-6


def test_a_compressed_bone_loses_its_negative_curvature_first_and_stays_on_the_fast_path():
    """The squeezed window of the test above: both scorers leave the compressed bones' curvature out (the Hessian is
    then positive definite, no eigenvalue clamp), and their scores are those of that Hessian, computed here apart."""
    from service.fusion.energy import term_scales
    from service.planning import hessian as hz
    from service.planning.uncertainty import PlanningWindow, _block_slice, _scalar

    window, cams = random_state(6, k=2, m=1, num_candidates=3)
    squeezed = PlanningWindow.from_data(window.data.replace(bone_lengths_m=window.data.bone_lengths_m * 30.0), window.poses_m, 1)
    settings = UncertaintySettings(block="middle")
    hessians = reference_hessians(squeezed, cams, settings)
    scale = term_scales(settings.weights, squeezed.num_frames, frame_interval_s=squeezed.frame_interval_s).bone
    compression = hz.assemble_dense(hz.bone_compression_blocks(squeezed.poses_m, squeezed.past.bone_lengths_m, scale),
                                    np.zeros((squeezed.num_frames,) * 2))
    assert np.linalg.eigvalsh(compression).max() <= 1e-12  # only negative curvature is taken away
    fixed = hessians - compression + settings.tikhonov_eps * np.eye(compression.shape[0])
    assert np.all(np.linalg.eigvalsh(hessians)[:, 0] < 0) and np.all(np.linalg.eigvalsh(fixed)[:, 0] > 0)
    sl = _block_slice(squeezed, "middle")
    expected = np.array([_scalar(np.linalg.inv(h)[sl, sl], "trace") for h in fixed])
    fast = score_candidates(squeezed, cams, settings)
    ref = score_candidates_reference(squeezed, cams, settings)
    assert fast.regularised.all() and ref.regularised.all()
    assert _rel(fast.scores, expected) <= 1e-6 and _rel(ref.scores, expected) <= 1e-6


def test_the_bone_term_without_its_compression_is_positive_semidefinite():
    from service.planning import hessian as hz

    rng = np.random.default_rng(3)
    poses = rng.normal(0.0, 0.5, (4, 15, 3))
    lengths = rng.uniform(0.1, 1.5, 14)  # some bones compressed, some stretched
    exact = hz.bone_hessian_blocks(poses, lengths, 0.7)
    compression = hz.bone_compression_blocks(poses, lengths, 0.7)
    assert np.linalg.eigvalsh(exact).min() < -1e-3  # the exact term is indefinite here
    assert np.linalg.eigvalsh(exact - compression).min() >= -1e-10
    stretched = hz.bone_compression_blocks(poses, np.full(14, 1e-3), 0.7)  # every bone longer than its length
    assert not stretched.any()


def test_what_stays_indefinite_is_clamped_identically(monkeypatch):
    """With nothing to take away (compression patched to zero) the saddle-free clamp is the remedy of both scorers."""
    from service.planning import hessian as hz
    from service.planning.uncertainty import PlanningWindow

    monkeypatch.setattr(hz, "bone_compression_blocks", lambda poses, lengths, scale: np.zeros((len(poses), 45, 45)))
    window, cams = random_state(6, k=2, m=1, num_candidates=3)
    squeezed = PlanningWindow.from_data(window.data.replace(bone_lengths_m=window.data.bone_lengths_m * 30.0), window.poses_m, 1)
    fast = score_candidates(squeezed, cams)
    ref = score_candidates_reference(squeezed, cams)
    assert fast.regularised.all() and ref.regularised.all() and np.all(np.isfinite(fast.scores))
    assert _rel(fast.scores, ref.scores) <= 1e-6


def test_bad_camera_batch_is_rejected():
    window, cams = random_state(8, k=2, m=2, num_candidates=3)
    with pytest.raises(ValueError, match="cameras"):
        score_candidates(window, cams[:, 0])


def test_settings_validation():
    with pytest.raises(ValueError, match="block"):
        UncertaintySettings(block="nope")
    with pytest.raises(ValueError, match="score"):
        UncertaintySettings(score="nope")
    with pytest.raises(ValueError, match="tikhonov_eps"):
        UncertaintySettings(tikhonov_eps=0.0)


def test_the_whole_window_is_built_on_demand_and_round_trips():
    """The fast scorer reads the observed frames; ``data`` (k + M frames) is what the reference and tests see."""
    from core.observation import InputError
    from service.planning.uncertainty import PlanningWindow

    window, _ = random_state(9, k=2, m=2, num_candidates=1)
    data = window.data
    assert data.num_frames == 4 and np.array_equal(data.observed, [True, True, False, False])
    assert np.array_equal(data.camera.position_m[2:], np.stack([window.past.camera.position_m[-1]] * 2))
    assert np.array_equal(data.times_s[2:], window.future_times_s) and not data.confidence[2:].any()
    again = PlanningWindow.from_data(data, window.poses_m, 2)
    assert again.data is data and again.num_past == 2 and np.array_equal(again.past.keypoints_px, window.past.keypoints_px)
    with pytest.raises(InputError, match="num_future"):
        PlanningWindow.from_data(data, window.poses_m, 4)
    with pytest.raises(InputError, match="poses_m"):
        PlanningWindow(window.past, window.poses_m[:3], window.future_times_s)


@pytest.mark.parametrize("order", [1, 2])
def test_fast_equals_reference_over_uneven_frame_steps(order):
    """A dropped past frame: both paths take the divided differences, and the scores agree."""
    from dataclasses import replace

    window, cams = random_state(21 + order, k=3, m=2, num_candidates=3)
    t0 = float(window.past.times_s[0])
    uneven = replace(window, past=window.past.replace(times_s=t0 + np.array([0.0, 0.4, 0.6])),
                     future_times_s=t0 + np.array([0.8, 1.0]))
    weights = EnergyWeights(1e-3, 0.1, 1.0, 1.0, smoothness_order=order)
    for block in BLOCKS:
        settings = UncertaintySettings(weights=weights, block=block)
        ref = score_candidates_reference(uneven, cams, settings)
        fast = score_candidates(uneven, cams, settings)
        assert _rel(fast.scores, ref.scores) <= 1e-6, block
    even = score_candidates(window, cams, UncertaintySettings(weights=weights))
    assert not np.allclose(even.scores, score_candidates(uneven, cams, UncertaintySettings(weights=weights)).scores)
