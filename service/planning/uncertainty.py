"""Uncertainty of the pose estimate if the next image(s) were taken from a candidate camera (paper section 3.2).

For a candidate, the future frames of the window get virtual measurements: the 2D joints are
the forecast pose projected into the candidate camera (confidence 1 where in front and in the
image, 0 elsewhere; with ``UncertaintySettings.view_model`` the learned information weight of the
joint's view instead of 1) and the lift is the forecast pose itself, so their residuals are zero. The
pose covariance is approximated by the inverse of the exact Hessian H_c of the whole energy
(decision weights, :mod:`service.fusion.energy`) at the estimate over all k + M frames (MAP
poses for the observed frames, the forecast for the future ones). The score is a scalar of a
block of Sigma_c = H_c^-1:

* block ``"window"`` (all frames), ``"first_future"`` (frame k) or ``"middle"`` (frame (F - 1) // 2,
  see :func:`middle_frame_index`, the frame the evaluation measures);
* score ``"trace"`` (sum of eigenvalues, the paper's choice, m^2), ``"max_eigenvalue"`` (m^2) or
  ``"logdet"`` (log of the block's determinant, dimensionless up to units).

Regularisation (never NaN, never a crash): the Hessian used is ``H_c + eps I`` with
``eps = UncertaintySettings.tikhonov_eps`` (energy units per m^2, default 1e-9: about 1e-7 of
the weakest curvature of a normal window, so it changes scores by ~1e-7 relative). If that
matrix is still not positive definite (a bone shorter than its calibrated length bends the
bone term's curvature negative across the bone, -2 a_b (L - d) / d, and a large projection
residual can do the same), the candidate is flagged ``regularised`` and, first, that negative
curvature of the compressed bones is left out (:func:`service.planning.hessian.bone_compression_blocks`:
what a weakly constrained window, such as the flight-accuracy profile's, needs in about a quarter
of its decisions, and what keeps them on the fast path). If the Hessian is still not positive
definite, its eigenvalues are replaced by their absolute values, floored at eps (the
"saddle-free" convention: a negative curvature constrains as much as a positive one of the same
size). ``condition_estimate`` is the ratio of the largest to the
smallest squared pivot of the Cholesky factor (a cheap lower bound on the condition number).
A (near-)singular Hessian thus gives finite scores of order 1/eps with a huge condition
estimate; such scores say "unconstrained" and, being dominated by eps, are only reproducible
to a few digits between the two implementations.

Two implementations with identical results (tests: 1e-6 relative):

* :func:`score_candidates_reference`: exact second derivatives by torch autograd of
  :func:`service.fusion.torch_energy.energy_torch`, one candidate at a time, dense inverse.
* :func:`score_candidates`: only the future projection terms depend on the candidate and their
  residuals are zero, so the candidate adds exactly ``U_c = 2 a_p c A^T A`` (3x3 per joint per
  future frame) to a shared Hessian ``[[A, B], [B^T, D]]`` (past block A, future block D). With
  ``G = B^T A^-1`` and the Schur complement ``S_c = D + U_c - B^T A^-1 B`` (45 M square)::

      tr(H_c^-1)      = tr(A^-1) + tr(S_c^-1 (I + G G^T))
      Sigma_c[b, b]   = A^-1[b, b] + G_b^T S_c^-1 G_b      (b a past frame)
      Sigma_c[f, f]   = S_c^-1[f, f]                       (f a future frame)
      logdet(H_c)     = logdet(A) + logdet(S_c)

  A is factorised once per decision; S_c is factorised for all candidates at once (batched).
  With first-difference smoothness (the decision default) H_c is block tridiagonal over frames
  with ``K[i, i+1] I_45`` couplings, and A and S_c are factorised frame by frame
  (:mod:`service.planning.blocktri`: the same pivots as the dense Cholesky); the default score
  (trace of the whole window) follows from the same forward sweep, the other blocks and scores
  from the diagonal blocks of the inverse by Takahashi's recursion; other orders use dense A and S_c.
  The whole-window largest eigenvalue needs ``eigvalsh`` of every full H_c (slower; batched too).

A team (docs/fusion.md "Several cameras"): the other members' planned cameras for the future
frames (:class:`PlannedViews`) get virtual observations too, made as the candidate's are, so a
candidate is scored with the information of every future view together. They do not depend on
the candidate, so they go into the shared Hessian (its future diagonal blocks: ``2 a_p c A^T A``
per visible joint and the lift's ``2 a_l [[I, -I], [-I, I]]`` per view) and both scorers stay as
above. The other members' past observations in the window (``past.extra_views``) count in the
past blocks with their real residuals, as the own camera's do.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from core.camera import MIN_DEPTH_M, CameraPose, Intrinsics, in_front, in_image, project
from service.fusion.energy import FRAME_VARS, EnergyWeights, term_scales, uneven_times
from service.fusion.window import (
    WindowData,
    continued_times,
    frame_indices,
    frame_interval,
    intrinsics_per_view,
    with_virtual_observations,
    with_virtual_views,
)
from core.observation import InputError, checked_array
from core.observation_model import ObservationModel
from core.scene import Scene
from service.planning import blocktri
from service.planning import hessian as hz
from core.skeleton import NUM_JOINTS

BLOCKS = ("window", "first_future", "middle")
SCORES = ("trace", "max_eigenvalue", "logdet")

DECISION_WEIGHTS = EnergyWeights(projection=1e-3, lift=0.1, smoothness=1.0, bone=1.0, smoothness_order=1)
"""The paper's weights for decision making, with its first-difference smoothness (config
``fusion.decision_weights`` and ``planning.decision_smoothness_order`` override them; docs/planning.md
explains why first differences predict the teleport errors better)."""


def middle_frame_index(num_frames: int) -> int:
    """The frame the evaluation measures: ``(num_frames - 1) // 2`` (frame t of a window t-1, t, t+1), as the fuser's."""
    return (num_frames - 1) // 2


@dataclass(frozen=True)
class UncertaintySettings:
    """What the planner minimises: the energy weights, the covariance block, the scalar score, the regulariser."""

    weights: EnergyWeights = DECISION_WEIGHTS
    block: str = "window"
    score: str = "trace"
    tikhonov_eps: float = 1e-9
    visibility_margin_px: float = 0.0
    framing_hold_s: float = 0.0
    """A fixed camera's candidate must keep the subject framed this long after its last step if the
    drone stopped there (:mod:`service.planning.framing`; where none can, those that keep it longest),
    seconds; 0 = not checked."""
    subject_clearance_m: float = 0.0
    """A candidate whose predicted path (its segments from now) comes closer than this to the forecast
    pelvis at the same times is not chosen while another keeps clear, metres; 0 = not checked. The
    safety envelope holds the distance to the *current* estimate; a runner closes in faster than
    that reacts (docs/planning.md "Clearance from the forecast subject")."""
    contact_d_m: float | None = None
    """The down coordinate of an ankle on the ground (``GroundSettings.ankle_d_m``), NED metres: with
    ``weights.ground`` > 0 every frame of the window, observed and forecast, carries the
    ground-contact term (the subject keeps standing on the ground); None = no ground term."""
    occluders: Scene | None = None
    """Obstacles (:class:`core.scene.Scene`, config ``[scene]`` with ``planning.occlusion_aware``): a forecast joint
    whose line of sight from a candidate's camera one of them cuts gives that candidate no projection information
    (its block is zero, as for a joint out of frame); the candidate stays valid. None = nothing hides."""
    view_model: ObservationModel | None = None
    """The detector's learned errors by view (:mod:`core.observation_model`, config ``planning.view_weights``): a
    candidate's virtual projection of a forecast joint counts ``(1 - miss) / std_2d_px^2`` of its view relative
    to the model's average view (:meth:`~core.observation_model.ObservationModel.information_weight`), so a
    candidate from which the detector errs or misses more gets less information. None = every visible joint 1."""

    def __post_init__(self) -> None:
        if self.block not in BLOCKS:
            raise ValueError(f"uncertainty: block must be one of {BLOCKS}, got {self.block!r}")
        if self.score not in SCORES:
            raise ValueError(f"uncertainty: score must be one of {SCORES}, got {self.score!r}")
        if not np.isfinite(self.tikhonov_eps) or self.tikhonov_eps <= 0:
            raise ValueError(f"uncertainty: tikhonov_eps must be finite and > 0, got {self.tikhonov_eps!r}")
        if not np.isfinite(self.visibility_margin_px) or self.visibility_margin_px < 0:
            raise ValueError(f"uncertainty: visibility_margin_px must be >= 0, got {self.visibility_margin_px!r}")
        if not np.isfinite(self.framing_hold_s) or self.framing_hold_s < 0:
            raise ValueError(f"uncertainty: framing_hold_s must be >= 0, got {self.framing_hold_s!r}")
        if not np.isfinite(self.subject_clearance_m) or self.subject_clearance_m < 0:
            raise ValueError(f"uncertainty: subject_clearance_m must be >= 0, got {self.subject_clearance_m!r}")
        if self.weights.robust:
            raise ValueError("uncertainty: the decision energy has no robust (Huber) projection or lift terms; set their thresholds to 0")
        if self.contact_d_m is not None and not np.isfinite(self.contact_d_m):
            raise ValueError(f"uncertainty: contact_d_m must be finite or None, got {self.contact_d_m!r}")
        if self.view_model is not None and not isinstance(self.view_model, ObservationModel):
            raise ValueError(f"uncertainty: view_model must be an ObservationModel or None, got {type(self.view_model).__name__}")

    @property
    def ground_on(self) -> bool:
        return self.contact_d_m is not None and self.weights.ground > 0

    @classmethod
    def from_config(cls, planning: dict, weights: EnergyWeights = DECISION_WEIGHTS, contact_d_m: float | None = None) -> "UncertaintySettings":
        """From the ``[planning]`` table, the decision weights and the ground's ankle target (None: no ground term)."""
        return cls(
            weights=weights,
            block=str(planning["block"]),
            score=str(planning["score"]),
            tikhonov_eps=float(planning["tikhonov_eps"]),
            visibility_margin_px=float(planning["visibility_margin_px"]),
            framing_hold_s=float(planning["framing_hold_s"]),
            subject_clearance_m=float(planning["subject_clearance_m"]),
            contact_d_m=contact_d_m,
        )


@dataclass(frozen=True)
class PlannedViews:
    """The cameras that the other members of a team plan to film the decision's future frames from: V views.

    * ``camera``: :class:`CameraPose` with batch shape (V,).
    * ``frame`` (V,) int: the future frame each view films, 0 = the first future frame (< M,
      checked against the planning window).
    * ``intrinsics``: one :class:`Intrinsics` per view (a single one is repeated).

    A member with a plan of M steps gives M views (:meth:`from_plans`); one whose plan is stale
    holds its position: its current camera for every future frame.
    """

    camera: CameraPose = field(repr=False)
    frame: np.ndarray
    intrinsics: tuple[Intrinsics, ...] | Intrinsics = field(default_factory=Intrinsics)

    def __post_init__(self) -> None:
        if not isinstance(self.camera, CameraPose) or len(self.camera.batch_shape) != 1:
            shape = self.camera.batch_shape if isinstance(self.camera, CameraPose) else type(self.camera).__name__
            raise InputError(f"planned_views.camera: expected a CameraPose with batch shape (V,), got {shape}")
        v = self.camera.batch_shape[0]
        frame = frame_indices(self.frame, v, "planned_views.frame")
        frame.setflags(write=False)
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "intrinsics", intrinsics_per_view(self.intrinsics, v, "planned_views.intrinsics"))

    @classmethod
    def from_plans(cls, cameras: CameraPose, intrinsics: Intrinsics | tuple[Intrinsics, ...] | None = None) -> PlannedViews:
        """The views of P members' plans: ``cameras`` batch (P, M), member p's camera at each future frame;
        ``intrinsics`` one for all or one per member (default: the default camera's)."""
        if not isinstance(cameras, CameraPose) or len(cameras.batch_shape) != 2:
            raise InputError(f"cameras: expected a CameraPose with batch shape (P, M), got {getattr(cameras, 'batch_shape', None)}")
        p, m = cameras.batch_shape
        per_member = intrinsics_per_view(Intrinsics() if intrinsics is None else intrinsics, p, "intrinsics")
        return cls(
            CameraPose(cameras.position_m.reshape(p * m, 3), cameras.rotation.reshape(p * m, 3, 3)),
            np.tile(np.arange(m), p), tuple(i for i in per_member for _ in range(m)),
        )

    @property
    def num_views(self) -> int:
        return self.frame.shape[0]


def _checked_planned(window: PlanningWindow, planned: PlannedViews | None) -> PlannedViews | None:
    """``planned`` checked against the window's M future frames; None for none (or V = 0)."""
    if planned is None:
        return None
    if not isinstance(planned, PlannedViews):
        raise InputError(f"planned_views: expected PlannedViews or None, got {type(planned).__name__}")
    if planned.num_views and int(planned.frame.max()) >= window.num_future:
        raise InputError(f"planned_views.frame: future frame indices must be < {window.num_future}, got {int(planned.frame.max())}")
    return planned if planned.num_views else None


def decision_data(window: "PlanningWindow", settings: UncertaintySettings) -> WindowData:
    """The whole planning window as the decision energy sees it: with the ground contact on every frame when it is on."""
    if not settings.ground_on:
        return window.data
    n = window.num_frames
    return window.data.with_ground_contact(np.full(n, float(settings.contact_d_m)), np.ones(n))


@dataclass(frozen=True)
class PlanningWindow:
    """The point where the Hessian is taken: k observed frames and M forecast ones.

    * ``past``: the k observed frames with their real measurements (no anchor frames).
    * ``poses_m`` (k + M, 15, 3): the MAP poses of the observed frames, then the forecast.
    * ``future_times_s`` (M,), M >= 1: the forecast frames' times.

    ``data`` is the whole window of k + M frames, the future ones without measurements (their
    cameras are placeholders, the last observed one). It is built on first use: the reference
    scorer and the virtual observations need it, the fast scorer reads ``past`` only.
    """

    past: WindowData = field(repr=False)
    poses_m: np.ndarray
    future_times_s: np.ndarray

    def __post_init__(self) -> None:
        if self.past.num_anchor_frames or self.past.num_frames < 1:
            raise InputError("past: a planning window has at least one observed frame and no anchor frames")
        times = checked_array("future_times_s", self.future_times_s, (None,))
        if times.shape[0] < 1:
            raise InputError("future_times_s: need at least one future frame")
        poses = checked_array("poses_m", self.poses_m, (self.past.num_frames + times.shape[0], NUM_JOINTS, 3))
        for name, value in (("future_times_s", times), ("poses_m", poses)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_data(cls, data: WindowData, poses_m, num_future: int) -> "PlanningWindow":
        """A planning window from a whole window ``data`` of k + M frames (its last M the forecast ones), taken as it is."""
        if not 1 <= num_future < data.num_frames:
            raise InputError(f"num_future: must be in [1, {data.num_frames - 1}] for a window of {data.num_frames} frames, got {num_future}")
        if data.num_anchor_frames:
            raise InputError("data: a planning window has no anchor frames")
        k = data.num_frames - num_future
        if data.num_extra_views and int(data.extra_views.slot.max()) >= k:
            raise InputError("data.extra_views: views of the future frames are other members' plans: pass them as PlannedViews")
        window = cls(data.frames(slice(0, k)), poses_m, data.times_s[k:])
        window.__dict__["data"] = data  # the cached property, as given
        return window

    @functools.cached_property
    def data(self) -> WindowData:
        return self.past.with_unmeasured_frames(self.future_times_s)

    @property
    def num_future(self) -> int:
        return self.future_times_s.shape[0]

    @property
    def num_past(self) -> int:
        return self.past.num_frames

    @property
    def frame_interval_s(self) -> float:
        """The frame interval of the whole window (past and future times), seconds (:func:`frame_interval`)."""
        return frame_interval(self.times_s)

    @property
    def times_s(self) -> np.ndarray:
        """(k + M,) the past frames' times, then the forecast frames', seconds."""
        return np.concatenate([self.past.times_s, self.future_times_s])

    @property
    def num_frames(self) -> int:
        return self.past.num_frames + self.future_times_s.shape[0]

    @property
    def future_frames(self) -> np.ndarray:
        return np.arange(self.num_past, self.num_frames)


def planning_window(past: WindowData, past_poses_m, future_poses_m, future_times_s=None) -> PlanningWindow:
    """The window of k observed frames ``past`` (with MAP poses (k, 15, 3)) extended by the forecast (M, 15, 3)."""
    past_poses = checked_array("past_poses_m", past_poses_m, (past.num_frames, NUM_JOINTS, 3))
    future = checked_array("future_poses_m", future_poses_m, (None, NUM_JOINTS, 3))
    m = future.shape[0]
    future_times_s = continued_times(past.times_s, m) if future_times_s is None else checked_array("future_times_s", future_times_s, (m,))
    return PlanningWindow(past, np.concatenate([past_poses, future]), future_times_s)


@dataclass(frozen=True)
class CandidateScores:
    """Scores of C candidates (lower = more certain).

    * ``scores`` (C,): the chosen scalar of the chosen covariance block (finite).
    * ``visible`` (C,) bool: every forecast joint of every future frame is in front of the
      candidate camera and inside its image.
    * ``regularised`` (C,) bool: H_c + eps I was not positive definite (the compressed bones' curvature
      was left out, or the eigenvalue clamp applied: see the module docstring).
    * ``condition_estimate`` (C,): max/min squared Cholesky pivot of the regularised Hessian.
    """

    scores: np.ndarray
    visible: np.ndarray
    regularised: np.ndarray
    condition_estimate: np.ndarray


def _check_cameras(window: PlanningWindow, cameras: CameraPose) -> CameraPose:
    m = window.num_future
    if m == 1 and len(cameras.batch_shape) == 1:
        cameras = CameraPose(cameras.position_m[:, None], cameras.rotation[:, None])
    if len(cameras.batch_shape) != 2 or cameras.batch_shape[1] != m or cameras.batch_shape[0] < 1:
        raise InputError(f"cameras: expected batch shape (C, {m}) (or (C,) when M = 1), got {cameras.batch_shape}")
    return cameras


def _visibility(window: PlanningWindow, cameras: CameraPose, margin_px: float) -> np.ndarray:
    """Per-joint visibility (C, M, 15) of the forecast poses in the candidate cameras, as in with_virtual_observations."""
    future = window.poses_m[window.future_frames]
    pts = np.broadcast_to(future, cameras.batch_shape + future.shape[-2:])
    px = project(pts, cameras, window.past.intrinsics)
    return in_front(pts, cameras) & in_image(px, window.past.intrinsics, margin_px)


def visible_candidates(window: PlanningWindow, cameras: CameraPose, margin_px: float = 0.0) -> np.ndarray:
    """(C,) bool: every forecast joint of every future frame is in front of the candidate's cameras (C, M) and in its image."""
    return np.all(_visibility(window, _check_cameras(window, cameras), margin_px), axis=(1, 2))


def _block_slice(window: PlanningWindow, block: str) -> slice:
    if block == "window":
        return slice(0, window.num_frames * FRAME_VARS)
    frame = window.num_past if block == "first_future" else middle_frame_index(window.num_frames)
    return slice(frame * FRAME_VARS, (frame + 1) * FRAME_VARS)


def _scalar(sigma_block: np.ndarray, score: str) -> np.ndarray:
    """Score (...,) of covariance blocks (..., b, b)."""
    if score == "trace":
        return np.trace(sigma_block, axis1=-2, axis2=-1)
    if score == "max_eigenvalue":
        return np.linalg.eigvalsh(sigma_block)[..., -1]
    return np.linalg.slogdet(sigma_block)[1]


def dense_score(hessian: np.ndarray, window: PlanningWindow, settings: UncertaintySettings,
                compression: np.ndarray | None = None) -> tuple[float, bool, float]:
    """Score, regularised flag and condition estimate of one dense Hessian (n, n) (the reference path).

    ``compression`` (n, n): the compressed bones' negative curvature (:func:`compression_dense`), left out
    when the Hessian is not positive definite before the eigenvalue clamp is tried (None: the clamp at once)."""
    eps = settings.tikhonov_eps
    h = 0.5 * (hessian + hessian.T) + eps * np.eye(hessian.shape[0])
    attempts = [(h, False)] + ([] if compression is None or not np.any(compression) else [(h - compression, True)])
    for matrix, regularised in attempts:
        try:
            chol = np.linalg.cholesky(matrix)
        except np.linalg.LinAlgError:
            continue
        pivots = np.diag(chol) ** 2
        sigma = np.linalg.inv(matrix)
        logdet_h = float(np.sum(np.log(pivots)))
        break
    else:
        w, v = np.linalg.eigh(h)
        w = np.maximum(np.abs(w), eps)  # saddle-free: negative curvature counts by its magnitude
        pivots = w
        sigma = (v / w) @ v.T
        logdet_h = float(np.sum(np.log(w)))
        regularised = True
    sigma = 0.5 * (sigma + sigma.T)
    cond = float(np.max(pivots) / np.min(pivots))
    sl = _block_slice(window, settings.block)
    if settings.block == "window" and settings.score == "logdet":
        value = -logdet_h
    else:
        value = float(_scalar(sigma[sl, sl], settings.score))
    return value, regularised, cond


def reference_hessians(window: PlanningWindow, cameras: CameraPose, settings: UncertaintySettings = UncertaintySettings(),
                       planned_views: PlannedViews | None = None) -> np.ndarray:
    """Exact Hessians (C, n, n) by torch autograd of the energy with each candidate's virtual observations, one at a time
    (and the other members' ``planned_views``, virtual extra views of the future frames, when given)."""
    import torch

    from service.fusion.torch_energy import energy_torch, window_tensors

    cameras = _check_cameras(window, cameras)
    planned = _checked_planned(window, planned_views)
    n_var = window.num_frames * FRAME_VARS
    x0 = torch.tensor(np.array(window.poses_m), dtype=torch.float64)
    out = np.zeros((cameras.batch_shape[0], n_var, n_var))
    data = decision_data(window, settings)
    if planned is not None:
        data = with_virtual_views(data, window.poses_m, window.num_past + planned.frame, planned.camera, planned.intrinsics,
                                  settings.visibility_margin_px)
    weights = view_weights(window, cameras, settings)
    for c in range(cameras.batch_shape[0]):
        data_c = with_virtual_observations(data, window.poses_m, window.future_frames, cameras[c], settings.visibility_margin_px)
        if weights is not None:
            conf = np.array(data_c.confidence)
            conf[window.future_frames] *= weights[c]
            data_c = data_c.replace(confidence=conf)
        tensors = window_tensors(data_c)
        h = torch.autograd.functional.hessian(lambda x: energy_torch(x, data_c, settings.weights, tensors), x0, vectorize=True)
        out[c] = h.reshape(n_var, n_var).numpy()
    return out


def compression_blocks(window: PlanningWindow, settings: UncertaintySettings) -> np.ndarray:
    """The compressed bones' negative curvature (F, 45, 45) over the window's poses, at the decision weights'
    bone scale (:func:`~service.planning.hessian.bone_compression_blocks`)."""
    scales = term_scales(settings.weights, window.num_frames, frame_interval_s=window.frame_interval_s)
    return hz.bone_compression_blocks(window.poses_m, window.past.bone_lengths_m, scales.bone)


def compression_dense(window: PlanningWindow, settings: UncertaintySettings) -> np.ndarray:
    """:func:`compression_blocks` as one dense (n, n) matrix (the reference path)."""
    return hz.assemble_dense(compression_blocks(window, settings), np.zeros((window.num_frames, window.num_frames)))


def scores_from_hessians(hessians: np.ndarray, window: PlanningWindow, visible: np.ndarray, settings: UncertaintySettings) -> CandidateScores:
    """Candidate scores from dense Hessians (C, n, n), one :func:`dense_score` each (the reference path)."""
    compression = compression_dense(window, settings)
    out = np.array([dense_score(h, window, settings, compression) for h in hessians], dtype=float).reshape(-1, 3)
    return CandidateScores(out[:, 0], np.asarray(visible, dtype=bool), out[:, 1].astype(bool), out[:, 2])


def score_candidates_reference(window: PlanningWindow, cameras: CameraPose, settings: UncertaintySettings = UncertaintySettings(),
                               planned_views: PlannedViews | None = None) -> CandidateScores:
    """Reference scores: torch autograd Hessian of the energy with each candidate's virtual observations, one at a time.

    ``cameras``: batch (C, M) (or (C,) when M = 1), the camera of each future frame per candidate;
    ``planned_views``: the other members' planned cameras (:class:`PlannedViews`; None: a lone drone).
    """
    cameras = _check_cameras(window, cameras)
    hessians = reference_hessians(window, cameras, settings, planned_views)
    return scores_from_hessians(hessians, window, visible_candidates(window, cameras, settings.visibility_margin_px), settings)


def shared_window(window: PlanningWindow, margin_px: float = 0.0) -> WindowData:
    """The window with the candidate-independent virtual measurements: future lift set, future projection off."""
    data = with_virtual_observations(window.data, window.poses_m, window.future_frames, None, margin_px)
    conf = np.array(data.confidence)
    conf[window.future_frames] = 0.0
    return data.replace(confidence=conf)


def candidate_projection_blocks(window: PlanningWindow, cameras: CameraPose, settings: UncertaintySettings) -> tuple[np.ndarray, np.ndarray]:
    """U_c per joint (C, M, 15, 3, 3) and per-joint visibility (C, M, 15) of each candidate's future projections.

    One camera-frame transform serves both, as in :func:`with_virtual_observations` (visible =
    at least 0.1 m in front and inside the image) and
    :func:`service.planning.hessian.projection_gauss_newton_blocks` (``2 a_p c A^T A``; a visible
    joint is never depth-clamped, and an invisible one has c = 0).
    """
    intr = window.past.intrinsics
    future = window.poses_m[window.num_past :]
    a_p = term_scales(settings.weights, window.num_frames, frame_interval_s=window.frame_interval_s).projection
    return _virtual_projection_blocks(
        future[None], cameras, intr.focal_px, (intr.cx_px, intr.cy_px), (intr.width_px, intr.height_px),
        settings.visibility_margin_px, a_p, settings.occluders, view_weights(window, cameras, settings),
    )


def view_weights(window: PlanningWindow, cameras: CameraPose, settings: UncertaintySettings) -> np.ndarray | None:
    """(C, M, 15) the learned model's information weight of each forecast joint from each candidate camera (batch
    (C, M)), or None without ``settings.view_model``."""
    if settings.view_model is None:
        return None
    future = window.poses_m[window.num_past :]
    return settings.view_model.information_weight(cameras.position_m, np.broadcast_to(future, cameras.batch_shape + future.shape[-2:]))


def planned_view_blocks(window: PlanningWindow, planned: PlannedViews, settings: UncertaintySettings) -> tuple[np.ndarray, np.ndarray]:
    """``2 a_p c A^T A`` per joint (V, 15, 3, 3) and per-joint visibility (V, 15) of the other members' planned
    views (:func:`candidate_projection_blocks` for each view's camera and intrinsics at its future frame's forecast)."""
    points = window.poses_m[window.num_past + planned.frame]  # (V, 15, 3)
    focal = np.array([i.focal_px for i in planned.intrinsics], dtype=float)[:, None]
    centre = np.array([(i.cx_px, i.cy_px) for i in planned.intrinsics], dtype=float)[:, None, :]
    size = np.array([(i.width_px, i.height_px) for i in planned.intrinsics], dtype=float)[:, None, :]
    a_p = term_scales(settings.weights, window.num_frames, frame_interval_s=window.frame_interval_s).projection
    return _virtual_projection_blocks(points, planned.camera, focal, centre, size, settings.visibility_margin_px, a_p)


def _virtual_projection_blocks(points: np.ndarray, cameras: CameraPose, f, centre, size, margin: float, a_p: float,
                               occluders: Scene | None = None, joint_weight: np.ndarray | None = None):
    """``2 a_p c A^T A`` (..., 15, 3, 3) and visibility (..., 15) of points (..., 15, 3) in cameras (...,) where the
    residual is zero (virtual observations); ``f`` (a number or (..., 1)), ``centre`` and ``size`` ((2,) or (..., 1, 2)),
    pixels, describe the cameras. ``occluders``: the joints they hide get a zero block (visibility stays in-frame);
    ``joint_weight`` (..., 15): c of each visible joint (None: 1)."""
    rot = cameras.rotation  # (..., 3, 3), R_world_from_camera: its columns are the camera axes
    pc = (points - cameras.position_m[..., None, :]) @ rot  # (..., 15, 3): R^T (X - C) per joint
    z = pc[..., 2]
    zc = np.maximum(z, MIN_DEPTH_M)
    xy_z = pc[..., :2] / zc[..., None]  # (..., 15, 2)
    px = np.asarray(f)[..., None] * xy_z + centre  # (..., 15, 2): u, v
    inside = (px >= margin) & (px <= np.subtract(size, margin))
    visible = (z >= _IN_FRONT_M) & inside.all(axis=-1)
    axes = np.swapaxes(rot, -1, -2)[..., None, :, :]  # (..., 1, 3, 3): rows = camera x, y, z axes in NED
    # dPi/dX rows (f / z) (axis_x - x/z axis_z), (f / z) (axis_y - y/z axis_z): (..., 15, 2, 3)
    jac = (f / zc)[..., None, None] * (axes[..., :2, :] - xy_z[..., None] * axes[..., 2:, :])
    seen = visible
    if occluders is not None and not occluders.empty:
        seen = visible & ~occluders.sight_blocked(np.broadcast_to(cameras.position_m[..., None, :], pc.shape), points)
    weight = np.where(seen, 2.0 * a_p, 0.0)
    if joint_weight is not None:
        weight = weight * joint_weight
    wjac = weight[..., None, None] * jac
    return np.swapaxes(wjac, -1, -2) @ jac, visible


@dataclass(frozen=True)
class SharedFactorisation:
    """What every candidate of one decision shares (see the module docstring).

    ``frame_blocks`` (F, 45, 45) and ``coupling`` (F, F) define the candidate-independent
    Hessian (:func:`service.planning.hessian.assemble_dense`; ``shared_dense`` assembles it, eps
    included); ``a_inv`` (n_p, n_p) is the inverse of its regularised past block (empty when that
    block is not positive definite), ``a_trace`` its trace; ``coupled`` the slice of future
    variables that the smoothness couples to the past (the first frames), ``g`` (len, n_p)
    their rows of G = B^T A^-1 (the others are zero), ``ggt`` = g g^T; ``schur0`` (n_f, n_f)
    = D - B^T A^-1 B + eps I.
    """

    frame_blocks: np.ndarray
    coupling: np.ndarray
    tikhonov_eps: float
    a_inv: np.ndarray
    a_trace: float
    a_logdet: float
    a_pivots: np.ndarray
    coupled: slice
    g: np.ndarray
    ggt: np.ndarray
    schur0: np.ndarray

    @property
    def shared_dense(self) -> np.ndarray:
        """The regularised candidate-independent Hessian (n, n), dense (the slow paths only)."""
        return _shared_dense(self.frame_blocks, self.coupling, self.tikhonov_eps)


def _banded(blocks: np.ndarray, coupling: np.ndarray) -> np.ndarray:
    """Dense (F*45, F*45) from diagonal blocks (F, 45, 45) and the coupling (F, F) off the diagonal (x I_45)."""
    n = blocks.shape[0]
    h = np.multiply.outer(coupling, _EYE_FRAME).transpose(0, 2, 1, 3)  # (F, 45, F, 45)
    frames = np.arange(n)
    h[frames, :, frames, :] = blocks
    return h.reshape(n * FRAME_VARS, n * FRAME_VARS)


def shared_frame_blocks(window: PlanningWindow, settings: UncertaintySettings,
                        planned_views: PlannedViews | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal blocks (F, 45, 45) and frame coupling K (F, F) of the candidate-independent Hessian (no eps).

    Built from arrays (no intermediate window): past frames with their projection, lift, bone
    and smoothness terms (and their extra views' projection and lift terms); future frames with
    the virtual lift (confidence 1, as :func:`with_virtual_observations` sets it), bone and
    smoothness terms, and the other members' ``planned_views`` (virtual projection and lift).
    """
    past, k, n = window.past, window.num_past, window.num_frames
    planned = _checked_planned(window, planned_views)
    dt = window.frame_interval_s
    scales = term_scales(settings.weights, n, frame_interval_s=dt)
    times = uneven_times(window.times_s)
    coupling = hz.smoothness_coupling(settings.weights, n, frame_interval_s=dt, times_s=None if times is None else tuple(times.tolist()))
    proj = hz.projection_hessian_blocks(
        window.poses_m[:k], past.camera, past.intrinsics, past.keypoints_px, past.confidence, scales.projection
    )
    lift_conf = np.concatenate([past.lift_confidence, np.ones((n - k, NUM_JOINTS))])
    if past.extra_views is not None:
        lift_conf[:k] += hz.view_lift_confidence(past.extra_views, k)
    if planned is not None:
        np.add.at(lift_conf, k + planned.frame, 1.0)
    blocks = hz.frame_blocks_from_parts(window.poses_m, past.bone_lengths_m, lift_conf, np.diag(coupling), scales, proj, np.arange(k))
    if past.extra_views is not None:
        views = past.extra_views
        hz.add_view_blocks(blocks, hz.view_projection_hessian_blocks(window.poses_m[:k], views, scales.projection), views.slot)
    if planned is not None:
        hz.add_view_blocks(blocks, planned_view_blocks(window, planned, settings)[0], k + planned.frame)
    if settings.ground_on:
        hz.add_ground_hessian(blocks, window.poses_m, np.full(n, float(settings.contact_d_m)), np.ones(n), scales.ground,
                              settings.weights.ground_huber_m)
    return blocks, coupling


def factorise_shared(window: PlanningWindow, settings: UncertaintySettings, planned_views: PlannedViews | None = None) -> SharedFactorisation:
    """Factorise the candidate-independent Hessian once per decision, densely (any smoothness order).

    The past block A is factorised densely (LAPACK Cholesky + inverse); the smoothness couples it to the future
    only through ``K[p, f] I_45`` between the last past and first future frames, so the Schur
    correction and G are small products with those rows of A^-1.
    """
    return _factorise_dense(window, settings, *shared_frame_blocks(window, settings, planned_views))


def _factorise_dense(window: PlanningWindow, settings: UncertaintySettings, blocks: np.ndarray, coupling: np.ndarray) -> SharedFactorisation:
    import torch

    k = window.num_past
    eps = settings.tikhonov_eps
    a = _banded(blocks[:k], coupling[:k, :k])
    a[_diag(a.shape[0])] += eps
    d = _banded(blocks[k:], coupling[k:, k:])
    d[_diag(d.shape[0])] += eps
    chol, info = torch.linalg.cholesky_ex(torch.from_numpy(a))
    if int(info) != 0:
        empty = np.empty((0, 0))
        return SharedFactorisation(blocks, coupling, eps, empty, 0.0, 0.0, np.empty(0), slice(0, 0), empty, empty, empty)
    a_inv = torch.cholesky_inverse(chol).numpy()
    pivots = np.diagonal(chol.numpy()) ** 2
    k_pf = coupling[:k, k:]
    past_rows = np.flatnonzero(np.any(k_pf != 0.0, axis=1))  # past frames coupled to the future (the last ones)
    future_cols = np.flatnonzero(np.any(k_pf != 0.0, axis=0))  # future frames coupled to the past (the first ones)
    nc = int(future_cols.max()) + 1 if future_cols.size else 0  # a prefix of the future frames
    kb = k_pf[past_rows, :nc]  # (P, nc): B = kb kron I_45 on (past_rows, first nc future frames)
    a4 = a_inv.reshape(k, FRAME_VARS, k * FRAME_VARS)
    g = np.tensordot(kb, a4[past_rows], axes=([0], [0])).reshape(nc * FRAME_VARS, k * FRAME_VARS)  # B^T A^-1
    rows = (past_rows[:, None] * FRAME_VARS + np.arange(FRAME_VARS)).reshape(-1)
    b_dense = np.kron(kb, _EYE_FRAME)  # (P * 45, nc * 45)
    d[: nc * FRAME_VARS, : nc * FRAME_VARS] -= g[:, rows] @ b_dense
    schur0 = 0.5 * (d + d.T)
    return SharedFactorisation(
        blocks, coupling, eps, a_inv, float(np.trace(a_inv)), float(np.sum(np.log(pivots))), pivots,
        slice(0, nc * FRAME_VARS), g, g @ g.T, schur0,
    )


def _scatter_future(u: np.ndarray) -> np.ndarray:
    """(C, M, 15, 3, 3) per-joint blocks -> (C, 45 M, 45 M) block-diagonal matrices."""
    c, m = u.shape[:2]
    out = np.zeros((c, m * NUM_JOINTS, 3, m * NUM_JOINTS, 3))
    idx = np.arange(m * NUM_JOINTS)
    out[:, idx, :, idx, :] = np.moveaxis(u.reshape(c, m * NUM_JOINTS, 3, 3), 1, 0)
    return out.reshape(c, m * FRAME_VARS, m * FRAME_VARS)


def score_candidates(window: PlanningWindow, cameras: CameraPose, settings: UncertaintySettings = UncertaintySettings(),
                     planned_views: PlannedViews | None = None) -> CandidateScores:
    """Fast scores, equal to :func:`score_candidates_reference`: shared factorisation + batched Schur complements.

    ``cameras``: batch (C, M) (or (C,) when M = 1), the camera of each future frame per candidate.
    ``planned_views``: the other members' planned cameras (:class:`PlannedViews`), folded into the
    shared Hessian (None: a lone drone, today's scores exactly).
    With first-difference smoothness (the decision default) the window Hessian is block
    tridiagonal over frames with ``K[i, i+1] I_45`` couplings, and both the past block and the
    candidates' Schur complements are factorised and inverted frame by frame
    (:mod:`service.planning.blocktri`); otherwise the past block and the Schur complements are
    dense. The Cholesky factorisations and inverses use torch's LAPACK bindings (batched over
    candidates); everything else is numpy.
    """
    cameras = _check_cameras(window, cameras)
    u, visible = candidate_projection_blocks(window, cameras, settings)
    blocks, coupling = shared_frame_blocks(window, settings, planned_views)

    def batched(frame_blocks: np.ndarray, u_some: np.ndarray):
        if settings.weights.smoothness_order == 1:  # first differences couple neighbouring frames only: K is tridiagonal
            return _scores_tridiagonal(window, settings, frame_blocks, coupling, u_some)
        return _scores_dense(window, settings, _factorise_dense(window, settings, frame_blocks, coupling), u_some)

    scores, ok, cond = batched(blocks, u)
    regularised = ~ok
    if not ok.all():  # not positive definite (module docstring): without the compressed bones' curvature, batched
        compression = compression_blocks(window, settings)
        if np.any(compression):
            bad = np.flatnonzero(~ok)
            again, ok_again, cond_again = batched(blocks - compression, u[bad])
            fixed = bad[ok_again]
            scores[fixed], cond[fixed], ok[fixed] = again[ok_again], cond_again[ok_again], True
        dense = _shared_dense(blocks, coupling, settings.tikhonov_eps)
        for c in np.flatnonzero(~ok):  # still not (rare): the documented eigenvalue clamp, dense
            scores[c], _, cond[c] = _dense_candidate(window, settings, dense, u[c])
    return CandidateScores(scores, visible.all(axis=(1, 2)), regularised, cond)


def _dense_candidate(window: PlanningWindow, settings: UncertaintySettings, shared_dense: np.ndarray, u_c: np.ndarray) -> tuple[float, bool, float]:
    """One candidate through :func:`dense_score`'s eigenvalue clamp (its Hessian is not positive definite, even
    without the compressed bones' curvature)."""
    h = _with_candidate(shared_dense, window, u_c)
    h[np.diag_indices_from(h)] -= settings.tikhonov_eps  # dense_score adds it back
    return dense_score(h, window, settings)


def _scores_dense(window: PlanningWindow, settings: UncertaintySettings, shared: SharedFactorisation, u: np.ndarray):
    """Scores, positive-definite flags and condition estimates (C,) through dense Schur complements (any smoothness
    order); a candidate flagged False has no score yet (:func:`score_candidates` takes it on)."""
    import torch

    n_c = u.shape[0]
    scores = np.zeros(n_c)
    cond = np.zeros(n_c)
    ok = np.zeros(n_c, dtype=bool)
    if shared.a_inv.size:
        mj = window.num_future * NUM_JOINTS
        schur = np.empty((n_c,) + shared.schur0.shape)
        schur[:] = shared.schur0
        joints = np.arange(mj)
        schur.reshape(n_c, mj, 3, mj, 3)[:, joints, :, joints, :] += np.moveaxis(u.reshape(n_c, mj, 3, 3), 1, 0)
        chol, info = torch.linalg.cholesky_ex(torch.from_numpy(schur))
        ok = info.numpy() == 0
        if ok.any():
            chol_ok = chol if ok.all() else chol[torch.from_numpy(ok)]
            s_piv = np.diagonal(chol_ok.numpy(), axis1=-2, axis2=-1) ** 2
            cond[ok] = np.maximum(s_piv.max(-1), shared.a_pivots.max()) / np.minimum(s_piv.min(-1), shared.a_pivots.min())
            scores[ok] = _fast_scores(window, settings, shared, chol_ok, s_piv, u[ok])
    return scores, ok, cond


def _scores_tridiagonal(window: PlanningWindow, settings: UncertaintySettings, blocks: np.ndarray, coupling: np.ndarray, u: np.ndarray):
    """Scores, positive-definite flags and condition estimates (C,) when K is tridiagonal (first differences), frame
    by frame; a candidate flagged False has no score yet (:func:`score_candidates` takes it on).

    Past block A (frames 0..k-1) is eliminated once. The only coupling to the future is beta I
    between frames k-1 and k (beta = K[k-1, k]), so the candidates' Schur complements are block
    tridiagonal with first block T_k + U_c,k - beta^2 A^-1[k-1, k-1].

    The default score (trace of the whole window) continues the forward sweep of
    :func:`~service.planning.blocktri.inverse_trace` from the past into each candidate's future
    frames (no backward sweep; the past hands on A^-1[k-1, k-1] and its V). The other blocks and
    scores take the diagonal blocks of A^-1, its last block column C_m = A^-1[m, k-1] and the
    selected inverse of S, with G_m = beta C_m^T::

        Sigma_c[m, m] = A^-1[m, m] + beta^2 C_m S^-1[0, 0] C_m^T   (m a past frame)
    """
    n_c, m_f = u.shape[:2]
    k = window.num_past
    eps = settings.tikhonov_eps
    regularised_blocks = blocks + eps * _EYE_FRAME
    scores = np.zeros(n_c)
    cond = np.zeros(n_c)
    ok = np.zeros(n_c, dtype=bool)
    block, score = settings.block, settings.score
    window_trace = block == "window" and score == "trace"
    couplings = np.diagonal(coupling, 1)
    beta, past_betas, future_betas = couplings[k - 1], couplings[: k - 1], couplings[k:]
    if window_trace:
        past = blocktri.inverse_trace(regularised_blocks[:k], past_betas, last_inverse=True)
        last_inverse = past.last_inverse
    else:
        past = blocktri.factorise(regularised_blocks[:k], past_betas)
        if past.ok:
            a_sigma, a_column = blocktri.selected_inverse(past, last_column=True)
            last_inverse = a_sigma[k - 1]
    if past.ok:
        first = regularised_blocks[k:]
        first[0] -= beta**2 * last_inverse
        t = np.empty((n_c, m_f, FRAME_VARS * FRAME_VARS))
        t[:] = first.reshape(m_f, -1)
        t[:, :, hz.JOINT_BLOCK_INDEX] += u.reshape(n_c, m_f, -1)  # U_c: a 3x3 block per joint on the diagonal
        t = t.reshape(n_c, m_f, FRAME_VARS, FRAME_VARS)
        if window_trace:
            first_weight = _EYE_FRAME + beta**2 * (last_inverse @ past.last_weight @ last_inverse)
            future = blocktri.inverse_trace(t, future_betas, first_weight=first_weight)
            scores = past.trace + future.trace
        else:
            future = blocktri.factorise(t, future_betas)
            if block == "window" and score == "logdet":
                scores = -(past.logdet + future.logdet)
            elif block == "window" and score == "max_eigenvalue":
                dense = _shared_dense(blocks, coupling, eps)
                for c in np.flatnonzero(future.ok):
                    scores[c] = 1.0 / np.linalg.eigvalsh(_with_candidate(dense, window, u[c]))[0]
            else:
                s_sigma, _ = blocktri.selected_inverse(future)
                frame = k if block == "first_future" else middle_frame_index(window.num_frames)
                if frame >= k:
                    scores = _scalar(s_sigma[:, frame - k], score)
                else:
                    c_m = a_column[frame]
                    scores = _scalar(a_sigma[frame] + beta**2 * (c_m @ s_sigma[:, 0] @ c_m.T), score)
        ok = future.ok
        cond = np.maximum(future.pivots.max(-1), past.pivots.max()) / np.minimum(future.pivots.min(-1), past.pivots.min())
    return scores, ok, cond


def _shared_dense(blocks: np.ndarray, coupling: np.ndarray, eps: float) -> np.ndarray:
    h = hz.assemble_dense(blocks, coupling)
    h[np.diag_indices_from(h)] += eps
    return h


def _with_candidate(shared_dense: np.ndarray, window: PlanningWindow, u_c: np.ndarray) -> np.ndarray:
    h = shared_dense.copy()
    n_p = window.num_past * FRAME_VARS
    h[n_p:, n_p:] += _scatter_future(u_c[None])[0]
    return h


def _fast_scores(window: PlanningWindow, settings: UncertaintySettings, shared: SharedFactorisation, chol, s_piv, u_ok) -> np.ndarray:
    """Scores (C_ok,) from the Cholesky factors ``chol`` (torch, (C_ok, n_f, n_f)) of the Schur complements and their pivots."""
    import torch

    block, score = settings.block, settings.score
    n_p = window.num_past * FRAME_VARS
    if block == "window" and score == "logdet":
        return -(shared.a_logdet + np.sum(np.log(s_piv), axis=-1))
    if block == "window" and score == "max_eigenvalue":
        h = np.broadcast_to(shared.shared_dense, u_ok.shape[:1] + (shared.frame_blocks.shape[0] * FRAME_VARS,) * 2).copy()
        h[:, n_p:, n_p:] += _scatter_future(u_ok)
        return 1.0 / np.linalg.eigvalsh(h)[:, 0]
    s_inv = torch.cholesky_inverse(chol).numpy()
    cs = shared.coupled
    if block == "window":  # trace: tr(A^-1) + tr(S^-1 (I + G G^T)); G is zero outside the rows `coupled`
        return shared.a_trace + np.trace(s_inv, axis1=-2, axis2=-1) + np.einsum("cij,ij->c", s_inv[:, cs, cs], shared.ggt)
    sl = _block_slice(window, block)
    if sl.start >= n_p:
        fs = slice(sl.start - n_p, sl.stop - n_p)
        return _scalar(s_inv[:, fs, fs], score)
    g_b = shared.g[:, sl]  # (len(coupled), 45)
    sigma = shared.a_inv[sl, sl] + g_b.T @ s_inv[:, cs, cs] @ g_b  # G_b^T S^-1 G_b per candidate, batched products
    return _scalar(sigma, score)


def _diag(n: int) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(n)
    return i, i


_EYE_FRAME = np.eye(FRAME_VARS)
_IN_FRONT_M = 0.1  # core.camera.in_front's default: what with_virtual_observations counts as in front
