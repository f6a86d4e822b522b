"""Separation between team members (service.planning.separation) and the candidate filter in the capture pipeline."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import Intrinsics, camera_pose_from_drone, project, world_to_camera
from core.observation import Observation
from core.skeleton import PELVIS, bone_lengths
from flightmodel.params import FlightModelParams
from service.daemon.capture import _STANDING_M, CapturePipeline, Kinematics, PipelineSettings
from service.fusion.fuser import FuserSettings
from service.planning.policy import make_policy
from service.planning.separation import MemberTracks, interpolate_tracks, path_min_distance, separated_candidates

STEPS = 3


def _straight(start, velocity, dt_s=0.2, steps=STEPS) -> np.ndarray:
    """(steps, 3) positions at dt, 2 dt, ... of a straight flight."""
    return np.asarray(start, float) + np.asarray(velocity, float) * dt_s * np.arange(1, steps + 1)[:, None]


def test_a_candidate_crossing_a_members_path_is_dropped_and_one_at_3_1_m_kept():
    member = _straight([0.0, 0.0, -2.0], [0.0, 5.0, 0.0])[None]  # flies east along north = 0
    crossing = _straight([-2.0, 2.0, -2.0], [10.0, 0.0, 0.0])  # flies north across it, meeting it at step 1
    beside = member[0] + [3.1, 0.0, 0.0]  # flies alongside, 3.1 m north
    close = member[0] + [2.9, 0.0, 0.0]
    keep = separated_candidates(np.array([crossing, beside, close]), member, 3.0)
    assert keep.tolist() == [False, True, False]


def test_the_check_covers_the_segments_between_steps():
    """At the steps the two are more than 4 m apart; between the first two steps they pass within 2.24 m."""
    member = np.array([[[0.0, 0.0, -2.0], [0.0, 4.0, -2.0], [0.0, 8.0, -2.0]]])  # east at 20 m/s
    candidate = np.array([[[-4.0, 4.5, -2.0], [4.0, 4.5, -2.0], [12.0, 4.5, -2.0]]])  # north at 40 m/s, 4.5 m east
    step_distances = np.linalg.norm(candidate - member, axis=-1)
    assert step_distances.min() > 4.0
    assert separated_candidates(candidate, member, 3.0).tolist() == [False]
    # Relative path (-4, 4.5) -> (4, 0.5): its distance from the origin is |a x d| / |d| = 20 / sqrt(80).
    assert path_min_distance(candidate - member)[0] == pytest.approx(20.0 / np.sqrt(80.0), rel=1e-12)


def test_the_first_segment_from_now_is_checked_when_the_start_is_given():
    member = np.array([[[0.0, 10.0, -2.0], [0.0, 10.0, -2.0]]])
    member_now = np.array([[0.0, 0.0, -2.0]])  # it jumps away in the first step: now it is on top of the drone
    candidate = np.array([[[0.0, 3.5, -2.0], [0.0, 3.5, -2.0]]])
    assert separated_candidates(candidate, member, 3.0).tolist() == [True]
    assert separated_candidates(candidate, member, 3.0, start_m=[0.0, 3.5, -2.0], member_start_m=member_now).tolist() == [False]


def test_no_members_keeps_every_candidate_and_bad_shapes_are_named():
    candidates = np.zeros((9, STEPS, 3))
    assert separated_candidates(candidates, np.zeros((0, STEPS, 3)), 3.0).all()
    with pytest.raises(ValueError, match="member_positions_m: expected 3 steps"):
        separated_candidates(candidates, np.zeros((1, 2, 3)), 3.0)
    with pytest.raises(ValueError, match="candidate_positions_m"):
        separated_candidates(np.zeros((9, 3)), np.zeros((1, 3, 3)), 3.0)
    with pytest.raises(ValueError, match="member_positions_m: contains NaN"):
        separated_candidates(candidates, np.full((1, STEPS, 3), np.nan), 3.0)
    with pytest.raises(ValueError, match="min_separation_m"):
        separated_candidates(candidates, np.ones((1, STEPS, 3)), -1.0)
    with pytest.raises(ValueError, match="give both"):
        separated_candidates(candidates, np.ones((1, STEPS, 3)), 3.0, start_m=np.zeros(3))


def test_tracks_interpolate_and_hold_outside_their_knots():
    tracks = MemberTracks.from_paths({
        "drone2": (np.array([10.0, 10.5, 11.0]), np.array([[0.0, 0.0, -2.0], [1.0, 0.0, -2.0], [1.0, 2.0, -2.0]])),
        "drone3": (np.array([10.2]), np.array([[5.0, 5.0, -3.0]])),  # holds
    })
    assert tracks.member_ids == ("drone2", "drone3") and tracks.times_s.shape == (2, 3)
    at = tracks.at([9.0, 10.25, 10.75, 12.0])
    np.testing.assert_allclose(at[0], [[0, 0, -2], [0.5, 0, -2], [1, 1, -2], [1, 2, -2]])
    np.testing.assert_allclose(at[1], np.tile([5.0, 5.0, -3.0], (4, 1)))
    positions, offsets = tracks.horizon(10.2, 0.5)
    np.testing.assert_allclose(offsets, [0.0, 0.3, 0.5])  # the knot at 10.5 is kept: the path stays exact
    np.testing.assert_allclose(positions[0, 1], [1.0, 0.0, -2.0])
    assert len(MemberTracks.empty()) == 0 and MemberTracks.empty().at([1.0, 2.0]).shape == (0, 2, 3)
    with pytest.raises(ValueError, match="times_s"):
        interpolate_tracks(np.array([[1.0, 1.0]]), np.zeros((1, 2, 3)), [1.0])
    with pytest.raises(ValueError, match="positions_m"):
        MemberTracks(("a",), np.zeros((1, 1)), np.full((1, 1, 3), np.inf))


def _capture(others):
    """The capture pipeline on a still subject 7 m north of a hovering drone; the last decision."""
    bones = bone_lengths(np.array([0.0, 0.0, -0.95]) + _STANDING_M)
    pipe = CapturePipeline(bones, make_policy("active"), FlightModelParams(),
                           PipelineSettings(fuser=FuserSettings(past_frames=6, future_frames=STEPS)))
    drone = np.array([0.0, 0.0, -2.0])
    pelvis = np.array([7.0, 0.0, -0.95])
    for i in range(8):
        joints = pelvis + _STANDING_M
        camera = camera_pose_from_drone(drone, 0.0, -0.1)
        obs = Observation(timestamp_s=0.2 * i, keypoints_px=project(joints, camera, Intrinsics()), confidence=np.ones(15),
                          lift_m=world_to_camera(joints - joints[PELVIS] + camera.position_m, camera), camera=camera,
                          intrinsics=Intrinsics(), frame_id=i)
        decision = pipe.step(obs, Kinematics(drone, np.zeros(3), np.zeros(3), 0.0, np.zeros(3)), others)
    return decision


def test_the_pipeline_drops_the_candidates_that_would_meet_a_member():
    alone = _capture(None)
    names = list(alone.candidate_names)
    assert alone.valid.all()
    assert names[alone.chosen_index] == "up"
    # A member holding 3.5 m above the drone: the climbing candidates would come within 3 m of it.
    member = MemberTracks.from_paths({"drone2": (np.array([0.0]), np.array([[0.0, 0.0, -5.5]]))})
    teamed = _capture(member)
    dropped = [n for n, v in zip(names, teamed.valid) if not v]
    assert set(dropped) == {"up", "left_up", "right_up"}
    assert teamed.chosen_index >= 0 and teamed.valid[teamed.chosen_index]
    assert names[teamed.chosen_index] not in dropped
    far = _capture(MemberTracks.from_paths({"drone2": (np.array([0.0]), np.array([[-60.0, 0.0, -2.0]]))}))
    assert np.array_equal(far.valid, alone.valid) and far.chosen_index == alone.chosen_index
