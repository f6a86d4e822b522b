"""``core.accuracy``: the sim's score of the daemon's poses, by hand and against the demo's metric."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from service.daemon.runner import mean_joint_error
from tests.support.daemon import mean_joint_error_by_hand
from core.accuracy import PoseAccuracy, joint_error_m, middle_index


def _truth(k: int) -> np.ndarray:
    """A distinct true pose (15, 3) per frame k."""
    return np.arange(45, dtype=float).reshape(15, 3) * 0.01 + k


def _accuracy(frames=range(6)) -> PoseAccuracy:
    acc = PoseAccuracy()
    for k in frames:
        acc.add_truth(k, 0.2 * k, _truth(k))
    return acc


def test_middle_index_is_the_fusion_results_rule():
    assert middle_index(7, 4) == 3  # 5 observed + 2 forecast: the middle one was observed
    assert middle_index(3, 0) == 0  # the middle one is a forecast frame: the newest observed instead
    assert middle_index(1, 0) == 0
    assert middle_index(8, 7) == 3


def test_joint_error_is_the_mean_over_joints_of_the_distance():
    truth = np.zeros((15, 3))
    est = truth.copy()
    est[0] = [3.0, 4.0, 0.0]  # one joint 5 m off, the others exact
    assert joint_error_m(est, truth) == pytest.approx(5.0 / 15)
    with pytest.raises(ValueError, match=r"\(15, 3\)"):
        joint_error_m(np.zeros((14, 3)), truth)


def test_windows_score_their_middle_frame_matched_by_time_by_hand():
    acc = _accuracy()
    # Decision at frame 4: frames 0..4 observed, 2 forecast; the middle (index 3, t = 0.6 s) is frame 3.
    times = np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2])
    joints = np.stack([_truth(k) for k in range(7)])
    joints[3, 0] += [3.0, 4.0, 0.0]  # 5 m on one joint of the middle frame: 1/3 m
    joints[4] += 10.0  # the newest frame is not the one scored
    assert acc.add_window(4, times, joints, current_index=4) == pytest.approx(1 / 3)
    # Decision at frame 5 with one observed frame (t = 1.0 s) and two forecast: the newest is scored.
    joints5 = np.stack([_truth(5) + [0.0, 0.0, 0.3], _truth(6), _truth(7)])
    assert acc.add_window(5, [1.0, 1.2, 1.4], joints5, current_index=0) == pytest.approx(0.3)
    assert acc.middle.frames == 2 and acc.middle.mean_m == pytest.approx((1 / 3 + 0.3) / 2)
    assert acc.middle.max_m == pytest.approx(1 / 3)
    # A window whose middle frame has no truth is skipped and counted; a decision seen twice counts once.
    assert acc.add_window(7, [9.8, 9.9, 10.0], np.zeros((3, 15, 3)), current_index=2) is None
    assert acc.add_window(4, times, np.zeros((7, 15, 3)), current_index=4) is None
    assert (acc.middle.frames, acc.middle.without_truth) == (2, 1)
    assert acc.middle.mean_m == pytest.approx((1 / 3 + 0.3) / 2)
    summary = acc.summary()
    assert summary["mean_joint_error_m"] == pytest.approx((1 / 3 + 0.3) / 2)
    assert summary["frames_evaluated"] == 2 and summary["windows_without_truth"] == 1


def test_fused_poses_match_by_frame_id_and_frames_without_truth_are_counted():
    acc = _accuracy()
    off = _truth(3).copy()
    off[:, 2] += 0.1  # every joint 0.1 m low
    assert acc.add_current(3, 0.6, off) == pytest.approx(0.1)
    assert acc.add_current(2, 0.4, _truth(2)) == pytest.approx(0.0)
    assert acc.add_current(99, 19.8, _truth(3)) is None  # no truth of that frame
    assert acc.add_current(1, 5.0, _truth(1)) is None  # that id, but another time: not that frame
    assert acc.add_current(3, 0.6, _truth(3)) is None  # frame 3 again: counted once
    assert (acc.current.frames, acc.current.without_truth) == (2, 2)
    summary = acc.summary()
    assert summary["mean_joint_error_current_frame_m"] == pytest.approx(0.05)
    assert summary["frames_evaluated_current_frame"] == 2 and summary["fused_poses_without_truth"] == 2
    assert summary["mean_joint_error_m"] is None and summary["frames_evaluated"] == 0


def test_old_truth_is_forgotten_beyond_its_capacity():
    acc = PoseAccuracy(max_truth_frames=2)
    for k in range(3):
        acc.add_truth(k, 0.2 * k, _truth(k))
    assert acc.truth_frames == 2 and acc.truth_at_time(0.0) is None and acc.truth_at_time(0.4)[0] == 2
    with pytest.raises(ValueError):
        acc.add_truth(5, 1.0, np.zeros((15, 2)))


def test_the_demos_mean_joint_error_is_the_metric_written_out_by_hand():
    """``mean_joint_error`` (the demo's figure, scored by this module) against the metric written out without it."""
    rng = np.random.default_rng(3)
    truth = {k: (1000.0 + 0.2 * k, rng.normal(size=(15, 3))) for k in range(30)}
    decisions = []
    for k in range(8, 30):
        n_obs, n_future = min(k + 1, 9), 3
        times = np.array([truth[j][0] for j in range(k - n_obs + 1, k + 1)] + [truth[k][0] + 0.2 * (i + 1) for i in range(n_future)])
        poses = rng.normal(size=(len(times), 15, 3))
        fused = SimpleNamespace(times_s=times, poses_m=poses, current_index=n_obs - 1, middle_index=(len(times) - 1) // 2)
        decisions.append(SimpleNamespace(frame_id=k, timestamp_s=truth[k][0], fused=fused, pose_m=poses[n_obs - 1]))
    windows = [(d.fused.times_s, d.fused.poses_m, d.fused.current_index) for d in decisions]
    err, n = mean_joint_error(decisions, truth)
    err_now, n_now = mean_joint_error(decisions, truth, frame="current")
    by_hand, counted = mean_joint_error_by_hand(windows, truth)
    by_hand_now, counted_now = mean_joint_error_by_hand(windows, truth, frame="current")
    assert (n, n_now) == (counted, counted_now) == (22, 22)
    assert err == pytest.approx(by_hand, rel=1e-12) and err_now == pytest.approx(by_hand_now, rel=1e-12)
