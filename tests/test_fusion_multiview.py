"""Multi-view fusion (issue 20): windows with other cameras' views, their energy, slot assignment, the fuser's intake.

Noise-free views fuse to the truth and agree with an independent DLT triangulation; the extra
views' residuals, Jacobians, normal equations and Hessian match finite differences and torch;
a window without extra views is today's window exactly; a second camera cuts the depth error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from core.camera import CameraPose, Intrinsics, project
from core.observation import InputError, Observation
from core.skeleton import NUM_JOINTS, PELVIS, bone_lengths
from service.fusion.energy import (
    EnergyWeights,
    energy,
    energy_terms,
    gradient,
    normal_equations,
    residuals_and_jacobian,
)
from service.fusion.fuser import FuserSettings, PoseFuser
from service.fusion.slots import assign_observations, assign_slots, default_max_offset_s
from service.fusion.solver import SolverOptions, solve_map
from service.fusion.torch_energy import energy_torch
from service.fusion.window import (
    ExtraViews,
    prepare_frame,
    window_from_observations,
    with_virtual_views,
)
from service.planning.hessian import energy_hessian
from sim_bridge.motion import load_motion
from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observations
from tests.support.fusion import fd_jacobian

EXACT = ObservationNoise(std_2d_px=0.0, std_3d_m=0.0)
TIGHT = SolverOptions(max_iterations=200, rel_tolerance=1e-14, step_tolerance_m=1e-10)
RATE_HZ = 5.0
WIDE = Intrinsics(width_px=1280, height_px=720, focal_px=640.0)
"""A second member's camera with other intrinsics: a team's cameras need not be alike."""


def _subject(num_frames: int, seed: int = 0, constant_velocity: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """True poses (T, 15, 3) of the walk and their times (T,); ``constant_velocity``: its first pose
    carried at 1.2 m/s north-east, so that every term of the energy is zero at the truth."""
    clip = load_motion("walk", rate_hz=RATE_HZ, num_frames=num_frames, seed=seed)
    joints = clip.joints_m
    if constant_velocity:
        velocity = np.array([1.0, 0.66, 0.0]) * clip.times_s[:, None]
        joints = joints[0] + velocity[:, None, :]
    return joints, clip.times_s


def _member_observations(joints, times, phase_rad, noise=EXACT, seed=0, intrinsics=None, radius_m=7.0, time_offset_s=0.0):
    """One member's observations of the subject: its camera circling the pelvis, starting at bearing ``phase_rad``."""
    intrinsics = Intrinsics() if intrinsics is None else intrinsics
    cams = orbit_cameras(joints[:, PELVIS], times, radius_m, 1.5, 0.3, phase_rad=phase_rad)
    return simulate_observations(joints, cams, intrinsics, noise, np.random.default_rng(seed), times + time_offset_s)


def _views(observations, slots, bones, lift_noise_std_m=0.0) -> ExtraViews:
    return ExtraViews.from_frames([prepare_frame(o, bones, lift_noise_std_m) for o in observations], slots)


def _team_window(joints, times, phases, intrinsics=None, future=0):
    """A window of the first member's observations with every other member's as extra views of the same frames."""
    bones = bone_lengths(joints[0])
    intrinsics = intrinsics or [Intrinsics()] * len(phases)
    members = [_member_observations(joints, times, p, intrinsics=i) for p, i in zip(phases, intrinsics)]
    others = [o for m in members[1:] for o in m]
    slots = np.tile(np.arange(len(times)), len(members) - 1)
    window = window_from_observations(members[0], bones, num_future=future, extra_views=_views(others, slots, bones))
    return window, members


def _dlt(members, frame: int) -> np.ndarray:
    """Linear (DLT) triangulation (15, 3) of one frame's joints from every member's 2D joints, independent of the energy."""
    rows = []
    for obs in (m[frame] for m in members):
        k, r, c = obs.intrinsics.matrix, obs.camera.rotation, obs.camera.position_m
        p = k @ np.hstack([r.T, -(r.T @ c)[:, None]])  # x ~ K R^T (X - C)
        u = obs.keypoints_px
        rows.append(np.stack([u[:, :1] * p[2] - p[0], u[:, 1:] * p[2] - p[1]], axis=1))  # (15, 2, 4)
    a = np.concatenate(rows, axis=1)  # (15, 2 V, 4)
    _, _, vt = np.linalg.svd(a)
    h = vt[:, -1]
    return h[:, :3] / h[:, 3:]


# --- noise-free views against triangulation --------------------------------------------------


@pytest.mark.parametrize("phases", [(0.0, 1.6), (0.0, 2.1, 4.2)], ids=["2-cameras", "3-cameras"])
@pytest.mark.parametrize("lift", [True, False], ids=["with-lift", "projection-only"])
def test_noise_free_views_fuse_to_the_truth_and_agree_with_triangulation(phases, lift):
    joints, times = _subject(5, constant_velocity=True)
    window, members = _team_window(joints, times, phases, intrinsics=[Intrinsics(), WIDE, Intrinsics()][: len(phases)])
    if not lift:  # the 2D joints alone: only several cameras fix the depth
        window = window.replace(lift_confidence=np.zeros_like(window.lift_confidence)).with_extra_views(
            dataclasses.replace(window.extra_views, lift_confidence=np.zeros_like(window.extra_views.lift_confidence)))
    start = joints + np.random.default_rng(4).normal(0.0, 0.05, joints.shape)
    fused = solve_map(window, EnergyWeights(), start, TIGHT)
    assert energy(joints, window, EnergyWeights()) < 1e-20  # every term is zero at the truth
    np.testing.assert_allclose(fused.poses_m, joints, atol=1e-4)
    for f in range(len(times)):
        triangulated = _dlt(members, f)
        np.testing.assert_allclose(triangulated, joints[f], atol=1e-6)
        np.testing.assert_allclose(fused.poses_m[f], triangulated, atol=1e-4)


def test_noise_free_moving_subject_without_smoothness_fuses_to_the_truth():
    """A walking subject (smoothness not zero at the truth): with the smoothness weight 0 each frame's views fix it exactly."""
    joints, times = _subject(4)
    window, members = _team_window(joints, times, (0.0, 1.9))
    weights = EnergyWeights(smoothness=0.0)
    fused = solve_map(window, weights, joints + np.random.default_rng(5).normal(0.0, 0.05, joints.shape), TIGHT)
    np.testing.assert_allclose(fused.poses_m, joints, atol=1e-4)
    np.testing.assert_allclose(fused.poses_m[2], _dlt(members, 2), atol=1e-4)


def test_the_fuser_fuses_other_members_views_to_the_truth():
    joints, times = _subject(8, constant_velocity=True)
    own = _member_observations(joints, times, 0.0)
    other = _member_observations(joints, times, 1.7, intrinsics=WIDE, time_offset_s=0.03)  # 30 ms off our frames
    settings = FuserSettings(past_frames=4, future_frames=1, solver=TIGHT, lift_noise_std_m=0.0)
    fuser = PoseFuser(bone_lengths(joints[0]), settings)
    for t in range(len(times)):
        fuser.add_views([other[t]])
        result = fuser.update(own[t])
        assert result.window.num_extra_views == min(t + 1, 4)
        assert np.array_equal(result.window.extra_views.slot, np.arange(min(t + 1, 4)))
    np.testing.assert_allclose(result.poses_m[: result.current_index + 1], joints[-4:], atol=1e-4)
    assert fuser.view_counts == {"pending": 4, "used": 4, "rejected": 0}


# --- the energy with extra views: derivatives, torch ------------------------------------------


@pytest.fixture(scope="module")
def noisy_team_window():
    """A 4 + 2 frame window of noisy observations, with 5 views of two other members (two in one slot,
    none in others, one of a member with other intrinsics) and random confidences with zeros."""
    joints, times = _subject(8, seed=3)
    bones = bone_lengths(joints[0])
    noise = ObservationNoise()
    own = _member_observations(joints, times, 0.0, noise=noise, seed=1)
    b = _member_observations(joints, times, 1.7, noise=noise, seed=2, intrinsics=WIDE)
    c = _member_observations(joints, times, 3.9, noise=noise, seed=3)
    data = window_from_observations(own[2:6], bones, num_future=2, lift_noise_std_m=0.05)
    rng = np.random.default_rng(7)
    views = _views([b[2], b[3], c[3], c[5], b[7]], [0, 1, 1, 3, 5], bones, 0.05)
    views = dataclasses.replace(
        views,
        confidence=rng.uniform(0, 1, views.confidence.shape) * (rng.uniform(size=views.confidence.shape) > 0.2),
        lift_confidence=rng.uniform(0, 1, views.confidence.shape) * (rng.uniform(size=views.confidence.shape) > 0.2),
    )
    data = data.with_extra_views(views)
    poses = joints[2:8] + rng.normal(0, 0.05, joints[2:8].shape)
    return data, poses


WEIGHT_CASES = [
    EnergyWeights(),
    EnergyWeights(smoothness_order=1, normalisation="coordinate"),
    EnergyWeights(projection=1e-3, lift=0.3, normalisation="sum"),
    EnergyWeights(projection_huber_px=3.0, lift_huber_m=0.04),
]
WEIGHT_IDS = ["default", "order1-coordinate", "sum", "huber"]


@pytest.mark.parametrize("weights", WEIGHT_CASES, ids=WEIGHT_IDS)
def test_extra_view_jacobian_matches_finite_differences(noisy_team_window, weights):
    data, poses = noisy_team_window
    r, jac = residuals_and_jacobian(poses, data, weights)
    assert r.shape[0] == residuals_and_jacobian(poses, data.with_extra_views(None), weights)[0].shape[0] + 5 * 75
    assert r @ r == pytest.approx(energy(poses, data, weights), rel=1e-12)
    jac_fd = fd_jacobian(lambda x: residuals_and_jacobian(x, data, weights)[0], poses)
    np.testing.assert_allclose(jac, jac_fd, atol=1e-7 * max(1.0, np.abs(jac).max()))


@pytest.mark.parametrize("weights", WEIGHT_CASES, ids=WEIGHT_IDS)
def test_numpy_energy_with_extra_views_equals_torch(noisy_team_window, weights):
    data, poses = noisy_team_window
    x = torch.tensor(poses, dtype=torch.float64, requires_grad=True)
    e_t = energy_torch(x, data, weights)
    e_t.backward()
    assert float(e_t.detach()) == pytest.approx(energy(poses, data, weights), rel=1e-12)
    np.testing.assert_allclose(gradient(poses, data, weights), x.grad.numpy(), rtol=1e-9, atol=1e-12)
    alone = energy_terms(poses, data.with_extra_views(None), weights)
    terms = energy_terms(poses, data, weights)
    assert terms.projection > alone.projection and terms.lift > alone.lift
    assert (terms.smoothness, terms.bone) == (alone.smoothness, alone.bone)  # the priors do not count the views


@pytest.mark.parametrize("weights", WEIGHT_CASES[:3], ids=WEIGHT_IDS[:3])
def test_extra_views_add_only_to_the_diagonal_blocks_of_the_normal_equations(noisy_team_window, weights):
    data, poses = noisy_team_window
    r, jac = residuals_and_jacobian(poses, data, weights)
    jtj = jac.T @ jac
    ne = normal_equations(poses, data, weights)
    n = data.num_frames
    blocks = np.stack([jtj[f * 45 : (f + 1) * 45, f * 45 : (f + 1) * 45] for f in range(n)])
    np.testing.assert_allclose(ne.jtj_diag, blocks, atol=1e-12 * np.abs(blocks).max())
    np.testing.assert_allclose(ne.jtr.reshape(-1), jac.T @ r, atol=1e-13)
    off = jtj.reshape(n, 45, n, 45) - np.einsum("fg,ij->figj", ne.frame_coupling, np.eye(45))
    off[np.arange(n), :, np.arange(n), :] = 0.0
    assert np.abs(off).max() < 1e-13
    np.testing.assert_array_equal(ne.frame_coupling, normal_equations(poses, data.with_extra_views(None), weights).frame_coupling)


@pytest.mark.parametrize("weights", WEIGHT_CASES[:3], ids=WEIGHT_IDS[:3])
def test_exact_hessian_with_extra_views_matches_autograd(noisy_team_window, weights):
    data, poses = noisy_team_window
    h_t = torch.autograd.functional.hessian(lambda x: energy_torch(x, data, weights), torch.tensor(poses, dtype=torch.float64))
    h_t = h_t.reshape(poses.size, poses.size).numpy()
    np.testing.assert_allclose(energy_hessian(poses, data, weights), h_t, atol=1e-9 * np.abs(h_t).max())


# --- no extra views: today's window, exactly --------------------------------------------------


def test_a_window_without_extra_views_is_todays(noisy_team_window):
    data, poses = noisy_team_window
    alone = data.with_extra_views(None)
    empty = _views([], [], data.bone_lengths_m)
    assert alone.extra_views is None and alone.num_extra_views == 0
    assert alone.with_extra_views(empty).extra_views is None  # O = 0 is stored as none
    assert alone.frames(slice(0, 3)).extra_views is None
    # Views that weigh nothing change nothing, bit for bit: they only ever add to today's sums.
    silent = data.with_extra_views(dataclasses.replace(
        data.extra_views, confidence=np.zeros_like(data.extra_views.confidence),
        lift_confidence=np.zeros_like(data.extra_views.lift_confidence)))
    for weights in WEIGHT_CASES:
        assert energy(poses, silent, weights) == energy(poses, alone, weights)
        a, b = normal_equations(poses, silent, weights, True), normal_equations(poses, alone, weights, True)
        for name in ("cost", "jtr", "jtj_diag", "frame_coupling"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        s_a, s_b = solve_map(silent, weights, poses), solve_map(alone, weights, poses)
        assert np.array_equal(s_a.poses_m, s_b.poses_m) and s_a.iterations == s_b.iterations


def test_a_fuser_that_hears_no_team_fuses_as_today():
    joints, times = _subject(12, seed=2)
    own = _member_observations(joints, times, 0.0, noise=ObservationNoise(), seed=2)
    far = _member_observations(joints, times, 2.0, noise=ObservationNoise(), seed=3, time_offset_s=0.09)
    bones = bone_lengths(joints[0])
    today, rejecting = PoseFuser(bones), PoseFuser(bones, FuserSettings(max_slot_offset_s=0.05))
    for t in range(len(times)):
        rejecting.add_views([far[t]])  # 90 ms off every frame: rejected by a 50 ms tolerance
        a, b = today.update(own[t]), rejecting.update(own[t])
        assert b.window.extra_views is None
        assert np.array_equal(a.poses_m, b.poses_m) and a.iterations == b.iterations and a.cost == b.cost
    assert rejecting.view_counts["used"] == 0 and rejecting.view_counts["rejected"] >= len(times) - 6


# --- why it matters ----------------------------------------------------------------------------


def _along_ray_error_m(fuser_views: bool, seed: int) -> float:
    """Mean |pelvis error along the own camera's ray| of the fused current frames of a noisy walk, metres."""
    joints, times = _subject(20, seed=seed)
    noise = ObservationNoise()
    own = _member_observations(joints, times, 0.0, noise=noise, seed=seed)
    other = _member_observations(joints, times, np.pi / 2, noise=noise, seed=seed + 100)
    fuser = PoseFuser(bone_lengths(joints[0]))
    errors = []
    for t in range(len(times)):
        if fuser_views:
            fuser.add_views([other[t]])
        result = fuser.update(own[t])
        if t >= 6:
            ray = joints[t, PELVIS] - own[t].camera.position_m
            error = result.current_pose_m[PELVIS] - joints[t, PELVIS]
            errors.append(abs(error @ ray) / np.linalg.norm(ray))
    return float(np.mean(errors))


def test_a_second_camera_cuts_the_depth_error():
    one = np.mean([_along_ray_error_m(False, seed) for seed in range(3)])
    two = np.mean([_along_ray_error_m(True, seed) for seed in range(3)])
    assert two < 0.5 * one, (one, two)


# --- slot assignment ---------------------------------------------------------------------------


def test_slots_are_the_nearest_frames_within_the_tolerance():
    frames = np.array([0.0, 0.2, 0.4, 0.6])
    got = assign_slots([0.01, 0.29, 0.31, 0.1, 0.62, -0.05, 0.75, -0.2], frames, 0.1)
    np.testing.assert_array_equal(got.slot, [0, 1, 2, 0, 3, 0, 3, 0])  # 0.1 ties to the earlier frame
    np.testing.assert_allclose(got.offset_s, [0.01, 0.09, -0.09, 0.1, 0.02, -0.05, 0.15, -0.2], atol=1e-12)
    np.testing.assert_array_equal(got.accepted, [True, True, True, True, True, True, False, False])
    assert got.num_rejected == 2
    np.testing.assert_array_equal(got.rejected_indices, [6, 7])
    assert assign_slots([0.3], frames, 0.0).num_rejected == 1
    assert default_max_offset_s(frames) == pytest.approx(0.1)


def test_slot_assignment_of_empty_inputs():
    none = assign_slots([], [0.0, 0.2], 0.1)
    assert none.slot.shape == (0,) and none.num_rejected == 0
    no_frames = assign_slots([0.0, 1.0], [], 0.1)
    assert no_frames.num_rejected == 2 and np.array_equal(no_frames.slot, [-1, -1])
    one = assign_slots([0.05, 0.5], [0.0], 0.1)
    np.testing.assert_array_equal(one.slot, [0, 0])
    np.testing.assert_array_equal(one.accepted, [True, False])
    empty = assign_observations([], [0.0], 0.1)
    assert empty.accepted == () and empty.rejected == () and empty.slots.shape == (0,)


def test_observations_are_split_into_accepted_with_slots_and_rejected():
    joints, times = _subject(4)
    obs = _member_observations(joints, times, 1.0, time_offset_s=0.04)
    late = _member_observations(joints, times, 1.0, time_offset_s=0.08)
    got = assign_observations([obs[0], late[1], obs[3]], times, 0.05)
    assert [id(o) for o in got.accepted] == [id(obs[0]), id(obs[3])] and [id(o) for o in got.rejected] == [id(late[1])]
    assert got.num_rejected == 1
    np.testing.assert_array_equal(got.slots, [0, 3])
    np.testing.assert_allclose(got.offsets_s, [0.04, 0.04])


@pytest.mark.parametrize(("args", "field"), [
    (([[0.0]], [0.0, 0.2], 0.1), "timestamps_s"),
    (([np.nan], [0.0, 0.2], 0.1), "timestamps_s"),
    (([0.0], [[0.0, 0.2]], 0.1), "frame_times_s"),
    (([0.0], [0.0, np.inf], 0.1), "frame_times_s"),
    (([0.0], [0.2, 0.0], 0.1), "frame_times_s"),
    (([0.0], [0.0, 0.0], 0.1), "frame_times_s"),
    (([0.0], [0.0, 0.2], -0.1), "max_offset_s"),
    (([0.0], [0.0, 0.2], np.nan), "max_offset_s"),
])
def test_malformed_slot_input_names_the_field(args, field):
    with pytest.raises(InputError, match=field):
        assign_slots(*args)


def test_malformed_observations_name_the_item():
    joints, times = _subject(2)
    obs = _member_observations(joints, times, 1.0)
    with pytest.raises(InputError, match=r"observations\[1\]"):
        assign_observations([obs[0], "not an observation"], times, 0.1)
    with pytest.raises(InputError, match="observations"):
        assign_observations(obs[0], times, 0.1)


# --- the window's extra views: validation, slicing, virtual views ------------------------------


def test_bad_extra_views_name_the_field(noisy_team_window):
    data, _ = noisy_team_window
    views = data.extra_views
    with pytest.raises(InputError, match="extra_views.slot"):
        data.with_extra_views(dataclasses.replace(views, slot=np.full(views.num_views, data.num_frames)))
    with pytest.raises(InputError, match="extra_views.slot"):
        dataclasses.replace(views, slot=np.full(views.num_views, 0.5))
    with pytest.raises(InputError, match="extra_views.slot"):
        dataclasses.replace(views, slot=-np.ones(views.num_views, dtype=int))
    with pytest.raises(InputError, match="extra_views.keypoints_px"):
        dataclasses.replace(views, keypoints_px=np.full(views.keypoints_px.shape, np.nan))
    with pytest.raises(InputError, match="extra_views.confidence"):
        dataclasses.replace(views, confidence=np.full(views.confidence.shape, 2.0))
    with pytest.raises(InputError, match="extra_views.lift_world_m"):
        dataclasses.replace(views, lift_world_m=np.zeros((views.num_views, NUM_JOINTS, 2)))
    with pytest.raises(InputError, match="extra_views.camera"):
        dataclasses.replace(views, camera=views.camera[:2])
    with pytest.raises(InputError, match="extra_views.intrinsics"):
        dataclasses.replace(views, intrinsics=(Intrinsics(),))
    with pytest.raises(InputError, match="extra_views"):
        data.replace(extra_views="views")


def test_cutting_frames_keeps_their_views_renumbered(noisy_team_window):
    data, _ = noisy_team_window  # views at slots 0, 1, 1, 3, 5
    cut = data.frames(slice(1, 4))
    np.testing.assert_array_equal(cut.extra_views.slot, [0, 0, 2])
    np.testing.assert_array_equal(cut.extra_views.keypoints_px, data.extra_views.keypoints_px[[1, 2, 3]])
    strided = data.frames(slice(1, 6, 2))  # frames 1, 3, 5
    np.testing.assert_array_equal(strided.extra_views.slot, [0, 0, 1, 2])
    assert strided.extra_views.intrinsics == tuple(data.extra_views.intrinsics[i] for i in (1, 2, 3, 4))
    longer = data.with_unmeasured_frames(np.array([2.0, 2.2]))
    assert longer.extra_views is data.extra_views
    grounded = data.with_ground_contact(np.zeros(data.num_frames), np.ones(data.num_frames))
    assert grounded.extra_views is data.extra_views


def test_virtual_views_measure_the_poses_they_are_made_from(noisy_team_window):
    data, poses = noisy_team_window
    cams = orbit_cameras(poses[[4, 5], PELVIS], np.array([0.0, 0.2]), 7.0, 1.5, phase_rad=2.0)
    away = CameraPose(cams.position_m, cams.rotation @ np.diag([-1.0, 1.0, -1.0]))  # turned around: sees nothing
    both = CameraPose(np.concatenate([cams.position_m, away.position_m[:1]]), np.concatenate([cams.rotation, away.rotation[:1]]))
    virtual = with_virtual_views(data, poses, [4, 5, 4], both, [Intrinsics(), WIDE, Intrinsics()])
    views = virtual.extra_views
    assert views.num_views == data.num_extra_views + 3
    new = views.select(np.arange(data.num_extra_views, views.num_views))
    np.testing.assert_allclose(new.keypoints_px[0], project(poses[4], cams[0], Intrinsics()))
    np.testing.assert_allclose(new.keypoints_px[1], project(poses[5], cams[1], WIDE))
    assert new.confidence[:2].all() and not new.confidence[2].any()
    np.testing.assert_allclose(new.lift_world_m[1], poses[5] - poses[5, PELVIS])
    with pytest.raises(InputError, match="slots"):
        with_virtual_views(data, poses, [data.num_frames], cams[:1], Intrinsics())


# --- the fuser's intake of other members' observations -----------------------------------------


def test_the_fuser_holds_views_until_their_frame_arrives_and_retires_them_after():
    joints, times = _subject(10)
    own = _member_observations(joints, times, 0.0)
    other = _member_observations(joints, times, 2.0, time_offset_s=0.02)
    fuser = PoseFuser(bone_lengths(joints[0]), FuserSettings(past_frames=3, future_frames=1))
    assert fuser.add_views(other[:3]) == 0  # before the first frame: held for frames 0-2
    assert fuser.update(own[0]).window.num_extra_views == 1
    assert fuser.update(own[1]).window.num_extra_views == 2
    assert fuser.view_counts["pending"] == 3
    for t in range(2, 6):
        result = fuser.update(own[t])
    assert result.window.extra_views is None  # frames 3-5: the views of 0-2 left with their frames
    assert fuser.view_counts == {"pending": 0, "used": 3, "rejected": 0}
    assert fuser.add_views([other[1], other[5]]) == 1  # frame 1 is long gone: rejected on arrival
    assert fuser.update(own[6]).window.num_extra_views == 1
    assert fuser.view_counts["rejected"] == 1
    with pytest.raises(InputError, match=r"observations\[0\]"):
        fuser.add_views([None])
    with pytest.raises(InputError, match="observations"):
        fuser.add_views(other[0])
    fuser.reset()
    assert fuser.view_counts["pending"] == 0


def test_the_fuser_bounds_the_views_it_holds():
    joints, times = _subject(6)
    other = _member_observations(joints, times, 2.0)
    fuser = PoseFuser(bone_lengths(joints[0]), FuserSettings(max_pending_views=4))
    fuser.add_views(other)
    assert fuser.view_counts == {"pending": 4, "used": 0, "rejected": 2}
    with pytest.raises(ValueError, match="max_slot_offset_s"):
        FuserSettings(max_slot_offset_s=-1.0)


def test_views_are_made_from_prepared_frames():
    joints, times = _subject(1)
    obs = _member_observations(joints, times, 0.0)[0]
    assert isinstance(obs, Observation)
    with pytest.raises(InputError, match="frames"):
        ExtraViews.from_frames([obs], [0])
