"""The data of one fusion window: what the energy is evaluated against.

A window holds F frames, oldest first: the k observed frames and M future ones. Every
measurement is stored per frame; a frame without a measurement simply has zero
confidences (the projection and lift terms vanish there, smoothness and bones remain).

Arrays (F = frames in the window, 15 joints, 14 bones):

* ``keypoints_px`` (F, 15, 2): 2D joints, pixels (u right, v down).
* ``confidence`` (F, 15): projection-term weights in [0, 1]; 0 masks a joint.
* ``lift_world_m`` (F, 15, 3): the lift already scaled and rotated into NED, relative to the
  pelvis: ``m_f * R_f @ lift_fj`` with ``R_f`` = R_world_from_camera and ``m_f`` the
  least-squares scale matching the lift's bone lengths to ``bone_lengths_m``
  (:func:`lift_scale`). The energy compares it with ``X_fj - X_f,pelvis``.
* ``lift_confidence`` (F, 15): lift-term weights in [0, 1]; 0 masks a joint.
* ``camera``: :class:`CameraPose` with batch shape (F,); ``intrinsics`` shared by all frames.
* ``bone_lengths_m`` (14,): calibrated bone lengths, metres.
* ``observed`` (F,) bool: the frame carries a real measurement (False for future frames,
  also when the planner fills them with virtual measurements).
* ``times_s`` (F,): frame times, seconds.
* ``anchor_poses_m`` (A, 15, 3), A >= 0 (default none): fixed poses of the A frames just before the
  window (the fuser passes the last MAP estimates of frames that left it). They enter only the
  smoothness term, as constants, so the window's motion continues the past trajectory.
* ``contact_d_m`` (F,), ``contact_weight`` (F,) in [0, 1] (default zeros: no ground term): the
  down coordinate (NED metres) that the lower ankle of frame f should have when the subject
  stands on the ground, and how much that frame's ground-contact term counts
  (:func:`with_ground_contact`, docs/fusion.md "Ground contact").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from core.camera import CameraPose, Intrinsics, in_front, in_image, project
from core.observation import InputError, Observation, checked_array
from core.skeleton import BONES, NUM_BONES, NUM_JOINTS, PELVIS


_NO_ANCHORS = np.zeros((0, NUM_JOINTS, 3))
_NO_ANCHORS.setflags(write=False)


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class WindowData:
    """Measurements of one window of F frames (shapes in the module docstring); arrays are read-only."""

    keypoints_px: np.ndarray
    confidence: np.ndarray
    lift_world_m: np.ndarray
    lift_confidence: np.ndarray
    camera: CameraPose = field(repr=False)
    intrinsics: Intrinsics
    bone_lengths_m: np.ndarray
    observed: np.ndarray
    times_s: np.ndarray
    anchor_poses_m: np.ndarray | None = None
    contact_d_m: np.ndarray | None = None
    contact_weight: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.keypoints_px).shape[0] if np.ndim(self.keypoints_px) == 3 else None
        if n is None or n < 1:
            raise InputError(f"keypoints_px: expected shape (F, 15, 2) with F >= 1, got {np.shape(self.keypoints_px)}")
        kp = checked_array("keypoints_px", self.keypoints_px, (n, NUM_JOINTS, 2))
        conf = checked_array("confidence", self.confidence, (n, NUM_JOINTS))
        lift = checked_array("lift_world_m", self.lift_world_m, (n, NUM_JOINTS, 3))
        lconf = checked_array("lift_confidence", self.lift_confidence, (n, NUM_JOINTS))
        bones = checked_array("bone_lengths_m", self.bone_lengths_m, (NUM_BONES,))
        times = checked_array("times_s", self.times_s, (n,))
        anchors = checked_array(
            "anchor_poses_m", np.zeros((0, NUM_JOINTS, 3)) if self.anchor_poses_m is None else self.anchor_poses_m,
            (None, NUM_JOINTS, 3),
        )
        contact_d = checked_array("contact_d_m", np.zeros(n) if self.contact_d_m is None else self.contact_d_m, (n,))
        contact_w = checked_array("contact_weight", np.zeros(n) if self.contact_weight is None else self.contact_weight, (n,))
        for name, c in (("confidence", conf), ("lift_confidence", lconf), ("contact_weight", contact_w)):
            if np.any((c < 0) | (c > 1)):
                raise InputError(f"{name}: values must lie in [0, 1]")
        if np.any(bones <= 0):
            raise InputError("bone_lengths_m: must be positive")
        observed = np.asarray(self.observed, dtype=bool)
        if observed.shape != (n,):
            raise InputError(f"observed: expected shape ({n},), got {observed.shape}")
        if self.camera.batch_shape != (n,):
            raise InputError(f"camera: expected batch shape ({n},), got {self.camera.batch_shape}")
        for name, arr in (
            ("keypoints_px", kp), ("confidence", conf), ("lift_world_m", lift), ("lift_confidence", lconf),
            ("bone_lengths_m", bones), ("observed", observed), ("times_s", times), ("anchor_poses_m", anchors),
            ("contact_d_m", contact_d), ("contact_weight", contact_w),
        ):
            object.__setattr__(self, name, _frozen(arr))

    @property
    def num_frames(self) -> int:
        return self.keypoints_px.shape[0]

    @property
    def num_anchor_frames(self) -> int:
        return self.anchor_poses_m.shape[0]

    @property
    def frame_interval_s(self) -> float:
        """The window's frame interval (its smallest time step, :func:`frame_interval`), seconds; 0.2 s (5 Hz) for one frame."""
        return frame_interval(self.times_s)

    def with_ground_contact(self, contact_d_m: np.ndarray, contact_weight: np.ndarray) -> "WindowData":
        """This window with the ground-contact targets and weights (F,) set (checked here, nothing else re-validated)."""
        n = self.num_frames
        d = checked_array("contact_d_m", contact_d_m, (n,))
        w = checked_array("contact_weight", contact_weight, (n,))
        if np.any((w < 0) | (w > 1)):
            raise InputError("contact_weight: values must lie in [0, 1]")
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        fields.update(contact_d_m=_frozen(d), contact_weight=_frozen(w))
        return WindowData.from_checked(**fields)

    def replace(self, **changes) -> "WindowData":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def frames(self, index: slice) -> "WindowData":
        """The window of frames ``index`` (a slice), without anchors; no re-validation (slices of checked arrays stay valid)."""
        return WindowData.from_checked(
            keypoints_px=self.keypoints_px[index],
            confidence=self.confidence[index],
            lift_world_m=self.lift_world_m[index],
            lift_confidence=self.lift_confidence[index],
            camera=self.camera[index],
            intrinsics=self.intrinsics,
            bone_lengths_m=self.bone_lengths_m,
            observed=self.observed[index],
            times_s=self.times_s[index],
            contact_d_m=self.contact_d_m[index],
            contact_weight=self.contact_weight[index],
        )

    def with_unmeasured_frames(self, times_s: np.ndarray, cameras: CameraPose | None = None) -> "WindowData":
        """This window followed by M = len(``times_s``) frames without measurements (all confidences 0, not observed).

        Their cameras are ``cameras`` (batch (M,)) or, by default, the last camera again (it does
        not enter the energy while the confidences are zero). The times and cameras must already
        be checked: nothing is re-validated. Anchors are kept.
        """
        m = len(times_s)
        if cameras is None:
            repeat_last = np.minimum(np.arange(self.num_frames + m), self.num_frames - 1)
            camera = CameraPose.from_checked(self.camera.position_m[repeat_last], self.camera.rotation[repeat_last])
        else:
            camera = CameraPose.from_checked(
                np.concatenate([self.camera.position_m, cameras.position_m]), np.concatenate([self.camera.rotation, cameras.rotation])
            )
        return WindowData.from_checked(
            keypoints_px=np.concatenate([self.keypoints_px, np.zeros((m, NUM_JOINTS, 2))]),
            confidence=np.concatenate([self.confidence, np.zeros((m, NUM_JOINTS))]),
            lift_world_m=np.concatenate([self.lift_world_m, np.zeros((m, NUM_JOINTS, 3))]),
            lift_confidence=np.concatenate([self.lift_confidence, np.zeros((m, NUM_JOINTS))]),
            camera=camera,
            intrinsics=self.intrinsics,
            bone_lengths_m=self.bone_lengths_m,
            observed=np.concatenate([self.observed, np.zeros(m, dtype=bool)]),
            times_s=np.concatenate([self.times_s, times_s]),
            anchor_poses_m=self.anchor_poses_m,
            contact_d_m=np.concatenate([self.contact_d_m, np.zeros(m)]),
            contact_weight=np.concatenate([self.contact_weight, np.zeros(m)]),
        )

    @classmethod
    def from_checked(cls, **fields) -> "WindowData":
        """A window from arrays that are already valid (built from a checked window), without the checks.

        For the planner's per-decision windows, where the checks cost more than the arithmetic.
        The arrays are taken over and made read-only in place; ``anchor_poses_m`` defaults to none.
        """
        window = object.__new__(cls)
        fields.setdefault("anchor_poses_m", _NO_ANCHORS)
        n = fields["times_s"].shape[0]
        fields.setdefault("contact_d_m", np.zeros(n))
        fields.setdefault("contact_weight", np.zeros(n))
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(window, name, value)
        return window


def lift_scale(
    lift_m: np.ndarray, bone_lengths_m: np.ndarray, lift_confidence: np.ndarray | None = None, noise_std_m: float = 0.0
) -> np.ndarray:
    """Least-squares scale m (...,) so that ``m * |lift bone b|`` matches ``bone_lengths_m`` (14,).

    ``m = sum_b L_b |l_b| / (sum_b |l_b|^2 - sum_b k_b s^2)`` over the bones whose two joints
    both have a positive lift confidence; 0 where no bone qualifies (the caller then masks the
    lift). ``s = noise_std_m`` is the lift's per-coordinate noise: noise inflates the lift's
    squared bone lengths by ``k_b s^2`` on average (k_b = 3 per noisy endpoint; the pelvis of a
    pelvis-relative lift is exact), so the plain least-squares scale (s = 0) shrinks the lift by
    8-10 % at 0.05 m and pulls the fused subject towards the camera. This corrects the
    denominator only. The numerator is inflated too (``E|l_b| ~ L_b + k_b s^2 / (3 L_b)``, so by
    ``k_b s^2 / 3`` per bone), so the scale comes out about ``sum_b k_b s^2 / (3 sum_b L_b^2)``
    large: 5 % predicted, 3-7 % measured (CMU 07_05, 0.05 m); it pushes the subject away from the camera,
    which offsets the 2D noise's pull towards it; docs/fusion.md ("Where the depth error comes
    from") measures both and why the default keeps this form. The denominator is kept >= a
    quarter of the plain one. ``lift_m`` is (..., 15, 3) pelvis-relative; ``lift_confidence`` (..., 15).
    """
    lift_m = np.asarray(lift_m, dtype=float)
    lengths = np.linalg.norm(lift_m[..., BONES[:, 0], :] - lift_m[..., BONES[:, 1], :], axis=-1)
    if lift_confidence is None:
        use = np.ones(lengths.shape, dtype=bool)
    else:
        lc = np.asarray(lift_confidence, dtype=float)
        use = (lc[..., BONES[:, 0]] > 0) & (lc[..., BONES[:, 1]] > 0)
    num = np.sum(np.where(use, bone_lengths_m * lengths, 0.0), axis=-1)
    den = np.sum(np.where(use, lengths**2, 0.0), axis=-1)
    if noise_std_m > 0:
        noisy_ends = (BONES[:, 0] != PELVIS).astype(float) + (BONES[:, 1] != PELVIS)
        inflation = np.sum(np.where(use, 3.0 * noisy_ends * noise_std_m**2, 0.0), axis=-1)
        den = np.maximum(den - inflation, 0.25 * den)
    return np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), 0.0)


def scaled_world_lift(
    lift_m, camera: CameraPose, bone_lengths_m, lift_confidence=None, noise_std_m: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The lift (..., 15, 3) (camera frame) re-centred on its pelvis, scaled by :func:`lift_scale` and rotated to NED.

    Returns ``(lift_world_m (..., 15, 3), lift_confidence (..., 15))``; the confidence is zeroed
    where no scale could be found.
    """
    lift = np.asarray(lift_m, dtype=float)
    lift = lift - lift[..., PELVIS : PELVIS + 1, :]
    lc = np.ones(lift.shape[:-1]) if lift_confidence is None else np.asarray(lift_confidence, dtype=float)
    m = lift_scale(lift, bone_lengths_m, lc, noise_std_m)
    world = m[..., None, None] * np.einsum("...ij,...kj->...ki", camera.rotation, lift)
    lc = np.where((m > 0)[..., None], lc, 0.0)
    return world, lc


@dataclass(frozen=True)
class PreparedFrame:
    """One observation readied for windows (:func:`prepare_frame`): its lift re-centred, scaled to
    ``bone_lengths_m`` and turned into NED. The fuser prepares each observation once, on arrival,
    rather than once for every window it is part of.

    * ``lift_world_m`` (15, 3), ``lift_confidence`` (15,) (zeroed where no scale was found), as in
      :func:`scaled_world_lift`; ``bone_lengths_m`` (14,) the bones they were scaled to.
    """

    observation: Observation
    lift_world_m: np.ndarray
    lift_confidence: np.ndarray
    bone_lengths_m: np.ndarray


def prepare_frame(observation: Observation, bone_lengths_m, lift_noise_std_m: float = 0.0) -> PreparedFrame:
    """The window frame of one observation; ``lift_noise_std_m`` as in :func:`lift_scale`."""
    if not isinstance(observation, Observation):
        raise InputError(f"observation: expected an Observation, got {type(observation).__name__}")
    bones = _frozen(checked_array("bone_lengths_m", bone_lengths_m, (NUM_BONES,)))
    lift, lconf = scaled_world_lift(observation.lift_m, observation.camera, bones, observation.lift_confidence, lift_noise_std_m)
    return PreparedFrame(observation, _frozen(lift), _frozen(lconf), bones)


REFERENCE_FRAME_INTERVAL_S = 0.2
"""The frame interval (5 Hz, the paper's) at which the configured smoothness weights hold as written, seconds."""


def frame_interval(times_s: np.ndarray) -> float:
    """The camera's frame interval seen in ``times_s`` (n,): its smallest positive step, seconds
    (:data:`REFERENCE_FRAME_INTERVAL_S` with fewer than two increasing times). The smallest, not a
    typical one: a window that spans dropped frames or a link loss must not read the gap as a slower
    camera (which would take the smoothness away just when the window holds few frames)."""
    if len(times_s) < 2:
        return REFERENCE_FRAME_INTERVAL_S
    steps = np.diff(times_s)
    steps = steps[steps > 0]
    return float(np.min(steps)) if steps.size else REFERENCE_FRAME_INTERVAL_S


def continued_times(times_s: np.ndarray, count: int) -> np.ndarray:
    """``count`` times (s) after ``times_s`` (n,), continuing its last frame interval (0.2 s where there is none)."""
    dt = float(times_s[-1] - times_s[-2]) if len(times_s) > 1 and times_s[-1] > times_s[-2] else REFERENCE_FRAME_INTERVAL_S
    return times_s[-1] + dt * np.arange(1, count + 1)


def window_from_observations(
    observations: Sequence[Observation],
    bone_lengths_m,
    future_cameras: CameraPose | None = None,
    future_times_s=None,
    num_future: int | None = None,
    lift_noise_std_m: float = 0.0,
    anchor_poses_m=None,
) -> WindowData:
    """A window of the given observations (oldest first) followed by M future frames without measurements.

    M is ``future_cameras.batch_shape[0]`` when cameras are given, else ``num_future`` (default 0),
    in which case the future frames reuse the last camera (it does not enter the energy while
    their confidences are zero). ``future_times_s`` (M,) defaults to continuing the observed
    frame interval (or 0.2 s with one observation). ``lift_noise_std_m``: see :func:`lift_scale`.
    """
    if len(observations) == 0:
        raise InputError("observations: need at least one observation")
    bones = checked_array("bone_lengths_m", bone_lengths_m, (NUM_BONES,))
    frames = [prepare_frame(o, bones, lift_noise_std_m) for o in observations]
    return window_from_frames(frames, future_cameras, future_times_s, num_future, anchor_poses_m)


def window_from_frames(
    frames: Sequence[PreparedFrame],
    future_cameras: CameraPose | None = None,
    future_times_s=None,
    num_future: int | None = None,
    anchor_poses_m=None,
) -> WindowData:
    """:func:`window_from_observations` from prepared frames (all scaled to the same bones).

    Every array comes from validated observations, so the window is built without re-checking
    them (only the anchors and future times given here are checked).
    """
    if len(frames) == 0:
        raise InputError("frames: need at least one frame")
    bones = frames[-1].bone_lengths_m
    if any(f.bone_lengths_m is not bones and not np.array_equal(f.bone_lengths_m, bones) for f in frames):
        raise InputError("frames: were prepared with different bone_lengths_m")
    observations = [f.observation for f in frames]
    times = np.array([o.timestamp_s for o in observations])
    if future_cameras is not None:
        m = future_cameras.batch_shape[0] if future_cameras.batch_shape else 0
        if future_cameras.batch_shape != (m,):
            raise InputError(f"future_cameras: expected batch shape (M,), got {future_cameras.batch_shape}")
    else:
        m = int(num_future or 0)
    if future_times_s is None:
        future_times = continued_times(times, m)
    else:
        future_times = checked_array("future_times_s", future_times_s, (m,))
    fields = {}
    if anchor_poses_m is not None:
        fields["anchor_poses_m"] = np.array(checked_array("anchor_poses_m", anchor_poses_m, (None, NUM_JOINTS, 3)))
    observed = WindowData.from_checked(
        keypoints_px=np.stack([o.keypoints_px for o in observations]),
        confidence=np.stack([o.confidence for o in observations]),
        lift_world_m=np.stack([f.lift_world_m for f in frames]),
        lift_confidence=np.stack([f.lift_confidence for f in frames]),
        camera=CameraPose.from_checked(
            np.stack([o.camera.position_m for o in observations]), np.stack([o.camera.rotation for o in observations])
        ),
        intrinsics=observations[-1].intrinsics,
        bone_lengths_m=bones,
        observed=np.ones(len(frames), dtype=bool),
        times_s=times,
        **fields,
    )
    return observed.with_unmeasured_frames(future_times, future_cameras)


def with_virtual_observations(
    data: WindowData, poses_m, frames, cameras: CameraPose | None = None, margin_px: float = 0.0
) -> WindowData:
    """The paper's future-measurement forecast: frames ``frames`` get the measurements that ``poses_m`` would give.

    For each selected frame f (an index array or a boolean mask over F), ``keypoints_px`` becomes
    ``Pi(poses_m[f])`` from ``cameras`` (batch (len(frames),), default: the window's own camera
    of that frame) with confidence 1 where visible (in front and in the image) and 0 elsewhere,
    and ``lift_world_m`` becomes ``poses_m[f]`` relative to its pelvis with lift confidence 1.
    ``poses_m`` is (F, 15, 3) (typically the MAP poses of the window). ``observed`` is unchanged.
    """
    poses = checked_array("poses_m", poses_m, (data.num_frames, NUM_JOINTS, 3))
    idx = np.arange(data.num_frames)[np.asarray(frames)]
    if cameras is None:
        cameras = data.camera[idx]
    if cameras.batch_shape != idx.shape:
        raise InputError(f"cameras: expected batch shape {idx.shape}, got {cameras.batch_shape}")
    kp = np.array(data.keypoints_px)
    conf = np.array(data.confidence)
    lift = np.array(data.lift_world_m)
    lconf = np.array(data.lift_confidence)
    pos = np.array(data.camera.position_m)
    rot = np.array(data.camera.rotation)
    px = project(poses[idx], cameras, data.intrinsics)
    vis = in_front(poses[idx], cameras) & in_image(px, data.intrinsics, margin_px)
    kp[idx] = px
    conf[idx] = vis.astype(float)
    lift[idx] = poses[idx] - poses[idx, PELVIS : PELVIS + 1, :]
    lconf[idx] = 1.0
    pos[idx] = cameras.position_m
    rot[idx] = cameras.rotation
    return data.replace(
        keypoints_px=kp, confidence=conf, lift_world_m=lift, lift_confidence=lconf, camera=CameraPose(pos, rot)
    )
