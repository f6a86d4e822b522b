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
* ``extra_views`` (default None): :class:`ExtraViews`, the O observations of other cameras (a
  team's other drones), each assigned to one frame slot; any number per slot. The per-frame arrays
  above stay the window's own camera, so a window without extra views is exactly today's
  (docs/fusion.md "Several cameras").
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from core.camera import MIN_DEPTH_M, CameraPose, Intrinsics, in_front, in_image, project
from core.observation import InputError, Observation, checked_array
from core.skeleton import BONES, NUM_BONES, NUM_JOINTS, PELVIS


_NO_ANCHORS = np.zeros((0, NUM_JOINTS, 3))
_NO_ANCHORS.setflags(write=False)


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr)
    arr.setflags(write=False)
    return arr


def intrinsics_per_view(value, count: int, name: str) -> tuple[Intrinsics, ...]:
    """``value`` (one :class:`Intrinsics` for all, or a sequence of ``count``) as a tuple of ``count``; InputError naming ``name``."""
    if isinstance(value, Intrinsics):
        return (value,) * count
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise InputError(f"{name}: expected an Intrinsics or a sequence of {count}, got {type(value).__name__}")
    items = tuple(value)
    if len(items) != count or not all(isinstance(i, Intrinsics) for i in items):
        raise InputError(f"{name}: expected {count} Intrinsics, got {len(items)} items")
    return items


def frame_indices(value, count: int, name: str) -> np.ndarray:
    """``value`` as an int array (count,) of non-negative whole numbers; InputError naming ``name``."""
    arr = np.asarray(value)
    if arr.shape != (count,):
        raise InputError(f"{name}: expected shape ({count},), got {arr.shape}")
    if arr.size and not (np.issubdtype(arr.dtype, np.integer) or (np.issubdtype(arr.dtype, np.floating)
                                                                  and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)))):
        raise InputError(f"{name}: must hold whole frame indices, got {arr.dtype} values")
    slots = arr.astype(np.intp)
    if np.any(slots < 0):
        raise InputError(f"{name}: frame indices must be >= 0")
    return slots


@dataclass(frozen=True)
class ExtraViews:
    """Observations of the subject by cameras other than the window's own, O of them (O >= 0).

    Each one is another measurement of the pose of the frame slot it was assigned to (by
    timestamp, :func:`service.fusion.slots.assign_slots`), taken from its own camera: the energy
    sums its projection and lift terms with the own camera's (docs/fusion.md "Several cameras").
    Arrays, read-only:

    * ``keypoints_px`` (O, 15, 2), ``confidence`` (O, 15) in [0, 1]: as the window's.
    * ``lift_world_m`` (O, 15, 3), ``lift_confidence`` (O, 15) in [0, 1]: the view's lift scaled
      to the window's bones and turned into NED (:func:`prepare_frame`), relative to the pelvis.
    * ``camera``: :class:`CameraPose` with batch shape (O,).
    * ``slot`` (O,) int: the frame of the window each view measures, in [0, F) (checked by the window).
    * ``intrinsics``: one :class:`Intrinsics` per view (a single one is repeated): a team's cameras may differ.
    """

    keypoints_px: np.ndarray
    confidence: np.ndarray
    lift_world_m: np.ndarray
    lift_confidence: np.ndarray
    camera: CameraPose = field(repr=False)
    slot: np.ndarray
    intrinsics: tuple[Intrinsics, ...] | Intrinsics = field(default_factory=Intrinsics)

    def __post_init__(self) -> None:
        kp_shape = np.shape(self.keypoints_px)
        if len(kp_shape) != 3:
            raise InputError(f"extra_views.keypoints_px: expected shape (O, 15, 2), got {kp_shape}")
        o = kp_shape[0]
        kp = checked_array("extra_views.keypoints_px", self.keypoints_px, (o, NUM_JOINTS, 2))
        conf = checked_array("extra_views.confidence", self.confidence, (o, NUM_JOINTS))
        lift = checked_array("extra_views.lift_world_m", self.lift_world_m, (o, NUM_JOINTS, 3))
        lconf = checked_array("extra_views.lift_confidence", self.lift_confidence, (o, NUM_JOINTS))
        for name, c in (("extra_views.confidence", conf), ("extra_views.lift_confidence", lconf)):
            if np.any((c < 0) | (c > 1)):
                raise InputError(f"{name}: values must lie in [0, 1]")
        if not isinstance(self.camera, CameraPose) or self.camera.batch_shape != (o,):
            shape = self.camera.batch_shape if isinstance(self.camera, CameraPose) else type(self.camera).__name__
            raise InputError(f"extra_views.camera: expected a CameraPose with batch shape ({o},), got {shape}")
        slots = frame_indices(self.slot, o, "extra_views.slot")
        intrinsics = intrinsics_per_view(self.intrinsics, o, "extra_views.intrinsics")
        for name, arr in (("keypoints_px", kp), ("confidence", conf), ("lift_world_m", lift),
                          ("lift_confidence", lconf), ("slot", slots)):
            object.__setattr__(self, name, _frozen(arr))
        object.__setattr__(self, "intrinsics", intrinsics)

    @classmethod
    def from_checked(cls, **fields) -> ExtraViews:
        """Views from arrays that are already valid (cut or stacked from checked ones), without the checks."""
        views = object.__new__(cls)
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(views, name, value)
        return views

    @classmethod
    def from_frames(cls, frames: Sequence[PreparedFrame], slots) -> ExtraViews:
        """The views of prepared observations (:func:`prepare_frame`, all to the same bones) at frame slots (O,)."""
        frames = list(frames)
        slot = frame_indices(slots, len(frames), "slots")
        if not frames:
            return cls.from_checked(
                keypoints_px=np.zeros((0, NUM_JOINTS, 2)), confidence=np.zeros((0, NUM_JOINTS)),
                lift_world_m=np.zeros((0, NUM_JOINTS, 3)), lift_confidence=np.zeros((0, NUM_JOINTS)),
                camera=CameraPose.from_checked(np.zeros((0, 3)), np.zeros((0, 3, 3))), slot=slot, intrinsics=(),
            )
        if not all(isinstance(f, PreparedFrame) for f in frames):
            raise InputError("frames: expected PreparedFrame items (prepare_frame)")
        observations = [f.observation for f in frames]
        return cls.from_checked(
            keypoints_px=np.stack([o.keypoints_px for o in observations]),
            confidence=np.stack([o.confidence for o in observations]),
            lift_world_m=np.stack([f.lift_world_m for f in frames]),
            lift_confidence=np.stack([f.lift_confidence for f in frames]),
            camera=CameraPose.from_checked(
                np.stack([o.camera.position_m for o in observations]), np.stack([o.camera.rotation for o in observations])
            ),
            slot=slot,
            intrinsics=tuple(o.intrinsics for o in observations),
        )

    @property
    def num_views(self) -> int:
        return self.slot.shape[0]

    @functools.cached_property
    def focal_px(self) -> np.ndarray:
        """(O,) focal length of each view's camera, pixels."""
        return _frozen(np.array([i.focal_px for i in self.intrinsics], dtype=float))

    @functools.cached_property
    def centre_px(self) -> np.ndarray:
        """(O, 2) principal point (cx, cy) of each view's camera, pixels."""
        return _frozen(np.array([(i.cx_px, i.cy_px) for i in self.intrinsics], dtype=float).reshape(-1, 2))

    @functools.cached_property
    def image_size_px(self) -> np.ndarray:
        """(O, 2) image width and height of each view's camera, pixels."""
        return _frozen(np.array([(i.width_px, i.height_px) for i in self.intrinsics], dtype=float).reshape(-1, 2))

    def select(self, index, slot: np.ndarray | None = None) -> ExtraViews:
        """The views ``index`` (an index array or a boolean mask over O), with their slots replaced by ``slot`` when given."""
        idx = np.arange(self.num_views)[np.asarray(index)]
        return ExtraViews.from_checked(
            keypoints_px=self.keypoints_px[idx], confidence=self.confidence[idx], lift_world_m=self.lift_world_m[idx],
            lift_confidence=self.lift_confidence[idx], camera=self.camera[idx],
            slot=np.array(self.slot[idx] if slot is None else slot, dtype=np.intp),
            intrinsics=tuple(self.intrinsics[i] for i in idx),
        )

    def concatenate(self, other: ExtraViews) -> ExtraViews:
        """These views followed by ``other``'s."""
        return ExtraViews.from_checked(
            keypoints_px=np.concatenate([self.keypoints_px, other.keypoints_px]),
            confidence=np.concatenate([self.confidence, other.confidence]),
            lift_world_m=np.concatenate([self.lift_world_m, other.lift_world_m]),
            lift_confidence=np.concatenate([self.lift_confidence, other.lift_confidence]),
            camera=CameraPose.from_checked(
                np.concatenate([self.camera.position_m, other.camera.position_m]),
                np.concatenate([self.camera.rotation, other.camera.rotation]),
            ),
            slot=np.concatenate([self.slot, other.slot]),
            intrinsics=self.intrinsics + other.intrinsics,
        )

    def slot_sum(self, num_frames: int) -> np.ndarray:
        """(F, O) :func:`slot_sum_matrix` of the views' slots."""
        return slot_sum_matrix(self.slot, num_frames)


def slot_sum_matrix(slot: np.ndarray, num_frames: int) -> np.ndarray:
    """(F, O) one-hot ``S`` with ``S[f, o] = 1`` where view o measures frame f (``slot`` (O,)): ``S @ x`` sums
    per-view rows (O, ...) into their frames, one matrix product rather than a scatter-add loop."""
    s = np.zeros((num_frames, slot.shape[0]))
    s[slot, np.arange(slot.shape[0])] = 1.0
    return s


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
    extra_views: ExtraViews | None = None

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
        object.__setattr__(self, "extra_views", _checked_extra_views(self.extra_views, n))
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
    def num_extra_views(self) -> int:
        """How many observations of other cameras the window holds (:class:`ExtraViews`; 0 without)."""
        return 0 if self.extra_views is None else self.extra_views.num_views

    def with_extra_views(self, extra_views: ExtraViews | None) -> WindowData:
        """This window with ``extra_views`` in place of its own (slots checked here, nothing else re-validated)."""
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        fields["extra_views"] = _checked_extra_views(extra_views, self.num_frames)
        return WindowData.from_checked(**fields)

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
        """The window of frames ``index`` (a slice), without anchors; no re-validation (slices of checked arrays stay valid).

        Extra views of the kept frames are kept (their slots renumbered), the others dropped.
        """
        extra = None
        if self.extra_views is not None:
            kept = np.arange(self.num_frames)[index]
            renumbered = np.full(self.num_frames, -1)
            renumbered[kept] = np.arange(kept.size)
            slots = renumbered[self.extra_views.slot]
            extra = self.extra_views.select(slots >= 0, slots[slots >= 0]) if np.any(slots >= 0) else None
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
            extra_views=extra,
        )

    def with_unmeasured_frames(self, times_s: np.ndarray, cameras: CameraPose | None = None) -> "WindowData":
        """This window followed by M = len(``times_s``) frames without measurements (all confidences 0, not observed).

        Their cameras are ``cameras`` (batch (M,)) or, by default, the last camera again (it does
        not enter the energy while the confidences are zero). The times and cameras must already
        be checked: nothing is re-validated. Anchors and extra views are kept.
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
            extra_views=self.extra_views,
        )

    @classmethod
    def from_checked(cls, **fields) -> "WindowData":
        """A window from arrays that are already valid (built from a checked window), without the checks.

        For the planner's per-decision windows, where the checks cost more than the arithmetic.
        The arrays are taken over and made read-only in place; ``anchor_poses_m`` and
        ``extra_views`` default to none (views with O = 0 are stored as None).
        """
        window = object.__new__(cls)
        fields.setdefault("anchor_poses_m", _NO_ANCHORS)
        extra = fields.get("extra_views")
        fields["extra_views"] = None if extra is None or extra.num_views == 0 else extra
        n = fields["times_s"].shape[0]
        fields.setdefault("contact_d_m", np.zeros(n))
        fields.setdefault("contact_weight", np.zeros(n))
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(window, name, value)
        return window


def _checked_extra_views(extra_views, num_frames: int) -> ExtraViews | None:
    """``extra_views`` checked against a window of ``num_frames`` frames; None for none (or O = 0)."""
    if extra_views is None:
        return None
    if not isinstance(extra_views, ExtraViews):
        raise InputError(f"extra_views: expected ExtraViews or None, got {type(extra_views).__name__}")
    if extra_views.num_views and int(extra_views.slot.max()) >= num_frames:
        raise InputError(f"extra_views.slot: frame indices must be < {num_frames} (the window's frames), got {int(extra_views.slot.max())}")
    return extra_views if extra_views.num_views else None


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
    which offsets the 2D noise's pull towards it; docs/results.md (2026-12-14, "where the depth error
    comes from") measures both and why the default keeps this form. The denominator is kept >= a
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
    extra_views: ExtraViews | None = None,
) -> WindowData:
    """A window of the given observations (oldest first) followed by M future frames without measurements.

    M is ``future_cameras.batch_shape[0]`` when cameras are given, else ``num_future`` (default 0),
    in which case the future frames reuse the last camera (it does not enter the energy while
    their confidences are zero). ``future_times_s`` (M,) defaults to continuing the observed
    frame interval (or 0.2 s with one observation). ``lift_noise_std_m``: see :func:`lift_scale`.
    ``extra_views``: other cameras' observations of the window's frames (:class:`ExtraViews`).
    """
    if len(observations) == 0:
        raise InputError("observations: need at least one observation")
    bones = checked_array("bone_lengths_m", bone_lengths_m, (NUM_BONES,))
    frames = [prepare_frame(o, bones, lift_noise_std_m) for o in observations]
    return window_from_frames(frames, future_cameras, future_times_s, num_future, anchor_poses_m, extra_views)


def window_from_frames(
    frames: Sequence[PreparedFrame],
    future_cameras: CameraPose | None = None,
    future_times_s=None,
    num_future: int | None = None,
    anchor_poses_m=None,
    extra_views: ExtraViews | None = None,
) -> WindowData:
    """:func:`window_from_observations` from prepared frames (all scaled to the same bones).

    Every array comes from validated observations, so the window is built without re-checking
    them (only the anchors, future times and the extra views' slots given here are checked).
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
    window = observed.with_unmeasured_frames(future_times, future_cameras)
    return window if extra_views is None else window.with_extra_views(extra_views)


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


def with_virtual_views(
    data: WindowData, poses_m, slots, cameras: CameraPose, intrinsics: Intrinsics | Sequence[Intrinsics], margin_px: float = 0.0
) -> WindowData:
    """The window with V more extra views whose measurements are those that ``poses_m`` would give.

    The team's version of :func:`with_virtual_observations`: view v measures frame ``slots[v]``
    from ``cameras[v]`` (batch (V,)) with ``intrinsics`` (one, or one per view); its 2D joints
    are ``Pi(poses_m[slot])`` with confidence 1 where visible (at least 0.1 m in front and in the
    image, ``margin_px`` from its border) and 0 elsewhere, its lift ``poses_m[slot]`` relative to
    its pelvis with confidence 1. ``poses_m`` is (F, 15, 3). Existing extra views are kept, first.
    """
    poses = checked_array("poses_m", poses_m, (data.num_frames, NUM_JOINTS, 3))
    if not isinstance(cameras, CameraPose) or len(cameras.batch_shape) != 1:
        raise InputError(f"cameras: expected a CameraPose with batch shape (V,), got {getattr(cameras, 'batch_shape', type(cameras).__name__)}")
    v = cameras.batch_shape[0]
    slot = frame_indices(slots, v, "slots")
    if v and int(slot.max()) >= data.num_frames:
        raise InputError(f"slots: frame indices must be < {data.num_frames}, got {int(slot.max())}")
    intr = intrinsics_per_view(intrinsics, v, "intrinsics")
    points = poses[slot]
    fields = {"lift_world_m": points - points[:, PELVIS : PELVIS + 1, :], "lift_confidence": np.ones((v, NUM_JOINTS)),
              "camera": cameras, "slot": slot, "intrinsics": intr}
    blank = ExtraViews.from_checked(keypoints_px=np.zeros((v, NUM_JOINTS, 2)), confidence=np.zeros((v, NUM_JOINTS)), **fields)
    px, vis = project_views(points, blank, margin_px)
    views = ExtraViews.from_checked(keypoints_px=px, confidence=vis.astype(float), **fields)
    extra = views if data.extra_views is None else data.extra_views.concatenate(views)
    return data.with_extra_views(extra)


def project_views(points_m: np.ndarray, views: ExtraViews, margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (O, J, 2) of points (O, J, 3) in each view's camera, and whether each is visible (O, J)
    (at least 0.1 m in front, as :func:`core.camera.in_front`, and in that view's image, ``margin_px`` in)."""
    pc = np.matmul(points_m - views.camera.position_m[:, None, :], views.camera.rotation)  # R^T (X - C) per joint
    z = pc[..., 2]
    px = views.focal_px[:, None, None] * pc[..., :2] / np.maximum(z, MIN_DEPTH_M)[..., None] + views.centre_px[:, None, :]
    size = views.image_size_px[:, None, :]
    inside = np.all((px >= margin_px) & (px <= size - margin_px), axis=-1)
    return px, (z >= 0.1) & inside
