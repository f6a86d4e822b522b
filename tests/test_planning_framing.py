"""Framing that survives a stop (service.planning.framing) and its use in the capture pipeline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.camera import Intrinsics, camera_pose_from_drone, project, world_to_camera
from core.observation import Observation
from core.skeleton import PELVIS, bone_lengths
from flightmodel.params import FlightModelParams
from service.daemon.capture import _STANDING_M, CapturePipeline, Kinematics, PipelineSettings
from service.fusion.fuser import FuserSettings
from service.planning.framing import framed_for_s, reacquisition_point
from service.planning.policy import make_policy
from service.planning.uncertainty import UncertaintySettings

PITCH_RAD = -0.1
MARGIN_PX = 50.0


def _lowest_joint_leaves_at_s(altitude_m: float, start_m: float, speed_m_s: float) -> float:
    """When the ankles (the lowest joints, on the line of sight's plane) of a subject walking straight at
    a drone ``altitude_m`` up cross the lower image edge less the margin: the elevation test by hand."""
    k = Intrinsics()
    limit_rad = math.atan((k.height_px - k.cy_px - MARGIN_PX) / k.focal_px) - PITCH_RAD  # below the horizon
    ankle_height_m = 0.95 - _STANDING_M[:, 2].max()  # the pelvis 0.95 m up; NED: the largest down offset from it
    drop_m = altitude_m - ankle_height_m
    closest_m = drop_m / math.tan(limit_rad)
    return (start_m - closest_m) / speed_m_s


def test_a_subject_walking_at_a_high_drone_leaves_the_frame_when_the_geometry_says():
    pose = np.array([6.2, 0.0, -0.95]) + _STANDING_M
    ends = np.array([[0.0, 0.0, -a] for a in (1.5, 2.0, 2.5, 3.0, 3.5)])
    framed = framed_for_s(ends, pose, np.array([-1.3, 0.0, 0.0]), PITCH_RAD, Intrinsics(), MARGIN_PX, hold_s=3.0, step_s=0.05)
    assert np.all(np.diff(framed) <= 0)  # higher: lost sooner
    for end, got in zip(ends, framed):
        want = _lowest_joint_leaves_at_s(-end[2], 6.2, 1.3)
        assert got == pytest.approx(min(max(want, 0.0), 3.0), abs=0.1)  # ankles 0.1 m aside: a few cm of projection


def test_a_still_subject_stays_framed_and_zero_hold_checks_nothing():
    pose = np.array([7.0, 0.0, -0.95]) + _STANDING_M
    ends = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, -2.5]])
    np.testing.assert_array_equal(framed_for_s(ends, pose, np.zeros(3), PITCH_RAD, Intrinsics(), MARGIN_PX, 2.0), [2.0, 2.0])
    np.testing.assert_array_equal(framed_for_s(ends, pose, np.array([-9.0, 0, 0]), PITCH_RAD, Intrinsics(), MARGIN_PX, 0.0), [0.0, 0.0])
    # vertical velocity is not carried on (the subject stays on the ground); a sideways walk is followed by the yaw
    np.testing.assert_array_equal(framed_for_s(ends, pose, np.array([0.0, 1.5, -5.0]), PITCH_RAD, Intrinsics(), MARGIN_PX, 2.0), [2.0, 2.0])
    with pytest.raises(ValueError, match="end_positions_m"):
        framed_for_s(np.zeros(3), pose, np.zeros(3), PITCH_RAD, Intrinsics(), MARGIN_PX, 2.0)
    with pytest.raises(ValueError, match="hold_s"):
        framed_for_s(ends, pose, np.zeros(3), PITCH_RAD, Intrinsics(), MARGIN_PX, -1.0)


def _approach(pipe: CapturePipeline, drone_m: np.ndarray, speed_m_s: float, frames: int = 7):
    """Frames of a standing pose that slides towards a hovering drone; returns the last decision."""
    k = Intrinsics()
    for i in range(frames):
        pelvis = np.array([7.0 - speed_m_s * 0.2 * i, 0.0, -0.95])
        joints = pelvis + _STANDING_M
        camera = camera_pose_from_drone(drone_m, 0.0, PITCH_RAD)
        obs = Observation(timestamp_s=0.2 * i, keypoints_px=project(joints, camera, k), confidence=np.ones(15),
                          lift_m=world_to_camera(joints - joints[PELVIS] + camera.position_m, camera), camera=camera,
                          intrinsics=k, frame_id=i)
        decision = pipe.step(obs, Kinematics(drone_m, np.zeros(3), np.zeros(3), 0.0, np.zeros(3)))
    return decision


@pytest.mark.parametrize("hold_s", [0.0, 2.0])
def test_the_pipeline_keeps_only_the_candidates_that_hold_the_framing(hold_s):
    bones = bone_lengths(np.array([0.0, 0.0, -0.95]) + _STANDING_M)
    settings = PipelineSettings(fuser=FuserSettings(past_frames=6, future_frames=3),
                                uncertainty=UncertaintySettings(visibility_margin_px=MARGIN_PX, framing_hold_s=hold_s),
                                fixed_pitch_rad=PITCH_RAD)
    pipe = CapturePipeline(bones, make_policy("active"), FlightModelParams(), settings)
    d = _approach(pipe, np.array([0.0, 0.0, -2.0]), speed_m_s=1.3)  # the subject 5.4 m away, walking in at 1.3 m/s
    names = list(d.candidate_names)
    climbing = [names.index(n) for n in ("up", "left_up", "right_up")]
    if hold_s == 0:
        assert d.valid.all() and names[d.chosen_index] == "up"  # the 0.6 s forecast alone sees no problem
    else:  # 2 s after a stop at the end of a climb the ankles are under the image
        assert not d.valid[climbing].any() and d.valid.any()
        assert names[d.chosen_index] not in ("up", "left_up", "right_up")


def test_reacquisition_flies_out_to_the_nearest_viewpoint_the_geometry_allows():
    # A subject 2 m ahead of a drone 3 m up is under the image; at the same altitude, the nearest
    # framing distance is where the ankles reach the lower edge less the margin (the elevation test by hand).
    k = Intrinsics()
    pose = np.array([2.0, 0.0, -0.95]) + _STANDING_M
    here = np.array([0.0, 0.0, -3.0])
    distances = np.arange(1.0, 12.0, 0.05)
    point = reacquisition_point(here, pose, PITCH_RAD, k, MARGIN_PX, distances, np.array([-3.0]))
    assert point is not None and point[2] == -3.0 and abs(point[1]) < 1e-9 and point[0] < 0  # backs off along the bearing
    limit_rad = math.atan((k.height_px - k.cy_px - MARGIN_PX) / k.focal_px) - PITCH_RAD
    ankle_drop_m = 3.0 - (0.95 - _STANDING_M[:, 2].max())
    expected_m = ankle_drop_m / math.tan(limit_rad)
    assert abs((pose[PELVIS, 0] - point[0]) - expected_m) < 0.1  # a few cm off: the ankles are not on the pelvis axis
    camera = camera_pose_from_drone(point, math.atan2(pose[PELVIS, 1] - point[1], pose[PELVIS, 0] - point[0]), PITCH_RAD)
    uv = project(pose, camera, k)
    assert np.all((uv >= MARGIN_PX) & (uv <= np.array([k.width_px, k.height_px]) - MARGIN_PX))
    lower = reacquisition_point(here, pose, PITCH_RAD, k, MARGIN_PX, distances, np.array([-3.0, -1.5]))
    assert lower[2] == -1.5 and np.linalg.norm(lower - here) < np.linalg.norm(point - here)  # lower is nearer here
    assert reacquisition_point(here, pose, PITCH_RAD, k, MARGIN_PX, np.array([0.5, 1.0]), np.array([-3.0])) is None
    framed_here = np.array([-6.0, 0.0, -3.0])  # 8 m back: it frames the subject already, so it stays
    np.testing.assert_array_equal(reacquisition_point(framed_here, pose, PITCH_RAD, k, MARGIN_PX, distances, np.array([-2.0])),
                                  framed_here)
    with pytest.raises(ValueError, match="pose_m"):
        reacquisition_point(here, pose[:3], PITCH_RAD, k, MARGIN_PX, distances, np.array([-3.0]))


def _closest_approach_m(start_m, positions_m, pelvis_now_m, predicted_m, samples: int = 200) -> np.ndarray:
    """(C,) closest distance of each candidate's straight segments to the forecast pelvis, by dense sampling."""
    drone = np.concatenate([np.broadcast_to(start_m, (len(positions_m), 1, 3)), positions_m], axis=1)
    subject = np.concatenate([pelvis_now_m[None], predicted_m])[None]
    s = np.linspace(0.0, 1.0, samples)[:, None, None, None]
    rel = (drone[:, :-1] - subject[:, :-1]) * (1 - s) + (drone[:, 1:] - subject[:, 1:]) * s  # (S, C, N, 3)
    return np.linalg.norm(rel, axis=-1).min(axis=(0, 2))


@pytest.mark.parametrize("clearance_m", [0.0, 3.0])
def test_the_pipeline_keeps_the_forecast_subject_at_a_distance(clearance_m):
    # A runner coming in at 4.5 m/s, faster than the drone's 4 m/s, straight at a drone 2 m up: no
    # candidate keeps 3 m from where it will be (nor sees it: it is under the image), and the
    # descending ones close in most. The rule keeps those within CLEARANCE_TIE_M of the best.
    from service.daemon.capture import CLEARANCE_TIE_M

    bones = bone_lengths(np.array([0.0, 0.0, -0.95]) + _STANDING_M)
    settings = PipelineSettings(fuser=FuserSettings(past_frames=6, future_frames=3),
                                uncertainty=UncertaintySettings(subject_clearance_m=clearance_m), fixed_pitch_rad=PITCH_RAD)
    pipe = CapturePipeline(bones, make_policy("active"), FlightModelParams(), settings)
    drone = np.array([0.0, 0.0, -2.0])
    d = _approach(pipe, drone, speed_m_s=4.5)
    closest = _closest_approach_m(drone, d.positions_m, d.pelvis_m, d.predicted_pelvis_m)
    assert d.planned and closest.max() < 3.0 and closest.max() - closest.min() > CLEARANCE_TIE_M
    if clearance_m == 0:
        assert d.valid.all()
    else:
        assert not d.valid.all() and np.all(closest[d.valid] >= closest.max() - CLEARANCE_TIE_M - 1e-3)
        assert not d.valid[list(d.candidate_names).index("down")]
