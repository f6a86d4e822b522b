"""A motion clip: the 15 joints of one subject over time, in NED world metres."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.skeleton import NUM_JOINTS, PELVIS, bone_lengths

from .errors import MotionError


@dataclass(frozen=True)
class MotionClip:
    """One subject's joints over time.

    name: what the clip came from (procedural name or file name).
    times_s: (T,) strictly increasing sample times in seconds.
    joints_m: (T, 15, 3) joint positions in NED world metres, joint order of ``core.skeleton``.
    Both arrays are read-only copies.
    """

    name: str
    times_s: np.ndarray
    joints_m: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise MotionError(f"motion clip: name must be a non-empty string, got {self.name!r}")
        times = np.array(self.times_s, dtype=float)
        joints = np.array(self.joints_m, dtype=float)
        if times.ndim != 1 or times.size < 1:
            raise MotionError(f"motion clip {self.name!r}: times_s must have shape (T,) with T >= 1, got {times.shape}")
        if not np.all(np.isfinite(times)):
            raise MotionError(f"motion clip {self.name!r}: times_s must be finite")
        if np.any(np.diff(times) <= 0):
            raise MotionError(f"motion clip {self.name!r}: times_s must be strictly increasing")
        if joints.shape != (times.size, NUM_JOINTS, 3):
            raise MotionError(
                f"motion clip {self.name!r}: joints_m must have shape ({times.size}, {NUM_JOINTS}, 3), got {joints.shape}"
            )
        if not np.all(np.isfinite(joints)):
            raise MotionError(f"motion clip {self.name!r}: joints_m must be finite")
        times.setflags(write=False)
        joints.setflags(write=False)
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "joints_m", joints)

    @property
    def num_frames(self) -> int:
        return int(self.times_s.size)

    @property
    def rate_hz(self) -> float:
        """Frames per second from the median frame interval (0.0 for a one-frame clip)."""
        if self.times_s.size < 2:
            return 0.0
        return float(1.0 / np.median(np.diff(self.times_s)))

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame."""
        return float(self.times_s[-1] - self.times_s[0])

    @property
    def start_time_s(self) -> float:
        return float(self.times_s[0])

    @property
    def end_time_s(self) -> float:
        return float(self.times_s[-1])

    @property
    def pelvis_m(self) -> np.ndarray:
        """(T, 3) pelvis (root) trajectory in NED metres."""
        return self.joints_m[:, PELVIS, :]

    @property
    def bone_lengths_m(self) -> np.ndarray:
        """(14,) bone lengths of frame 0 in metres (the same in every frame for the clips built here)."""
        return bone_lengths(self.joints_m[0])

    @property
    def ankle_contact_height_m(self) -> float:
        """The lower ankle's median height above the ground (d = 0), metres: how high the ankle of the
        foot on the ground is over the clip, the subject parameter of the fusion's ground term."""
        from core.skeleton import L_ANKLE, R_ANKLE

        return float(np.median(-np.max(self.joints_m[:, [R_ANKLE, L_ANKLE], 2], axis=1)))

    def pose_at(self, t_s):
        """Pose (15, 3) at time ``t_s`` (or (K, 15, 3) for times (K,)), linearly interpolated between frames.

        On the clip's own times it returns those frames exactly. Times outside
        [start_time_s, end_time_s] raise MotionError (no silent extrapolation).
        """
        t = np.asarray(t_s, dtype=float)
        if not np.all(np.isfinite(t)):
            raise MotionError(f"motion clip {self.name!r}: pose_at(t_s) needs finite times")
        tol = 1e-9 * max(1.0, abs(self.end_time_s))
        if np.any(t < self.start_time_s - tol) or np.any(t > self.end_time_s + tol):
            raise MotionError(
                f"motion clip {self.name!r}: t_s outside the clip's time range "
                f"[{self.start_time_s:.6g}, {self.end_time_s:.6g}] s"
            )
        if self.num_frames == 1:
            return np.broadcast_to(self.joints_m[0], t.shape + (NUM_JOINTS, 3)).copy()
        i = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, self.num_frames - 2)
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        w = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)[..., None, None]
        return self.joints_m[i] * (1.0 - w) + self.joints_m[i + 1] * w

    def with_still_prefix(self, duration_s: float) -> "MotionClip":
        """A clip where the subject first stands still in frame 0's pose for ``duration_s``, then moves.

        The prefix has round(duration_s * rate_hz) frames at the clip's rate, starting at the
        clip's start time; the motion follows, shifted later by the prefix (the paper's calibration stage).
        """
        if not np.isfinite(duration_s) or duration_s < 0:
            raise MotionError(f"motion clip {self.name!r}: with_still_prefix duration_s must be >= 0, got {duration_s}")
        if self.num_frames < 2:
            raise MotionError(f"motion clip {self.name!r}: with_still_prefix needs a clip of at least 2 frames (to know its rate)")
        dt = 1.0 / self.rate_hz
        n = int(round(duration_s / dt))
        if n == 0:
            return self
        prefix_t = self.start_time_s + dt * np.arange(n)
        times = np.concatenate([prefix_t, self.times_s + n * dt])
        joints = np.concatenate([np.broadcast_to(self.joints_m[0], (n, NUM_JOINTS, 3)), self.joints_m])
        return MotionClip(self.name, times, joints)

    def slice_frames(self, n: int, start: int = 0) -> "MotionClip":
        """The ``n`` frames from frame ``start`` on (times kept)."""
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise MotionError(f"motion clip {self.name!r}: slice_frames n must be a positive integer, got {n!r}")
        if not isinstance(start, (int, np.integer)) or start < 0 or start + n > self.num_frames:
            raise MotionError(
                f"motion clip {self.name!r}: slice_frames start={start!r}, n={n} exceeds the clip's {self.num_frames} frames"
            )
        return MotionClip(self.name, self.times_s[start : start + n], self.joints_m[start : start + n])

    def mirrored_to(self, num_frames: int) -> "MotionClip":
        """The clip played forwards, backwards, forwards ... until it has ``num_frames`` frames at its rate.

        Short mocap clips (the CMU run is 1.2 s) cannot fill a 120-frame episode; playing them
        back and forth keeps every pose a real captured pose and the trajectory continuous (no
        jump at the seams), at the cost of reversing the motion at each end.
        """
        if not isinstance(num_frames, (int, np.integer)) or num_frames < 1:
            raise MotionError(f"motion clip {self.name!r}: mirrored_to num_frames must be a positive integer, got {num_frames!r}")
        if num_frames <= self.num_frames:
            return self.slice_frames(int(num_frames))
        if self.num_frames < 2:
            raise MotionError(f"motion clip {self.name!r}: mirrored_to needs a clip of at least 2 frames")
        period = 2 * (self.num_frames - 1)
        k = np.arange(num_frames) % period
        index = np.where(k < self.num_frames, k, period - k)
        times = self.start_time_s + np.arange(num_frames) / self.rate_hz
        return MotionClip(self.name, times, self.joints_m[index])

