"""How accurate the daemon's published poses are, against the simulator's ground truth.

Pure code (numpy only, no Zenoh), in the core so that every layer scores the same way: ``activemocap
sim`` feeds it the daemon's Zenoh messages (:class:`sim_bridge.bridge.AccuracyListener`), and
:func:`service.daemon.runner.mean_joint_error` (the demo's, the tests' and the benchmarks' figure)
the decisions it holds. Units and shapes: joints (15, 3) NED metres, times seconds on the frames'
clock (the bridge's ``timestamp_s``), errors metres.

The metric (the paper's protocol): per decision,
the mean over the 15 joints of the Euclidean distance between the fused and the true joint at the
**middle frame** of the decision's fusion window (index ``(F - 1) // 2`` of its F frames, when that
frame is an observed one, i.e. at most ``current_index``; else the newest observed frame), averaged
over the decisions. The window's frames carry times, not frame ids, so the middle frame is matched
to the truth by its time (rounded to the microsecond). Alongside it, the newest frame's error
(``mean_joint_error(..., frame="current")``), matched by frame id.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

NUM_JOINTS = 15

TIME_DECIMALS = 6
"""Frame times are matched after rounding to this many decimals (1 us)."""

MAX_TRUTH_FRAMES = 20_000
"""Ground-truth frames kept (the oldest are forgotten): over an hour at 5 Hz, about 10 MB."""


def time_key(t_s: float) -> float:
    """The key a frame time is matched on: ``t_s`` rounded to :data:`TIME_DECIMALS` decimals."""
    return round(float(t_s), TIME_DECIMALS)


def middle_index(num_frames: int, current_index: int) -> int:
    """The window frame scored: the middle one, ``(num_frames - 1) // 2``, when it was observed
    (``<= current_index``), else ``current_index`` (``FusionResult.middle_index``'s rule)."""
    middle = (int(num_frames) - 1) // 2
    return middle if middle <= int(current_index) else int(current_index)


def joint_error_m(estimate_m, truth_m) -> float:
    """Mean per-joint position error, m: the mean over the joints of ``|estimate - truth|``, both (15, 3)."""
    estimate, truth = np.asarray(estimate_m, dtype=float), np.asarray(truth_m, dtype=float)
    if estimate.shape != (NUM_JOINTS, 3) or truth.shape != (NUM_JOINTS, 3):
        raise ValueError(f"joint_error_m: poses must be ({NUM_JOINTS}, 3), got {estimate.shape} and {truth.shape}")
    return float(np.mean(np.linalg.norm(estimate - truth, axis=-1)))


@dataclass
class RunningError:
    """A running mean of per-frame errors (m): ``frames`` scored, their ``sum_m`` and ``max_m``;
    ``without_truth``: frames that had no ground truth to score against (skipped)."""

    frames: int = 0
    sum_m: float = 0.0
    max_m: float = 0.0
    without_truth: int = 0

    def add(self, error_m: float) -> None:
        self.frames += 1
        self.sum_m += error_m
        self.max_m = max(self.max_m, error_m)

    @property
    def mean_m(self) -> float | None:
        """The mean error, m, or None before the first scored frame."""
        return self.sum_m / self.frames if self.frames else None


class PoseAccuracy:
    """Accumulates the daemon's estimates against the ground truth, frame by frame.

    * :meth:`add_truth` (frame id, time s, joints (15, 3) NED m): a frame the simulator published.
    * :meth:`add_window` (decision frame id, window times (F,) s, window joints (F, 15, 3) NED m,
      current index): one decision's fusion window (``WindowMsg``, or a ``Decision``'s ``fused``);
      its middle frame is scored into :attr:`middle`, matched to the truth by time.
    * :meth:`add_current` (frame id, time s, joints (15, 3) NED m): one fused pose of the newest frame
      (``FusedPoseMsg``, or a ``Decision``'s ``pose_m``), scored into :attr:`current`, matched by frame
      id (a truth of that id but another time, e.g. of an earlier simulator run, does not count).

    A frame without truth is skipped and counted (``without_truth``); a decision scored twice (the
    same decision frame id again) counts once. Errors: :func:`joint_error_m`, m. Not thread-safe:
    a caller feeding it from several threads holds a lock.
    """

    def __init__(self, max_truth_frames: int = MAX_TRUTH_FRAMES) -> None:
        self.max_truth_frames = int(max_truth_frames)
        self.middle = RunningError()
        """Errors at each decision's middle window frame (the demo's ``mean_joint_error_m``)."""
        self.current = RunningError()
        """Errors at the newest fused frame (the demo's ``mean_joint_error_current_frame_m``)."""
        self._by_id: OrderedDict[int, tuple[float, np.ndarray]] = OrderedDict()
        self._by_time: dict[float, int] = {}
        self._windows_seen: OrderedDict[int, None] = OrderedDict()
        self._currents_seen: OrderedDict[int, None] = OrderedDict()

    @classmethod
    def from_truth(cls, truth: dict, **kwargs) -> "PoseAccuracy":
        """One holding ``truth``: {frame_id: (timestamp_s, joints (15, 3))} (``SimProcess.ground_truth()``'s form)."""
        acc = cls(**kwargs)
        for frame_id, (t_s, joints) in sorted(truth.items()):
            acc.add_truth(frame_id, t_s, joints)
        return acc

    @property
    def truth_frames(self) -> int:
        return len(self._by_id)

    def add_truth(self, frame_id: int, timestamp_s: float, joints_m) -> None:
        joints = np.array(joints_m, dtype=float)
        if joints.shape != (NUM_JOINTS, 3):
            raise ValueError(f"add_truth: joints must be ({NUM_JOINTS}, 3), got {joints.shape}")
        frame_id = int(frame_id)
        old = self._by_id.pop(frame_id, None)
        if old is not None and self._by_time.get(time_key(old[0])) == frame_id:
            del self._by_time[time_key(old[0])]
        self._by_id[frame_id] = (float(timestamp_s), joints)
        self._by_time[time_key(timestamp_s)] = frame_id
        while len(self._by_id) > self.max_truth_frames:
            gone, (t_s, _) = self._by_id.popitem(last=False)
            if self._by_time.get(time_key(t_s)) == gone:
                del self._by_time[time_key(t_s)]

    def truth_at_time(self, t_s: float) -> tuple[int, np.ndarray] | None:
        """(frame id, joints (15, 3)) of the truth frame at time ``t_s`` (to the microsecond), or None."""
        frame_id = self._by_time.get(time_key(t_s))
        return None if frame_id is None else (frame_id, self._by_id[frame_id][1])

    def add_window(self, frame_id: int, times_s, joints_m, current_index: int) -> float | None:
        """Score one decision's window at its middle frame; the error (m), or None (no truth, or seen)."""
        if not _first_time(self._windows_seen, int(frame_id), self.max_truth_frames):
            return None
        times = np.asarray(times_s, dtype=float)
        index = middle_index(len(times), current_index)
        truth = self.truth_at_time(times[index])
        if truth is None:
            self.middle.without_truth += 1
            return None
        error = joint_error_m(np.asarray(joints_m, dtype=float)[index], truth[1])
        self.middle.add(error)
        return error

    def add_current(self, frame_id: int, timestamp_s: float, joints_m) -> float | None:
        """Score one fused pose of the newest frame; the error (m), or None (no truth, or seen)."""
        frame_id = int(frame_id)
        if not _first_time(self._currents_seen, frame_id, self.max_truth_frames):
            return None
        truth = self._by_id.get(frame_id)
        if truth is None or time_key(truth[0]) != time_key(timestamp_s):
            self.current.without_truth += 1
            return None
        error = joint_error_m(joints_m, truth[1])
        self.current.add(error)
        return error

    def summary(self) -> dict:
        """The figures as a JSON-ready dict (errors in m, None where nothing was scored); the field names
        of ``activemocap demo --json`` where the quantity is the same."""
        return {
            "mean_joint_error_m": _rounded(self.middle.mean_m),
            "frames_evaluated": self.middle.frames,
            "max_joint_error_m": _rounded(self.middle.max_m if self.middle.frames else None),
            "windows_without_truth": self.middle.without_truth,
            "mean_joint_error_current_frame_m": _rounded(self.current.mean_m),
            "frames_evaluated_current_frame": self.current.frames,
            "fused_poses_without_truth": self.current.without_truth,
        }


def _first_time(seen: OrderedDict, frame_id: int, capacity: int) -> bool:
    if frame_id in seen:
        return False
    seen[frame_id] = None
    while len(seen) > capacity:
        seen.popitem(last=False)
    return True


def _rounded(value: float | None) -> float | None:
    """``value`` as a JSON number (unrounded: the demo's figure to the last digit), None where there is none."""
    return None if value is None or not math.isfinite(value) else float(value)


__all__ = ["PoseAccuracy", "RunningError", "joint_error_m", "middle_index", "time_key", "TIME_DECIMALS", "MAX_TRUTH_FRAMES"]
