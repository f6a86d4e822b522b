"""The fusion energy of the paper (section 3.1), in numpy with analytic Jacobians.

Variables: the poses X (F, 15, 3), NED metres, of one window (:class:`WindowData`). With the
effective weights ``a_t = w_t / n_t`` of :func:`term_scales` (``n_t`` = the normalisation count)::

    E_proj   = a_p * sum_f sum_j c_fj * || Pi(X_fj; camera_f, K) - u_fj ||^2          (pixels^2)
    E_lift   = a_l * sum_f sum_j l_fj * || (X_fj - X_f,pelvis) - lift_world_fj ||^2  (metres^2)
    E_smooth = a_s * sum_f sum_j || (D X)_fj ||^2                                      (metres^2)
    E_bone   = a_b * sum_f sum_b ( |X_f,b1 - X_f,b2|_eps - L_b )^2                     (metres^2)

* ``Pi`` is :func:`core.camera.project`: the camera depth is clamped at
  :data:`core.camera.MIN_DEPTH_M` (zero derivative below it), as in the torch version.
* ``D`` is the finite-difference operator over frames of order ``EnergyWeights.smoothness_order``
  (config ``fusion.smoothness_order``): 1 = first differences ``X_f - X_{f-1}`` (the paper's
  formula, f = 1..F-1), 2 = second differences ``X_{f+1} - 2 X_f + X_{f-1}`` (a constant-velocity
  prior, f = 1..F-2; the paper's released code calls it the "velocity" smoothness mode). See
  docs/fusion.md for why 2 is the default. ``D`` is (F - order, F), :func:`difference_matrix`.
  With A anchor frames (``WindowData.anchor_poses_m``, constants), D runs over the A + F frames
  [anchors, X]: ``D X`` becomes ``D_x X + D_a anchors`` (:func:`smoothness_operator`), and the
  count below uses A + F in place of F.
    E_ground = a_g * sum_f g_f * rho( max(X_f,rankle,d, X_f,lankle,d) - t_f )              (metres^2)

* ``lift_world_fj = m_f R_f lift_fj`` is precomputed in the window (constant w.r.t. X).
* Extra views (``WindowData.extra_views``, other cameras of a team, docs/fusion.md "Several
  cameras"): view o measures frame ``s_o = slot[o]`` from its own camera and intrinsics, and adds
  ``a_p sum_j c_oj ||Pi_o(X_{s_o} j) - u_oj||^2`` to E_proj and
  ``a_l sum_j l_oj ||(X_{s_o} j - X_{s_o},pelvis) - lift_world_oj||^2`` to E_lift (with the same
  Huber losses when they are on). The counts below do not change with them: ``a_p`` and ``a_l``
  are per measurement, so each view weighs as much as the own camera's view of that frame and N
  cameras carry N times the data of one against the same smoothness and bone priors.
* Ground contact (off unless ``EnergyWeights.ground`` > 0 and the window has contact weights):
  the lower ankle of frame f (the larger NED down coordinate) should sit at the target ``t_f =
  WindowData.contact_d_m[f]`` (the ground's down coordinate minus the subject's ankle height),
  weighted by ``g_f = WindowData.contact_weight[f]``; ``rho`` is Huber's loss with threshold
  ``EnergyWeights.ground_huber_m`` (quadratic below it, linear above: a jump or a step up
  pulls with a bounded force). The ray of a foot on a known plane fixes the subject's depth
  along the camera ray, which the other terms leave to the calibrated size (docs/fusion.md).
* Robust terms: with ``EnergyWeights.projection_huber_px`` / ``lift_huber_m`` > 0 each joint's
  squared projection / lift residual ``|r|^2`` becomes Huber's loss of its length ``|r|`` (the
  solver uses its IRLS weights), so a joint the detector got badly wrong pulls with a bounded force.
* Rates: ``D`` acts on frames, so the smoothness residuals are scaled by
  ``(REFERENCE_FRAME_INTERVAL_S / dt)^(order - 1/2)`` (``dt`` the window's frame interval): the
  squared term is then the discretised integral of the squared velocity (order 1) or acceleration
  (order 2) over the window, the same prior on the same motion at any frame rate, equal to the
  plain finite differences at 5 Hz (:func:`term_scales`).
* Uneven steps (a dropped frame, a link loss inside the window): ``D`` becomes the divided
  differences over the frames' times (:func:`difference_matrix` with ``times_s``), each row
  weighted by the time it stands for, relative to the smallest step ``dt`` that the rate scaling
  uses: a constant velocity (order 2) or a standing subject (order 1) costs nothing across a gap,
  and the term stays the integral of the squared derivative. Anchors are taken ``dt`` apart
  before the first frame. With steps equal to within :data:`UNIFORM_STEP_TOLERANCE_S` ``D`` is
  the plain differences above, bit for bit.
* ``|d|_eps = sqrt(d.d + BONE_EPS_M2)`` keeps the bone term differentiable at zero length.
* Normalisation (``EnergyWeights.normalisation``, config ``fusion.normalisation``):
  ``"mean"`` divides each term by a count that depends only on the window size, never on the
  confidences: n_p = n_l = F*15 (joint-frames), n_s = max(A + F - order, 1)*15, n_b = F*14;
  ``"coordinate"`` divides by the number of scalar residuals instead: n_p = F*15*2, n_l = F*15*3,
  n_s = max(A + F - order, 1)*15*3, n_b = F*14 (each weight then multiplies a mean squared
  residual per coordinate); n_g = F either way; ``"sum"`` uses n = 1 (the paper's formulas literally). Either way the
  total is ``sum_t a_t * S_t``.

The energy is a sum of squared residuals, ``E = r.r``. :func:`residuals_and_jacobian` gives r
and the dense Jacobian dr/dX (R, F*45) (columns in X.reshape(-1) order); the gradient is
``2 J^T r`` and the Gauss-Newton Hessian ``2 J^T J``. :func:`normal_equations` gives the
same products in the block-banded form a solver needs: per-frame 45x45 diagonal blocks and
the frame coupling ``a_s * D_x^T D_x`` (F, F): the block between frames f != g is
``frame_coupling[f, g] * I_45`` (zero beyond ``smoothness_order`` frames apart).

The torch reference with the same definition is :func:`service.fusion.torch_energy.energy_torch`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import MIN_DEPTH_M, CameraPose, Intrinsics, project, world_to_camera
from service.fusion.window import REFERENCE_FRAME_INTERVAL_S, ExtraViews, WindowData
from core.observation import InputError
from core.skeleton import BONE_INCIDENCE, BONES, L_ANKLE, NUM_BONES, NUM_JOINTS, PELVIS, R_ANKLE

BONE_EPS_M2 = 1e-12
"""Added under the square root of a bone length so the bone term stays differentiable at zero length (m^2)."""

NORMALISATIONS = ("mean", "coordinate", "sum")
_INCIDENCE = BONE_INCIDENCE
FRAME_VARS = NUM_JOINTS * 3
"""Variables per frame (45): joint-major, then x/y/z, as in ``X[f].reshape(-1)``."""
ANKLES = np.array([R_ANKLE, L_ANKLE])
"""The joints the ground-contact term acts on (the lower of the two in each frame)."""


@dataclass(frozen=True)
class EnergyWeights:
    """Weights of the terms (dimensionless multipliers of pixels^2 / metres^2) and the normalisation.

    ``ground`` (default 0: off) weighs the ground-contact term, ``ground_huber_m`` its Huber
    threshold, metres. ``projection_huber_px`` / ``lift_huber_m`` (0: quadratic) give each joint's
    projection / lift residual a Huber loss on its length, so one bad joint does not drag a frame.
    """

    projection: float = 1e-4
    lift: float = 0.1
    smoothness: float = 1.0
    bone: float = 1.0
    normalisation: str = "mean"
    smoothness_order: int = 2
    ground: float = 0.0
    ground_huber_m: float = 0.1
    projection_huber_px: float = 0.0
    lift_huber_m: float = 0.0

    @property
    def robust(self) -> bool:
        """Whether the projection or the lift term has a Huber loss (a threshold > 0)."""
        return self.projection_huber_px > 0 or self.lift_huber_m > 0

    def __post_init__(self) -> None:
        for name in ("projection", "lift", "smoothness", "bone", "ground"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"energy weights: {name} must be finite and >= 0, got {v!r}")
        if not np.isfinite(self.ground_huber_m) or self.ground_huber_m <= 0:
            raise ValueError(f"energy weights: ground_huber_m must be finite and > 0, got {self.ground_huber_m!r}")
        for name in ("projection_huber_px", "lift_huber_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"energy weights: {name} must be finite and >= 0 (0 = quadratic), got {v!r}")
        if self.smoothness_order not in (1, 2):
            raise ValueError(f"energy weights: smoothness_order must be 1 or 2, got {self.smoothness_order!r}")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"energy weights: normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")

    @classmethod
    def from_config(cls, weights: dict, normalisation: str = "mean", smoothness_order: int = 2) -> "EnergyWeights":
        """From a ``[fusion.reconstruction_weights]`` / ``[fusion.decision_weights]`` table and ``[fusion]`` keys."""
        return cls(
            smoothness_order=int(smoothness_order),
            projection=float(weights["projection"]),
            lift=float(weights["lift"]),
            smoothness=float(weights["smoothness"]),
            bone=float(weights["bone"]),
            normalisation=normalisation,
            ground=float(weights.get("ground", 0.0)),
            ground_huber_m=float(weights.get("ground_huber_m", 0.1)),
            projection_huber_px=float(weights.get("projection_huber_px", 0.0)),
            lift_huber_m=float(weights.get("lift_huber_m", 0.0)),
        )

    def replace(self, **changes) -> "EnergyWeights":
        return EnergyWeights(**{**self.__dict__, **changes})


@dataclass(frozen=True)
class TermScales:
    """Effective weights a_t = w_t / n_t of the terms for one window size and frame rate."""

    projection: float
    lift: float
    smoothness: float
    bone: float
    ground: float = 0.0


def term_scales(
    weights: EnergyWeights, num_frames: int, num_anchor_frames: int = 0, frame_interval_s: float = REFERENCE_FRAME_INTERVAL_S
) -> TermScales:
    """The effective weights for a window of ``num_frames`` frames ``frame_interval_s`` apart.

    The one place the normalisation and the rate scaling of the smoothness live: a_s carries
    ``(REFERENCE_FRAME_INTERVAL_S / frame_interval_s)^(2 order - 1)`` (module docstring, "Rates").
    """
    if weights.normalisation in ("mean", "coordinate"):
        n_p = n_l = num_frames * NUM_JOINTS
        n_s = max(num_anchor_frames + num_frames - weights.smoothness_order, 1) * NUM_JOINTS
        n_b = num_frames * NUM_BONES
        n_g = num_frames
        if weights.normalisation == "coordinate":
            n_p, n_l, n_s = 2 * n_p, 3 * n_l, 3 * n_s
    else:
        n_p = n_l = n_s = n_b = n_g = 1
    rate = (REFERENCE_FRAME_INTERVAL_S / frame_interval_s) ** (2 * weights.smoothness_order - 1)
    return TermScales(
        weights.projection / n_p, weights.lift / n_l, rate * weights.smoothness / n_s, weights.bone / n_b, weights.ground / n_g
    )


def ground_contact_residual(poses: np.ndarray, data: WindowData) -> tuple[np.ndarray, np.ndarray]:
    """``(lower (F,), residual (F,))``: which ankle of each frame is lower (index into :data:`ANKLES`)
    and its down coordinate minus the frame's target ``contact_d_m``, metres."""
    d = poses[:, ANKLES, 2]
    lower = np.argmax(d, axis=1)
    return lower, d[np.arange(poses.shape[0]), lower] - data.contact_d_m


def joint_huber(residual: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber's loss of the length of each joint's residual (..., k) as ``(rho (...), w (...))``
    (:func:`huber` of the length); a threshold of 0 is the plain squared length with w = 1."""
    sq = np.einsum("...k,...k->...", residual, residual)
    if threshold <= 0:
        return sq, np.ones_like(sq)
    return huber(np.sqrt(sq), threshold)


def huber(residual: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber's loss of ``residual`` (...,) as ``(rho, w)``: rho = r^2 below ``threshold``, 2 t |r| - t^2 above,
    and the IRLS weight w = rho'(r^2) (1 below, t / |r| above), so that the gradient of rho is 2 w r."""
    a = np.abs(residual)
    inside = a <= threshold
    rho = np.where(inside, residual * residual, 2.0 * threshold * a - threshold * threshold)
    w = np.where(inside, 1.0, threshold / np.maximum(a, threshold))
    return rho, w


@dataclass(frozen=True)
class EnergyTerms:
    """The weighted terms of the energy (already multiplied by their effective weights)."""

    projection: float
    lift: float
    smoothness: float
    bone: float
    ground: float = 0.0

    @property
    def total(self) -> float:
        return self.projection + self.lift + self.smoothness + self.bone + self.ground


UNIFORM_STEP_TOLERANCE_S = 1e-6
"""Frame steps that differ by less than this are one step (float noise in the time stamps), seconds."""


def uneven_times(times_s) -> np.ndarray | None:
    """``times_s`` (n,) as floats when its steps are uneven and all positive, else None (plain differences)."""
    t = np.asarray(times_s, dtype=float)
    steps = np.diff(t)
    if steps.size == 0 or np.ptp(steps) <= UNIFORM_STEP_TOLERANCE_S or np.any(steps <= UNIFORM_STEP_TOLERANCE_S):
        return None
    return t


def difference_matrix(num_frames: int, order: int, times_s=None) -> np.ndarray:
    """Finite-difference operator D (max(F - order, 0), F) over frames: first or second differences.

    With ``times_s`` (F,) whose steps are uneven (:func:`uneven_times`), the divided differences, row
    by row scaled so that ``sum(rows^2) * (dt_ref / dt)^(2 order - 1)`` (the rate scaling of
    :func:`term_scales`, ``dt`` the smallest step) is the integral of the squared velocity (order 1)
    or acceleration (order 2) times ``dt_ref^(2 order - 1)``, exactly as the plain differences are for
    even steps: row f of order 1 is ``(X_f - X_{f-1}) sqrt(dt / h_f)``; of order 2,
    ``2 / (h_f + h_{f+1}) ((X_{f+1} - X_f) / h_{f+1} - (X_f - X_{f-1}) / h_f) sqrt((h_f + h_{f+1}) / 2) dt^(3/2)``.
    """
    t = None if times_s is None else uneven_times(times_s)
    if t is None:
        d = np.eye(num_frames)
        for _ in range(order):
            d = d[1:] - d[:-1]
        return d
    if t.shape != (num_frames,):
        raise InputError(f"times_s: expected shape ({num_frames},), got {t.shape}")
    h = np.diff(t)
    dt = float(h.min())
    rows = np.arange(num_frames - order)
    d = np.zeros((max(num_frames - order, 0), num_frames))
    if order == 1:
        scale = np.sqrt(dt / h)
        d[rows, rows], d[rows, rows + 1] = -scale, scale
        return d
    a, b = h[:-1], h[1:]
    scale = 2.0 / (a + b) * np.sqrt((a + b) / 2.0) * dt ** 1.5
    d[rows, rows] = scale / a
    d[rows, rows + 1] = -scale * (1.0 / a + 1.0 / b)
    d[rows, rows + 2] = scale / b
    return d


def operator_times(data: WindowData) -> np.ndarray | None:
    """The times (A + F,) of the anchor and window frames when the window's steps are uneven, else None.

    The anchors (no times of their own) are taken the window's frame interval apart before its first frame."""
    t = uneven_times(data.times_s)
    if t is None:
        return None
    a = data.num_anchor_frames
    return np.concatenate([t[0] - data.frame_interval_s * np.arange(a, 0, -1), t])


def smoothness_operator(data: WindowData, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``(D_x (R, F), c (R, 45))`` with the smoothness residuals ``D_x @ X.reshape(F, 45) + c`` (R = max(A + F - order, 0)).

    D is :func:`difference_matrix` over the A anchor frames followed by the F window frames (divided
    differences over :func:`operator_times` when the steps are uneven); ``c = D_a @ anchors`` is the
    anchors' constant part (zero rows without anchors).
    """
    a = data.num_anchor_frames
    d = difference_matrix(a + data.num_frames, order, operator_times(data))
    const = d[:, :a] @ data.anchor_poses_m.reshape(a, FRAME_VARS)
    return d[:, a:], const


def check_poses(poses_m, num_frames: int, name: str = "poses_m") -> np.ndarray:
    """``poses_m`` as a finite float array (F, 15, 3); InputError naming ``name`` otherwise."""
    poses = np.asarray(poses_m, dtype=float)
    if poses.shape != (num_frames, NUM_JOINTS, 3):
        raise InputError(f"{name}: expected shape ({num_frames}, 15, 3), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return poses


def projection_jacobian(points_m, camera: CameraPose, intrinsics: Intrinsics) -> np.ndarray:
    """d Pi / d X (..., J, 2, 3) of :func:`core.camera.project` at NED points (..., J, 3), pixels per metre.

    The camera's batch shape broadcasts with the points' leading dimensions. Where the depth is
    clamped at MIN_DEPTH_M its derivative is zero (as in torch's clamp).
    """
    pc = world_to_camera(points_m, camera)
    z = pc[..., 2]
    clamped = z < MIN_DEPTH_M
    zc = np.maximum(z, MIN_DEPTH_M)
    f = intrinsics.focal_px
    a = np.zeros(pc.shape[:-1] + (2, 3))
    a[..., 0, 0] = f / zc
    a[..., 1, 1] = f / zc
    a[..., 0, 2] = np.where(clamped, 0.0, -f * pc[..., 0] / zc**2)
    a[..., 1, 2] = np.where(clamped, 0.0, -f * pc[..., 1] / zc**2)
    # d p_cam / d X = R^T, so dPi/dX = A R^T.
    rt = np.swapaxes(camera.rotation, -1, -2)[..., None, :, :]
    return a @ rt


def _bone_vectors(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = poses[..., BONES[:, 0], :] - poses[..., BONES[:, 1], :]
    return d, np.sqrt(np.sum(d * d, axis=-1) + BONE_EPS_M2)


def energy_terms(poses_m, data: WindowData, weights: EnergyWeights) -> EnergyTerms:
    """The weighted terms at poses (F, 15, 3)."""
    poses = check_poses(poses_m, data.num_frames)
    s = term_scales(weights, data.num_frames, data.num_anchor_frames, data.frame_interval_s)
    rp = project(poses, data.camera, data.intrinsics) - data.keypoints_px
    e_p = s.projection * float(np.sum(data.confidence * joint_huber(rp, weights.projection_huber_px)[0]))
    rl = (poses - poses[:, PELVIS : PELVIS + 1, :]) - data.lift_world_m
    e_l = s.lift * float(np.sum(data.lift_confidence * joint_huber(rl, weights.lift_huber_m)[0]))
    if data.extra_views is not None:
        views = data.extra_views
        _, rp_o, rl_o = extra_view_residuals(poses, views)
        e_p += s.projection * float(np.sum(views.confidence * joint_huber(rp_o, weights.projection_huber_px)[0]))
        e_l += s.lift * float(np.sum(views.lift_confidence * joint_huber(rl_o, weights.lift_huber_m)[0]))
    d_x, const = smoothness_operator(data, weights.smoothness_order)
    r_s = d_x @ poses.reshape(data.num_frames, FRAME_VARS) + const
    e_s = s.smoothness * float(np.sum(r_s * r_s))
    _, length = _bone_vectors(poses)
    e_b = s.bone * float(np.sum((length - data.bone_lengths_m) ** 2))
    e_g = 0.0
    if s.ground > 0:
        rho, _ = huber(ground_contact_residual(poses, data)[1], weights.ground_huber_m)
        e_g = s.ground * float(np.sum(data.contact_weight * rho))
    return EnergyTerms(e_p, e_l, e_s, e_b, e_g)


def extra_view_residuals(poses: np.ndarray, views: ExtraViews) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(camera points (O, 15, 3), projection residuals (O, 15, 2) px, lift residuals (O, 15, 3) m)`` of the
    extra views at poses (F, 15, 3): each view against the frame of its slot, in its own camera."""
    points = poses[views.slot]
    pc = np.matmul(points - views.camera.position_m[:, None, :], views.camera.rotation)
    inv = 1.0 / np.maximum(pc[..., 2], MIN_DEPTH_M)
    rp = (views.focal_px[:, None] * inv)[..., None] * pc[..., :2] + views.centre_px[:, None, :] - views.keypoints_px
    rl = (points - points[:, PELVIS : PELVIS + 1, :]) - views.lift_world_m
    return pc, rp, rl


def energy(poses_m, data: WindowData, weights: EnergyWeights) -> float:
    """E(X) at poses (F, 15, 3): the sum of :func:`energy_terms`."""
    return energy_terms(poses_m, data, weights).total


ROWS_PER_FRAME = NUM_JOINTS * 2 + NUM_JOINTS * 3 + NUM_BONES
"""Residual rows of one frame's own terms (89): projection (15*2), lift (15*3), bone (14)."""


def _robust_rows(residual: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint ``(s (F, 15), m (F, 15, k, k))`` turning residual rows r (F, 15, k) into ``s r`` with
    ``|s r|^2 = rho(|r|)`` (Huber of the length, :func:`joint_huber`) and Jacobian ``s J + m J``
    (``m = (ds/d|r|) r r^T / |r|``); s = 1, m = 0 inside the threshold or with threshold 0."""
    k = residual.shape[-1]
    if threshold <= 0:
        return np.ones(residual.shape[:-1]), np.zeros(residual.shape[:-1] + (k, k))
    norm = np.sqrt(np.einsum("...k,...k->...", residual, residual))
    outside = norm > threshold
    n = np.where(outside, norm, 1.0)
    root = np.sqrt(np.where(outside, 2.0 * threshold * n - threshold * threshold, 1.0))
    scale = np.where(outside, root / n, 1.0)
    ds = np.where(outside, (threshold * threshold - threshold * n) / (n * n * root), 0.0)
    mix = (ds / n)[..., None, None] * residual[..., :, None] * residual[..., None, :]
    return scale, mix


def frame_residuals_and_jacobians(poses: np.ndarray, data: WindowData, scales: TermScales,
                                  projection_huber_px: float = 0.0, lift_huber_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame residuals (F, 89) and Jacobians (F, 89, 45) of the projection, lift and bone terms.

    Row order within a frame: projection (joint, u/v), lift (joint, x/y/z), bone. Each frame's
    rows depend on that frame's variables only; smoothness is handled separately. With a Huber
    threshold a joint's rows are scaled so that their squared length is the Huber loss (:func:`_robust_rows`).
    """
    n_frames = poses.shape[0]
    joints = np.arange(NUM_JOINTS)
    eye = np.eye(3)

    wp = np.sqrt(scales.projection * data.confidence)  # (F, 15)
    raw_p = project(poses, data.camera, data.intrinsics) - data.keypoints_px
    scale_p, mix_p = _robust_rows(raw_p, projection_huber_px)
    rp = (wp * scale_p)[..., None] * raw_p
    a = projection_jacobian(poses, data.camera, data.intrinsics)  # (F, 15, 2, 3)
    a = wp[..., None, None] * (scale_p[..., None, None] * a + mix_p @ a)
    jp = np.zeros((n_frames, NUM_JOINTS, 2, NUM_JOINTS, 3))
    jp[:, joints, :, joints, :] = np.swapaxes(a, 0, 1)

    wl = np.sqrt(scales.lift * data.lift_confidence)  # (F, 15)
    raw_l = (poses - poses[:, PELVIS : PELVIS + 1, :]) - data.lift_world_m
    scale_l, mix_l = _robust_rows(raw_l, lift_huber_m)
    rl = (wl * scale_l)[..., None] * raw_l
    jl = np.zeros((n_frames, NUM_JOINTS, 3, NUM_JOINTS, 3))
    block = wl[..., None, None] * (scale_l[..., None, None] * eye + mix_l)  # (F, 15, 3, 3)
    jl[:, joints, :, joints, :] += np.swapaxes(block, 0, 1)
    jl[:, :, :, PELVIS, :] -= block

    wb = np.sqrt(scales.bone)
    d, length = _bone_vectors(poses)
    rb = wb * (length - data.bone_lengths_m)
    unit = wb * d / length[..., None]  # (F, 14, 3)
    jb = np.zeros((n_frames, NUM_BONES, NUM_JOINTS, 3))
    bones = np.arange(NUM_BONES)
    jb[:, bones, BONES[:, 0], :] = unit
    jb[:, bones, BONES[:, 1], :] = -unit

    r = np.concatenate([rp.reshape(n_frames, -1), rl.reshape(n_frames, -1), rb], axis=1)
    jac = np.concatenate(
        [jp.reshape(n_frames, -1, FRAME_VARS), jl.reshape(n_frames, -1, FRAME_VARS), jb.reshape(n_frames, -1, FRAME_VARS)],
        axis=1,
    )
    return r, jac


def extra_view_residuals_and_jacobians(poses: np.ndarray, views: ExtraViews, scales: TermScales,
                                       projection_huber_px: float = 0.0, lift_huber_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-view residuals (O, 75) and Jacobians (O, 75, 45) of the extra views' projection and lift terms.

    Row order within a view: projection (joint, u/v), then lift (joint, x/y/z), as in
    :func:`frame_residuals_and_jacobians`; view o's rows depend on the variables of frame
    ``views.slot[o]`` only (the Jacobian's columns are that frame's 45).
    """
    o = views.num_views
    joints = np.arange(NUM_JOINTS)
    eye = np.eye(3)
    pc, raw_p, raw_l = extra_view_residuals(poses, views)
    z = pc[..., 2]
    zc = np.maximum(z, MIN_DEPTH_M)
    f = views.focal_px[:, None]  # (O, 1)
    a = np.zeros(pc.shape[:-1] + (2, 3))  # dPi/dp in the camera frame (zero depth part where clamped), then times R^T
    a[..., 0, 0] = a[..., 1, 1] = f / zc
    a[..., 0, 2] = np.where(z < MIN_DEPTH_M, 0.0, -f * pc[..., 0] / zc**2)
    a[..., 1, 2] = np.where(z < MIN_DEPTH_M, 0.0, -f * pc[..., 1] / zc**2)
    a = a @ np.swapaxes(views.camera.rotation, -1, -2)[:, None, :, :]
    wp = np.sqrt(scales.projection * views.confidence)
    scale_p, mix_p = _robust_rows(raw_p, projection_huber_px)
    rp = (wp * scale_p)[..., None] * raw_p
    a = wp[..., None, None] * (scale_p[..., None, None] * a + mix_p @ a)
    jp = np.zeros((o, NUM_JOINTS, 2, NUM_JOINTS, 3))
    jp[:, joints, :, joints, :] = np.swapaxes(a, 0, 1)
    wl = np.sqrt(scales.lift * views.lift_confidence)
    scale_l, mix_l = _robust_rows(raw_l, lift_huber_m)
    rl = (wl * scale_l)[..., None] * raw_l
    jl = np.zeros((o, NUM_JOINTS, 3, NUM_JOINTS, 3))
    block = wl[..., None, None] * (scale_l[..., None, None] * eye + mix_l)
    jl[:, joints, :, joints, :] += np.swapaxes(block, 0, 1)
    jl[:, :, :, PELVIS, :] -= block
    r = np.concatenate([rp.reshape(o, -1), rl.reshape(o, -1)], axis=1)
    jac = np.concatenate([jp.reshape(o, -1, FRAME_VARS), jl.reshape(o, -1, FRAME_VARS)], axis=1)
    return r, jac


def residuals_and_jacobian(poses_m, data: WindowData, weights: EnergyWeights) -> tuple[np.ndarray, np.ndarray]:
    """All residuals r (R,) with E = r.r, and the dense Jacobian dr/dX (R, F*45).

    R = F*89 + (F-order)*45 (+ F) (+ O*75): the per-frame rows (frame-major, see :func:`frame_residuals_and_jacobians`)
    followed by the smoothness rows (row of D, then joint, x/y/z), when the ground term is on,
    one row per frame: ``sign(r) sqrt(a_g g_f rho(r_f))`` (:func:`ground_contact_residual`), and
    the O extra views' rows (view-major, :func:`extra_view_residuals_and_jacobians`).
    Meant for tests and for whoever needs the full Gauss-Newton matrix; the solver uses
    :func:`normal_equations` (whose ground blocks are the IRLS form ``a_g g_f w_f``, equal to this
    Jacobian's product wherever the ground residual is inside the Huber threshold).
    """
    poses = check_poses(poses_m, data.num_frames)
    n = poses.shape[0]
    s = term_scales(weights, n, data.num_anchor_frames, data.frame_interval_s)
    r_f, j_f = frame_residuals_and_jacobians(poses, data, s, weights.projection_huber_px, weights.lift_huber_m)
    jac_f = np.zeros((n, ROWS_PER_FRAME, n, FRAME_VARS))
    jac_f[np.arange(n), :, np.arange(n), :] = j_f
    d_x, const = smoothness_operator(data, weights.smoothness_order)
    d = np.sqrt(s.smoothness) * d_x
    r_s = d @ poses.reshape(n, FRAME_VARS) + np.sqrt(s.smoothness) * const
    jac_s = np.einsum("rf,ij->rifj", d, np.eye(FRAME_VARS))
    rows = [r_f.reshape(-1), r_s.reshape(-1)]
    jacs = [jac_f.reshape(-1, n * FRAME_VARS), jac_s.reshape(-1, n * FRAME_VARS)]
    if s.ground > 0:
        lower, res = ground_contact_residual(poses, data)
        rho, w = huber(res, weights.ground_huber_m)
        root = np.sqrt(rho)
        scale = np.sqrt(s.ground * data.contact_weight)
        rows.append(scale * np.sign(res) * root)
        jac_g = np.zeros((n, n, NUM_JOINTS, 3))
        slope = np.where(root > 0, w * np.abs(res) / np.where(root > 0, root, 1.0), 1.0)
        jac_g[np.arange(n), np.arange(n), ANKLES[lower], 2] = scale * slope
        jacs.append(jac_g.reshape(n, n * FRAME_VARS))
    if data.extra_views is not None:
        views = data.extra_views
        r_o, j_o = extra_view_residuals_and_jacobians(poses, views, s, weights.projection_huber_px, weights.lift_huber_m)
        jac_o = np.zeros((views.num_views, r_o.shape[1], n, FRAME_VARS))
        jac_o[np.arange(views.num_views), :, views.slot, :] = j_o
        rows.append(r_o.reshape(-1))
        jacs.append(jac_o.reshape(-1, n * FRAME_VARS))
    return np.concatenate(rows), np.concatenate(jacs)


def gradient(poses_m, data: WindowData, weights: EnergyWeights) -> np.ndarray:
    """dE/dX (F, 15, 3), analytic (``2 J^T r``)."""
    poses = check_poses(poses_m, data.num_frames)
    ne = normal_equations(poses, data, weights)
    return (2.0 * ne.jtr).reshape(poses.shape)


@dataclass(frozen=True)
class NormalEquations:
    """Gauss-Newton products at one point, block-banded over frames.

    * ``cost``: E = r.r.
    * ``jtr`` (F, 45): J^T r (the gradient of E is twice this).
    * ``jtj_diag`` (F, 45, 45): diagonal blocks of J^T J (smoothness included).
    * ``frame_coupling`` (F, F): ``a_s D^T D``; the block of J^T J between frames f != g is
      ``frame_coupling[f, g] * I_45``. Its diagonal is already in ``jtj_diag``.
    * ``bandwidth``: frames further apart than this do not couple (the smoothness order).
    """

    cost: float
    jtr: np.ndarray
    jtj_diag: np.ndarray
    frame_coupling: np.ndarray
    bandwidth: int


def _stretched_bone_curvature(poses: np.ndarray, data: WindowData, s: TermScales) -> np.ndarray:
    """Half the bone term's second-order Hessian part, (F, 45, 45), kept only for stretched bones (PSD).

    For E_b = a_b (|d| - L)^2 the exact Hessian w.r.t. d is 2 a_b [n n^T + (|d| - L)/|d| (I - n n^T)];
    Gauss-Newton keeps the first part. Adding the second where |d| > L lets steps follow the
    rotation of a limb (the sphere |d| = L) instead of cutting through it.
    """
    n_frames = poses.shape[0]
    d, length = _bone_vectors(poses)
    unit = d / length[..., None]
    c = s.bone * np.maximum(length - data.bone_lengths_m, 0.0) / length  # (F, 14)
    block = c[..., None, None] * (np.eye(3) - unit[..., :, None] * unit[..., None, :])  # (F, 14, 3, 3)
    # Each bone adds [[B, -B], [-B, B]] on its two joints: sum_b s_b s_b^T (x) B_b, s = +1/-1 incidence.
    h = np.einsum("bi,bj,fbkl->fikjl", _INCIDENCE, _INCIDENCE, block, optimize=True)
    return h.reshape(n_frames, FRAME_VARS, FRAME_VARS)


def normal_equations(poses: np.ndarray, data: WindowData, weights: EnergyWeights, bone_curvature: bool = False) -> NormalEquations:
    """J^T J (block-banded) and J^T r at poses (F, 15, 3) (assumed checked).

    ``bone_curvature`` adds the stretched bones' second-order term (:func:`_stretched_bone_curvature`)
    to ``jtj_diag``, for the solver; the default is the plain Gauss-Newton product. Assembled
    from the per-joint blocks of :class:`WindowEnergy` (no dense Jacobian).
    """
    model = WindowEnergy(data, weights)
    return model.linearise(model.evaluate(poses), bone_curvature).block_banded()

# --- Structured assembly for the solver -------------------------------------------------------
#
# J^T J is sparse beyond its block band: inside a frame a joint couples only to the joints it
# shares a bone with and (through the lift) to the pelvis, and across frames only to itself
# (smoothness, ``frame_coupling * I``). :class:`WindowEnergy` builds that structure directly from
# per-joint 3x3 blocks (no dense Jacobian), with the window's constants computed once, so the
# solver can re-evaluate and re-linearise the energy cheaply at every Levenberg-Marquardt step.

_BONE_SIGN = _INCIDENCE.T.copy()  # (15, 14): +1 at a bone's first joint, -1 at its second
_BONE_BOTH = np.abs(_BONE_SIGN)  # (15, 14)


@dataclass(frozen=True)
class SkeletonNormalEquations:
    """Gauss-Newton products at one point in the skeleton's sparse block form.

    * ``cost``: E = r.r; ``jtr`` (F, 15, 3): J^T r.
    * ``joint_blocks`` (F, 15, 3, 3): each joint's own 3x3 block of J^T J in each frame,
      projection, lift and bone terms (smoothness excluded: it is ``frame_coupling[f, f] I``).
    * ``bone_blocks`` (F, 14, 3, 3): the block of J^T J between a bone's two joints
      ``(BONES[b, 0], BONES[b, 1])`` in frame f is ``-bone_blocks[f, b]`` (symmetric).
    * ``lift_weights`` (F, 15): the block between joint j and the pelvis in frame f is
      ``-lift_weights[f, j] I_3`` (0 for the pelvis itself), on top of any bone block.
    * ``frame_coupling`` (F, F), ``bandwidth``: as in :class:`NormalEquations`; the block between
      frames f != g is ``frame_coupling[f, g] I_45``.
    """

    cost: float
    jtr: np.ndarray
    joint_blocks: np.ndarray
    bone_blocks: np.ndarray
    lift_weights: np.ndarray
    frame_coupling: np.ndarray
    bandwidth: int

    def block_banded(self) -> NormalEquations:
        """The same products as :class:`NormalEquations` (dense 45x45 frame blocks)."""
        n = self.jtr.shape[0]
        jtj = np.zeros((n, NUM_JOINTS, 3, NUM_JOINTS, 3))
        joints = np.arange(NUM_JOINTS)
        jtj[:, joints, :, joints, :] = np.swapaxes(self.joint_blocks, 0, 1)
        bone = np.swapaxes(self.bone_blocks, 0, 1)
        jtj[:, BONES[:, 0], :, BONES[:, 1], :] -= bone
        jtj[:, BONES[:, 1], :, BONES[:, 0], :] -= np.swapaxes(bone, -1, -2)
        lift = np.swapaxes(self.lift_weights, 0, 1)[..., None, None] * np.eye(3)  # (15, F, 3, 3)
        jtj[:, joints, :, PELVIS, :] -= lift
        jtj[:, PELVIS, :, joints, :] -= lift
        jtj = jtj.reshape(n, FRAME_VARS, FRAME_VARS)
        idx = np.arange(FRAME_VARS)
        jtj[:, idx, idx] += np.diag(self.frame_coupling)[:, None]
        return NormalEquations(self.cost, self.jtr.reshape(n, FRAME_VARS), jtj, self.frame_coupling, self.bandwidth)


@dataclass(frozen=True)
class EnergyPoint:
    """The energy's residual quantities at one point (F, 15, 3), kept so linearising there repeats no work."""

    poses: np.ndarray
    cost: float
    camera_points: np.ndarray  # (F, 15, 3) the joints in the camera frame
    inv_depth: np.ndarray  # (F, 15) 1 / max(depth, MIN_DEPTH_M)
    unclamped: np.ndarray  # (F, 15) 1.0 where the depth is above MIN_DEPTH_M, else 0.0
    projection_residual: np.ndarray  # (F, 15, 2) pixels
    lift_residual: np.ndarray  # (F, 15, 3) metres
    smoothness_residual: np.ndarray  # (R, 45) metres
    bone_vectors: np.ndarray  # (F, 14, 3)
    bone_length: np.ndarray  # (F, 14) the eps-regularised length
    ground: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (lower ankle, residual, Huber weight), each (F,); None: term off
    projection_irls: np.ndarray | None = None  # (F, 15) Huber weights of the projection residuals; None: quadratic
    lift_irls: np.ndarray | None = None  # (F, 15) Huber weights of the lift residuals; None: quadratic
    extra: ExtraViewPoint | None = None  # the extra views' residual quantities; None: the window has none


@dataclass(frozen=True)
class ExtraViewPoint:
    """The extra views' residual quantities at one point (O views), as :class:`EnergyPoint`'s per frame."""

    camera_points: np.ndarray  # (O, 15, 3)
    inv_depth: np.ndarray  # (O, 15)
    unclamped: np.ndarray  # (O, 15)
    projection_residual: np.ndarray  # (O, 15, 2) pixels
    lift_residual: np.ndarray  # (O, 15, 3) metres
    projection_irls: np.ndarray | None = None  # (O, 15); None: quadratic
    lift_irls: np.ndarray | None = None  # (O, 15); None: quadratic


class WindowEnergy:
    """The energy of one window (:func:`energy`) with its constant parts precomputed.

    For repeated evaluation at many points of the same window (the solver): ``evaluate`` gives the
    cost and residuals, ``linearise`` the Gauss-Newton products there in the skeleton's block
    form (:class:`SkeletonNormalEquations`). Same definition as :func:`energy_terms` and
    :func:`normal_equations` (tests hold them equal to rounding).
    """

    def __init__(self, data: WindowData, weights: EnergyWeights):
        n = data.num_frames
        self.num_frames = n
        self.data = data
        self.scales = s = term_scales(weights, n, data.num_anchor_frames, data.frame_interval_s)
        self.bandwidth = weights.smoothness_order
        self._ground_w = s.ground * data.contact_weight if s.ground > 0 and np.any(data.contact_weight > 0) else None  # (F,)
        self._ground_huber_m = weights.ground_huber_m
        self._projection_huber_px = weights.projection_huber_px
        self._lift_huber_m = weights.lift_huber_m
        self._rotation = data.camera.rotation  # (F, 3, 3): p_cam = rel @ R
        self._position = data.camera.position_m[:, None, :]  # (F, 1, 3)
        self._focal = float(data.intrinsics.focal_px)
        self._centre = np.array([data.intrinsics.cx_px, data.intrinsics.cy_px])
        self._keypoints = data.keypoints_px
        self._proj_w = s.projection * data.confidence  # (F, 15)
        self._lift_w = s.lift * data.lift_confidence  # (F, 15)
        self._lift_w_joint = self._lift_w.copy()
        self._lift_w_joint[:, PELVIS] = 0.0  # the pelvis's own lift residual does not depend on X
        self._lift = data.lift_world_m
        self._bones = data.bone_lengths_m
        d_x, const = smoothness_operator(data, weights.smoothness_order)
        self._diff = d_x
        self._diff_const = const
        self._diff_t_scaled = s.smoothness * d_x.T
        self.frame_coupling = s.smoothness * (d_x.T @ d_x)
        self._views = views = data.extra_views
        if views is not None:
            self._view_slot_sum = views.slot_sum(n)  # (F, O): sums per-view blocks into their frames
            self._view_proj_w = s.projection * views.confidence  # (O, 15)
            self._view_lift_w = s.lift * views.lift_confidence  # (O, 15)
            self._view_lift_w_joint = self._view_lift_w.copy()
            self._view_lift_w_joint[:, PELVIS] = 0.0

    def evaluate(self, poses: np.ndarray) -> EnergyPoint:
        """Cost and residuals at poses (F, 15, 3) (assumed checked: finite, right shape)."""
        s = self.scales
        pc = np.matmul(poses - self._position, self._rotation)
        z = pc[..., 2]
        unclamped = (z >= MIN_DEPTH_M).astype(float)
        inv = 1.0 / np.maximum(z, MIN_DEPTH_M)
        rp = (self._focal * inv)[..., None] * pc[..., :2] + self._centre - self._keypoints
        rl = (poses - poses[:, PELVIS : PELVIS + 1, :]) - self._lift
        rs = self._diff @ poses.reshape(self.num_frames, FRAME_VARS) + self._diff_const
        d = poses[:, BONES[:, 0], :] - poses[:, BONES[:, 1], :]
        length = np.sqrt(np.einsum("fbk,fbk->fb", d, d) + BONE_EPS_M2)
        irls_p = irls_l = None
        if self._projection_huber_px > 0:
            rho_p, irls_p = joint_huber(rp, self._projection_huber_px)
            cost_p = float(np.einsum("fj,fj->", self._proj_w, rho_p))
        else:
            cost_p = float(np.einsum("fj,fjk,fjk->", self._proj_w, rp, rp))
        if self._lift_huber_m > 0:
            rho_l, irls_l = joint_huber(rl, self._lift_huber_m)
            cost_l = float(np.einsum("fj,fj->", self._lift_w, rho_l))
        else:
            cost_l = float(np.einsum("fj,fjk,fjk->", self._lift_w, rl, rl))
        cost = (
            cost_p
            + cost_l
            + s.smoothness * float(np.einsum("rv,rv->", rs, rs))
            + s.bone * float(np.sum((length - self._bones) ** 2))
        )
        ground = None
        if self._ground_w is not None:
            lower, res = ground_contact_residual(poses, self.data)
            rho, w = huber(res, self._ground_huber_m)
            cost += float(np.dot(self._ground_w, rho))
            ground = (lower, res, w)
        extra = None
        if self._views is not None:
            extra = self._evaluate_views(poses)
            cost += extra[0]
            extra = extra[1]
        return EnergyPoint(poses, cost, pc, inv, unclamped, rp, rl, rs, d, length, ground, irls_p, irls_l, extra)

    def _evaluate_views(self, poses: np.ndarray) -> tuple[float, ExtraViewPoint]:
        """The extra views' projection and lift cost and residuals at poses (F, 15, 3)."""
        pc, rp, rl = extra_view_residuals(poses, self._views)
        z = pc[..., 2]
        irls_p = irls_l = None
        if self._projection_huber_px > 0:
            rho_p, irls_p = joint_huber(rp, self._projection_huber_px)
            cost = float(np.einsum("oj,oj->", self._view_proj_w, rho_p))
        else:
            cost = float(np.einsum("oj,ojk,ojk->", self._view_proj_w, rp, rp))
        if self._lift_huber_m > 0:
            rho_l, irls_l = joint_huber(rl, self._lift_huber_m)
            cost += float(np.einsum("oj,oj->", self._view_lift_w, rho_l))
        else:
            cost += float(np.einsum("oj,ojk,ojk->", self._view_lift_w, rl, rl))
        point = ExtraViewPoint(pc, 1.0 / np.maximum(z, MIN_DEPTH_M), (z >= MIN_DEPTH_M).astype(float), rp, rl, irls_p, irls_l)
        return cost, point

    def cost(self, poses: np.ndarray) -> float:
        return self.evaluate(poses).cost

    def linearise(self, point: EnergyPoint, bone_curvature: bool = False) -> SkeletonNormalEquations:
        """Gauss-Newton products at ``point``; ``bone_curvature`` as in :func:`normal_equations`."""
        s = self.scales
        n = self.num_frames
        rot = self._rotation
        # Projection: dPi/dX rows a_k = f/z (R[:, k] - (p_k / z) R[:, 2]) for k = u, v (zero depth part where clamped).
        fz = self._focal * point.inv_depth  # (F, 15)
        ratio = point.camera_points[..., :2] * (point.inv_depth * point.unclamped)[..., None]  # (F, 15, 2)
        cols = np.swapaxes(rot, -1, -2)  # (F, 3, 3): cols[f, k] = R[f][:, k]
        a = fz[..., None, None] * (cols[:, None, :2, :] - ratio[..., None] * cols[:, None, 2:3, :])  # (F, 15, 2, 3)
        proj_w = self._proj_w if point.projection_irls is None else self._proj_w * point.projection_irls
        wa = proj_w[..., None, None] * a
        blocks = np.matmul(np.swapaxes(wa, -1, -2), a)  # (F, 15, 3, 3)
        jtr = np.einsum("fjkv,fjk->fjv", wa, point.projection_residual)
        # Lift: +w I on the joint and the pelvis, -w I between them (Huber: w times its IRLS weight).
        wl = self._lift_w_joint if point.lift_irls is None else self._lift_w_joint * point.lift_irls
        lift_g = wl[..., None] * point.lift_residual
        jtr += lift_g
        jtr[:, PELVIS] -= np.sum(lift_g, axis=1)
        diag = blocks.reshape(n, NUM_JOINTS, 9)
        diag[..., ::4] += wl[..., None]
        diag[:, PELVIS, ::4] += np.sum(wl, axis=1)[:, None]
        # Bones: H_b = a_b u u^T (+ the stretched bones' curvature) on both joints, -H_b between them.
        unit = point.bone_vectors / point.bone_length[..., None]
        res = point.bone_length - self._bones
        jtr += np.matmul(_BONE_SIGN, s.bone * res[..., None] * unit)
        outer = unit[..., :, None] * unit[..., None, :]  # (F, 14, 3, 3)
        if bone_curvature:
            c = s.bone * np.maximum(res, 0.0) / point.bone_length
            bone = (s.bone - c)[..., None, None] * outer
            bone.reshape(n, NUM_BONES, 9)[..., ::4] += c[..., None]
        else:
            bone = s.bone * outer
        diag += np.matmul(_BONE_BOTH, bone.reshape(n, NUM_BONES, 9))
        # Smoothness: a_s D^T r on the gradient; its Hessian is frame_coupling (x) I_45.
        jtr += (self._diff_t_scaled @ point.smoothness_residual).reshape(n, NUM_JOINTS, 3)
        # Ground contact: a_g g w on the lower ankle's down coordinate (IRLS form of the Huber loss).
        if point.ground is not None:
            lower, res, w = point.ground
            frames, ankles = np.arange(n), ANKLES[lower]
            gw = self._ground_w * w
            jtr[frames, ankles, 2] += gw * res
            blocks[frames, ankles, 2, 2] += gw
        if point.extra is not None:
            wl = wl + self._linearise_views(point.extra, jtr, blocks)
        return SkeletonNormalEquations(point.cost, jtr, blocks, bone, wl, self.frame_coupling, self.bandwidth)

    def _linearise_views(self, point: ExtraViewPoint, jtr: np.ndarray, blocks: np.ndarray) -> np.ndarray:
        """Add the extra views' projection and lift products to ``jtr`` (F, 15, 3) and ``blocks`` (F, 15, 3, 3)
        in place, each view onto its slot's frame; returns their lift weights per frame (F, 15) (the pelvis
        coupling of :class:`SkeletonNormalEquations`). The same algebra as the own camera's, per view."""
        views = self._views
        o = views.num_views
        rot = views.camera.rotation
        fz = views.focal_px[:, None] * point.inv_depth  # (O, 15)
        ratio = point.camera_points[..., :2] * (point.inv_depth * point.unclamped)[..., None]
        cols = np.swapaxes(rot, -1, -2)
        a = fz[..., None, None] * (cols[:, None, :2, :] - ratio[..., None] * cols[:, None, 2:3, :])  # (O, 15, 2, 3)
        proj_w = self._view_proj_w if point.projection_irls is None else self._view_proj_w * point.projection_irls
        wa = proj_w[..., None, None] * a
        view_blocks = np.matmul(np.swapaxes(wa, -1, -2), a)  # (O, 15, 3, 3)
        view_jtr = np.einsum("ojkv,ojk->ojv", wa, point.projection_residual)
        wl = self._view_lift_w_joint if point.lift_irls is None else self._view_lift_w_joint * point.lift_irls
        lift_g = wl[..., None] * point.lift_residual
        view_jtr += lift_g
        view_jtr[:, PELVIS] -= np.sum(lift_g, axis=1)
        diag = view_blocks.reshape(o, NUM_JOINTS, 9)
        diag[..., ::4] += wl[..., None]
        diag[:, PELVIS, ::4] += np.sum(wl, axis=1)[:, None]
        per_frame = self._view_slot_sum
        blocks += (per_frame @ view_blocks.reshape(o, -1)).reshape(blocks.shape)
        jtr += (per_frame @ view_jtr.reshape(o, -1)).reshape(jtr.shape)
        return per_frame @ wl
