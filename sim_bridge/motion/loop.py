"""Loop a short mocap clip into a long episode without the false reversals of playing it back and forth.

A CMU walk is 4 s long, a run 1.2 s; an episode is 24 s. Played forwards and backwards
(:meth:`MotionClip.mirrored_to`) every seam is a reversal of the velocity, a motion no person
makes, and the estimate pays for it. Here the clip is looped the way animation systems do:

1. Find the loop: the pair of frames a < b (a in the first third, b in the last third) whose
   poses, seen from the subject (pelvis-relative, turned to the subject's facing), and whose
   joint velocities agree best.
2. Play frames a .. b-1 again and again, each repetition turned and moved so that it starts
   where and facing the way the previous one ended: the root trajectory continues (a walk keeps
   walking, a curve keeps curving).
3. Blend the seam: over the last ``blend_s`` of each repetition the pose moves smoothly
   (smoothstep) onto the next repetition's first pose; then every bone is set back to its
   length (:func:`~sim_bridge.motion.kinematics.rigidify`).

Pure numpy on the clip's own samples (at the file's rate); the result is sampled at the output
rate by linear interpolation, as :meth:`MotionClip.pose_at` does.
"""

from __future__ import annotations

import numpy as np

from core.skeleton import L_HIP, L_SHOULDER, PELVIS, R_HIP, R_SHOULDER

from .clip import MotionClip
from .errors import MotionError
from .kinematics import rigidify, tree_lengths

DEFAULT_BLEND_S = 0.3
"""Length of the seam's blend, seconds."""
_VELOCITY_WEIGHT_S2 = 0.25
"""Weight of the joint-velocity mismatch (m^2/s^2) against the pose mismatch (m^2) in choosing the loop, s^2."""


def _facing_yaw(joints_m: np.ndarray) -> np.ndarray:
    """Yaw (T,) each pose (T, 15, 3) faces (perpendicular to its left-to-right hips and shoulders), radians."""
    right = (joints_m[:, R_HIP] - joints_m[:, L_HIP]) + (joints_m[:, R_SHOULDER] - joints_m[:, L_SHOULDER])
    return np.unwrap(np.arctan2(right[:, 1], right[:, 0]) - np.pi / 2.0)


def _yaw_matrices(yaw_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _local_poses(joints_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Poses (T, 15, 3) relative to the pelvis's ground point, turned so the subject faces north."""
    ground = joints_m[:, PELVIS].copy()
    ground[:, 2] = 0.0
    return np.einsum("tji,tkj->tki", _yaw_matrices(yaw_rad), joints_m - ground[:, None, :])


def find_loop(clip: MotionClip) -> tuple[int, int]:
    """The loop frames ``(a, b)`` of :func:`looped` (a in the first third, b in the last third)."""
    n = clip.num_frames
    if n < 6:
        raise MotionError(f"motion clip {clip.name!r}: needs at least 6 frames to loop, has {n}")
    dt = clip.duration_s / (n - 1)
    local = _local_poses(clip.joints_m, _facing_yaw(clip.joints_m))
    velocity = np.gradient(local, dt, axis=0)
    starts = np.arange(0, n // 3)
    ends = np.arange(n - n // 3, n)
    pose_gap = np.mean(np.sum((local[starts, None] - local[None, ends]) ** 2, axis=-1), axis=-1)
    vel_gap = np.mean(np.sum((velocity[starts, None] - velocity[None, ends]) ** 2, axis=-1), axis=-1)
    cost = pose_gap + _VELOCITY_WEIGHT_S2 * vel_gap
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    return int(starts[i]), int(ends[j])


def looped(clip: MotionClip, duration_s: float, blend_s: float = DEFAULT_BLEND_S) -> MotionClip:
    """The clip looped (module docstring) to at least ``duration_s`` past its start, at its own sample times."""
    if not np.isfinite(duration_s) or duration_s <= 0:
        raise MotionError(f"motion clip {clip.name!r}: loop duration_s must be positive, got {duration_s!r}")
    if duration_s <= clip.duration_s:
        return clip
    a, b = find_loop(clip)
    joints = clip.joints_m
    dt = clip.duration_s / (clip.num_frames - 1)
    yaw = _facing_yaw(joints)
    local = _local_poses(joints, yaw)
    period = b - a
    # The seam: the last frames of each repetition move onto the next repetition's first pose.
    blend = min(max(int(round(blend_s / dt)), 1), period - 1)
    ramp = np.zeros(period)
    x = (np.arange(blend) + 1.0) / (blend + 1.0)
    ramp[period - blend :] = x * x * (3.0 - 2.0 * x)
    segment_local = local[a:b] + ramp[:, None, None] * (local[a] - local[b])[None]
    turn = yaw[b] - yaw[a]
    ground = joints[:, PELVIS].copy()
    ground[:, 2] = 0.0
    step = ground[b] - ground[a]  # the root's displacement over one repetition, in the clip's frame at a
    reps = int(np.ceil((duration_s - a * dt) / (period * dt))) + 1
    pieces = [joints[:a]]
    origin, heading = ground[a].copy(), 0.0
    for _ in range(reps):
        rot = _yaw_matrices(np.array(heading))
        segment_yaw = yaw[a:b] + heading
        seg_ground = origin + (ground[a:b] - ground[a]) @ rot.T
        pieces.append(np.einsum("tij,tkj->tki", _yaw_matrices(segment_yaw), segment_local) + seg_ground[:, None, :])
        origin = origin + rot @ step
        heading += turn
    out = np.concatenate(pieces)
    out = rigidify(out, tree_lengths(joints[a]), clip.name)
    times = clip.start_time_s + dt * np.arange(out.shape[0])
    return MotionClip(clip.name, times, out)
